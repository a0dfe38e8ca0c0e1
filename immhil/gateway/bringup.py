"""The gateway: bring-up of the drive over CANopen and its cyclic run on the bus.

Two python-can bus instances are opened on the same channel (docs/design.md sections 1-3):

* the service bus, owned by a :class:`canopen.Network` (its notifier thread): boot-up and
  heartbeat, NMT, SDO for identity, limits, cycle time, mode of operation, the CiA 402 state
  machine and the emulated screw start position;
* the cyclic bus, owned by the loop thread alone: SYNC out, TPDOs in, RPDO out. No notifier
  thread sits between a TPDO and the controller.

The frame log is a third listener of its own (a tap,
:func:`~immhil.gateway.session.open_frame_tap`) that sees what both buses send and receive, in
bus order.

:class:`Gateway` does the bring-up here (the shut-down is the
:class:`~immhil.gateway.session.Session`'s); the 1 kHz loop of one injection
cycle is :class:`~immhil.gateway.loop.CyclicLoop` (:meth:`Gateway.run`), the logs its writer
thread :class:`~immhil.gateway.runlog.RunLogger`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import can

from immhil.bus.cia402 import (
    CONTROLWORD_DISABLE_VOLTAGE,
    CONTROLWORD_ENABLE_OPERATION,
    CONTROLWORD_FAULT_RESET,
    CONTROLWORD_SHUTDOWN,
    CONTROLWORD_SWITCH_ON,
    STATUSWORD_FAULT,
    STATUSWORD_STATE_BITS,
    DriveState,
)
from immhil.bus.codec import GATEWAY_SYNC_OVERFLOW, FrameCodec
from immhil.bus.eds import PdoLayout, default_devices_dir, load_device
from immhil.bus.sdo import sdo_read, sdo_write, sdo_write_verify
from immhil.errors import DriveFault
from immhil.gateway.loop import Clock, CyclicLoop, LoopOptions, LoopResult
from immhil.gateway.runlog import RunLogger
from immhil.gateway.safety import SafetyMonitor
from immhil.units import UM

if TYPE_CHECKING:
    from canopen import RemoteNode

    from immhil.bus.target import Target
    from immhil.config import MachineParams, ScenarioParams
    from immhil.control.controller import Controller
    from immhil.signals import StopRequest

log = logging.getLogger(__name__)

FRAME_PDOS: tuple[tuple[str, str, str], ...] = (
    ("setpoint", "drive", "RPDO1"),
    ("drive_tpdo1", "drive", "TPDO1"),
    ("drive_tpdo2", "drive", "TPDO2"),
    ("sensor", "sensor", "TPDO1"),
)
"""Per cyclic frame of the codec: the device and the PDO that carries it."""
ECHO_OBJECTS = frozenset({0x2010, 0x2011, 0x2103})
"""The optional counters of immhil's frames: drive SYNC counter echo 0x2010, setpoint counter
0x2011, sensor SYNC counter echo 0x2103. A target device without one gets a mapping without it."""
PDO_TRANSMISSION_TYPE = 1
"""Transmission type the bring-up writes into every cyclic PDO: synchronous, every SYNC."""
_COB_ID_INVALID = 0x80000000
_COB_ID_NO_RTR = 0x40000000


CSV_SDO_OBJECTS = {0x6040: "controlword", 0x6041: "statusword", 0x6060: "modes of operation",
                   0x6061: "modes of operation display"}  # fmt: skip
"""The CiA 402 objects the bring-up reads and writes by SDO (beyond the mapped ones): mode 9,
cyclic synchronous velocity, and the state machine."""


def missing_objects(
    devices_dir: Path | None = None, drive_node: int = 1, sensor_node: int = 2
) -> list[str]:
    """What the target's EDS files lack for the gateway's frames, one phrase per object.

    A drive immhil can run describes CiA 402 cyclic synchronous velocity: the objects of
    immhil's own mapping (:data:`FRAME_PDOS`: target velocity 0x60FF and controlword in an
    RPDO, statusword, velocity actual 0x606C, torque actual in TPDOs; the sensor's values in
    its TPDO), each PDO-mappable in its direction (:data:`ECHO_OBJECTS` are optional), and
    :data:`CSV_SDO_OBJECTS`. An empty list: the target is supported. ``"drive.eds: 0x60FF
    target velocity (mappable into RPDO1)"``.

    Raises
    ------
    ConfigError
        If an EDS is missing or cannot be read.
    """
    from immhil.bus.eds import PdoMappingError, mapped_entry

    own_dir = default_devices_dir()
    target_dir = own_dir if devices_dir is None else Path(devices_dir)
    missing: list[str] = []
    devices = {}
    for name, node in (("drive", drive_node), ("sensor", sensor_node)):
        path = target_dir / f"{name}.eds"
        if not path.is_file():
            from immhil.errors import ConfigError

            raise ConfigError("device description not found", file=str(path))
        devices[name] = (load_device(own_dir / f"{name}.eds", node), load_device(path, node))
    for _, device, pdo in FRAME_PDOS:
        own, target = devices[device]
        if not any(p.name == pdo for p in (*target.rpdos, *target.tpdos)):
            missing.append(f"{device}.eds: a {pdo}")
            continue
        for entry in own.pdo(pdo).entries:
            if entry.index in ECHO_OBJECTS:
                continue
            try:
                mapped_entry(target.od, pdo[:4], entry.index << 16 | entry.subindex << 8
                             | entry.bits)  # fmt: skip
            except PdoMappingError:
                missing.append(
                    f"{device}.eds: 0x{entry.index:04X} {entry.name} (mappable into {pdo})"
                )
    drive_od = devices["drive"][1].od
    missing += [
        f"drive.eds: 0x{index:04X} {what}"
        for index, what in CSV_SDO_OBJECTS.items()
        if index not in drive_od
    ]
    return missing


def gateway_codec(
    devices_dir: Path | None = None,
    drive_node: int = 1,
    sensor_node: int = 2,
    rated_torque_Nm: float = 220.0,
) -> FrameCodec:
    """The codec of the PDO mapping the gateway writes into a target drive and sensor.

    The mapping is immhil's own (the EDS default mapping of ``devices/drive.eds`` and
    ``devices/sensor.eds``: the frames the loop needs) adapted to the target's description in
    ``devices_dir``: an echo or counter object (:data:`ECHO_OBJECTS`) the target lacks is left
    out (the frame then has no echo: ``FrameLayout.has_echo`` False), the COB-IDs are the
    target's defaults for its node ids, every PDO is synchronous (transmission type 1). The
    SYNC has immhil's counter (0x1019) if the target drive has 0x1019, else none.

    Parameters
    ----------
    devices_dir
        Directory of the target's ``drive.eds`` and ``sensor.eds``; default immhil's own
        (the result is then the codec of the EDS default mapping).
    drive_node, sensor_node
        CANopen node ids of the target.
    rated_torque_Nm
        Motor rated torque the torque fields refer to.

    Raises
    ------
    ConfigError
        If an EDS is missing or invalid, or the target lacks an object a frame needs (all of
    them named in one line: :func:`missing_objects`).
    """
    from immhil.errors import ConfigError

    own_dir = default_devices_dir()
    target_dir = own_dir if devices_dir is None else Path(devices_dir)
    if target_dir != own_dir:
        missing = missing_objects(target_dir, drive_node, sensor_node)
        if missing:
            raise ConfigError(
                "not a drive immhil can run (CiA 402 cyclic synchronous velocity with "
                "immhil's frames): lacks " + "; ".join(missing),
                file=str(target_dir),
            )
    own, target = {}, {}
    for name, node in (("drive", drive_node), ("sensor", sensor_node)):
        path = target_dir / f"{name}.eds"
        if not path.is_file():
            raise ConfigError("device description not found", file=str(path))
        own[name] = load_device(own_dir / f"{name}.eds", node)
        target[name] = own[name] if target_dir == own_dir else load_device(path, node)
    layouts = {}
    for frame, device, pdo in FRAME_PDOS:
        od = target[device].od
        mapping = tuple(
            e for e in own[device].pdo(pdo).mapping if e >> 16 not in ECHO_OBJECTS or e >> 16 in od
        )
        layouts[frame] = target[device].layout(
            pdo, mapping, transmission_type=PDO_TRANSMISSION_TYPE
        )
    drive = target["drive"]
    overflow = GATEWAY_SYNC_OVERFLOW if 0x1019 in drive.od else 0
    sync_cob_id = own["drive"].sync_cob_id if drive.sync_cob_id is None else drive.sync_cob_id
    if sync_cob_id is None:
        raise ConfigError(
            "the drive EDS has no 0x1005 COB-ID SYNC", file=str(own_dir / "drive.eds")
        )
    return FrameCodec.from_layouts(
        layouts,
        sync_cob_id=sync_cob_id,
        sync_overflow=overflow,
        rated_torque_Nm=rated_torque_Nm,
        where=drive.name,
        file=str(drive.path),
    )


def pdo_objects(pdo: PdoLayout) -> tuple[int, int]:
    """The communication and the mapping parameter index of ``pdo`` (0x1400/0x1600, ...)."""
    comm = (0x1400 if pdo.kind == "RPDO" else 0x1800) + pdo.number - 1
    return comm, comm + 0x200


def write_pdo(
    node: RemoteNode, pdo: PdoLayout, eds: Path | None = None
) -> dict[str, int | list[int]]:
    """Write ``pdo`` into ``node`` by the CiA 301 procedure and read it back (``eds``: the
    node's EDS, named in the error).

    COB-ID with bit 31 (not valid), transmission type, mapping count 0, the entries, the
    count, the COB-ID valid (bit 30, RTR, as the node had it). Returns what was read back
    (``cob_id``, ``transmission_type``, ``mapping``).

    Raises
    ------
    DriveFault
        On an SDO abort or timeout, or if the node reads back anything else.
    """
    comm, mapi = pdo_objects(pdo)
    rtr = sdo_read(node, comm, 1) & _COB_ID_NO_RTR
    cob = rtr | pdo.cob_id
    sdo_write(node, comm, 1, cob | _COB_ID_INVALID, 4)
    sdo_write(node, comm, 2, pdo.transmission_type, 1)
    sdo_write(node, mapi, 0, 0, 1)
    for sub, entry in enumerate(pdo.mapping, start=1):
        sdo_write(node, mapi, sub, entry, 4)
    sdo_write(node, mapi, 0, len(pdo.mapping), 1)
    sdo_write(node, comm, 1, cob, 4)
    count = sdo_read(node, mapi, 0)
    back: dict[str, int | list[int]] = {
        "cob_id": sdo_read(node, comm, 1),
        "transmission_type": sdo_read(node, comm, 2),
        "mapping": [sdo_read(node, mapi, sub) for sub in range(1, count + 1)],
    }
    wrote: dict[str, int | list[int]] = {"cob_id": cob, "transmission_type": pdo.transmission_type,
             "mapping": list(pdo.mapping)}  # fmt: skip
    if back != wrote:
        diff = ", ".join(
            f"{k} {_hex(back[k])} (wrote {_hex(wrote[k])})" for k in wrote if back[k] != wrote[k]
        )
        raise DriveFault(
            f"node {node.id}: {pdo.name} (0x{comm:04X}/0x{mapi:04X}) reads back {diff}"
            + ("" if eds is None else f" (immhil's frames mapped for {eds})")
        )
    return back


def _hex(value: int | list[int]) -> str:
    if isinstance(value, list):
        return "[" + ", ".join(f"0x{v:08X}" for v in value) + "]"
    return f"0x{value:X}"


def write_sync_parameters(node: RemoteNode, codec: FrameCodec, period_us: int) -> dict[str, int]:
    """The SYNC parameters of ``node``, written and read back: 0x1005 (if it differs), 0x1006
    = 0, 0x1019 = the codec's counter overflow (writable only while 0x1006 is 0), 0x1006 =
    ``period_us``. Objects the node's EDS lacks are left alone. Returns what was read back.

    Raises
    ------
    DriveFault
        On an SDO abort or timeout, or a read-back that differs.
    """
    od = node.object_dictionary
    back = {}
    if 0x1005 in od and sdo_read(node, 0x1005) & 0x7FF != codec.sync_id:
        sdo_write_verify(node, 0x1005, 0, codec.sync_id, 4)
    if 0x1019 in od:
        if 0x1006 in od:
            sdo_write(node, 0x1006, 0, 0, 4)
        sdo_write_verify(node, 0x1019, 0, codec.sync_overflow, 1)
        back["sync_overflow"] = codec.sync_overflow
    if 0x1006 in od:
        sdo_write_verify(node, 0x1006, 0, period_us, 4)
        back["cycle_period_us"] = period_us
    return back


class Gateway:
    """The master side: bring-up and the cyclic run; the shut-down is the
    :class:`~immhil.gateway.session.Session`'s (the one module that writes it).

    Parameters
    ----------
    service_bus, cyclic_bus
        Two python-can buses on the target's channel (see the module docstring).
    target
        The drive: its EDS files (the object dictionaries of the remote nodes) and node ids.
    machine
        Machine parameters (limits written to the drive, rated torque of the frames); None
        for a gateway that only talks SDO (:meth:`bring_up` then refuses).
    codec
        Frame codec: the PDO mapping the bring-up writes into the nodes; default
        :func:`gateway_codec` for the target.
    sdo_timeout
        canopen's SDO response timeout of both nodes.
    """

    def __init__(
        self,
        service_bus: can.BusABC,
        cyclic_bus: can.BusABC,
        target: Target,
        machine: MachineParams | None = None,
        codec: FrameCodec | None = None,
        *,
        sdo_timeout: float = 1.0,
    ) -> None:
        import canopen

        self.target = target
        self.machine = machine
        self._codec = codec
        self.cyclic = cyclic_bus
        self.network = canopen.Network(service_bus)
        self.network.connect()
        self.drive = canopen.RemoteNode(target.drive_node, str(target.eds("drive")))
        self.sensor = canopen.RemoteNode(target.sensor_node, str(target.eds("sensor")))
        for node in (self.drive, self.sensor):
            self.network.add_node(node)
            node.sdo.RESPONSE_TIMEOUT = sdo_timeout
        self.identity: dict[str, dict[str, int | str]] = {}
        self.monitor: SafetyMonitor | None = None
        """The supervision of the last :meth:`run` (its trip, counters, events)."""

    @property
    def codec(self) -> FrameCodec:
        """The frame codec of the target (built on first use: it needs the machine)."""
        if self._codec is None:
            t = self.target
            self._codec = gateway_codec(
                t.devices_dir, t.drive_node, t.sensor_node,
                rated_torque_Nm=self._machine().drive.tau_max,
            )  # fmt: skip
        return self._codec

    def _machine(self) -> MachineParams:
        if self.machine is None:
            from immhil.errors import ConfigError

            raise ConfigError("the bring-up and the cycle need a machine", key="machine")
        return self.machine

    # -- bring-up ------------------------------------------------------------------------------
    # the SDO helpers of immhil.bus.sdo, kept as methods for the callers that have a gateway
    @staticmethod
    def _sdo_read(node: RemoteNode, index: int, sub: int = 0) -> int:
        return sdo_read(node, index, sub)

    @staticmethod
    def _sdo_write(
        node: RemoteNode, index: int, sub: int, value: int, size: int, signed: bool = False
    ) -> None:
        sdo_write(node, index, sub, value, size, signed=signed)

    @staticmethod
    def _write_verify(
        node: RemoteNode, index: int, sub: int, value: int, size: int, signed: bool = False
    ) -> None:
        sdo_write_verify(node, index, sub, value, size, signed=signed)

    def statusword(self) -> int:
        """The drive's statusword 0x6041 by SDO."""
        return self._sdo_read(self.drive, 0x6041)

    def _expect_state(self, state: DriveState, timeout: float = 1.0) -> None:
        mask, value = STATUSWORD_STATE_BITS[state]
        t_end = time.monotonic() + timeout
        sw = self.statusword()
        while (sw & mask) != value:
            if time.monotonic() > t_end:
                raise DriveFault(f"drive did not reach '{state.value}' (statusword 0x{sw:04X})")
            time.sleep(0.005)
            sw = self.statusword()

    def wait_for_nodes(
        self, names: Sequence[str] = ("drive", "sensor"), timeout: float = 5.0
    ) -> None:
        """Wait for a boot-up message or heartbeat of the nodes ``names``."""
        for name in names:
            node = getattr(self, name)
            try:
                node.nmt.wait_for_heartbeat(timeout)
            except Exception as err:
                raise DriveFault(
                    f"{name} node {node.id} does not answer (no boot-up or heartbeat within "
                    f"{timeout:g} s)"
                ) from err

    def bring_up(self, timeout: float = 5.0) -> dict:
        """Nodes up, identity read, SYNC parameters and the codec's PDO mapping written and
        read back (:func:`write_sync_parameters`, :func:`write_pdo`), limits and cycle time
        written and verified, CSV mode, NMT operational, CiA 402 stepped to 'operation
        enabled'. Returns what was read (``identity``, ``sync``, ``pdos`` per frame,
        ``rated_torque_mNm``)."""
        machine = self._machine()
        self.wait_for_nodes(timeout=timeout)
        for name, node in (("drive", self.drive), ("sensor", self.sensor)):
            self.identity[name] = {
                "device_type": self._sdo_read(node, 0x1000),
                "vendor_id": self._sdo_read(node, 0x1018, 1),
                "product_code": self._sdo_read(node, 0x1018, 2),
                "revision": self._sdo_read(node, 0x1018, 3),
                "serial": self._sdo_read(node, 0x1018, 4),
            }
        period_us = round(machine.drive.T_s * 1e6)
        nodes = {"drive": self.drive, "sensor": self.sensor}
        sync = {
            name: write_sync_parameters(node, self.codec, period_us)
            for name, node in nodes.items()
        }
        pdos = {}
        for frame, device, _ in FRAME_PDOS:
            pdo = self.codec.layouts[frame].pdo
            assert pdo is not None, "FRAME_PDOS names PDO frames only (not the SYNC)"
            pdos[frame] = write_pdo(nodes[device], pdo, self.target.eds(device))
        from immhil.bus import driveparams

        # limits and cycle time from the machine YAML, written and read back (one table)
        rated_mNm = round(driveparams.download(self.drive, machine).rated_torque_Nm * 1e3)
        self._sdo_write(self.drive, 0x6060, 0, 9, 1, signed=True)  # cyclic synchronous velocity
        if self._sdo_read(self.drive, 0x6061) != 9:
            raise DriveFault("drive does not report cyclic synchronous velocity mode (0x6061)")
        for node in (self.drive, self.sensor):
            node.nmt.state = "OPERATIONAL"
        self.enable()
        return {
            "identity": self.identity,
            "sync": sync,
            "pdos": pdos,
            "rated_torque_mNm": rated_mNm,
        }

    def fault_reset(self) -> None:
        """CiA 402 fault reset: 'disable voltage' (bit 7 low), then the rising edge of
        controlword bit 7 (transition 15, to 'switch on disabled')."""
        self._sdo_write(self.drive, 0x6040, 0, CONTROLWORD_DISABLE_VOLTAGE, 2)
        self._sdo_write(self.drive, 0x6040, 0, CONTROLWORD_FAULT_RESET, 2)

    def enable(self) -> None:
        """CiA 402: fault reset if needed, then shutdown, switch on, enable operation."""
        sw = self.statusword()
        if sw & STATUSWORD_FAULT:
            self.fault_reset()
        self._sdo_write(self.drive, 0x6040, 0, CONTROLWORD_SHUTDOWN, 2)  # transition 2
        self._expect_state(DriveState.READY_TO_SWITCH_ON)
        self._sdo_write(self.drive, 0x6040, 0, CONTROLWORD_SWITCH_ON, 2)  # transition 3
        self._expect_state(DriveState.SWITCHED_ON)
        self._sdo_write(self.drive, 0x6040, 0, CONTROLWORD_ENABLE_OPERATION, 2)  # transition 4
        self._expect_state(DriveState.OPERATION_ENABLED)

    def heartbeat_age(self, node: str = "drive") -> float | None:
        """Seconds since the last heartbeat (or boot-up) of ``"drive"`` or ``"sensor"``, by
        the frames' timestamps; None if none was seen. A node silent for longer than a few
        heartbeat periods is gone: an SDO to it would only time out."""
        stamp = getattr(getattr(self, node).nmt, "timestamp", None)
        return None if stamp is None else max(0.0, time.time() - stamp)

    def set_start_position(self, x_start: float) -> None:
        """Emulated dosing stroke: 0x2200 (um) on the fake inverter starts a new cycle."""
        self._write_verify(self.drive, 0x2200, 0, int(round(x_start / UM)), 4, signed=True)

    def close(self) -> None:
        """Disconnect the service network (the caller owns and shuts down the buses)."""
        try:
            self.network.disconnect()
        except Exception:  # pragma: no cover - best effort on the way out
            log.debug("network disconnect failed", exc_info=True)

    # -- the cyclic phase ----------------------------------------------------------------------
    def run(
        self,
        scenario: ScenarioParams,
        controller: Controller,
        options: LoopOptions | None = None,
        *,
        clock: Clock | None = None,
        logger: RunLogger | None = None,
        stop: StopRequest | None = None,
        progress: Callable[[int, int], None] | None = None,
    ) -> LoopResult:
        """Run one injection cycle (filling and packing) of ``scenario`` with ``controller``.

        The drive must be enabled and the controller warmed up (``controller.warm_up()``,
        before the bring-up). The emulated screw start position is written by SDO, then
        :class:`~immhil.gateway.loop.CyclicLoop` runs the cycle on the cyclic bus with the
        :class:`~immhil.gateway.loop.LoopOptions` ``options``; its supervision is
        :attr:`monitor` from here on (a trip ends the cycle with a quick stop). Returns the
        :class:`~immhil.gateway.loop.LoopResult`: metrics (docs/design.md section 5), stats,
        the run record and the safety summary.
        """
        self.set_start_position(scenario.x_start)
        loop = CyclicLoop(
            self.cyclic, self.codec, self._machine(), scenario, controller, options,
            drive_node=self.target.drive_node, sensor_node=self.target.sensor_node,
            clock=clock, logger=logger, stop=stop,
        )  # fmt: skip
        self.monitor = loop.monitor
        return loop.run(progress)


__all__ = [
    "CSV_SDO_OBJECTS",
    "ECHO_OBJECTS",
    "FRAME_PDOS",
    "PDO_TRANSMISSION_TYPE",
    "Gateway",
    "gateway_codec",
    "missing_objects",
    "pdo_objects",
    "write_pdo",
    "write_sync_parameters",
]
