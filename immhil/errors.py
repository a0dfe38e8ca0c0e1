"""The one exception hierarchy of immhil, and the exit status of each error.

Every error that immhil raises on purpose derives from :class:`ImmHilError`, so a caller (the
CLI above all) can tell a user mistake or a machine fault from a programming error. The exit
statuses of a command (:data:`EXIT_OK` ... :data:`EXIT_TERMINATED`, the table
:data:`EXIT_STATUS_HELP`) live here, below every subpackage, so that ``immhil`` and the fake
inverter's own entry (``python -m immhil.emulator.fake_inverter``) end with the same status
(:func:`exit_status`).
"""

from __future__ import annotations

import reprlib

EXIT_OK = 0
EXIT_FAILED = 1  # the command ran, but its verdict is negative (cycle incomplete, check failed)
EXIT_USAGE = 2  # user mistake: bad arguments, bad config, missing file
EXIT_SAFE_STOP = 3  # the gateway stopped the machine (a fault: metrics "safety.stop_reason")
EXIT_UNREACHABLE = 4  # the bus cannot be opened, or a node does not answer at all
EXIT_OUTPUT = 5  # the run's files cannot be written: no space, read-only, an I/O error
EXIT_INTERRUPTED = 130  # SIGINT (Ctrl-C), as a shell reports it: 128 + 2
EXIT_TERMINATED = 143  # SIGTERM: 128 + 15

EXIT_STATUS_HELP = (
    "Exit status: 0 done, 1 cycle or check not completed, 2 usage or config error, 3 safe "
    "stop, 4 bus or node not reachable, 5 output not writable (disk full, read-only), 130 "
    "interrupted (SIGINT), 143 terminated (SIGTERM)."
)
"""The one table of exit statuses, for every command's ``--help`` and the README."""


class ImmHilError(Exception):
    """Base class of all errors immhil raises on purpose."""


class ConfigError(ImmHilError, ValueError):
    """A configuration file or value is invalid.

    Parameters
    ----------
    message
        What is wrong, in words a user understands.
    file
        The file the value came from, if any.
    key
        The dotted key path of the offending value (``"pump.V_th_cm3"``), if any.
    value
        The offending value, if any. The message shows at most a short excerpt of it
        (:func:`excerpt`): a value from a file may be a list of millions of items, or an alias
        bomb whose full ``repr`` would be gigabytes.
    """

    def __init__(
        self,
        message: str,
        *,
        file: str | None = None,
        key: str | None = None,
        value: object = None,
    ) -> None:
        self.message = message
        self.file = file
        self.key = key
        self.value = value
        parts = []
        if file is not None:
            parts.append(str(file))
        if key is not None:
            parts.append(f"key '{_clip(str(key))}'")
        if value is not None:
            parts.append(f"value {excerpt(value)}")
        where = ": ".join([", ".join(parts)]) if parts else ""
        super().__init__(_one_line(f"{where}: {message}" if where else message))


EXCERPT_CHARS = 80
"""The most characters of a value (or a key) that an error message shows."""

_REPR = reprlib.Repr()
_REPR.maxlevel = 2
_REPR.maxstring = _REPR.maxother = _REPR.maxlong = EXCERPT_CHARS
for _attr in ("maxlist", "maxtuple", "maxdict", "maxset", "maxfrozenset", "maxdeque"):
    setattr(_REPR, _attr, 8)


def _clip(text: str, limit: int = EXCERPT_CHARS) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


def excerpt(value: object, limit: int = EXCERPT_CHARS) -> str:
    """A short ``repr`` of ``value``: at most ``limit`` characters, built without the whole
    ``repr`` (:mod:`reprlib` stops after a few items and levels), so a huge or deeply shared
    value (a YAML alias bomb) costs no more than a small one."""
    return _clip(_REPR.repr(value), limit)


def _one_line(text: str) -> str:
    """``text`` with line breaks and other unprintable characters escaped (``\\n``).

    A key or a name from a file may hold any character; the error stays one line.
    """
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


class FrameError(ImmHilError, ValueError):
    """A CAN frame could not be decoded (wrong id, wrong length, value out of range)."""


class DeadlineMiss(ImmHilError):
    """A real-time deadline of the 1 ms cycle was missed."""


class DriveFault(ImmHilError):
    """The drive (or another node) reported a fault, or stopped answering."""


class NodeUnreachable(DriveFault):
    """A node did not answer at all (no boot-up, no heartbeat): nothing to talk to."""


class BusError(ImmHilError):
    """A bus could not be opened or used."""


class BusBusy(BusError):
    """Another master is on the bus (SYNC, NMT, SDO requests, the drive's RPDO): the gateway
    does not take it (exit status 4, as a bus that cannot be used)."""


class OutputError(ImmHilError):
    """A run's files cannot be written: not enough free space for the run, a directory that
    is read-only, a write that failed during the run (ENOSPC, EROFS, EIO). Exit status 5.

    Parameters
    ----------
    message
        One line naming the path and what failed.
    path
        The file or directory.
    errno
        The ``OSError``'s errno, if any.
    """

    def __init__(self, message: str, *, path: str | None = None, errno: int | None = None) -> None:
        self.path = path
        self.errno = errno
        super().__init__(_one_line(message))


class SafeStop(ImmHilError):
    """The gateway took the machine to a safe stop; the message says why."""


class Interrupted(ImmHilError):
    """A stop request (SIGINT, SIGTERM) found at a stage boundary of a command: the work
    stopped there, the drive was shut down. The exit status is ``128 + signum`` (130 for
    SIGINT, 143 for SIGTERM; 130 when no signal is known), as a shell reports it."""

    def __init__(self, signum: int | None, where: str) -> None:
        import signal

        self.signum = signum
        self.where = where
        name = signal.Signals(signum).name if signum is not None else "a stop request"
        super().__init__(f"interrupted by {name} during {where}")

    @property
    def exit_status(self) -> int:
        """``128 + signum`` (130 without a known signal)."""
        return 128 + (self.signum if self.signum is not None else 2)


def exit_status(err: ImmHilError | KeyboardInterrupt) -> int:
    """The exit status of an error that ended a command (the table of :data:`EXIT_STATUS_HELP`):
    a safe stop 3; a bus that cannot be opened or a node that does not answer (or faults
    before the run) 4; a run's files that cannot be written (:class:`OutputError`) 5; a
    ``KeyboardInterrupt`` 130; a stop request at a stage boundary
    (:class:`Interrupted`) 128 + its signal; everything else (arguments,
    configuration, files) 2."""
    if isinstance(err, KeyboardInterrupt):
        return EXIT_INTERRUPTED
    if isinstance(err, Interrupted):
        return err.exit_status
    if isinstance(err, SafeStop):
        return EXIT_SAFE_STOP
    if isinstance(err, (BusError, DriveFault)):
        return EXIT_UNREACHABLE
    if isinstance(err, OutputError):
        return EXIT_OUTPUT
    return EXIT_USAGE
