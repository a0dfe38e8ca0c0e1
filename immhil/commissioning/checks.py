"""Commissioning checks against the nodes on a bus (the fake inverter or a real drive).

:func:`bus_check` answers the first questions of a commissioning day: which nodes answer
(boot-up or heartbeat, and their NMT state), who they are (identity 0x1018, device type 0x1000),
whether they report an error (error register 0x1001), whether their PDO mapping is the one the
EDS (and so the frame codec) expects, and how much of the bus the 1 kHz cyclic frames take at
the configured bit rate. Every item gets a verdict: ``ok``, ``warn`` or ``fail``.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import can
import canopen
import numpy as np

from immhil.bus.codec import FrameCodec
from immhil.bus.sdo import sdo_read
from immhil.bus.target import Target
from immhil.errors import ConfigError, DriveFault, FrameError

if TYPE_CHECKING:
    from immhil.config import MachineParams
    from immhil.gateway.loop import Clock

log = logging.getLogger(__name__)

OK, WARN, FAIL = "ok", "warn", "fail"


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


def _eds_mapping(node: canopen.RemoteNode, index: int) -> list[int]:
    """The default mapping entries of the mapping object ``index`` in the EDS of ``node``."""
    obj = node.object_dictionary[index]
    if isinstance(obj, canopen.objectdictionary.ODVariable):
        raise ConfigError(f"EDS object 0x{index:04X} has no subindices")
    out = []
    for sub in range(0, int(obj[0].default or 0) + 1):
        default = obj[sub].default
        if default is None:
            raise ConfigError(f"EDS object 0x{index:04X}:{sub} has no default value")
        out.append(int(default))
    return out[1:]


def _gateway_mappings(target: Target) -> tuple[FrameCodec | None, str]:
    """The codec of the mapping a bring-up writes into ``target``, or None and what the
    target's EDS files lack (:func:`~immhil.gateway.bringup.missing_objects`)."""
    from immhil.gateway.bringup import gateway_codec, missing_objects

    missing = missing_objects(target.devices_dir, target.drive_node, target.sensor_node)
    if missing:
        return None, "; ".join(missing)
    return gateway_codec(target.devices_dir, target.drive_node, target.sensor_node), ""


def _mapping_item(
    target: Target, name: str, node: canopen.RemoteNode, pdo: str, gateway: list[int] | None
) -> CheckItem:
    """The mapping of ``pdo`` read from ``node``: ok if it is the EDS default or the one a
    bring-up writes (immhil's frames), else each difference to the EDS default."""
    index = (0x1600 if pdo.startswith("RPDO") else 0x1A00) + int(pdo[4:]) - 1
    eds = target.eds(name)
    count = sdo_read(node, index, 0)
    got = [sdo_read(node, index, sub) for sub in range(1, count + 1)]
    want = _eds_mapping(node, index)
    if got == want:
        return CheckItem(name, f"{pdo} mapping", OK, f"as the default of {eds}")
    if gateway is not None and got == gateway:
        return CheckItem(
            name, f"{pdo} mapping", OK, f"immhil's frames (a bring-up wrote them), not the "
            f"default of {eds}",
        )  # fmt: skip
    diffs = [f"{count} entries, EDS {len(want)}"] if count != len(want) else []
    diffs += [
        f"sub {sub}: 0x{g:08X}, EDS 0x{w:08X}"
        for sub, (g, w) in enumerate(zip(got, want, strict=False), 1)
        if g != w
    ]
    return CheckItem(name, f"{pdo} mapping", FAIL, "; ".join(diffs) + f" ({eds})")


def _node_items(
    target: Target, name: str, node: canopen.RemoteNode, codec: FrameCodec | None
) -> list[CheckItem]:
    """Identity, device type, error register and the mapping of the gateway's PDOs."""
    from immhil.gateway.bringup import FRAME_PDOS

    ident = [sdo_read(node, 0x1018, s) for s in (1, 2, 3, 4)]
    dtype = sdo_read(node, 0x1000)
    items = [
        CheckItem(
            name,
            "identity",
            OK,
            f"vendor 0x{ident[0]:08X}, product 0x{ident[1]:08X}, revision "
            f"0x{ident[2]:08X}, serial {ident[3]}, device type 0x{dtype:08X}",
        )
    ]
    err = sdo_read(node, 0x1001)
    items.append(
        CheckItem(name, "error register", OK if err == 0 else FAIL, f"0x1001 = 0x{err:02X}")
    )
    for frame, device, pdo in FRAME_PDOS:
        if device != name:
            continue
        layout = None if codec is None else codec.layouts[frame].pdo
        gateway = None if layout is None else list(layout.mapping)
        items.append(_mapping_item(target, name, node, pdo, gateway))
    return items


def bus_check(
    target: Target,
    *,
    timeout: float = 2.0,
    period_s: float = 1e-3,
) -> list[CheckItem]:
    """Check the nodes of ``target`` on its bus; returns one :class:`CheckItem` per finding.

    Whether the EDS files describe a drive immhil can run (CiA 402 cyclic synchronous
    velocity: what they lack, in one item), then per node: does it answer, identity, error
    register, and the mapping of the PDOs of the gateway's frames (ok: the EDS default or
    the mapping a bring-up writes); and the bus load of the cyclic frames. A diagnosis, not a
    session: a node that does not answer is an item, not an error, and nothing is written to
    any node (so there is nothing to shut down)."""
    cfg, nodes = target.bus, target.nodes
    codec, lacks = _gateway_mappings(target)
    where = f"{target.eds('drive').parent}"
    items: list[CheckItem] = [
        CheckItem(
            "drive",
            "supported",
            OK if codec is not None else FAIL,
            f"{where}: CiA 402 cyclic synchronous velocity, immhil's frames map"
            if codec is not None
            else f"not a drive immhil can run: {where} lacks {lacks}",
        )
    ]
    bus = target.open()
    net = canopen.Network(bus)
    net.connect()
    try:
        for name, node_id in nodes.items():
            node = canopen.RemoteNode(node_id, str(target.eds(name)))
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
                items += _node_items(target, name, node, codec)
            except Exception as err:  # SDO abort or timeout
                items.append(CheckItem(name, "SDO", FAIL, str(err)))
        if codec is not None:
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


@contextlib.contextmanager
def _quiet_sdo_timeout(quiet: bool) -> Iterator[None]:
    """Without canopen's own ``ERROR canopen.sdo.client`` line for an SDO time-out (a drive
    without a heartbeat is asked once: its silence is the command's one error line)."""
    if not quiet:
        yield
        return
    client = logging.getLogger("canopen.sdo.client")
    drop = logging.Filter("no record passes this filter")  # a name no logger has
    client.addFilter(drop)
    try:
        yield
    finally:
        client.removeFilter(drop)


DRIVE_ACTIONS = ("state", "enable", "disable", "fault-reset")


def drive_command(
    target: Target,
    action: str,
    *,
    machine: MachineParams | None = None,
    timeout: float = 5.0,
) -> dict[str, Any]:
    """Step the drive's CiA 402 state machine by SDO (controlword 0x6040, statusword 0x6041).

    ``enable`` does fault reset (if needed), shutdown, switch on, enable operation (CiA 402
    transitions 15, 2, 3, 4); ``disable`` does disable operation and shutdown (5, 8), which
    leaves the power stage off; ``fault-reset`` is the rising edge of controlword bit 7 (15).
    The session leaves the drive where the action put it; an error on the way secures it
    (:class:`~immhil.gateway.session.Session`). Returns the statusword and the state before
    and after, and whether the drive's heartbeat was seen: ``state`` also answers from a
    drive whose heartbeat is lost (by SDO).
    """
    from immhil.bus.cia402 import state_from_statusword
    from immhil.gateway.session import Session

    if action not in DRIVE_ACTIONS:
        raise ConfigError(
            f"unknown drive action; choose one of {', '.join(DRIVE_ACTIONS)}",
            key="action",
            value=action,
        )
    missing = DriveFault(
        f"drive node {target.drive_node} does not answer on {target.where()}: no boot-up or "
        f"heartbeat within {timeout:g} s"
    )
    with Session(
        target, machine, wait_for=(), node_timeout=timeout, leave_enabled=True
    ) as session:
        heartbeat = True
        try:
            session.drive.nmt.wait_for_heartbeat(timeout)
        except Exception as err:  # canopen raises NmtError on timeout
            if action != "state":
                raise missing from err
            heartbeat = False  # a drive that lost its heartbeat may still answer SDO
        try:
            with _quiet_sdo_timeout(not heartbeat):
                before = sdo_read(session.drive, 0x6041)
        except DriveFault as err:
            if heartbeat:
                raise
            raise missing from err
        if action == "enable":
            session.enable()
        elif action == "disable":
            session.disable()
        elif action == "fault-reset":
            session.fault_reset()
        after = sdo_read(session.drive, 0x6041)
    return {
        "action": action,
        "statusword_before": before,
        "statusword": after,
        "state_before": state_from_statusword(before).value,
        "state": state_from_statusword(after).value,
        "heartbeat": heartbeat,
    }


# --- params upload | download | verify -----------------------------------------------------

PARAMS_ACTIONS = ("upload", "download", "verify")


def params_command(
    target: Target,
    action: str,
    machine: MachineParams | None,
    *,
    timeout: float = 5.0,
) -> dict[str, Any]:
    """The drive parameters of the machine YAML on the drive (:mod:`immhil.bus.driveparams`).

    ``download`` writes the machine's values and reads each back, then compares all;
    ``upload`` reads them (and compares with ``machine`` if given); ``verify`` compares.
    Returns ``{"action", "rated_torque_Nm", "params": [ParamValue...], "ok"}``; ``ok`` is
    False if any parameter is a mismatch.
    """
    from immhil.bus import driveparams

    if action not in PARAMS_ACTIONS:
        raise ConfigError(
            f"unknown params action; choose one of {', '.join(PARAMS_ACTIONS)}",
            key="action",
            value=action,
        )
    if action != "upload" and machine is None:
        raise ConfigError(f"params {action} needs a machine", key="machine")
    from immhil.gateway.session import Session

    with Session(target, machine, wait_for=("drive",), node_timeout=timeout) as session:
        drive = session.drive
        ctx = driveparams.read_context(drive)
        if action == "download":
            assert machine is not None, "checked above: download needs a machine"
            driveparams.download(drive, machine, ctx)
        rows = driveparams.compare(drive, machine, ctx)
    ok = all(r.verdict is not driveparams.Verdict.MISMATCH for r in rows)
    return {"action": action, "rated_torque_Nm": ctx.rated_torque_Nm, "params": rows, "ok": ok}


# --- sensors check -------------------------------------------------------------------------


@dataclass(frozen=True)
class SensorTolerances:
    """Limits of the sensor check at rest (SI)."""

    p_offset: float = 0.5e5
    """|mean p_h - p_0| up to this is ok, up to 4x a warning, beyond a failure [Pa]."""
    x_offset: float = 0.1e-3
    """|mean x_s - expected| (only with an expected position), same grading [m]."""
    noise_ratio: float = 2.0
    """Measured noise std over the machine YAML's (with quantisation) above this: warning."""
    n_rest: float = 10.0 / 60.0
    """|n_p| above this at rest is a warning [rev/s]."""
    min_fraction: float = 0.95
    """Fraction of SYNCs that must get a fresh TPDO."""


def _grade(dev: float, tol: float) -> str:
    return OK if dev <= tol else (WARN if dev <= 4.0 * tol else FAIL)


def _noise_item(
    node: str, what: str, std: float, sigma: float, q: float, unit: float, uname: str, ratio: float
) -> CheckItem:
    expected = (sigma**2 + q**2 / 12.0) ** 0.5  # sensor noise plus the frame's quantisation
    r = std / expected if expected > 0 else float("inf")
    verdict = OK if r <= ratio else WARN
    detail = (
        f"std {std / unit:.3g} {uname} (detrended), machine YAML {sigma / unit:.3g} {uname} "
        f"+ quantisation {q / unit:.3g} {uname}: {r:.2f}x"
    )
    if verdict is WARN:
        detail += f" (above {ratio:g}x: the model's noise is too optimistic)"
    return CheckItem(node, what, verdict, detail)


def _detrend(t: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """Mean, slope [1/s] and std of the residual of a straight line through ``y(t)``."""
    if len(y) < 3:
        return float(np.mean(y)), 0.0, 0.0
    slope, icpt = np.polyfit(t, y, 1)
    res = y - (slope * t + icpt)
    return float(np.mean(y)), float(slope), float(np.std(res, ddof=2))


def sensor_check(
    target: Target,
    machine: MachineParams,
    *,
    duration: float = 1.0,
    x_expected: float | None = None,
    tol: SensorTolerances | None = None,
    timeout: float = 5.0,
    clock: Clock | None = None,
) -> dict:
    """Sample the sensors at rest: nodes OPERATIONAL, SYNC at 1/T_s for ``duration`` [s].

    The drive must not be enabled (its power stage stays off); the nodes go back to
    PRE-OPERATIONAL afterwards if they were. Every TPDO of the cycle is collected and decoded
    with the frame codec; the items: frames received and fresh, sensor status, position in
    0..x_max (and against ``x_expected`` [m] if given), pressure against the ambient p_0 and
    below p_h_max, pump speed at rest, and the noise (std around a fitted straight line, so a
    slow drift does not count as noise) against ``sensors.x_noise_um`` / ``p_noise_bar``.
    Returns ``{"items": [CheckItem...], "ok", "stats"}``.
    """
    from immhil.gateway.loop import RealClock

    tol = tol or SensorTolerances()
    items: list[CheckItem] = []
    rx = _sample_at_rest(target, machine, items, duration, timeout, clock or RealClock())
    if rx is None:
        return {"items": items, "ok": False, "stats": {}}
    stats: dict[str, float | int | None] = {
        "syncs": rx["syncs"],
        "late_syncs": rx["late"],
        "sync_rate_hz": rx["sync_rate_hz"],
    }
    items += _tpdo_items(rx, tol)
    if len(rx["x_s"]) == 0:
        items.append(CheckItem("sensor", "samples", FAIL, "no sensor TPDO: nothing to check"))
        return {"items": items, "ok": False, "stats": stats}
    items += _value_items(rx, machine, x_expected, tol, stats)
    ok = all(it.verdict != FAIL for it in items)
    return {"items": items, "ok": ok, "stats": stats}


def _sample_at_rest(
    target: Target,
    m: MachineParams,
    items: list[CheckItem],
    duration: float,
    timeout: float,
    clock: Clock,
) -> dict[str, Any] | None:
    """Connect, check that the power stage is off (an item), put the nodes OPERATIONAL and
    sample for ``duration``; ``None`` if the drive is not at rest (nothing is sampled)."""
    from immhil.bus.cia402 import DriveState, state_from_statusword
    from immhil.gateway.bringup import FRAME_PDOS, write_pdo, write_sync_parameters
    from immhil.gateway.session import Session

    T_s = m.drive.T_s
    with Session(target, m, node_timeout=timeout) as session:
        remote, bus = session.nodes, session.cyclic
        drive = remote["drive"]
        codec = session.gateway.codec  # immhil's frames adapted to the target's EDS
        sw = sdo_read(drive, 0x6041)
        state = state_from_statusword(sw)
        on = state in (
            DriveState.SWITCHED_ON,
            DriveState.OPERATION_ENABLED,
            DriveState.QUICK_STOP_ACTIVE,
            DriveState.FAULT_REACTION_ACTIVE,
        )
        items.append(
            CheckItem(
                "drive",
                "at rest",
                FAIL if on else OK,
                f"{state.value} (statusword 0x{sw:04X})"
                + ("; disable it first (immhil drive disable)" if on else ": power stage off"),
            )
        )
        if on:
            return None
        # the SYNC and the mapping of the gateway's frames, written and read back as the
        # bring-up does (no controlword: the power stage stays off)
        period_us = round(T_s * 1e6)
        for node in remote.values():
            write_sync_parameters(node, codec, period_us)
        for frame, device, _ in FRAME_PDOS:
            pdo = codec.layouts[frame].pdo
            assert pdo is not None, "FRAME_PDOS names PDO frames only"
            write_pdo(remote[device], pdo, target.eds(device))
        before = {name: node.nmt.state for name, node in remote.items()}
        for node in remote.values():
            node.nmt.state = "OPERATIONAL"
        try:
            return _sample(bus, codec, clock, T_s, max(1, round(duration / T_s)))
        finally:
            for name, node in remote.items():
                if before[name] == "PRE-OPERATIONAL":
                    node.nmt.state = "PRE-OPERATIONAL"


def _tpdo_items(rx: dict, tol: SensorTolerances) -> list[CheckItem]:
    """One item per node: TPDOs received and fresh (SYNC counter echoed, or for a frame
    without the echo the first TPDO after each SYNC) per SYNC sent."""
    n_sync = rx["syncs"]
    items = []
    for name, got, fresh in (
        ("sensor", len(rx["x_s"]), rx["sensor_fresh"]),
        ("drive", len(rx["n_p"]), rx["drive_fresh"]),
    ):
        frac = fresh / n_sync if n_sync else 0.0
        how = (
            "SYNC counter echoed"
            if rx["echo"][name]
            else "the first TPDO after each SYNC: the frame has no SYNC counter echo"
        )
        items.append(
            CheckItem(
                name,
                "TPDO",
                OK if frac >= tol.min_fraction else (WARN if fresh else FAIL),
                f"{got} TPDOs for {n_sync} SYNCs, {fresh} fresh ({how}); "
                f"SYNC at {rx['sync_rate_hz']:.0f} Hz ({rx['late']} of {n_sync} SYNCs held "
                "back until the answer to the previous one was in: the check paces itself to "
                "the nodes, it does not test their timing)",
            )
        )
    return items


def _value_items(
    rx: dict, m: MachineParams, x_expected: float | None, tol: SensorTolerances, stats: dict
) -> list[CheckItem]:
    """Status, position, pressure, noise and pump items of the samples; fills ``stats``."""
    from immhil.units import BAR, MM, RPM, UM

    t_sensor = np.asarray(rx["sensor_k"], float) * m.drive.T_s
    x = np.asarray(rx["x_s"])
    p = np.asarray(rx["p_h"])
    n = np.asarray(rx["n_p"])
    items = []
    bad = sorted({s for s in rx["status"] if s})
    names = ("position error", "pressure error", "position overrange", "pressure overrange")
    items.append(
        CheckItem(
            "sensor",
            "status",
            OK if not bad else FAIL,
            "0x00 in every sample"
            if not bad
            else "; ".join(
                f"0x{b:02X} ({', '.join(nm for i, nm in enumerate(names) if b >> i & 1)})"
                for b in bad
            ),
        )
    )
    x_mean, x_slope, x_std = _detrend(t_sensor, x)
    p_mean, p_slope, p_std = _detrend(t_sensor, p)
    stats |= {
        "samples": len(x),
        "x_mean_mm": x_mean / MM,
        "x_std_um": x_std / UM,
        "x_drift_mm_s": x_slope / MM,
        "p_mean_bar": p_mean / BAR,
        "p_std_bar": p_std / BAR,
        "p_drift_bar_s": p_slope / BAR,
        "p_offset_bar": (p_mean - m.hydraulics.p_0) / BAR,
        "x_offset_mm": None if x_expected is None else (x_mean - x_expected) / MM,
        "n_p_mean_rpm": float(np.mean(n)) / RPM if len(n) else None,
        "n_p_max_abs_rpm": float(np.max(np.abs(n))) / RPM if len(n) else None,
    }
    x_max = m.screw.x_max
    inside = 0.0 <= x.min() and x.max() <= x_max
    items.append(
        CheckItem(
            "sensor",
            "position range",
            OK if inside else FAIL,
            f"x_s {x.min() / MM:.3f}..{x.max() / MM:.3f} mm, machine 0..{x_max / MM:g} mm",
        )
    )
    if x_expected is not None:
        dev = abs(x_mean - x_expected)
        items.append(
            CheckItem(
                "sensor",
                "position offset",
                _grade(dev, tol.x_offset),
                f"mean {x_mean / MM:.4f} mm, expected {x_expected / MM:.4f} mm: offset "
                f"{(x_mean - x_expected) / UM:+.1f} um (tolerance {tol.x_offset / UM:g} um)",
            )
        )
    items.append(
        _noise_item(
            "sensor", "position noise", x_std, m.sensors.x_noise, UM, UM, "um", tol.noise_ratio
        )
    )
    p_0, p_h_max = m.hydraulics.p_0, m.hydraulics.p_h_max
    dev = abs(p_mean - p_0)
    verdict = FAIL if p.max() >= p_h_max else _grade(dev, tol.p_offset)
    items.append(
        CheckItem(
            "sensor",
            "pressure at rest",
            verdict,
            f"mean {p_mean / BAR:.3f} bar, ambient p_0 {p_0 / BAR:g} bar: offset "
            f"{(p_mean - p_0) / BAR:+.3f} bar (tolerance {tol.p_offset / BAR:g} bar, "
            f"max {p.max() / BAR:.2f} of p_h_max {p_h_max / BAR:g} bar)",
        )
    )
    items.append(
        _noise_item(
            "sensor",
            "pressure noise",
            p_std,
            m.sensors.p_noise,
            0.01 * BAR,
            BAR,
            "bar",
            tol.noise_ratio,
        )
    )
    if len(n):
        n_abs = float(np.max(np.abs(n)))
        items.append(
            CheckItem(
                "drive",
                "pump at rest",
                OK if n_abs <= tol.n_rest else WARN,
                f"|n_p| at most {n_abs / RPM:.2f} rpm (limit {tol.n_rest / RPM:g} rpm)",
            )
        )
    return items


def _sample(
    bus: can.BusABC,
    codec: FrameCodec,
    clock: Clock,
    T_s: float,
    n_sync: int,
    max_wait: float = 0.02,
) -> dict:
    """Send ``n_sync`` SYNCs every ``T_s`` (or as soon as both TPDOs of the previous one are
    in, if that takes longer, at most ``max_wait`` [s] more) and decode the TPDOs."""
    while bus.recv(0) is not None:  # drop what is queued from before
        pass
    out: dict[str, list] = {k: [] for k in ("x_s", "p_h", "status", "sensor_k", "n_p")}
    fresh = {"sensor": 0, "drive": 0}
    sync_id = codec.sync_id
    ids = {codec.sensor_tpdo_id: "sensor", codec.drive_tpdo1_id: "drive"}
    echo = {name: codec.frames[i].has_echo for i, name in ids.items()}
    counter = 0
    recent: dict[int, int] = {}  # SYNC counter -> k, of the last 20 SYNCs sent
    last_echo: dict[str, int | None] = {"sensor": None, "drive": None}
    t0 = clock.now()
    k = 0

    def is_fresh(name: str, echoed: int) -> bool:
        # a new sample that answers one of the recent SYNCs (not a repeat of the last one);
        # without the echo: the first TPDO since the last SYNC answers it
        if not echo[name]:
            echoed = counter
        new = echoed != last_echo[name] and echoed in recent
        last_echo[name] = echoed
        return new

    def take(msg: can.Message | None) -> None:
        if msg is None or msg.arbitration_id not in ids:
            return
        data = bytes(msg.data)
        try:
            if ids[msg.arbitration_id] == "sensor":
                x_s, p_h, status, echoed = codec.decode_sensor(data)
                out["x_s"].append(x_s)
                out["p_h"].append(p_h)
                out["status"].append(status)
                out["sensor_k"].append(recent.get(echoed, k) if echo["sensor"] else k)
                fresh["sensor"] += is_fresh("sensor", echoed)
            else:
                _, n_p, echoed = codec.decode_drive_tpdo1(data)
                out["n_p"].append(n_p)
                fresh["drive"] += is_fresh("drive", echoed)
        except FrameError:
            log.warning("undecodable frame 0x%03X: %s", msg.arbitration_id, data.hex())

    deadline = t0
    late = silent = 0
    for k in range(n_sync):
        counter = codec.next_sync_counter(counter)
        recent.pop(next((c for c, kc in recent.items() if kc <= k - 20), -1), None)
        recent[counter] = k
        bus.send(
            can.Message(
                arbitration_id=sync_id, data=codec.encode_sync(counter), is_extended_id=False
            )
        )
        # the next SYNC after T_s, later if the TPDOs of this one have not all arrived
        # (up to max_wait): the check is about the signals, not the nodes' timing
        deadline += T_s
        give_up = deadline + max_wait
        while True:
            now = clock.now()
            answered = last_echo["sensor"] == counter and last_echo["drive"] == counter
            if (answered and now >= deadline) or now >= give_up:
                break
            take(bus.recv(max((deadline if answered else give_up) - now, 0.0)))
        if now > deadline:
            late += 1
            deadline = now
        silent = 0 if answered else silent + 1
        if silent > 20:  # a node does not answer at all: stop waiting for it
            max_wait = 0.0
    t_end = clock.now() + 0.05
    while clock.now() < t_end:
        take(bus.recv(0.01))
    rate = n_sync / (clock.now() - 0.05 - t0) if n_sync else 0.0
    return out | {
        "syncs": n_sync,
        "sensor_fresh": fresh["sensor"],
        "drive_fresh": fresh["drive"],
        "late": late,
        "sync_rate_hz": rate,
        "echo": echo,
    }
