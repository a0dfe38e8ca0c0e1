"""CiA 402 power drive state machine, controlwords and statuswords: pure logic, no I/O.

Enums plus transition tables that cite the standards' transition numbers (docs/design.md
section 6). The fake inverter (:mod:`immhil.emulator.fake_inverter`) drives them from the bus; the
gateway can use the same tables to command a drive and to read its statusword.

CiA 402 (IEC 61800-7-201) power drive system states
---------------------------------------------------

========  ========================  ======================  ===================================
number    from                      to                      event
========  ========================  ======================  ===================================
0         (power on / reset)        NOT_READY_TO_SWITCH_ON  automatic
1         NOT_READY_TO_SWITCH_ON    SWITCH_ON_DISABLED      automatic (initialisation done)
2         SWITCH_ON_DISABLED        READY_TO_SWITCH_ON      shutdown
3         READY_TO_SWITCH_ON        SWITCHED_ON             switch on
4         SWITCHED_ON               OPERATION_ENABLED       enable operation
5         OPERATION_ENABLED         SWITCHED_ON             disable operation
6         SWITCHED_ON               READY_TO_SWITCH_ON      shutdown
7         READY_TO_SWITCH_ON        SWITCH_ON_DISABLED      disable voltage or quick stop
8         OPERATION_ENABLED         READY_TO_SWITCH_ON      shutdown
9         OPERATION_ENABLED         SWITCH_ON_DISABLED      disable voltage
10        SWITCHED_ON               SWITCH_ON_DISABLED      disable voltage or quick stop
11        OPERATION_ENABLED         QUICK_STOP_ACTIVE       quick stop
12        QUICK_STOP_ACTIVE         SWITCH_ON_DISABLED      quick stop completed (option code
                                                            0..4) or disable voltage
13        any but FAULT_REACTION_   FAULT_REACTION_ACTIVE   fault
          ACTIVE and FAULT
14        FAULT_REACTION_ACTIVE     FAULT                   fault reaction completed
15        FAULT                     SWITCH_ON_DISABLED      fault reset (rising edge of bit 7)
16        QUICK_STOP_ACTIVE         OPERATION_ENABLED       enable operation (option code 5..8)
========  ========================  ======================  ===================================

"Switch on + enable operation" (``0bxxxx 1111``) in READY_TO_SWITCH_ON performs 3 then 4, as
CiA 402 allows. The controlword commands (bits 7, 3, 2, 1, 0; ``x`` = don't care):

==================  ===============  ====================================================
command             bits 7..0        note
==================  ===============  ====================================================
shutdown            ``0xxx x110``
switch on           ``0xxx 0111``    the same pattern is "disable operation" in
                                     OPERATION_ENABLED (transition 5)
enable operation    ``0xxx 1111``    "switch on + enable operation" in READY_TO_SWITCH_ON
disable voltage     ``0xxx xx0x``    has priority over every other pattern
quick stop          ``0xxx x01x``
fault reset         ``0 -> 1`` of 7  only a rising edge counts; while bit 7 is set no other
                                     command is decoded (every other command has bit 7 = 0)
==================  ===============  ====================================================

A command that has no transition in the current state is ignored (the state does not change),
as a drive does. The statusword bits 0-6 encode the state (:data:`STATUSWORD_STATE_BITS`); the
fake inverter adds bit 4 (voltage enabled: the emulated DC link is always charged), bit 9
(remote: the drive is commanded over the bus) and, in OPERATION_ENABLED, bit 12 (cyclic
synchronous velocity: the drive follows the target velocity).

The CiA 301 words (NMT, SDO abort codes, COB-IDs) are :mod:`immhil.bus.cia301`.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

__all__ = [
    "CONTROLWORD_DISABLE_VOLTAGE",
    "CONTROLWORD_ENABLE_OPERATION",
    "CONTROLWORD_FAULT_RESET",
    "CONTROLWORD_QUICK_STOP",
    "CONTROLWORD_SHUTDOWN",
    "CONTROLWORD_SWITCH_ON",
    "STATUSWORD_FAULT",
    "STATUSWORD_FOLLOWS_COMMAND",
    "STATUSWORD_OPERATION_ENABLED",
    "STATUSWORD_REMOTE",
    "STATUSWORD_STATE_BITS",
    "STATUSWORD_STATE_MASK",
    "STATUSWORD_VOLTAGE_ENABLED",
    "STATUSWORD_WARNING",
    "TRANSITIONS",
    "Cia402StateMachine",
    "Command",
    "DriveState",
    "Transition",
    "controlword",
    "decode_controlword",
    "encode_statusword",
    "state_from_statusword",
]


# -- CiA 402 -----------------------------------------------------------------------------------


class DriveState(enum.Enum):
    """The states of the CiA 402 power drive system (PDS) finite state automaton."""

    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


class Command(enum.Enum):
    """A controlword command, decoded from bits 0-3 and 7 (see :func:`decode_controlword`).

    ``SWITCH_ON`` is also "disable operation" and ``ENABLE_OPERATION`` also "switch on +
    enable operation": the bit pattern is the same, the state gives the meaning.
    """

    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"
    ENABLE_OPERATION = "enable operation"
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"
    FAULT_RESET = "fault reset"


CONTROLWORD_FAULT_RESET = 0x0080
"""Controlword bit 7: fault reset (acts on the rising edge)."""

_CW_SWITCH_ON = 0x0001
_CW_ENABLE_VOLTAGE = 0x0002
_CW_QUICK_STOP = 0x0004  # active low: 0 = quick stop
_CW_ENABLE_OPERATION = 0x0008

_COMMAND_WORDS: Mapping[Command, int] = MappingProxyType(
    {
        Command.SHUTDOWN: 0x0006,
        Command.SWITCH_ON: 0x0007,
        Command.ENABLE_OPERATION: 0x000F,
        Command.DISABLE_VOLTAGE: 0x0000,
        Command.QUICK_STOP: 0x0002,
        Command.FAULT_RESET: CONTROLWORD_FAULT_RESET,
    }
)


CONTROLWORD_SHUTDOWN = _COMMAND_WORDS[Command.SHUTDOWN]
"""Transitions 2, 6, 8."""
CONTROLWORD_SWITCH_ON = _COMMAND_WORDS[Command.SWITCH_ON]
"""Transition 3 (and 5, disable operation)."""
CONTROLWORD_ENABLE_OPERATION = _COMMAND_WORDS[Command.ENABLE_OPERATION]
"""Transition 4: switch on, enable voltage, quick stop off, enable operation."""
CONTROLWORD_DISABLE_VOLTAGE = _COMMAND_WORDS[Command.DISABLE_VOLTAGE]
"""Transitions 7, 9, 10, 12 (and the low half of the fault reset edge)."""
CONTROLWORD_QUICK_STOP = _COMMAND_WORDS[Command.QUICK_STOP]
"""Transitions 7, 10, 11."""


def controlword(command: Command) -> int:
    """The canonical controlword of a command (all don't-care bits 0).

    Parameters
    ----------
    command
        The command.

    Returns
    -------
    int
        ``0x0006`` shutdown, ``0x0007`` switch on / disable operation, ``0x000F`` enable
        operation, ``0x0000`` disable voltage, ``0x0002`` quick stop, ``0x0080`` fault reset
        (send a word with bit 7 = 0 before it: only the rising edge resets).
    """
    return _COMMAND_WORDS[command]


def decode_controlword(word: int) -> Command | None:
    """Decode the command bit pattern of a controlword (without edge detection).

    Parameters
    ----------
    word
        Controlword 0x6040, 0..0xFFFF. Bits 4-6 and 8-15 (operation mode specific, halt,
        manufacturer specific) are don't care.

    Returns
    -------
    Command or None
        :attr:`Command.FAULT_RESET` whenever bit 7 is set (whether it is a rising edge is for
        :class:`Cia402StateMachine` to decide); None for no pattern (cannot happen for
        bits 0-3, every combination is a command).

    Raises
    ------
    ValueError
        If ``word`` is not a 16-bit unsigned integer.
    """
    if not 0 <= word <= 0xFFFF:
        raise ValueError(f"controlword must be 0..0xFFFF, got {word!r}")
    if word & CONTROLWORD_FAULT_RESET:
        return Command.FAULT_RESET
    if not word & _CW_ENABLE_VOLTAGE:
        return Command.DISABLE_VOLTAGE  # 0xxx xx0x
    if not word & _CW_QUICK_STOP:
        return Command.QUICK_STOP  # 0xxx x01x
    if not word & _CW_SWITCH_ON:
        return Command.SHUTDOWN  # 0xxx x110
    if word & _CW_ENABLE_OPERATION:
        return Command.ENABLE_OPERATION  # 0xxx 1111
    return Command.SWITCH_ON  # 0xxx 0111


@dataclass(frozen=True)
class Transition:
    """One transition of the CiA 402 state automaton.

    Attributes
    ----------
    number
        The standard's transition number, 0..16.
    source
        The state left (None for transition 0, power on).
    target
        The state entered.
    event
        What triggers it, in the standard's words.
    """

    number: int
    source: DriveState | None
    target: DriveState
    event: str


_S = DriveState

TRANSITIONS: Mapping[int, Transition] = MappingProxyType(
    {
        t.number: t
        for t in (
            Transition(0, None, _S.NOT_READY_TO_SWITCH_ON, "power on or reset"),
            Transition(1, _S.NOT_READY_TO_SWITCH_ON, _S.SWITCH_ON_DISABLED, "initialised"),
            Transition(2, _S.SWITCH_ON_DISABLED, _S.READY_TO_SWITCH_ON, "shutdown"),
            Transition(3, _S.READY_TO_SWITCH_ON, _S.SWITCHED_ON, "switch on"),
            Transition(4, _S.SWITCHED_ON, _S.OPERATION_ENABLED, "enable operation"),
            Transition(5, _S.OPERATION_ENABLED, _S.SWITCHED_ON, "disable operation"),
            Transition(6, _S.SWITCHED_ON, _S.READY_TO_SWITCH_ON, "shutdown"),
            Transition(
                7, _S.READY_TO_SWITCH_ON, _S.SWITCH_ON_DISABLED, "disable voltage or quick stop"
            ),
            Transition(8, _S.OPERATION_ENABLED, _S.READY_TO_SWITCH_ON, "shutdown"),
            Transition(9, _S.OPERATION_ENABLED, _S.SWITCH_ON_DISABLED, "disable voltage"),
            Transition(10, _S.SWITCHED_ON, _S.SWITCH_ON_DISABLED, "disable voltage or quick stop"),
            Transition(11, _S.OPERATION_ENABLED, _S.QUICK_STOP_ACTIVE, "quick stop"),
            Transition(
                12,
                _S.QUICK_STOP_ACTIVE,
                _S.SWITCH_ON_DISABLED,
                "quick stop completed or disable voltage",
            ),
            Transition(13, None, _S.FAULT_REACTION_ACTIVE, "fault"),
            Transition(14, _S.FAULT_REACTION_ACTIVE, _S.FAULT, "fault reaction completed"),
            Transition(15, _S.FAULT, _S.SWITCH_ON_DISABLED, "fault reset"),
            Transition(16, _S.QUICK_STOP_ACTIVE, _S.OPERATION_ENABLED, "enable operation"),
        )
    }
)
"""The transitions by number. Transition 13 has ``source`` None: it leaves any state but
FAULT_REACTION_ACTIVE and FAULT."""

# (state, command) -> transition numbers, in order. Missing pairs: the command is ignored.
_COMMAND_TABLE: Mapping[tuple[DriveState, Command], tuple[int, ...]] = MappingProxyType(
    {
        (_S.SWITCH_ON_DISABLED, Command.SHUTDOWN): (2,),
        (_S.READY_TO_SWITCH_ON, Command.SWITCH_ON): (3,),
        (_S.READY_TO_SWITCH_ON, Command.ENABLE_OPERATION): (3, 4),
        (_S.READY_TO_SWITCH_ON, Command.DISABLE_VOLTAGE): (7,),
        (_S.READY_TO_SWITCH_ON, Command.QUICK_STOP): (7,),
        (_S.SWITCHED_ON, Command.ENABLE_OPERATION): (4,),
        (_S.SWITCHED_ON, Command.SHUTDOWN): (6,),
        (_S.SWITCHED_ON, Command.DISABLE_VOLTAGE): (10,),
        (_S.SWITCHED_ON, Command.QUICK_STOP): (10,),
        (_S.OPERATION_ENABLED, Command.SWITCH_ON): (5,),  # "disable operation"
        (_S.OPERATION_ENABLED, Command.SHUTDOWN): (8,),
        (_S.OPERATION_ENABLED, Command.DISABLE_VOLTAGE): (9,),
        (_S.OPERATION_ENABLED, Command.QUICK_STOP): (11,),
        (_S.QUICK_STOP_ACTIVE, Command.DISABLE_VOLTAGE): (12,),
        (_S.QUICK_STOP_ACTIVE, Command.ENABLE_OPERATION): (16,),  # option code 5..8 only
        (_S.FAULT, Command.FAULT_RESET): (15,),  # rising edge only
    }
)

STATUSWORD_STATE_BITS: Mapping[DriveState, tuple[int, int]] = MappingProxyType(
    {
        _S.NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),  # xxxx xxxx x0xx 0000
        _S.SWITCH_ON_DISABLED: (0x4F, 0x40),  # x1xx 0000
        _S.READY_TO_SWITCH_ON: (0x6F, 0x21),  # x01x 0001
        _S.SWITCHED_ON: (0x6F, 0x23),  # x01x 0011
        _S.OPERATION_ENABLED: (0x6F, 0x27),  # x01x 0111
        _S.QUICK_STOP_ACTIVE: (0x6F, 0x07),  # x00x 0111
        _S.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),  # x0xx 1111
        _S.FAULT: (0x4F, 0x08),  # x0xx 1000
    }
)
"""Per state ``(mask, value)`` of statusword bits 0-3, 5, 6: ``sw & mask == value``."""

STATUSWORD_STATE_MASK = 0x006F
"""Statusword bits 0-3, 5, 6 that tell the state once the drive is switched on."""
STATUSWORD_FAULT = 0x0008
"""Statusword bit 3: fault (set in FAULT_REACTION_ACTIVE and FAULT)."""
STATUSWORD_OPERATION_ENABLED = STATUSWORD_STATE_BITS[DriveState.OPERATION_ENABLED][1]
"""The state bits of 'operation enabled' alone (0x0027): what the emulated drive's TPDO1
reports while it runs, with the other bits clear."""
STATUSWORD_VOLTAGE_ENABLED = 0x0010
"""Statusword bit 4: high voltage (DC link) applied."""
STATUSWORD_WARNING = 0x0080
"""Statusword bit 7: warning."""
STATUSWORD_REMOTE = 0x0200
"""Statusword bit 9: remote, the drive follows the controlword from the bus."""
STATUSWORD_FOLLOWS_COMMAND = 0x1000
"""Statusword bit 12 in cyclic synchronous velocity mode: the target velocity is followed."""


def encode_statusword(
    state: DriveState,
    *,
    voltage_enabled: bool = True,
    remote: bool = True,
    warning: bool = False,
    follows_command: bool | None = None,
) -> int:
    """The statusword 0x6041 of a state.

    Parameters
    ----------
    state
        The CiA 402 state (bits 0-3, 5, 6 as in :data:`STATUSWORD_STATE_BITS`; bit 5
        "quick stop" is 1 where the pattern leaves it open and no quick stop is active).
    voltage_enabled
        Bit 4: the DC link is charged. Never set in NOT_READY_TO_SWITCH_ON.
    remote
        Bit 9.
    warning
        Bit 7.
    follows_command
        Bit 12 (cyclic synchronous modes: the drive follows the cyclic target). Default: set
        exactly in OPERATION_ENABLED.

    Returns
    -------
    int
        The 16-bit statusword.
    """
    word = STATUSWORD_STATE_BITS[state][1]
    if voltage_enabled and state is not DriveState.NOT_READY_TO_SWITCH_ON:
        word |= STATUSWORD_VOLTAGE_ENABLED
    if remote:
        word |= STATUSWORD_REMOTE
    if warning:
        word |= STATUSWORD_WARNING
    if follows_command is None:
        follows_command = state is DriveState.OPERATION_ENABLED
    if follows_command:
        word |= STATUSWORD_FOLLOWS_COMMAND
    return word


def state_from_statusword(word: int) -> DriveState:
    """Decode the CiA 402 state from a statusword (bits 0-3, 5, 6; other bits ignored).

    Raises
    ------
    ValueError
        If bits 0-3, 5, 6 match no state (e.g. ``0x0001`` with bit 5 clear).
    """
    for state, (mask, value) in STATUSWORD_STATE_BITS.items():
        if word & mask == value:
            return state
    raise ValueError(f"statusword 0x{word:04X} encodes no CiA 402 state")


class Cia402StateMachine:
    """The CiA 402 PDS state automaton of one drive (pure logic).

    Parameters
    ----------
    quick_stop_option_code
        0x605A. 0..4: after the quick stop the drive goes to SWITCH_ON_DISABLED (transition 12
        on :meth:`quick_stop_complete`); 5..8: it stays in QUICK_STOP_ACTIVE and "enable
        operation" returns to OPERATION_ENABLED (transition 16). The fake inverter uses 2
        (slow down on the quick stop ramp, then switch on disabled).

    Notes
    -----
    The automaton starts in NOT_READY_TO_SWITCH_ON (transition 0); :meth:`initialised` does
    transition 1. Each method returns the transitions it took, in order (empty: nothing
    changed). The fault reset edge detector remembers bit 7 of the last controlword given to
    :meth:`controlword`, whatever its source (PDO or SDO).
    """

    def __init__(self, quick_stop_option_code: int = 2) -> None:
        if not 0 <= quick_stop_option_code <= 8:
            raise ValueError(
                f"quick stop option code must be 0..8, got {quick_stop_option_code!r}"
            )
        self.quick_stop_option_code = quick_stop_option_code
        self.state = DriveState.NOT_READY_TO_SWITCH_ON
        self._bit7 = False

    @property
    def power_enabled(self) -> bool:
        """True in the states in which the power stage produces torque (OPERATION_ENABLED,
        QUICK_STOP_ACTIVE, FAULT_REACTION_ACTIVE)."""
        return self.state in (
            DriveState.OPERATION_ENABLED,
            DriveState.QUICK_STOP_ACTIVE,
            DriveState.FAULT_REACTION_ACTIVE,
        )

    def _take(self, *numbers: int) -> tuple[Transition, ...]:
        taken = tuple(TRANSITIONS[n] for n in numbers)
        if taken:
            self.state = taken[-1].target
        return taken

    def reset(self) -> tuple[Transition, ...]:
        """Transition 0: power on or reset of the application (edge memory cleared)."""
        self._bit7 = False
        return self._take(0)

    def initialised(self) -> tuple[Transition, ...]:
        """Transition 1 (only from NOT_READY_TO_SWITCH_ON)."""
        if self.state is DriveState.NOT_READY_TO_SWITCH_ON:
            return self._take(1)
        return ()

    def controlword(self, word: int) -> tuple[Transition, ...]:
        """Apply a controlword (0x6040) and return the transitions taken.

        Raises
        ------
        ValueError
            If ``word`` is not 0..0xFFFF.
        """
        command = decode_controlword(word)
        rising = bool(word & CONTROLWORD_FAULT_RESET) and not self._bit7
        self._bit7 = bool(word & CONTROLWORD_FAULT_RESET)
        if command is Command.FAULT_RESET and not rising:
            return ()
        return self.command(command)

    def command(self, command: Command | None) -> tuple[Transition, ...]:
        """Apply an already decoded command (a FAULT_RESET here counts as a rising edge)."""
        if command is None:
            return ()
        numbers = _COMMAND_TABLE.get((self.state, command), ())
        if numbers == (16,) and self.quick_stop_option_code < 5:
            return ()
        return self._take(*numbers)

    def fault(self) -> tuple[Transition, ...]:
        """Transition 13: a fault occurred (ignored in FAULT_REACTION_ACTIVE and FAULT)."""
        if self.state in (DriveState.FAULT_REACTION_ACTIVE, DriveState.FAULT):
            return ()
        return self._take(13)

    def fault_reaction_complete(self) -> tuple[Transition, ...]:
        """Transition 14 (only from FAULT_REACTION_ACTIVE)."""
        if self.state is DriveState.FAULT_REACTION_ACTIVE:
            return self._take(14)
        return ()

    def quick_stop_complete(self) -> tuple[Transition, ...]:
        """Transition 12 when the quick stop has stopped the motor (option codes 0..4)."""
        if self.state is DriveState.QUICK_STOP_ACTIVE and self.quick_stop_option_code <= 4:
            return self._take(12)
        return ()

    def statusword(self, **bits: bool) -> int:
        """The statusword of the current state (keywords as :func:`encode_statusword`)."""
        return encode_statusword(self.state, **bits)
