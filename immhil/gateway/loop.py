"""The gateway's cyclic loop: one injection cycle at 1 kHz on the cyclic bus.

The loop only orchestrates (docs/design.md section 2): on cycle ``k`` it sends SYNC
(:meth:`CyclicLoop._sync`), receives the three TPDOs of cycle ``k`` (the SYNC counter they
echo tells fresh from stale, :meth:`~CyclicLoop._receive`), has them supervised and decoded by
the :class:`~immhil.gateway.safety.SafetyMonitor`, runs the controller and sends the RPDO
(:meth:`~CyclicLoop._control`), writes one row of its preallocated run record
(:meth:`~CyclicLoop._record`), and at the end ramps the drive down or stops it
(:meth:`~CyclicLoop._stop`). Everything that the next setpoint does not need is done after
the cycle or by another thread: the references of the record are derived from it, the log
writer (:class:`~immhil.gateway.runlog.RunLogger`) formats the rows and events, a progress bar
polls the record's row count. The loop does nothing for the frame log: that is a listener of
its own on the bus (a tap, read by the log writer), which sees every frame in bus order.

An error frame on the cyclic bus (python-can ``is_error_frame``; SocketCAN's controller
overrun ``CAN_ERR_CRTL``/``CAN_ERR_CRTL_RX_OVERFLOW`` when the loop's receive buffer
overflowed) is no CAN frame of any node: it is never decoded or supervised as one (its
``arbitration_id`` 0x004 is the error class, not a COB-ID), only counted (``bus_errors``) and
noted as the event ``bus:overrun`` (``bus:error`` for another error class). It is no trip:
the TPDOs that were lost are caught by the TPDO-loss supervision.

The cyclic frames take the direct path of an ``immhil_unix`` bus
(:meth:`~immhil.bus.unixcan.UnixCanBus.send_raw`, :meth:`~immhil.bus.unixcan.UnixCanBus.recv_raw`:
no python-can message per frame, the same frames for every other listener); any other bus, or
one whose ``send``/``recv`` were replaced on the instance (a spy), goes through python-can's
``send``/``recv`` (:func:`~immhil.bus.cyclic.cyclic_io`).

It gets its bus and its clock from the caller: with ``lockstep=True`` the next SYNC goes out as
soon as the setpoint is sent (virtual time, deterministic on a loaded machine), otherwise SYNC
goes out on absolute deadlines ``t0 + k T_s`` (sleep to shortly before, then spin).

The receive deadline in real time follows the protocol (docs/realtime.md): the TPDOs of SYNC
``k`` are taken until the slot of SYNC ``k+1`` minus the control budget
(:class:`ControlBudget`: the running p99 of what the loop took from the end of the receive to
the RPDO sent, plus a margin), so that the RPDO still reaches the drive before SYNC ``k+1``
(an RPDO after it is latched one SYNC later). Timing is counted per cycle, once
(:class:`CycleStats`): TPDOs that never came, TPDOs that came too late for their cycle, RPDOs
sent after the next SYNC was due, SYNCs sent late.
"""

from __future__ import annotations

import contextlib
import enum
import gc
import logging
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import can
import numpy as np

from immhil.bus.codec import FrameCodec
from immhil.bus.cyclic import cyclic_io
from immhil.bus.errframes import is_rx_overrun
from immhil.bus.unixcan import RAW_ERR_FLAG, RAW_ID_MASK
from immhil.control.controller import Measurement
from immhil.control.references import Phase, expected_cycles, max_cycles, progress_total
from immhil.gateway.decode import GatewayCodec
from immhil.gateway.safety import RX_COMPLETE, RX_TPDO, SafetyMonitor, StopReason, safe_stop
from immhil.record.metrics import interpolate_held, run_metrics
from immhil.record.run import ReferenceColumns, RunRecord, controller_values
from immhil.record.schema import CONTROLLER_COLUMNS, GATEWAY_ONLY, PHASE_CODE, TIMING_COLUMNS
from immhil.rt import Placement, realtime

if TYPE_CHECKING:
    from immhil.config import MachineParams, SafetyParams, ScenarioParams
    from immhil.control.controller import Controller
    from immhil.gateway.runlog import RunLogger
    from immhil.signals import StopRequest

log = logging.getLogger(__name__)

LOOP_TIMING_COLUMNS = ("slot_s", "rx_deadline_us", "control_us", "rx_complete", "tpdo_late")
"""In-memory timing columns of the loop (never in ``cycles.csv``): the SYNC slot [s], the
receive deadline after the SYNC was sent [us], end of the receive -> RPDO sent [us], 1 if the
three TPDOs came before the deadline, 1 if they did not but came later (set at the end)."""
CYCLE_COLUMNS = (
    "phase", "x_s", "p_h", "n_p", "tau_el", "n_p_d", *CONTROLLER_COLUMNS,
    *GATEWAY_ONLY, *TIMING_COLUMNS, *LOOP_TIMING_COLUMNS,
)  # fmt: skip
"""The columns the loop writes per cycle (:meth:`CyclicLoop._record`), in row order; the
reference columns of ``cycles.csv`` are derived (:class:`~immhil.record.run.ReferenceColumns`)."""

_DONE = PHASE_CODE[Phase.DONE]


class EndReason(enum.Enum):
    """How the cyclic phase ended (``metrics["stop_reason"]``: None for :attr:`DONE`; a trip
    gives the trip's :class:`~immhil.gateway.safety.StopReason` value instead)."""

    DONE = "done"  # the cycle completed (packing over)
    SIGNAL = "signal"  # SIGINT / SIGTERM: controlled ramp-down
    WRITE_FAILED = "write_failed"  # a log file could not be written: controlled ramp-down
    TRIP = "trip"  # the safety supervision stopped the machine
    FILL_TIMEOUT = "fill_timeout"  # filling did not reach switch-over in fill_timeout
    NO_MEASUREMENT = "no_measurement"  # no valid measurement to compute a setpoint from
    MAX_CYCLES = "max_cycles"  # the record's cycle budget ran out
    NOT_STARTED = "not_started"


class Clock(Protocol):
    """The loop's time: :class:`RealClock`, or a test's virtual clock."""

    def now(self) -> float:
        """The time [s]."""
        ...

    def wait_until(self, t: float) -> None:
        """Return at (just after) ``t``."""
        ...


class RealClock:
    """Wall clock of the real-time loop: monotonic seconds, sleep-then-spin waiting."""

    spin_s = 300e-6
    """Sleep until this long before a deadline, then spin (time.sleep overshoots ~100 us)."""

    def now(self) -> float:
        """Monotonic time [s]."""
        return time.perf_counter()

    def wait_until(self, t: float) -> None:
        """Return at (just after) ``t``."""
        d = t - time.perf_counter() - self.spin_s
        if d > 0:
            time.sleep(d)
        while time.perf_counter() < t:
            pass


class ControlBudget:
    """The time the loop keeps for the work after the receive: measurement, controller step,
    RPDO out [s]. The receive deadline of cycle ``k`` is SYNC ``k+1``'s slot minus it.

    Measured while the loop runs: :attr:`value` is the p99 of the last ``window`` cycles'
    work (end of the receive -> RPDO sent, GIL hand-overs and preemptions included) plus
    ``margin``, at least ``floor``, at most ``cap``, recomputed every ``every`` cycles after
    the RPDO is out (a partial sort of a preallocated window); ``initial`` until then. With
    ``fixed`` it is that and nothing is measured.

    Parameters
    ----------
    fixed
        A budget given by the caller (:attr:`LoopOptions.control_budget_s`), or None.
    initial, margin, floor, cap
        The figures above [s] (:data:`BUDGET_INITIAL_S` and the like).
    window, every
        Cycles the p99 is taken over, and how often it is recomputed.
    """

    __slots__ = ("_n", "_scratch", "_w", "cap", "every", "fixed", "floor", "margin", "value")

    def __init__(
        self, fixed: float | None = None, *, initial: float = 0.0, margin: float = 0.0,
        floor: float = 0.0, cap: float = 1.0, window: int = 1024, every: int = 128,
    ) -> None:  # fmt: skip
        self.fixed = fixed
        self.margin, self.floor, self.cap, self.every = margin, floor, cap, every
        self.value = fixed if fixed is not None else min(max(initial, floor), cap)
        self._w = np.zeros(window)
        self._scratch = np.zeros(window)
        self._n = 0

    def add(self, work_s: float) -> None:
        """One cycle's work [s] (called after the RPDO is out)."""
        n = self._n
        self._w[n % self._w.size] = work_s
        self._n = n = n + 1
        if n % self.every == 0 and self.fixed is None:
            m = min(n, self._w.size)
            a = self._scratch[:m]
            a[:] = self._w[:m]
            i = int(0.99 * (m - 1))
            a.partition(i)
            self.value = min(max(float(a[i]) + self.margin, self.floor), self.cap)


BUDGET_INITIAL_S = 0.4e-3
"""Control budget of the first cycles, until the first p99 is measured (128 cycles)."""
BUDGET_MARGIN_S = 0.1e-3
"""Added to the measured p99 of the work (a preemption of the loop's CPU shorter than this
costs no RPDO)."""
BUDGET_FLOOR_S = 0.15e-3
"""The budget never goes below this: the TPDOs are taken until at most 0.85 ms after the
slot of a 1 ms cycle."""
BUDGET_CAP = 0.6
"""The budget never goes above this share of the cycle: the drive keeps at least 0.4 T_s to
answer (a controller slower than that is the controller-overrun supervision's)."""


@dataclass(frozen=True)
class LoopOptions:
    """How the loop runs one injection cycle (times in s)."""

    lockstep: bool = False
    """Virtual time: the next SYNC goes out when the setpoint is sent (deterministic)."""
    safety: SafetyParams | None = None
    """:class:`~immhil.config.SafetyParams` of the supervision (None: the built-in defaults)."""
    rx_deadline_s: float | None = None
    """A fixed receive deadline after the SYNC was sent, in real time (the rule before issue
    17 was 0.8 ms); None (default): the protocol's, SYNC ``k+1``'s slot minus the control
    budget (:class:`ControlBudget`). The cycle holds the last measurement after it."""
    control_budget_s: float | None = None
    """The control budget [s] (:class:`ControlBudget`); None (default): measured, the p99 of
    the work plus :data:`BUDGET_MARGIN_S`, from :data:`BUDGET_INITIAL_S` until measured."""
    late_sync_s: float = 0.5e-3
    """A SYNC sent more than this after its slot counts as late (``sync_late``)."""
    placement: Placement | None = None
    """Where the loop thread runs in real time (:func:`immhil.rt.realtime`), as decided once
    for the run (:func:`immhil.rt.decide`, said in one line by the command); None: the loop
    thread is not placed (lockstep, ``--no-realtime``). Ignored in lockstep."""
    lockstep_timeout_s: float = 2.0
    """Receive deadline in lockstep (and in the first cycle): long enough never to expire on a
    loaded machine unless frames are really lost ..."""
    lockstep_settle_s: float = 0.5
    """... shortened to this once a frame of the drive's answer has arrived."""
    fill_timeout: float = 10.0
    """Filling longer than this ends the cycle (a mold that never fills)."""
    ramp_down_cycles: int = 20
    """SYNCs of the controlled ramp-down after a normal end or a stop request."""
    spin_rx_s: float = 2e-3
    """The TPDOs are polled this long after SYNC before the loop blocks: waking a blocked
    thread costs 0.2-0.4 ms on a virtual machine."""
    switch_interval_s: float = 1e-4
    """Interpreter thread switch interval during the cycle: the GIL is handed to the loop
    thread within this when a frame arrives (the default 5 ms lets the log writer thread
    hold it across whole cycles)."""
    progress_s: float = 0.2
    """Period of the progress callback (called from its own thread)."""


@dataclass
class CycleStats:
    """Accounting of one injection cycle on the bus; each count counts cycles, once.

    ``deadline_misses`` = cycles with ``rx_timeouts`` or ``rpdo_late`` (one cycle with both
    counts once); ``rx_timeouts`` = ``tpdo_timeouts + tpdo_late``. In lockstep there are no
    deadlines: ``deadline_misses``, ``rpdo_late`` and ``sync_late`` stay 0.
    """

    cycles: int = 0
    deadline_misses: int = 0
    """Cycles whose TPDOs were not complete at the receive deadline, or whose RPDO went out
    after the next SYNC was due."""
    rx_timeouts: int = 0
    """Cycles in which not all three TPDOs of the cycle arrived before the receive deadline."""
    tpdo_timeouts: int = 0
    """... of which nothing more came (the TPDOs never came)."""
    tpdo_late: int = 0
    """... of which a frame came after the deadline (too late for the cycle)."""
    rpdo_late: int = 0
    """Cycles whose RPDO went out after SYNC ``k+1`` was due (the drive latches it a SYNC
    later)."""
    sync_late: int = 0
    """Cycles whose SYNC went out more than ``late_sync_s`` after its slot."""
    frames_sent: int = 0
    frames_received: int = 0
    """Frames received (error frames not included)."""
    bus_errors: int = 0
    """Error frames received on the cyclic bus (a receiver overrun: frames were lost)."""


@dataclass
class LoopResult:
    """What one injection cycle on the bus gives back."""

    metrics: dict
    """The metrics object (docs/design.md section 5), ``"safety"`` included."""
    stats: CycleStats
    record: RunRecord
    """The run record (:data:`CYCLE_COLUMNS` and the reference columns, SI); its timing
    columns ``sync_s`` and ``rpdo_us`` are not in ``cycles.csv``."""
    safety: dict
    """The :meth:`~immhil.gateway.safety.SafetyMonitor.summary`."""

    @property
    def columns(self) -> dict:
        """Column -> recorded values (SI); empty if no cycle sent a setpoint."""
        return self.record.columns() if self.record.n else {}


@contextlib.contextmanager
def _interpreter_for_the_loop(switch_s: float) -> Iterator[None]:
    """No garbage collection of the objects that exist now, a short thread switch interval."""
    gc.collect()
    gc.freeze()
    switch = sys.getswitchinterval()
    sys.setswitchinterval(switch_s)
    try:
        yield
    finally:
        gc.unfreeze()
        sys.setswitchinterval(switch)


@contextlib.contextmanager
def _progress_thread(
    progress: Callable[[int, int], None] | None, record: RunRecord, period: float,
    expected: int,
) -> Iterator[None]:  # fmt: skip
    """``progress(rows, max_cycles)`` every ``period`` from a thread of its own, and once at
    the end: never from the loop thread while it runs."""
    if progress is None:
        yield
        return
    done = threading.Event()

    def total() -> int:  # the nominal cycles, then just above the cycles run
        return progress_total(record.n, expected, record.max_cycles)

    def poll() -> None:
        while not done.wait(period):
            progress(record.n, total())

    th = threading.Thread(target=poll, name="immhil-progress", daemon=True)
    th.start()
    try:
        yield
    finally:
        done.set()
        th.join()
        progress(record.n, total())


class CyclicLoop:
    """One injection cycle (filling and packing) of ``scenario`` with ``controller`` on the
    cyclic bus, supervised by a :class:`~immhil.gateway.safety.SafetyMonitor`.

    Parameters
    ----------
    bus
        The cyclic bus (owned by the loop thread alone while it runs).
    codec
        The frame codec.
    machine, scenario, controller
        Machine parameters, the scenario, and the
        :class:`~immhil.control.controller.Controller` (``step(Measurement) -> n_p^d`` [rev/s],
        ``phase``, ``name``, ``last``, ``logic``).
    options
        :class:`LoopOptions` (None: the defaults, real time).
    drive_node, sensor_node
        CANopen node ids (EMCY and heartbeat supervision).
    clock
        ``now()`` and ``wait_until(t)``; default :class:`RealClock`.
    logger
        The run's logs (:class:`~immhil.gateway.runlog.RunLogger`), or None.
    stop
        The :class:`~immhil.signals.StopRequest` set from outside (SIGINT/SIGTERM): the cycle
        ends with the controlled ramp-down. So does a write of the ``logger`` that failed
        (its :attr:`~immhil.gateway.runlog.RunLogger.failure`, polled every cycle: a full
        disk): :attr:`EndReason.WRITE_FAILED`.
    """

    def __init__(
        self,
        bus: can.BusABC,
        codec: FrameCodec,
        machine: MachineParams,
        scenario: ScenarioParams,
        controller: Controller,
        options: LoopOptions | None = None,
        *,
        drive_node: int = 1,
        sensor_node: int = 2,
        clock: Clock | None = None,
        logger: RunLogger | None = None,
        stop: StopRequest | None = None,
    ) -> None:
        from immhil.config import SafetyParams

        options = options if options is not None else LoopOptions()
        self.bus, self.codec, self.opts = bus, codec, options
        self.machine, self.scenario, self.controller = machine, scenario, controller
        self.clock: Clock = clock or RealClock()
        self.logger, self.stop = logger, stop
        self.T_s = T_s = machine.drive.T_s
        self.lockstep = options.lockstep
        self.gw = GatewayCodec(codec)
        sp = options.safety if options.safety is not None else SafetyParams()
        self.monitor = SafetyMonitor(
            sp, machine, codec, drive_node=drive_node, sensor_node=sensor_node,
            now=self.clock.now(),
            # virtual time: a loaded machine may pause the fake inverter (and its heartbeat)
            # far longer than a real drive would, like the relaxed SYNC watchdog of lockstep
            heartbeat_timeout=max(sp.heartbeat_timeout, 1.0) if options.lockstep else None,
        )  # fmt: skip
        if logger is not None:
            self.monitor.on_event = logger.event
        k_max = max_cycles(scenario, T_s, options.fill_timeout)
        self.expected = expected_cycles(scenario, T_s, k_max)
        self.record = RunRecord(CYCLE_COLUMNS, k_max, ReferenceColumns.of(scenario, T_s))
        self.stats = CycleStats()
        self.budget = None if options.lockstep else 0.9 * T_s
        self.control = ControlBudget(
            options.control_budget_s, initial=BUDGET_INITIAL_S, margin=BUDGET_MARGIN_S,
            floor=BUDGET_FLOOR_S, cap=BUDGET_CAP * T_s,
        )  # fmt: skip
        self._send, self._recv, self.direct = cyclic_io(bus)
        self._sync_data: dict[int, bytes] = {}  # SYNC payload by counter (encoded once)
        self.rx_complete = False
        self.sync_skips = 0
        """SYNCs sent more than a period after their slot (the slots skipped, counted late)."""
        self.logic = controller.logic
        self.counter = 0
        self.t0 = 0.0
        self.w_sent = 0.0
        """Wall-clock time (the bus's timestamps) just before this cycle's SYNC was sent."""
        self.end = EndReason.NOT_STARTED

    # -- the run --------------------------------------------------------------------------------
    def run(self, progress: Callable[[int, int], None] | None = None) -> LoopResult:
        """Run the cycle, stop the drive (ramp-down or quick stop), return the result.

        ``progress(k, k_max)`` is called from a thread of its own a few times a second.
        """
        o = self.opts
        placement = None if o.lockstep else o.placement
        rt: contextlib.AbstractContextManager[list[str]] = (
            realtime(placement) if placement is not None else contextlib.nullcontext([])
        )
        with rt as notes:
            for note in notes:
                log.warning(note)
            if self.logger is not None:
                self.logger.follow(self.record)
            try:
                with (
                    _progress_thread(progress, self.record, o.progress_s, self.expected),
                    _interpreter_for_the_loop(o.switch_interval_s),
                ):
                    try:
                        signalled = self._cycles()
                    except BaseException:
                        self._quick_stop_on_error()
                        raise
                self._stop(signalled)
            finally:
                if self.logger is not None:
                    self.logger.follow(None)
        return self._result()

    def _cycles(self) -> bool:
        """The cyclic phase; True if it ended by a request to stop (the ``stop`` request, or
        the logger's failure: :attr:`end` says which)."""
        clock, mon, recv = self.clock, self.monitor, self._recv
        while (old := recv(0.0)) is not None:  # what is queued from before the cycle is
            if old[0] & RAW_ERR_FLAG:  # never supervised (the frame log has it from its tap)
                self._bus_error(old[0], old[2])
        mon.start(clock.now())
        self.t0 = clock.now() + 2e-3
        T_s, stop, lockstep, logger = self.T_s, self.stop, self.lockstep, self.logger
        fill_timeout = self.opts.fill_timeout
        self.end = EndReason.MAX_CYCLES
        for k in range(self.record.max_cycles):
            if stop is not None and stop.is_set():
                self.end = EndReason.SIGNAL
                return True  # cycle k did not run
            if logger is not None and logger.failure is not None:
                self.end = EndReason.WRITE_FAILED
                return True  # cycle k did not run: the logs cannot be written
            t_sync, t_sent = self._sync(k)
            deadline = self._rx_deadline(k, t_sync, t_sent)
            mon.receive_until(self.w_sent + (deadline - t_sent))
            t_rx = self._receive(k, t_sent, deadline)
            m = self._measurement(k)
            if m is None:
                self.end = EndReason.TRIP if mon.trip is not None else EndReason.NO_MEASUREMENT
                return False  # cycle k sent no setpoint
            n_d, t_done, slack = self._control(m, t_sync)
            if not lockstep:
                self.control.add(t_done - t_rx)
            if not m.fresh:  # blind is not safe: the model's pressure is supervised too
                mon.held_prediction(self.controller.predicted_p_h(), n_d)
            ph = self.controller.phase
            self._record(k, m, ph, n_d, slack, t_sync, t_sent, t_rx, t_done, deadline)
            if k == 0 and not lockstep:
                self.t0 = clock.now() + 0.5e-3 - T_s  # SYNC 1 half a millisecond from now
            if mon.trip is not None:
                self.end = EndReason.TRIP
                return False
            if ph is Phase.DONE:
                self.end = EndReason.DONE
                return False
            if ph is Phase.FILL and k * T_s >= fill_timeout:
                self.end = EndReason.FILL_TIMEOUT
                return False
        return False

    # -- one cycle ------------------------------------------------------------------------------
    def _sync(self, k: int) -> tuple[float, float]:
        """Wait for the SYNC slot of cycle ``k`` and send SYNC; returns (slot, sent) times."""
        clock, codec = self.clock, self.codec
        counter = self.counter = codec.next_sync_counter(self.counter)
        if self.lockstep:
            t_sync = clock.now()
        else:
            T_s = self.T_s
            t_sync = self.t0 + k * T_s
            now = clock.now()
            if now > t_sync + T_s:
                # more than a period late: skip the missed slots instead of sending a burst
                # of SYNCs (the late cycle counted its deadline miss already); this SYNC
                # counts as late, its slot is now
                self.t0 = now - k * T_s
                t_sync = now
                self.sync_skips += 1
            clock.wait_until(t_sync)
        data = self._sync_data.get(counter)
        if data is None:
            data = self._sync_data[counter] = codec.encode_sync(counter)
        t_sent = clock.now()
        self.w_sent = w_sent = time.time()  # the bus clock: its TPDOs are stamped after this
        self._send(codec.sync_id, data)
        self.stats.frames_sent += 1
        self.monitor.begin_cycle(k, counter, w_sent)
        return t_sync, t_sent

    def _rx_deadline(self, k: int, t_sync: float, t_sent: float) -> float:
        """The receive deadline of cycle ``k``: SYNC ``k+1``'s slot minus the control budget
        (or the fixed ``rx_deadline_s`` after the SYNC); lockstep and the first cycle wait up
        to ``lockstep_timeout_s`` (there is no measurement to hold yet)."""
        o = self.opts
        if self.lockstep or k == 0:
            return t_sent + o.lockstep_timeout_s
        if o.rx_deadline_s is not None:
            return t_sent + o.rx_deadline_s
        return t_sync + self.T_s - self.control.value

    def _receive(self, k: int, t_sent: float, deadline: float | None = None) -> float:
        """Receive until this cycle's TPDOs are complete or the deadline passes (default:
        :meth:`_rx_deadline` with the slot at ``t_sent``); every frame goes to the monitor.
        Returns when the receive ended (the set complete, or the deadline);
        :attr:`rx_complete` says which."""
        if deadline is None:
            deadline = self._rx_deadline(k, t_sent, t_sent)
        recv, clock, mon, o = self._recv, self.clock, self.monitor, self.opts
        lockstep = self.lockstep
        self.rx_complete = False
        spin_end = t_sent + o.spin_rx_s
        stats = self.stats
        while True:
            now = clock.now()
            rem = deadline - now
            if rem <= 0:
                return now
            # poll first: a thread blocked in select() takes ~0.2-0.4 ms to wake on a
            # virtual machine, more than the whole receive budget
            rx = recv(0.0 if now < spin_end else rem)
            if rx is None:
                if now < spin_end:
                    continue
                return clock.now()
            aid, _, data, stamp = rx
            if aid & RAW_ERR_FLAG:  # no frame of a node: its id is the error class
                self._bus_error(aid, data)
                continue
            stats.frames_received += 1
            got = mon.frame(aid, data, now, stamp)
            if got == RX_COMPLETE:
                self.rx_complete = True
                return clock.now()
            if got == RX_TPDO and lockstep and k > 0:
                # the drive answers this SYNC: the rest of its burst follows within
                # microseconds, so a frame still missing after the settle time is lost
                deadline = min(deadline, now + o.lockstep_settle_s)

    def _bus_error(self, can_id: int, data: bytes | bytearray) -> None:
        """An error frame on the cyclic bus (``can_id`` with the error flag): counted and
        noted, never supervised as a frame (the TPDOs an overrun lost are caught by the
        TPDO-loss supervision)."""
        self.stats.bus_errors += 1
        aid = can_id & RAW_ID_MASK
        msg = can.Message(arbitration_id=aid, is_error_frame=True, data=data or b"")
        hexdata = bytes(data or b"").hex()
        if is_rx_overrun(msg):
            self.monitor.note(
                "bus:overrun", f"receiver overrun on the cyclic bus: frames lost (data {hexdata})"
            )
        else:
            self.monitor.note(
                "bus:error", f"error frame 0x{aid:03X} on the cyclic bus ({hexdata})"
            )

    def _measurement(self, k: int) -> Measurement | None:
        """The supervised measurement of cycle ``k`` (fresh or held); None: the cycle sends
        no setpoint (a trip, or no valid measurement yet)."""
        mon = self.monitor
        mon.check_heartbeats(self.clock.now())
        m, _ = mon.measurement(k)
        if mon.trip is not None or m is None:
            if m is None and mon.trip is None:
                mon.request_stop(StopReason.TPDO_LOSS, f"no valid TPDOs in the first cycle {k}")
            return None
        return m

    def _control(self, m: Measurement, t_sync: float) -> tuple[float, float, float]:
        """Controller step, supervised setpoint, RPDO out; returns the setpoint [rev/s], the
        time it was sent and the slack to the next SYNC slot [s] (0 in lockstep)."""
        mon, clock, counter = self.monitor, self.clock, self.counter
        t_step = time.perf_counter()
        n_c = self.controller.step(m)
        n_d = mon.setpoint(n_c, time.perf_counter() - t_step, self.budget)
        self._send(self.codec.rpdo_id, self.gw.setpoint(n_d, counter))
        t_done = clock.now()
        self.stats.frames_sent += 1
        if self.lockstep:
            return n_d, t_done, 0.0
        return n_d, t_done, t_sync + self.T_s - t_done

    def _record(
        self, k: int, m: Measurement, ph: Phase, n_d: float, slack: float, t_sync: float,
        t_sent: float, t_rx: float, t_done: float, deadline: float,
    ) -> None:  # fmt: skip
        """One row of the run record (:data:`CYCLE_COLUMNS`); ``rx_latency_us`` is 0 for a
        cycle whose TPDOs did not come complete (``rx_complete`` 0)."""
        complete = self.rx_complete
        self.record.row(k, (
            PHASE_CODE[ph], m.x_s, m.p_h, m.n_p, m.tau_el, n_d,
            *controller_values(self.controller, self.logic, k),
            slack * 1e6, (t_rx - t_sent) * 1e6 if complete else 0.0, 1.0 if m.fresh else 0.0,
            t_sent, (t_done - t_sent) * 1e6,
            t_sync, (deadline - t_sent) * 1e6, (t_done - t_rx) * 1e6, 1.0 if complete else 0.0,
            0.0,
        ))  # fmt: skip

    # -- the end --------------------------------------------------------------------------------
    def _stop(self, signalled: bool) -> None:
        """Quick stop after a trip, else the controlled ramp-down (if a setpoint went out)."""
        mon, o = self.monitor, self.opts
        if mon.trip is not None:
            safe_stop(
                self.bus, self.codec, self.counter, cycles=mon.p.stop_cycles, T_s=self.T_s,
                quick_stop=True, lockstep=self.lockstep,
            )  # fmt: skip
        elif self.record.n > 0:
            if signalled and self.end is EndReason.WRITE_FAILED:
                why = self.logger.failure if self.logger is not None else None
                mon.note(f"stop:{EndReason.WRITE_FAILED.value}", f"{why}: ramp-down")
            elif signalled:
                mon.note(f"stop:{StopReason.SIGNAL.value}", "SIGINT/SIGTERM: ramp-down")
            safe_stop(
                self.bus, self.codec, self.counter, cycles=o.ramp_down_cycles, T_s=self.T_s,
                quick_stop=False, lockstep=self.lockstep,
            )  # fmt: skip

    def _quick_stop_on_error(self) -> None:
        """An exception inside the cycle (a controller's bug, a bus that failed): the quick
        stop RPDOs go out as after a trip, if the bus still takes them; the session then
        secures the drive by SDO (:class:`~immhil.gateway.session.Session`)."""
        if self.record.n == 0:
            return
        try:
            safe_stop(
                self.bus, self.codec, self.counter, cycles=self.monitor.p.stop_cycles,
                T_s=self.T_s, quick_stop=True, lockstep=self.lockstep,
            )  # fmt: skip
        except Exception as err:  # the error that matters is the one being raised
            log.warning("the quick stop after an error in the cycle failed: %s", err)

    def _result(self) -> LoopResult:
        """Metrics from the received signals (held cycles interpolated), stats, record."""
        n = self.record.n
        stats, mon, sc, gw = self.stats, self.monitor, self.scenario, self.gw
        stats.cycles = n
        self._count()
        safety = mon.summary()
        name = self.controller.name
        end = self.end
        if end is EndReason.TRIP or mon.trip is not None:
            stop_reason = safety.get("stop_reason") or EndReason.TRIP.value
        else:
            stop_reason = None if end is EndReason.DONE else end.value
        if n <= 0:  # stopped before the first cycle sent a setpoint
            metrics = {
                "controller": name, "scenario": sc.name, "cycles": 0, "completed": False,
                "stop_reason": stop_reason,
                "deadline_misses": 0, "setpoints_sha256": gw.setpoints_sha256,
                "bus_errors": stats.bus_errors, "safety": safety,
            }  # fmt: skip
            return LoopResult(metrics, stats, self.record, safety)
        cols = self.record.columns()
        metrics = run_metrics(interpolate_held(cols), self.machine, sc, self.T_s)
        metrics.update({
            "controller": name, "scenario": sc.name, "mold": None, "cycles": n,
            "deadline_misses": stats.deadline_misses, "rx_timeouts": stats.rx_timeouts,
            "tpdo_timeouts": stats.tpdo_timeouts, "tpdo_late": stats.tpdo_late,
            "rpdo_late": stats.rpdo_late, "sync_late": stats.sync_late,
            "setpoints_sha256": gw.setpoints_sha256,
            "completed": bool(cols["phase"][-1] == _DONE) and mon.trip is None,
            "stop_reason": stop_reason,
            "frames_sent": stats.frames_sent, "frames_received": stats.frames_received,
            "bus_errors": stats.bus_errors,
            "mode": "lockstep" if self.lockstep else "real-time", "safety": safety,
        })  # fmt: skip
        if not self.lockstep:
            metrics["timing"] = _timing(cols, self.control.value)
        return LoopResult(metrics, stats, self.record, safety)

    def _count(self) -> None:
        """The timing counts of :attr:`stats` from the record, once per cycle, and the
        record's ``tpdo_late`` column from the late frames the monitor found."""
        n, o, stats = self.record.n, self.opts, self.stats
        if n <= 0:
            return
        full = self.record.arrays()
        complete = full["rx_complete"][:n] > 0.5
        late_col = full["tpdo_late"]
        for i in self.monitor.late_cycles:
            if 0 <= i < n and not complete[i]:
                late_col[i] = 1.0
        stats.rx_timeouts = int((~complete).sum())
        stats.tpdo_late = int((late_col[:n] > 0.5).sum())
        stats.tpdo_timeouts = stats.rx_timeouts - stats.tpdo_late
        if self.lockstep:
            return
        rpdo_late = full["slack_us"][:n] < 0
        stats.rpdo_late = int(rpdo_late.sum())
        stats.deadline_misses = int((rpdo_late | ~complete).sum())
        sync_late = full["sync_s"][:n] - full["slot_s"][:n] > o.late_sync_s
        stats.sync_late = int(sync_late.sum()) + self.sync_skips


def _timing(cols: dict, budget_s: float) -> dict:
    """Deadline slack, receive latency (of the cycles whose TPDOs came complete), receive
    deadline after SYNC and the control budget of a real-time run [us]."""
    s, lat = cols["slack_us"], cols["rx_latency_us"][cols["rx_complete"] > 0.5]
    dl, work = cols["rx_deadline_us"][1:], cols["control_us"]  # cycle 0 waits like lockstep
    out = {
        "slack_median_us": float(np.median(s)), "slack_min_us": float(s.min()),
        "rx_latency_median_us": float(np.median(lat)) if lat.size else None,
        "rx_latency_p99_us": float(np.percentile(lat, 99)) if lat.size else None,
        "control_p99_us": float(np.percentile(work, 99)),
        "control_budget_us": budget_s * 1e6,
    }  # fmt: skip
    if dl.size:
        out["rx_deadline_median_us"] = float(np.median(dl))
        out["rx_deadline_min_us"] = float(dl.min())
    return out


__all__ = [
    "BUDGET_CAP",
    "BUDGET_FLOOR_S",
    "BUDGET_INITIAL_S",
    "BUDGET_MARGIN_S",
    "CYCLE_COLUMNS",
    "LOOP_TIMING_COLUMNS",
    "ControlBudget",
    "CycleStats",
    "CyclicLoop",
    "EndReason",
    "LoopOptions",
    "LoopResult",
    "RealClock",
]
