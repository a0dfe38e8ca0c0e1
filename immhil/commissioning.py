"""Commissioning checks against the nodes on a bus (the fake inverter or a real drive).

:func:`bus_check` answers the first questions of a commissioning day: which nodes answer
(boot-up or heartbeat, and their NMT state), who they are (identity 0x1018, device type 0x1000),
whether they report an error (error register 0x1001), whether their PDO mapping is the one the
EDS (and so the frame codec) expects, and how much of the bus the 1 kHz cyclic frames take at
the configured bit rate. Every item gets a verdict: ``ok``, ``warn`` or ``fail``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import canopen

from immhil.bus.busconfig import BusConfig, open_bus
from immhil.bus.codec import FrameCodec, default_devices_dir

OK, WARN, FAIL = "ok", "warn", "fail"

# PDO mapping objects per node that the cyclic frames use: (name, mapping index)
_PDOS = {
    "drive": (("RPDO1", 0x1600), ("TPDO1", 0x1A00), ("TPDO2", 0x1A01)),
    "sensor": (("TPDO1", 0x1A00),),
}


@dataclass(frozen=True)
class CheckItem:
    """One line of the check: what, the verdict, and the detail a user reads."""

    node: str
    item: str
    verdict: str
    detail: str


def frame_bits(dlc: int) -> int:
    """Worst-case bits of a classic CAN frame with an 11-bit id, stuff bits included.

    47 bits of frame overhead (SOF to the 3-bit intermission) plus 8 per data byte, plus the
    worst-case stuffing of the 34 + 8 dlc stuffable bits (SOF to CRC), one per 4 after the
    first (ISO 11898-1; Tindell's bound, 135 bits for 8 bytes).
    """
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


def cyclic_bus_load(codec: FrameCodec, bitrate: int, period_s: float) -> float:
    """Fraction of the bus the SYNC, RPDO and three TPDOs take every ``period_s``."""
    dlcs = [1] + [
        codec.frames[i].length
        for i in (codec.rpdo_id, codec.drive_tpdo1_id, codec.drive_tpdo2_id, codec.sensor_tpdo_id)
    ]
    return sum(frame_bits(d) for d in dlcs) / period_s / bitrate


def _u32(node, index: int, sub: int = 0) -> int:
    return int.from_bytes(node.sdo.upload(index, sub), "little")


def bus_check(
    cfg: BusConfig,
    *,
    channel: str | None = None,
    nodes: dict[str, int] | None = None,
    timeout: float = 2.0,
    devices_dir: Path | None = None,
    period_s: float = 1e-3,
) -> list[CheckItem]:
    """Check the nodes on the bus; returns one :class:`CheckItem` per finding."""
    nodes = nodes or {"drive": 1, "sensor": 2}
    ddir = Path(devices_dir) if devices_dir else default_devices_dir()
    eds = {"drive": ddir / "drive.eds", "sensor": ddir / "sensor.eds"}
    items: list[CheckItem] = []
    bus = open_bus(cfg, **({"channel": channel} if channel else {}))
    net = canopen.Network(bus)
    net.connect()
    try:
        for name, node_id in nodes.items():
            node = canopen.RemoteNode(node_id, str(eds.get(name, eds["drive"])))
            net.add_node(node)
            node.sdo.RESPONSE_TIMEOUT = 0.5
            try:
                node.nmt.wait_for_heartbeat(timeout)
            except Exception:  # canopen raises NmtError on timeout
                items.append(
                    CheckItem(
                        name,
                        "answers",
                        FAIL,
                        f"node {node_id}: no boot-up or heartbeat within {timeout:g} s",
                    )
                )
                continue
            items.append(
                CheckItem(name, "answers", OK, f"node {node_id}: heartbeat, NMT {node.nmt.state}")
            )
            try:
                ident = [_u32(node, 0x1018, s) for s in (1, 2, 3, 4)]
                dtype = _u32(node, 0x1000)
                items.append(
                    CheckItem(
                        name,
                        "identity",
                        OK,
                        f"vendor 0x{ident[0]:08X}, product 0x{ident[1]:08X}, revision "
                        f"0x{ident[2]:08X}, serial {ident[3]}, device type 0x{dtype:08X}",
                    )
                )
                err = _u32(node, 0x1001)
                items.append(
                    CheckItem(
                        name, "error register", OK if err == 0 else FAIL, f"0x1001 = 0x{err:02X}"
                    )
                )
                for pdo, index in _PDOS.get(name, ()):
                    od = node.object_dictionary[index]
                    count = _u32(node, index, 0)
                    want_count = int(od[0].default)
                    diffs = []
                    if count != want_count:
                        diffs.append(f"{count} entries, EDS {want_count}")
                    for sub in range(1, min(count, want_count) + 1):
                        got = _u32(node, index, sub)
                        want = int(od[sub].default)
                        if got != want:
                            diffs.append(f"sub {sub}: 0x{got:08X}, EDS 0x{want:08X}")
                    items.append(
                        CheckItem(
                            name,
                            f"{pdo} mapping",
                            OK if not diffs else FAIL,
                            "as the EDS" if not diffs else "; ".join(diffs),
                        )
                    )
            except Exception as err:  # SDO abort or timeout
                items.append(CheckItem(name, "SDO", FAIL, f"node {node_id}: {err}"))
        codec = FrameCodec.from_devices(ddir)
        load = cyclic_bus_load(codec, cfg.bitrate, period_s)
        verdict = OK if load < 0.6 else (WARN if load < 0.8 else FAIL)
        items.append(
            CheckItem(
                "bus",
                "cyclic load",
                verdict,
                f"{load * 100:.0f} % of {cfg.bitrate / 1e3:g} kbit/s at "
                f"{1 / period_s:g} Hz (SYNC, RPDO, 3 TPDOs, worst-case stuffing)",
            )
        )
    finally:
        net.disconnect()
        bus.shutdown()
    return items


DRIVE_ACTIONS = ("state", "enable", "disable", "fault-reset")


def drive_command(
    cfg: BusConfig,
    action: str,
    *,
    channel: str | None = None,
    machine: object | None = None,
    timeout: float = 5.0,
) -> dict:
    """Step the drive's CiA 402 state machine by SDO (controlword 0x6040, statusword 0x6041).

    ``enable`` does fault reset (if needed), shutdown, switch on, enable operation (CiA 402
    transitions 15, 2, 3, 4); ``disable`` does disable operation and shutdown (5, 8), which
    leaves the power stage off; ``fault-reset`` is the rising edge of controlword bit 7 (15).
    Returns the statusword and the state before and after.
    """
    from immhil.cia402 import state_from_statusword
    from immhil.config import load_machine
    from immhil.errors import ConfigError
    from immhil.gateway import CW_FAULT_RESET, Gateway
    from immhil.hil import open_gateway_buses

    if action not in DRIVE_ACTIONS:
        raise ConfigError(
            f"unknown drive action; choose one of {', '.join(DRIVE_ACTIONS)}",
            key="action",
            value=action,
        )
    service, cyclic = open_gateway_buses(cfg, channel)
    gw = None
    try:
        gw = Gateway(service, cyclic, machine or load_machine("default"))
        gw.drive.nmt.wait_for_heartbeat(timeout)
        before = gw.statusword()
        if action == "enable":
            gw.enable()
        elif action == "disable":
            gw.disable()
        elif action == "fault-reset":
            gw._sdo_write(gw.drive, 0x6040, 0, 0x0000, 2)
            gw._sdo_write(gw.drive, 0x6040, 0, CW_FAULT_RESET, 2)
        after = gw.statusword()
        return {
            "action": action,
            "statusword_before": before,
            "statusword": after,
            "state_before": state_from_statusword(before).value,
            "state": state_from_statusword(after).value,
        }
    finally:
        if gw is not None:
            gw.close()
        for b in (cyclic, service):
            b.shutdown()
