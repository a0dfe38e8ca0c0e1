"""The EMCY codes, error register bits and EMCY payload of the emulated drive node.

==========  ==========================================================================
EMCY code   meaning (error register 0x1001 = 0x11: generic + communication)
==========  ==========================================================================
0x8700      SYNC lost (CiA 402 error code "sync controller": the drive lost the SYNC it
            synchronises to). CiA 301 has no dedicated "SYNC timeout" code; CANopenNode
            uses the generic 0x8100 for it. 0x8700 tells the gateway more.
0x8100      communication, generic: NMT left OPERATIONAL while the power stage was on
            (both a fault with abort connection option code 0x6007 = 1, else an event
            sent once, with the statusword warning bit, until the SYNC returns or the node
            is OPERATIONAL again)
0x8210      PDO not processed due to length error (an RPDO of another length than its
            mapping); event only, no fault, sent once until a good RPDO arrives
0x8240      unexpected SYNC data length (not the one counter byte 1..0x1019, or data
            although 0x1019 = 0); event only, sent once until a good SYNC arrives
0x0000      error reset (after a fault reset; and when the good frame after the last
            event arrives, with no fault active)
==========  ==========================================================================

Manufacturer-specific EMCY bytes 3..7: cause (0x01 SYNC timeout, 0x02 NMT left OPERATIONAL,
0x03 RPDO length, 0x04 SYNC length, 0x05 a fault of the ``--faults`` plan), milliseconds
since the last SYNC (u16, saturated), the last SYNC counter, 0 (docs/design.md section 3).
"""

from __future__ import annotations

import enum
import math
import struct

__all__ = [
    "CAUSE_CODES",
    "EMCY_COMMUNICATION",
    "EMCY_PDO_LENGTH",
    "EMCY_SYNC_LENGTH",
    "EMCY_SYNC_LOST",
    "ERROR_REGISTER_COMMUNICATION",
    "ERROR_REGISTER_GENERIC",
    "EmcyCause",
    "emcy_data",
]

EMCY_SYNC_LOST = 0x8700
"""EMCY code of the SYNC-loss fault (CiA 402 "sync controller")."""
EMCY_COMMUNICATION = 0x8100
"""EMCY code "communication, generic" (NMT left OPERATIONAL while the power stage was on)."""
EMCY_PDO_LENGTH = 0x8210
"""EMCY code "PDO not processed due to length error" (CiA 301)."""
EMCY_SYNC_LENGTH = 0x8240
"""EMCY code "unexpected SYNC data length" (CiA 301)."""
ERROR_REGISTER_GENERIC = 0x01
"""0x1001 bit 0: generic error."""
ERROR_REGISTER_COMMUNICATION = 0x10
"""0x1001 bit 4: communication error."""


class EmcyCause(enum.IntEnum):
    """Manufacturer-specific cause byte (EMCY byte 3) of the fake inverter's EMCYs."""

    SYNC_TIMEOUT = 0x01
    LEFT_OPERATIONAL = 0x02
    RPDO_LENGTH = 0x03
    SYNC_LENGTH = 0x04
    INJECTED = 0x05  # a fault of the --faults plan


CAUSE_CODES = {
    EmcyCause.SYNC_TIMEOUT: EMCY_SYNC_LOST,
    EmcyCause.LEFT_OPERATIONAL: EMCY_COMMUNICATION,
    EmcyCause.RPDO_LENGTH: EMCY_PDO_LENGTH,
    EmcyCause.SYNC_LENGTH: EMCY_SYNC_LENGTH,
    EmcyCause.INJECTED: 0x2310,  # replaced by the plan's emcy_code
}
"""The EMCY error code of each cause."""


def emcy_data(cause: EmcyCause, now: float, last_sync: float, sync_counter: int) -> bytes:
    """EMCY bytes 3..7: cause, ms since the last SYNC (0xFFFF: none yet), SYNC counter, 0.

    Parameters
    ----------
    cause
        The cause byte.
    now, last_sync
        The time of the EMCY and of the last good SYNC [s] (``-inf``: no SYNC yet).
    sync_counter
        The counter of the last good SYNC.
    """
    if math.isfinite(last_sync):
        ms = min(0xFFFF, max(0, round((now - last_sync) * 1e3)))
    else:
        ms = 0xFFFF
    return struct.pack("<BHBB", int(cause), ms, sync_counter, 0)
