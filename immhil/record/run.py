"""One run record: the per-cycle signals of a run in preallocated arrays.

A harness writes one row per cycle with :meth:`RunRecord.row` (one array write: no list
appends, no dict per cycle). The columns that are functions of the recorded measurement and
the scenario (:data:`~immhil.record.schema.REFERENCE_COLUMNS`) are not computed in the cycle:
:class:`ReferenceColumns` fills them in for the rows written so far when somebody reads the
record (the log writer thread, or the harness after the cycle).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from immhil.control.references import Phase, References
from immhil.record.schema import CSV_UNITS, PHASE_CODE, REFERENCE_COLUMNS

if TYPE_CHECKING:
    from immhil.config import ScenarioParams
    from immhil.control.controller import Controller, PhaseClock

_FILL = PHASE_CODE[Phase.FILL]
_NAN = float("nan")


def controller_values(controller: Controller, logic: PhaseClock | None, k: int) -> tuple:
    """The values of :data:`~immhil.record.schema.CONTROLLER_COLUMNS` after the step of cycle
    ``k``: from the controller's ``last`` step (NaN where a controller has no such value) and
    ``logic.t_pack(k)`` (0 without phase logic). The simulation and the gateway loop both
    record them with this, so the two records cannot drift apart."""
    last = getattr(controller, "last", None)
    return (
        getattr(last, "p_h_hat", _NAN),
        getattr(last, "q_no_hat", _NAN),
        getattr(last, "c_no_hat", _NAN),
        getattr(last, "iterations", _NAN),
        getattr(last, "solve_us", _NAN),
        logic.t_pack(k) if logic is not None else 0.0,
    )


@dataclass(frozen=True)
class ReferenceColumns:
    """Fills :data:`~immhil.record.schema.REFERENCE_COLUMNS` from ``x_s``, ``phase`` and
    ``t_pack`` of a record: ``k``, ``t = k T_s``, ``x_s^d(t)`` of (20), ``v_s^d(x_s)`` at the
    measured position, ``p_h^d(t_pack)`` (NaN while filling) and ``p_h^max``.

    Parameters
    ----------
    refs
        The scenario's references.
    p_limit
        ``p_h^max`` of the scenario [Pa].
    """

    refs: References
    p_limit: float

    columns = REFERENCE_COLUMNS

    @classmethod
    def of(cls, scenario: ScenarioParams, T_s: float) -> ReferenceColumns:
        """The reference columns of ``scenario`` at cycle time ``T_s`` [s]."""
        return cls(References(scenario, T_s), scenario.p_limit)

    def fill(self, cols: dict[str, np.ndarray], a: int, b: int) -> None:
        """Fill rows ``a..b-1`` of the full-length arrays ``cols``."""
        refs = self.refs
        T_s = refs.T_s
        x_s, phase, t_pack = cols["x_s"], cols["phase"], cols["t_pack"]
        x_d, v_d, p_d = cols["x_d"], cols["v_d"], cols["p_d"]
        k = np.arange(a, b)
        cols["k"][a:b] = k
        cols["t"][a:b] = k * T_s
        for i in range(a, b):
            x_d[i] = refs.x_d(i * T_s)
            v_d[i] = refs.v_d(float(x_s[i]))
            p_d[i] = refs.p_d(float(t_pack[i])) if phase[i] != _FILL else math.nan
        cols["p_limit"][a:b] = self.p_limit


class RunRecord:
    """Per-cycle signals of one run (SI), preallocated for ``max_cycles`` rows.

    Parameters
    ----------
    cycle_columns
        The columns :meth:`row` writes, in the order of its values.
    max_cycles
        Rows allocated (the cycle bound of the run).
    references
        Fills the reference columns (they are added to the record); None: none.

    Notes
    -----
    The loop thread writes rows; another thread (the log writer) may read the rows below
    :attr:`n` at the same time: a row is complete before :attr:`n` counts it, and
    :meth:`derive` holds a lock, so the reference columns of a row are filled once.
    """

    def __init__(
        self,
        cycle_columns: Sequence[str],
        max_cycles: int,
        references: ReferenceColumns | None = None,
    ) -> None:
        derived = references.columns if references is not None else ()
        self.names: tuple[str, ...] = tuple(cycle_columns) + tuple(derived)
        self.max_cycles = int(max_cycles)
        self._data = np.full((len(self.names), self.max_cycles), np.nan)
        self._cycle = self._data[: len(cycle_columns)]
        self._full = {c: self._data[i] for i, c in enumerate(self.names)}
        self._refs = references
        self._derived = 0
        self._lock = threading.Lock()
        self.n = 0
        """Rows written (the cycles recorded)."""

    def row(self, k: int, values: Sequence[float]) -> None:
        """Write row ``k`` (the values of the cycle columns, in their order)."""
        self._cycle[:, k] = values
        self.n = k + 1

    def derive(self, upto: int | None = None) -> int:
        """Fill the reference columns of the rows written so far (up to ``upto``); returns
        how many rows are complete now."""
        n = self.n if upto is None else min(upto, self.n)
        if self._refs is not None:
            with self._lock:
                if n > self._derived:
                    self._refs.fill(self._full, self._derived, n)
                    self._derived = n
        return n

    def arrays(self) -> dict[str, np.ndarray]:
        """The full-length (``max_cycles``) arrays by column, rows not yet derived included."""
        return self._full

    def columns(self) -> dict[str, np.ndarray]:
        """Column -> the ``n`` recorded values (views), references derived, in file order
        (columns that ``cycles.csv`` has not come last)."""
        n = self.derive()
        order = [c for c in CSV_UNITS if c in self._full]
        order += [c for c in self.names if c not in CSV_UNITS]
        return {c: self._full[c][:n] for c in order}

    def __getitem__(self, name: str) -> np.ndarray:
        """One column's recorded values (a view)."""
        n = self.derive()
        return self._full[name][:n]

    def __len__(self) -> int:
        return self.n


__all__ = ["ReferenceColumns", "RunRecord", "controller_values"]
