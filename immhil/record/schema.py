"""The run record's schema: its columns (SI inside), their ``cycles.csv`` headers and scales,
and the phase codes (docs/design.md section 4).

One table for every harness. The offline simulation records :data:`SIM_COLUMNS` (with the
plant's true states, ``*_true``); the gateway records :data:`GATEWAY_COLUMNS`, which are the
simulation's without the true states plus the loop's own accounting (deadline slack, receive
latency, whether the cycle's measurement was fresh). Both files share header and scale of
every column they have in common, so one reader reads either.

Columns by where their values come from:

* measured per cycle: what the controller was given, its outputs and the loop's timing;
* :data:`REFERENCE_COLUMNS`: functions of the recorded measurement and the scenario (cycle
  index, time, ``x_s^d(t)``, ``v_s^d(x_s)``, ``p_h^d(t_pack)``, ``p_h^max``), filled in after
  the cycle by :class:`immhil.record.run.ReferenceColumns`, off the loop's hot path;
* :data:`TIMING_COLUMNS`: in memory only (benchmarks), never written to ``cycles.csv``.
"""

from __future__ import annotations

from collections.abc import Iterable

from immhil.control.references import Phase
from immhil.units import BAR, CM3, MM, RPM

PHASE_CODE = {Phase.FILL: 0, Phase.PACK: 1, Phase.DONE: 2}
"""Phase -> the code in the ``phase`` column."""

# name, CSV header, scale (SI per CSV unit); the file order of every cycles.csv
_TABLE = (
    ("k", "k", 1.0),
    ("t", "t_s", 1.0),
    ("phase", "phase", 1.0),
    # as received by the gateway (the measurement given to the controller)
    ("x_s", "x_s_mm", MM),
    ("p_h", "p_h_bar", BAR),
    ("n_p", "n_p_rpm", RPM),
    ("tau_el", "tau_el_Nm", 1.0),
    # the plant's true states (offline simulation only)
    ("x_s_true", "x_s_true_mm", MM),
    ("v_s_true", "v_s_true_mm_s", MM),
    ("p_ac_true", "p_ac_true_bar", BAR),
    ("p_h_true", "p_h_true_bar", BAR),
    ("n_p_true", "n_p_true_rpm", RPM),
    ("q_no_true", "q_no_true_cm3_s", CM3),
    # references
    ("x_d", "x_d_mm", MM),
    ("v_d", "v_d_mm_s", MM),
    ("p_d", "p_d_bar", BAR),
    ("p_limit", "p_limit_bar", BAR),
    # the controller's estimates, output and solver statistics
    ("p_h_hat", "p_h_hat_bar", BAR),
    ("q_no_hat", "q_no_hat_cm3_s", CM3),
    ("c_no_hat", "c_no_hat_SI", 1.0),
    ("n_p_d", "n_p_d_rpm", RPM),
    ("iterations", "iterations", 1.0),
    ("solve_us", "solve_us", 1.0),
    ("t_pack", "t_pack_s", 1.0),
    # the gateway loop's accounting (gateway runs only)
    ("slack_us", "slack_us", 1.0),
    ("rx_latency_us", "rx_latency_us", 1.0),
    ("fresh", "fresh", 1.0),
)

CSV_UNITS: dict[str, tuple[str, float]] = {name: (head, s) for name, head, s in _TABLE}
"""Column -> (CSV header, scale): the CSV value is the SI value divided by the scale."""

HEADER_COLUMNS: dict[str, tuple[str, float]] = {head: (name, s) for name, head, s in _TABLE}
"""CSV header -> (column, scale): the inverse of :data:`CSV_UNITS` (the reader's)."""

GATEWAY_ONLY = ("slack_us", "rx_latency_us", "fresh")
"""Columns of the gateway loop the simulation has not: time left to the next SYNC when the
RPDO went out [us] (0 in lockstep), SYNC sent -> last TPDO of the cycle received [us], and
1 for a fresh measurement, 0 for a held one."""

SIM_COLUMNS: tuple[str, ...] = tuple(name for name, _, _ in _TABLE if name not in GATEWAY_ONLY)
"""The columns of an offline simulation, in file order."""

GATEWAY_COLUMNS: tuple[str, ...] = (
    tuple(c for c in SIM_COLUMNS if not c.endswith("_true")) + GATEWAY_ONLY
)
"""The columns of a gateway run's ``cycles.csv``, in file order."""

CONTROLLER_COLUMNS = ("p_h_hat", "q_no_hat", "c_no_hat", "iterations", "solve_us", "t_pack")
"""What a harness records of the controller per cycle besides its setpoint: the estimates,
the solver statistics of the last step and the time since switch-over
(:func:`immhil.record.run.controller_values`)."""

REFERENCE_COLUMNS = ("k", "t", "x_d", "v_d", "p_d", "p_limit")
"""Columns derived from the record and the scenario after the cycle (see the docstring)."""

TIMING_COLUMNS = ("sync_s", "rpdo_us")
"""In memory only: clock time of the SYNC [s] and SYNC sent -> RPDO sent [us]."""


def csv_columns(names: Iterable[str]) -> tuple[str, ...]:
    """The columns among ``names`` that ``cycles.csv`` holds, in file order."""
    have = set(names)
    return tuple(c for c in CSV_UNITS if c in have)


__all__ = [
    "CONTROLLER_COLUMNS",
    "CSV_UNITS",
    "GATEWAY_COLUMNS",
    "GATEWAY_ONLY",
    "HEADER_COLUMNS",
    "PHASE_CODE",
    "REFERENCE_COLUMNS",
    "SIM_COLUMNS",
    "TIMING_COLUMNS",
    "csv_columns",
]
