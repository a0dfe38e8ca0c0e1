"""The SDO abort of an emulated node: the exception canopen's SDO server answers a request with.

The codes and their meaning are :mod:`immhil.bus.cia301` (``ABORT_*``, ``SDO_ABORTS``).
"""

from __future__ import annotations

import logging

from canopen.sdo import SdoAbortedError

from immhil.bus.cia301 import abort_text

__all__ = ["abort"]

logger = logging.getLogger(__name__)


def abort(code: int, what: str) -> SdoAbortedError:
    """The exception that makes canopen's SDO server abort with ``code`` (logged with the
    code's meaning and ``what``)."""
    logger.info("SDO abort %s: %s", abort_text(code), what)
    return SdoAbortedError(code)
