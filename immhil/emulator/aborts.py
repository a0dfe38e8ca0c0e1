"""The SDO abort codes (CiA 301) the emulated nodes answer invalid writes with."""

from __future__ import annotations

import logging

from canopen.sdo import SdoAbortedError

from immhil.bus.eds import ABORT_NO_OBJECT, ABORT_NOT_MAPPABLE, ABORT_PDO_LENGTH

__all__ = [
    "ABORT_DEVICE_STATE",
    "ABORT_GENERAL",
    "ABORT_NOT_MAPPABLE",
    "ABORT_NO_OBJECT",
    "ABORT_PDO_LENGTH",
    "ABORT_RANGE",
    "ABORT_READ_ONLY",
    "ABORT_TOO_HIGH",
    "ABORT_TOO_LOW",
    "ABORT_UNSUPPORTED",
    "abort",
]

logger = logging.getLogger(__name__)

ABORT_UNSUPPORTED = 0x06010000
"""Unsupported access to an object (a PDO mapping written while the PDO exists or is mapped)."""
ABORT_READ_ONLY = 0x06010002
"""Attempt to write a read only object (canopen's SDO server answers it for ro/const)."""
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


def abort(code: int, what: str) -> SdoAbortedError:
    """The exception that makes canopen's SDO server abort with ``code`` (logged)."""
    logger.info("SDO abort 0x%08X: %s", code, what)
    return SdoAbortedError(code)
