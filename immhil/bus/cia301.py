"""The CiA 301 words: NMT commands and the NMT slave state machine, SDO abort codes, COB-IDs.

Pure logic and constants, no I/O: the one definition the gateway, the commissioning commands,
the safety monitor, the SDO helpers, the frame codec and the emulated nodes use (the CiA 402
words are :mod:`immhil.bus.cia402`; docs/design.md section 3).

CiA 301 NMT slave
-----------------

=====================  =============================  =============================  =======
command (byte 0)       from                           to                             CiA 301
=====================  =============================  =============================  =======
(power on)             --                             INITIALISING                   (1)
(boot-up sent)         INITIALISING                   PRE_OPERATIONAL                (2)
0x01 start             PRE_OPERATIONAL, STOPPED       OPERATIONAL                    (3),(6)
0x80 enter pre-op      OPERATIONAL, STOPPED           PRE_OPERATIONAL                (4),(7)
0x02 stop              PRE_OPERATIONAL, OPERATIONAL   STOPPED                        (5),(8)
0x81 reset node        any                            INITIALISING (reset appl.)     (9)-(11)
0x82 reset comm.       any                            INITIALISING (reset comm.)     (12)-(14)
=====================  =============================  =============================  =======

The standard numbers the arrows of its Fig. "NMT state diagram" in pairs and triples per
service; the table cites the numbers of the service, not of the single arrow. Services per
state (:data:`NMT_SERVICES`): SDO in PRE_OPERATIONAL and OPERATIONAL, PDO only in OPERATIONAL,
SYNC and EMCY in PRE_OPERATIONAL and OPERATIONAL, NMT and heartbeat always.

python-canopen's :class:`canopen.nmt.NmtSlave` (used by :class:`canopen.LocalNode`) keeps a
state and produces the heartbeat, which the fake inverter reuses. It lacks what this module
adds: it accepts command codes that CiA 301 does not define for NMT (0x50, 0x60), after a reset
command from the bus it stays in INITIALISING (no boot-up, no return to PRE_OPERATIONAL), it
does not distinguish the two resets, and it does not gate the services per state.

SDO abort codes
---------------

:data:`SDO_ABORTS` gives the words of CiA 301 for every abort code (the codes of canopen's
``SdoAbortedError.CODES``, and the same meaning); the ``ABORT_*`` constants name the codes
immhil sends or tells apart. :func:`abort_text` makes a code readable for a log or an error;
:func:`abort_frame` is the frame of an abort.

Predefined connection set
-------------------------

The default COB-IDs of node ``n`` (:data:`COB_NMT`, :data:`COB_SYNC`, :func:`cob_emcy`,
:func:`cob_tpdo`, :func:`cob_rpdo`, :func:`cob_sdo_tx`, :func:`cob_sdo_rx`,
:func:`cob_heartbeat`): NMT 0x000, SYNC 0x080, EMCY 0x080 + n, TPDO1..4
0x180/0x280/0x380/0x480 + n, RPDO1..4 0x200/0x300/0x400/0x500 + n, SDO response 0x580 + n,
SDO request 0x600 + n, heartbeat and boot-up 0x700 + n. The bits of a COB-ID entry are
``COB_ID_*``; :func:`restricted_cob_id` tells the CAN-IDs no SYNC or PDO may take.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

__all__ = [
    "ABORT_COMMAND",
    "ABORT_DEVICE_STATE",
    "ABORT_GENERAL",
    "ABORT_NOT_MAPPABLE",
    "ABORT_NO_OBJECT",
    "ABORT_NO_SUBINDEX",
    "ABORT_PDO_LENGTH",
    "ABORT_RANGE",
    "ABORT_READ_ONLY",
    "ABORT_TOO_HIGH",
    "ABORT_TOO_LOW",
    "ABORT_UNSUPPORTED",
    "COB_ID_CAN_ID",
    "COB_ID_EXTENDED",
    "COB_ID_INVALID",
    "COB_ID_NO_RTR",
    "COB_ID_RESERVED",
    "COB_NMT",
    "COB_SYNC",
    "NMT_SERVICES",
    "NMT_TRANSITIONS",
    "SDO_ABORTS",
    "NmtCommand",
    "NmtReset",
    "NmtService",
    "NmtState",
    "NmtStateMachine",
    "NmtTransition",
    "abort_frame",
    "abort_text",
    "cob_emcy",
    "cob_heartbeat",
    "cob_rpdo",
    "cob_sdo_rx",
    "cob_sdo_tx",
    "cob_tpdo",
    "nmt_transition",
    "restricted_cob_id",
]


# -- CiA 301 NMT slave -------------------------------------------------------------------------


class NmtState(enum.IntEnum):
    """NMT slave states; the value is the state code of the heartbeat (CiA 301)."""

    INITIALISING = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class NmtCommand(enum.IntEnum):
    """NMT command specifiers (byte 0 of the NMT frame 0x000, CiA 301)."""

    START_REMOTE_NODE = 0x01
    STOP_REMOTE_NODE = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtReset(enum.Enum):
    """What a reset command resets before the node boots again."""

    APPLICATION = "application"
    """Reset node: manufacturer and profile area (0x2000-0x9FFF) and communication area."""
    COMMUNICATION = "communication"
    """Reset communication: communication area 0x1000-0x1FFF only."""


class NmtService(enum.Enum):
    """CiA 301 services whose availability depends on the NMT state."""

    SDO = "sdo"
    PDO = "pdo"
    SYNC = "sync"
    EMCY = "emcy"


NMT_SERVICES: Mapping[NmtState, frozenset[NmtService]] = MappingProxyType(
    {
        NmtState.INITIALISING: frozenset(),
        NmtState.PRE_OPERATIONAL: frozenset({NmtService.SDO, NmtService.SYNC, NmtService.EMCY}),
        NmtState.OPERATIONAL: frozenset(NmtService),
        NmtState.STOPPED: frozenset(),
    }
)
"""Services available per NMT state (NMT and heartbeat are always available)."""


@dataclass(frozen=True)
class NmtTransition:
    """The effect of an NMT command.

    Attributes
    ----------
    command
        The command.
    source, target
        States before and after (``target`` INITIALISING for the resets: the node then
        boots and enters PRE_OPERATIONAL, transition (2)).
    numbers
        The CiA 301 numbers of this service's arrows.
    reset
        What a reset command resets, None for the other commands.
    """

    command: NmtCommand
    source: NmtState
    target: NmtState
    numbers: tuple[int, ...]
    reset: NmtReset | None = None

    @property
    def changes_state(self) -> bool:
        """False for a command that leaves the state as it is (start while operational)."""
        return self.source is not self.target or self.reset is not None


_N = NmtState
_C = NmtCommand

# (source, command) -> (target, CiA 301 numbers, reset). Pairs not listed: no state change.
_NMT_TABLE: Mapping[tuple[NmtState, NmtCommand], tuple[NmtState, tuple[int, ...]]] = (
    MappingProxyType(
        {
            (_N.PRE_OPERATIONAL, _C.START_REMOTE_NODE): (_N.OPERATIONAL, (3, 6)),
            (_N.STOPPED, _C.START_REMOTE_NODE): (_N.OPERATIONAL, (3, 6)),
            (_N.OPERATIONAL, _C.ENTER_PRE_OPERATIONAL): (_N.PRE_OPERATIONAL, (4, 7)),
            (_N.STOPPED, _C.ENTER_PRE_OPERATIONAL): (_N.PRE_OPERATIONAL, (4, 7)),
            (_N.PRE_OPERATIONAL, _C.STOP_REMOTE_NODE): (_N.STOPPED, (5, 8)),
            (_N.OPERATIONAL, _C.STOP_REMOTE_NODE): (_N.STOPPED, (5, 8)),
        }
    )
)
_RESETS: Mapping[NmtCommand, tuple[NmtReset, tuple[int, ...]]] = MappingProxyType(
    {
        _C.RESET_NODE: (NmtReset.APPLICATION, (9, 10, 11)),
        _C.RESET_COMMUNICATION: (NmtReset.COMMUNICATION, (12, 13, 14)),
    }
)

NMT_TRANSITIONS: Mapping[tuple[NmtState, NmtCommand], NmtTransition] = MappingProxyType(
    {
        **{
            (source, command): NmtTransition(command, source, target, numbers)
            for (source, command), (target, numbers) in _NMT_TABLE.items()
        },
        **{
            (source, command): NmtTransition(
                command, source, NmtState.INITIALISING, numbers, reset
            )
            for source in (_N.PRE_OPERATIONAL, _N.OPERATIONAL, _N.STOPPED)
            for command, (reset, numbers) in _RESETS.items()
        },
    }
)
"""Every state-changing NMT command by ``(state, command)``."""


def nmt_transition(state: NmtState, command: int) -> NmtTransition | None:
    """What an NMT command does in a state.

    Parameters
    ----------
    state
        The current NMT state.
    command
        The command specifier (byte 0 of the NMT frame).

    Returns
    -------
    NmtTransition or None
        The transition; for a valid command that does not change the state (start while
        OPERATIONAL) a transition with ``source is target``; None for a code that is not a
        CiA 301 NMT command (the node ignores it) and for any command while INITIALISING.
    """
    try:
        cmd = NmtCommand(command)
    except ValueError:
        return None
    if state is NmtState.INITIALISING:
        return None
    found = NMT_TRANSITIONS.get((state, cmd))
    if found is not None:
        return found
    return NmtTransition(cmd, state, state, ())


class NmtStateMachine:
    """The NMT slave state of one node (pure logic).

    Starts in INITIALISING (transition (1), power on); :meth:`boot` enters PRE_OPERATIONAL
    (transition (2)) when the node has sent its boot-up message.
    """

    def __init__(self) -> None:
        self.state = NmtState.INITIALISING

    def boot(self) -> None:
        """Initialisation finished: enter PRE_OPERATIONAL (transition (2))."""
        self.state = NmtState.PRE_OPERATIONAL

    def command(self, command: int) -> NmtTransition | None:
        """Apply an NMT command; see :func:`nmt_transition`.

        After a reset the state is INITIALISING: the caller performs the reset, sends the
        boot-up message and calls :meth:`boot`.
        """
        transition = nmt_transition(self.state, command)
        if transition is not None:
            self.state = transition.target
        return transition

    def allows(self, service: NmtService) -> bool:
        """True if ``service`` is available in the current state."""
        return service in NMT_SERVICES[self.state]


# -- SDO abort codes ---------------------------------------------------------------------------

SDO_ABORTS: Mapping[int, str] = MappingProxyType(
    {
        0x05030000: "toggle bit not alternated",
        0x05040000: "SDO protocol timed out",
        0x05040001: "client/server command specifier not valid or unknown",
        0x05040002: "invalid block size",
        0x05040003: "invalid sequence number",
        0x05040004: "CRC error",
        0x05040005: "out of memory",
        0x06010000: "unsupported access to an object",
        0x06010001: "attempt to read a write only object",
        0x06010002: "attempt to write a read only object",
        0x06020000: "object does not exist in the object dictionary",
        0x06040041: "object cannot be mapped to the PDO",
        0x06040042: "the number and length of the objects to be mapped would exceed the PDO "
        "length",
        0x06040043: "general parameter incompatibility reason",
        0x06040047: "general internal incompatibility in the device",
        0x06060000: "access failed due to a hardware error",
        0x06070010: "data type does not match, length of service parameter does not match",
        0x06070012: "data type does not match, length of service parameter too high",
        0x06070013: "data type does not match, length of service parameter too low",
        0x06090011: "sub-index does not exist",
        0x06090030: "value range of parameter exceeded (download only)",
        0x06090031: "value of parameter written too high (download only)",
        0x06090032: "value of parameter written too low (download only)",
        0x06090036: "maximum value is less than minimum value",
        0x060A0023: "resource not available: SDO connection",
        0x08000000: "general error",
        0x08000020: "data cannot be transferred or stored to the application",
        0x08000021: "data cannot be transferred or stored to the application because of "
        "local control",
        0x08000022: "data cannot be transferred or stored to the application because of the "
        "present device state",
        0x08000023: "object dictionary dynamic generation fails or no object dictionary is "
        "present",
        0x08000024: "no data available",
    }
)
"""The SDO abort codes of CiA 301 and their meaning, in the standard's words."""

ABORT_COMMAND = 0x05040001
"""Client/server command specifier not valid or unknown (an SDO request the server cannot
take: an unknown command specifier, not 8 bytes long, a segment outside a transfer)."""
ABORT_UNSUPPORTED = 0x06010000
"""Unsupported access to an object (a PDO mapping written while the PDO exists or is mapped)."""
ABORT_READ_ONLY = 0x06010002
"""Attempt to write a read only object (canopen's SDO server answers it for ro/const)."""
ABORT_NO_OBJECT = 0x06020000
"""Object does not exist in the object dictionary."""
ABORT_NOT_MAPPABLE = 0x06040041
"""Object cannot be mapped to the PDO."""
ABORT_PDO_LENGTH = 0x06040042
"""The number and length of the objects to be mapped would exceed the PDO length."""
ABORT_NO_SUBINDEX = 0x06090011
"""Sub-index does not exist."""
ABORT_RANGE = 0x06090030
"""Value range of parameter exceeded (a value the device does not take)."""
ABORT_TOO_HIGH = 0x06090031
"""Value of parameter written too high."""
ABORT_TOO_LOW = 0x06090032
"""Value of parameter written too low."""
ABORT_GENERAL = 0x08000000
"""General error (an immhil error while applying a write)."""
ABORT_DEVICE_STATE = 0x08000022
"""Data cannot be transferred or stored because of the present device state (0x1019 while
0x1006 is not 0)."""


def abort_text(code: int) -> str:
    """``0x06090030 (invalid value for parameter (download only))``: the code and its meaning
    (``not a CiA 301 abort code`` for a code :data:`SDO_ABORTS` does not list)."""
    return f"0x{code:08X} ({SDO_ABORTS.get(code, 'not a CiA 301 abort code')})"


def abort_frame(index: int, subindex: int, code: int) -> bytes:
    """The 8 bytes of an SDO abort transfer (command specifier 0x80) for the multiplexer
    ``index``/``subindex``."""
    return bytes((0x80, index & 0xFF, index >> 8 & 0xFF, subindex & 0xFF)) + code.to_bytes(
        4, "little"
    )


# -- COB-ID entries (0x1005, 0x1014, 0x1400+ / 0x1800+ sub 1) --------------------------------

COB_ID_CAN_ID = 0x000007FF
"""Bits 0-10 of a COB-ID entry: the 11-bit CAN-ID."""
COB_ID_RESERVED = 0x1FFFF800
"""Bits 11-28: 0 for an 11-bit CAN-ID."""
COB_ID_EXTENDED = 0x20000000
"""Bit 29 (frame): a 29-bit CAN-ID."""
COB_ID_NO_RTR = 0x40000000
"""Bit 30 of a PDO's COB-ID: no remote request (of 0x1005: the node generates the SYNC)."""
COB_ID_INVALID = 0x80000000
"""Bit 31 of a PDO's or EMCY's COB-ID: not valid (the PDO does not exist)."""


def restricted_cob_id(cob_id: int) -> bool:
    """True for the CAN-IDs CiA 301 reserves (NMT, SDO, heartbeat, ...): no SYNC or PDO."""
    return (
        cob_id <= 0x07F
        or 0x101 <= cob_id <= 0x180
        or 0x581 <= cob_id <= 0x5FF
        or 0x601 <= cob_id <= 0x67F
        or 0x6E0 <= cob_id <= 0x6FF
        or cob_id >= 0x701
    )


# -- predefined connection set (COB-IDs) ------------------------------------------------------

COB_NMT = 0x000
"""NMT service (master to all nodes)."""
COB_SYNC = 0x080
"""SYNC (the default of 0x1005)."""


def cob_emcy(node: int) -> int:
    """EMCY of ``node`` (the default of 0x1014)."""
    return 0x080 + node


def cob_tpdo(n: int, node: int) -> int:
    """TPDO ``n`` (1..4) of ``node``: 0x180, 0x280, 0x380, 0x480 + node."""
    return 0x080 + 0x100 * n + node


def cob_rpdo(n: int, node: int) -> int:
    """RPDO ``n`` (1..4) of ``node``: 0x200, 0x300, 0x400, 0x500 + node."""
    return 0x100 + 0x100 * n + node


def cob_sdo_tx(node: int) -> int:
    """SDO response of ``node`` (server to client)."""
    return 0x580 + node


def cob_sdo_rx(node: int) -> int:
    """SDO request to ``node`` (client to server)."""
    return 0x600 + node


def cob_heartbeat(node: int) -> int:
    """Heartbeat / boot-up of ``node`` (NMT error control)."""
    return 0x700 + node
