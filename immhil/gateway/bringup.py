"""The gateway: bring-up of the drive over CANopen and the 1 kHz control loop on the bus.

Two python-can bus instances are opened on the same channel (docs/design.md sections 1-3):

* the service bus, owned by a :class:`canopen.Network` (its notifier thread): boot-up and
  heartbeat, NMT, SDO for identity, limits, cycle time, mode of operation, the CiA 402 state
  machine and the emulated screw start position;
* the cyclic bus, owned by the loop thread alone: SYNC out, TPDOs in, RPDO out. No notifier
  thread sits between a TPDO and the controller, and every frame the loop sees or sends goes
  to the frame log.

The loop only orchestrates: on cycle ``k`` it sends SYNC, receives the three TPDOs of cycle
``k`` (the SYNC counter they echo tells fresh from stale), decodes them
(:class:`~immhil.emulator.sync.GatewayCodec`), runs the controller, encodes and sends the RPDO,
and accounts deadline slack and receive latency. It gets its bus and its clock from the
caller: with ``lockstep=True`` the next SYNC goes out as soon as the setpoint is sent (virtual
time, deterministic on a loaded machine), otherwise SYNC goes out on absolute deadlines
``t0 + k T_s`` (sleep to shortly before, then spin).

Logging runs in a writer thread off the hot path (:class:`RunLogger`): every frame to a
python-can log (candump ``.log`` by default, ``.asc``/``.blf`` by extension) and one record
per cycle to ``cycles.csv``, both flushed in bounded intervals and closed on exit.
"""

from __future__ import annotations

import csv
import gc
import logging
import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from immhil.bus.cia402 import (
    CONTROLWORD_DISABLE_VOLTAGE,
    CONTROLWORD_ENABLE_OPERATION,
    CONTROLWORD_FAULT_RESET,
    CONTROLWORD_SHUTDOWN,
    CONTROLWORD_SWITCH_ON,
    STATUSWORD_FAULT,
    STATUSWORD_STATE_BITS,
    DriveState,
    state_from_statusword,
)
from immhil.bus.codec import FrameCodec, default_devices_dir
from immhil.bus.sdo import sdo_read, sdo_write, sdo_write_verify
from immhil.control.references import Phase, References, max_cycles
from immhil.errors import DriveFault, ImmHilError
from immhil.experiments.sim import COLUMNS, CSV_UNITS, PHASE_CODE, run_metrics
from immhil.gateway.decode import GatewayCodec
from immhil.gateway.safety import (
    RX_COMPLETE,
    RX_TPDO,
    SafetyEvent,
    SafetyMonitor,
    StopReason,
    safe_stop,
)
from immhil.rt import normal_scheduling, realtime, try_realtime
from immhil.units import UM

log = logging.getLogger(__name__)



# gateway-only columns of cycles.csv (beyond those the simulation has)
GW_COLUMNS = ("slack_us", "rx_latency_us", "fresh")
GW_UNITS = {
    "slack_us": ("slack_us", 1.0),
    "rx_latency_us": ("rx_latency_us", 1.0),
    "fresh": ("fresh", 1.0),
}
REC_COLUMNS = tuple(c for c in COLUMNS if not c.endswith("_true")) + GW_COLUMNS


def interpolate_held(cols: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The received signals with every held cycle (``fresh == 0``) interpolated linearly
    between the valid cycles around it, for the metrics: a held position repeated in the
    record would show as a stop and a jump of the screw (a velocity spike of tens of mm/s in
    the +-2 ms difference of :func:`immhil.record.metrics.screw_velocity`) that did not happen.
    ``cycles.csv`` keeps the values the controller was given."""
    fresh = cols.get("fresh")
    if fresh is None or fresh.size == 0:
        return cols
    ok = fresh > 0
    if ok.all() or not ok.any():
        return cols
    k = np.arange(fresh.size, dtype=float)
    out = dict(cols)
    for c in ("x_s", "p_h", "n_p", "tau_el"):
        out[c] = np.interp(k, k[ok], cols[c][ok])
    return out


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


class RunLogger:
    """Frame log and per-cycle CSV written by a thread; the loop only enqueues.

    Parameters
    ----------
    out_dir
        Directory for ``frames.<ext>`` and ``cycles.csv``.
    frame_log
        File name of the frame log; its extension picks the format (``.log`` candump,
        ``.asc``, ``.blf``).
    flush_s
        Both files are flushed at least this often: a crash loses at most this interval.
    """

    def __init__(self, out_dir: Path, frame_log: str = "frames.log", flush_s: float = 0.2) -> None:
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.frames_path = self.out_dir / frame_log
        self.csv_path = self.out_dir / "cycles.csv"
        self.flush_s = flush_s
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._writer = can.Logger(str(self.frames_path))
        self._csv = self.csv_path.open("w", newline="")
        self._rows = csv.writer(self._csv)
        names = [CSV_UNITS[c][0] if c in CSV_UNITS else GW_UNITS[c][0] for c in REC_COLUMNS]
        self._scale = [CSV_UNITS[c][1] if c in CSV_UNITS else GW_UNITS[c][1] for c in REC_COLUMNS]
        self._rows.writerow(names)
        self.events_path = self.out_dir / "events.csv"
        self._events_file = self.events_path.open("w", newline="")
        self._events = csv.writer(self._events_file)
        self._events.writerow(["cycle", "kind", "detail"])
        self.events_logged = 0
        self.frames_logged = 0
        self.rows_logged = 0
        self._thread = threading.Thread(target=self._run, name="immhil-log", daemon=True)
        self._closed = False
        self._thread.start()

    def frame(self, msg: can.Message) -> None:
        """Enqueue a frame (sent or received) for the frame log."""
        self._q.put(msg)

    def row(self, values: tuple) -> None:
        """Enqueue one cycle record (SI values in :data:`REC_COLUMNS` order)."""
        self._q.put(values)

    def event(self, ev: SafetyEvent) -> None:
        """Enqueue a safety event for ``events.csv`` (a rejected frame, a trip, a stop)."""
        self._q.put(ev)

    def _run(self) -> None:
        last_flush = time.monotonic()
        while True:
            try:
                batch = [self._q.get(timeout=self.flush_s)]
            except queue.Empty:
                batch = []
            while True:  # take what has queued up: one wake-up per batch, not per frame
                try:
                    batch.append(self._q.get_nowait())
                except queue.Empty:
                    break
            for item in batch:
                if item is _STOP:
                    self._flush()
                    return
                if isinstance(item, can.Message):
                    self._writer.on_message_received(item)
                    self.frames_logged += 1
                elif isinstance(item, SafetyEvent):
                    self._events.writerow([item.k, item.kind, item.detail])
                    self.events_logged += 1
                else:
                    self._rows.writerow(
                        [f"{v / s:.6g}" for v, s in zip(item, self._scale, strict=True)]
                    )
                    self.rows_logged += 1
            now = time.monotonic()
            if now - last_flush >= self.flush_s or not batch:
                self._flush()
                last_flush = now
            if batch:
                time.sleep(0.01)  # let the next batch build up (fewer GIL hand-overs)

    def _flush(self) -> None:
        self._csv.flush()
        self._events_file.flush()
        f = getattr(self._writer, "file", None)
        if f is not None and hasattr(f, "flush"):
            f.flush()

    def close(self) -> None:
        """Write what is queued, flush and close both files (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._q.put(_STOP)
        self._thread.join(timeout=10.0)
        self._writer.stop()
        self._csv.close()
        self._events_file.close()


_STOP = object()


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
    slack_us: list[float] = field(default_factory=list)
    """Time left to the next SYNC when the RPDO was sent [us] (negative: late)."""
    latency_us: list[float] = field(default_factory=list)
    """SYNC sent -> last TPDO of the cycle received [us]."""
    sync_s: list[float] = field(default_factory=list)
    """Clock time of every SYNC sent [s] (for the SYNC period jitter)."""
    rpdo_us: list[float] = field(default_factory=list)
    """SYNC sent -> RPDO sent [us]."""


class Gateway:
    """The master side: bring-up, cyclic control, shut-down.

    Parameters
    ----------
    service_bus, cyclic_bus
        Two python-can buses on the same channel (see the module docstring).
    machine
        Machine parameters (limits written to the drive, controller model).
    codec
        Frame codec.
    drive_node, sensor_node
        CANopen node ids.
    devices_dir
        Directory of the EDS files (object dictionaries of the remote nodes).
    """

    def __init__(
        self,
        service_bus: can.BusABC,
        cyclic_bus: can.BusABC,
        machine: object,
        codec: FrameCodec | None = None,
        *,
        drive_node: int = 1,
        sensor_node: int = 2,
        devices_dir: Path | None = None,
        sdo_timeout: float = 1.0,
    ) -> None:
        import canopen

        self.machine = machine
        self.codec = codec or FrameCodec.from_devices(
            devices_dir, rated_torque_Nm=machine.drive.tau_max
        )
        self.cyclic = cyclic_bus
        self.network = canopen.Network(service_bus)
        self.network.connect()
        ddir = Path(devices_dir) if devices_dir else default_devices_dir()
        self.drive = canopen.RemoteNode(drive_node, str(ddir / "drive.eds"))
        self.sensor = canopen.RemoteNode(sensor_node, str(ddir / "sensor.eds"))
        for node in (self.drive, self.sensor):
            self.network.add_node(node)
            node.sdo.RESPONSE_TIMEOUT = sdo_timeout
        self.identity: dict[str, dict[str, int | str]] = {}
        self.monitor: SafetyMonitor | None = None
        """The supervision of the last :meth:`run_cycle` (its trip, counters, events)."""

    # -- bring-up ------------------------------------------------------------------------------
    # the SDO helpers of immhil.bus.sdo, kept as methods for the callers that have a gateway
    @staticmethod
    def _sdo_read(node, index: int, sub: int = 0) -> int:
        return sdo_read(node, index, sub)

    @staticmethod
    def _sdo_write(
        node, index: int, sub: int, value: int, size: int, signed: bool = False
    ) -> None:
        sdo_write(node, index, sub, value, size, signed=signed)

    @staticmethod
    def _write_verify(
        node, index: int, sub: int, value: int, size: int, signed: bool = False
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

    def wait_for_nodes(self, timeout: float = 5.0) -> None:
        """Wait for a boot-up message or heartbeat of both nodes."""
        for node in (self.drive, self.sensor):
            try:
                node.nmt.wait_for_heartbeat(timeout)
            except Exception as err:
                raise DriveFault(
                    f"node {node.id} does not answer (no boot-up or heartbeat "
                    f"within {timeout:g} s)"
                ) from err

    def bring_up(self, timeout: float = 5.0) -> dict:
        """Nodes up, identity read, limits and cycle time written and verified, CSV mode,
        NMT operational, CiA 402 stepped to 'operation enabled'. Returns what was read."""
        self.wait_for_nodes(timeout)
        for name, node in (("drive", self.drive), ("sensor", self.sensor)):
            self.identity[name] = {
                "device_type": self._sdo_read(node, 0x1000),
                "vendor_id": self._sdo_read(node, 0x1018, 1),
                "product_code": self._sdo_read(node, 0x1018, 2),
                "revision": self._sdo_read(node, 0x1018, 3),
                "serial": self._sdo_read(node, 0x1018, 4),
            }
        from immhil.bus import driveparams

        # limits and cycle time from the machine YAML, written and read back (one table)
        rated_mNm = round(driveparams.download(self.drive, self.machine).rated_torque_Nm * 1e3)
        self._sdo_write(self.drive, 0x6060, 0, 9, 1, signed=True)  # cyclic synchronous velocity
        if self._sdo_read(self.drive, 0x6061) != 9:
            raise DriveFault("drive does not report cyclic synchronous velocity mode (0x6061)")
        for node in (self.drive, self.sensor):
            node.nmt.state = "OPERATIONAL"
        self.enable()
        return {"identity": self.identity, "rated_torque_mNm": rated_mNm}

    def enable(self) -> None:
        """CiA 402: fault reset if needed, then shutdown, switch on, enable operation."""
        sw = self.statusword()
        if sw & STATUSWORD_FAULT:
            self._sdo_write(self.drive, 0x6040, 0, CONTROLWORD_DISABLE_VOLTAGE, 2)
            self._sdo_write(self.drive, 0x6040, 0, CONTROLWORD_FAULT_RESET, 2)  # transition 15
        self._sdo_write(self.drive, 0x6040, 0, CONTROLWORD_SHUTDOWN, 2)  # transition 2
        self._expect_state(DriveState.READY_TO_SWITCH_ON)
        self._sdo_write(self.drive, 0x6040, 0, CONTROLWORD_SWITCH_ON, 2)  # transition 3
        self._expect_state(DriveState.SWITCHED_ON)
        self._sdo_write(self.drive, 0x6040, 0, CONTROLWORD_ENABLE_OPERATION, 2)  # transition 4
        self._expect_state(DriveState.OPERATION_ENABLED)

    def disable(self) -> None:
        """CiA 402: disable operation (5), then shutdown (8): power stage off, a safe state."""
        self._sdo_write(self.drive, 0x6040, 0, CONTROLWORD_SWITCH_ON, 2)
        self._sdo_write(self.drive, 0x6040, 0, CONTROLWORD_SHUTDOWN, 2)

    def secure(self) -> None:
        """After a safe stop: make sure the power stage is off without stepping toward
        'switched on'. A drive in 'fault' or 'switch on disabled' is left alone (a fault needs
        the operator's fault reset); any other state gets 'disable voltage' (CiA 402
        transitions 7, 9, 10 or 12), which ends in 'switch on disabled'."""
        state = state_from_statusword(self.statusword())
        if state in (DriveState.FAULT, DriveState.SWITCH_ON_DISABLED):
            return
        self._sdo_write(self.drive, 0x6040, 0, CONTROLWORD_DISABLE_VOLTAGE, 2)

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
    def run_cycle(
        self,
        scenario: object,
        controller: object,
        *,
        lockstep: bool = False,
        clock: RealClock | None = None,
        logger: RunLogger | None = None,
        safety: object | None = None,
        rx_deadline_s: float = 0.8e-3,
        lockstep_timeout_s: float = 2.0,
        lockstep_settle_s: float = 0.5,
        fill_timeout: float = 10.0,
        ramp_down_cycles: int = 20,
        spin_rx_s: float = 2e-3,
        stop: threading.Event | None = None,
        progress: Callable[[int, int], None] | None = None,
    ) -> dict:
        """Run one injection cycle (filling and packing) of ``scenario`` with ``controller``.

        Returns the metrics object (docs/design.md section 5) computed from the received signals,
        with ``"safety"``: the :class:`~immhil.gateway.safety.SafetyMonitor` summary. Every cycle goes
        through the monitor (``safety``: :class:`~immhil.config.SafetyParams`, default the
        built-in defaults): frames are validated before they reach the controller, a cycle
        without a valid set of TPDOs holds the last measurement (``fresh=False``), and a trip
        ends the cycle with :func:`~immhil.gateway.safety.safe_stop` (quick stop) instead of the
        normal ramp-down. The TPDOs are polled for ``spin_rx_s`` after SYNC before the loop
        blocks: waking a blocked thread costs 0.2-0.4 ms on a virtual machine. In lockstep
        the receive deadline is ``lockstep_timeout_s`` (virtual time; long enough never to
        expire on a loaded machine unless frames are really lost), shortened to
        ``lockstep_settle_s`` once a frame of the drive's answer has arrived.
        """
        from immhil.config import SafetyParams

        warm_up = getattr(controller, "warm_up", None)
        if warm_up is not None:
            warm_up()  # cheap once the numba cache is loaded
        self.set_start_position(scenario.x_start)
        d = self.machine.drive
        T_s = d.T_s
        codec = self.codec
        gw = GatewayCodec(codec)
        refs = References(scenario, T_s)
        k_max = max_cycles(scenario, T_s, fill_timeout)
        names = REC_COLUMNS
        cols = {c: np.full(k_max, np.nan) for c in names}
        stats = CycleStats()
        clock = clock or RealClock()
        sp = safety if safety is not None else SafetyParams()
        mon = SafetyMonitor(
            sp,
            self.machine,
            codec,
            drive_node=self.drive.id,
            sensor_node=self.sensor.id,
            now=clock.now(),
            # virtual time: a loaded machine may pause the fake inverter (and its heartbeat)
            # far longer than a real drive would, like the relaxed SYNC watchdog of lockstep
            heartbeat_timeout=max(sp.heartbeat_timeout, 1.0) if lockstep else None,
        )
        self.monitor = mon
        if logger:
            mon.on_event = logger.event
        gc.collect()
        gc.freeze()
        # hand the GIL to the loop thread within 0.1 ms when a frame arrives (the default
        # 5 ms switch interval lets the log writer thread hold it across whole cycles)
        switch = sys.getswitchinterval()
        sys.setswitchinterval(1e-4)
        sync_id, rpdo_id = codec.sync_id, codec.rpdo_id
        bus = self.cyclic
        while (old := bus.recv(0)) is not None:  # what is queued from before the cycle:
            if logger:  # logged (every frame on the bus is), never given to the monitor
                logger.frame(old)
        mon.start(clock.now())
        counter = 0
        t0 = clock.now() + 2e-3
        budget = None if lockstep else 0.9 * T_s
        k = 0
        signalled = False
        try:
            for k in range(k_max):
                if stop is not None and stop.is_set():
                    k -= 1  # cycle k did not run
                    signalled = True
                    break
                counter = codec.next_sync_counter(counter)
                t_sync = clock.now() if lockstep else t0 + k * T_s
                if not lockstep:
                    now = clock.now()
                    if now > t_sync + T_s:
                        # more than a period late: skip the missed slots instead of sending
                        # a burst of SYNCs (the late cycle counted its deadline miss already)
                        t0 = now - k * T_s
                        t_sync = now
                    clock.wait_until(t_sync)
                msg = can.Message(
                    arbitration_id=sync_id,
                    data=codec.encode_sync(counter),
                    is_extended_id=False,
                    timestamp=time.time(),
                )
                t_sent = clock.now()
                bus.send(msg)
                stats.frames_sent += 1
                if logger:
                    logger.frame(msg)
                mon.begin_cycle(k, counter)
                # the first cycle waits like lockstep: there is no measurement to hold yet
                wait = lockstep_timeout_s if (lockstep or k == 0) else rx_deadline_s
                deadline = t_sent + wait
                t_rx = t_sent
                spin_end = t_sent + spin_rx_s
                while True:
                    now = clock.now()
                    rem = deadline - now
                    if rem <= 0:
                        break
                    # poll first: a thread blocked in select() takes ~0.2-0.4 ms to wake on
                    # a virtual machine, more than the whole receive budget
                    rx = bus.recv(0.0 if now < spin_end else rem)
                    if rx is None:
                        if now < spin_end:
                            continue
                        break
                    stats.frames_received += 1
                    if logger:
                        logger.frame(rx)
                    got = mon.frame(rx.arbitration_id, rx.data, now)
                    if got == RX_COMPLETE:
                        t_rx = clock.now()
                        break
                    if got == RX_TPDO and lockstep and k > 0:
                        # the drive answers this SYNC: the rest of its burst follows within
                        # microseconds, so a frame still missing after the settle time is lost
                        deadline = min(deadline, now + lockstep_settle_s)
                mon.check_heartbeats(clock.now())
                m, _ = mon.measurement(k)
                fresh = m is not None and m.fresh
                if not fresh:
                    stats.rx_timeouts += 1
                    if not lockstep:
                        stats.deadline_misses += 1
                if mon.trip is not None or m is None:
                    if m is None and mon.trip is None:
                        mon.request_stop(
                            StopReason.TPDO_LOSS, f"no valid TPDOs in the first cycle {k}"
                        )
                    k -= 1  # cycle k sent no setpoint
                    break
                t_step = time.perf_counter()
                n_c = controller.step(m)
                n_d = mon.setpoint(n_c, time.perf_counter() - t_step, budget)
                data = gw.setpoint(n_d, counter)
                out = can.Message(
                    arbitration_id=rpdo_id, data=data, is_extended_id=False, timestamp=time.time()
                )
                bus.send(out)
                t_done = clock.now()
                stats.frames_sent += 1
                slack = (t_sync + T_s - t_done) if not lockstep else 0.0
                if not lockstep and slack < 0:
                    stats.deadline_misses += 1
                ph = controller.phase
                ctl = getattr(controller, "last", None)
                logic = getattr(controller, "logic", None)
                t_pack = logic.t_pack(k) if logic is not None else 0.0
                row = (
                    k, k * T_s, PHASE_CODE[ph], m.x_s, m.p_h, m.n_p, m.tau_el,
                    refs.x_d(k * T_s), refs.v_d(m.x_s),
                    refs.p_d(t_pack) if ph is not Phase.FILL else np.nan, scenario.p_limit,
                    getattr(ctl, "p_h_hat", np.nan), getattr(ctl, "q_no_hat", np.nan),
                    getattr(ctl, "c_no_hat", np.nan), n_d, getattr(ctl, "iterations", np.nan),
                    getattr(ctl, "solve_us", np.nan), t_pack,
                    slack * 1e6, (t_rx - t_sent) * 1e6, 1.0 if fresh else 0.0,
                )  # fmt: skip
                for name, v in zip(names, row, strict=True):
                    cols[name][k] = v
                if logger:
                    logger.frame(out)
                    logger.row(row)
                if k == 0 and not lockstep:
                    t0 = clock.now() + 0.5e-3 - T_s  # SYNC 1 half a millisecond from now
                stats.slack_us.append(slack * 1e6)
                stats.latency_us.append((t_rx - t_sent) * 1e6)
                stats.sync_s.append(t_sent)
                stats.rpdo_us.append((t_done - t_sent) * 1e6)
                if progress is not None and k % 100 == 0:
                    progress(k, k_max)
                if mon.trip is not None:
                    break
                if ph is Phase.DONE or (ph is Phase.FILL and k * T_s >= fill_timeout):
                    break
        finally:
            gc.unfreeze()
            sys.setswitchinterval(switch)
        n = k + 1
        stats.cycles = n
        trip = mon.trip
        on_frame = logger.frame if logger else None
        if trip is not None:
            safe_stop(
                bus, codec, counter, cycles=mon.p.stop_cycles, T_s=T_s, quick_stop=True,
                lockstep=lockstep, on_frame=on_frame,
            )  # fmt: skip
        elif n > 0:
            if signalled:
                mon.note(f"stop:{StopReason.SIGNAL.value}", "SIGINT/SIGTERM: ramp-down")
            safe_stop(
                bus, codec, counter, cycles=ramp_down_cycles, T_s=T_s, quick_stop=False,
                lockstep=lockstep, on_frame=on_frame,
            )  # fmt: skip
        self.last_stats = stats
        if n <= 0:  # stopped before the first cycle sent a setpoint
            self.last_columns = {}
            return {
                "controller": getattr(controller, "name", "?"),
                "scenario": scenario.name,
                "cycles": 0,
                "completed": False,
                "deadline_misses": 0,
                "setpoints_sha256": gw.setpoints_sha256,
                "safety": mon.summary(),
            }
        cols = {c: a[:n] for c, a in cols.items()}
        metrics = run_metrics(interpolate_held(cols), self.machine, scenario, T_s)
        metrics.update({
            "controller": getattr(controller, "name", "?"), "scenario": scenario.name,
            "mold": None, "cycles": n, "deadline_misses": stats.deadline_misses,
            "rx_timeouts": stats.rx_timeouts, "setpoints_sha256": gw.setpoints_sha256,
            "completed": bool(cols["phase"][-1] == PHASE_CODE[Phase.DONE]) and trip is None,
            "frames_sent": stats.frames_sent, "frames_received": stats.frames_received,
            "mode": "lockstep" if lockstep else "real-time", "safety": mon.summary(),
        })  # fmt: skip
        if stats.slack_us and not lockstep:
            s = np.array(stats.slack_us)
            lat = np.array(stats.latency_us)
            metrics["timing"] = {
                "slack_median_us": float(np.median(s)), "slack_min_us": float(s.min()),
                "rx_latency_median_us": float(np.median(lat)),
                "rx_latency_p99_us": float(np.percentile(lat, 99)),
            }  # fmt: skip
        self.last_columns = cols
        return metrics


__all__ = [
    "CycleStats",
    "Gateway",
    "ImmHilError",
    "RealClock",
    "RunLogger",
    "interpolate_held",
    "normal_scheduling",
    "realtime",
    "try_realtime",
]
