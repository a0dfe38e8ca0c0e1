"""The cyclic exchange: SYNC -> :class:`~immhil.emulator.sync.DriveEmulation` -> TPDOs, RPDOs.

One SYNC, in the order of docs/design.md section 2: the plant advances on every SYNC the drive
node accepts, whatever the NMT and CiA 402 states (torque off when the power stage is off), so
physics stays continuous; :meth:`DriveEmulation.sync` advances, samples and encodes the three
default frames, then latches the pending setpoint; then the TPDOs that are due go out at once,
the drive's in number order, then the sensor's, each only if its node is OPERATIONAL and the
PDO is valid and mapped. With a fault plan the default-mapped TPDOs of an injection cycle go
through :class:`~immhil.emulator.faults.FaultInjector` first.

SYNC (CiA 301)
--------------
A node takes a SYNC on its 0x1005 COB-ID of the length its 0x1019 asks for: one counter byte
1..0x1019, or no data with 0x1019 = 0. Then the SYNC echo objects (0x2010, 0x2103) carry the
node's own count 1..240 instead of the counter, so the frames keep their layout. Any other
SYNC is ignored and the drive sends EMCY 0x8240 once until a good one arrives. The two nodes
share the plant: it advances on the drive's SYNC, and a sensor with another SYNC COB-ID sends
its synchronous TPDOs on its own SYNC with the sample of the drive's last one.

TPDOs
-----
Each TPDO carries exactly its mapped objects (:class:`~immhil.bus.eds.PdoLayout`, compiled
when the mapping is written, never per frame). A TPDO whose mapping is one of the frame
codec's frames sends that frame's bytes (the hot path: no per-object work at all); any other
mapping is built from precompiled slices of those frames (the objects sampled at that SYNC)
and, for objects no frame carries, from the node's object dictionary at send time.

==================  ==========================================================================
transmission type   when the TPDO goes out
==================  ==========================================================================
1..240              every n-th SYNC, the first at the first SYNC (or, with a SYNC start value
                    and a SYNC counter, at the SYNC whose counter equals it)
0                   on a SYNC, if the mapped data changed since it was last sent
254, 255            event driven: every event timer period (sub 5, ms; 0: never), never
                    faster than the inhibit time (sub 3, 100 us)
==================  ==========================================================================

A remote frame (RTR) on the COB-ID of a TPDO whose COB-ID bit 30 is clear sends it at once,
with the values of the last SYNC.

RPDOs
-----
An RPDO is taken only in OPERATIONAL, valid and mapped, with exactly its mapped length (else
EMCY 0x8210 once until a good one): its controlword drives the CiA 402 state machine at once,
its target velocity reaches the delay line (latched at the next SYNC) only in
OPERATION_ENABLED, any other mapped object is written as by SDO. Between two SYNCs no plant
time passes, so applying the controlword on receipt instead of at the next SYNC changes
nothing physical; RPDO transmission types 0..240, 254 and 255 therefore behave alike. An RPDO
sent for SYNC ``k`` that arrives after SYNC ``k+1`` is latched at SYNC ``k+2`` (at ``k+1`` the
drive holds the last setpoint), unless a newer one replaces it first; its setpoint counter
tells it (``InverterCounters.late_rpdos``; the record CSV's ``setpoint_counter`` at the latch).
"""

from __future__ import annotations

import logging
import math
import os
import signal
from collections.abc import Callable
from dataclasses import dataclass

import can
from canopen.objectdictionary import ODVariable
from canopen.sdo import SdoAbortedError

from immhil.bus.cia301 import restricted_cob_id
from immhil.bus.cia402 import DriveState
from immhil.bus.codec import FRAME_NAMES, FrameCodec
from immhil.bus.eds import PdoLayout
from immhil.bus.unixcan import direct_path
from immhil.config import FaultSpec
from immhil.emulator.counters import InverterCounters
from immhil.emulator.cycles import InjectionCycles
from immhil.emulator.emcy import EmcyCause
from immhil.emulator.faults import Event, FaultInjector
from immhil.emulator.node import CanopenNode, Pdo, od_variable
from immhil.emulator.recorder import Recorder
from immhil.emulator.servo import ServoDrive, StopRamp
from immhil.errors import FrameError
from immhil.units import RPM

__all__ = ["OWN_SYNC_CYCLE", "PdoExchange"]

logger = logging.getLogger(__name__)

OWN_SYNC_CYCLE = 240
"""The count a node puts into the SYNC echo objects for a SYNC without counter: 1..240."""

_FRAMES = (FRAME_NAMES[1], FRAME_NAMES[2], FRAME_NAMES[3])  # index in the frames tuple
_NODE_FRAMES = {"drive": (0, 1), "sensor": (2,)}
Frames = tuple[bytes, bytes, bytes]


@dataclass(eq=False, slots=True)
class _Tx:
    """One TPDO as it flows now (rebuilt by :meth:`PdoExchange.update`)."""

    cob_id: int
    frame: int  # index into the frames tuple if the mapping is that frame's, else -1
    build: Callable[[Frames], bytes]
    every: int  # transmission type
    sync_start: int
    period: float  # event driven: max(event timer, inhibit time) [s]; 0: no timer events
    msg: can.Message | None = None  # sent again and again with new data (no allocation)
    codec_id: int = -1  # COB-ID of the codec frame (fault injection), -1: none
    every_sync: bool = False  # started and transmission type 1: goes out on every SYNC
    started: bool = False
    countdown: int = 0
    last: bytes | None = None
    due: float = math.inf


@dataclass(eq=False, slots=True)
class _Rx:
    """One RPDO as it is taken now."""

    active: bool
    fast: bool  # the mapping is the codec's setpoint frame
    layout: PdoLayout | None
    targets: tuple[tuple[int, int, ODVariable], ...]  # (index, subindex, od variable) per entry


class _SyncConsumer:
    """A node's SYNC acceptance: the counter of a good SYNC, 0 for a malformed one."""

    __slots__ = ("count", "overflow")

    def __init__(self) -> None:
        self.overflow = 240
        self.count = 0

    def accept(self, data: bytes | bytearray) -> int:
        overflow = self.overflow
        if overflow:
            if len(data) != 1:
                return 0
            counter = data[0]
            return counter if 1 <= counter <= overflow else 0
        if data:
            return 0
        self.count = counter = self.count % OWN_SYNC_CYCLE + 1
        return counter


class PdoExchange:
    """SYNC, TPDOs and RPDOs of the two nodes.

    Parameters
    ----------
    bus
        The bus the TPDOs are sent on.
    drive, sensor
        The two CANopen nodes.
    servo, ramp
        The drive's CiA 402 device and its stop ramps.
    cycles
        The emulation (its frame codec: the default frames).
    counters
        The fake inverter's counters.
    recorder
        The record CSV, or None.
    injector
        The fault plan, or None.
    clock
        Monotonic clock [s] (event timers).

    Attributes
    ----------
    sync_id : int
        COB-ID of the drive's SYNC (0x1005).
    sensor_sync_id : int
        COB-ID of the sensor's SYNC if it differs from the drive's, else -1.
    rx : dict
        The drive's RPDOs by COB-ID.
    tx_ids : frozenset
        The COB-IDs of the valid TPDOs of both nodes (whatever their NMT state).
    next_due : float
        When the next event-driven TPDO is due (inf: none).
    """

    def __init__(
        self,
        bus: can.BusABC,
        drive: CanopenNode,
        sensor: CanopenNode,
        servo: ServoDrive,
        ramp: StopRamp,
        cycles: InjectionCycles,
        counters: InverterCounters,
        recorder: Recorder | None,
        injector: FaultInjector | None,
        clock: Callable[[], float],
    ) -> None:
        self._bus = bus
        direct = direct_path(bus)
        self._send_raw = direct.send_raw if direct is not None else None
        self._drive = drive
        self._sensor = sensor
        self._servo = servo
        self._ramp = ramp
        self._cycles = cycles
        self._counters = counters
        self._recorder = recorder
        self._injector = injector
        self._clock = clock
        self._drive_sync = _SyncConsumer()
        self._sensor_sync = _SyncConsumer()
        self._drive_tx: tuple[_Tx, ...] = ()
        self._sensor_tx: tuple[_Tx, ...] = ()
        self._event_tx: tuple[_Tx, ...] = ()
        self._rtr: dict[int, _Tx] = {}
        self._shared_sync = self._same_sync = True
        self.sync_id = drive.sync_id
        self.sensor_sync_id = -1
        self.rx: dict[int, _Rx] = {}
        self.tx_ids: frozenset[int] = frozenset()
        self.next_due = math.inf

    # -- configuration ------------------------------------------------------------------------

    def update(self) -> None:
        """Which PDOs flow now and how (after an NMT state change or a communication object
        write): recompiles the senders, restarts the transmission type counts."""
        drive, sensor = self._drive, self._sensor
        for node, consumer in ((drive, self._drive_sync), (sensor, self._sensor_sync)):
            if consumer.overflow != node.sync_overflow:
                consumer.overflow = node.sync_overflow
                consumer.count = 0
        self.sync_id = drive.sync_id
        self._shared_sync = sensor.sync_id == drive.sync_id
        self._same_sync = self._shared_sync and sensor.sync_overflow == drive.sync_overflow
        self.sensor_sync_id = -1 if self._shared_sync else sensor.sync_id
        codec = self._cycles.codec
        now = self._clock()
        self._rtr = {}
        self._drive_tx, drive_events = self._transmitters(drive, "drive", codec, now)
        self._sensor_tx, sensor_events = self._transmitters(sensor, "sensor", codec, now)
        self._event_tx = drive_events + sensor_events
        self.next_due = min((tx.due for tx in self._event_tx), default=math.inf)
        self.tx_ids = frozenset(
            pdo.cob_id for node in (drive, sensor) for pdo in node.tpdos if pdo.valid
        )
        self.rx = {
            pdo.cob_id: self._receiver(drive, pdo, codec)
            for pdo in drive.rpdos
            if not restricted_cob_id(pdo.cob_id)  # an invalid RPDO may hold any CAN-ID
        }

    def _transmitters(
        self, node: CanopenNode, name: str, codec: FrameCodec, now: float
    ) -> tuple[tuple[_Tx, ...], tuple[_Tx, ...]]:
        """The synchronous and the event-driven TPDOs of a node."""
        synchronous: list[_Tx] = []
        events: list[_Tx] = []
        if not node.operational:
            return (), ()
        for pdo in node.tpdos:
            if not pdo.active:
                continue
            tx = self._compile_tx(node, name, pdo, codec)
            if pdo.rtr_allowed:
                self._rtr[pdo.cob_id] = tx
            if tx.every <= 240:
                synchronous.append(tx)
            elif tx.period > 0.0:
                tx.due = now + tx.period
                events.append(tx)
        return tuple(synchronous), tuple(events)

    def _compile_tx(self, node: CanopenNode, name: str, pdo: Pdo, codec: FrameCodec) -> _Tx:
        layout = pdo.layout
        assert layout is not None
        frame = -1
        for k in _NODE_FRAMES[name]:
            if codec.layouts[_FRAMES[k]].pdo.mapping == layout.mapping:  # type: ignore[union-attr]
                frame = k
                break
        timer_s = pdo.event_timer_ms * 1e-3
        period = max(timer_s, pdo.inhibit_100us * 1e-4) if timer_s > 0.0 else 0.0
        codec_ids = (codec.drive_tpdo1_id, codec.drive_tpdo2_id, codec.sensor_tpdo_id)
        return _Tx(
            cob_id=pdo.cob_id,
            frame=frame,
            build=self._builder(node, name, layout, codec),
            every=pdo.transmission_type,
            sync_start=pdo.sync_start if node.sync_overflow else 0,
            period=period,
            msg=can.Message(arbitration_id=pdo.cob_id, is_extended_id=False),
            codec_id=codec_ids[frame] if frame >= 0 else -1,
        )

    def _builder(
        self, node: CanopenNode, name: str, layout: PdoLayout, codec: FrameCodec
    ) -> Callable[[Frames], bytes]:
        """The TPDO data from the frames of a SYNC: per mapped object a slice of the frame
        that carries it, else the object's value from the object dictionary."""
        parts: list[tuple[int, int, int]] = []
        for entry in layout.entries:
            source = (-1, entry.index, entry.subindex)
            for k in _NODE_FRAMES[name]:
                pdo = codec.layouts[_FRAMES[k]].pdo
                assert pdo is not None
                at = pdo.position(entry.index, entry.subindex)
                if at is not None:
                    start = pdo.entries[at].offset_bits // 8
                    source = (k, start, start + entry.bits // 8)
                    break
            parts.append(source)
        get = node.local.get_data
        plan = tuple(parts)

        def build(frames: Frames) -> bytes:
            return b"".join(frames[k][a:b] if k >= 0 else get(a, b) for k, a, b in plan)

        return build

    def _receiver(self, node: CanopenNode, pdo: Pdo, codec: FrameCodec) -> _Rx:
        layout = pdo.layout
        active = node.operational and pdo.active
        if layout is None:
            return _Rx(active, False, None, ())
        setpoint = codec.layouts[FRAME_NAMES[0]].pdo
        fast = setpoint is not None and layout.mapping == setpoint.mapping
        targets = tuple(
            (e.index, e.subindex, od_variable(node.od, e.index, e.subindex))
            for e in layout.entries
        )
        return _Rx(active, fast, layout, targets)

    # -- SYNC ---------------------------------------------------------------------------------

    def on_sync(self, data: bytes | bytearray, now: float) -> None:
        """A frame on the drive's SYNC COB-ID received at ``now``."""
        servo = self._servo
        counter = self._drive_sync.accept(data)
        if self._same_sync:
            sensor_counter = counter
        else:
            sensor_counter = self._sensor_sync.accept(data) if self._shared_sync else 0
        if not counter:
            self._counters.bad_syncs += 1
            servo.event_error(EmcyCause.SYNC_LENGTH, now)
            if sensor_counter:
                self._sync_tpdos(self._sensor_tx, self._current(), sensor_counter)
            return
        servo.watchdog.last_sync = now
        if servo.warning:
            servo.clear_warning(EmcyCause.SYNC_LENGTH)
            servo.clear_warning(EmcyCause.SYNC_TIMEOUT)
        cycles = self._cycles
        drive = cycles.drive
        recorder = self._recorder
        n_active = 0.0
        latches = 0
        if recorder is not None:
            n_active = drive.unit.active_setpoint
            latches = len(drive.latched_cycles)
        frames = cycles.answer(counter)
        servo.watchdog.counter = counter
        self._counters.syncs += 1
        fr = (frames.drive1, frames.drive2, frames.sensor)
        if self._injector is not None and cycles.index >= 0:
            cycles.latch()  # before the plan's events (a fault acts on the latched state)
            self._send_injected(fr, counter, sensor_counter, now)
        else:  # the answer first, the latch (which the frames do not depend on) after it
            self._sync_tpdos(self._drive_tx, fr, counter if self._drive_sync.overflow else 0)
            if sensor_counter:
                self._sync_tpdos(
                    self._sensor_tx, fr, sensor_counter if self._sensor_sync.overflow else 0
                )
            cycles.latch()
        state = servo.state
        if state is DriveState.QUICK_STOP_ACTIVE or state is DriveState.FAULT_REACTION_ACTIVE:
            self._ramp.after_sync(state)
        if recorder is not None:
            latched = len(drive.latched_cycles) > latches
            recorder.record(cycles, servo.statusword, counter, n_active, latched)

    def on_sensor_sync(self, data: bytes | bytearray, now: float) -> None:
        """A frame on the sensor's own SYNC COB-ID (one that differs from the drive's)."""
        counter = self._sensor_sync.accept(data)
        if not counter:
            self._counters.bad_syncs += 1
        else:
            self._sync_tpdos(
                self._sensor_tx, self._current(), counter if self._sensor_sync.overflow else 0
            )

    def _current(self) -> Frames:
        frames = self._cycles.current_frames()
        return (frames.drive1, frames.drive2, frames.sensor)

    @staticmethod
    def _due(tx: _Tx, counter: int) -> bool:
        """Whether a synchronous TPDO goes out at this SYNC (``counter`` 0: no counter)."""
        if not tx.started:
            if tx.sync_start and counter and counter != tx.sync_start:
                return False
            tx.started = True
            tx.countdown = tx.every
            tx.every_sync = tx.every == 1
            return True
        if tx.every <= 1:
            return True
        tx.countdown -= 1
        if tx.countdown <= 0:
            tx.countdown = tx.every
            return True
        return False

    def _sync_tpdos(self, txs: tuple[_Tx, ...], fr: Frames, counter: int) -> None:
        for tx in txs:
            if not tx.every_sync and not self._due(tx, counter):
                continue
            data = fr[tx.frame] if tx.frame >= 0 else tx.build(fr)
            if not tx.every:
                if data == tx.last:
                    continue
                tx.last = data
            self._send(tx, data)

    # -- event-driven TPDOs and remote requests -----------------------------------------------

    def check(self, now: float) -> None:
        """Send the event-driven TPDOs that are due at ``now``."""
        if now < self.next_due:
            return
        fr = self._current()
        next_due = math.inf
        for tx in self._event_tx:
            if now >= tx.due:
                self._send(tx, fr[tx.frame] if tx.frame >= 0 else tx.build(fr))
                tx.due += tx.period
                if tx.due <= now:  # after a stall: no burst, start again from now
                    tx.due = now + tx.period
            next_due = min(next_due, tx.due)
        self.next_due = next_due

    def on_rtr(self, cob_id: int) -> bool:
        """A remote frame: send the TPDO at once if its COB-ID allows RTR (bit 30 clear);
        False if no TPDO answers it."""
        tx = self._rtr.get(cob_id)
        if tx is None:
            return False
        fr = self._current()
        self._send(tx, fr[tx.frame] if tx.frame >= 0 else tx.build(fr))
        return True

    # -- RPDOs --------------------------------------------------------------------------------

    def on_rpdo(self, cob_id: int, data: bytes | bytearray) -> None:
        """An RPDO of the drive: controlword at once, target velocity to the delay line."""
        counters = self._counters
        rx = self.rx[cob_id]
        if not rx.active:
            counters.rpdos_ignored += 1
            return
        servo = self._servo
        cycles = self._cycles
        if not rx.fast:
            self._generic_rpdo(rx, bytes(data))
            return
        try:
            n_d, word, counter = cycles.codec.decode_setpoint(bytes(data))
        except FrameError:
            counters.bad_rpdos += 1
            servo.event_error(EmcyCause.RPDO_LENGTH)
            return
        if servo.warning:
            servo.clear_warning(EmcyCause.RPDO_LENGTH)
        counters.rpdos += 1
        if counter and servo.watchdog.counter and counter != servo.watchdog.counter:
            counters.late_rpdos += 1
        servo.target_n = n_d
        servo.setpoint_counter = counter or 0
        servo.apply_controlword(word)
        if servo.state is DriveState.OPERATION_ENABLED:
            cycles.receive_setpoint(bytes(data), n_d, counter or 0)
        else:
            counters.rpdos_ignored += 1

    def _generic_rpdo(self, rx: _Rx, data: bytes) -> None:
        """An RPDO with another mapping than the codec's: each mapped object is written."""
        counters = self._counters
        servo = self._servo
        assert rx.layout is not None
        try:
            values = rx.layout.unpack(data)
        except FrameError:
            counters.bad_rpdos += 1
            servo.event_error(EmcyCause.RPDO_LENGTH)
            return
        if servo.warning:
            servo.clear_warning(EmcyCause.RPDO_LENGTH)
        counters.rpdos += 1
        word = n_d = None
        counter = 0
        local = self._drive.local
        for (index, subindex, var), raw in zip(rx.targets, values, strict=True):
            if index == 0x6040:
                word = raw
            elif index == 0x60FF:
                n_d = raw * 0.01 * RPM
            elif index == 0x2011:
                counter = raw
                servo.setpoint_counter = raw
            else:
                try:
                    local.set_data(index, subindex, var.encode_raw(raw))
                except SdoAbortedError as err:
                    logger.info("RPDO: 0x%04X sub%d = %d refused: %s", index, subindex, raw, err)
        if n_d is not None:
            servo.target_n = n_d
        if word is not None:
            servo.apply_controlword(word)
        if n_d is not None and servo.state is DriveState.OPERATION_ENABLED:
            self._cycles.receive_target(n_d, counter)
        else:
            counters.rpdos_ignored += 1

    # -- sending ------------------------------------------------------------------------------

    def _send(self, tx: _Tx, data: bytes) -> None:
        """Send a TPDO: on an ``immhil_unix`` bus by its direct path
        (:meth:`~immhil.bus.unixcan.UnixCanBus.send_raw`, no message), on any other in its own
        message object, refilled (python-can's interfaces pack or copy a message in ``send``;
        none keeps it), so no frame allocates one."""
        try:
            send_raw = self._send_raw
            if send_raw is not None and len(data) <= 8 and tx.cob_id <= 0x7FF:
                send_raw(tx.cob_id, data)
            else:
                msg = tx.msg
                assert msg is not None
                # python-can types Message.data as bytearray; its interfaces read any bytes,
                # and refilling with the codec's bytes copies nothing
                msg.data = data  # type: ignore[assignment]
                msg.dlc = len(data)
                self._bus.send(msg)
        except can.CanError:
            self._counters.tx_errors += 1
            if self._counters.tx_errors == 1:
                logger.warning("fake inverter: sending 0x%03X failed", tx.cob_id, exc_info=True)
        else:
            self._counters.tpdos += 1

    def _send_injected(self, fr: Frames, counter: int, sensor_counter: int, now: float) -> None:
        """The TPDOs of this SYNC through the fault plan, then its one-shot events. The plan
        acts on the TPDOs that send a codec frame; the others go out unchanged."""
        res = self._injector.on_sync(*fr)  # type: ignore[union-attr]
        counted = counter if self._drive_sync.overflow else 0
        sensor = sensor_counter if self._sensor_sync.overflow else 0
        due: dict[int, _Tx] = {}
        groups = ((self._drive_tx, counted), (self._sensor_tx if sensor_counter else (), sensor))
        for txs, c in groups:
            for tx in txs:
                if not tx.every_sync and not self._due(tx, c):
                    continue
                if tx.codec_id >= 0 and tx.every != 0:
                    due[tx.codec_id] = tx
                else:
                    self._send(tx, fr[tx.frame] if tx.frame >= 0 else tx.build(fr))
        for cob, data in res.frames:
            held = due.get(cob)
            if held is not None:
                self._send(held, data)
        for event, spec in res.events:
            self._injected_event(event, spec, now)

    def _injected_event(self, event: Event, spec: FaultSpec, now: float) -> None:
        logger.warning("injected fault: %s at sync %d", event.value, self._cycles.drive.k)
        if event is Event.INVERTER_FAULT:
            self._servo.fault(EmcyCause.INJECTED, now, emcy_code=spec.emcy_code)
        elif event is Event.HEARTBEAT_LOSS:
            self._drive.stop()
            self._sensor.stop()
        else:  # Event.DIE: what a crash looks like, no clean-up at all
            if self._recorder is not None:
                self._recorder.flush()
            os.kill(os.getpid(), signal.SIGKILL)
