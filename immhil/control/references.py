"""References and phases of one injection cycle, shared by every controller.

* ``v_s^d(x_s)``: the operator's velocity profile (piecewise linear in ``x_s``).
* ``x_s^d(t)``: the desired position, solution of the ODE (20)
  ``d/dt x_s^d = v_s^d(x_s^d)``, ``x_s^d(0) = x_s,0``, integrated once with RK4 at ``T_s``.
* ``p_h^d(t)``: the packing pressure profile over the time since switch-over.
* the phase logic: filling -> packing at the scenario's switch-over (by position, time or
  pressure, whichever the scenario names, evaluated on the measurement, once), packing ->
  done after the packing duration.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from immhil.config import ScenarioParams, SwitchoverKind
from immhil.jit import kernel
from immhil.plant.model import interp_table


class Phase(enum.Enum):
    """Machine phase of the injection cycle."""

    FILL = "fill"
    PACK = "pack"
    DONE = "done"


# transitions of the phase machine: (from, to)
PHASE_TRANSITIONS = frozenset({(Phase.FILL, Phase.PACK), (Phase.PACK, Phase.DONE)})

# the members as module names, for the per-cycle code: an Enum member read from its class is a
# descriptor call, a module global is not (the cost of each: docs/mpc.md, "Step time")
FILL, PACK, DONE = Phase.FILL, Phase.PACK, Phase.DONE


@kernel
def _integrate_xd(x0: float, vx: np.ndarray, vv: np.ndarray, T_s: float, n: int) -> np.ndarray:
    """RK4 solution of (20) at ``t = i T_s``, ``i = 0..n-1`` [m]."""
    out = np.empty(n)
    x = x0
    for i in range(n):
        out[i] = x
        k1 = interp_table(x, vx, vv)
        k2 = interp_table(x + 0.5 * T_s * k1, vx, vv)
        k3 = interp_table(x + 0.5 * T_s * k2, vx, vv)
        k4 = interp_table(x + T_s * k3, vx, vv)
        x = x + T_s / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        if x < 0.0:
            x = 0.0
    return out


class References:
    """Desired trajectories of a scenario.

    Parameters
    ----------
    scenario
        :class:`immhil.config.ScenarioParams`.
    T_s
        Cycle time [s].
    t_max
        Length of the tabulated ``x_s^d(t)`` [s]; later times hold the last value.
    """

    def __init__(self, scenario: ScenarioParams, T_s: float, t_max: float = 30.0) -> None:
        self.scenario = scenario
        self.T_s = float(T_s)
        self.vx = np.ascontiguousarray(scenario.v_x, dtype=np.float64)
        self.vv = np.ascontiguousarray(scenario.v_v, dtype=np.float64)
        self.pt = np.ascontiguousarray(scenario.pack_t, dtype=np.float64)
        self.pp = np.ascontiguousarray(scenario.pack_p, dtype=np.float64)
        n = int(round(t_max / T_s)) + 1
        self.xd_table = _integrate_xd(float(scenario.x_start), self.vx, self.vv, self.T_s, n)

    def v_d(self, x_s: float) -> float:
        """Desired velocity ``v_s^d(x_s)`` [m/s] (negative while injecting)."""
        return float(interp_table(x_s, self.vx, self.vv))

    def x_d(self, t: float) -> float:
        """Desired position ``x_s^d(t)`` [m] of (20), ``t`` since the start of filling."""
        return float(interp_time(t, self.T_s, self.xd_table))

    def p_d(self, t_pack: float) -> float:
        """Desired packing pressure ``p_h^d`` [Pa] at ``t_pack`` since switch-over."""
        return float(interp_table(t_pack, self.pt, self.pp))


@kernel(inline="always")
def interp_time(t: float, T_s: float, table: np.ndarray) -> float:
    """Linear interpolation in a table sampled at ``i T_s`` (held beyond its ends)."""
    if t <= 0.0:
        return table[0]
    u = t / T_s
    i = int(u)
    n = table.shape[0]
    if i >= n - 1:
        return table[n - 1]
    w = u - i
    return table[i] + w * (table[i + 1] - table[i])


@dataclass(frozen=True)
class Switchover:
    """Where and when filling ended."""

    k: int
    """Cycle index of the switch-over."""
    t: float
    """Time since the start of filling [s]."""
    x_s: float
    """Measured screw position [m]."""
    p_h: float
    """Measured hydraulic pressure [Pa]."""


def packing_duration(scenario: ScenarioParams) -> float:
    """How long packing lasts [s]: the scenario's, or the end of its packing profile."""
    dur = scenario.pack_duration
    return float(scenario.pack_t[-1] if dur is None else dur)


def expected_cycles(scenario: ScenarioParams, T_s: float, k_max: int) -> int:
    """The cycles the scenario takes when the screw follows ``x_s^d(t)`` of (20): the nominal
    filling time (to the switch-over position, or the switch-over time) plus packing; the
    bound ``k_max`` for a pressure switch-over, whose time no reference tells. For progress
    displays (:func:`progress_total`)."""
    sw = scenario.switchover
    if sw.kind is SwitchoverKind.TIME:
        t_fill = float(sw.value)
    elif sw.kind is SwitchoverKind.POSITION:
        refs = References(scenario, T_s)
        below = np.flatnonzero(refs.xd_table <= float(sw.value))
        if below.size == 0:
            return k_max
        t_fill = float(below[0]) * T_s
    else:
        return k_max
    return min(k_max, int(math.ceil((t_fill + packing_duration(scenario)) / T_s)) + 1)


def progress_total(k: int, expected: int, k_max: int) -> int:
    """The total a progress display shows at cycle ``k``: the nominal cycles
    (:func:`expected_cycles`) while the run is within them, then just above ``k`` (the run
    is nearly done: no jump to the bound ``k_max``)."""
    return expected if k < expected else min(k_max, k + 1)


def max_cycles(scenario: ScenarioParams, T_s: float, fill_timeout: float) -> int:
    """Upper bound of the cycles of one injection cycle: filling timeout plus packing."""
    return int(math.ceil((fill_timeout + packing_duration(scenario)) / T_s)) + 2


class PhaseLogic:
    """The phase machine: FILL -> PACK at switch-over (once), PACK -> DONE after packing.

    The switch-over condition is the scenario's, evaluated on the measurement of cycle ``k``:
    position ``x_s <= x_switch``, time ``t >= t_switch`` or pressure ``p_h >= p_switch``.
    """

    def __init__(self, scenario: ScenarioParams, T_s: float) -> None:
        self.kind = scenario.switchover.kind
        self.value = float(scenario.switchover.value)
        self.pack_duration = packing_duration(scenario)
        self.T_s = float(T_s)
        self.phase = FILL
        self.switchover: Switchover | None = None
        self._k_pack = 0
        # the kind compared once here, not per cycle (an Enum member read costs 120 ns)
        self._by_position = self.kind is SwitchoverKind.POSITION
        self._by_time = self.kind is SwitchoverKind.TIME

    def _switch_condition(self, t: float, x_s: float, p_h: float) -> bool:
        if self._by_position:
            return x_s <= self.value
        if self._by_time:
            return t >= self.value
        return p_h >= self.value

    def _go(self, to: Phase) -> None:
        if (self.phase, to) not in PHASE_TRANSITIONS:
            raise RuntimeError(f"phase transition {self.phase} -> {to} is not allowed")
        self.phase = to

    def update(self, k: int, x_s: float, p_h: float) -> Phase:
        """Advance the phase machine with the measurement of cycle ``k``; return the phase."""
        phase = self.phase
        if phase is FILL:
            t = k * self.T_s
            if self._switch_condition(t, x_s, p_h):
                self._go(PACK)
                self.switchover = Switchover(k, t, x_s, p_h)
                self._k_pack = k
        elif phase is PACK and (k - self._k_pack) * self.T_s >= self.pack_duration:
            self._go(DONE)
        return self.phase

    def t_pack(self, k: int) -> float:
        """Time since switch-over at cycle ``k`` [s] (0 before it)."""
        return 0.0 if self.switchover is None else (k - self._k_pack) * self.T_s
