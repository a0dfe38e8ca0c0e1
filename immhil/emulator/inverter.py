"""The fake inverter: servo drive, sensor interface and injection unit as two CANopen slaves.

:class:`FakeInverter` composes the parts of :mod:`immhil.emulator` and routes the received
frames to them (docs/design.md sections 1-3): NMT to the nodes
(:class:`~immhil.emulator.node.CanopenNode`), SDO to canopen's SDO servers with the handlers
of :mod:`immhil.emulator.od`, SYNC, RPDOs and remote requests to
:class:`~immhil.emulator.pdo.PdoExchange`, which runs
:class:`~immhil.emulator.sync.DriveEmulation`; the SYNC watchdog
(:mod:`immhil.emulator.watchdog`), the event-driven TPDOs and the heartbeats run between
frames. The COB-IDs of SYNC and PDOs are those the nodes' communication objects hold now
(a master may change them, docs/canopen.md).
"""

from __future__ import annotations

import functools
import logging
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can

from immhil.bus.cia301 import (
    NmtService,
    cob_emcy,
    cob_heartbeat,
    cob_rpdo,
    cob_sdo_tx,
    cob_tpdo,
)
from immhil.bus.cia402 import DriveState
from immhil.bus.codec import FrameCodec
from immhil.bus.cyclic import cyclic_io, raw_can_id
from immhil.bus.eds import default_devices_dir
from immhil.bus.unixcan import RAW_EFF_FLAG, RAW_ERR_FLAG, RAW_ID_MASK, RAW_RTR_FLAG
from immhil.config import FaultPlan, MachineParams, MoldParams
from immhil.emulator.counters import InverterCounters
from immhil.emulator.cycles import InjectionCycles
from immhil.emulator.emcy import EmcyCause
from immhil.emulator.faults import FaultInjector
from immhil.emulator.limits import DriveLimits
from immhil.emulator.nmt import NmtSlaves
from immhil.emulator.node import CanopenNode, LoopNetwork
from immhil.emulator.od import MAX_DELAY_CYCLES, DriveObjects, SensorObjects, pressure_offset
from immhil.emulator.pdo import PdoExchange
from immhil.emulator.recorder import Recorder
from immhil.emulator.servo import ServoDrive, StopRamp
from immhil.emulator.sync import DriveEmulation
from immhil.emulator.watchdog import SyncWatchdog, WatchdogAlarm
from immhil.errors import BusError, ConfigError
from immhil.rt import OTHER, Side, SyncPacer, set_policy
from immhil.units import MM, UM

__all__ = ["FakeInverter"]

logger = logging.getLogger(__name__)

_IGNORED = RAW_ERR_FLAG | RAW_EFF_FLAG  # no frame of a CANopen node here (11-bit ids)

DRAIN_FRAMES = 1000
"""At most this many frames received before a stop are handled after it (a master that
still sends SYNCs at 1 kHz cannot keep :meth:`FakeInverter.serve` from returning)."""


def _codec(
    devices_dir: Path,
    drive_node: int,
    sensor_node: int,
    mappings: dict[str, tuple[int, ...]] | None,
    rated_torque_Nm: float,
) -> FrameCodec:
    return FrameCodec.from_devices(
        devices_dir, drive_node, sensor_node, rated_torque_Nm=rated_torque_Nm, mappings=mappings
    )


def _check_arguments(
    drive_node: int,
    sensor_node: int,
    delay_cycles: int | None,
    sync_timeout_ms: float | None,
    standstill_rpm: float,
    fault_reaction_max_s: float,
    poll_s: float,
) -> None:
    if drive_node == sensor_node:
        raise ConfigError("drive and sensor interface need different node ids", value=drive_node)
    if sync_timeout_ms is not None and not sync_timeout_ms > 0:
        raise ConfigError(
            "must be positive (None disables the watchdog)",
            key="sync_timeout_ms",
            value=sync_timeout_ms,
        )
    if delay_cycles is not None and (
        isinstance(delay_cycles, bool)
        or not isinstance(delay_cycles, int)
        or not 0 <= delay_cycles <= MAX_DELAY_CYCLES
    ):
        raise ConfigError(
            f"must be an integer 0..{MAX_DELAY_CYCLES}", key="delay_cycles", value=delay_cycles
        )
    if not standstill_rpm > 0 or not fault_reaction_max_s > 0 or not poll_s >= 0:
        raise ConfigError(
            "standstill_rpm and fault_reaction_max_s must be positive, poll_s and "
            "poll_window_s >= 0",
            value=(standstill_rpm, fault_reaction_max_s, poll_s),
        )


class FakeInverter:
    """Servo drive, sensor interface and injection unit as two CANopen slaves on one bus.

    Parameters
    ----------
    bus
        The open python-can bus (the caller shuts it down).
    machine, mold
        :class:`immhil.config.MachineParams` and :class:`immhil.config.MoldParams`.
    codec
        The frame codec of the default frames (the emulation encodes every SYNC into them; a
        TPDO mapped like one sends its bytes); default compiled from the EDS files with the
        machine's ``tau_max`` as rated torque (as ``immhil sim`` does). A codec built with
        other mappings (``FrameCodec.from_devices(mappings=...)``, e.g. for a drive EDS whose
        default mapping is not the frames') keeps them when 0x6076 rebuilds it.
    drive_node, sensor_node
        CANopen node ids.
    delay_cycles
        Setpoint delay line length ``D``; default the machine's.
    seed
        Noise seed of cycle 0 (cycle ``i`` uses ``seed + i``); None: noise free.
    sync_timeout_ms
        SYNC watchdog while the power stage is on [ms]; None disables it.
    record_path
        CSV file for the true plant states (:mod:`immhil.emulator.recorder`), or None.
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
        0 polls without blocking all the time.
    poll_window_s
        After each frame, :meth:`serve` polls the bus without blocking for this long [s]
        before it blocks again (0: never polls): a busy poll while the SYNCs come saves the
        wake-up of a blocked process (its cost on a virtual machine: docs/realtime.md, "The
        default arrangement"), and burns the CPU only then. Only with a CPU of its own
        (:func:`immhil.rt.decide`).
    pace
        The :class:`immhil.rt.Side` of a pacing fake inverter (``side.pace``), or None: while
        the SYNCs come regularly, :meth:`serve` sleeps until shortly before the next one and
        polls then (:class:`immhil.rt.SyncPacer`), as ``side.policy`` (SCHED_FIFO) with
        ``side.priority``; while it learns their pace it blocks as that; while none come, or
        faster than a sleep is worth (lockstep), it polls by ``poll_window_s`` as
        SCHED_OTHER. The process is placed by the caller; :meth:`serve` switches only the
        policy of its thread.
    faults
        A :class:`immhil.config.FaultPlan` to inject (:mod:`immhil.emulator.faults`), or None.
    fault_log
        CSV file for every injected fault, or None.

    Raises
    ------
    ConfigError
        For invalid arguments or device descriptions.
    """

    def __init__(
        self,
        bus: can.BusABC,
        machine: MachineParams,
        mold: MoldParams,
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
        poll_window_s: float = 0.0,
        faults: FaultPlan | None = None,
        fault_log: str | Path | None = None,
        pace: Side | None = None,
    ) -> None:
        _check_arguments(
            drive_node,
            sensor_node,
            delay_cycles,
            sync_timeout_ms,
            standstill_rpm,
            fault_reaction_max_s,
            min(poll_s, poll_window_s),
        )
        self.bus = bus
        self.machine = machine
        self.mold = mold
        self.devices_dir = Path(devices_dir) if devices_dir is not None else default_devices_dir()
        # a 0x6076 write rebuilds the codec: with the mappings of the one given
        mappings = None
        if codec is not None:
            mappings = {name: f.pdo.mapping for name, f in codec.layouts.items() if f.pdo}
        make_codec = functools.partial(_codec, self.devices_dir, drive_node, sensor_node, mappings)
        if codec is None:
            codec = make_codec(machine.drive.tau_max)
        if codec.rpdo_id != cob_rpdo(1, drive_node) or codec.sensor_tpdo_id != cob_tpdo(
            1, sensor_node
        ):
            raise ConfigError(
                "the codec was compiled for other node ids",
                value=(f"RPDO 0x{codec.rpdo_id:03X}", f"sensor TPDO 0x{codec.sensor_tpdo_id:03X}"),
            )
        self.seed = seed
        self.poll_s = float(poll_s)
        self.poll_window_s = float(poll_window_s)
        self.pace = pace if pace is not None and pace.pace else None
        self.pacer = SyncPacer() if self.pace is not None else None
        self.counters = InverterCounters()
        self._clock = clock
        self.network = LoopNetwork(bus, clock)
        self.drive_node = CanopenNode(
            self.network, drive_node, self.devices_dir / "drive.eds", "drive"
        )
        self.sensor_node = CanopenNode(
            self.network, sensor_node, self.devices_dir / "sensor.eds", "sensor"
        )
        self._nodes = (self.drive_node, self.sensor_node)
        self._sdo_nodes = {n.sdo_rx_id: n for n in self._nodes}
        self._own_ids = frozenset(
            cob(n.node_id) for n in self._nodes for cob in (cob_emcy, cob_sdo_tx, cob_heartbeat)
        )  # and the TPDOs' (PdoExchange.tx_ids): the CAN-IDs only the two nodes send
        delay = int(machine.drive.delay_cycles) if delay_cycles is None else int(delay_cycles)
        defaults = DriveLimits.from_machine(machine.drive, float(codec.rated_torque_Nm), delay)
        x_start = self.drive_node.default(0x2200) * UM
        self._cycles = cycles = InjectionCycles(
            machine,
            mold,
            codec,
            make_codec,
            defaults,
            seed,
            self.counters,
            x_start,
            pressure_offset(self.sensor_node),
        )
        self.watchdog = SyncWatchdog(
            None if sync_timeout_ms is None else float(sync_timeout_ms) / 1e3
        )
        self.servo = ServoDrive(self.drive_node, cycles, self.watchdog, self.counters, clock)
        self.servo.refresh()
        cycles.warm_up(x_start)
        self._recorder = Recorder(record_path) if record_path is not None else None
        self.injector: FaultInjector | None = None
        if faults is not None:
            self.injector = FaultInjector(
                faults, codec, machine.screw.x_max, defaults.T_s, log_path=fault_log
            )
        self._connect(codec, defaults, standstill_rpm, fault_reaction_max_s)
        self._booted = False
        self._closed = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.exception: BaseException | None = None
        """The exception that ended :meth:`serve` in the thread of :meth:`start`, if any."""

    def _connect(
        self,
        codec: FrameCodec,
        defaults: DriveLimits,
        standstill_rpm: float,
        fault_reaction_max_s: float,
    ) -> None:
        """Stop ramps, cyclic exchange, object handlers and NMT slaves around the emulation."""
        cycles = self._cycles
        self._ramp = StopRamp(
            self.servo,
            cycles,
            self.counters,
            self._recorder,
            standstill_rpm=standstill_rpm,
            max_s=fault_reaction_max_s,
        )
        self.pdo = PdoExchange(
            self.bus,
            self.drive_node,
            self.sensor_node,
            self.servo,
            self._ramp,
            cycles,
            self.counters,
            self._recorder,
            self.injector,
            self._clock,
        )
        drive_objects = DriveObjects(
            self.drive_node,
            self.servo,
            cycles,
            self.machine.screw.x_max,
            self.start_cycle,
            self.pdo.update,
        )
        SensorObjects(self.sensor_node, cycles, self.pdo.update)
        drive_objects.populate()
        self._nmt = NmtSlaves(
            self.drive_node,
            self.sensor_node,
            self.servo,
            cycles,
            drive_objects,
            self.pdo,
            defaults,
            float(codec.rated_torque_Nm),
            self._clock,
        )

    # -- life cycle -----------------------------------------------------------------------------

    def boot(self) -> None:
        """Power on: CiA 402 transitions 0 and 1, boot-up message and heartbeat per node."""
        if self._booted:
            return
        self._booted = True
        self.servo.power_on()
        for node in self._nodes:
            node.boot()
        self.pdo.update()
        self.network.run_periodic(self._clock())
        logger.info(
            "fake inverter up: drive node %d, sensor node %d on %s",
            self.drive_node.node_id,
            self.sensor_node.node_id,
            getattr(self.bus, "channel_info", self.bus),
        )

    def serve(self, stop: threading.Event | None = None) -> None:
        """Boot if needed, then receive and handle frames until ``stop`` is set; then the
        frames received by then (at most :data:`DRAIN_FRAMES`: an unconfirmed NMT command of
        the master's shut-down that came just before the stop, say), so that the record's
        exit row shows what the master's last commands did.

        The frames come by :func:`~immhil.bus.cyclic.cyclic_io`'s receive (on an
        ``immhil_unix`` bus its direct path, no python-can message per frame) to
        :meth:`handle_raw`.

        Raises
        ------
        BusError
            If the bus fails.
        """
        stop = self._stop if stop is None else stop
        self.boot()
        _, recv, _ = cyclic_io(self.bus)
        clock = self._clock
        pdo = self.pdo
        handle_raw = self.handle_raw
        check = self.check
        poll_s = self.poll_s
        window = self.poll_window_s
        pacer, side = self.pacer, self.pace
        counters = self.counters
        fifo = side is not None  # a pacer runs as side.policy while paced, else SCHED_OTHER
        now = clock()
        poll_until = -math.inf  # poll without blocking until then (a frame came lately)
        next_check = now  # while polling, check() at least every poll_s and when a TPDO is due
        while not stop.is_set():
            paced = None if pacer is None else pacer.wait(now)  # [s] 0 poll, inf block; None
            if side is not None and (paced is not None) != fifo:
                fifo = paced is not None
                note = set_policy(side.policy if fifo else OTHER, side.priority)
                if note:
                    logger.warning("fake inverter: %s", note)
            if paced is not None:
                timeout = paced if paced < poll_s else poll_s
            elif now < poll_until:
                timeout = 0.0
            else:
                timeout = poll_s
            if timeout and pdo.next_due < now + timeout:  # an event-driven TPDO is due first
                timeout = max(0.0, pdo.next_due - now)
            try:
                rx = recv(timeout)
            except can.CanError as err:
                raise BusError(f"fake inverter: receive failed: {err}") from err
            t_rx = now = clock()
            if rx is not None:
                can_id, _, data, timestamp = rx
                handle_raw(can_id, data, timestamp, now)
                poll_until = now + window
                if pacer is not None and can_id == pdo.sync_id:  # after the answer is out
                    counters.syncs_paced += pacer.paced
                    pacer.sync(t_rx)
                    counters.syncs_early = pacer.early
                    now = clock()
            elif timeout == 0.0 and now < next_check:
                continue  # an empty poll: nothing is due yet
            check(now)
            next_check = min(now + poll_s, pdo.next_due)
        for _ in range(DRAIN_FRAMES):
            try:
                rx = recv(0.0)
            except can.CanError as err:
                raise BusError(f"fake inverter: receive failed: {err}") from err
            if rx is None:
                break
            can_id, _, data, timestamp = rx
            handle_raw(can_id, data, timestamp, clock())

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
        """Stop the thread and the heartbeats, write the record's last row (the drive at exit,
        :meth:`~immhil.emulator.recorder.Recorder.record_exit`; not if the thread did not stop)
        and close the record file (the bus stays open)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.stop()
            if self._recorder is not None:
                self._recorder.record_exit(self._cycles, self.servo.statusword)
        finally:
            for node in self._nodes:
                node.stop()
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
        return self.servo.state

    @property
    def statusword(self) -> int:
        """The drive's statusword 0x6041."""
        return self.servo.statusword

    @property
    def error_register(self) -> int:
        """The drive's error register 0x1001."""
        return self.drive_node.error_register

    @property
    def error_code(self) -> int:
        """The drive's error code 0x603F (0: no fault)."""
        return self.servo.error_code

    @property
    def cycle(self) -> int:
        """Number of the current injection cycle (-1 before the first 0x2200 write)."""
        return self._cycles.index

    @property
    def drive(self) -> DriveEmulation:
        """The emulation of the current injection cycle."""
        return self._cycles.drive

    @property
    def codec(self) -> FrameCodec:
        """The frame codec now (rebuilt by 0x6076 writes)."""
        return self._cycles.codec

    # -- frames ---------------------------------------------------------------------------------

    def handle(self, msg: can.Message, now: float | None = None) -> None:
        """Handle one received frame (SYNC, RPDO, NMT, SDO, RTR; others are ignored): the
        message's frame to :meth:`handle_raw` (``now`` default: the clock now)."""
        if now is None:
            now = self._clock()
        self.handle_raw(raw_can_id(msg), msg.data, msg.timestamp, now)

    def handle_raw(
        self, can_id: int, data: bytes | bytearray, timestamp: float, now: float
    ) -> None:
        """Handle one received frame as :func:`~immhil.bus.cyclic.cyclic_io`'s receive gives
        it, received at ``now`` (the clock's time).

        ``can_id`` is the id with SocketCAN's flags (:func:`~immhil.bus.cyclic.raw_can_id`):
        error and extended frames are ignored, a remote frame asks for a TPDO (a CAN FD frame
        is taken by its 11-bit id); SYNC, RPDOs, NMT, the sensor's own SYNC and SDO requests
        (if the node's NMT state allows SDO; ``timestamp``, the bus timestamp, goes to the SDO
        server) go to their handlers; a frame of any other id is ignored.

        No frame raises: a malformed one is ignored (or answered with an SDO abort) and
        counted, as is every frame no service takes (:class:`InverterCounters`
        ``bad_syncs``, ``bad_rpdos``, ``malformed_frames``, ``foreign_frames``,
        ``ignored_frames``; docs/faults.md, "Hostile frames").
        """
        pdo = self.pdo
        if can_id > 0x7FF:  # flags
            if can_id & _IGNORED:
                self.counters.ignored_frames += 1
                return
            if can_id & RAW_RTR_FLAG:
                if not pdo.on_rtr(can_id & RAW_ID_MASK):
                    self.counters.ignored_frames += 1
                return
            can_id &= RAW_ID_MASK
        if can_id == pdo.sync_id:
            pdo.on_sync(data, now)
        elif can_id in pdo.rx:
            pdo.on_rpdo(can_id, data)
        elif can_id == 0:
            if not self._nmt.on_frame(data):
                self.counters.malformed_frames += 1
        elif can_id == pdo.sensor_sync_id:
            pdo.on_sensor_sync(data, now)
        else:
            self._other(can_id, data, timestamp)

    def _other(self, can_id: int, data: bytes | bytearray, timestamp: float) -> None:
        """A frame that is no SYNC, RPDO or NMT: an SDO request to a node (in an NMT state that
        allows SDO), one on a CAN-ID the nodes send themselves, or one for no service."""
        counters = self.counters
        node = self._sdo_nodes.get(can_id)
        if node is None:
            if can_id in self._own_ids or can_id in self.pdo.tx_ids:
                counters.foreign_frames += 1
            else:
                counters.ignored_frames += 1
            return
        if not node.allows(NmtService.SDO):
            counters.sdo_dropped += 1
        elif not node.sdo_request(data, timestamp):
            counters.malformed_frames += 1

    def check(self, now: float | None = None) -> None:
        """The SYNC watchdog, the event-driven TPDOs and the heartbeats; call it often (the
        receive loop calls it after every frame and at least every ``poll_s``)."""
        if now is None:
            now = self._clock()
        self.network.run_periodic(now)
        self.pdo.check(now)
        servo = self.servo
        alarm = self.watchdog.alarm(now, servo.state)
        if alarm is WatchdogAlarm.SYNC_LOST:
            servo.abort_connection(EmcyCause.SYNC_TIMEOUT, now)
            if servo.state is DriveState.QUICK_STOP_ACTIVE:
                self._ramp.finish_without_sync()  # 0x6007 = 3: the quick stop without SYNC
        if alarm is not None and servo.state is DriveState.FAULT_REACTION_ACTIVE:
            self._ramp.finish_without_sync()

    def start_cycle(self, x_start: float) -> None:
        """Start an injection cycle: fresh emulation at ``x_start`` [m], noise seed
        ``seed + cycles started so far`` (what a 0x2200 write does)."""
        seed = self._cycles.start(x_start, pressure_offset(self.sensor_node))
        self.servo.refresh()
        cycle = self._cycles.index
        if self.injector is not None:
            self.injector.start_cycle(cycle)
        logger.info("cycle %d: x_start %.3f mm, noise seed %s", cycle, x_start / MM, seed)
