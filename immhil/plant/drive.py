"""The servo drive and the injection unit it moves: one object for simulation and fake inverter.

The drive is what a servo inverter in cyclic synchronous velocity mode does with a speed
setpoint ``n_p^d`` (the paper's Remark 1 and Sec. III-A):

1. a setpoint delay line of ``D`` cycles (bus and processing delay, docs/design.md section 2),
2. a reference generator that limits the speed reference to ``|n| <= n_max`` and its slew rate
   to ``dn_min <= dn/dt <= dn_max`` (asymmetric limits are allowed, as on the paper's
   machine, to protect the pump when it sucks from the tank or from the cylinder),
3. the inner speed controller: PI on ``n_r - n_p`` producing ``tau_el``, ``|tau_el| <= tau_max``,
   with conditional-integration anti-windup.

The paper does not describe the inverter's controller; a PI with ``Kp`` [Nm/(rad/s)] and
integral action time ``T_n`` is what servo inverters offer, and it is tuned here by the drive
config (default: crossover ``Kp / J_p`` ~ 200 rad/s, well above the slow plant poles, so
that the speed loop is "rather fast and can be considered ideal" as the paper says).

Plant and drive advance together over one cycle ``T_s`` with ``substeps`` fixed RK4 steps of
the complete model (:mod:`immhil.plant.model`); the PI and the ramp run once per substep (a drive's
speed loop runs at several kHz) and hold ``tau_el`` constant within it.

The order on SYNC ``k`` (docs/design.md section 2) is :meth:`InjectionUnit.advance` (plant from
``t_{k-1}`` to ``t_k`` with the active reference), :meth:`InjectionUnit.sample`, then
:meth:`InjectionUnit.latch` of the setpoint received since SYNC ``k-1``; a setpoint latched
at SYNC ``k`` becomes the active reference at SYNC ``k + D``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from immhil.errors import ConfigError
from immhil.jit import kernel
from immhil.plant.model import (
    TWO_PI,
    X_NP,
    X_PAC,
    X_PH,
    X_VS,
    X_XS,
    complete_rk4,
    melt_flow,
    mold_conductance,
    pack_machine,
    pack_mold,
)
from immhil.plant.params import MachineLike, MoldLike
from immhil.unowned import unowned

# --- indices into the drive parameter vector DP ----------------------------------------------
D_KP = 0  # proportional gain [Nm/(rad/s)]
D_TN = 1  # integral action time [s]
D_TAU_MAX = 2  # torque limit [Nm]
D_N_MAX = 3  # speed limit [rev/s]
D_DN_MIN = 4  # lowest slew rate of the speed reference [rev/s^2] (< 0)
D_DN_MAX = 5  # highest slew rate [rev/s^2] (> 0)
D_T_S = 6  # cycle time [s]
D_SUBSTEPS = 7  # RK4 substeps per cycle [-]
N_DRIVE_PARAMS = 8

# --- indices into the drive state vector DS --------------------------------------------------
S_INT = 0  # integrator of the PI [Nm]
S_NREF = 1  # ramped speed reference n_r [rev/s]
S_TAU = 2  # torque applied in the last substep [Nm]
S_NACT = 3  # active (latched, delayed) setpoint n_p^d [rev/s]
S_ENABLED = 4  # 1.0: power stage enabled (speed control); 0.0: torque off, the pump coasts
N_DRIVE_STATE = 5


def pack_drive(machine: MachineLike) -> np.ndarray:
    """Pack the drive section of a :class:`immhil.config.MachineParams` into ``DP``."""
    d = machine.drive
    DP = np.zeros(N_DRIVE_PARAMS)
    DP[D_KP] = d.kp
    DP[D_TN] = d.T_n
    DP[D_TAU_MAX] = d.tau_max
    DP[D_N_MAX] = d.n_max
    DP[D_DN_MIN] = d.dn_min
    DP[D_DN_MAX] = d.dn_max
    DP[D_T_S] = d.T_s
    DP[D_SUBSTEPS] = d.substeps
    return DP


@kernel(inline="always", error_model="python")
def _clip(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else (hi if v > hi else v)


@kernel(error_model="python")
def drive_pi(DS: np.ndarray, n_p: float, h: float, DP: np.ndarray) -> float:
    """One substep of reference ramp and speed PI; returns ``tau_el`` [Nm] for this substep.

    Parameters
    ----------
    DS : shape (4,)
        Drive state, updated in place (integrator, ramped reference, applied torque).
    n_p
        Measured pump speed [rev/s].
    h
        Substep length [s].
    DP : shape (8,)
        Drive parameters.
    """
    if DS[S_ENABLED] < 0.5:
        # torque off: no torque, integrator cleared, reference follows the speed so that
        # enabling again is bumpless
        DS[S_INT] = 0.0
        DS[S_NREF] = n_p
        DS[S_TAU] = 0.0
        return 0.0
    n_max = DP[D_N_MAX]
    target = _clip(DS[S_NACT], -n_max, n_max)
    # slew-rate limited reference (asymmetric limits)
    dn = _clip((target - DS[S_NREF]) / h, DP[D_DN_MIN], DP[D_DN_MAX])
    DS[S_NREF] = _clip(DS[S_NREF] + dn * h, -n_max, n_max)
    # PI on the speed error in rad/s, conditional integration anti-windup
    e = TWO_PI * (DS[S_NREF] - n_p)
    tau_max = DP[D_TAU_MAX]
    kp = DP[D_KP]
    u = kp * e + DS[S_INT]
    tau = _clip(u, -tau_max, tau_max)
    saturated_same_sign = (u > tau_max and e > 0.0) or (u < -tau_max and e < 0.0)
    if not saturated_same_sign:
        DS[S_INT] = _clip(DS[S_INT] + kp / DP[D_TN] * e * h, -tau_max, tau_max)
    DS[S_TAU] = tau
    return tau


@kernel(error_model="python")
def advance_cycle(
    X: np.ndarray,
    DS: np.ndarray,
    P: np.ndarray,
    DP: np.ndarray,
    xk: np.ndarray,
    kk: np.ndarray,
    mold: np.ndarray,
    work: np.ndarray,
) -> None:
    """Advance plant (complete model) and drive over one cycle ``T_s``, in place.

    ``substeps`` RK4 steps; the drive computes ``tau_el`` at the start of each substep from the
    pump speed and holds it over the substep. ``work`` has shape (5, 5).
    """
    m = int(DP[D_SUBSTEPS])
    h = DP[D_T_S] / m
    X, DS, P, DP = unowned(X), unowned(DS), unowned(P), unowned(DP)
    xk, kk, mold, work = unowned(xk), unowned(kk), unowned(mold), unowned(work)
    for _ in range(m):
        tau = drive_pi(DS, X[X_NP], h, DP)
        complete_rk4(X, tau, h, P, xk, kk, mold, work)


@dataclass(frozen=True)
class Sample:
    """What the sensors and the drive report at one SYNC (true values, before noise/codec).

    Attributes are SI: ``x_s`` [m], ``p_h`` [Pa], ``n_p`` [rev/s], ``tau_el`` [Nm],
    ``n_demand`` [rev/s] (the drive's ramped speed reference).
    """

    x_s: float
    p_h: float
    n_p: float
    tau_el: float
    n_demand: float


class InjectionUnit:
    """Injection unit (complete plant model + mold) driven by the servo drive with delay line.

    Parameters
    ----------
    machine
        :class:`immhil.config.MachineParams`.
    mold
        :class:`immhil.config.MoldParams`.
    x_start
        Screw position at the start [m]; the unit starts at rest, at ambient pressure unless
        ``p_h0`` is given (a pre-pressurised unit).
    delay_cycles
        Override of the machine's ``drive.delay_cycles``.
    seed
        Seed of the sensor-noise generator; ``None`` disables noise.
    """

    def __init__(
        self,
        machine: MachineLike,
        mold: MoldLike,
        x_start: float,
        *,
        delay_cycles: int | None = None,
        seed: int | None = None,
        p_h0: float | None = None,
    ) -> None:
        self.machine = machine
        self.mold = mold
        self.P = pack_machine(machine)
        self.DP = pack_drive(machine)
        self.xk, self.kk, self.mold_vec = pack_mold(mold)
        self.T_s = float(machine.drive.T_s)
        self.delay_cycles = int(
            machine.drive.delay_cycles if delay_cycles is None else delay_cycles
        )
        self._work = np.zeros((5, 5))
        self._rng = None if seed is None else np.random.default_rng(seed)
        self._x_noise = float(machine.sensors.x_noise)
        self._p_noise = float(machine.sensors.p_noise)
        self.X = np.zeros(5)
        self.DS = np.zeros(N_DRIVE_STATE)
        self._line: deque[float] = deque()
        self.k = 0
        self.reset(x_start, p_h0=p_h0)

    def reset(self, x_start: float, *, p_h0: float | None = None) -> None:
        """Put the screw at ``x_start`` [m], at rest, pressures at ``p_h0`` (default ambient).

        The antechamber pressure is set to balance the hydraulic force (screw at rest).
        """
        p_0 = self.machine.hydraulics.p_0
        p_h = p_0 if p_h0 is None else float(p_h0)
        A_ac, A_ci = self.P[0], self.P[1]
        self.X[:] = (x_start, 0.0, p_0 + 2.0 * A_ci * (p_h - p_0) / A_ac, p_h, 0.0)
        self.DS[:] = 0.0
        self.DS[S_ENABLED] = 1.0
        self._line = deque([0.0] * self.delay_cycles)
        self.k = 0

    # -- the three steps of one SYNC -----------------------------------------------------------
    def advance(self) -> None:
        """Step 1 of SYNC k: plant and drive from ``t_{k-1}`` to ``t_k``."""
        advance_cycle(
            self.X, self.DS, self.P, self.DP, self.xk, self.kk, self.mold_vec, self._work
        )
        self.k += 1

    def sample(self) -> Sample:
        """Step 2 of SYNC k: the true measurements at ``t_k`` (noise: :meth:`noisy`)."""
        X = self.X
        return Sample(
            float(X[X_XS]),
            float(X[X_PH]),
            float(X[X_NP]),
            float(self.DS[S_TAU]),
            float(self.DS[S_NREF]),
        )

    def noisy(self, s: Sample) -> tuple[float, float]:
        """Position and pressure with the seeded sensor noise added (``(x_s, p_h)``)."""
        if self._rng is None:
            return s.x_s, s.p_h
        dx, dp = self._rng.standard_normal(2)
        return s.x_s + self._x_noise * dx, s.p_h + self._p_noise * dp

    def latch(self, n_p_d: float) -> None:
        """Step 3 of SYNC k: latch a setpoint [rev/s]; it becomes active at SYNC k + D."""
        if not math.isfinite(n_p_d):
            raise ValueError(f"setpoint must be finite, got {n_p_d!r}")
        if self.delay_cycles == 0:
            self.DS[S_NACT] = n_p_d
            return
        self._line.append(float(n_p_d))
        self.DS[S_NACT] = self._line.popleft()

    def set_enabled(self, enabled: bool) -> None:
        """Enable the power stage (speed control) or switch the torque off (the pump coasts).

        Switching off clears the delay line: a drive that is not in 'operation enabled'
        discards setpoints.
        """
        self.DS[S_ENABLED] = 1.0 if enabled else 0.0
        if not enabled:
            self.DS[S_NACT] = 0.0
            self._line = deque([0.0] * self.delay_cycles)

    def set_limits(
        self,
        *,
        tau_max: float | None = None,
        n_max: float | None = None,
        dn_min: float | None = None,
        dn_max: float | None = None,
        T_s: float | None = None,
        delay_cycles: int | None = None,
    ) -> None:
        """Change the drive's limits (what a drive's parameter objects set); None keeps one.

        All values are checked before any is changed.

        Parameters
        ----------
        tau_max
            Torque limit [Nm], > 0.
        n_max
            Speed limit [rev/s], > 0.
        dn_min, dn_max
            Slew limits of the speed reference [rev/s^2], ``dn_min < 0 < dn_max``.
        T_s
            Cycle time [s], > 0: the plant time of one :meth:`advance`.
        delay_cycles
            Setpoint delay line length ``D`` [-], >= 0. The line takes the new length when
            it is next cleared (:meth:`reset`, :meth:`set_enabled` off, :meth:`quick_stop`).

        Raises
        ------
        ConfigError
            If a value is not finite or out of range (nothing is changed then).
        """
        checks = (
            ("tau_max", D_TAU_MAX, tau_max, lambda v: v > 0.0, "must be positive"),
            ("n_max", D_N_MAX, n_max, lambda v: v > 0.0, "must be positive"),
            ("dn_min", D_DN_MIN, dn_min, lambda v: v < 0.0, "must be negative"),
            ("dn_max", D_DN_MAX, dn_max, lambda v: v > 0.0, "must be positive"),
            ("T_s", D_T_S, T_s, lambda v: v > 0.0, "must be positive"),
        )
        new: dict[int, float] = {}
        for key, index, value, ok, rule in checks:
            if value is None:
                continue
            v = float(value)
            if not (math.isfinite(v) and ok(v)):
                raise ConfigError(f"drive limit {rule} and finite", key=key, value=value)
            new[index] = v
        if delay_cycles is not None and (
            isinstance(delay_cycles, bool)
            or not isinstance(delay_cycles, (int, np.integer))
            or delay_cycles < 0
        ):
            raise ConfigError(
                "must be a non-negative integer", key="delay_cycles", value=delay_cycles
            )
        for index, v in new.items():
            self.DP[index] = v
        if T_s is not None:
            self.T_s = new[D_T_S]
        if delay_cycles is not None:
            self.delay_cycles = int(delay_cycles)

    @property
    def enabled(self) -> bool:
        """True while the power stage is enabled."""
        return bool(self.DS[S_ENABLED] > 0.5)

    def quick_stop(self) -> None:
        """CiA 402 quick stop: speed reference 0 at once (the ramp limits still apply),
        the delay line is discarded."""
        self.DS[S_NACT] = 0.0
        self._line = deque([0.0] * self.delay_cycles)

    @property
    def active_setpoint(self) -> float:
        """The setpoint the drive is following now [rev/s]."""
        return float(self.DS[S_NACT])

    # -- extra true signals for logs and metrics ----------------------------------------------
    @property
    def v_s(self) -> float:
        """True screw velocity [m/s]."""
        return float(self.X[X_VS])

    @property
    def p_ac(self) -> float:
        """True antechamber pressure [Pa]."""
        return float(self.X[X_PAC])

    @property
    def q_no(self) -> float:
        """True melt flow into the mold [m^3/s], eq. (3)."""
        c = mold_conductance(self.X[X_XS], self.xk, self.kk, self.mold_vec, self.P)
        return float(melt_flow(c, self.X[X_PAC], self.P))
