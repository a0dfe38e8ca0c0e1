"""Safety supervision of the gateway loop and the safe stop.

Two small pieces that depend on nothing but the frame codec and the CiA 402 words, never on
the MPC or the estimator:

* :class:`SafetyMonitor` looks at every frame the loop receives and at every setpoint it is
  about to send. It accepts a cycle's three TPDOs only if they have the right length, echo
  this SYNC (a frame without an echo field: if it came after this SYNC) and entered the bus
  after this SYNC was sent and before the receive deadline, by the bus's timestamps (the
  echo alone repeats every 240 SYNCs); it rejects (and counts) everything else: stale, old,
  late and duplicated frames, wrong DLC,
  unknown ids, a sensor status with an error bit, values outside the sensors' measuring range
  and jumps no screw can make. A cycle without a valid set holds the last valid measurement
  (``fresh=False``: the controller predicts). It trips, and so asks for a safe stop, on

  ======================  ==================================================  ============
  reason                  condition                                           detection
  ======================  ==================================================  ============
  ``tpdo_loss``           more than ``max_missing`` invalid cycles in a row   max_missing+1
  ``tpdo_rate``           more than ``max_missing_rate`` of the window        window
  ``pressure_trip``       valid ``p_h > p_trip``; while the measurement is    same cycle
                          held, the controller's predicted ``p_h`` or the
                          worst case (pump flow into a blocked screw)
  ``stroke``              valid ``x_s`` outside ``0..x_max`` (+ margin)       same cycle
  ``stuck_sensor``        same reading ``stuck_cycles`` while the pump turns  stuck_cycles
  ``emcy``                an EMCY with a non-zero error code                  same cycle
  ``drive_fault``         statusword: fault or not 'operation enabled'        same cycle
                          (a statusword that encodes no CiA 402 state is a
                          damaged frame: rejected, not a trip)
  ``heartbeat_loss``      no heartbeat of a node for ``heartbeat_timeout``    timeout
  ``node_state``          a heartbeat reports a node not OPERATIONAL          same cycle
  ``controller_overrun``  ``max_overruns`` steps in a row past the deadline   max_overruns
  ``controller_invalid``  ``max_invalid_setpoints`` bad setpoints in a row    that many
  ``another_master``      SYNC, RPDO, NMT or an SDO request to its nodes      max_foreign
                          that this gateway did not send (it never receives   _frames
                          its own frames on the cyclic bus)
  ``second_producer``     a TPDO id with two payloads for one SYNC (with an   max_foreign
                          echo: also when the second one comes up to 8       _frames
                          cycles late; without: after a complete cycle), or
                          a TPDO that echoes this SYNC but entered the bus
                          before it, or echoes the next SYNC
  ======================  ==================================================  ============

  A non-finite or out-of-range setpoint (beyond twice the drive's speed limit: the drive
  clamps anything up to its limit itself, more than that is garbage) is never sent: it is
  replaced by the safe setpoint, the last valid one ramped toward 0 with the drive's
  deceleration limit.

* :func:`safe_stop` sends, for ``cycles`` SYNCs, the RPDO with target speed 0 and the
  controlword 'quick stop' (CiA 402 transition 11): the drive ramps the pump down with its
  quick stop ramp and, with quick stop option code 2, ends in 'switch on disabled' (power
  stage off). The same function with ``quick_stop=False`` (controlword 'enable operation' and
  target 0) is the controlled ramp-down at the end of a normal cycle and after SIGINT/SIGTERM.
  SYNC keeps running during the stop because the drive (and the fake inverter's plant) is
  synchronous to it; a drive that is gone simply does not answer, which costs nothing.
"""

from __future__ import annotations

import enum
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import can
import numpy as np

from immhil.bus.cia301 import COB_NMT, NmtState, cob_emcy, cob_heartbeat, cob_sdo_rx, cob_sdo_tx
from immhil.bus.cia402 import (
    CONTROLWORD_ENABLE_OPERATION,
    CONTROLWORD_QUICK_STOP,
    DriveState,
    state_from_statusword,
)
from immhil.bus.codec import (
    SENSOR_POSITION_ERROR,
    SENSOR_POSITION_OVERRANGE,
    SENSOR_PRESSURE_ERROR,
    SENSOR_PRESSURE_OVERRANGE,
    DriveFrames,
    FrameCodec,
)
from immhil.control.controller import Measurement
from immhil.gateway.decode import decode_cycle
from immhil.plant.model import compliance_volume, pack_machine

if TYPE_CHECKING:
    from immhil.config import MachineParams, SafetyParams

log = logging.getLogger(__name__)

SENSOR_ERROR_BITS = (
    SENSOR_POSITION_ERROR
    | SENSOR_PRESSURE_ERROR
    | SENSOR_POSITION_OVERRANGE
    | SENSOR_PRESSURE_OVERRANGE
)
"""Status bits of the sensor frame that make its values unusable."""
CW_QUICK_STOP = CONTROLWORD_QUICK_STOP
CW_ENABLE_OPERATION = CONTROLWORD_ENABLE_OPERATION
RX_OTHER, RX_TPDO, RX_COMPLETE = 0, 1, 2
"""Results of :meth:`SafetyMonitor.frame`."""
ANSWERED_CYCLES = 8
"""Cycles whose taken TPDOs a stale frame is compared with (:meth:`SafetyMonitor.frame`): a
forger in another process that lags the bus by up to this many cycles is still found. A
frame corrupted inside a node (the CAN CRC never sees that) whose echo lands on one of these
counters counts as a second answer too: about 1 in 32 such frames with 8 cycles."""
STAMP_CLOCK_TOLERANCE_S = 1.0
"""A bus whose first TPDO is stamped further than this from ``time.time()`` stamps in another
clock (:meth:`SafetyMonitor._calibrate`). The answer to SYNC 0 enters the bus milliseconds
before it is read; a second is far beyond any scheduling delay and far below the offset of
a clock that is not the wall clock (seconds since an adapter's power-up, or 0)."""


class StopReason(enum.Enum):
    """Why the gateway stopped the cycle early (see the module docstring)."""

    TPDO_LOSS = "tpdo_loss"
    TPDO_RATE = "tpdo_rate"
    PRESSURE_TRIP = "pressure_trip"
    STROKE = "stroke"
    STUCK_SENSOR = "stuck_sensor"
    EMCY = "emcy"
    DRIVE_FAULT = "drive_fault"
    HEARTBEAT_LOSS = "heartbeat_loss"
    NODE_STATE = "node_state"
    CONTROLLER_OVERRUN = "controller_overrun"
    CONTROLLER_INVALID = "controller_invalid"
    ANOTHER_MASTER = "another_master"  # SYNC, RPDO, NMT or SDO requests this gateway did not send
    SECOND_PRODUCER = "second_producer"  # one TPDO id with two payloads for one SYNC
    SIGNAL = "signal"  # SIGINT / SIGTERM: controlled ramp-down, not a quick stop


class Reject(enum.Enum):
    """Why a received frame or a cycle's measurement was not given to the controller."""

    MISSING = "missing"  # no TPDO of this SYNC before the receive deadline
    STALE = "stale"  # echo of another SYNC (late or repeated frame)
    OLD = "old"  # entered the bus before this SYNC was sent (its echo may look right)
    LATE = "late"  # entered the bus after this cycle's receive deadline
    DUPLICATE = "duplicate"  # a second frame for this SYNC
    WRONG_DLC = "wrong_dlc"
    UNKNOWN_ID = "unknown_id"
    SENSOR_ERROR = "sensor_error"  # error / overrange bit in the sensor status
    OUT_OF_RANGE = "out_of_range"  # outside the sensor's measuring range
    IMPLAUSIBLE = "implausible"  # a jump no screw or pressure can make in one cycle
    BAD_SETPOINT = "bad_setpoint"  # non-finite or out-of-range controller output


@dataclass(frozen=True)
class SafetyEvent:
    """One logged event: the cycle, what, and the detail a user reads."""

    k: int
    kind: str
    detail: str


@dataclass
class Trip:
    """A request for a safe stop."""

    reason: StopReason
    k: int
    detail: str


@dataclass
class SafetyCounters:
    """Rejections by class and held cycles."""

    rejected: dict[str, int] = field(default_factory=lambda: {r.value: 0 for r in Reject})
    held_cycles: int = 0
    overruns: int = 0
    foreign: dict[str, int] = field(default_factory=dict)
    """Frames another node sent as a master would (``"0x080 SYNC"`` -> count), and TPDOs of
    a second producer (``"0x182 second producer"``)."""


class SafetyMonitor:
    """Per-cycle supervision (see the module docstring).

    Parameters
    ----------
    params
        :class:`immhil.config.SafetyParams`.
    machine
        :class:`immhil.config.MachineParams` (stroke, p_h_max, drive limits).
    codec
        The frame codec (ids, lengths, decoding).
    drive_node, sensor_node
        CANopen node ids (EMCY and heartbeat ids).
    now
        Time of the start of supervision [s] (the heartbeat clocks start here; see
        :meth:`start`).
    heartbeat_timeout
        Override of ``params.heartbeat_timeout`` [s] (lockstep runs use a longer one).
    """

    def __init__(
        self,
        params: SafetyParams,
        machine: MachineParams,
        codec: FrameCodec,
        *,
        drive_node: int = 1,
        sensor_node: int = 2,
        now: float = 0.0,
        heartbeat_timeout: float | None = None,
    ) -> None:
        self.p = params
        self.heartbeat_timeout = (
            params.heartbeat_timeout if heartbeat_timeout is None else heartbeat_timeout
        )
        self.codec = codec
        scr, d = machine.screw, machine.drive
        self.x_max = scr.x_max
        self.p_trip = params.p_trip if params.p_trip is not None else machine.hydraulics.p_h_max
        self.n_max = d.n_max
        self.dn_stop = abs(d.dn_min) * d.T_s  # safe setpoint ramp per cycle [rev/s]
        # the plant's own function, as plain Python (no compile for one number)
        v_c = compliance_volume.py_func(scr.x_max, pack_machine(machine))
        self.dp_per_rev = machine.pump.V_th / v_c
        """Pressure rise per pump revolution into a blocked screw [Pa/rev]: eq. (4) with
        ``v_s = 0``, ``eta_vol = 1`` and the compliance volume ``V_p / beta_p + 2 (V_ci0 -
        A_ci x_s) / beta_ci`` at its smallest (``x_s = x_max``). 8.9 bar per ms at 3000 rpm
        for the default machine."""
        self._p_bound = 0.0  # the worst-case pressure while held [Pa] (held_prediction)
        self.T_s = d.T_s
        self.tpdo_ids = (codec.drive_tpdo1_id, codec.drive_tpdo2_id, codec.sensor_tpdo_id)
        self.lengths = tuple(codec.frames[i].length for i in self.tpdo_ids)
        self.echo_at = tuple(_echo_offset(codec, i) for i in self.tpdo_ids)
        """Per TPDO: the byte of its SYNC counter echo, None without one (see :meth:`frame`)."""
        self.emcy_ids = {cob_emcy(drive_node): "drive", cob_emcy(sensor_node): "sensor"}
        self.hb_ids = {cob_heartbeat(drive_node): "drive", cob_heartbeat(sensor_node): "sensor"}
        self.known_ids = {
            codec.sync_id, codec.rpdo_id, COB_NMT, *self.tpdo_ids, *self.emcy_ids,
            *self.hb_ids, *(cob_sdo_tx(n) for n in (drive_node, sensor_node)),
            *(cob_sdo_rx(n) for n in (drive_node, sensor_node)),
        }  # fmt: skip
        self.master_ids = {
            codec.sync_id: "SYNC", codec.rpdo_id: "RPDO (the drive's setpoint)", COB_NMT: "NMT",
            cob_sdo_rx(drive_node): "SDO request to the drive",
            cob_sdo_rx(sensor_node): "SDO request to the sensor",
        }  # fmt: skip
        """What only a master sends: the cyclic bus never receives this gateway's own frames,
        so any of them comes from another master (docs/faults.md)."""
        self.hb_seen = {name: now for name in self.hb_ids.values()}
        self.counters = SafetyCounters()
        self.events: list[SafetyEvent] = []
        self.trip: Trip | None = None
        self.on_event: Callable[[SafetyEvent], None] | None = None
        self._window = np.zeros(params.missing_window, dtype=bool)
        self._wi = 0
        self._filled = 0
        self._bad_run = 0
        self._overrun_run = 0
        self._invalid_run = 0
        self._last: Measurement | None = None
        self._last_n = 0.0
        self._stuck = [0, 0]  # cycles the position / pressure reading has not changed
        self._k = 0
        self._counter = 0
        self._next = -1  # the counter of the next SYNC (a TPDO echoing it is no answer yet)
        self._next_of = [codec.next_sync_counter(c) for c in range(256)]
        self.got: list[bytes | None] = [None, None, None]
        self.n_got = 0
        self.complete = False
        """Whether this cycle's three TPDOs have all arrived (set by :meth:`frame`)."""
        self.late_cycles: list[int] = []
        """Cycles whose TPDO set was incomplete when the next SYNC went out and of which a
        frame came later (too late for its cycle), in the order found (see :meth:`frame`)."""
        self._begun = False
        self._waiting: dict[int, int] = {}  # SYNC counter -> its cycle, if its set was incomplete
        self._answered: list[tuple[int, list[bytes | None]] | None] = [None] * ANSWERED_CYCLES
        """(SYNC counter, the TPDOs taken) of the last cycles, by ``k % ANSWERED_CYCLES``."""
        self._prev_incomplete = -1  # the cycle before, if its set was incomplete (no echo)
        self.slack = params.stamp_slack
        self._since = -math.inf  # bus time: this cycle's TPDOs entered the bus at or after ...
        self._until = math.inf  # ... and at or before this (see begin_cycle, receive_until)
        self.stamps: bool | None = None
        """Whether the bus stamps frames in the wall clock (time.time()), so that the time
        check of :meth:`frame` works; None until the run's first TPDO (:meth:`_calibrate`)."""

    # -- events ---------------------------------------------------------------------------------

    def note(self, kind: str, detail: str) -> None:
        """Record an event of cycle ``k`` (``events.csv``)."""
        ev = SafetyEvent(self._k, kind, detail)
        self.events.append(ev)
        if self.on_event is not None:
            self.on_event(ev)

    def _reject(self, why: Reject, detail: str) -> None:
        self.counters.rejected[why.value] += 1
        self.note(why.value, detail)

    def request_stop(self, reason: StopReason, detail: str) -> None:
        """Ask for a safe stop (the first request counts); logged as ``trip:<reason>``."""
        if self.trip is None:
            self.trip = Trip(reason, self._k, detail)
            self.note(f"trip:{reason.value}", detail)
            log.error("cycle %d: safe stop: %s (%s)", self._k, reason.value, detail)

    # -- frames ---------------------------------------------------------------------------------

    def begin_cycle(self, k: int, counter: int, sent_at: float | None = None) -> None:
        """A SYNC with ``counter`` went out for cycle ``k``; ``sent_at`` is the wall-clock time
        (``time.time()``) taken just before it was sent: a TPDO of this cycle entered the bus
        after it (None: no time check, the echo alone decides).

        If the cycle before has not got all its TPDOs, its SYNC counter is remembered, so that
        a frame of it that comes now is found too late (:attr:`late_cycles`) rather than lost.
        """
        self._since = -math.inf if sent_at is None else sent_at - self.slack
        self._until = math.inf
        self._prev_incomplete = -1
        if self._begun:
            self._answered[self._k % ANSWERED_CYCLES] = (self._counter, self.got)
            if not self.complete:
                self._waiting[self._counter] = self._prev_incomplete = self._k
        self._begun = True
        self._waiting.pop(counter, None)  # the counter is reused: its echo answers this SYNC
        self._k = k
        self._counter = counter
        self._next = self._next_of[counter]
        self.got = [None, None, None]
        self.n_got = 0
        self.complete = False

    def receive_until(self, at: float) -> None:
        """The receive deadline of this cycle in wall-clock time [s]: a TPDO that entered the
        bus after it is not this cycle's (:meth:`frame`)."""
        self._until = at + self.slack

    def _calibrate(self, stamp: float) -> bool:
        """Whether the bus stamps frames in the wall clock: the run's first TPDO (read in
        cycle 0, after what was queued before was dropped) is stamped within
        :data:`STAMP_CLOCK_TOLERANCE_S` of ``time.time()``. A bus that stamps in another clock
        (an adapter's own counter, 0) cannot tell old frames by time: the echo alone decides,
        said once (event ``stamps``) and in the log."""
        offset = stamp - time.time()
        self.stamps = ok = abs(offset) <= STAMP_CLOCK_TOLERANCE_S
        if not ok:
            detail = (
                f"the bus stamps frames {offset:+.3f} s off the wall clock: old frames are "
                "told by the SYNC echo alone"
            )
            self.note("stamps", detail)
            log.warning("%s", detail)
        return ok

    def _late(self, k: int) -> None:
        if k >= 0:
            self.late_cycles.append(k)

    def frame(
        self, aid: int, data: bytes | bytearray, now: float, stamp: float | None = None
    ) -> int:
        """Classify one received frame; ``stamp`` is the time it entered the bus (the bus's
        timestamp, ``time.time()`` clock; None: unknown).

        A TPDO answers this SYNC if its echo field (when the frame has one and the SYNC a
        counter) holds this SYNC's counter. A TPDO without an echo answers the SYNC it was
        received after: one received between :meth:`begin_cycle` and the next is this
        cycle's (the bus delivers in one order, a TPDO after the SYNC that caused it; a
        second one of the same id in the cycle is a duplicate).

        Freshness is also told by time, not by the counter alone (an 8-bit echo repeats every
        240 SYNCs, so a backlog of old frames echoes the right counter now and then): a TPDO
        counts for this cycle only if it entered the bus after this SYNC was sent and before
        the receive deadline (:meth:`begin_cycle`, :meth:`receive_until`, each widened by
        ``stamp_slack``); else it is rejected as ``old`` or ``late``. An old TPDO that echoes
        this very SYNC, and a TPDO that echoes the next one, were sent before the SYNC they
        claim to answer: a forged frame or a drive answering another master's SYNC, counted
        as a second producer.

        A stale frame that echoes the SYNC of an earlier cycle whose set was incomplete marks
        that cycle late (:attr:`late_cycles`: its TPDOs came, after its deadline). Without an
        echo the first duplicate in the cycle after an incomplete one does (the late frame
        was taken for this cycle's, the drive's own answer came second).

        Returns :data:`RX_COMPLETE` if it completed this cycle's set of TPDOs,
        :data:`RX_TPDO` if it is a TPDO of this SYNC but the set is not complete yet (the
        drive is answering this SYNC), :data:`RX_OTHER` otherwise (rejected frames included:
        a stale frame says nothing about this SYNC).
        """
        ids = self.tpdo_ids
        for i in range(3):
            if aid == ids[i]:
                if len(data) != self.lengths[i]:
                    self._reject(Reject.WRONG_DLC, f"0x{aid:03X} with {len(data)} bytes")
                    return RX_OTHER
                at = self.echo_at[i]
                if at is not None and data[at] != self._counter:
                    echo = data[at]
                    if echo == self._next:  # the answer to a SYNC not sent yet
                        self._foreign(
                            StopReason.SECOND_PRODUCER, f"0x{aid:03X} before its SYNC",
                            f"0x{aid:03X} echoing SYNC {echo} before it was sent",
                        )  # fmt: skip
                    else:
                        self._late(self._waiting.pop(echo, -1))
                        self._second_answer(i, aid, data, echo)
                    self._reject(
                        Reject.STALE, f"0x{aid:03X} echoes SYNC {data[at]}, not {self._counter}"
                    )
                    return RX_OTHER
                if stamp is not None:
                    ok = self.stamps
                    if ok is None:  # the run's first TPDO: the answer to SYNC 0
                        ok = self._calibrate(stamp)
                    if ok and not self._since <= stamp <= self._until:
                        self._untimely(aid, stamp, at is not None)
                        return RX_OTHER
                if self.got[i] is not None:
                    # another payload for the same SYNC: a second producer of this id, unless
                    # (no echo) it may be the late answer of an incomplete cycle before
                    if self.got[i] != data and (at is not None or self._prev_incomplete < 0):
                        self._foreign(
                            StopReason.SECOND_PRODUCER, f"0x{aid:03X} second producer",
                            f"0x{aid:03X} with two payloads for SYNC {self._counter}",
                        )  # fmt: skip
                    if at is None:
                        self._late(self._prev_incomplete)
                        self._prev_incomplete = -1
                    self._reject(Reject.DUPLICATE, f"0x{aid:03X} twice for SYNC {self._counter}")
                    return RX_OTHER
                self.got[i] = bytes(data)
                self.n_got += 1
                if self.n_got == 3:
                    self.complete = True
                    return RX_COMPLETE
                return RX_TPDO
        name = self.emcy_ids.get(aid)
        if name is not None:
            if len(data) >= 2:
                code = data[0] | data[1] << 8
                if code:
                    reg = data[2] if len(data) > 2 else 0
                    self.request_stop(
                        StopReason.EMCY, f"EMCY 0x{code:04X} from the {name}, register 0x{reg:02X}"
                    )
            return RX_OTHER
        name = self.hb_ids.get(aid)
        if name is not None:
            if len(data) != 1:
                self._reject(Reject.WRONG_DLC, f"0x{aid:03X} (heartbeat) with {len(data)} bytes")
                return RX_OTHER
            self.hb_seen[name] = now
            state = data[0] & 0x7F
            if state != NmtState.OPERATIONAL:
                self.request_stop(
                    StopReason.NODE_STATE, f"the {name} reports NMT state 0x{state:02X}"
                )
            return RX_OTHER
        what = self.master_ids.get(aid)
        if what is not None:
            self._foreign(StopReason.ANOTHER_MASTER, f"0x{aid:03X} {what}", f"{what} 0x{aid:03X}")
            return RX_OTHER
        if aid not in self.known_ids:
            self._reject(Reject.UNKNOWN_ID, f"0x{aid:03X}")
        return RX_OTHER

    def _second_answer(self, i: int, aid: int, data: bytes | bytearray, echo: int) -> None:
        """A stale TPDO (it echoes an earlier SYNC): if one of the last
        :data:`ANSWERED_CYCLES` cycles with that counter took another payload of this id, two
        nodes answered that SYNC (a forger that came after the drive, or lags it)."""
        for entry in self._answered:
            if entry is not None and entry[0] == echo:
                taken = entry[1][i]
                if taken is not None and taken != data:
                    self._foreign(
                        StopReason.SECOND_PRODUCER, f"0x{aid:03X} second producer",
                        f"0x{aid:03X} with two payloads for SYNC {echo}",
                    )  # fmt: skip
                return

    def _untimely(self, aid: int, stamp: float, echoed: bool) -> None:
        """A TPDO of this cycle's id that entered the bus before this SYNC or after the
        receive deadline (:meth:`frame`): rejected; before the SYNC with its echo: foreign."""
        if stamp < self._since:
            ago = (self._since + self.slack - stamp) * 1e3
            self._reject(
                Reject.OLD, f"0x{aid:03X} entered the bus {ago:.3f} ms before SYNC {self._counter}"
            )  # fmt: skip
            if echoed:
                self._foreign(
                    StopReason.SECOND_PRODUCER, f"0x{aid:03X} before its SYNC",
                    f"0x{aid:03X} echoing SYNC {self._counter} {ago:.3f} ms before it was sent",
                )  # fmt: skip
        else:
            after = (stamp - self._until + self.slack) * 1e3
            self._reject(
                Reject.LATE, f"0x{aid:03X} entered the bus {after:.3f} ms after the deadline"
            )  # fmt: skip

    def _foreign(self, reason: StopReason, key: str, detail: str) -> None:
        """A frame of another master or producer: counted, noted; ``max_foreign_frames`` of
        them (all kinds together) trip ``reason`` with what was seen, id and count."""
        c = self.counters.foreign
        c[key] = c.get(key, 0) + 1
        self.note("foreign", f"{detail}: not this gateway's (another master or producer)")
        if sum(c.values()) >= self.p.max_foreign_frames:
            seen = ", ".join(f"{n} x {k}" for k, n in c.items())
            self.request_stop(reason, f"another master or producer on the bus: {seen}")

    def start(self, now: float) -> None:
        """Supervision starts now: the heartbeat clocks restart (frames queued before the
        first SYNC are dropped unread)."""
        for name in self.hb_seen:
            self.hb_seen[name] = now

    def check_heartbeats(self, now: float) -> None:
        """Trip if a node's heartbeat is older than the heartbeat timeout."""
        timeout = self.heartbeat_timeout
        for name, seen in self.hb_seen.items():
            if now - seen > timeout:
                self.request_stop(
                    StopReason.HEARTBEAT_LOSS,
                    f"no heartbeat of the {name} for {(now - seen) * 1e3:.0f} ms",
                )

    # -- the cycle's measurement ----------------------------------------------------------------

    def measurement(self, k: int) -> tuple[Measurement | None, int]:
        """The measurement for the controller after the receive phase of cycle ``k``.

        Returns the valid measurement of this cycle (``fresh=True``), or the last valid one
        held (``fresh=False``), or None if there has never been a valid one; and the drive's
        statusword (-1 if its TPDO1 is missing).
        """
        c = self.codec
        got = self.got
        sw = -1
        m = None
        why: tuple[Reject, str] | None = None
        if got[0] is not None:
            sw, _, _ = c.decode_drive_tpdo1(got[0])
            try:
                state = state_from_statusword(sw)
            except ValueError:  # no CiA 402 state: a damaged frame, not a drive report
                state = None
                why = (Reject.IMPLAUSIBLE, f"statusword 0x{sw:04X} encodes no CiA 402 state")
                got[0] = None
                self.n_got -= 1
                sw = -1
            if state is DriveState.FAULT or state is DriveState.FAULT_REACTION_ACTIVE:
                self.request_stop(StopReason.DRIVE_FAULT, f"statusword 0x{sw:04X}: {state.value}")
            elif state is not None and state is not DriveState.OPERATION_ENABLED:
                self.request_stop(
                    StopReason.DRIVE_FAULT, f"statusword 0x{sw:04X}: {state.value}, not "
                    "'operation enabled'"
                )  # fmt: skip
        if why is None and self.n_got < 3:
            why = (Reject.MISSING, "no " + ", ".join(
                f"0x{self.tpdo_ids[i]:03X}" for i in range(3) if got[i] is None
            ))  # fmt: skip
        elif why is None:
            d1, d2, sensor = got
            assert d1 is not None and d2 is not None and sensor is not None, "n_got is 3"
            cand, status = decode_cycle(c, k, DriveFrames(d1, d2, sensor))
            why = self._check_values(cand.x_s, cand.p_h, status)
            if why is None:
                m = cand
        self._window[self._wi] = m is None
        self._wi = (self._wi + 1) % self._window.size
        self._filled = min(self._filled + 1, self._window.size)
        if m is not None:
            self._bad_run = 0
            self._check_trips(m)
            self._last = m
            return m, sw
        assert why is not None, "a cycle without a measurement has a reason"
        self._reject(*why)
        self._bad_run += 1
        self.counters.held_cycles += 1
        p = self.p
        if self._bad_run > p.max_missing:
            self.request_stop(
                StopReason.TPDO_LOSS,
                f"no valid measurement for {self._bad_run} cycles (last: {why[0].value})",
            )
        elif self._filled == self._window.size:
            rate = float(self._window.mean())
            if rate > p.max_missing_rate:
                self.request_stop(
                    StopReason.TPDO_RATE,
                    f"{rate:.0%} of the last {self._window.size} cycles without a valid "
                    "measurement",
                )
        last = self._last
        if last is None:
            return None, sw
        return Measurement(k, last.x_s, last.p_h, last.n_p, last.tau_el, fresh=False), sw

    def held_prediction(self, p_h_hat: float, n_d: float) -> None:
        """Blind is not safe: in a cycle that holds the measurement (:meth:`measurement` gave
        ``fresh=False``) the pressure is supervised although no frame shows it, by two
        predictions besides the held value (which was below the trip when it was fresh):

        * the controller's: ``p_h_hat`` [Pa] (NaN: a controller without a pressure model);
        * the worst case, the supervision's own: all the pump's flow into a blocked screw,
          eq. (4) with ``v_s = 0`` and ``eta_vol = 1``, ``dp_h/dt <= V_th (-n_p) / V_c``
          with the smallest compliance volume of the stroke (:attr:`dp_per_rev`), summed
          over the held cycles from the last measured pressure, at the faster of the last
          measured speed and the setpoint ``n_d`` [rev/s] sent this cycle (negative:
          injecting; the drive follows its setpoint and does not run beyond it).

        Either above ``p_trip``: the trip ``pressure_trip``. Called after the setpoint is
        sent (the trip takes effect at the end of the cycle, like every trip)."""
        last = self._last
        if last is None:
            return
        if self._bad_run == 1:  # the first held cycle of this run of them
            self._p_bound = last.p_h
        self._p_bound += self.dp_per_rev * max(0.0, -last.n_p, -n_d) * self.T_s
        p_trip = self.p_trip
        if p_h_hat > p_trip:  # NaN compares False
            what = f"predicted p_h {p_h_hat / 1e5:.2f} bar (the controller's model)"
        elif self._p_bound > p_trip:
            what = (
                f"worst-case p_h {self._p_bound / 1e5:.2f} bar (the pump's flow into a "
                "blocked screw)"
            )
        else:
            return
        self.request_stop(
            StopReason.PRESSURE_TRIP,
            f"{what} above the trip limit {p_trip / 1e5:.1f} bar while the measurement is held "
            f"({self._bad_run} cycles, last measured {last.p_h / 1e5:.2f} bar)",
        )  # fmt: skip

    def _check_values(self, x_s: float, p_h: float, status: int) -> tuple[Reject, str] | None:
        p = self.p
        if status & SENSOR_ERROR_BITS:
            return Reject.SENSOR_ERROR, f"sensor status 0x{status:02X}"
        if not -p.x_sensor_margin <= x_s <= self.x_max + p.x_sensor_margin:
            return Reject.OUT_OF_RANGE, f"x_s {x_s * 1e3:.3f} mm outside the encoder range"
        if not p.p_sensor_min <= p_h <= p.p_sensor_max:
            return Reject.OUT_OF_RANGE, f"p_h {p_h / 1e5:.2f} bar outside the transducer range"
        last = self._last
        if last is not None:
            held = self._bad_run + 1  # cycles since the last valid measurement
            if abs(x_s - last.x_s) > p.max_dx * held:
                return Reject.IMPLAUSIBLE, (
                    f"x_s jumps {(x_s - last.x_s) * 1e3:+.3f} mm in {held} cycle(s)"
                )
            if abs(p_h - last.p_h) > p.max_dp * held:
                return Reject.IMPLAUSIBLE, (
                    f"p_h jumps {(p_h - last.p_h) / 1e5:+.2f} bar in {held} cycle(s)"
                )
        return None

    def _check_trips(self, m: Measurement) -> None:
        p = self.p
        if m.p_h > self.p_trip:
            self.request_stop(
                StopReason.PRESSURE_TRIP,
                f"p_h {m.p_h / 1e5:.2f} bar above the trip limit {self.p_trip / 1e5:.1f} bar",
            )
        if not -p.stroke_margin <= m.x_s <= self.x_max + p.stroke_margin:
            self.request_stop(
                StopReason.STROKE,
                f"x_s {m.x_s * 1e3:.3f} mm outside the stroke 0..{self.x_max * 1e3:.1f} mm",
            )
        last = self._last
        if p.stuck_cycles and last is not None:
            turning = abs(m.n_p) > p.stuck_speed
            for j, (a, b) in enumerate(((m.x_s, last.x_s), (m.p_h, last.p_h))):
                self._stuck[j] = self._stuck[j] + 1 if (turning and a == b) else 0
                if self._stuck[j] >= p.stuck_cycles:
                    what = ("position", "pressure")[j]
                    self.request_stop(
                        StopReason.STUCK_SENSOR,
                        f"{what} reading unchanged for {self._stuck[j]} cycles at "
                        f"{abs(m.n_p) * 60:.0f} rpm",
                    )

    # -- the controller's output ----------------------------------------------------------------

    def setpoint(self, n_d: float, step_s: float, budget_s: float | None) -> float:
        """The setpoint to send for the controller's ``n_d`` [rev/s].

        ``step_s`` is how long the controller step took; ``budget_s`` the time it had (None in
        lockstep: no deadline).
        """
        p = self.p
        if budget_s is not None and step_s > budget_s:
            self.counters.overruns += 1
            self._overrun_run += 1
            if self._overrun_run >= p.max_overruns:
                self.request_stop(
                    StopReason.CONTROLLER_OVERRUN,
                    f"{self._overrun_run} controller steps in a row over "
                    f"{budget_s * 1e6:.0f} us (last {step_s * 1e6:.0f} us)",
                )
        else:
            self._overrun_run = 0
        try:
            valid = math.isfinite(n_d) and abs(n_d) <= 2.0 * self.n_max
        except (OverflowError, TypeError):  # an int beyond any float, or not a number at all
            valid = False
        if valid:
            self._invalid_run = 0
            self._last_n = n_d
            return n_d
        self._invalid_run += 1
        self._reject(Reject.BAD_SETPOINT, f"controller returned {n_d!r} rev/s")
        if self._invalid_run >= p.max_invalid_setpoints:
            self.request_stop(
                StopReason.CONTROLLER_INVALID,
                f"{self._invalid_run} invalid setpoints in a row (last {n_d!r})",
            )
        return self.safe_setpoint()

    def safe_setpoint(self) -> float:
        """The last valid setpoint, one deceleration step closer to 0 [rev/s]."""
        n = self._last_n
        step = self.dn_stop
        n = n - step if n > step else n + step if n < -step else 0.0
        self._last_n = n
        return n

    def summary(self) -> dict:
        """For ``metrics.json``: trip, rejections, held cycles, overruns."""
        t = self.trip
        return {
            "stop_reason": t.reason.value if t else None,
            "stop_cycle": t.k if t else None,
            "stop_detail": t.detail if t else None,
            "held_cycles": self.counters.held_cycles,
            "overruns": self.counters.overruns,
            "rejected": dict(self.counters.rejected),
            "foreign": dict(self.counters.foreign),
            "events": len(self.events),
        }


def _echo_offset(codec: FrameCodec, cob_id: int) -> int | None:
    """The byte offset of the SYNC counter echo in the TPDO ``cob_id``; None if the frame has
    no echo or the SYNC no counter (then an echo is the node's own count, no proof of which
    SYNC the frame answers)."""
    if not codec.sync_overflow:
        return None
    for f in codec.frames[cob_id].fields:
        if f.name == "counter":
            return f.entry.offset_bits // 8
    return None


def safe_stop(
    bus: can.BusABC,
    codec: FrameCodec,
    counter: int,
    *,
    cycles: int,
    T_s: float,
    quick_stop: bool = True,
    lockstep: bool = False,
    on_frame: Callable[[can.Message], None] | None = None,
) -> int:
    """Stop the drive: ``cycles`` SYNCs, each followed by the RPDO with target speed 0.

    Parameters
    ----------
    bus
        The cyclic bus.
    codec
        The frame codec.
    counter
        SYNC counter of the last cycle sent.
    cycles
        SYNCs to send.
    T_s
        Cycle time [s]; the SYNCs are paced by it unless ``lockstep``.
    quick_stop
        Controlword 'quick stop' (transition 11) instead of 'enable operation'.
    lockstep
        Wait up to 2 ms for the drive's frames instead of pacing by the wall clock.
    on_frame
        Called with every frame sent and received (the frame log).

    Returns
    -------
    int
        The last SYNC counter sent. Send errors are counted in the log, never raised: the stop
        must go on when the bus is in trouble.
    """
    word = CW_QUICK_STOP if quick_stop else CW_ENABLE_OPERATION
    failed = 0
    for _ in range(cycles):
        counter = codec.next_sync_counter(counter)
        for aid, data in (
            (codec.sync_id, codec.encode_sync(counter)),
            (codec.rpdo_id, codec.encode_setpoint(0.0, word, counter)),
        ):
            msg = can.Message(
                arbitration_id=aid, data=data, is_extended_id=False, timestamp=time.time()
            )
            try:
                bus.send(msg)
            except can.CanError:
                failed += 1
                continue
            if on_frame is not None:
                on_frame(msg)
        t_next = time.monotonic() + T_s
        while True:
            wait = 0.002 if lockstep else t_next - time.monotonic()
            try:
                rx = bus.recv(max(wait, 0.0))
            except can.CanError:
                rx = None
            if rx is None:
                break
            if on_frame is not None:
                on_frame(rx)
        if not lockstep:
            rest = t_next - time.monotonic()
            if rest > 0:
                time.sleep(rest)
    if failed:
        log.warning("stop: %d frames could not be sent", failed)
    return counter


__all__ = [
    "CW_ENABLE_OPERATION",
    "CW_QUICK_STOP",
    "RX_COMPLETE",
    "RX_OTHER",
    "RX_TPDO",
    "SENSOR_ERROR_BITS",
    "Reject",
    "SafetyCounters",
    "SafetyEvent",
    "SafetyMonitor",
    "StopReason",
    "Trip",
    "safe_stop",
]
