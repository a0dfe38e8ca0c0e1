"""The SDO abort codes (CiA 301) the emulated nodes answer invalid writes with."""

from __future__ import annotations

import logging

from canopen.sdo import SdoAbortedError

__all__ = ["ABORT_GENERAL", "ABORT_RANGE", "ABORT_TOO_HIGH", "ABORT_TOO_LOW", "abort"]

logger = logging.getLogger(__name__)

ABORT_RANGE = 0x06090030
"""Value range of parameter exceeded (a value the device does not take)."""
ABORT_TOO_HIGH = 0x06090031
"""Value of parameter written too high."""
ABORT_TOO_LOW = 0x06090032
"""Value of parameter written too low."""
ABORT_GENERAL = 0x08000000
"""General error (an immhil error while applying a write)."""


def abort(code: int, what: str) -> SdoAbortedError:
    """The exception that makes canopen's SDO server abort with ``code`` (logged)."""
    logger.info("SDO abort 0x%08X: %s", code, what)
    return SdoAbortedError(code)
