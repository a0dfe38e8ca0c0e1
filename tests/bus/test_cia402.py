"""CiA 402 drive state machine, controlwords and statuswords (pure logic)."""

from __future__ import annotations

import pytest

from immhil.bus.cia402 import (
    STATUSWORD_FOLLOWS_COMMAND,
    STATUSWORD_REMOTE,
    STATUSWORD_VOLTAGE_ENABLED,
    STATUSWORD_WARNING,
    TRANSITIONS,
    Cia402StateMachine,
    Command,
    DriveState,
    controlword,
    decode_controlword,
    encode_statusword,
    state_from_statusword,
)

S = DriveState
C = Command

# Every command transition of CiA 402: (from, controlword, to, transition numbers).
COMMAND_CASES = [
    (S.SWITCH_ON_DISABLED, 0x06, S.READY_TO_SWITCH_ON, (2,)),
    (S.READY_TO_SWITCH_ON, 0x07, S.SWITCHED_ON, (3,)),
    (S.READY_TO_SWITCH_ON, 0x0F, S.OPERATION_ENABLED, (3, 4)),
    (S.SWITCHED_ON, 0x0F, S.OPERATION_ENABLED, (4,)),
    (S.OPERATION_ENABLED, 0x07, S.SWITCHED_ON, (5,)),
    (S.SWITCHED_ON, 0x06, S.READY_TO_SWITCH_ON, (6,)),
    (S.READY_TO_SWITCH_ON, 0x00, S.SWITCH_ON_DISABLED, (7,)),
    (S.READY_TO_SWITCH_ON, 0x02, S.SWITCH_ON_DISABLED, (7,)),
    (S.OPERATION_ENABLED, 0x06, S.READY_TO_SWITCH_ON, (8,)),
    (S.OPERATION_ENABLED, 0x00, S.SWITCH_ON_DISABLED, (9,)),
    (S.SWITCHED_ON, 0x00, S.SWITCH_ON_DISABLED, (10,)),
    (S.SWITCHED_ON, 0x02, S.SWITCH_ON_DISABLED, (10,)),
    (S.OPERATION_ENABLED, 0x02, S.QUICK_STOP_ACTIVE, (11,)),
    (S.QUICK_STOP_ACTIVE, 0x00, S.SWITCH_ON_DISABLED, (12,)),
]

# controlword sequences from SWITCH_ON_DISABLED that reach each state by commands
PATHS = {
    S.SWITCH_ON_DISABLED: (),
    S.READY_TO_SWITCH_ON: (0x06,),
    S.SWITCHED_ON: (0x06, 0x07),
    S.OPERATION_ENABLED: (0x06, 0x07, 0x0F),
    S.QUICK_STOP_ACTIVE: (0x06, 0x07, 0x0F, 0x02),
}


def machine_in(state: DriveState, option: int = 2) -> Cia402StateMachine:
    """A state machine brought to ``state`` the way a master would."""
    sm = Cia402StateMachine(quick_stop_option_code=option)
    sm.initialised()
    if state is S.NOT_READY_TO_SWITCH_ON:
        sm.reset()
    elif state is S.FAULT_REACTION_ACTIVE:
        sm.fault()
    elif state is S.FAULT:
        sm.fault()
        sm.fault_reaction_complete()
    else:
        for word in PATHS[state]:
            sm.controlword(word)
    assert sm.state is state
    return sm


def test_transition_table_is_complete_and_numbered() -> None:
    assert sorted(TRANSITIONS) == list(range(17))
    for number, t in TRANSITIONS.items():
        assert t.number == number
    assert TRANSITIONS[0].target is S.NOT_READY_TO_SWITCH_ON
    assert TRANSITIONS[13].source is None
    assert TRANSITIONS[15].source is S.FAULT


def test_power_on_and_initialisation() -> None:
    sm = Cia402StateMachine()
    assert sm.state is S.NOT_READY_TO_SWITCH_ON
    assert [t.number for t in sm.initialised()] == [1]
    assert sm.state is S.SWITCH_ON_DISABLED
    assert sm.initialised() == ()  # only from NOT_READY_TO_SWITCH_ON
    assert [t.number for t in sm.reset()] == [0]
    assert sm.state is S.NOT_READY_TO_SWITCH_ON


@pytest.mark.parametrize(("source", "word", "target", "numbers"), COMMAND_CASES)
def test_command_transitions(
    source: DriveState, word: int, target: DriveState, numbers: tuple[int, ...]
) -> None:
    sm = machine_in(source)
    taken = sm.controlword(word)
    assert tuple(t.number for t in taken) == numbers
    assert sm.state is target
    assert taken[0].source is source
    assert taken[-1].target is target


@pytest.mark.parametrize(("source", "word", "target", "numbers"), COMMAND_CASES)
def test_dont_care_bits_do_not_matter(
    source: DriveState, word: int, target: DriveState, numbers: tuple[int, ...]
) -> None:
    sm = machine_in(source)
    # bits 4-6 (operation mode specific), 8 (halt), 9-15 are don't care; bit 3 where "x"
    noisy = word | 0xFF70
    if decode_controlword(word) in (C.SHUTDOWN, C.DISABLE_VOLTAGE, C.QUICK_STOP):
        noisy |= 0x0008
    taken = sm.controlword(noisy)
    assert tuple(t.number for t in taken) == numbers
    assert sm.state is target


ALL_WORDS = {C.SHUTDOWN: 0x06, C.SWITCH_ON: 0x07, C.ENABLE_OPERATION: 0x0F,
             C.DISABLE_VOLTAGE: 0x00, C.QUICK_STOP: 0x02}  # fmt: skip


@pytest.mark.parametrize("state", list(DriveState))
def test_illegal_commands_leave_the_state(state: DriveState) -> None:
    legal = {(s, decode_controlword(w)) for s, w, _, _ in COMMAND_CASES}
    for command, word in ALL_WORDS.items():
        if (state, command) in legal:
            continue
        sm = machine_in(state)
        assert sm.controlword(word) == (), (state, command)
        assert sm.state is state


@pytest.mark.parametrize("state", [s for s in DriveState if s not in (S.FAULT,)])
def test_fault_reset_outside_fault_does_nothing(state: DriveState) -> None:
    sm = machine_in(state)
    assert sm.controlword(0x80) == ()
    assert sm.state is state


@pytest.mark.parametrize(
    "state", [s for s in DriveState if s not in (S.FAULT_REACTION_ACTIVE, S.FAULT)]
)
def test_fault_from_any_state(state: DriveState) -> None:
    sm = machine_in(state)
    assert [t.number for t in sm.fault()] == [13]
    assert sm.state is S.FAULT_REACTION_ACTIVE
    assert sm.fault() == ()  # a second fault during the reaction changes nothing
    for word in ALL_WORDS.values():  # commands are ignored during the fault reaction
        assert sm.controlword(word) == ()
    assert [t.number for t in sm.fault_reaction_complete()] == [14]
    assert sm.state is S.FAULT
    assert sm.fault() == ()
    assert sm.fault_reaction_complete() == ()


def test_fault_reset_only_on_rising_edge_of_bit_7() -> None:
    sm = machine_in(S.FAULT)
    for word in ALL_WORDS.values():  # no command but fault reset leaves FAULT
        assert sm.controlword(word) == ()
        assert sm.state is S.FAULT
    sm = machine_in(S.FAULT)
    assert [t.number for t in sm.controlword(0x80)] == [15]
    assert sm.state is S.SWITCH_ON_DISABLED
    # bit 7 held: a later fault is not reset by the same high level
    sm = machine_in(S.SWITCH_ON_DISABLED)
    sm.controlword(0x80)
    sm.fault()
    sm.fault_reaction_complete()
    assert sm.controlword(0x80) == ()
    assert sm.controlword(0x86) == ()  # bit 7 still high: no edge, no other command
    assert sm.state is S.FAULT
    assert sm.controlword(0x00) == ()
    assert [t.number for t in sm.controlword(0x80)] == [15]
    assert sm.state is S.SWITCH_ON_DISABLED


def test_fault_reset_edge_during_fault_reaction_is_lost() -> None:
    sm = machine_in(S.FAULT_REACTION_ACTIVE)
    assert sm.controlword(0x80) == ()
    sm.fault_reaction_complete()
    assert sm.controlword(0x80) == ()  # still high: the edge was during the reaction
    sm.controlword(0x00)
    assert [t.number for t in sm.controlword(0x80)] == [15]


def test_bit_7_high_blocks_other_commands() -> None:
    sm = machine_in(S.SWITCH_ON_DISABLED)
    assert sm.controlword(0x86) == ()
    assert sm.state is S.SWITCH_ON_DISABLED
    assert [t.number for t in sm.controlword(0x06)] == [2]


def test_quick_stop_option_code_2_goes_to_switch_on_disabled() -> None:
    sm = machine_in(S.QUICK_STOP_ACTIVE, option=2)
    assert sm.controlword(0x0F) == ()  # transition 16 needs option codes 5..8
    assert sm.state is S.QUICK_STOP_ACTIVE
    assert [t.number for t in sm.quick_stop_complete()] == [12]
    assert sm.state is S.SWITCH_ON_DISABLED
    assert sm.quick_stop_complete() == ()


def test_quick_stop_option_code_6_stays_and_allows_16() -> None:
    sm = machine_in(S.QUICK_STOP_ACTIVE, option=6)
    assert sm.quick_stop_complete() == ()
    assert sm.state is S.QUICK_STOP_ACTIVE
    assert [t.number for t in sm.controlword(0x0F)] == [16]
    assert sm.state is S.OPERATION_ENABLED


def test_invalid_arguments() -> None:
    with pytest.raises(ValueError, match="quick stop option"):
        Cia402StateMachine(quick_stop_option_code=9)
    with pytest.raises(ValueError, match="controlword"):
        decode_controlword(0x10000)
    with pytest.raises(ValueError, match="controlword"):
        Cia402StateMachine().controlword(-1)


def test_power_enabled_states() -> None:
    on = {S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE, S.FAULT_REACTION_ACTIVE}
    for state in DriveState:
        assert machine_in(state).power_enabled is (state in on)


@pytest.mark.parametrize(
    ("low", "command"),
    [
        (0b0110, C.SHUTDOWN),
        (0b1110, C.SHUTDOWN),
        (0b0111, C.SWITCH_ON),
        (0b1111, C.ENABLE_OPERATION),
        (0b0000, C.DISABLE_VOLTAGE),
        (0b0001, C.DISABLE_VOLTAGE),
        (0b0100, C.DISABLE_VOLTAGE),
        (0b1101, C.DISABLE_VOLTAGE),
        (0b0010, C.QUICK_STOP),
        (0b0011, C.QUICK_STOP),
        (0b1011, C.QUICK_STOP),
    ],
)
def test_decode_controlword_patterns(low: int, command: Command) -> None:
    for high in (0x0000, 0x0070, 0x0100, 0xFF00, 0xFF70):
        assert decode_controlword(high | low) is command
    assert decode_controlword(0x0080 | low) is C.FAULT_RESET


def test_every_low_nibble_decodes_to_a_command() -> None:
    for low in range(16):
        assert decode_controlword(low) is not None


def test_canonical_controlwords_round_trip() -> None:
    for command in Command:
        assert decode_controlword(controlword(command)) is command
    assert controlword(C.ENABLE_OPERATION) == 0x000F


STATUS_CASES = {
    S.NOT_READY_TO_SWITCH_ON: 0x0000,
    S.SWITCH_ON_DISABLED: 0x0040,
    S.READY_TO_SWITCH_ON: 0x0021,
    S.SWITCHED_ON: 0x0023,
    S.OPERATION_ENABLED: 0x0027,
    S.QUICK_STOP_ACTIVE: 0x0007,
    S.FAULT_REACTION_ACTIVE: 0x000F,
    S.FAULT: 0x0008,
}


@pytest.mark.parametrize(("state", "bits"), STATUS_CASES.items())
def test_statusword_per_state(state: DriveState, bits: int) -> None:
    plain = encode_statusword(state, voltage_enabled=False, remote=False)
    assert plain & ~STATUSWORD_FOLLOWS_COMMAND == bits
    word = encode_statusword(state)
    assert word & 0x6F == bits & 0x6F
    assert word & STATUSWORD_REMOTE
    assert bool(word & STATUSWORD_VOLTAGE_ENABLED) is (state is not S.NOT_READY_TO_SWITCH_ON)
    assert bool(word & STATUSWORD_FOLLOWS_COMMAND) is (state is S.OPERATION_ENABLED)
    assert not word & STATUSWORD_WARNING
    assert encode_statusword(state, warning=True) & STATUSWORD_WARNING
    assert state_from_statusword(word) is state
    assert state_from_statusword(plain) is state
    # manufacturer bits and the other bits do not disturb the decoding
    assert state_from_statusword(word | 0xC100 | STATUSWORD_WARNING) is state
    assert machine_in(state).statusword() == word


def test_statusword_of_operation_enabled_is_the_usual_value() -> None:
    assert encode_statusword(S.OPERATION_ENABLED) == 0x1237
    assert encode_statusword(S.SWITCH_ON_DISABLED) == 0x0250


def test_statusword_without_state() -> None:
    with pytest.raises(ValueError, match="no CiA 402 state"):
        state_from_statusword(0x0001)  # ready to switch on without quick stop bit
