"""The drive node's CiA 402 device: state machine, power stage, statusword, faults, stop ramps.

Option codes (CiA 402, objects of the drive node, written by SDO)
-----------------------------------------------------------------

======  =======================================================================================
0x605A  quick stop option code (default 2): 0 disable the drive function (torque off, the pump
        coasts) and go to SWITCH_ON_DISABLED at once; 1 slow down ramp, 2 quick stop ramp,
        then SWITCH_ON_DISABLED (transition 12) once ``|n_p|`` and the ramped reference are
        below ``standstill_rpm``; 5 slow down ramp, 6 quick stop ramp, then stay in
        QUICK_STOP_ACTIVE holding speed 0 ("enable operation" returns to OPERATION_ENABLED,
        transition 16). 3, 4, 7, 8 (current and voltage limit) abort 0x06090030.
0x605E  fault reaction option code (default 2): 0 disable the drive function (torque off at
        once, transition 14), 1 slow down ramp, 2 quick stop ramp, then torque off
        (transition 14). 3, 4 abort 0x06090030.
0x6007  abort connection option code (default 1), what a loss of the connection does while the
        power stage is on (the SYNC watchdog fires, :mod:`immhil.emulator.watchdog`, or the
        drive node leaves NMT OPERATIONAL): 0 no action, 1 fault (EMCY 0x8700 / 0x8100, cause
        0x01 / 0x02), 2 "disable voltage" command (SWITCH_ON_DISABLED, the pump coasts),
        3 "quick stop" command (QUICK_STOP_ACTIVE, as 0x605A says). With 0, 2 and 3 the EMCY
        is sent as an event (once, statusword warning bit 7) instead of a fault. The default
        1 is what a drive should do: one that keeps running at the last setpoint with nobody
        commanding it would be unsafe.
======  =======================================================================================

The emulated drive has one speed ramp, its acceleration limits ``dn_min``/``dn_max`` (0x2201,
:meth:`InjectionUnit.quick_stop <immhil.plant.drive.InjectionUnit.quick_stop>`): the slow down
ramp and the quick stop ramp are both that ramp, so 1 and 2 (and 5 and 6) behave alike.
Shutdown, disable operation and disable voltage (0x605B, 0x605C option code 0): torque off at
once, the pump coasts. 0x60FF is held across state changes, as on a real drive: enabling again
without sending a new target makes the drive follow the last one (after the delay line).

Faults
------

A fault (SYNC lost, see :mod:`immhil.emulator.watchdog`; NMT left OPERATIONAL; a fault of the
``--faults`` plan) takes transition 13, sets the error code 0x603F and the error register
0x1001, sends the EMCY (:mod:`immhil.emulator.emcy`), then runs the fault reaction. With no
SYNC the plant cannot advance on SYNCs, so a ramp then runs on the drive's own clock
(:meth:`StopRamp.finish_without_sync`; also a quick stop that the loss of the SYNC started):
the plant is stepped by ``T_s`` with the quick stop reference until standstill (at most
``fault_reaction_max_s`` of plant time), then the torque is switched off (transition 14,
FAULT). A fault reset (rising edge of controlword bit 7) returns to SWITCH_ON_DISABLED (15),
clears 0x1001/0x603F and sends the EMCY "error reset" (code 0x0000). A malformed SYNC or RPDO
is an event, not a fault: one EMCY until a good frame arrives, and the statusword's warning
bit 7 meanwhile; the good frame that ends the last event sends the EMCY "error reset" (0x0000)
unless a fault is active (its fault reset sends it).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

from immhil.bus.cia402 import (
    Cia402StateMachine,
    Command,
    DriveState,
    Transition,
    encode_statusword,
)
from immhil.emulator.counters import InverterCounters
from immhil.emulator.cycles import InjectionCycles
from immhil.emulator.emcy import (
    CAUSE_CODES,
    ERROR_REGISTER_COMMUNICATION,
    ERROR_REGISTER_GENERIC,
    EmcyCause,
    emcy_data,
)
from immhil.emulator.node import CanopenNode
from immhil.emulator.recorder import Recorder
from immhil.emulator.watchdog import SyncWatchdog
from immhil.units import RPM

__all__ = [
    "ABORT_CONNECTION_OPTIONS",
    "FAULT_REACTION_OPTIONS",
    "MODE_CSV",
    "QUICK_STOP_OPTIONS",
    "ServoDrive",
    "StopRamp",
]

logger = logging.getLogger(__name__)

MODE_CSV = 9
"""Modes of operation 0x6060: cyclic synchronous velocity, the only mode."""

QUICK_STOP_OPTIONS = {
    0: "disable drive function",
    1: "slow down ramp, then switch on disabled",
    2: "quick stop ramp, then switch on disabled",
    5: "slow down ramp, stay in quick stop active",
    6: "quick stop ramp, stay in quick stop active",
}
"""0x605A values the emulated drive takes."""
FAULT_REACTION_OPTIONS = {0: "disable drive function", 1: "slow down ramp", 2: "quick stop ramp"}
"""0x605E values the emulated drive takes."""
ABORT_CONNECTION_OPTIONS = {0: "no action", 1: "fault", 2: "disable voltage", 3: "quick stop"}
"""0x6007 values the emulated drive takes."""
OPTION_DEFAULTS = {0x605A: 2, 0x605E: 2, 0x6007: 1}
"""The option codes' defaults (the EDS's): today's behaviour."""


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
        self.sm = Cia402StateMachine(quick_stop_option_code=OPTION_DEFAULTS[0x605A])
        self.fault_reaction_option = OPTION_DEFAULTS[0x605E]
        """Fault reaction option code 0x605E."""
        self.abort_connection_option = OPTION_DEFAULTS[0x6007]
        """Abort connection option code 0x6007."""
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
        if state is DriveState.QUICK_STOP_ACTIVE and not self._cycles.drive.unit.enabled:
            self.enter(self.sm.quick_stop_complete())  # option code 0: stopped at once

    def refresh(self) -> None:
        """Power stage and statusword onto a new emulation (a cycle start)."""
        self._apply_power()
        self._update_statusword()

    def _apply_power(self) -> None:
        """The power stage follows the CiA 402 state (and the option codes)."""
        unit = self._cycles.drive.unit
        state = self.sm.state
        if state is DriveState.OPERATION_ENABLED:
            if not unit.enabled:
                unit.set_enabled(True)
        elif state is DriveState.QUICK_STOP_ACTIVE:
            if self.sm.quick_stop_option_code == 0:
                unit.set_enabled(False)
            else:
                unit.quick_stop()
        elif state is DriveState.FAULT_REACTION_ACTIVE:
            if self.fault_reaction_option == 0:
                unit.set_enabled(False)
            else:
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

    def event_error(self, cause: EmcyCause, now: float | None = None) -> None:
        """A malformed SYNC or RPDO, or a connection loss with 0x6007 not 1: EMCY once until
        a good frame, statusword warning bit."""
        if cause in self._reported:
            return
        self._reported.add(cause)
        logger.warning("drive node %d: %s", self.node.node_id, cause.name)
        register = self.node.error_register | ERROR_REGISTER_COMMUNICATION
        now = self._clock() if now is None else now
        self.node.emcy(
            CAUSE_CODES[cause], register | ERROR_REGISTER_GENERIC, self._emcy_data(cause, now)
        )
        self.warning = True
        self._update_statusword()

    def abort_connection(self, cause: EmcyCause, now: float) -> None:
        """The connection was lost while the power stage was on (SYNC lost, NMT left
        OPERATIONAL): the reaction the abort connection option code 0x6007 selects."""
        option = self.abort_connection_option
        if option == 1:
            self.fault(cause, now)
            return
        logger.warning(
            "drive node %d: %s, abort connection option %d (%s)",
            self.node.node_id,
            cause.name,
            option,
            ABORT_CONNECTION_OPTIONS[option],
        )
        self.event_error(cause, now)
        if option == 2:
            self.enter(self.sm.command(Command.DISABLE_VOLTAGE))
        elif option == 3:
            self.enter(self.sm.command(Command.QUICK_STOP))

    def clear_warning(self, cause: EmcyCause) -> None:
        """A good frame of the kind ``cause`` was about: the warning ends with the last one,
        and then, if no fault is active either, the EMCY "error reset" (0x0000) says so (a
        master's list of active errors, e.g. canopen's ``node.emcy.active``, empties)."""
        if cause in self._reported:
            self._reported.discard(cause)
            if not self._reported:
                self.warning = False
                self._update_statusword()
                if not self.error_code:
                    self.node.emcy(0x0000, self.node.error_register, bytes(5))

    def reset_application(self) -> None:
        """NMT reset of the application: errors, controlword, mode and option codes back to
        their defaults, power on."""
        self.error_code = 0
        self.warning = False
        self._reported.clear()
        self.controlword = 0
        self.mode = MODE_CSV
        self.sm.quick_stop_option_code = OPTION_DEFAULTS[0x605A]
        self.fault_reaction_option = OPTION_DEFAULTS[0x605E]
        self.abort_connection_option = OPTION_DEFAULTS[0x6007]
        self.power_on()


class StopRamp:
    """The quick stop and fault reaction ramps down to standstill (option codes 1, 2, 5, 6).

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
        assert sample is not None, "called after the SYNC's answer, which sampled the plant"
        if not unit.enabled or (
            abs(sample.n_p) <= self._n_stop and abs(sample.n_demand) <= self._n_stop
        ):
            sm = self._servo.sm
            if state is DriveState.QUICK_STOP_ACTIVE:
                self._servo.enter(sm.quick_stop_complete())
            else:
                self._servo.enter(sm.fault_reaction_complete())

    def finish_without_sync(self) -> None:
        """Finish a fault reaction or a quick stop without SYNC: step the plant on the drive's
        own clock with the quick stop reference until standstill, then transition 14 (the
        torque off) or, for a quick stop, 12 (option codes 1, 2; 5, 6 stay in
        QUICK_STOP_ACTIVE at speed 0)."""
        cycles = self._cycles
        unit = cycles.drive.unit
        servo = self._servo
        state = servo.state
        if unit.enabled:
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
                recorder.record(cycles, servo.statusword, 0, n_active, False)
        if state is DriveState.QUICK_STOP_ACTIVE:
            servo.enter(servo.sm.quick_stop_complete())
        else:
            servo.enter(servo.sm.fault_reaction_complete())
