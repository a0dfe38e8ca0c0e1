"""The exceptions of the ``immhil_unix`` interface (python-can's and immhil's at once)."""

from __future__ import annotations

import can

from immhil.errors import BusError

__all__ = [
    "UnixCanError",
    "UnixCanInitializationError",
    "UnixCanOperationError",
    "UnixCanUnsafePathError",
]


class UnixCanError(BusError, can.CanError):
    """An ``immhil_unix`` bus could not be opened or used."""


class UnixCanInitializationError(UnixCanError, can.CanInitializationError):
    """An ``immhil_unix`` bus could not be opened (unusable channel directory)."""


class UnixCanUnsafePathError(UnixCanInitializationError):
    """A path of a channel that another user could change or that no bus of this user made: the
    channel's directory, the base directory of named channels, a directory or link on the way
    to them (the bus refuses to open), or a peer's file, such as a ring that links elsewhere
    (never opened, written or unlinked). The message is one line: the path, its owner and
    mode, and the fix."""


class UnixCanOperationError(UnixCanError, can.CanOperationError):
    """An operation on an open ``immhil_unix`` bus failed."""
