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

It gets its bus and its clock from the caller: with ``lockstep=True`` the next SYNC goes out as
soon as the setpoint is sent (virtual time, deterministic on a loaded machine), otherwise SYNC
goes out on absolute deadlines ``t0 + k T_s`` (sleep to shortly before, then spin).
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

import can
import numpy as np

from immhil.bus.codec import FrameCodec
from immhil.bus.errframes import is_rx_overrun
from immhil.control.controller import Measurement
from immhil.control.references import Phase, expected_cycles, max_cycles, progress_total
from immhil.gateway.decode import GatewayCodec
from immhil.gateway.safety import RX_COMPLETE, RX_TPDO, SafetyMonitor, StopReason, safe_stop
from immhil.record.metrics import interpolate_held, run_metrics
from immhil.record.run import ReferenceColumns, RunRecord, controller_values
from immhil.record.schema import CONTROLLER_COLUMNS, GATEWAY_ONLY, PHASE_CODE, TIMING_COLUMNS
from immhil.rt import realtime

log = logging.getLogger(__name__)

CYCLE_COLUMNS = (
    "phase", "x_s", "p_h", "n_p", "tau_el", "n_p_d", *CONTROLLER_COLUMNS,
    *GATEWAY_ONLY, *TIMING_COLUMNS,
)  # fmt: skip
"""The columns the loop writes per cycle (:meth:`CyclicLoop._record`), in row order; the
reference columns of ``cycles.csv`` are derived (:class:`~immhil.record.run.ReferenceColumns`)."""

_DONE = PHASE_CODE[Phase.DONE]


class EndReason(enum.Enum):
    """How the cyclic phase ended (``metrics["stop_reason"]``: None for :attr:`DONE`; a trip
    gives the trip's :class:`~immhil.gateway.safety.StopReason` value instead)."""

    DONE = "done"  # the cycle completed (packing over)
    SIGNAL = "signal"  # SIGINT / SIGTERM: controlled ramp-down
    TRIP = "trip"  # the safety supervision stopped the machine
    FILL_TIMEOUT = "fill_timeout"  # filling did not reach switch-over in fill_timeout
    NO_MEASUREMENT = "no_measurement"  # no valid measurement to compute a setpoint from
    MAX_CYCLES = "max_cycles"  # the record's cycle budget ran out
    NOT_STARTED = "not_started"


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


@dataclass(frozen=True)
class LoopOptions:
    """How the loop runs one injection cycle (times in s)."""

    lockstep: bool = False
    """Virtual time: the next SYNC goes out when the setpoint is sent (deterministic)."""
    realtime_sched: bool = False
    """SCHED_FIFO on the gateway CPU for the cycle when permitted (:func:`immhil.rt.realtime`;
    real time only)."""
    safety: object | None = None
    """:class:`~immhil.config.SafetyParams` of the supervision (None: the built-in defaults)."""
    rx_deadline_s: float = 0.8e-3
    """Receive deadline after SYNC in real time; the cycle holds the last measurement after."""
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
    """Accounting of one injection cycle on the bus."""

    cycles: int = 0
    deadline_misses: int = 0
    """Cycles whose RPDO went out after the next SYNC was due, or whose TPDOs were late."""
    rx_timeouts: int = 0
    """Cycles in which not all three TPDOs of the cycle arrived before the receive deadline."""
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
        Machine parameters, the scenario, and an object with ``step(Measurement) -> n_p^d``
        [rev/s] and ``phase`` (optionally ``last``, ``logic``).
    options
        :class:`LoopOptions` (None: the defaults, real time).
    drive_node, sensor_node
        CANopen node ids (EMCY and heartbeat supervision).
    clock
        ``now()`` and ``wait_until(t)``; default :class:`RealClock`.
    logger
        The run's logs (:class:`~immhil.gateway.runlog.RunLogger`), or None.
    stop
        Set from outside (SIGINT/SIGTERM): the cycle ends with the controlled ramp-down.
    """

    def __init__(
        self,
        bus: can.BusABC,
        codec: FrameCodec,
        machine: object,
        scenario: object,
        controller: object,
        options: LoopOptions | None = None,
        *,
        drive_node: int = 1,
        sensor_node: int = 2,
        clock: object | None = None,
        logger: object | None = None,
        stop: threading.Event | None = None,
    ) -> None:
        from immhil.config import SafetyParams

        options = options if options is not None else LoopOptions()
        self.bus, self.codec, self.opts = bus, codec, options
        self.machine, self.scenario, self.controller = machine, scenario, controller
        self.clock = clock or RealClock()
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
        self.logic = getattr(controller, "logic", None)
        self.counter = 0
        self.t0 = 0.0
        self.end = EndReason.NOT_STARTED

    # -- the run --------------------------------------------------------------------------------
    def run(self, progress: Callable[[int, int], None] | None = None) -> LoopResult:
        """Run the cycle, stop the drive (ramp-down or quick stop), return the result.

        ``progress(k, k_max)`` is called from a thread of its own a few times a second.
        """
        o = self.opts
        rt = realtime() if (o.realtime_sched and not o.lockstep) else contextlib.nullcontext([])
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
                    signalled = self._cycles()
                self._stop(signalled)
            finally:
                if self.logger is not None:
                    self.logger.follow(None)
        return self._result()

    def _cycles(self) -> bool:
        """The cyclic phase; True if it ended by the ``stop`` request."""
        bus, clock, mon = self.bus, self.clock, self.monitor
        while (old := bus.recv(0)) is not None:  # what is queued from before the cycle is
            if old.is_error_frame:  # never supervised (the frame log has it from its tap)
                self._bus_error(old)
        mon.start(clock.now())
        self.t0 = clock.now() + 2e-3
        T_s, stop, lockstep = self.T_s, self.stop, self.lockstep
        fill_timeout = self.opts.fill_timeout
        self.end = EndReason.MAX_CYCLES
        for k in range(self.record.max_cycles):
            if stop is not None and stop.is_set():
                self.end = EndReason.SIGNAL
                return True  # cycle k did not run
            t_sync, t_sent = self._sync(k)
            t_rx = self._receive(k, t_sent)
            m = self._measurement(k)
            if m is None:
                self.end = EndReason.TRIP if mon.trip is not None else EndReason.NO_MEASUREMENT
                return False  # cycle k sent no setpoint
            n_d, t_done, slack = self._control(m, t_sync)
            ph = self.controller.phase
            self._record(k, m, ph, n_d, slack, t_sent, t_rx, t_done)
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
                # of SYNCs (the late cycle counted its deadline miss already)
                self.t0 = now - k * T_s
                t_sync = now
            clock.wait_until(t_sync)
        msg = can.Message(
            arbitration_id=codec.sync_id,
            data=codec.encode_sync(counter),
            is_extended_id=False,
            timestamp=time.time(),
        )
        t_sent = clock.now()
        self.bus.send(msg)
        self.stats.frames_sent += 1
        self.monitor.begin_cycle(k, counter)
        return t_sync, t_sent

    def _receive(self, k: int, t_sent: float) -> float:
        """Receive until this cycle's TPDOs are complete or the deadline passes; every frame
        goes to the monitor. Returns the time the set was complete (``t_sent`` if never)."""
        bus, clock, mon, o = self.bus, self.clock, self.monitor, self.opts
        lockstep = self.lockstep
        # the first cycle waits like lockstep: there is no measurement to hold yet
        deadline = t_sent + (o.lockstep_timeout_s if (lockstep or k == 0) else o.rx_deadline_s)
        spin_end = t_sent + o.spin_rx_s
        stats = self.stats
        while True:
            now = clock.now()
            rem = deadline - now
            if rem <= 0:
                return t_sent
            # poll first: a thread blocked in select() takes ~0.2-0.4 ms to wake on a
            # virtual machine, more than the whole receive budget
            rx = bus.recv(0.0 if now < spin_end else rem)
            if rx is None:
                if now < spin_end:
                    continue
                return t_sent
            if rx.is_error_frame:  # no frame of a node: its id is the error class
                self._bus_error(rx)
                continue
            stats.frames_received += 1
            got = mon.frame(rx.arbitration_id, rx.data, now)
            if got == RX_COMPLETE:
                return clock.now()
            if got == RX_TPDO and lockstep and k > 0:
                # the drive answers this SYNC: the rest of its burst follows within
                # microseconds, so a frame still missing after the settle time is lost
                deadline = min(deadline, now + o.lockstep_settle_s)

    def _bus_error(self, msg: can.Message) -> None:
        """An error frame on the cyclic bus: counted and noted, never supervised as a frame
        (the TPDOs an overrun lost are caught by the TPDO-loss supervision)."""
        self.stats.bus_errors += 1
        data = bytes(msg.data or b"").hex()
        if is_rx_overrun(msg):
            self.monitor.note(
                "bus:overrun", f"receiver overrun on the cyclic bus: frames lost (data {data})"
            )
        else:
            self.monitor.note(
                "bus:error", f"error frame 0x{msg.arbitration_id:03X} on the cyclic bus ({data})"
            )

    def _measurement(self, k: int) -> Measurement | None:
        """The supervised measurement of cycle ``k`` (fresh or held); None: the cycle sends
        no setpoint (a trip, or no valid measurement yet)."""
        mon = self.monitor
        mon.check_heartbeats(self.clock.now())
        m, _ = mon.measurement(k)
        if m is None or not m.fresh:
            self.stats.rx_timeouts += 1
            if not self.lockstep:
                self.stats.deadline_misses += 1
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
        out = can.Message(
            arbitration_id=self.codec.rpdo_id,
            data=self.gw.setpoint(n_d, counter),
            is_extended_id=False,
            timestamp=time.time(),
        )
        self.bus.send(out)
        t_done = clock.now()
        self.stats.frames_sent += 1
        if self.lockstep:
            return n_d, t_done, 0.0
        slack = t_sync + self.T_s - t_done
        if slack < 0:
            self.stats.deadline_misses += 1
        return n_d, t_done, slack

    def _record(
        self, k: int, m: Measurement, ph: Phase, n_d: float, slack: float, t_sent: float,
        t_rx: float, t_done: float,
    ) -> None:  # fmt: skip
        """One row of the run record (:data:`CYCLE_COLUMNS`)."""
        self.record.row(k, (
            PHASE_CODE[ph], m.x_s, m.p_h, m.n_p, m.tau_el, n_d,
            *controller_values(self.controller, self.logic, k),
            slack * 1e6, (t_rx - t_sent) * 1e6, 1.0 if m.fresh else 0.0,
            t_sent, (t_done - t_sent) * 1e6,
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
            if signalled:
                mon.note(f"stop:{StopReason.SIGNAL.value}", "SIGINT/SIGTERM: ramp-down")
            safe_stop(
                self.bus, self.codec, self.counter, cycles=o.ramp_down_cycles, T_s=self.T_s,
                quick_stop=False, lockstep=self.lockstep,
            )  # fmt: skip

    def _result(self) -> LoopResult:
        """Metrics from the received signals (held cycles interpolated), stats, record."""
        n = self.record.n
        stats, mon, sc, gw = self.stats, self.monitor, self.scenario, self.gw
        stats.cycles = n
        safety = mon.summary()
        name = getattr(self.controller, "name", "?")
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
            "setpoints_sha256": gw.setpoints_sha256,
            "completed": bool(cols["phase"][-1] == _DONE) and mon.trip is None,
            "stop_reason": stop_reason,
            "frames_sent": stats.frames_sent, "frames_received": stats.frames_received,
            "bus_errors": stats.bus_errors,
            "mode": "lockstep" if self.lockstep else "real-time", "safety": safety,
        })  # fmt: skip
        if not self.lockstep:
            metrics["timing"] = _timing(cols)
        return LoopResult(metrics, stats, self.record, safety)


def _timing(cols: dict) -> dict:
    """Deadline slack and receive latency of a real-time run [us]."""
    s, lat = cols["slack_us"], cols["rx_latency_us"]
    return {
        "slack_median_us": float(np.median(s)), "slack_min_us": float(s.min()),
        "rx_latency_median_us": float(np.median(lat)),
        "rx_latency_p99_us": float(np.percentile(lat, 99)),
    }  # fmt: skip


__all__ = [
    "CYCLE_COLUMNS",
    "CycleStats",
    "CyclicLoop",
    "EndReason",
    "LoopOptions",
    "LoopResult",
    "RealClock",
]
