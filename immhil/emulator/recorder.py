"""What the emulated drive did: the record CSV of the true plant states.

With a record path the true plant states are written to a CSV file (:data:`RECORD_COLUMNS`),
one row per

* SYNC (``event`` ``sync``),
* fault reaction step on the drive's own clock, without SYNC (``step``, SYNC counter 0),
* and one last row when the fake inverter exits (``exit``, SYNC counter 0,
  :meth:`Recorder.record_exit`): written by :meth:`FakeInverter.close
  <immhil.emulator.inverter.FakeInverter.close>` after the last frame was handled (the last
  SDO and NMT command of the gateway's shut-down included), with the drive's statusword 0x6041
  at exit, the plant now, and ``tau_el_Nm`` the torque the drive applies then: 0 with the
  power stage off. A record without it was cut (the process was killed).

``k`` is :attr:`DriveEmulation.k <immhil.emulator.sync.DriveEmulation.k>` (the SYNC number in
the cycle, 1-based, the numbering of ``DriveEmulation.latched_cycles``; ``immhil sim``'s row
``k`` is this ``k - 1``; the SYNCs so far in the rows without SYNC), ``t_s`` the plant time
since the cycle start; ``latched`` is 1 at the SYNC at which a new setpoint was latched, with
its value and its setpoint counter 0x2011. The file is flushed every 100 rows and closed by
:meth:`Recorder.close`; a write that fails (a full disk) ends it with one error line and
the drive runs on.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from immhil.emulator.csvlog import CsvLog
from immhil.emulator.cycles import InjectionCycles
from immhil.units import BAR, CM3, MM, RPM

__all__ = ["EVENT_EXIT", "EVENT_STEP", "EVENT_SYNC", "RECORD_COLUMNS", "Recorder"]

RECORD_COLUMNS: tuple[str, ...] = (
    "cycle", "k", "t_s", "sync_counter", "statusword",
    "x_s_mm", "v_s_mm_s", "p_ac_bar", "p_h_bar", "n_p_rpm", "q_no_cm3_s", "tau_el_Nm",
    "n_active_rpm", "latched", "n_latched_rpm", "setpoint_counter", "event",
)  # fmt: skip
"""Columns of the record CSV (true plant states; ``n_active_rpm`` is the setpoint the drive
followed during the step that ended at this row; ``event`` is ``sync``, ``step`` or ``exit``,
see the module docstring)."""

EVENT_SYNC = "sync"
"""``event`` of a row written at a SYNC."""
EVENT_STEP = "step"
"""``event`` of a fault reaction step on the drive's own clock (SYNC counter 0)."""
EVENT_EXIT = "exit"
"""``event`` of the last row, written when the fake inverter exits (SYNC counter 0)."""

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
        If the file cannot be created. A write that fails later (a full disk) ends the
        record with one error line; the drive runs on (:class:`~immhil.emulator.csvlog.CsvLog`).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._csv = CsvLog(self.path, RECORD_COLUMNS, what="record", flush_rows=_FLUSH_ROWS)

    @property
    def failed(self) -> OSError | None:
        """The write error that ended the record (a full disk), None while it is written."""
        return self._csv.failed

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
        if counter:
            s = drive.last_sample
            assert s is not None, "a SYNC row is recorded after that SYNC's answer"
        else:
            s = unit.sample()
        sp = cycles.take_setpoint() if latched else None
        self._row(
            (
                cycles.index, drive.k, cycles.t, counter, statusword,
                s.x_s / MM, unit.v_s / MM, unit.p_ac / BAR, s.p_h / BAR, s.n_p / RPM,
                unit.q_no / CM3, s.tau_el, n_active / RPM, int(latched),
                "" if sp is None else sp[0] / RPM, "" if sp is None else sp[1],
                EVENT_SYNC if counter else EVENT_STEP,
            )
        )  # fmt: skip

    def record_exit(self, cycles: InjectionCycles, statusword: int) -> None:
        """The last row (``event`` ``exit``): the drive as the fake inverter leaves it.

        Parameters
        ----------
        cycles
            The emulation.
        statusword
            The drive's statusword 0x6041 at exit.

        The torque is the one the drive applies now: the last one its speed loop computed
        while the power stage is on (a quick stop's ramp included), 0 with it off (the plant
        keeps the torque of its last step, which the drive no longer applies). ``n_active_rpm``
        is the setpoint it follows now (0 with the power stage off).
        """
        drive = cycles.drive
        unit = drive.unit
        s = unit.sample()
        tau = s.tau_el if unit.enabled else 0.0
        self._row(
            (
                cycles.index, drive.k, cycles.t, 0, statusword,
                s.x_s / MM, unit.v_s / MM, unit.p_ac / BAR, s.p_h / BAR, s.n_p / RPM,
                unit.q_no / CM3, tau, unit.active_setpoint / RPM, 0, "", "", EVENT_EXIT,
            )
        )  # fmt: skip

    def _row(self, values: Sequence[object]) -> None:
        self._csv.row(values)

    def flush(self) -> None:
        """Write the buffered rows to the file."""
        self._csv.flush()

    def close(self) -> None:
        """Flush and close the file (idempotent)."""
        self._csv.close()
