"""A CSV file that the emulated drive writes beside its work: the record of the true plant
(:mod:`immhil.emulator.recorder`) and the fault log (:mod:`immhil.emulator.faults`).

A drive does not stop because its logger's disk is full: a write, flush or close that fails
(``OSError``: ENOSPC, EROFS, EIO) stops that file, says so in one error line naming the file
and the error, and the emulation runs on (:attr:`CsvLog.failed` keeps the error). The rows
written before stay readable (the file is flushed every ``flush_rows`` rows); a row cut by
the failing write is the last line, which the readers drop.
"""

from __future__ import annotations

import contextlib
import csv
import logging
from collections.abc import Sequence
from pathlib import Path

from immhil.errors import ConfigError

__all__ = ["CsvLog"]

log = logging.getLogger(__name__)


class CsvLog:
    """One CSV file with ``header``, flushed every ``flush_rows`` rows.

    Parameters
    ----------
    path
        The file (its directory is created).
    header
        The first row.
    what
        What the file is, for the messages (``"record"``, ``"fault log"``).
    flush_rows
        Rows between flushes (1: every row reaches the file at once).

    Raises
    ------
    ConfigError
        If the file cannot be created (before the drive runs: a usage error).
    """

    def __init__(
        self, path: str | Path, header: Sequence[str], *, what: str, flush_rows: int = 1
    ) -> None:
        self.path = Path(path)
        self.what = what
        self.flush_rows = flush_rows
        self.rows = 0
        self.failed: OSError | None = None
        """The error that stopped the file, None while it is written."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = self.path.open("w", newline="", encoding="utf-8")
            self._writer = csv.writer(self._file)
            self._writer.writerow(header)
            self._file.flush()
        except OSError as err:
            raise ConfigError(f"cannot write the {what} file: {err}", file=str(path)) from err

    def row(self, values: Sequence[object]) -> None:
        """Write one row (nothing once the file has failed)."""
        if self.failed is not None:
            return
        try:
            self._writer.writerow(values)
            self.rows += 1
            if self.rows % self.flush_rows == 0:
                self._file.flush()
        except OSError as err:
            self._fail(err)

    def flush(self) -> None:
        """Write the buffered rows to the file."""
        if self.failed is None:
            try:
                self._file.flush()
            except OSError as err:
                self._fail(err)

    def close(self) -> None:
        """Flush and close (idempotent; a failure to flush is said, never raised)."""
        if self._file.closed:
            return
        self.flush()
        try:
            self._file.close()
        except OSError as err:  # the buffer that the failed flush kept
            if self.failed is None:
                self._fail(err)

    def _fail(self, err: OSError) -> None:
        self.failed = err
        log.error(
            "the %s %s could not be written (%s): it ends after %d rows; the drive runs on",
            self.what, self.path, err.strerror or err, self.rows,
        )  # fmt: skip
        with contextlib.suppress(OSError):  # the unwritten buffer is lost with the file's end
            self._file.close()
