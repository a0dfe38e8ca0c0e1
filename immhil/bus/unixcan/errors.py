"""The exceptions of the ``immhil_unix`` interface (python-can's and immhil's at once)."""

from __future__ import annotations

import can

from immhil.errors import BusError

__all__ = ["UnixCanError", "UnixCanInitializationError", "UnixCanOperationError"]


class UnixCanError(BusError, can.CanError):
    """An ``immhil_unix`` bus could not be opened or used."""


class UnixCanInitializationError(UnixCanError, can.CanInitializationError):
    """An ``immhil_unix`` bus could not be opened (unusable channel directory)."""


class UnixCanOperationError(UnixCanError, can.CanOperationError):
    """An operation on an open ``immhil_unix`` bus failed."""
