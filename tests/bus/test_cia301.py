"""The CiA 301 words (pure logic): the NMT slave state machine, SDO abort codes, COB-IDs."""

from __future__ import annotations

import itertools

import pytest
from canopen.sdo import SdoAbortedError

from immhil.bus import cia301
from immhil.bus.cia301 import (
    COB_NMT,
    COB_SYNC,
    NMT_SERVICES,
    NMT_TRANSITIONS,
    SDO_ABORTS,
    NmtCommand,
    NmtReset,
    NmtService,
    NmtState,
    NmtStateMachine,
    abort_text,
    cob_emcy,
    cob_heartbeat,
    cob_rpdo,
    cob_sdo_rx,
    cob_sdo_tx,
    cob_tpdo,
    nmt_transition,
)

# -- NMT ----------------------------------------------------------------------------------------

N = NmtState
NC = NmtCommand

NMT_CASES = [
    (N.PRE_OPERATIONAL, NC.START_REMOTE_NODE, N.OPERATIONAL),
    (N.STOPPED, NC.START_REMOTE_NODE, N.OPERATIONAL),
    (N.OPERATIONAL, NC.ENTER_PRE_OPERATIONAL, N.PRE_OPERATIONAL),
    (N.STOPPED, NC.ENTER_PRE_OPERATIONAL, N.PRE_OPERATIONAL),
    (N.PRE_OPERATIONAL, NC.STOP_REMOTE_NODE, N.STOPPED),
    (N.OPERATIONAL, NC.STOP_REMOTE_NODE, N.STOPPED),
]


def nmt_in(state: NmtState) -> NmtStateMachine:
    nmt = NmtStateMachine()
    if state is not N.INITIALISING:
        nmt.boot()
        if state is N.OPERATIONAL:
            nmt.command(0x01)
        elif state is N.STOPPED:
            nmt.command(0x02)
    assert nmt.state is state
    return nmt


def test_nmt_boot() -> None:
    nmt = NmtStateMachine()
    assert nmt.state is N.INITIALISING
    assert nmt.command(0x01) is None  # no commands while initialising
    nmt.boot()
    assert nmt.state is N.PRE_OPERATIONAL


@pytest.mark.parametrize(("source", "command", "target"), NMT_CASES)
def test_nmt_transitions(source: NmtState, command: NmtCommand, target: NmtState) -> None:
    nmt = nmt_in(source)
    t = nmt.command(int(command))
    assert t is not None and t.changes_state
    assert (t.source, t.target, t.reset) == (source, target, None)
    assert nmt.state is target
    assert set(t.numbers) & {3, 4, 5, 6, 7, 8}


@pytest.mark.parametrize("source", [N.PRE_OPERATIONAL, N.OPERATIONAL, N.STOPPED])
@pytest.mark.parametrize(
    ("command", "reset", "numbers"),
    [
        (NC.RESET_NODE, NmtReset.APPLICATION, (9, 10, 11)),
        (NC.RESET_COMMUNICATION, NmtReset.COMMUNICATION, (12, 13, 14)),
    ],
)
def test_nmt_resets(
    source: NmtState, command: NmtCommand, reset: NmtReset, numbers: tuple[int, ...]
) -> None:
    nmt = nmt_in(source)
    t = nmt.command(int(command))
    assert t is not None and t.changes_state
    assert t.reset is reset and t.numbers == numbers
    assert nmt.state is N.INITIALISING
    nmt.boot()
    assert nmt.state is N.PRE_OPERATIONAL


def test_nmt_commands_that_keep_the_state() -> None:
    changing = {(s, c) for s, c, _ in NMT_CASES}
    for state, command in itertools.product(
        (N.PRE_OPERATIONAL, N.OPERATIONAL, N.STOPPED),
        (NC.START_REMOTE_NODE, NC.STOP_REMOTE_NODE, NC.ENTER_PRE_OPERATIONAL),
    ):
        if (state, command) in changing:
            continue
        nmt = nmt_in(state)
        t = nmt.command(int(command))
        assert t is not None and not t.changes_state and t.numbers == ()
        assert nmt.state is state


@pytest.mark.parametrize("code", [0x00, 0x03, 0x50, 0x60, 0x7F, 0x83, 0xFF])
def test_unknown_nmt_commands_are_ignored(code: int) -> None:
    for state in (N.PRE_OPERATIONAL, N.OPERATIONAL, N.STOPPED):
        nmt = nmt_in(state)
        assert nmt.command(code) is None
        assert nmt.state is state
        assert nmt_transition(state, code) is None


def test_nmt_table_covers_every_reset() -> None:
    resets = [t for t in NMT_TRANSITIONS.values() if t.reset is not None]
    assert len(resets) == 6


def test_nmt_services() -> None:
    assert NMT_SERVICES[N.OPERATIONAL] == frozenset(NmtService)
    assert NMT_SERVICES[N.PRE_OPERATIONAL] == {NmtService.SDO, NmtService.SYNC, NmtService.EMCY}
    assert NMT_SERVICES[N.STOPPED] == frozenset()
    assert nmt_in(N.OPERATIONAL).allows(NmtService.PDO)
    assert not nmt_in(N.PRE_OPERATIONAL).allows(NmtService.PDO)
    assert nmt_in(N.PRE_OPERATIONAL).allows(NmtService.SDO)
    assert not nmt_in(N.STOPPED).allows(NmtService.SDO)
    assert not nmt_in(N.STOPPED).allows(NmtService.EMCY)
    assert int(N.PRE_OPERATIONAL) == 0x7F and int(N.OPERATIONAL) == 0x05


# -- SDO abort codes ----------------------------------------------------------------------------


def test_every_abort_code_canopen_knows_has_its_cia301_words() -> None:
    assert set(SdoAbortedError.CODES) <= set(SDO_ABORTS)
    assert all(text and text == text.strip() for text in SDO_ABORTS.values())


def test_every_named_abort_code_is_a_cia301_code() -> None:
    named = {n: getattr(cia301, n) for n in cia301.__all__ if n.startswith("ABORT_")}
    assert len(named) == 12 and len(set(named.values())) == 12
    assert set(named.values()) <= set(SDO_ABORTS)


def test_the_abort_frame() -> None:
    assert cia301.abort_frame(0x1018, 2, cia301.ABORT_COMMAND) == bytes.fromhex(
        "80181002 01000405"
    )


def test_abort_text() -> None:
    assert abort_text(0x06020000) == "0x06020000 (object does not exist in the object dictionary)"
    assert abort_text(0x12345678) == "0x12345678 (not a CiA 301 abort code)"


# -- predefined connection set ------------------------------------------------------------------


def test_cob_ids_of_the_predefined_connection_set() -> None:
    node = 5
    assert (COB_NMT, COB_SYNC, cob_emcy(node)) == (0x000, 0x080, 0x085)
    assert [cob_tpdo(n, node) for n in (1, 2, 3, 4)] == [0x185, 0x285, 0x385, 0x485]
    assert [cob_rpdo(n, node) for n in (1, 2, 3, 4)] == [0x205, 0x305, 0x405, 0x505]
    assert (cob_sdo_tx(node), cob_sdo_rx(node), cob_heartbeat(node)) == (0x585, 0x605, 0x705)
