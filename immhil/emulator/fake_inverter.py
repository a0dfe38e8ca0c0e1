"""The fake inverter: a CANopen slave process that emulates drive, sensor interface and plant.

One process plays two CANopen nodes on one bus (docs/design.md sections 1-3): the servo drive of
the pump motor (CiA 402, cyclic synchronous velocity, default node 1) and the sensor interface
of the injection unit (default node 2). Behind them runs the injection unit itself
(:class:`~immhil.emulator.sync.DriveEmulation`: delay line, speed PI and limits, complete plant
model, mold, seeded sensor noise), the same object the offline simulation uses, so the bus
adds transport, never behaviour.

Per node: python-canopen's :class:`canopen.LocalNode` with the EDS object dictionary
(``devices/drive.eds``, ``devices/sensor.eds``) is the SDO server (expedited and segmented)
and the EMCY producer, and its NMT slave produces boot-up and heartbeat (0x1017, writable);
the heartbeat frames are sent from the fake inverter's receive loop, not from python-can
threads (:class:`_LoopNetwork`).
The NMT state machine itself is :class:`immhil.bus.cia402.NmtStateMachine` (canopen's lacks the
resets and the service gating, see :mod:`immhil.bus.cia402`): SDO in PRE-OPERATIONAL and
OPERATIONAL, PDOs only in OPERATIONAL, EMCY not in STOPPED.

One SYNC (0x080, counter 1..0x1019), in the order of docs/design.md section 2: the plant advances
on every SYNC whatever the NMT and CiA 402 states (torque off when the power stage is off), so
physics stays continuous; :meth:`DriveEmulation.sync` advances, samples and encodes, then
latches the pending setpoint; the three TPDOs (0x181, 0x281, 0x182) go out at once, each only
if its node is OPERATIONAL. An RPDO (0x201) is taken only in OPERATIONAL: its controlword
drives the CiA 402 state machine at once, its target velocity reaches the delay line (latched
at the next SYNC) only in OPERATION_ENABLED. Between two SYNCs no plant time passes, so
applying the controlword on receipt instead of at the next SYNC changes nothing physical.

Objects with behaviour (drive node)
-----------------------------------

======================  ===================================================================
0x6040 controlword      SDO write or RPDO: CiA 402 commands; read gives the last word
0x6041 statusword       state bits 0-6, bit 4 voltage enabled, bit 7 warning (a malformed
                        SYNC or RPDO since the last good one), bit 9 remote, bit 12 (drive
                        follows the target velocity) in OPERATION_ENABLED
0x6060 / 0x6061         modes of operation: only 9 (cyclic synchronous velocity); any other
                        value aborts with 0x06090030; 0x6061 mirrors it
0x6072 max torque       per mille of 0x6076; torque limit = 0x6072 * 0x6076 (starts at the
                        machine's ``tau_max``)
0x6076 rated torque     mNm; torque fields (0x6077, TPDO2) scale with it, so a write rebuilds
                        the frame codec (a gateway must use the same rated torque)
0x6080 max motor speed  rpm, the drive's speed limit ``n_max``
0x60C2 interp. period   value * 10^index s: the plant time of one SYNC (``T_s``)
0x2200 screw start      um: starts a new injection cycle (fresh emulation at ``x_start``,
                        noise re-seeded), see :meth:`FakeInverter.start_cycle`
0x2201 accel. limits    rpm/s: slew limits ``dn_min`` < 0 < ``dn_max`` of the reference ramp
0x2202 delay cycles     setpoint delay line ``D``; applies from the next cycle start (0x2200)
                        or when the power stage is switched off
0x606B/606C/6077       read: demand speed, speed, torque of the last sample
0x60FF target velocity  SDO write in OPERATION_ENABLED is a setpoint like an RPDO's
0x603F / 0x1001         error code and error register of the active fault
======================  ===================================================================

PDO communication and mapping objects, 0x1005 and 0x1019 are fixed by the EDS (the frame
codec is compiled from it): a write that keeps the EDS layout is accepted (so a master's usual
PDO configuration sequence works), the COB-ID "PDO invalid" bit 31 and a mapping count of 0
switch a PDO off and back on; any other value aborts with 0x06090030.

CiA 402 choices
---------------

- Quick stop option code (0x605A) 2: slow down on the quick stop ramp (the drive's slew
  limits ``dn_min``/``dn_max``; :meth:`InjectionUnit.quick_stop`), then transition 12 to
  SWITCH_ON_DISABLED once ``|n_p|`` and the ramped reference are below ``standstill_rpm``.
  Transition 16 is therefore not available (it needs option codes 5..8).
- Fault reaction option code (0x605E) 2: quick stop ramp, then torque off (transition 14).
- Shutdown, disable operation and disable voltage (0x605B, 0x605C option code 0): torque off
  at once, the pump coasts.
- Abort connection option code (0x6007) 1: the drive node leaving NMT OPERATIONAL while the
  power stage is on is a fault (EMCY 0x8100, cause 0x02). A drive that keeps running at the
  last setpoint with nobody commanding it would be unsafe.
- 0x60FF is held across state changes, as on a real drive: enabling again without sending a
  new target makes the drive follow the last one (after the delay line).

SYNC loss and EMCY codes
------------------------

While the power stage is on (OPERATION_ENABLED, QUICK_STOP_ACTIVE) and no SYNC arrived for
``sync_timeout_ms`` since the last one, the drive faults: transition 13, EMCY, error register,
then the fault reaction. The watchdog is armed by the first SYNC after entering
OPERATION_ENABLED, not by the enable itself: a gateway enables the drive during bring-up by
SDO and starts the SYNC only when the cycle starts (controller warm-up and the 0x2200 dosing
stroke come in between), and a SYNC that never ran cannot be lost (CANopenNode, too, monitors
the SYNC only once one has been received). Once armed, stopping the SYNC while enabled is a
fault: a gateway pausing between cycles disables operation first (or keeps the SYNC running).
The check runs in the receive loop at least every ``poll_s`` (the receive timeout), so it does
not depend on any frame arriving. With no SYNC the plant cannot advance on SYNCs, so the fault
reaction runs on the drive's own clock: the plant is stepped by ``T_s`` with the quick stop
reference until standstill (at most ``fault_reaction_max_s`` of plant time; the recorded rows
of these steps have SYNC counter 0), then the torque is switched off (transition 14, FAULT).
A fault reset (rising edge of controlword bit 7) returns to SWITCH_ON_DISABLED (15), clears
0x1001/0x603F and sends the EMCY "error reset" (code 0x0000).

==========  ==========================================================================
EMCY code   meaning (error register 0x1001 = 0x11: generic + communication)
==========  ==========================================================================
0x8700      SYNC lost (CiA 402 error code "sync controller": the drive lost the SYNC it
            synchronises to). CiA 301 has no dedicated "SYNC timeout" code; CANopenNode
            uses the generic 0x8100 for it. 0x8700 tells the gateway more.
0x8100      communication, generic: NMT left OPERATIONAL while the power stage was on
0x8210      PDO not processed due to length error (RPDO 0x201 of the wrong length); event
            only, no fault, sent once until a good RPDO arrives
0x8240      unexpected SYNC data length (no counter or counter out of 1..0x1019); event
            only, sent once until a good SYNC arrives
0x0000      error reset (after a fault reset)
==========  ==========================================================================

Manufacturer-specific EMCY bytes 3..7: cause (0x01 SYNC timeout, 0x02 NMT left OPERATIONAL,
0x03 RPDO length, 0x04 SYNC length), milliseconds since the last SYNC (u16, saturated), the
last SYNC counter, 0.

Cycles and noise seeds
----------------------

Writing 0x2200 starts an injection cycle: a fresh :class:`DriveEmulation` at ``x_start`` with
noise seed ``seed + i`` for the ``i``-th cycle started (``i = 0`` first), so cycle 0 of a HIL
run reproduces ``immhil sim --seed S`` (which creates ``DriveEmulation(seed=S)``) frame for
frame. The drive limits written by SDO carry over; the power stage follows the CiA 402 state.
For bit-exact reproduction no SYNC may run between the 0x2200 write and the cycle's first
SYNC while the power stage is off (SYNCs advance the plant).

Recording
---------

With ``record_path`` the true plant states are written to a CSV file per SYNC (and per fault
reaction step): :data:`RECORD_COLUMNS`. ``k`` is :attr:`DriveEmulation.k` (the SYNC number in
the cycle, 1-based, the numbering of :attr:`DriveEmulation.latched_cycles`; ``immhil sim``'s
row ``k`` is this ``k - 1``), ``t_s`` the plant time since the cycle start; ``latched`` is 1 at
the SYNC at which a new setpoint was latched, with its value and its setpoint counter 0x2011.
The file is flushed every 100 rows and closed by :meth:`FakeInverter.close`.

Command line::

    python -m immhil.emulator.fake_inverter --bus local --machine default --mold plate \\
        [--channel C] [--delay-cycles 2] [--seed N | --no-noise] [--record FILE]

runs until SIGINT or SIGTERM (exit status 0, bus shut down); see :func:`add_arguments` and
:func:`run_fake_inverter`.
"""

from __future__ import annotations

import argparse
import csv
import enum
import logging
import math
import os
import signal
import struct
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

import can
from canopen import LocalNode, Network
from canopen.objectdictionary import ODVariable
from canopen.sdo import SdoAbortedError

from immhil.bus.cia402 import (
    Cia402StateMachine,
    DriveState,
    NmtCommand,
    NmtReset,
    NmtService,
    NmtState,
    NmtStateMachine,
    Transition,
    encode_statusword,
)
from immhil.bus.codec import DriveFrames, FrameCodec, default_devices_dir
from immhil.bus.driveparams import period_to_60c2 as _period_to_60c2
from immhil.emulator.faults import Event, FaultInjector
from immhil.emulator.sync import DriveEmulation
from immhil.errors import BusError, ConfigError, FrameError, ImmHilError
from immhil.plant.drive import D_DN_MAX, D_DN_MIN, D_N_MAX, D_T_S, D_TAU_MAX
from immhil.units import BAR, CM3, MM, RPM, UM

__all__ = [
    "EMCY_COMMUNICATION",
    "EMCY_PDO_LENGTH",
    "EMCY_SYNC_LENGTH",
    "EMCY_SYNC_LOST",
    "ERROR_REGISTER_COMMUNICATION",
    "ERROR_REGISTER_GENERIC",
    "RECORD_COLUMNS",
    "EmcyCause",
    "FakeInverter",
    "InverterCounters",
    "add_arguments",
    "main",
    "run_fake_inverter",
]

logger = logging.getLogger(__name__)

EMCY_SYNC_LOST = 0x8700
"""EMCY code of the SYNC-loss fault (CiA 402 "sync controller")."""
EMCY_COMMUNICATION = 0x8100
"""EMCY code "communication, generic" (NMT left OPERATIONAL while the power stage was on)."""
EMCY_PDO_LENGTH = 0x8210
"""EMCY code "PDO not processed due to length error" (CiA 301)."""
EMCY_SYNC_LENGTH = 0x8240
"""EMCY code "unexpected SYNC data length" (CiA 301)."""
ERROR_REGISTER_GENERIC = 0x01
"""0x1001 bit 0: generic error."""
ERROR_REGISTER_COMMUNICATION = 0x10
"""0x1001 bit 4: communication error."""

RECORD_COLUMNS: tuple[str, ...] = (
    "cycle", "k", "t_s", "sync_counter", "statusword",
    "x_s_mm", "v_s_mm_s", "p_ac_bar", "p_h_bar", "n_p_rpm", "q_no_cm3_s", "tau_el_Nm",
    "n_active_rpm", "latched", "n_latched_rpm", "setpoint_counter",
)  # fmt: skip
"""Columns of the record CSV (true plant states; ``n_active_rpm`` is the setpoint the drive
followed during the step that ended at this row)."""

# SDO abort codes (CiA 301)
_ABORT_RANGE = 0x06090030
_ABORT_TOO_HIGH = 0x06090031
_ABORT_TOO_LOW = 0x06090032
_ABORT_GENERAL = 0x08000000

_MODE_CSV = 9
_FLUSH_ROWS = 100
_MAX_DELAY_CYCLES = 1000

_NMT_CODES = {
    NmtState.OPERATIONAL: int(NmtCommand.START_REMOTE_NODE),
    NmtState.STOPPED: int(NmtCommand.STOP_REMOTE_NODE),
    NmtState.PRE_OPERATIONAL: int(NmtCommand.ENTER_PRE_OPERATIONAL),
}


class EmcyCause(enum.IntEnum):
    """Manufacturer-specific cause byte (EMCY byte 3) of the fake inverter's EMCYs."""

    SYNC_TIMEOUT = 0x01
    LEFT_OPERATIONAL = 0x02
    RPDO_LENGTH = 0x03
    SYNC_LENGTH = 0x04
    INJECTED = 0x05  # a fault of the --faults plan


_CAUSE_CODES = {
    EmcyCause.SYNC_TIMEOUT: EMCY_SYNC_LOST,
    EmcyCause.LEFT_OPERATIONAL: EMCY_COMMUNICATION,
    EmcyCause.RPDO_LENGTH: EMCY_PDO_LENGTH,
    EmcyCause.SYNC_LENGTH: EMCY_SYNC_LENGTH,
    EmcyCause.INJECTED: 0x2310,  # replaced by the plan's emcy_code
}


@dataclass
class InverterCounters:
    """What the fake inverter has seen and done (for logs, tests and the exit summary)."""

    syncs: int = 0
    bad_syncs: int = 0
    rpdos: int = 0
    rpdos_ignored: int = 0
    """RPDOs not passed to the delay line: node not OPERATIONAL, PDO off, or the drive not in
    OPERATION_ENABLED (the controlword still acts in the last case)."""
    bad_rpdos: int = 0
    tpdos: int = 0
    tx_errors: int = 0
    sdo_dropped: int = 0
    """SDO requests dropped because the node was STOPPED."""
    faults: int = 0
    cycles: int = 0
    """Injection cycles started by 0x2200 writes."""
    fault_reaction_steps: int = 0
    """Plant steps taken on the drive's own clock during SYNC-less fault reactions."""


def _abort(code: int, what: str) -> SdoAbortedError:
    logger.info("SDO abort 0x%08X: %s", code, what)
    return SdoAbortedError(code)


class _Recorder:
    """The record CSV (see :data:`RECORD_COLUMNS`), flushed every 100 rows."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = self.path.open("w", newline="", encoding="utf-8")
        except OSError as err:
            raise ConfigError(f"cannot open the record file: {err}", file=str(path)) from err
        self._writer = csv.writer(self._file)
        self._writer.writerow(RECORD_COLUMNS)
        self._rows = 0

    def row(self, values: Sequence[object]) -> None:
        self._writer.writerow(values)
        self._rows += 1
        if self._rows % _FLUSH_ROWS == 0:
            self._file.flush()

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            self._file.close()


class _PeriodicFrame:
    """A periodic frame (the heartbeat) sent from the fake inverter's receive loop.

    Has the interface of :class:`canopen.network.PeriodicMessageTask` that canopen's NMT
    slave uses (``update``, ``stop``).
    """

    def __init__(
        self, network: _LoopNetwork, can_id: int, data: bytes, period: float, now: float
    ) -> None:
        self.network = network
        self.can_id = can_id
        self.data = bytes(data)
        self.period = float(period)
        self.due = now  # the first frame goes out at once, as python-can's tasks do

    def update(self, data: bytes) -> None:
        self.data = bytes(data)

    def stop(self) -> None:
        self.network.remove_periodic(self)


class _LoopNetwork(Network):
    """A canopen network whose periodic frames are sent by the owner's loop, not by threads.

    python-can's thread-based cyclic tasks are not joined on ``stop()``: a heartbeat thread
    could still be inside ``bus.send`` when the bus shuts down. Sending the heartbeat from
    the fake inverter's own receive loop (:meth:`run_periodic`, called at least every
    ``poll_s``) avoids that, needs no thread, and follows the injected clock.
    """

    def __init__(self, bus: can.BusABC, clock: Callable[[], float]) -> None:
        super().__init__(bus)
        self._clock = clock
        self._periodic: list[_PeriodicFrame] = []
        self.tx_errors = 0

    def send_periodic(  # type: ignore[override]
        self, can_id: int, data: bytes, period: float, remote: bool = False
    ) -> _PeriodicFrame:
        task = _PeriodicFrame(self, can_id, data, period, self._clock())
        self._periodic.append(task)
        return task

    def remove_periodic(self, task: _PeriodicFrame) -> None:
        if task in self._periodic:
            self._periodic.remove(task)

    def run_periodic(self, now: float) -> None:
        """Send the periodic frames that are due at ``now``."""
        for task in self._periodic:
            if now >= task.due:
                task.due += task.period
                if task.due <= now:  # after a stall: no burst, start again from now
                    task.due = now + task.period
                try:
                    self.send_message(task.can_id, task.data)
                except can.CanError:
                    self.tx_errors += 1
                    if self.tx_errors == 1:
                        logger.warning("periodic frame 0x%03X not sent", task.can_id)


class _Pdo:
    """Communication and mapping parameters of one PDO as the EDS fixes them."""

    def __init__(self, od: Any, comm_index: int, map_index: int) -> None:
        self.comm_index = comm_index
        self.map_index = map_index
        comm = od[comm_index]
        mapping = od[map_index]
        self.comm_defaults = {sub: int(comm[sub].default) for sub in comm.subindices}
        self.map_defaults = {sub: int(mapping[sub].default) for sub in mapping.subindices}
        self.cob_id = self.comm_defaults[1] & 0x7FF
        self.valid = not self.comm_defaults[1] & 0x80000000
        self.mapped = self.map_defaults[0] != 0

    @property
    def active(self) -> bool:
        return self.valid and self.mapped

    def reset(self) -> None:
        self.valid = not self.comm_defaults[1] & 0x80000000
        self.mapped = self.map_defaults[0] != 0

    def check_write(self, index: int, subindex: int, value: int) -> None:
        """Validate a write to the PDO's objects and apply the valid/mapped flags."""
        if index == self.comm_index:
            default = self.comm_defaults.get(subindex)
            if subindex == 1:
                # bits 0-29: COB-ID and frame format fixed; bit 30 (RTR) may differ
                if value & 0x3FFFFFFF != default & 0x3FFFFFFF:
                    raise _abort(_ABORT_RANGE, f"0x{index:04X}sub1: COB-ID is fixed by the EDS")
                self.valid = not value & 0x80000000
                return
            if value != default:
                raise _abort(_ABORT_RANGE, f"0x{index:04X}sub{subindex}: fixed by the EDS")
            return
        default = self.map_defaults.get(subindex)
        if subindex == 0:
            if value not in (0, default):
                raise _abort(_ABORT_RANGE, f"0x{index:04X}sub0: mapping is fixed by the EDS")
            self.mapped = value != 0
            return
        if value != default:
            raise _abort(_ABORT_RANGE, f"0x{index:04X}sub{subindex}: mapping fixed by the EDS")


class _Slave:
    """One CANopen node: canopen LocalNode (SDO server, EMCY, heartbeat) + NMT state machine."""

    def __init__(self, network: _LoopNetwork, node_id: int, eds: Path, name: str) -> None:
        if not 1 <= node_id <= 127:
            raise ConfigError("CANopen node ids are 1..127", key=f"{name}_node", value=node_id)
        if not eds.is_file():
            raise ConfigError("device description not found", file=str(eds))
        self.name = name
        self.node_id = node_id
        try:
            self.local = LocalNode(node_id, str(eds))
        except Exception as err:  # canopen raises plain exceptions for a broken EDS
            raise ConfigError(f"cannot load the object dictionary: {err}", file=str(eds)) from err
        network.add_node(self.local)
        # NMT commands are dispatched by the fake inverter (immhil.bus.cia402.NmtStateMachine)
        network.unsubscribe(0, self.local.nmt.on_command)
        self.od = self.local.object_dictionary
        self.nmt = NmtStateMachine()
        self.sdo_rx_id = self.local.sdo.rx_cobid
        self.error_register = 0
        self.pdos: dict[int, _Pdo] = {}
        for comm in (*range(0x1400, 0x1600), *range(0x1800, 0x1A00)):
            if comm in self.od and comm + 0x200 in self.od:
                self.pdos[comm] = _Pdo(self.od, comm, comm + 0x200)
        self.fixed = {
            index: int(self.od[index].default) for index in (0x1005, 0x1019) if index in self.od
        }

    def pdo_by_object(self, index: int) -> _Pdo | None:
        """The PDO whose communication or mapping object ``index`` is."""
        comm = index - 0x200 if 0x1600 <= index < 0x1800 or 0x1A00 <= index < 0x1C00 else index
        return self.pdos.get(comm)

    def store(self, index: int, subindex: int, value: int) -> None:
        """Put a value into the node's data store (as if written by SDO, no callbacks)."""
        obj = self.od[index]
        if not isinstance(obj, ODVariable):
            obj = obj[subindex]
        self.local.data_store.setdefault(index, {})[subindex] = obj.encode_raw(value)

    def boot(self) -> None:
        """Initialisation done: boot-up message, PRE-OPERATIONAL, heartbeat per 0x1017."""
        nmt = self.local.nmt
        nmt.send_command(int(NmtCommand.RESET_NODE))  # canopen: state 0 + boot-up message
        self.nmt.boot()
        nmt.send_command(int(NmtCommand.ENTER_PRE_OPERATIONAL))  # starts the heartbeat

    def enter(self, state: NmtState) -> None:
        """Mirror a (non-reset) NMT state change into canopen's heartbeat producer."""
        self.local.nmt.send_command(_NMT_CODES[state])

    def reset(self, kind: NmtReset) -> None:
        """Reset the application and/or communication area of the data store."""
        store = self.local.data_store
        if kind is NmtReset.APPLICATION:
            store.clear()
        else:
            for index in [i for i in store if 0x1000 <= i < 0x2000]:
                del store[index]
        for pdo in self.pdos.values():
            pdo.reset()

    def allows(self, service: NmtService) -> bool:
        return self.nmt.allows(service)

    def emcy(self, code: int, register: int, data: bytes) -> bool:
        """Send an EMCY if the NMT state allows it; True if sent."""
        if not self.nmt.allows(NmtService.EMCY):
            return False
        try:
            self.local.emcy.send(code, register, data)
        except can.CanError:
            logger.warning("%s node %d: EMCY 0x%04X not sent", self.name, self.node_id, code)
            return False
        return True

    def stop(self) -> None:
        self.local.nmt.stop_heartbeat()


class FakeInverter:
    """Servo drive, sensor interface and injection unit as two CANopen slaves on one bus.

    Parameters
    ----------
    bus
        The open python-can bus (the caller shuts it down).
    machine, mold
        :class:`immhil.config.MachineParams` and :class:`immhil.config.MoldParams`.
    codec
        The frame codec; default compiled from the EDS files with the machine's ``tau_max``
        as rated torque (as ``immhil sim`` does).
    drive_node, sensor_node
        CANopen node ids.
    delay_cycles
        Setpoint delay line length ``D``; default the machine's.
    seed
        Noise seed of cycle 0 (cycle ``i`` uses ``seed + i``); None: noise free.
    sync_timeout_ms
        SYNC watchdog while the power stage is on [ms]; None disables it.
    record_path
        CSV file for the true plant states (see the module docstring), or None.
    devices_dir
        Directory of ``drive.eds`` and ``sensor.eds``; default ``devices/``.
    clock
        Monotonic clock [s] for the watchdog (injectable for tests).
    standstill_rpm
        Speed below which a quick stop or fault reaction has stopped the pump [rpm].
    fault_reaction_max_s
        Longest fault reaction on the drive's own clock (plant time) [s].
    poll_s
        Receive timeout of :meth:`serve`, the period of the watchdog check without traffic [s];
        0 polls without blocking (a busy loop: only with a CPU of its own, ``--spin``).

    Raises
    ------
    ConfigError
        For invalid arguments or device descriptions.
    """

    def __init__(
        self,
        bus: can.BusABC,
        machine: Any,
        mold: Any,
        *,
        codec: FrameCodec | None = None,
        drive_node: int = 1,
        sensor_node: int = 2,
        delay_cycles: int | None = None,
        seed: int | None = None,
        sync_timeout_ms: float | None = 100.0,
        record_path: str | Path | None = None,
        devices_dir: str | Path | None = None,
        clock: Callable[[], float] = time.monotonic,
        standstill_rpm: float = 10.0,
        fault_reaction_max_s: float = 2.0,
        poll_s: float = 0.005,
        faults: Any = None,
        fault_log: str | Path | None = None,
    ) -> None:
        if drive_node == sensor_node:
            raise ConfigError(
                "drive and sensor interface need different node ids", value=drive_node
            )
        if sync_timeout_ms is not None and not sync_timeout_ms > 0:
            raise ConfigError(
                "must be positive (None disables the watchdog)",
                key="sync_timeout_ms",
                value=sync_timeout_ms,
            )
        if delay_cycles is not None and (
            isinstance(delay_cycles, bool)
            or not isinstance(delay_cycles, int)
            or not 0 <= delay_cycles <= _MAX_DELAY_CYCLES
        ):
            raise ConfigError(
                f"must be an integer 0..{_MAX_DELAY_CYCLES}",
                key="delay_cycles",
                value=delay_cycles,
            )
        if not standstill_rpm > 0 or not fault_reaction_max_s > 0 or not poll_s >= 0:
            raise ConfigError(
                "standstill_rpm and fault_reaction_max_s must be positive, poll_s >= 0",
                value=(standstill_rpm, fault_reaction_max_s, poll_s),
            )
        self.bus = bus
        self.machine = machine
        self.mold = mold
        self.devices_dir = Path(devices_dir) if devices_dir is not None else default_devices_dir()
        if codec is None:
            codec = FrameCodec.from_devices(
                self.devices_dir, drive_node, sensor_node, rated_torque_Nm=machine.drive.tau_max
            )
        if codec.rpdo_id != 0x200 + drive_node or codec.sensor_tpdo_id != 0x180 + sensor_node:
            raise ConfigError(
                "the codec was compiled for other node ids",
                value=(f"RPDO 0x{codec.rpdo_id:03X}", f"sensor TPDO 0x{codec.sensor_tpdo_id:03X}"),
            )
        self.codec = codec
        self.seed = seed
        self.sync_timeout = None if sync_timeout_ms is None else float(sync_timeout_ms) / 1e3
        self.poll_s = float(poll_s)
        # a fault reaction without SYNCs for this long finishes on the drive's own clock
        self._fault_reaction_wait = min(0.1, self.sync_timeout or 0.1)
        self.counters = InverterCounters()
        self._clock = clock
        self._n_stop = float(standstill_rpm) * RPM
        self._fault_reaction_max_s = float(fault_reaction_max_s)
        self._machine_delay = int(machine.drive.delay_cycles)
        self._delay_cycles = self._machine_delay if delay_cycles is None else int(delay_cycles)
        self._default_delay = self._delay_cycles
        self._rated_torque_default = float(codec.rated_torque_Nm)

        self.network = _LoopNetwork(bus, clock)
        self.drive_slave = _Slave(
            self.network, drive_node, self.devices_dir / "drive.eds", "drive"
        )
        self.sensor_slave = _Slave(
            self.network, sensor_node, self.devices_dir / "sensor.eds", "sensor"
        )
        self._slaves = (self.drive_slave, self.sensor_slave)
        self._sdo_slaves = {s.sdo_rx_id: s for s in self._slaves}
        self._sync_overflow = codec.sync_overflow
        self._sync_id = codec.sync_id
        self._rpdo_id = codec.rpdo_id
        self._tpdo1_id = codec.drive_tpdo1_id
        self._tpdo2_id = codec.drive_tpdo2_id
        self._sensor_id = codec.sensor_tpdo_id

        self.sm = Cia402StateMachine(quick_stop_option_code=2)
        self._logged_state = self.sm.state
        self.mode = _MODE_CSV
        self._controlword = 0
        self._statusword = 0
        self._warning = False
        self._error_code = 0
        self._target_n = 0.0
        self._setpoint_counter = 0
        self._sync_counter = 0
        self._last_sync = -math.inf
        self._watch_since = -math.inf
        self._frames: DriveFrames | None = None
        self._pending_sp: tuple[float, int] | None = None
        self._reported: set[EmcyCause] = set()
        self._t = 0.0
        self._cycle = -1
        self._tx_drive1 = self._tx_drive2 = self._tx_sensor = self._rx_setpoint = False

        self._limits_default()
        self.drive = self._new_emulation(self._x_start_default(), seed)
        self._warm_up()

        self.drive_slave.local.add_read_callback(self._drive_read)
        self.drive_slave.local.add_write_callback(self._drive_write)
        self.sensor_slave.local.add_read_callback(self._sensor_read)
        self.sensor_slave.local.add_write_callback(self._sensor_write)
        self._populate(self.drive_slave)

        self._recorder = _Recorder(Path(record_path)) if record_path is not None else None
        self.injector: FaultInjector | None = None
        if faults is not None:
            self.injector = FaultInjector(
                faults, codec, machine.screw.x_max, self._T_s, log_path=fault_log
            )
        self._injected_code = 0
        self._booted = False
        self._closed = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.exception: BaseException | None = None
        """The exception that ended :meth:`serve` in the thread of :meth:`start`, if any."""

    # -- set-up ---------------------------------------------------------------------------------

    def _limits_default(self) -> None:
        d = self.machine.drive
        self._tau_max = float(d.tau_max)
        self._n_max = float(d.n_max)
        self._dn_min = float(d.dn_min)
        self._dn_max = float(d.dn_max)
        self._T_s = float(d.T_s)
        self._rated_mNm = round(self._rated_torque_default * 1000.0)
        self._tau_permille = round(1000.0 * self._tau_max / self._rated_torque_default)

    def _x_start_default(self) -> float:
        return int(self.drive_slave.od[0x2200].default) * UM

    def _populate(self, slave: _Slave) -> None:
        """Initial values of the drive's configurable objects from the machine."""
        slave.store(0x6072, 0, self._tau_permille)
        slave.store(0x6076, 0, self._rated_mNm)
        slave.store(0x6080, 0, round(self._n_max / RPM))
        slave.store(0x2201, 1, round(self._dn_min / RPM))
        slave.store(0x2201, 2, round(self._dn_max / RPM))
        slave.store(0x2202, 0, self._delay_cycles)
        value, index = _period_to_60c2(self._T_s)
        slave.store(0x60C2, 1, value)
        slave.store(0x60C2, 2, index)

    def _new_emulation(self, x_start: float, seed: int | None) -> DriveEmulation:
        drive = DriveEmulation(
            self.machine,
            self.mold,
            self.codec,
            x_start,
            seed=seed,
            delay_cycles=self._delay_cycles,
        )
        self.drive = drive
        drive.p_offset = self._pressure_offset()  # a sensor calibration outlives the cycle
        self._apply_limits()
        self._frames = None
        self._pending_sp = None
        self._t = 0.0
        self._apply_power()
        self._update_statusword()
        return drive

    def _warm_up(self) -> None:
        """Load the compiled plant code now (about 1 s), not at the first SYNC."""
        spare = DriveEmulation(self.machine, self.mold, self.codec, self._x_start_default())
        spare.sync(1)
        _ = spare.unit.q_no

    def _apply_limits(self) -> None:
        unit = self.drive.unit
        DP = unit.DP
        DP[D_TAU_MAX] = self._tau_max
        DP[D_N_MAX] = self._n_max
        DP[D_DN_MIN] = self._dn_min
        DP[D_DN_MAX] = self._dn_max
        DP[D_T_S] = self._T_s
        unit.T_s = self._T_s
        unit.delay_cycles = self._delay_cycles

    def _update_pdo_flags(self) -> None:
        d, s = self.drive_slave, self.sensor_slave
        d_op = d.nmt.state is NmtState.OPERATIONAL
        s_op = s.nmt.state is NmtState.OPERATIONAL
        self._rx_setpoint = d_op and d.pdos[0x1400].active
        self._tx_drive1 = d_op and d.pdos[0x1800].active
        self._tx_drive2 = d_op and d.pdos[0x1801].active
        self._tx_sensor = s_op and s.pdos[0x1800].active

    # -- life cycle -----------------------------------------------------------------------------

    def boot(self) -> None:
        """Power on: CiA 402 transitions 0 and 1, boot-up message and heartbeat per node."""
        if self._booted:
            return
        self._booted = True
        self._enter(self.sm.reset() + self.sm.initialised())
        for slave in self._slaves:
            slave.boot()
        self._update_pdo_flags()
        self.network.run_periodic(self._clock())
        logger.info(
            "fake inverter up: drive node %d, sensor node %d on %s",
            self.drive_slave.node_id,
            self.sensor_slave.node_id,
            getattr(self.bus, "channel_info", self.bus),
        )

    def serve(self, stop: threading.Event | None = None) -> None:
        """Boot if needed, then receive and handle frames until ``stop`` is set.

        Raises
        ------
        BusError
            If the bus fails.
        """
        stop = self._stop if stop is None else stop
        self.boot()
        recv = self.bus.recv
        clock = self._clock
        while not stop.is_set():
            try:
                msg = recv(self.poll_s)
            except can.CanError as err:
                raise BusError(f"fake inverter: receive failed: {err}") from err
            now = clock()
            if msg is not None:
                self.handle(msg, now)
            self.check(now)

    def start(self) -> FakeInverter:
        """Run :meth:`serve` in a daemon thread (for tests and embedding); returns self."""
        if self._thread is not None:
            return self
        self._stop.clear()
        self.boot()

        def run() -> None:
            try:
                self.serve(self._stop)
            except BaseException as err:  # reported by stop()
                self.exception = err
                logger.exception("fake inverter thread failed")

        self._thread = threading.Thread(target=run, name="fake-inverter", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the thread of :meth:`start` (also stops :meth:`serve` called without ``stop``)."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout)
            if thread.is_alive():
                raise BusError("fake inverter thread did not stop")

    def close(self) -> None:
        """Stop the thread and the heartbeats, close the record file (the bus stays open)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.stop()
        finally:
            for slave in self._slaves:
                slave.stop()
            if self._recorder is not None:
                self._recorder.close()
            if self.injector is not None:
                self.injector.close()
            logger.info("fake inverter closed: %s", self.counters)

    def __enter__(self) -> FakeInverter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- state ----------------------------------------------------------------------------------

    @property
    def state(self) -> DriveState:
        """The CiA 402 state of the drive."""
        return self.sm.state

    @property
    def statusword(self) -> int:
        """The drive's statusword 0x6041."""
        return self._statusword

    @property
    def error_register(self) -> int:
        """The drive's error register 0x1001."""
        return self.drive_slave.error_register

    @property
    def error_code(self) -> int:
        """The drive's error code 0x603F (0: no fault)."""
        return self._error_code

    @property
    def cycle(self) -> int:
        """Number of the current injection cycle (-1 before the first 0x2200 write)."""
        return self._cycle

    # -- frames ---------------------------------------------------------------------------------

    def handle(self, msg: can.Message, now: float | None = None) -> None:
        """Handle one received frame (SYNC, RPDO, NMT, SDO; others are ignored)."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        if now is None:
            now = self._clock()
        cob = msg.arbitration_id
        if cob == self._sync_id:
            self._on_sync(msg.data, now)
        elif cob == self._rpdo_id:
            self._on_rpdo(msg.data)
        elif cob == 0:
            self._on_nmt(msg.data)
        else:
            slave = self._sdo_slaves.get(cob)
            if slave is None:
                return
            if not slave.allows(NmtService.SDO):
                self.counters.sdo_dropped += 1
                return
            slave.local.sdo.on_request(cob, msg.data, msg.timestamp)

    def check(self, now: float | None = None) -> None:
        """The SYNC watchdog and the heartbeats; call it often (the receive loop calls it
        after every frame and at least every ``poll_s``)."""
        if now is None:
            now = self._clock()
        self.network.run_periodic(now)
        timeout = self.sync_timeout
        state = self.sm.state
        if timeout is not None and (
            state is DriveState.OPERATION_ENABLED or state is DriveState.QUICK_STOP_ACTIVE
        ):
            # armed by the first SYNC after operation was enabled
            last = self._last_sync
            if last > self._watch_since and now - last > timeout:
                self._fault(EmcyCause.SYNC_TIMEOUT, now)
        elif (
            state is DriveState.FAULT_REACTION_ACTIVE
            and now - max(self._last_sync, self._watch_since) > self._fault_reaction_wait
        ):
            self._fault_reaction_offline()

    def _send(self, cob_id: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=cob_id, is_extended_id=False, data=data))
        except can.CanError:
            self.counters.tx_errors += 1
            if self.counters.tx_errors == 1:
                logger.warning("fake inverter: sending 0x%03X failed", cob_id, exc_info=True)
        else:
            self.counters.tpdos += 1

    def _on_sync(self, data: bytes | bytearray, now: float) -> None:
        if len(data) != 1 or not 1 <= data[0] <= self._sync_overflow:
            self.counters.bad_syncs += 1
            self._event_error(EmcyCause.SYNC_LENGTH)
            return
        counter = data[0]
        self._last_sync = now
        if self._warning:
            self._clear_warning(EmcyCause.SYNC_LENGTH)
        drive = self.drive
        recorder = self._recorder
        n_active = 0.0
        latches = 0
        if recorder is not None:
            n_active = drive.unit.active_setpoint
            latches = len(drive.latched_cycles)
        frames = drive.sync(counter)
        self._frames = frames
        self._sync_counter = counter
        self._t += self._T_s
        self.counters.syncs += 1
        if self.injector is not None and self._cycle >= 0:
            self._send_injected(frames, now)
        else:
            if self._tx_drive1:
                self._send(self._tpdo1_id, frames.drive1)
            if self._tx_drive2:
                self._send(self._tpdo2_id, frames.drive2)
            if self._tx_sensor:
                self._send(self._sensor_id, frames.sensor)
        state = self.sm.state
        if state is DriveState.QUICK_STOP_ACTIVE or state is DriveState.FAULT_REACTION_ACTIVE:
            self._ramp_down(state)
        if recorder is not None:
            latched = len(drive.latched_cycles) > latches
            self._record(counter, n_active, latched)

    def _send_injected(self, frames: DriveFrames, now: float) -> None:
        """The TPDOs of this SYNC through the fault plan, then its one-shot events."""
        res = self.injector.on_sync(frames.drive1, frames.drive2, frames.sensor)  # type: ignore[union-attr]
        for cob, data in res.frames:
            if (
                self._tx_drive1
                if cob == self._tpdo1_id
                else self._tx_drive2
                if cob == self._tpdo2_id
                else self._tx_sensor
            ):
                self._send(cob, data)
        for event, spec in res.events:
            logger.warning("injected fault: %s at sync %d", event.value, self.drive.k)
            if event is Event.INVERTER_FAULT:
                self._injected_code = spec.emcy_code
                self._fault(EmcyCause.INJECTED, now)
            elif event is Event.HEARTBEAT_LOSS:
                for slave in self._slaves:
                    slave.stop()
            else:  # Event.DIE: what a crash looks like, no clean-up at all
                if self._recorder is not None:
                    self._recorder.flush()
                os.kill(os.getpid(), signal.SIGKILL)

    def _ramp_down(self, state: DriveState) -> None:
        """After a SYNC in QUICK_STOP_ACTIVE / FAULT_REACTION_ACTIVE: keep the reference at 0
        (the delay line latched the held target) and finish at standstill."""
        unit = self.drive.unit
        unit.quick_stop()
        sample = self.drive.last_sample
        if not unit.enabled or (
            abs(sample.n_p) <= self._n_stop and abs(sample.n_demand) <= self._n_stop
        ):
            if state is DriveState.QUICK_STOP_ACTIVE:
                self._enter(self.sm.quick_stop_complete())
            else:
                self._enter(self.sm.fault_reaction_complete())

    def _record(self, counter: int, n_active: float, latched: bool) -> None:
        drive = self.drive
        unit = drive.unit
        s = drive.last_sample if counter else unit.sample()
        sp = self._pending_sp if latched else None
        if latched:
            self._pending_sp = None
        self._recorder.row(  # type: ignore[union-attr]
            (
                self._cycle, drive.k, self._t, counter, self._statusword,
                s.x_s / MM, unit.v_s / MM, unit.p_ac / BAR, s.p_h / BAR, s.n_p / RPM,
                unit.q_no / CM3, s.tau_el, n_active / RPM, int(latched),
                "" if sp is None else sp[0] / RPM, "" if sp is None else sp[1],
            )
        )  # fmt: skip

    def _on_rpdo(self, data: bytes | bytearray) -> None:
        if not self._rx_setpoint:
            self.counters.rpdos_ignored += 1
            return
        try:
            n_d, word, counter = self.codec.decode_setpoint(bytes(data))
        except FrameError:
            self.counters.bad_rpdos += 1
            self._event_error(EmcyCause.RPDO_LENGTH)
            return
        if self._warning:
            self._clear_warning(EmcyCause.RPDO_LENGTH)
        self.counters.rpdos += 1
        self._target_n = n_d
        self._setpoint_counter = counter
        self._apply_controlword(word)
        if self.sm.state is DriveState.OPERATION_ENABLED:
            self.drive.receive_setpoint(bytes(data))
            self._pending_sp = (n_d, counter)
        else:
            self.counters.rpdos_ignored += 1

    def _on_nmt(self, data: bytes | bytearray) -> None:
        if len(data) != 2:
            return
        command, node = data[0], data[1]
        for slave in self._slaves:
            if node in (0, slave.node_id):
                self._nmt_command(slave, command)

    def _nmt_command(self, slave: _Slave, command: int) -> None:
        was_operational = slave.nmt.state is NmtState.OPERATIONAL
        transition = slave.nmt.command(command)
        if transition is None or not transition.changes_state:
            return
        logger.info(
            "%s node %d: NMT %s -> %s",
            slave.name,
            slave.node_id,
            transition.source.name,
            transition.target.name
            if transition.reset is None
            else "reset " + transition.reset.value,
        )
        if transition.reset is not None:
            self._reset(slave, transition.reset)
        else:
            slave.enter(transition.target)
        self._update_pdo_flags()
        if (
            slave is self.drive_slave
            and was_operational
            and slave.nmt.state is not NmtState.OPERATIONAL
            and transition.reset is None
            and self.sm.state in (DriveState.OPERATION_ENABLED, DriveState.QUICK_STOP_ACTIVE)
        ):
            self._fault(EmcyCause.LEFT_OPERATIONAL, self._clock())

    def _reset(self, slave: _Slave, kind: NmtReset) -> None:
        slave.reset(kind)
        self.drive.p_offset = self._pressure_offset()
        if kind is NmtReset.APPLICATION:
            slave.error_register = 0
        if slave is self.drive_slave and kind is NmtReset.APPLICATION:
            self._error_code = 0
            self._warning = False
            self._reported.clear()
            self._controlword = 0
            self.mode = _MODE_CSV
            self._delay_cycles = self._default_delay
            if self.codec.rated_torque_Nm != self._rated_torque_default:
                self._set_codec(self._rated_torque_default)
            self._limits_default()
            self._apply_limits()
            self._enter(self.sm.reset() + self.sm.initialised())
            self._populate(slave)
        slave.boot()

    # -- CiA 402 --------------------------------------------------------------------------------

    def _apply_controlword(self, word: int) -> None:
        self._controlword = word
        transitions = self.sm.controlword(word)
        if transitions:
            self._enter(transitions)

    def _enter(self, transitions: tuple[Transition, ...]) -> None:
        """Side effects of CiA 402 transitions: power stage, watchdog, errors, statusword."""
        if not transitions:
            return
        self._apply_power()
        state = self.sm.state
        if state is DriveState.OPERATION_ENABLED and transitions[-1].number != 16:
            self._watch_since = self._clock()
        for t in transitions:
            if t.number == 15:
                self._clear_fault()
        self._update_statusword()
        logger.info(
            "drive node %d: %s -> %s (transition %s)",
            self.drive_slave.node_id,
            self._logged_state.name,
            state.name,
            "+".join(str(t.number) for t in transitions),
        )
        self._logged_state = state

    def _apply_power(self) -> None:
        """The power stage follows the CiA 402 state."""
        unit = self.drive.unit
        state = self.sm.state
        if state is DriveState.OPERATION_ENABLED:
            if not unit.enabled:
                unit.set_enabled(True)
        elif state is DriveState.QUICK_STOP_ACTIVE or state is DriveState.FAULT_REACTION_ACTIVE:
            unit.quick_stop()
        elif unit.enabled:
            unit.set_enabled(False)

    def _update_statusword(self) -> None:
        word = encode_statusword(self.sm.state, warning=self._warning)
        self._statusword = word
        self.drive.statusword = word

    def _fault(self, cause: EmcyCause, now: float) -> None:
        transitions = self.sm.fault()
        if not transitions:
            return
        self.counters.faults += 1
        self._watch_since = now
        code = self._injected_code if cause is EmcyCause.INJECTED else _CAUSE_CODES[cause]
        self._error_code = code
        register = ERROR_REGISTER_GENERIC | ERROR_REGISTER_COMMUNICATION
        self.drive_slave.error_register = register
        logger.warning(
            "drive node %d: fault %s (EMCY 0x%04X), %.0f ms since the last SYNC",
            self.drive_slave.node_id,
            cause.name,
            code,
            (now - self._last_sync) * 1e3 if math.isfinite(self._last_sync) else math.inf,
        )
        self.drive_slave.emcy(code, register, self._emcy_data(cause, now))
        self._enter(transitions)
        if not self.drive.unit.enabled:
            self._enter(self.sm.fault_reaction_complete())
        elif cause is EmcyCause.SYNC_TIMEOUT:
            self._fault_reaction_offline()

    def _emcy_data(self, cause: EmcyCause, now: float) -> bytes:
        if math.isfinite(self._last_sync):
            ms = min(0xFFFF, max(0, round((now - self._last_sync) * 1e3)))
        else:
            ms = 0xFFFF
        return struct.pack("<BHBB", int(cause), ms, self._sync_counter, 0)

    def _fault_reaction_offline(self) -> None:
        """Finish a fault reaction without SYNC: step the plant on the drive's own clock with
        the quick stop reference until standstill, then switch the torque off."""
        unit = self.drive.unit
        unit.quick_stop()
        max_steps = max(1, math.ceil(self._fault_reaction_max_s / self._T_s))
        n_stop = self._n_stop
        for _ in range(max_steps):
            if not unit.enabled:
                break
            s = unit.sample()
            if abs(s.n_p) <= n_stop and abs(s.n_demand) <= n_stop:
                break
            n_active = unit.active_setpoint
            unit.advance()
            self._t += self._T_s
            self.counters.fault_reaction_steps += 1
            self._frames = None  # SDO reads: the state now, not the last SYNC's frames
            if self._recorder is not None:
                self._record(0, n_active, False)
        self._enter(self.sm.fault_reaction_complete())

    def _clear_fault(self) -> None:
        self._error_code = 0
        self.drive_slave.error_register = 0
        self._reported.clear()
        self._warning = False
        self.drive_slave.emcy(0x0000, 0, bytes(5))

    def _event_error(self, cause: EmcyCause) -> None:
        """A malformed SYNC or RPDO: EMCY once until a good frame, statusword warning bit."""
        if cause in self._reported:
            return
        self._reported.add(cause)
        logger.warning("drive node %d: %s", self.drive_slave.node_id, cause.name)
        register = self.drive_slave.error_register | ERROR_REGISTER_COMMUNICATION
        self.drive_slave.emcy(
            _CAUSE_CODES[cause], register | ERROR_REGISTER_GENERIC, self._emcy_data(cause, 0.0)
        )
        self._warning = True
        self._update_statusword()

    def _clear_warning(self, cause: EmcyCause) -> None:
        if cause in self._reported:
            self._reported.discard(cause)
            if not self._reported:
                self._warning = False
                self._update_statusword()

    # -- injection cycles -----------------------------------------------------------------------

    def start_cycle(self, x_start: float) -> None:
        """Start an injection cycle: fresh emulation at ``x_start`` [m], noise seed
        ``seed + cycles started so far`` (what a 0x2200 write does)."""
        self._cycle = self.counters.cycles
        seed = None if self.seed is None else self.seed + self._cycle
        self.counters.cycles += 1
        self._new_emulation(x_start, seed)
        if self.injector is not None:
            self.injector.start_cycle(self._cycle)
        logger.info("cycle %d: x_start %.3f mm, noise seed %s", self._cycle, x_start / MM, seed)

    def _set_codec(self, rated_torque_Nm: float) -> None:
        codec = FrameCodec.from_devices(
            self.devices_dir,
            self.drive_slave.node_id,
            self.sensor_slave.node_id,
            rated_torque_Nm=rated_torque_Nm,
        )
        self.codec = codec
        self.drive.codec = codec

    # -- object dictionary ----------------------------------------------------------------------

    def _current_frames(self) -> DriveFrames:
        if self._frames is not None:
            return self._frames
        s = self.drive.unit.sample()
        c = self.codec
        return DriveFrames(
            c.encode_drive_tpdo1(self._statusword, s.n_p, 0),
            c.encode_drive_tpdo2(s.tau_el, s.n_demand, 0),
            c.encode_sensor(s.x_s, s.p_h + self.drive.p_offset, self.drive.sensor_status, 0),
        )

    def _drive_read(self, *, index: int, subindex: int, od: Any) -> int | None:
        if index == 0x6041:
            return self._statusword
        if index == 0x6040:
            return self._controlword
        if index == 0x6061:
            return self.mode
        if index == 0x603F:
            return self._error_code
        if index == 0x1001:
            return self.drive_slave.error_register
        if index == 0x60FF:
            return _clamp_i32(round(self._target_n / RPM * 100.0))
        if index == 0x2010:
            return self._sync_counter
        if index == 0x2011:
            return self._setpoint_counter
        if index in (0x606C, 0x606B, 0x6077):
            frames = self._current_frames()
            _, n_p, _ = self.codec.decode_drive_tpdo1(frames.drive1)
            tau, n_demand, _ = self.codec.decode_drive_tpdo2(frames.drive2)
            if index == 0x6077:
                raw = round(tau / self.codec.rated_torque_Nm * 1000.0)
                return max(-0x8000, min(0x7FFF, raw))
            return _clamp_i32(round((n_p if index == 0x606C else n_demand) / RPM * 100.0))
        return None

    def _sensor_read(self, *, index: int, subindex: int, od: Any) -> int | None:
        if index == 0x1001:
            return self.sensor_slave.error_register
        if index in (0x2100, 0x2101, 0x2102, 0x2103):
            x_s, p_h, status, counter = self.codec.decode_sensor(self._current_frames().sensor)
            return {
                0x2100: round(x_s / UM),
                0x2101: round(p_h / BAR * 100.0),
                0x2102: status,
                0x2103: counter,
            }[index]
        return None

    def _check_comm(self, slave: _Slave, index: int, subindex: int, value: Any) -> bool:
        """Validate writes to the fixed communication objects; True if ``index`` is one."""
        pdo = slave.pdo_by_object(index)
        if pdo is not None:
            pdo.check_write(index, subindex, int(value))
            self._update_pdo_flags()
            return True
        if index in slave.fixed:
            fixed = slave.fixed[index]
            if index == 0x1005:
                if value & 0x400007FF != fixed & 0x400007FF:
                    raise _abort(_ABORT_RANGE, "0x1005: the SYNC COB-ID is fixed by the EDS")
            elif value != fixed:
                raise _abort(_ABORT_RANGE, f"0x{index:04X}: fixed by the EDS")
            return True
        return False

    def _drive_write(self, *, index: int, subindex: int, od: Any, data: bytes) -> None:
        try:
            value = od.decode_raw(bytes(data))
            self._drive_write_value(index, subindex, value)
        except SdoAbortedError:
            raise
        except ImmHilError as err:
            logger.warning("SDO write 0x%04X sub%d failed: %s", index, subindex, err)
            raise SdoAbortedError(_ABORT_GENERAL) from err

    def _drive_write_value(self, index: int, subindex: int, value: Any) -> None:
        if self._check_comm(self.drive_slave, index, subindex, value):
            return
        if index == 0x6040:
            self._apply_controlword(int(value))
        elif index == 0x6060:
            if value != _MODE_CSV:
                raise _abort(_ABORT_RANGE, f"0x6060: mode {value} (only 9, cyclic sync velocity)")
            self.mode = _MODE_CSV
        elif index == 0x60FF:
            self._target_n = value * 0.01 * RPM
            if self.sm.state is DriveState.OPERATION_ENABLED:
                data = self.codec.encode_setpoint(self._target_n, self._controlword, 0)
                self.drive.receive_setpoint(data)
                self._pending_sp = (self._target_n, 0)
        elif index == 0x6072:
            if value <= 0:
                raise _abort(_ABORT_TOO_LOW, "0x6072: max torque must be positive")
            self._tau_permille = int(value)
            self._tau_max = self._tau_permille * self._rated_mNm * 1e-6
            self._apply_limits()
        elif index == 0x6076:
            if value <= 0:
                raise _abort(_ABORT_TOO_LOW, "0x6076: rated torque must be positive")
            self._rated_mNm = int(value)
            self._set_codec(value * 1e-3)
            self._tau_max = self._tau_permille * self._rated_mNm * 1e-6
            self._apply_limits()
        elif index == 0x6080:
            if value <= 0:
                raise _abort(_ABORT_TOO_LOW, "0x6080: max motor speed must be positive")
            self._n_max = value * RPM
            self._apply_limits()
        elif index == 0x60C2:
            current = _period_to_60c2(self._T_s)
            period_value, period_index = (
                (value, current[1]) if subindex == 1 else (current[0], value)
            )
            period = period_value * 10.0**period_index
            if not 1e-5 <= period <= 1.0:
                raise _abort(_ABORT_RANGE, f"0x60C2: period {period!r} s outside 10 us..1 s")
            self._T_s = period
            self._apply_limits()
        elif index == 0x2200:
            x_start = value * UM
            x_max = self.machine.screw.x_max
            if not 0.0 < x_start <= x_max:
                raise _abort(_ABORT_RANGE, f"0x2200: {value} um outside 0..{round(x_max / UM)} um")
            self.start_cycle(x_start)
        elif index == 0x2201:
            if subindex == 1 and value >= 0:
                raise _abort(_ABORT_TOO_HIGH, "0x2201sub1: dn_min must be negative")
            if subindex == 2 and value <= 0:
                raise _abort(_ABORT_TOO_LOW, "0x2201sub2: dn_max must be positive")
            if subindex == 1:
                self._dn_min = value * RPM
            else:
                self._dn_max = value * RPM
            self._apply_limits()
        elif index == 0x2202:
            if value > _MAX_DELAY_CYCLES:
                raise _abort(_ABORT_TOO_HIGH, f"0x2202: at most {_MAX_DELAY_CYCLES} cycles")
            self._delay_cycles = int(value)
            self._apply_limits()

    def _sensor_write(self, *, index: int, subindex: int, od: Any, data: bytes) -> None:
        value = od.decode_raw(bytes(data))
        if self._check_comm(self.sensor_slave, index, subindex, value):
            return
        if index == 0x2104:  # pressure offset, 0.01 bar: added to every pressure sample
            self.drive.p_offset = value * 0.01 * BAR

    def _pressure_offset(self) -> float:
        """The sensor node's pressure offset 0x2104 [Pa] (EDS default after a reset)."""
        local = self.sensor_slave.local
        if 0x2104 not in local.object_dictionary:
            return 0.0
        return local.object_dictionary[0x2104].decode_raw(local.get_data(0x2104, 0)) * 0.01 * BAR


def _clamp_i32(value: int) -> int:
    return max(-0x80000000, min(0x7FFFFFFF, value))


# -- command line -------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the fake inverter's options to ``parser`` (``immhil fake-inverter`` uses this)."""
    parser.add_argument("--bus", default="local", help="bus config name or YAML path")
    parser.add_argument("--channel", default=None, help="override the bus config's channel")
    parser.add_argument("--machine", default="default", help="machine name or YAML path")
    parser.add_argument("--mold", default="plate", help="mold name or YAML path")
    parser.add_argument("--drive-node", type=int, default=1, help="CANopen node id of the drive")
    parser.add_argument(
        "--sensor-node", type=int, default=2, help="CANopen node id of the sensor interface"
    )
    parser.add_argument(
        "--delay-cycles", type=int, default=None, help="setpoint delay D (default: machine's)"
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="noise seed of cycle 0 (cycle i: seed + i)"
    )
    parser.add_argument("--no-noise", action="store_true", help="noise-free sensors")
    parser.add_argument(
        "--sync-timeout-ms",
        type=float,
        default=100.0,
        help="SYNC watchdog while the power stage is on; 0 disables it",
    )
    parser.add_argument("--record", default=None, help="CSV file for the true plant states")
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="SCHED_FIFO on CPU 0 when permitted, as a drive's firmware has its own processor "
        "(the gateway's loop takes CPU 1)",
    )
    parser.add_argument(
        "--spin",
        action="store_true",
        help="poll the bus without blocking (saves the ~0.3 ms wake-up of a blocked process on "
        "a virtual machine; burns its CPU: use with --realtime)",
    )
    parser.add_argument(
        "--faults",
        default=None,
        metavar="F",
        help="fault injection plan: name under configs/faults/ or YAML path (seeded)",
    )
    parser.add_argument(
        "--fault-log", default=None, metavar="CSV", help="write every injected fault to CSV"
    )
    parser.add_argument("--devices", default=None, help="directory of drive.eds and sensor.eds")
    return parser


def run_fake_inverter(args: argparse.Namespace, out: Any = None) -> int:
    """Run the fake inverter from parsed arguments until SIGINT or SIGTERM.

    Parameters
    ----------
    args
        The options of :func:`add_arguments`.
    out
        Optional :class:`immhil.cli.Out` for the start and stop lines (default: stderr).

    Returns
    -------
    int
        0 after a clean stop.

    Raises
    ------
    ImmHilError
        For a bad configuration (``ConfigError``) or a bus that cannot be opened
        (``BusError``).
    """
    from immhil.bus.busconfig import load_bus, open_bus
    from immhil.config import load_faults, load_machine, load_mold

    def say(line: str) -> None:
        if out is not None:
            out.text(line)
        else:
            sys.stderr.write(line + "\n")
            sys.stderr.flush()

    machine = load_machine(args.machine)
    mold = load_mold(args.mold)
    cfg = load_bus(args.bus)
    plan = load_faults(args.faults) if getattr(args, "faults", None) else None
    timeout = None if not args.sync_timeout_ms else args.sync_timeout_ms
    overrides = {} if args.channel is None else {"channel": args.channel}
    stop = threading.Event()
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():

        def on_signal(signum: int, frame: FrameType | None) -> None:
            stop.set()

        for signum in (signal.SIGINT, signal.SIGTERM):
            previous[signum] = signal.signal(signum, on_signal)
    if getattr(args, "realtime", False):
        from immhil.rt import DRIVE_CPU, try_realtime

        for note in try_realtime(DRIVE_CPU, priority=49):
            say(f"fake inverter: {note}")
    try:
        bus = open_bus(cfg, **overrides)
        try:
            with FakeInverter(
                bus,
                machine,
                mold,
                drive_node=args.drive_node,
                sensor_node=args.sensor_node,
                delay_cycles=args.delay_cycles,
                seed=None if args.no_noise else args.seed,
                sync_timeout_ms=timeout,
                record_path=args.record,
                devices_dir=args.devices,
                faults=plan,
                fault_log=getattr(args, "fault_log", None),
                poll_s=0.0 if getattr(args, "spin", False) else 0.005,
            ) as inverter:
                say(
                    f"fake inverter: drive node {args.drive_node}, sensor node "
                    f"{args.sensor_node}, machine '{machine.name}', mold '{mold.name}' on "
                    f"{getattr(bus, 'channel_info', cfg.name)}"
                )
                inverter.serve(stop)
                c = inverter.counters
                say(
                    f"fake inverter: stopped after {c.syncs} SYNCs, {c.rpdos} setpoints, "
                    f"{c.cycles} cycles, {c.faults} faults"
                )
        finally:
            bus.shutdown()
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m immhil.emulator.fake_inverter``: parse ``argv``, run; returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m immhil.emulator.fake_inverter",
        description="Emulate the servo drive (CiA 402), the sensor interface and the "
        "injection unit as CANopen slaves until SIGINT or SIGTERM.",
    )
    add_arguments(parser)
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=max(logging.DEBUG, logging.WARNING - 10 * args.verbose),
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        return run_fake_inverter(args)
    except ImmHilError as err:
        sys.stderr.write(f"fake inverter: error: {err}\n")
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
