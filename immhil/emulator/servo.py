"""The drive node's CiA 402 device: state machine, power stage, statusword, faults, stop ramps.

CiA 402 choices
---------------

- Quick stop option code (0x605A) 2: slow down on the quick stop ramp (the drive's slew
  limits ``dn_min``/``dn_max``; :meth:`InjectionUnit.quick_stop
  <immhil.plant.drive.InjectionUnit.quick_stop>`), then transition 12 to SWITCH_ON_DISABLED
  once ``|n_p|`` and the ramped reference are below ``standstill_rpm``. Transition 16 is
  therefore not available (it needs option codes 5..8).
- Fault reaction option code (0x605E) 2: quick stop ramp, then torque off (transition 14).
- Shutdown, disable operation and disable voltage (0x605B, 0x605C option code 0): torque off
  at once, the pump coasts.
- Abort connection option code (0x6007) 1: the drive node leaving NMT OPERATIONAL while the
  power stage is on is a fault (EMCY 0x8100, cause 0x02). A drive that keeps running at the
  last setpoint with nobody commanding it would be unsafe.
- 0x60FF is held across state changes, as on a real drive: enabling again without sending a
  new target makes the drive follow the last one (after the delay line).

Faults
------

A fault (SYNC lost, see :mod:`immhil.emulator.watchdog`; NMT left OPERATIONAL; a fault of the
``--faults`` plan) takes transition 13, sets the error code 0x603F and the error register
0x1001, sends the EMCY (:mod:`immhil.emulator.emcy`), then runs the fault reaction. With no
SYNC the plant cannot advance on SYNCs, so the fault reaction then runs on the drive's own
clock (:meth:`StopRamp.finish_without_sync`): the plant is stepped by ``T_s`` with the quick
stop reference until standstill (at most ``fault_reaction_max_s`` of plant time), then the
torque is switched off (transition 14, FAULT). A fault reset (rising edge of controlword bit
7) returns to SWITCH_ON_DISABLED (15), clears 0x1001/0x603F and sends the EMCY "error reset"
(code 0x0000). A malformed SYNC or RPDO is an event, not a fault: one EMCY until a good frame
arrives, and the statusword's warning bit 7 meanwhile.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

from immhil.bus.cia402 import Cia402StateMachine, DriveState, Transition, encode_statusword
from immhil.emulator.cycles import InjectionCycles
from immhil.emulator.emcy import (
    CAUSE_CODES,
    ERROR_REGISTER_COMMUNICATION,
    ERROR_REGISTER_GENERIC,
    EmcyCause,
    emcy_data,
)
from immhil.emulator.node import CanopenNode
from immhil.emulator.recorder import InverterCounters, Recorder
from immhil.emulator.watchdog import SyncWatchdog
from immhil.units import RPM

__all__ = ["MODE_CSV", "ServoDrive", "StopRamp"]

logger = logging.getLogger(__name__)

MODE_CSV = 9
"""Modes of operation 0x6060: cyclic synchronous velocity, the only mode."""


class ServoDrive:
    """The CiA 402 state of the drive node and what follows from it.

    Parameters
    ----------
    node
        The drive's CANopen node (EMCY, error register).
    cycles
        The emulation whose power stage and statusword follow the state.
    watchdog
        The SYNC watchdog (armed on enable and fault; its times go into the EMCYs).
    counters
        The fake inverter's counters (``faults``).
    clock
        Monotonic clock [s].
    """

    def __init__(
        self,
        node: CanopenNode,
        cycles: InjectionCycles,
        watchdog: SyncWatchdog,
        counters: InverterCounters,
        clock: Callable[[], float],
    ) -> None:
        self.node = node
        self._cycles = cycles
        self.watchdog = watchdog
        self._counters = counters
        self._clock = clock
        self.sm = Cia402StateMachine(quick_stop_option_code=2)
        self._logged_state = self.sm.state
        self.mode = MODE_CSV
        """Modes of operation 0x6060 / 0x6061."""
        self.controlword = 0
        """The last controlword 0x6040 (SDO or RPDO)."""
        self.statusword = 0
        """The statusword 0x6041."""
        self.warning = False
        """Statusword bit 7: a malformed SYNC or RPDO since the last good one."""
        self.error_code = 0
        """The error code 0x603F of the active fault (0: none)."""
        self.target_n = 0.0
        """Target velocity 0x60FF [rev/s] (held across state changes)."""
        self.setpoint_counter = 0
        """Setpoint counter 0x2011 of the last RPDO."""
        self._reported: set[EmcyCause] = set()

    @property
    def state(self) -> DriveState:
        """The CiA 402 state."""
        return self.sm.state

    def power_on(self) -> None:
        """CiA 402 transitions 0 and 1 (power on, reset of the application)."""
        self.enter(self.sm.reset() + self.sm.initialised())

    def apply_controlword(self, word: int) -> None:
        """A controlword from SDO or RPDO: CiA 402 commands at once."""
        self.controlword = word
        transitions = self.sm.controlword(word)
        if transitions:
            self.enter(transitions)

    def enter(self, transitions: tuple[Transition, ...]) -> None:
        """Side effects of CiA 402 transitions: power stage, watchdog, errors, statusword."""
        if not transitions:
            return
        self._apply_power()
        state = self.sm.state
        if state is DriveState.OPERATION_ENABLED and transitions[-1].number != 16:
            self.watchdog.arm(self._clock())
        for t in transitions:
            if t.number == 15:
                self._clear_fault()
        self._update_statusword()
        logger.info(
            "drive node %d: %s -> %s (transition %s)",
            self.node.node_id,
            self._logged_state.name,
            state.name,
            "+".join(str(t.number) for t in transitions),
        )
        self._logged_state = state

    def refresh(self) -> None:
        """Power stage and statusword onto a new emulation (a cycle start)."""
        self._apply_power()
        self._update_statusword()

    def _apply_power(self) -> None:
        """The power stage follows the CiA 402 state."""
        unit = self._cycles.drive.unit
        state = self.sm.state
        if state is DriveState.OPERATION_ENABLED:
            if not unit.enabled:
                unit.set_enabled(True)
        elif state is DriveState.QUICK_STOP_ACTIVE or state is DriveState.FAULT_REACTION_ACTIVE:
            unit.quick_stop()
        elif unit.enabled:
            unit.set_enabled(False)

    def _update_statusword(self) -> None:
        word = encode_statusword(self.sm.state, warning=self.warning)
        self.statusword = word
        self._cycles.drive.statusword = word

    def fault(self, cause: EmcyCause, now: float, emcy_code: int | None = None) -> None:
        """A fault at ``now``: transition 13, error code and register, EMCY, fault reaction
        (finished at once if the power stage is off). ``emcy_code`` replaces the cause's
        code (faults of the ``--faults`` plan)."""
        transitions = self.sm.fault()
        if not transitions:
            return
        self._counters.faults += 1
        self.watchdog.arm(now)
        code = CAUSE_CODES[cause] if emcy_code is None else emcy_code
        self.error_code = code
        register = ERROR_REGISTER_GENERIC | ERROR_REGISTER_COMMUNICATION
        self.node.error_register = register
        logger.warning(
            "drive node %d: fault %s (EMCY 0x%04X), %.0f ms since the last SYNC",
            self.node.node_id,
            cause.name,
            code,
            self.watchdog.ms_since_sync(now),
        )
        self.node.emcy(code, register, self._emcy_data(cause, now))
        self.enter(transitions)
        if not self._cycles.drive.unit.enabled:
            self.enter(self.sm.fault_reaction_complete())

    def _emcy_data(self, cause: EmcyCause, now: float) -> bytes:
        return emcy_data(cause, now, self.watchdog.last_sync, self.watchdog.counter)

    def _clear_fault(self) -> None:
        self.error_code = 0
        self.node.error_register = 0
        self._reported.clear()
        self.warning = False
        self.node.emcy(0x0000, 0, bytes(5))

    def event_error(self, cause: EmcyCause) -> None:
        """A malformed SYNC or RPDO: EMCY once until a good frame, statusword warning bit."""
        if cause in self._reported:
            return
        self._reported.add(cause)
        logger.warning("drive node %d: %s", self.node.node_id, cause.name)
        register = self.node.error_register | ERROR_REGISTER_COMMUNICATION
        self.node.emcy(
            CAUSE_CODES[cause], register | ERROR_REGISTER_GENERIC, self._emcy_data(cause, 0.0)
        )
        self.warning = True
        self._update_statusword()

    def clear_warning(self, cause: EmcyCause) -> None:
        """A good frame of the kind ``cause`` was about: the warning ends with the last one."""
        if cause in self._reported:
            self._reported.discard(cause)
            if not self._reported:
                self.warning = False
                self._update_statusword()

    def reset_application(self) -> None:
        """NMT reset of the application: errors, controlword and mode cleared, power on."""
        self.error_code = 0
        self.warning = False
        self._reported.clear()
        self.controlword = 0
        self.mode = MODE_CSV
        self.power_on()


class StopRamp:
    """The quick stop and fault reaction ramps (option code 2) down to standstill.

    Parameters
    ----------
    servo
        The drive whose state the ramps finish (transitions 12 and 14).
    cycles
        The emulation.
    counters
        The fake inverter's counters (``fault_reaction_steps``).
    recorder
        The record CSV, or None.
    standstill_rpm
        Speed below which the pump has stopped [rpm].
    max_s
        Longest fault reaction on the drive's own clock (plant time) [s].
    """

    def __init__(
        self,
        servo: ServoDrive,
        cycles: InjectionCycles,
        counters: InverterCounters,
        recorder: Recorder | None,
        *,
        standstill_rpm: float,
        max_s: float,
    ) -> None:
        self._servo = servo
        self._cycles = cycles
        self._counters = counters
        self._recorder = recorder
        self._n_stop = float(standstill_rpm) * RPM
        self._max_s = float(max_s)

    def after_sync(self, state: DriveState) -> None:
        """After a SYNC in QUICK_STOP_ACTIVE / FAULT_REACTION_ACTIVE: keep the reference at 0
        (the delay line latched the held target) and finish at standstill."""
        drive = self._cycles.drive
        unit = drive.unit
        unit.quick_stop()
        sample = drive.last_sample
        if not unit.enabled or (
            abs(sample.n_p) <= self._n_stop and abs(sample.n_demand) <= self._n_stop
        ):
            sm = self._servo.sm
            if state is DriveState.QUICK_STOP_ACTIVE:
                self._servo.enter(sm.quick_stop_complete())
            else:
                self._servo.enter(sm.fault_reaction_complete())

    def finish_without_sync(self) -> None:
        """Finish a fault reaction without SYNC: step the plant on the drive's own clock with
        the quick stop reference until standstill, then switch the torque off."""
        cycles = self._cycles
        unit = cycles.drive.unit
        unit.quick_stop()
        max_steps = max(1, math.ceil(self._max_s / cycles.limits.T_s))
        n_stop = self._n_stop
        recorder = self._recorder
        for _ in range(max_steps):
            if not unit.enabled:
                break
            s = unit.sample()
            if abs(s.n_p) <= n_stop and abs(s.n_demand) <= n_stop:
                break
            n_active = unit.active_setpoint
            cycles.step_without_sync()
            self._counters.fault_reaction_steps += 1
            if recorder is not None:
                recorder.record(cycles, self._servo.statusword, 0, n_active, False)
        self._servo.enter(self._servo.sm.fault_reaction_complete())
