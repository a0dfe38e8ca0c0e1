"""What the emulated drive did: the record CSV of the true plant states.

With a record path the true plant states are written to a CSV file per SYNC (and per fault
reaction step on the drive's own clock): :data:`RECORD_COLUMNS`. ``k`` is
:attr:`DriveEmulation.k <immhil.emulator.sync.DriveEmulation.k>` (the SYNC number in the
cycle, 1-based, the numbering of ``DriveEmulation.latched_cycles``; ``immhil sim``'s row ``k``
is this ``k - 1``), ``t_s`` the plant time since the cycle start; ``latched`` is 1 at the SYNC
at which a new setpoint was latched, with its value and its setpoint counter 0x2011. Rows of
fault reaction steps without SYNC have SYNC counter 0. The file is flushed every 100 rows and
closed by :meth:`Recorder.close`.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path

from immhil.emulator.cycles import InjectionCycles
from immhil.errors import ConfigError
from immhil.units import BAR, CM3, MM, RPM

__all__ = ["RECORD_COLUMNS", "Recorder"]

RECORD_COLUMNS: tuple[str, ...] = (
    "cycle", "k", "t_s", "sync_counter", "statusword",
    "x_s_mm", "v_s_mm_s", "p_ac_bar", "p_h_bar", "n_p_rpm", "q_no_cm3_s", "tau_el_Nm",
    "n_active_rpm", "latched", "n_latched_rpm", "setpoint_counter",
)  # fmt: skip
"""Columns of the record CSV (true plant states; ``n_active_rpm`` is the setpoint the drive
followed during the step that ended at this row)."""

_FLUSH_ROWS = 100


class Recorder:
    """The record CSV (see :data:`RECORD_COLUMNS`), flushed every 100 rows.

    Parameters
    ----------
    path
        The CSV file (its directory is created).

    Raises
    ------
    ConfigError
        If the file cannot be opened.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = self.path.open("w", newline="", encoding="utf-8")
        except OSError as err:
            raise ConfigError(f"cannot open the record file: {err}", file=str(path)) from err
        self._writer = csv.writer(self._file)
        self._writer.writerow(RECORD_COLUMNS)
        self._rows = 0

    def record(
        self,
        cycles: InjectionCycles,
        statusword: int,
        counter: int,
        n_active: float,
        latched: bool,
    ) -> None:
        """One row: the plant after a SYNC (``counter``) or a fault reaction step (0).

        Parameters
        ----------
        cycles
            The emulation; a latched row takes its pending setpoint
            (:meth:`InjectionCycles.take_setpoint`).
        statusword
            The drive's statusword 0x6041.
        counter
            The SYNC counter, 0 for a step on the drive's own clock.
        n_active
            The setpoint the drive followed during the step [rev/s].
        latched
            True if this SYNC latched a new setpoint.
        """
        drive = cycles.drive
        unit = drive.unit
        s = drive.last_sample if counter else unit.sample()
        sp = cycles.take_setpoint() if latched else None
        self._row(
            (
                cycles.index, drive.k, cycles.t, counter, statusword,
                s.x_s / MM, unit.v_s / MM, unit.p_ac / BAR, s.p_h / BAR, s.n_p / RPM,
                unit.q_no / CM3, s.tau_el, n_active / RPM, int(latched),
                "" if sp is None else sp[0] / RPM, "" if sp is None else sp[1],
            )
        )  # fmt: skip

    def _row(self, values: Sequence[object]) -> None:
        self._writer.writerow(values)
        self._rows += 1
        if self._rows % _FLUSH_ROWS == 0:
            self._file.flush()

    def flush(self) -> None:
        """Write the buffered rows to the file."""
        self._file.flush()

    def close(self) -> None:
        """Flush and close the file (idempotent)."""
        if not self._file.closed:
            self._file.flush()
            self._file.close()
