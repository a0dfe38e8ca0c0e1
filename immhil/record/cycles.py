"""``cycles.csv``: the one writer and the one reader of the run record (docs/design.md
section 4).

The file has a header of CSV names (:data:`~immhil.record.schema.CSV_UNITS`: the unit is in the
name) and one line per cycle, values in edge units with 6 significant digits. The writer
appends rows as they come (the gateway's log thread writes a run while it runs); the reader
reads what a crash or a stop before the first cycle leaves: an empty file, a header alone, a
last line cut anywhere.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from immhil.record.schema import CSV_UNITS, HEADER_COLUMNS, csv_columns

log = logging.getLogger(__name__)

_EOL = "\r\n"  # the line end of Python's csv module, which wrote the earlier files


VALUE_BYTES = 8
"""Bytes per value of a row, its comma included, for the size estimate (:func:`row_bytes`):
5.6 measured (118 bytes per 21-value row of a form-injection run over the bus); ``%.6g`` writes
at most 13 (``-1.23457e+06``), which values in edge units do not reach."""


def row_bytes(columns: Sequence[str]) -> int:
    """Bytes of one row of ``cycles.csv`` with the record's ``columns``, for the free-space
    check before a run (:data:`VALUE_BYTES` per value, the line end)."""
    return len(csv_columns(columns)) * VALUE_BYTES + len(_EOL)


class CyclesWriter:
    """Appends cycle rows to ``cycles.csv`` (opened and the header written at construction).

    Parameters
    ----------
    path
        The file (created with its directory; an existing one is replaced).
    columns
        The record's columns to write; those ``cycles.csv`` does not hold are left out.
    """

    def __init__(self, path: Path, columns: Sequence[str]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.columns = csv_columns(columns)
        self._scale = np.array([CSV_UNITS[c][1] for c in self.columns])[:, None]
        self._fmt = ",".join(["%.6g"] * len(self.columns)) + _EOL
        self._file = self.path.open("w", newline="")
        self._file.write(",".join(CSV_UNITS[c][0] for c in self.columns) + _EOL)
        self.rows = 0
        """Rows written."""

    def write(self, cols: Mapping[str, np.ndarray], a: int, b: int) -> None:
        """Write rows ``a..b-1`` of the SI arrays ``cols`` (column -> array)."""
        if b <= a:
            return
        block = np.stack([cols[c][a:b] for c in self.columns]) / self._scale
        fmt = self._fmt
        self._file.write("".join(fmt % tuple(r) for r in block.T.tolist()))
        self.rows += b - a

    def flush(self) -> None:
        """Flush the file."""
        self._file.flush()

    def close(self) -> None:
        """Close the file (idempotent)."""
        self._file.close()


def write_cycles(path: Path, cols: Mapping[str, np.ndarray]) -> Path:
    """Write a whole record (column -> SI array, all of one length) to ``path``."""
    n = len(next(iter(cols.values()))) if cols else 0
    w = CyclesWriter(path, list(cols))
    try:
        w.write(cols, 0, n)
    finally:
        w.close()
    return w.path


def read_cycles(path: Path) -> dict[str, np.ndarray]:
    """``cycles.csv`` (edge units) back into SI columns (column -> array).

    What a crash leaves is read without an error: an empty file gives no columns, a header
    alone gives columns of length 0, and a last line that is cut (it has no line end, or fewer
    or unreadable cells) is dropped, reported once in the log. Columns the schema does not
    know keep their CSV name and values.
    """
    path = Path(path)
    text = path.read_text(errors="replace")
    lines = text.splitlines()
    if not lines:
        return {}
    if not text.endswith(("\n", "\r")):
        if len(lines) == 1:  # even the header is cut
            log.warning("%s: the header line is cut: no cycles", path)
            return {}
        log.warning("%s: the last line is cut (no line end): dropped", path)
        lines = lines[:-1]
    head = lines[0].split(",")
    rows = []
    for i, line in enumerate(lines[1:], start=2):
        cells = line.split(",")
        try:
            if len(cells) != len(head):
                raise ValueError(f"{len(cells)} cells, not {len(head)}")
            rows.append([float(c) for c in cells])
        except ValueError as err:
            log.warning("%s: line %d unreadable (%s): reading stops there", path, i, err)
            break
    data = np.array(rows, dtype=float).reshape(-1, len(head))
    cols = {}
    for i, name in enumerate(head):
        key, scale = HEADER_COLUMNS.get(name, (name, 1.0))
        cols[key] = data[:, i] * scale
    return cols


__all__ = ["VALUE_BYTES", "CyclesWriter", "read_cycles", "row_bytes", "write_cycles"]
