"""A stand-in drive written with the canopen library only (issue 27): not immhil's emulator.

:class:`StandInDrive` puts two :class:`canopen.LocalNode` on a canopen network, the drive
from the vendor EDS at node 5 and its sensor interface at node 6 (any EDS set and node ids
can be given). canopen serves SDO, NMT and the heartbeat; this module adds what a minimal
CiA 402 drive does on top:

* the state machine: a controlword 0x6040 (by SDO or RPDO) steps the statusword 0x6041
  (shutdown, switch on, enable operation, disable voltage, quick stop, fault reset);
  0x6060 is mirrored to 0x6061;
* synchronous PDOs: on every SYNC (any length) in NMT OPERATIONAL each valid TPDO is sent as
  its mapping objects are now (0x1800+/0x1A00+ as a master wrote them), and each valid RPDO
  received is unpacked into the objects it maps;
* the drive follows its target velocity at once (0x606C = 0x60FF while enabled, else 0); the
  sensor reads a screw at rest at ``x_mm`` and ``p_bar`` and echoes the SYNC counter into any
  mapped 0x2103.

No plant: the screw never moves, so an injection cycle against it cannot fill (what the
commands report is recorded in tests/commissioning/test_any_drive.py).
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import can
import canopen

from immhil.bus.eds import resolve_devices_dir

SW = {  # CiA 402 statusword of each state (bits 0-6 and 9 "remote")
    "switch on disabled": 0x0250,
    "ready to switch on": 0x0231,
    "switched on": 0x0233,
    "operation enabled": 0x0237,
    "quick stop active": 0x0217,
}


def _next_state(state: str, cw: int) -> str:
    """CiA 402 transitions of a controlword (the minimal set a master uses)."""
    if cw & 0x80:  # fault reset (no fault here: stays)
        return state
    if not cw & 0x02:  # disable voltage
        return "switch on disabled"
    if not cw & 0x04:  # quick stop
        return "quick stop active" if state == "operation enabled" else "switch on disabled"
    low = cw & 0x0F
    if low in (0x06, 0x0E) and cw & 0x01 == 0:  # shutdown
        return "ready to switch on"
    if low == 0x07:  # switch on / disable operation
        return "switched on" if state != "switch on disabled" else state
    if low == 0x0F:  # enable operation (switch on + enable from 'ready' too: 3 + 4)
        return "operation enabled" if state != "switch on disabled" else state
    return state


class StandInDrive:
    """Drive and sensor as canopen LocalNodes on ``channel`` of the socket transport
    (context manager: boot-up and heartbeats on enter, the network closed on exit)."""

    def __init__(
        self,
        channel: str,
        devices: str | Path = "vendor",
        drive_node: int = 5,
        sensor_node: int = 6,
        *,
        x_mm: float = 120.0,
        p_bar: float = 1.0,
    ) -> None:
        root = resolve_devices_dir(devices)
        self.network = canopen.Network()
        self.channel = channel
        self.drive = canopen.LocalNode(drive_node, str(root / "drive.eds"))
        self.sensor = canopen.LocalNode(sensor_node, str(root / "sensor.eds"))
        self.state = "switch on disabled"
        self.counter = 0
        self.syncs = 0
        self._lock = threading.Lock()
        self._x_um, self._p_raw = round(x_mm * 1000), round(p_bar * 100)

    # -- life ---------------------------------------------------------------------------------
    def __enter__(self) -> StandInDrive:
        self.network.connect(interface="immhil_unix", channel=self.channel)
        for node in (self.drive, self.sensor):
            self.network.add_node(node)
        self.drive.add_write_callback(self._on_write)
        self._set(self.drive, 0x6041, 0, SW[self.state])
        self._set(self.sensor, 0x2100, 0, self._x_um)
        self._set(self.sensor, 0x2101, 0, self._p_raw)
        self.network.subscribe(0x080, self._on_sync)
        for node in (self.drive, self.sensor):
            node.nmt.state = "PRE-OPERATIONAL"  # sends the boot-up
            node.nmt.start_heartbeat(100)
        self.network.notifier.add_listener(_Rx(self))
        return self

    def __exit__(self, *exc: object) -> None:
        for node in (self.drive, self.sensor):
            node.nmt.stop_heartbeat()
        self.network.disconnect()

    # -- objects ------------------------------------------------------------------------------
    @staticmethod
    def _set(node: canopen.LocalNode, index: int, sub: int, value: int) -> None:
        var = node.object_dictionary.get_variable(index, sub)
        node.set_data(index, sub, var.encode_raw(value), check_writable=False)

    @staticmethod
    def _get(node: canopen.LocalNode, index: int, sub: int) -> int:
        var = node.object_dictionary.get_variable(index, sub)
        return int(var.decode_raw(node.get_data(index, sub)))

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        """canopen's write callback of the drive (SDO and the RPDOs below)."""
        if index == 0x6040:
            with self._lock:
                self.state = _next_state(self.state, int.from_bytes(data, "little"))
                self._set(self.drive, 0x6041, 0, SW[self.state])
        elif index == 0x6060:
            self._set(self.drive, 0x6061, 0, int.from_bytes(data, "little", signed=True))

    # -- PDOs ---------------------------------------------------------------------------------
    def _pdos(self, node: canopen.LocalNode, base: int) -> list[tuple[int, list[int]]]:
        """(COB-ID, mapping entries) of the valid PDOs of ``node`` (0x1400 RPDOs, 0x1800)."""
        out = []
        for comm in range(base, base + 0x200):
            if comm not in node.object_dictionary:
                continue
            cob = self._get(node, comm, 1)
            if cob & 0x80000000:
                continue
            count = self._get(node, comm + 0x200, 0)
            out.append((cob & 0x7FF, [self._get(node, comm + 0x200, s) for s in
                                      range(1, count + 1)]))  # fmt: skip
        return out

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self.syncs += 1
        self.counter = data[0] if data else self.counter % 240 + 1
        enabled = self.state == "operation enabled"
        target = self._get(self.drive, 0x60FF, 0) if enabled else 0
        self._set(self.drive, 0x606C, 0, target)
        self._set(self.drive, 0x606B, 0, target)
        if 0x2103 in self.sensor.object_dictionary:
            self._set(self.sensor, 0x2103, 0, self.counter)
        for node in (self.sensor, self.drive):
            if node.nmt.state != "OPERATIONAL":
                continue
            for cob, mapping in self._pdos(node, 0x1800):
                payload = b"".join(
                    node.get_data(e >> 16, (e >> 8) & 0xFF)[: (e & 0xFF) // 8] for e in mapping
                )
                self.network.send_message(cob, payload)

    def on_frame(self, msg: Any) -> None:
        """An RPDO of the drive: unpacked into the objects its mapping names."""
        if self.drive.nmt.state != "OPERATIONAL" or msg.arbitration_id & 0x780 == 0x580:
            return
        for cob, mapping in self._pdos(self.drive, 0x1400):
            if msg.arbitration_id != cob:
                continue
            data, pos = bytes(msg.data), 0
            for e in mapping:
                n = (e & 0xFF) // 8
                chunk = data[pos : pos + n]
                pos += n
                if len(chunk) == n:
                    self.drive.set_data(e >> 16, (e >> 8) & 0xFF, chunk, check_writable=True)


class _Rx(can.Listener):
    """A python-can listener on the network's notifier: every frame to :meth:`on_frame`."""

    def __init__(self, standin: StandInDrive) -> None:
        self.standin = standin

    def on_message_received(self, msg: Any) -> None:
        if not msg.is_error_frame and not msg.is_remote_frame:
            self.standin.on_frame(msg)


__all__ = ["SW", "StandInDrive"]
