"""The cyclic exchange: SYNC -> :class:`~immhil.emulator.sync.DriveEmulation` -> TPDOs, RPDO.

One SYNC (0x080, counter 1..0x1019), in the order of docs/design.md section 2: the plant
advances on every SYNC whatever the NMT and CiA 402 states (torque off when the power stage is
off), so physics stays continuous; :meth:`DriveEmulation.sync` advances, samples and encodes,
then latches the pending setpoint; the three TPDOs (0x181, 0x281, 0x182) go out at once, each
only if its node is OPERATIONAL and the PDO is on. With a fault plan the TPDOs of an injection
cycle go through :class:`~immhil.emulator.faults.FaultInjector` first. An RPDO (0x201) is taken
only in OPERATIONAL: its controlword drives the CiA 402 state machine at once, its target
velocity reaches the delay line (latched at the next SYNC) only in OPERATION_ENABLED. Between
two SYNCs no plant time passes, so applying the controlword on receipt instead of at the next
SYNC changes nothing physical.
"""

from __future__ import annotations

import logging
import os
import signal

import can

from immhil.bus.cia402 import DriveState
from immhil.bus.codec import DriveFrames, FrameCodec
from immhil.config import FaultSpec
from immhil.emulator.cycles import InjectionCycles
from immhil.emulator.emcy import EmcyCause
from immhil.emulator.faults import Event, FaultInjector
from immhil.emulator.node import CanopenNode
from immhil.emulator.recorder import InverterCounters, Recorder
from immhil.emulator.servo import ServoDrive, StopRamp
from immhil.errors import FrameError

__all__ = ["PdoExchange"]

logger = logging.getLogger(__name__)


class PdoExchange:
    """SYNC, TPDOs and RPDO of the two nodes.

    Parameters
    ----------
    bus
        The bus the TPDOs are sent on.
    codec
        The frame codec the fake inverter started with (COB-IDs, SYNC counter range).
    drive, sensor
        The two CANopen nodes.
    servo, ramp
        The drive's CiA 402 device and its stop ramps.
    cycles
        The emulation.
    counters
        The fake inverter's counters.
    recorder
        The record CSV, or None.
    injector
        The fault plan, or None.
    """

    def __init__(
        self,
        bus: can.BusABC,
        codec: FrameCodec,
        drive: CanopenNode,
        sensor: CanopenNode,
        servo: ServoDrive,
        ramp: StopRamp,
        cycles: InjectionCycles,
        counters: InverterCounters,
        recorder: Recorder | None,
        injector: FaultInjector | None,
    ) -> None:
        self._bus = bus
        self._drive = drive
        self._sensor = sensor
        self._servo = servo
        self._ramp = ramp
        self._cycles = cycles
        self._counters = counters
        self._recorder = recorder
        self._injector = injector
        self._sync_overflow = codec.sync_overflow
        self._tpdo1_id = codec.drive_tpdo1_id
        self._tpdo2_id = codec.drive_tpdo2_id
        self._sensor_id = codec.sensor_tpdo_id
        self._tx_drive1 = self._tx_drive2 = self._tx_sensor = self._rx_setpoint = False

    def update(self) -> None:
        """Which PDOs flow now (after an NMT state change or a PDO configuration write)."""
        d, s = self._drive, self._sensor
        d_op = d.operational
        s_op = s.operational
        self._rx_setpoint = d_op and d.pdos[0x1400].active
        self._tx_drive1 = d_op and d.pdos[0x1800].active
        self._tx_drive2 = d_op and d.pdos[0x1801].active
        self._tx_sensor = s_op and s.pdos[0x1800].active

    def on_sync(self, data: bytes | bytearray, now: float) -> None:
        """A SYNC frame received at ``now``."""
        servo = self._servo
        if len(data) != 1 or not 1 <= data[0] <= self._sync_overflow:
            self._counters.bad_syncs += 1
            servo.event_error(EmcyCause.SYNC_LENGTH)
            return
        counter = data[0]
        servo.watchdog.last_sync = now
        if servo.warning:
            servo.clear_warning(EmcyCause.SYNC_LENGTH)
        cycles = self._cycles
        drive = cycles.drive
        recorder = self._recorder
        n_active = 0.0
        latches = 0
        if recorder is not None:
            n_active = drive.unit.active_setpoint
            latches = len(drive.latched_cycles)
        frames = cycles.sync(counter)
        servo.watchdog.counter = counter
        self._counters.syncs += 1
        if self._injector is not None and cycles.index >= 0:
            self._send_injected(frames, now)
        else:
            if self._tx_drive1:
                self._send(self._tpdo1_id, frames.drive1)
            if self._tx_drive2:
                self._send(self._tpdo2_id, frames.drive2)
            if self._tx_sensor:
                self._send(self._sensor_id, frames.sensor)
        state = servo.state
        if state is DriveState.QUICK_STOP_ACTIVE or state is DriveState.FAULT_REACTION_ACTIVE:
            self._ramp.after_sync(state)
        if recorder is not None:
            latched = len(drive.latched_cycles) > latches
            recorder.record(cycles, servo.statusword, counter, n_active, latched)

    def on_rpdo(self, data: bytes | bytearray) -> None:
        """The setpoint RPDO: controlword at once, target velocity to the delay line."""
        counters = self._counters
        if not self._rx_setpoint:
            counters.rpdos_ignored += 1
            return
        servo = self._servo
        cycles = self._cycles
        try:
            n_d, word, counter = cycles.codec.decode_setpoint(bytes(data))
        except FrameError:
            counters.bad_rpdos += 1
            servo.event_error(EmcyCause.RPDO_LENGTH)
            return
        if servo.warning:
            servo.clear_warning(EmcyCause.RPDO_LENGTH)
        counters.rpdos += 1
        servo.target_n = n_d
        servo.setpoint_counter = counter
        servo.apply_controlword(word)
        if servo.state is DriveState.OPERATION_ENABLED:
            cycles.receive_setpoint(bytes(data), n_d, counter)
        else:
            counters.rpdos_ignored += 1

    def _send(self, cob_id: int, data: bytes) -> None:
        try:
            self._bus.send(can.Message(arbitration_id=cob_id, is_extended_id=False, data=data))
        except can.CanError:
            self._counters.tx_errors += 1
            if self._counters.tx_errors == 1:
                logger.warning("fake inverter: sending 0x%03X failed", cob_id, exc_info=True)
        else:
            self._counters.tpdos += 1

    def _send_injected(self, frames: DriveFrames, now: float) -> None:
        """The TPDOs of this SYNC through the fault plan, then its one-shot events."""
        res = self._injector.on_sync(frames.drive1, frames.drive2, frames.sensor)  # type: ignore[union-attr]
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
