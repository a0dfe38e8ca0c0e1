"""Lyapunov-based estimator of the load volume flow ``q_no`` (the paper's Sec. III-B, App. A).

The estimator is a copy of the reduced model's pressure equation (11b) with corrector terms,
eq. (13)::

    d p_h_hat / dt = Phi_q(x_s, p_h) q_no_hat + Phi_p(x_s, p_h) n_p - chi_p     (13a)
    d q_no_hat / dt = -chi_q                                                   (13b)
    chi_p = -lambda_p e_p                                                      (16b)
    chi_q = -f(v_s) lambda_q Phi_q e_p                                         (17)
    f(v_s) = min{1, (v_s / v_s,q1)^2 + f_min}                                  (18)

with ``e_p = p_h - p_h_hat``. The error system (14) is then the linear time-varying system (37)
of App. A, ``d/dt [e_p, e_q] = [[-lambda_p, Phi_q], [-f lambda_q Phi_q, 0]] [e_p, e_q]``. From
``q_no_hat`` the mold conductance follows with (19), ``c_no_hat = q_no_hat / (p_ac - p_0)^(1/n)``,
``p_ac`` from (10) with the measured ``p_h``.

Tuning (Tab. III, :class:`immhil.config.EstimatorTuning`) is normalised as in the paper:

* ``lambda_q = lambda_q_norm (q_ref / p_ref)^2`` where ``q_ref = A_ac v_ref`` is the volume
  flow at the maximum injection speed ``|v_s| = v_ref`` of the injection unit (Sec. IV-A) and
  ``p_ref`` is the machine's reference pressure (``machine.reference``);
* ``v_s,q1 = v_sq1_norm v_ref``.

Discretisation (the paper: "3rd-order Runge-Kutta integration method with the sampling time
T_s = 1 ms"): Kutta's third-order method (tableau ``c = [0, 1/2, 1]``,
``b = [1/6, 4/6, 1/6]``). The measurements ``x_s, p_h, n_p`` and the velocity used in ``f``
are held over the sample (zero-order hold), so ``Phi_q``, ``Phi_p`` and ``f`` are evaluated
once per sample with the measured values (they are "nonlinear functions of the measured
quantities x_s and p_h"), and the right-hand side within a sample is linear in
``[p_h_hat, q_no_hat]`` with constant coefficients. The fast eigenvalue of (37) is about
``-lambda_p``; RK3 is stable on the real axis down to ``h lambda = -2.51``, so
``lambda_p T_s`` = 1 of Tab. III leaves a margin of 2.5 (checked in :class:`LoadEstimator`).
A consequence of the hold: on a pressure ramp ``dp_h/dt = r`` the innovation settles at
``e_p = r (T_s / (1 - exp(-lambda_p T_s)) - 1 / lambda_p)`` (= 0.58 r T_s for
``lambda_p T_s = 1``), while ``q_no_hat`` stays unbiased (the integral of ``e_p`` over a sample
vanishes at that fixed point).

Screw velocity: ``v_s`` is not measured (Sec. III-C). ``f(v_s)`` only schedules the gain with
``|v_s|`` relative to ``v_s,q1`` (25 mm/s on the default machine), so it is taken from the
measured position by a backward difference through a first-order low-pass,
``v_hat_k = a v_hat_{k-1} + (1 - a) (x_s,k - x_s,k-1) / T_s`` with ``a = exp(-T_s / T_v)``,
``T_v = 10 ms`` by default. Why: the raw difference of a 2 um RMS encoder noise is 2.8 mm/s RMS
at 1 ms, i.e. a jitter of the gain of ~1 % of its range and a bias of ``f`` of ~0.013; the
low-pass cuts this by ~10x while its 10 ms lag is an order of magnitude below the slowest
estimator time constant (~90 ms at ``f = 1``). The alternative, ``v_s`` of the reduced model
(9) evaluated with ``q_no_hat``, would feed the estimate back into its own gain, a loop the
stability argument of App. A does not cover.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from immhil.errors import ConfigError
from immhil.jit import kernel
from immhil.plant.model import I_A_AC, I_A_CI, I_N_FLOW, I_P_0, estimator_phi, pack_machine
from immhil.units import BAR

if TYPE_CHECKING:
    from immhil.config import EstimatorTuning, MachineParams

# --- indices into the estimator state vector S ----------------------------------------------
E_PH = 0  # p_h_hat [Pa], the estimate for the time of the next update
E_QNO = 1  # q_no_hat [m^3/s]
E_VS = 2  # low-pass filtered screw velocity v_s_hat [m/s]
E_XPREV = 3  # measured x_s of the previous update [m]
E_CNO = 4  # c_no_hat of eq. (19) [m^3/(s Pa^(1/n))]
E_EP = 5  # innovation e_p = p_h - p_h_hat of the last update [Pa]
E_F = 6  # gain factor f(v_s_hat) of the last update, eq. (18) [-]
E_VM = 7  # the model's v_s (9) at the measured state, low-passed as v_s_hat [m/s] (MPC, immhil)
E_GV = 8  # the velocity gain kappa_v of (26), v_s_hat / E_VM adapted [-] (MPC, immhil)
N_EST_STATE = 9

# --- indices into the estimator gain vector G ------------------------------------------------
G_TS = 0  # sampling time T_s [s]
G_LP = 1  # lambda_p [1/s]
G_LQ = 2  # lambda_q [m^6/(s^2 Pa^2)], so that lambda_q Phi_q^2 is in 1/s^2
G_VSQ1 = 3  # v_s,q1 [m/s]
G_FMIN = 4  # f_min [-]
G_AV = 5  # low-pass coefficient a = exp(-T_s / T_v) of the velocity filter [-]
G_DPMIN = 6  # minimum melt pressure difference of eq. (19) [Pa]
N_EST_GAINS = 7

RK3_REAL_STABILITY_LIMIT = 2.5127453266183286
"""``|h lambda|`` at which Kutta's RK3 loses stability on the negative real axis [-]."""


@kernel(inline="always")
def gain_factor(v_s: float, v_sq1: float, f_min: float) -> float:
    """Gain schedule ``f(v_s) = min{1, (v_s / v_s,q1)^2 + f_min}`` [-], eq. (18).

    Parameters
    ----------
    v_s
        Screw velocity [m/s].
    v_sq1
        ``v_s,q1 > 0`` [m/s].
    f_min
        ``f_min > 0`` [-].
    """
    r = v_s / v_sq1
    f = r * r + f_min
    return 1.0 if f > 1.0 else f


@kernel
def estimator_rk3(
    e: np.ndarray,
    x_s: float,
    p_h: float,
    n_p: float,
    v_s: float,
    T_s: float,
    lambda_p: float,
    lambda_q: float,
    v_sq1: float,
    f_min: float,
    P: np.ndarray,
) -> float:
    """Advance ``e = [p_h_hat, q_no_hat, ...]`` by one sample with Kutta's RK3, in place.

    Integrates (13a), (13b) with (16b), (17), (18) over ``T_s`` with the measurements held
    constant (zero-order hold). Allocation free.

    Parameters
    ----------
    e : shape (>= 2,)
        ``e[0] = p_h_hat`` [Pa] and ``e[1] = q_no_hat`` [m^3/s]; further entries untouched.
    x_s, p_h, n_p
        Measured screw position [m], hydraulic pressure [Pa] and pump speed [rev/s].
    v_s
        Screw velocity for the gain schedule ``f(v_s)`` [m/s].
    T_s
        Sampling time [s].
    lambda_p, lambda_q
        Estimator gains of (16b) [1/s] and (17) [m^6/(s^2 Pa^2)].
    v_sq1, f_min
        Parameters of (18) [m/s], [-].
    P
        Machine parameter vector of :func:`immhil.plant.model.pack_machine`.

    Returns
    -------
    float
        The innovation ``e_p = p_h - p_h_hat`` at the start of the sample [Pa].
    """
    Phi_q, Phi_p = estimator_phi(x_s, p_h, P)  # eq. (13a), at the measured x_s, p_h
    f = gain_factor(v_s, v_sq1, f_min)  # eq. (18)
    kq = f * lambda_q * Phi_q  # -chi_q / e_p, eq. (17)
    u = Phi_p * n_p  # pump term of (13a), constant over the sample
    h = T_s
    p0 = e[0]
    q0 = e[1]
    # right-hand side: dp = Phi_q q + Phi_p n_p + lambda_p (p_h - p)  (13a) with (16b)
    #                  dq = f lambda_q Phi_q (p_h - p)                 (13b) with (17)
    ep1 = p_h - p0
    kp1 = Phi_q * q0 + u + lambda_p * ep1
    kq1 = kq * ep1
    p2 = p0 + 0.5 * h * kp1
    q2 = q0 + 0.5 * h * kq1
    ep2 = p_h - p2
    kp2 = Phi_q * q2 + u + lambda_p * ep2
    kq2 = kq * ep2
    p3 = p0 - h * kp1 + 2.0 * h * kp2
    q3 = q0 - h * kq1 + 2.0 * h * kq2
    ep3 = p_h - p3
    kp3 = Phi_q * q3 + u + lambda_p * ep3
    kq3 = kq * ep3
    e[0] = p0 + h / 6.0 * (kp1 + 4.0 * kp2 + kp3)
    e[1] = q0 + h / 6.0 * (kq1 + 4.0 * kq2 + kq3)
    return ep1


@kernel(inline="always")
def conductance_estimate(q_no_hat: float, p_h: float, dp_min: float, P: np.ndarray) -> float:
    """``c_no_hat = q_no_hat / max(p_ac - p_0, dp_min)^(1/n)``, eqs. (19) and (10).

    Parameters
    ----------
    q_no_hat
        Estimated load volume flow [m^3/s], any sign.
    p_h
        Measured hydraulic pressure [Pa]; ``p_ac`` follows from (10).
    dp_min
        Lower bound of the melt pressure difference ``p_ac - p_0`` [Pa] (division guard).
    P
        Machine parameter vector.
    """
    p_0 = P[I_P_0]
    p_ac = 2.0 * P[I_A_CI] * (p_h - p_0) / P[I_A_AC] + p_0  # eq. (10)
    dp = p_ac - p_0
    if dp < dp_min:
        dp = dp_min
    return q_no_hat / dp ** (1.0 / P[I_N_FLOW])  # eq. (19)


@kernel(inline="always")
def estimator_update(
    S: np.ndarray, x_s: float, p_h: float, n_p: float, P: np.ndarray, G: np.ndarray
) -> None:
    """One sample of the complete estimator, in place: velocity filter, RK3 step, (19).

    Parameters
    ----------
    S : shape (N_EST_STATE,)
        Estimator state, indices ``E_*``.
    x_s, p_h, n_p
        Measurements of this sample [m], [Pa], [rev/s].
    P
        Machine parameter vector.
    G : shape (N_EST_GAINS,)
        Gains, indices ``G_*``.
    """
    T_s = G[G_TS]
    a = G[G_AV]
    # backward difference of the measured position through a first-order low-pass
    S[E_VS] = a * S[E_VS] + (1.0 - a) * (x_s - S[E_XPREV]) / T_s
    S[E_XPREV] = x_s
    S[E_EP] = estimator_rk3(
        S, x_s, p_h, n_p, S[E_VS], T_s, G[G_LP], G[G_LQ], G[G_VSQ1], G[G_FMIN], P
    )
    S[E_F] = gain_factor(S[E_VS], G[G_VSQ1], G[G_FMIN])
    S[E_CNO] = conductance_estimate(S[E_QNO], p_h, G[G_DPMIN], P)


class LoadEstimator:
    """Load volume flow estimator (13), (16b), (17)-(19) behind a plain Python interface.

    Call :meth:`reset` with the first sample's measurements, then :meth:`update` once per
    sample, starting with that same sample. After :meth:`update` at ``t_k`` the estimates
    ``p_h_hat`` and ``q_no_hat`` refer to ``t_{k+1}`` (one RK3 step ahead), and ``e_p`` is the
    innovation ``p_h(t_k) - p_h_hat(t_k)`` used in that step. The per-sample work is one call
    of the compiled :func:`estimator_update` on preallocated arrays.

    Parameters
    ----------
    machine
        :class:`immhil.config.MachineParams` (plant parameters and reference values).
    tuning
        :class:`immhil.config.EstimatorTuning` (Tab. III, normalised).
    T_s
        Sampling time [s].
    dp_min
        Lower bound of the melt pressure difference ``p_ac - p_0`` in (19) [Pa], default
        10 bar (1 bar hydraulic with the intensification ratio 10). Near ambient pressure (19)
        divides the noise of ``q_no_hat`` by ``(p_ac - p_0)^(1/n)``, which tends to 0 with
        ``1/n`` ~ 3 for polymer melts; below 10 bar the mold takes practically no melt
        anyway (the plate mold passes 2e-5 of ``q_ref`` there), and the 1 bar hydraulic bound
        is 20 standard deviations of the default pressure noise, so the ratio in (19) is not
        noise dominated above it. The bound only limits ``|c_no_hat|``; the sign of
        ``q_no_hat`` is never clamped (a negative estimate stands for leakage and model
        mismatch and gives the MPC its stationary accuracy, Sec. IV-A).
    T_v
        Time constant of the low-pass of the velocity estimate [s], default 10 ms (see the
        module docstring).

    Attributes
    ----------
    q_ref : float
        ``A_ac v_ref`` [m^3/s], the flow at the maximum injection speed.
    lambda_p : float
        [1/s], eq. (16b).
    lambda_q : float
        ``lambda_q_norm (q_ref / p_ref)^2`` [m^6/(s^2 Pa^2)], eq. (17).
    v_sq1 : float
        ``v_sq1_norm v_ref`` [m/s], eq. (18).
    f_min : float
        [-], eq. (18).
    """

    def __init__(
        self,
        machine: MachineParams,
        tuning: EstimatorTuning,
        T_s: float,
        dp_min: float = 10.0 * BAR,
        *,
        T_v: float = 0.010,
    ) -> None:
        for name, value in (("T_s", T_s), ("dp_min", dp_min), ("T_v", T_v)):
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"estimator {name} must be finite and > 0", value=value)
        ref = machine.reference
        self.P = pack_machine(machine)
        self.T_s = float(T_s)
        self.dp_min = float(dp_min)
        self.T_v = float(T_v)
        self.q_ref = float(machine.screw.A_ac * ref.v_ref)
        self.lambda_p = float(tuning.lambda_p)
        self.lambda_q = float(tuning.lambda_q_norm * (self.q_ref / ref.p_ref) ** 2)
        self.v_sq1 = float(tuning.v_sq1_norm * ref.v_ref)
        self.f_min = float(tuning.f_min)
        if self.lambda_p * self.T_s >= RK3_REAL_STABILITY_LIMIT:
            raise ConfigError(
                f"lambda_p T_s = {self.lambda_p * self.T_s:.3g} is outside the real stability "
                f"interval of the RK3 discretisation (< {RK3_REAL_STABILITY_LIMIT:.3f})",
                key="estimator.lambda_p",
                value=self.lambda_p,
            )
        G = np.zeros(N_EST_GAINS)
        G[G_TS] = self.T_s
        G[G_LP] = self.lambda_p
        G[G_LQ] = self.lambda_q
        G[G_VSQ1] = self.v_sq1
        G[G_FMIN] = self.f_min
        G[G_AV] = math.exp(-self.T_s / self.T_v)
        G[G_DPMIN] = self.dp_min
        self.G = G
        self.S = np.zeros(N_EST_STATE)

    def reset(self, x_s: float, p_h: float) -> None:
        """Start from measured ``x_s`` [m], ``p_h`` [Pa]: ``p_h_hat = p_h``, ``q_no_hat = 0``.

        The velocity estimate starts at 0 and the gain factor at ``f(0) = f_min``.
        """
        S = self.S
        S[:] = 0.0
        S[E_PH] = p_h
        S[E_XPREV] = x_s
        S[E_F] = min(1.0, self.f_min)
        S[E_CNO] = 0.0
        S[E_GV] = 1.0

    def update(self, x_s: float, p_h: float, n_p: float) -> None:
        """Process one sample: measured ``x_s`` [m], ``p_h`` [Pa], ``n_p`` [rev/s]."""
        estimator_update(self.S, x_s, p_h, n_p, self.P, self.G)

    @property
    def p_h_hat(self) -> float:
        """Estimated hydraulic pressure for the next sample [Pa]."""
        return float(self.S[E_PH])

    @property
    def q_no_hat(self) -> float:
        """Estimated load volume flow into the mold [m^3/s] (any sign)."""
        return float(self.S[E_QNO])

    @property
    def c_no_hat(self) -> float:
        """Estimated mold conductance of eq. (19) [m^3/(s Pa^(1/n))] (any sign)."""
        return float(self.S[E_CNO])

    @property
    def v_s_hat(self) -> float:
        """Filtered screw velocity from the measured position [m/s] (< 0 injecting)."""
        return float(self.S[E_VS])

    @property
    def e_p(self) -> float:
        """Innovation ``p_h - p_h_hat`` of the last update [Pa]."""
        return float(self.S[E_EP])

    @property
    def f(self) -> float:
        """Gain factor ``f(v_s_hat)`` of eq. (18) used in the last update [-]."""
        return float(self.S[E_F])
