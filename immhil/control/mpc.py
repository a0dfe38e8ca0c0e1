"""Nonlinear MPC of the paper (Sec. III-C, III-D, App. B) with an iterative Riccati recursion.

Per cycle ``k`` (:meth:`MPCController.step`):

1. load estimator (13)-(19) with the measured ``x_s``, ``p_h``, ``n_p`` -> ``c_no_hat``
   (:mod:`immhil.control.estimator`);
2. phase logic and references: ``x_s^d(t)`` of (20), the adjusted ``xbar_s^d`` (after (25)),
   ``p_h^d(t)`` in packing (:mod:`immhil.control.references`);
3. time-delay compensation (21): ``[x_s, p_h]`` extrapolated over ``N_td`` steps of explicit
   Euler with the setpoints already sent, ``n_p`` of the prediction ``= n_p,k-1^d``;
4. the OCP (24) with the filling cost (25) or the packing cost (27), penalties of type (23),
   (26), the first and last stage as in Remarks 3 and 5, in the augmented state
   ``s = [x, y, z]`` of (28)-(29);
5. App. B: linearisation (30) frozen at the start point of the first iteration (or exact along
   the trajectory), eigenvalue scaling by ``r``, Riccati backward/forward recursion
   (:mod:`immhil.control.riccati`), update, termination ``max |dtau| <= dtau_max`` or ``N_it``;
   warm start from the previous sample's solution. That is ``iteration: paper``; immhil's
   ``iteration: line_search`` (:func:`_iterate_line_search`) keeps the linearisation and the
   Riccati recursion but takes the exact gradient and a line search (and a warm start
   corrected by the last QP's feedback, :func:`warm_start`), so that it converges to
   the OCP's optimum (App. B as printed does not: with frozen Jacobians or ``r < 1`` its fixed
   point is another point, docs/mpc.md);
6. the speed setpoint ``n_p^d`` interpolated at ``t = T_s`` from the optimal ``n_p`` trajectory.

Steps 3-6 run in one numba function (:func:`mpc_core`) on preallocated arrays.

Scaling. The OCP is solved in normalised variables ``x~ = [x_s / x_ref, p_h / p_ref,
n_p / n_ref]``, ``tau~ = tau_el / tau_max``: the paper's Tab. IV gives its weights exactly in that
normalisation (``Q_xs x_ref^2``, ``Q_ph p_ref^2``, ``R_tau tau_max^2``, ...), so the normalised
weights are the table's numbers, and the QP is well conditioned (SI would mix 1e-14 and 1e1 in
one Hessian). Penalty arguments are normalised alike: ``dn_p/dt`` by ``dn_ref``, ``v_s`` by
``v_ref``. Tab. IV prints ``Gamma_ph p_ref`` where every other weight carries its reference
squared; we read it as ``Gamma_ph p_ref^2`` (a dimensionless cost).

The penalty functions (23) carry the factor 1/2 as printed; (26) for ``v_s`` carries none, as
printed. (26) evaluates ``v_s^d`` at ``x_s,j`` as printed or, with ``vs_bound_at:
stage_start`` (immhil's tuning), at ``x_s,j-1``, where the Euler step (22) evaluates the
velocity ``v_s,j = (x_s,j - x_s,j-1) / T_p`` (:class:`immhil.config.VelocityBoundPoint`).

``z_0|k = tau*_0|k-N_p`` (Remark 5) needs N_p earlier solutions. In the first N_p samples of a
cycle, which have none, the latest ``tau*_0|k-1`` serves (the "last MPC step" of Remark 3):
filling the missing ones with the torque at rest would tie the first N_p samples' torque to 0
through R_tau, and the start-up torque would rise in steps of N_p samples.

The cost Hessian is the Gauss-Newton one (exact for the piecewise quadratic terms; the
curvature of ``v_s^d(x_s)`` is zero inside table segments).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from immhil.config import (
    IterationScheme,
    JacobianMode,
    MachineParams,
    MPCParams,
    ScenarioParams,
    VelocityBoundPoint,
)
from immhil.control.controller import Measurement
from immhil.control.estimator import (
    E_CNO,
    E_GV,
    E_PH,
    E_VM,
    E_VS,
    E_XPREV,
    G_AV,
    N_EST_GAINS,
    N_EST_STATE,
    LoadEstimator,
    estimator_update,
)
from immhil.control.layout import REST, FlatLayout
from immhil.control.references import DONE, FILL, Phase, PhaseLogic, References, interp_time
from immhil.control.riccati import RICCATI_OK, riccati_solve_app, riccati_solve_augmented
from immhil.jit import compile_report, kernel
from immhil.plant.model import (
    I_ETA_HM,
    I_P_0,
    I_V_TH,
    N_PARAMS,
    TWO_PI,
    pack_machine,
    reduced_jacobian,
    reduced_rhs,
)
from immhil.unowned import unowned

NX = 3  # x = [x_s, p_h, n_p]
NS = 7  # s = [x, y, z], eq. (29)
IY = 3  # offset of y in s
IZ = 6  # index of z in s

# --- indices of the controller parameter vector W ----------------------------------------------
W_QXS = 0  # Q_xs x_ref^2
W_QPH = 1  # Q_ph,j p_ref^2, j < N
W_QPHN = 2  # Q_ph,N p_ref^2 (already multiplied by N)
W_R = 3  # R_tau tau_max^2
W_GPH = 4  # Gamma_ph p_ref^2
W_GNP = 5  # Gamma_np n_ref^2
W_GTAU = 6  # Gamma_tau tau_max^2
W_GDNP = 7  # Gamma_dnp dn_ref^2
W_GVS = 8  # Gamma_vs,j v_ref^2
W_VS_STAGES = 9  # Gamma_vs,j = W_GVS for 1 <= j <= this, else 0
W_PHMAX = 10  # p_h^max / p_ref (filling)
W_NPMIN = 11  # -n_max / n_ref
W_NPMAX = 12  # n_max / n_ref
W_DNPMIN = 13  # dn_min / dn_ref
W_DNPMAX = 14  # dn_max / dn_ref
W_XREF = 15  # [m]
W_PREF = 16  # [Pa]
W_NREF = 17  # [rev/s]
W_TAUREF = 18  # tau_max [Nm]
W_VREF = 19  # [m/s]
W_DNREF = 20  # [rev/s^2]
W_TS = 21  # T_s [s]
W_NP = 22  # N_p
W_NTD = 23  # N_td
W_REIG = 24  # r
W_ESMAX = 25  # e_s^max [m]
W_NIT = 26  # N_it
W_DTAU = 27  # delta tau_max / tau_max
W_EXACT = 28  # 1.0: exact Jacobians, 0.0: frozen (the paper)
W_N = 29  # N
W_VS_START = 30  # 1.0: (26) evaluates v_s^d at x_s,j-1 (stage start), 0.0: at x_s,j (printed)
W_SCHEME = 31  # SCHEME_PAPER or SCHEME_LINE_SEARCH (config.IterationScheme)
W_DECREASE = 32  # DECREASE_RTOL of the line search (0: end on dtau_max alone)
W_VSG_T = 33  # time constant of the velocity gain kappa_v [s] (0: kappa_v = 1, the paper)
W_VSG_MAX = 34  # upper bound of kappa_v
W_VSG = 35  # kappa_v of this sample: the one entry of W the step writes (_velocity_gain)
N_W = 36

VSG_DEADBAND = 0.02
"""kappa_v follows the measured ratio less this: with the model right (the nominal runs) the
estimator's c_no_hat lags the mold in filling and the ratio exceeds 1 by a few per cent for a
while; without the dead band that tightened the bound there and cost 0.01-0.02 in five cells
of the run-by-run table (docs/mpc.md, "The velocity gain")."""
VSG_MIN_V = 0.1
"""kappa_v adapts only while the model's low-passed velocity exceeds this share of v_ref: at
rest the ratio of two small, noisy velocities says nothing."""

SCHEME_PAPER = 0
SCHEME_LINE_SEARCH = 1
ARMIJO_C = 1e-4
"""Sufficient decrease of the line search: ``J(T_a) <= J(T) + ARMIJO_C grad^T (T_a - T)``."""
DECREASE_RTOL = 1e-6
"""The line search ends after a short full step whose decrease the quadratic model predicted
to within this fraction of the cost (:data:`SHORT_STEP`). 1e-5 ended 8 packing steps (costs
~1e-6) 1-2e-3 above the optimum; with 1e-6 all 2760 steps of the cycle end within 1e-3
(tools/bench_mpc.py, docs/mpc.md)."""
ARMIJO_TRIALS = 10
"""Step lengths the line search tries per iteration: 1, 1/2, 1/4, ... (corrections apart)."""
SHORT_STEP = 10.0
"""The predicted-decrease test ends the line search only after full steps up to this many
``dtau_max`` (fewer iterations per step with it, the same optimum: docs/mpc.md)."""
CORRECTIONS = 3
"""Active-set corrections of a failed full step per iteration (each a new model, one solve)."""

# --- indices of the info vector -----------------------------------------------------------------
F_ITER = 0  # iterations used
F_CONVERGED = 1  # 1.0 if the termination rule ended the iterations, 0.0 if N_it did
F_COST = 2  # paper: cost at the start of the last iteration; line search: of the result
F_ACTIVE = 3  # bit mask of the soft constraints active there
F_STATUS = 4  # Riccati status of the last solve (0 ok)
F_DTAU = 5  # max |dtau~| of the last iteration
F_NPD = 6  # n_p^d [rev/s]
F_XS0 = 7  # predicted x_s,0 = x_hat_{k+N_td} [m]
F_PH0 = 8  # predicted p_h,0 [Pa]
F_TAU0 = 9  # tau_el,0 [Nm]
F_Z0 = 10  # z_{0|k} = tau~*_{0|k-N_p} used by the last solve
F_EVALS = 11  # line search: rollouts evaluated (trials and restores); paper: 0
F_PHASE = 12  # phase of the last solve + 1 (0: none yet); the predictor's condition
N_INFO = 13

STATUS_FALLBACK = 9
"""``info[F_STATUS]`` when the solve failed (non-finite or diverged): last setpoint held."""
TAU_DIVERGED = 10.0
"""|tau~| beyond this (10 tau_max) counts as a diverged iteration."""

ACTIVE_TAU = 1
ACTIVE_PH = 2
ACTIVE_NP = 4
ACTIVE_DNP = 8
ACTIVE_VS = 16
ACTIVE_NAMES = {
    ACTIVE_TAU: "tau_el",
    ACTIVE_PH: "p_h",
    ACTIVE_NP: "n_p",
    ACTIVE_DNP: "dn_p/dt",
    ACTIVE_VS: "v_s",
}

PHASE_FILL = 0
PHASE_PACK = 1


@kernel(inline="always")
def _penalty(u: float, lo: float, hi: float, G: float, hm: int, bit: int):
    """Penalty of type (23): value, first and second derivative of ``G/2 (u - bound)^2``,
    and whether the bound is violated.

    ``hm`` < 0: the derivatives are the penalty's own. ``hm`` >= 0 (the line search's
    active-set correction): they are those of the piece that ``bit`` of ``hm`` selects,
    ``G/2 (u - b)^2`` with the nearer bound ``b`` if set, 0 if clear, extended over the kink.
    """
    v = 0.0
    d1 = 0.0
    d2 = 0.0
    out = False
    if u > hi:
        e = u - hi
        v, d1, d2, out = 0.5 * G * e * e, G * e, G, True
    elif u < lo:
        e = u - lo
        v, d1, d2, out = 0.5 * G * e * e, G * e, G, True
    if hm >= 0:
        if hm & bit:
            d1 = G * (u - (hi if hi - u < u - lo else lo))
            d2 = G
        else:
            d1 = 0.0
            d2 = 0.0
    return v, d1, d2, out


@kernel(inline="always")
def _interp_slope(x: float, xk: np.ndarray, yk: np.ndarray):
    """Value and slope of a piecewise-linear table (constant beyond its ends)."""
    m = xk.shape[0]
    if x <= xk[0]:
        return yk[0], 0.0
    if x >= xk[m - 1]:
        return yk[m - 1], 0.0
    i = 1
    while xk[i] < x:
        i += 1
    s = (yk[i] - yk[i - 1]) / (xk[i] - xk[i - 1])
    return yk[i - 1] + s * (x - xk[i - 1]), s


@kernel(inline="always")
def _model_step(
    xt: np.ndarray,
    taut: float,
    c_no: float,
    P: np.ndarray,
    W: np.ndarray,
    h: float,
    out: np.ndarray,
    tmp: np.ndarray,
    dx: np.ndarray,
) -> None:
    """Explicit Euler step (22) of the reduced model in normalised variables into ``out``."""
    tmp[0] = xt[0] * W[W_XREF]
    tmp[1] = xt[1] * W[W_PREF]
    tmp[2] = xt[2] * W[W_NREF]
    reduced_rhs(tmp, taut * W[W_TAUREF], c_no, P, dx)
    out[0] = xt[0] + h * dx[0] / W[W_XREF]
    out[1] = xt[1] + h * dx[1] / W[W_PREF]
    out[2] = xt[2] + h * dx[2] / W[W_NREF]


@kernel
def _linearise(
    xt: np.ndarray,
    taut: float,
    c_no: float,
    P: np.ndarray,
    W: np.ndarray,
    Phi: np.ndarray,
    Gam: np.ndarray,
    tmp: np.ndarray,
    A: np.ndarray,
    B: np.ndarray,
) -> None:
    """Augmented ``Phi`` (7, 7), ``Gam`` (7,) of (33) at ``(x~, tau~)``; eq. (30), (32)."""
    tmp[0] = xt[0] * W[W_XREF]
    tmp[1] = xt[1] * W[W_PREF]
    tmp[2] = xt[2] * W[W_NREF]
    reduced_jacobian(tmp, taut * W[W_TAUREF], c_no, P, A, B)
    Tp = W[W_TS] * W[W_NP]
    S0 = W[W_XREF]
    S1 = W[W_PREF]
    S2 = W[W_NREF]
    for i in range(NS):
        Gam[i] = 0.0
        for j in range(NS):
            Phi[i, j] = 0.0
    for i in range(NX):
        Si = S0 if i == 0 else (S1 if i == 1 else S2)
        for j in range(NX):
            Sj = S0 if j == 0 else (S1 if j == 1 else S2)
            Phi[i, j] = (1.0 if i == j else 0.0) + Tp * A[i, j] * Sj / Si  # I + T_p df/dx
        Gam[i] = Tp * B[i] * W[W_TAUREF] / Si  # T_p df/dtau
        Phi[IY + i, i] = 1.0  # y_{j+1} = x_j, (28a)
    Gam[IZ] = 1.0  # z_{j+1} = tau_j, (28b)


class StageWeights(NamedTuple):
    """The weights and limits of ``W`` that the stage cost (25)-(27) uses, as scalars."""

    R: float
    G_tau: float
    Q_xs: float
    ph_max: float
    G_ph: float
    Q_ph: float
    Q_ph_N: float
    np_min: float
    np_max: float
    G_np: float
    a_dnp: float
    """``n_ref / (T_p dn_ref)``: the rate ``(n_p,j - n_p,j-1) / T_p`` in units of dn_ref."""
    dnp_min: float
    dnp_max: float
    G_dnp: float
    vs_stages: float
    c_vs: float
    """``kappa_v x_ref / (T_p v_ref)``: the velocity ``(x_s,j - x_s,j-1) / T_p`` in units of
    v_ref, times the velocity gain kappa_v (1 without it, :func:`_velocity_gain`)."""
    vs_start: bool
    x_ref: float
    inv_v_ref: float
    G_vs: float


@kernel(inline="always")
def _velocity_gain(x_s, p_h, n_p, c_no, ES, P, W, a, xm, dx) -> None:
    """The velocity gain kappa_v of (26) (immhil's addition, docs/mpc.md), into ``W[W_VSG]``.

    The prediction's screw velocity is the quasi-stationary (9), whose split of the pump's
    flow between the screw and the oil's compression rests on the model's bulk moduli. With
    the oil 46 % softer in the model than in the plant (the Monte-Carlo run that set Tab.
    II's worst case) the model's velocity at the measured state was 18 % below the measured
    one all through a pressure step, and the screw ran 11 mm/s beyond v_s^d while the plan
    held (26). kappa_v is the ratio of the measured velocity ``v_s_hat`` (the estimator's
    low-pass) to the model's (9) at the measured state through the same low-pass, less
    :data:`VSG_DEADBAND`, adapted with the time constant ``W[W_VSG_T]`` while the model's
    velocity exceeds :data:`VSG_MIN_V` v_ref, and kept in ``[1, W[W_VSG_MAX]]``; (26) then
    bounds kappa_v times the predicted velocity. Nothing else of the OCP sees it.
    """
    xm[0] = x_s
    xm[1] = p_h
    xm[2] = n_p
    vm = reduced_rhs(xm, 0.0, c_no, P, dx)
    ES[E_VM] = a * ES[E_VM] + (1.0 - a) * vm
    vmf = ES[E_VM]
    if abs(vmf) > VSG_MIN_V * W[W_VREF]:
        ratio = ES[E_VS] / vmf - VSG_DEADBAND
        hi = W[W_VSG_MAX]
        ratio = 1.0 if ratio < 1.0 else (hi if ratio > hi else ratio)
        ES[E_GV] += (W[W_TS] / W[W_VSG_T]) * (ratio - ES[E_GV])
    W[W_VSG] = ES[E_GV]


@kernel(inline="always")
def _stage_weights(W: np.ndarray) -> StageWeights:
    """:class:`StageWeights` of the parameter vector ``W``."""
    Tp = W[W_TS] * W[W_NP]
    return StageWeights(
        W[W_R], W[W_GTAU], W[W_QXS], W[W_PHMAX], W[W_GPH], W[W_QPH], W[W_QPHN], W[W_NPMIN],
        W[W_NPMAX], W[W_GNP], W[W_NREF] / (Tp * W[W_DNREF]), W[W_DNPMIN], W[W_DNPMAX],
        W[W_GDNP], W[W_VS_STAGES], W[W_VSG] * W[W_XREF] / (Tp * W[W_VREF]), W[W_VS_START] > 0.5,
        W[W_XREF], 1.0 / W[W_VREF], W[W_GVS],
    )  # fmt: skip


@kernel(inline="always")
def _stage(
    j: int,
    N: int,
    phase: int,
    S: np.ndarray,
    taut: float,
    xdbar: float,
    pd: float,
    w: StageWeights,
    vx: np.ndarray,
    vv: np.ndarray,
    g: np.ndarray,
    Om: np.ndarray,
    b: np.ndarray,
    hm: int,
):
    """Cost ``J_j`` of (25) / (27) and its derivatives (35) at ``(s_j, tau_j)``, ``s_j = S[j]``.

    Writes ``g[j]`` (7,), ``Om[j]`` (7, 7), ``b[j]`` (7,) of the (N+1)-stage arrays and returns
    ``(J_j, d_j, R_j, active)``; ``w`` holds the weights and limits of ``W`` the stage needs
    (:func:`_stage_weights`, read once per evaluation: loads from ``W`` in the stage loop are
    repeated after every store, since the compiler cannot exclude aliasing). The arrays are
    indexed in place, not sliced: a row view costs more than the arithmetic of a stage.
    Stage 0 is Remark 3 (only the smoothness and torque terms; ``g_0 = Om_0 = 0`` by
    Remark 5); stage N has no input (``b_N = d_N = R_N = 0``, Remark 5).

    ``hm`` < 0: the derivatives of the penalties (23), (26) are their own. ``hm`` >= 0, a mask
    of ``ACTIVE_*`` bits: they are those of the penalties' pieces of the active set ``hm``
    instead, extended over the kinks (the line search's active-set correction, see
    :func:`_penalty`); the cost and the returned ``active`` stay the point's own.
    """
    for i in range(NS):
        g[j, i] = 0.0
        b[j, i] = 0.0
    # Om has a fixed sparsity pattern (below); entries outside it stay zero from the
    # buffer's initialisation, so only the pattern is reset
    Om[j, 0, 0] = 0.0
    Om[j, 1, 1] = 0.0
    Om[j, 2, 2] = 0.0
    Om[j, 2, IY + 2] = 0.0
    Om[j, IY + 2, 2] = 0.0
    Om[j, IY + 2, IY + 2] = 0.0
    Om[j, 0, IY] = 0.0
    Om[j, IY, 0] = 0.0
    Om[j, IY, IY] = 0.0
    Om[j, IZ, IZ] = 0.0
    J = 0.0
    d = 0.0
    R = 0.0
    active = 0
    if j < N:
        # 1/2 R_tau (tau_j - tau_{j-1})^2, tau_{j-1} = z_j (28b); Remark 3 at j = 0
        Rw = w.R
        e = taut - S[j, IZ]
        J += 0.5 * Rw * e * e
        d += Rw * e
        R += Rw
        if j > 0:
            g[j, IZ] += -Rw * e
            Om[j, IZ, IZ] += Rw
            b[j, IZ] += -Rw
        # P_tau(tau_j), type (23)
        v, d1, d2, out = _penalty(taut, -1.0, 1.0, w.G_tau, hm, ACTIVE_TAU)
        if out:
            active |= ACTIVE_TAU
        J += v
        d += d1
        R += d2
    if j == 0:
        return J, d, R, active

    if phase == PHASE_FILL:
        # 1/2 Q_xs (xbar_s^d - x_s)^2, (25)
        e = S[j, 0] - xdbar
        J += 0.5 * w.Q_xs * e * e
        g[j, 0] += w.Q_xs * e
        Om[j, 0, 0] += w.Q_xs
        # P_ph(p_h), upper limit p_h^max during filling
        v, d1, d2, out = _penalty(S[j, 1], -1e30, w.ph_max, w.G_ph, hm, ACTIVE_PH)
        if out:
            active |= ACTIVE_PH
        J += v
        g[j, 1] += d1
        Om[j, 1, 1] += d2
    else:
        # 1/2 Q_ph,j (p_h^d - p_h)^2, (27)
        Q = w.Q_ph_N if j == N else w.Q_ph
        e = S[j, 1] - pd
        J += 0.5 * Q * e * e
        g[j, 1] += Q * e
        Om[j, 1, 1] += Q
    # P_np(n_p), (23)
    v, d1, d2, out = _penalty(S[j, 2], w.np_min, w.np_max, w.G_np, hm, ACTIVE_NP)
    if out:
        active |= ACTIVE_NP
    J += v
    g[j, 2] += d1
    Om[j, 2, 2] += d2
    # P_dnp((n_p,j - n_p,j-1) / T_p), n_p,j-1 = y_j (28a)
    a = w.a_dnp
    u = (S[j, 2] - S[j, IY + 2]) * a
    v, d1, d2, out = _penalty(u, w.dnp_min, w.dnp_max, w.G_dnp, hm, ACTIVE_DNP)
    if out:
        active |= ACTIVE_DNP
    J += v
    g[j, 2] += d1 * a
    g[j, IY + 2] -= d1 * a
    Om[j, 2, 2] += d2 * a * a
    Om[j, 2, IY + 2] -= d2 * a * a
    Om[j, IY + 2, 2] -= d2 * a * a
    Om[j, IY + 2, IY + 2] += d2 * a * a
    # P_vs,j((x_s,j - x_s,j-1) / T_p), one-sided, (26); time-varying weight Gamma_vs,j
    if j <= w.vs_stages:
        c = w.c_vs
        # v_s^d at the stage start x_s,j-1 (= y_j, where the Euler step (22) evaluates the
        # velocity) or at x_s,j as printed; see config.VelocityBoundPoint
        start = w.vs_start
        vd, slope = _interp_slope((S[j, IY] if start else S[j, 0]) * w.x_ref, vx, vv)
        r = (S[j, 0] - S[j, IY]) * c - vd * w.inv_v_ref
        curved = r < 0.0 if hm < 0 else (hm & ACTIVE_VS) != 0
        G = w.G_vs
        sl = slope * w.x_ref * w.inv_v_ref  # d(v_s^d / v_ref) / d(x~)
        a0 = c if start else c - sl  # dr / dx~_j
        a1 = -c - sl if start else -c  # dr / dy~_j
        if r < 0.0:
            active |= ACTIVE_VS
            J += G * r * r
        if curved:  # the gradient of the selected piece (hm >= 0: extended over the kink)
            g[j, 0] += 2.0 * G * r * a0
            g[j, IY] += 2.0 * G * r * a1
            Om[j, 0, 0] += 2.0 * G * a0 * a0
            Om[j, 0, IY] += 2.0 * G * a0 * a1
            Om[j, IY, 0] += 2.0 * G * a0 * a1
            Om[j, IY, IY] += 2.0 * G * a1 * a1
    return J, d, R, active


@kernel(inline="always")
def _rollout(
    x0: np.ndarray,
    z0: float,
    T: np.ndarray,
    c_no: float,
    P: np.ndarray,
    W: np.ndarray,
    S: np.ndarray,
    xn: np.ndarray,
    tmp: np.ndarray,
    dx: np.ndarray,
) -> None:
    """``s_0 = [x0, 0, z0]``, ``s_{j+1} = [F(x_j, tau_j), x_j, tau_j]`` of (22), (28) into S."""
    N = T.shape[0]
    h = W[W_TS] * W[W_NP]
    for i in range(NS):
        S[0, i] = 0.0
    for i in range(NX):
        S[0, i] = x0[i]
    S[0, IZ] = z0
    for j in range(N):
        _model_step(S[j, :NX], T[j], c_no, P, W, h, xn, tmp, dx)
        for i in range(NX):
            S[j + 1, i] = xn[i]
            S[j + 1, IY + i] = S[j, i]
        S[j + 1, IZ] = T[j]


@kernel(inline="always")
def _defects(
    S: np.ndarray,
    T: np.ndarray,
    c_no: float,
    P: np.ndarray,
    W: np.ndarray,
    C: np.ndarray,
    xn: np.ndarray,
    tmp: np.ndarray,
    dx: np.ndarray,
) -> None:
    """``c_{j+1} = s_{j+1} - [F(x_j, tau_j), x_j, tau_j]`` of (31)-(33), into ``C``."""
    N = T.shape[0]
    h = W[W_TS] * W[W_NP]
    for j in range(N):
        _model_step(S[j, :NX], T[j], c_no, P, W, h, xn, tmp, dx)
        for i in range(NX):
            C[j + 1, i] = S[j + 1, i] - xn[i]
            C[j + 1, IY + i] = S[j + 1, IY + i] - S[j, i]
        C[j + 1, IZ] = S[j + 1, IZ] - T[j]


@kernel(llvm_inline=True)
def _stage_data(
    N: int,
    phase: int,
    S: np.ndarray,
    T: np.ndarray,
    XD: np.ndarray,
    PD: np.ndarray,
    W: np.ndarray,
    vx: np.ndarray,
    vv: np.ndarray,
    g: np.ndarray,
    Om: np.ndarray,
    b: np.ndarray,
    R: np.ndarray,
    d: np.ndarray,
    HM: np.ndarray,
    act: np.ndarray,
):
    """Stage data (35) of the trajectory ``S``, ``T`` into ``g, Om, b, R, d``; returns
    ``(cost (24a), active-constraint bit mask)``.

    ``HM`` (N+1,) or empty: the active set per stage whose penalty pieces the derivatives
    take (``hm`` of :func:`_stage`; empty: each stage's own). ``act`` (N+1,) or empty:
    output, each stage's own active set.
    """
    cost = 0.0
    active = 0
    masked = HM.shape[0] > 0
    record = act.shape[0] > 0
    w = _stage_weights(W)
    for j in range(N + 1):
        tj = T[j] if j < N else 0.0
        hm = int(HM[j]) if masked else -1
        Jj, dj, Rj, aj = _stage(j, N, phase, S, tj, XD[j], PD[j], w, vx, vv, g, Om, b, hm)
        d[j] = dj
        R[j] = Rj
        cost += Jj
        active |= aj
        if record:
            act[j] = aj
    return cost, active


@kernel
def evaluate(
    x0: np.ndarray,
    z0: float,
    T: np.ndarray,
    c_no: float,
    phase: int,
    XD: np.ndarray,
    PD: np.ndarray,
    P: np.ndarray,
    W: np.ndarray,
    vx: np.ndarray,
    vv: np.ndarray,
    S: np.ndarray,
    g: np.ndarray,
    Om: np.ndarray,
    b: np.ndarray,
    R: np.ndarray,
    d: np.ndarray,
    tmp: np.ndarray,
):
    """Roll ``T`` out from ``x0`` by (22) into ``S`` and evaluate its stage data (35);
    returns ``(cost, active)`` as :func:`_stage_data`."""
    none = np.empty(0)
    return _evaluate(x0, z0, T, c_no, phase, XD, PD, P, W, vx, vv, S, g, Om, b, R, d, tmp, none,
                     none)  # fmt: skip


@kernel(inline="always")
def _evaluate(x0, z0, T, c_no, phase, XD, PD, P, W, vx, vv, S, g, Om, b, R, d, tmp, HM, act):
    """:func:`evaluate` with the Hessian mask ``HM`` and the record ``act`` of
    :func:`_stage_data`."""
    _rollout(x0, z0, T, c_no, P, W, S, tmp[0], tmp[1], tmp[2])
    return _stage_data(T.shape[0], phase, S, T, XD, PD, W, vx, vv, g, Om, b, R, d, HM, act)


@kernel(inline="always")
def _ocp_solve(
    x0, z0, T, c_no, phase, XD, PD, P, W, vx, vv, S, Phi, Gam, Om, g, b, R, d, C, ds, dtau, Pm,
    pv, K, kv, tmp, aux, info, scheme: int,
) -> None:  # fmt: skip
    """:func:`ocp_solve` with the iteration ``scheme`` (``SCHEME_PAPER`` or
    ``SCHEME_LINE_SEARCH``): a constant in the kernels of :func:`mpc_core`, so that numba
    prunes the other iteration and compiles only the one the controller runs."""
    N = T.shape[0]
    t3 = tmp[1]
    B3 = tmp[4]
    A3 = tmp[5:8]
    # 0) initialisation: the frozen linearisation at (x_0, tau_0), App. B step 0
    _linearise(x0, T[0], c_no, P, W, Phi[0], Gam[0], t3, A3, B3)
    for j in range(1, N):
        for i in range(NS):
            Gam[j, i] = Gam[0, i]
            for m in range(NS):
                Phi[j, i, m] = Phi[0, i, m]
    # 1) forward integration with the warm start: a consistent trajectory (c = 0)
    _rollout(x0, z0, T, c_no, P, W, S, tmp[0], t3, tmp[2])
    if scheme == SCHEME_LINE_SEARCH:
        _iterate_line_search(x0, z0, T, c_no, phase, XD, PD, P, W, vx, vv, S, Phi, Gam, Om, g,
                             b, R, d, C, ds, dtau, Pm, pv, K, kv, tmp, aux, info)  # fmt: skip
    else:
        _iterate_paper(T, c_no, phase, XD, PD, P, W, vx, vv, S, Phi, Gam, Om, g, b, R, d, C,
                       ds, dtau, Pm, pv, K, kv, tmp, info)  # fmt: skip


@kernel
def ocp_solve(
    x0: np.ndarray,
    z0: float,
    T: np.ndarray,
    c_no: float,
    phase: int,
    XD: np.ndarray,
    PD: np.ndarray,
    P: np.ndarray,
    W: np.ndarray,
    vx: np.ndarray,
    vv: np.ndarray,
    S: np.ndarray,
    Phi: np.ndarray,
    Gam: np.ndarray,
    Om: np.ndarray,
    g: np.ndarray,
    b: np.ndarray,
    R: np.ndarray,
    d: np.ndarray,
    C: np.ndarray,
    ds: np.ndarray,
    dtau: np.ndarray,
    Pm: np.ndarray,
    pv: np.ndarray,
    K: np.ndarray,
    kv: np.ndarray,
    tmp: np.ndarray,
    aux: np.ndarray,
    info: np.ndarray,
) -> None:
    """Solve the OCP (24) from ``x0`` (normalised, (3,)) by App. B; in place on ``T``, ``S``.

    ``W[W_SCHEME]`` selects the iteration: :func:`_iterate_paper` (App. B as printed) or
    :func:`_iterate_line_search` (immhil's globalised scheme); at run time here, so both are
    compiled (the controller's :func:`mpc_core` compiles only its own).

    Parameters
    ----------
    x0 : (3,)
        ``x_{0|k} = x_hat_{k+N_td}``, normalised.
    z0
        ``z_{0|k} = tau~*_{0|k-N_p}`` (Remark 5).
    T : (N,)
        Warm start ``tau~_{j|k}``; overwritten with the solution.
    c_no
        ``c_no_hat_k`` [SI], constant over the horizon.
    phase
        ``PHASE_FILL`` or ``PHASE_PACK``.
    XD, PD : (N+1,)
        ``xbar_s^d`` / x_ref and ``p_h^d`` / p_ref at the stages.
    S : (N+1, 7)
        Output: the optimal augmented trajectory.
    Phi, Gam, Om, g, b, R, d, C, ds, dtau, Pm, pv, K, kv
        Riccati data and work arrays (see :func:`immhil.control.riccati.riccati_solve`).
    tmp : (8, 3) scratch (row 3 is not touched); ``aux`` : (:func:`aux_size`,) scratch;
    ``info`` : (N_INFO,) output.
    """
    _ocp_solve(x0, z0, T, c_no, phase, XD, PD, P, W, vx, vv, S, Phi, Gam, Om, g, b, R, d, C,
               ds, dtau, Pm, pv, K, kv, tmp, aux, info, W[W_SCHEME])  # fmt: skip


@kernel(inline="always")
def _report(info, it, converged, cost, active, status, max_dt, evals=0) -> None:
    """The iteration's figures into ``info`` (F_ITER ... F_DTAU, F_EVALS)."""
    info[F_EVALS] = evals
    info[F_ITER] = it
    info[F_CONVERGED] = converged
    info[F_COST] = cost
    info[F_ACTIVE] = active
    info[F_STATUS] = status
    info[F_DTAU] = max_dt


@kernel
def _iterate_paper(
    T, c_no, phase, XD, PD, P, W, vx, vv, S, Phi, Gam, Om, g, b, R, d, C, ds, dtau, Pm, pv, K,
    kv, tmp, info,
) -> None:  # fmt: skip
    """App. B steps 2-5 as printed, from the rollout in ``S``: the QP (36) with the frozen
    (or exact, after the first iteration) linearisation, eigenvalue scaling ``r`` in the
    backward pass only, full steps on inputs and states, ``max |dtau| <= dtau_max`` or N_it."""
    N = T.shape[0]
    r_eig = W[W_REIG]
    xn = tmp[0]
    t3 = tmp[1]
    dx = tmp[2]
    B3 = tmp[4]
    A3 = tmp[5:8]
    exact = W[W_EXACT] > 0.5
    n_it = int(W[W_NIT])
    cost = 0.0
    active = 0
    it = 0
    converged = 0.0
    status = RICCATI_OK
    max_dt = 0.0
    while it < n_it:
        it += 1
        # 2) stage data (35) and defects (31)-(33)
        none = tmp[0, :0]
        cost, active = _stage_data(N, phase, S, T, XD, PD, W, vx, vv, g, Om, b, R, d, none, none)
        for i in range(NS):
            C[0, i] = 0.0
        _defects(S, T, c_no, P, W, C, xn, t3, dx)
        if exact and it > 1:
            for j in range(N):
                _linearise(S[j, :NX], T[j], c_no, P, W, Phi[j], Gam[j], t3, A3, B3)
        # 3) backward and forward Riccati recursion
        status = riccati_solve_app(Phi, Gam, Om, g, b, R, d, C, r_eig, ds, dtau, Pm, pv, K, kv)
        if status != RICCATI_OK:
            break
        # 4) update of inputs and states
        max_dt = 0.0
        for j in range(N):
            T[j] += dtau[j]
            if abs(dtau[j]) > max_dt:
                max_dt = abs(dtau[j])
        for j in range(1, N + 1):
            for i in range(NS):
                S[j, i] += ds[j, i]
        # 5) termination
        if max_dt <= W[W_DTAU]:
            converged = 1.0
            break
    _report(info, it, converged, cost, active, status, max_dt)


@kernel(llvm_inline=True)
def _adjoint_step_data(N, S, T, c_no, P, W, exact, Phi, Gam, g, d, JA, JB, cached, lam, grad,
                       tmp):  # fmt: skip
    """Exact gradient of the single-shooting cost and the QP data of the model step.

    Backward sweep with the stage Jacobians (30) at the trajectory: ``lambda_N = g_N``,
    ``lambda_j = g_j + Phi_j^T lambda_{j+1}``, ``grad_j = d_j + Gam_j^T lambda_{j+1}``
    (dJ/dtau_j, into ``grad``). The model of the step is the frozen linearisation (App. B step
    0, already in ``Phi``, ``Gam``) or the exact one (written here). ``g_j``, ``d_j`` get the
    correction ``(Phi_j^e - Phi_j^m)^T lambda_{j+1}``, ``(Gam_j^e - Gam_j^m)^T lambda_{j+1}``,
    so that the model's adjoint equals the exact one: the QP's gradient in ``dtau`` is the
    exact gradient, and a zero step is a stationary point of the OCP itself, whatever the model.

    Only the ``x`` block of (33) depends on the point (``Phi = [[I + T_p A, 0, 0], [I, 0, 0],
    [0, 0, 0]]``, ``Gam = [T_p B, 0, 1]``, normalised as :func:`_linearise`), so only that block
    is computed (``JA[j]`` (3, 3), ``JB[j]`` (3,)) and corrected; the rest of
    ``Phi``, ``Gam`` keeps the pattern :func:`ocp_solve` wrote. ``cached``: ``JA``, ``JB``
    already hold the Jacobians of this trajectory (the line search's correction, from the
    iterate again), which are then not evaluated once more.
    """
    Tp = W[W_TS] * W[W_NP]
    A3 = tmp[5:8]
    B3 = tmp[4]
    xs = tmp[1]
    for i in range(NS):
        lam[N, i] = g[N, i]
    for j in range(N - 1, -1, -1):
        if not cached:
            xs[0] = S[j, 0] * W[W_XREF]
            xs[1] = S[j, 1] * W[W_PREF]
            xs[2] = S[j, 2] * W[W_NREF]
            reduced_jacobian(xs, T[j] * W[W_TAUREF], c_no, P, A3, B3)
            for i in range(NX):
                Si = W[W_XREF + i]  # x_ref, p_ref, n_ref are consecutive in W
                JB[j, i] = Tp * B3[i] * W[W_TAUREF] / Si
                for m in range(NX):
                    JA[j, i, m] = (1.0 if i == m else 0.0) + Tp * A3[i, m] * W[W_XREF + m] / Si
        if exact:
            for i in range(NX):
                Gam[j, i] = JB[j, i]
                for m in range(NX):
                    Phi[j, i, m] = JA[j, i, m]
        ln = lam[j + 1]
        gr = d[j] + ln[IZ]
        dc = 0.0
        for m in range(NX):
            gr += JB[j, m] * ln[m]
            dc += (JB[j, m] - Gam[j, m]) * ln[m]
        grad[j] = gr
        d[j] += dc
        for i in range(NX):
            acc = ln[IY + i]  # y_{j+1} = x_j
            acm = ln[IY + i]
            for m in range(NX):
                acc += JA[j, m, i] * ln[m]
                acm += Phi[j, m, i] * ln[m]
            lam[j, i] = g[j, i] + acc
            g[j, i] += acc - acm
        for i in range(NX, NS):  # y_j, z_j do not enter the dynamics (zero columns)
            lam[j, i] = g[j, i]


@kernel(inline="always")
def _differ(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two per-stage active sets differ."""
    for j in range(a.shape[0]):  # noqa: SIM110 (numba compiles no generator in any())
        if a[j] != b[j]:
            return True
    return False


@kernel
def _corrected_step(
    x0, z0, T, T0, c_no, phase, XD, PD, P, W, vx, vv, S, Phi, Gam, Om, g, b, R, d, C, ds, dtau,
    Pm, pv, K, kv, tmp, exact, S0, JA, JB, lam, gm, grad, hm, act,
):  # fmt: skip
    """The line search's active-set correction: the step from the iterate ``T0`` again, with
    the penalties' derivatives of the active set ``hm`` (the penalties active at the iterate
    or at a failed full trial) instead of the iterate's own; returns ``(ok, slope, step)``,
    ``ok`` when it is a descent direction.

    A full Gauss-Newton step that fails Armijo by orders of magnitude has, as measured on the
    closed loop, crossed kinks of the penalties (23), (26) the model at the iterate does not
    see: the optimum rides a bound, the iterate lies just inside it, the model has neither
    the penalty's curvature nor its pull, and the step lands deep beyond the bound. The
    model of the trial's active set takes each penalty's quadratic piece on the trial's side
    of its bound, extended over the kink (:func:`_penalty`), as a semismooth Newton step
    chooses its generalised derivative; the cost and the gradient of Armijo's test stay the
    exact ones (``grad``), and the step counts only if it descends along them. Measured on
    the form-injection cycle: 3.10 -> 2.64 rollouts per step, their p99 14 -> 11 (docs/mpc.md).
    The penalties active at the iterate keep their pieces too (the union of both sets): with
    the trial's set alone, a penalty the trial had left lost its pull in the model, the
    corrected step was often no descent direction, and the line search halved a full step
    down to 1/256 (236 halvings in the cycle, 117 with the union; docs/mpc.md).
    """
    N = T.shape[0]
    for j in range(N):
        T[j] = T0[j]
    # the iterate's rollout (S0) and Jacobians (JA, JB) are known: only the stage data anew
    for j in range(N + 1):
        for i in range(NS):
            S[j, i] = S0[j, i]
    _stage_data(N, phase, S, T, XD, PD, W, vx, vv, g, Om, b, R, d, hm, act)
    _adjoint_step_data(N, S, T, c_no, P, W, exact, Phi, Gam, g, d, JA, JB, True, lam, gm, tmp)
    status = riccati_solve_augmented(Phi, Gam, Om, g, b, R, d, C, 1.0, ds, dtau, Pm, pv, K, kv)
    slope = 0.0  # along the exact gradient, as Armijo's test
    step = 0.0
    for j in range(N):
        slope += grad[j] * dtau[j]
        if abs(dtau[j]) > step:
            step = abs(dtau[j])
    return status == RICCATI_OK and slope < 0.0, slope, step


@kernel(llvm_inline=True)
def _iterate_line_search(
    x0, z0, T, c_no, phase, XD, PD, P, W, vx, vv, S, Phi, Gam, Om, g, b, R, d, C, ds, dtau, Pm,
    pv, K, kv, tmp, aux, info,
) -> None:  # fmt: skip
    """immhil's globalised iteration: Gauss-Newton steps on the single-shooting cost with the
    exact gradient, the Hessian of the chosen linearisation, and an Armijo line search.

    Every iterate is a rollout of (22) (defects 0). The step is the Riccati solution of the QP
    (36) with the model ``(Phi_j, Gam_j)`` (frozen at the first stage as App. B step 0, or
    exact along the trajectory), the same model in the backward and the forward pass and
    ``r = 1``, with the gradient corrected to the exact one (:func:`_adjoint_step_data`). The
    QP's Hessian is the Gauss-Newton one of the model (positive definite: ``R_tau`` chains
    every ``tau_j`` to ``z_0``), so the step is a descent direction of the cost. Since the
    gradient is exact, the fixed point is a stationary point of the OCP (24) in either
    Jacobian mode; the mode only changes how fast the iteration gets there. The frozen model
    serves the first iteration of a sample, the exact linearisation the others (the frozen
    one alone converges linearly at best).

    Why ``r`` is not used here: in App. B it makes the feedback law of the forward pass
    stabilising on the unscaled dynamics; here the forward pass is the QP's own and the line
    search globalises, and a scaled model only worsens the Hessian (more iterations to 1e-10
    with r = 0.95 than with r = 1 on the same OCPs: docs/mpc.md, "Two iteration schemes").

    Line search: from the full step, on the trial projected onto ``|tau~| <= 1`` (beyond it
    ``P_tau`` with ``Gamma_tau = 1e5`` dominates, and a step that does not yet see the penalty
    lands deep in it), accepting the first length with the decrease
    ``ARMIJO_C grad^T (T_trial - T)`` (Armijo along the projection arc). A failed full step
    whose trial has another active set of the penalties than the model is first replaced by
    the step of a larger active set (:func:`_corrected_step`, up to :data:`CORRECTIONS`
    times), then halved. The first correction adds only the trial's penalties of the kinds
    that are active at the iterate somewhere on the horizon (the iterate rides the pressure
    limit at stages 1-3, the trial exceeds it at stages 4-6 too); the others, or the first if
    that adds nothing, take the union of the iterate's and the trial's sets. Measured on the
    form-injection cycle: with the union first, the penalties a long full step crossed on its
    way (the speed and its rate, at the last stages) pulled the corrected step to 4-6 times
    the torque range, its trial failed and the step was halved down to 1/256 (117 halvings
    in the cycle, 44 steps with 7 or more rollouts); kind first: 7 halvings, 24 such steps,
    the gap to the optimum unchanged (docs/mpc.md). Terminates when the full step moves no
    input by more than ``dtau_max``, or when a short full step's decrease was predicted by the
    quadratic model to within ``W[W_DECREASE]`` (default :data:`DECREASE_RTOL`) of the cost
    (the iterate is then the model's minimiser and the model holds around it), or when no
    length decreases the cost (the last iterate, the best one, is kept), or after N_it
    iterations.
    """
    N = T.shape[0]
    n1 = N + 1
    exact = W[W_EXACT] > 0.5
    S0, JA, JB, lam, grad, T0, act, act_t, gm, dt0, hm = aux_views(aux, N)  # AUX
    none = aux[:0]
    for j in range(n1):
        for i in range(NS):
            C[j, i] = 0.0
    cost, active = _stage_data(N, phase, S, T, XD, PD, W, vx, vv, g, Om, b, R, d, none, act)
    n_it = int(W[W_NIT])
    it = 0
    converged = 0.0
    status = RICCATI_OK
    max_dt = 0.0
    evals = 0
    while it < n_it:
        it += 1
        _adjoint_step_data(N, S, T, c_no, P, W, exact, Phi, Gam, g, d, JA, JB, False, lam, grad,
                           tmp)  # fmt: skip
        status = riccati_solve_augmented(Phi, Gam, Om, g, b, R, d, C, 1.0, ds, dtau, Pm, pv, K, kv)
        if status != RICCATI_OK:
            break
        slope = 0.0
        step = 0.0
        for j in range(N):
            slope += grad[j] * dtau[j]
            T0[j] = T[j]
            if abs(dtau[j]) > step:
                step = abs(dtau[j])
        for j in range(n1):
            for i in range(NS):
                S0[j, i] = S[j, i]
        inside = True  # the converged step leaves every input inside |tau~| <= 1
        for j in range(N):
            if abs(T[j] + dtau[j]) > 1.0:
                inside = False
        if step <= W[W_DTAU] and inside:
            # converged: the step, below the tolerance, is applied as App. B step 4 applies
            # it, inputs and states by the QP's increments, without a line search (no
            # rollout: the linearised states are off the rollout's by O(step^2), ~1e-8); the
            # cost reported is the model's prediction, cost + grad^T dtau / 2 at its minimiser.
            # Saves a rollout with its stage data in every converged step (docs/mpc.md). A
            # step onto the torque box takes the trial below (projected, rolled out)
            for j in range(N):
                T[j] += dtau[j]
            for j in range(1, n1):
                for i in range(NS):
                    S[j, i] += ds[j, i]
            cost += 0.5 * slope
            max_dt = step
            converged = 1.0
            break
        a = 1.0
        accepted = False
        corrected = 0
        halvings = 0
        kinds = 0  # the kinds of penalties active at the iterate, at any stage
        for j in range(n1):
            hm[j] = act[j]
            kinds |= int(act[j])
        floor = 1e-13 * abs(cost)  # changes below the round-off of the cost
        while True:
            # the trial projected on the torque box |tau~| <= 1: beyond it P_tau (Gamma_tau
            # = 1e5) dominates the cost, and a Gauss-Newton step that does not yet see the
            # penalty lands deep in it; Armijo along the projection arc (Bertsekas)
            dec = 0.0
            for j in range(N):
                tj = T0[j] + a * dtau[j]
                tj = 1.0 if tj > 1.0 else (-1.0 if tj < -1.0 else tj)
                T[j] = tj
                dec += grad[j] * (tj - T0[j])
            c_t, a_t = _evaluate(x0, z0, T, c_no, phase, XD, PD, P, W, vx, vv, S, g, Om, b, R,
                                 d, tmp, none, act_t)  # fmt: skip
            evals += 1
            if c_t <= cost + ARMIJO_C * min(dec, 0.0) + floor:
                accepted = True
                break
            if a == 1.0 and corrected < CORRECTIONS and _differ(hm, act_t):
                # the full step crossed kinks of the penalties: the step again with the
                # penalties active at the iterate or the trial (_corrected_step), the last
                # direction kept as fallback
                corrected += 1
                slope0 = slope
                step0 = step
                for j in range(N):
                    dt0[j] = dtau[j]
                # the first correction adds only the penalties of the kinds already active at
                # the iterate (a bound it rides, reached at further stages); the next ones,
                # or the first if that adds none, the union of both sets (docs/mpc.md)
                grew = False
                if corrected == 1:
                    for j in range(n1):
                        hj = int(act[j]) | (int(act_t[j]) & kinds)
                        grew = grew or hj != int(act[j])
                        hm[j] = hj
                if not grew:
                    for j in range(n1):
                        hm[j] = int(act[j]) | int(act_t[j])
                ok, slope, step = _corrected_step(x0, z0, T, T0, c_no, phase, XD, PD, P, W, vx,
                    vv, S, Phi, Gam, Om, g, b, R, d, C, ds, dtau, Pm, pv, K, kv, tmp, exact, S0,
                    JA, JB, lam, gm, grad, hm, act)  # fmt: skip
                evals += 1
                if ok:
                    continue
                # no descent direction (or no solution): the last direction, shortened
                slope = slope0
                step = step0
                for j in range(N):
                    dtau[j] = dt0[j]
                corrected = CORRECTIONS
            halvings += 1
            if halvings >= ARMIJO_TRIALS:
                break
            a *= 0.5
        if not accepted:  # back to the last iterate, the best one
            for j in range(N):
                T[j] = T0[j]
            cost, active = _evaluate(x0, z0, T, c_no, phase, XD, PD, P, W, vx, vv, S, g, Om, b,
                                     R, d, tmp, none, act)  # fmt: skip
            evals += 1
            max_dt = 0.0
            converged = 1.0 if step <= W[W_DTAU] else 0.0
            break
        # termination, judged on the full step (a shortened one says the model was poor,
        # not that the optimum is near): the step is below dtau_max, or a short full step
        # (<= SHORT_STEP dtau_max) of the exact Gauss-Newton model, uncorrected, whose
        # decrease (-grad^T dtau / 2 at the model's minimiser) the model predicted to within
        # DECREASE_RTOL of the cost: the new iterate is the model's minimiser and the model
        # is right around it. Without the bound on the step the test ended steps of 6e-3
        # whose prediction matched by chance, 0.66 Nm off the optimum in tau_0 (docs/mpc.md)
        model_err = abs(c_t - cost - 0.5 * slope)
        done = step <= W[W_DTAU] or (
            exact
            and a == 1.0
            and corrected == 0
            and step <= SHORT_STEP * W[W_DTAU]
            and model_err <= W[W_DECREASE] * cost
        )
        cost = c_t
        active = a_t
        for j in range(n1):
            act[j] = act_t[j]
        max_dt = a * step
        # the frozen model serves the first iteration only, from there on the exact
        # linearisation: a frozen model alone converges linearly and crawls at the kinks of
        # the penalties (2000 iterations without convergence from a standing start), and
        # with it serving while full steps were accepted, 0.5 % of the cycle's steps still
        # ended at N_it 1e-3 above the optimum (tau0 up to 1.57 Nm off, docs/mpc.md)
        exact = True
        if done:
            converged = 1.0
            break
    _report(info, it, converged, cost, active, status, max_dt, evals)


@kernel
def ocp_cost(
    x0: np.ndarray,
    z0: float,
    T: np.ndarray,
    c_no: float,
    phase: int,
    XD: np.ndarray,
    PD: np.ndarray,
    P: np.ndarray,
    W: np.ndarray,
    vx: np.ndarray,
    vv: np.ndarray,
    S: np.ndarray,
    g: np.ndarray,
    Om: np.ndarray,
    b: np.ndarray,
    tmp: np.ndarray,
) -> float:
    """Cost (24a) of the input sequence ``T`` (normalised) by forward integration of (22).

    Writes the trajectory into ``S`` (N+1, 7); ``g``, ``Om``, ``b`` are scratch.
    """
    N = T.shape[0]
    R = np.empty(N + 1)  # off the hot path: scratch allocated here
    d = np.empty(N + 1)
    cost, _ = evaluate(x0, z0, T, c_no, phase, XD, PD, P, W, vx, vv, S, g, Om, b, R, d, tmp)
    return cost


@kernel(inline="always")
def delay_compensation(
    x_s: float,
    p_h: float,
    c_no: float,
    NPH: np.ndarray,
    P: np.ndarray,
    T_s: float,
    out: np.ndarray,
    tmp: np.ndarray,
    dx: np.ndarray,
) -> None:
    """Eq. (21): ``z = [x_s, p_h]`` over ``N_td`` Euler steps of ``T_s`` with the sent setpoints.

    ``NPH`` holds ``n_p,k-N_td^d .. n_p,k-1^d`` (oldest first) [rev/s]. Writes
    ``x_hat_{k+N_td} = [x_s, p_h, n_p,k-1^d]`` (SI) into ``out``.
    """
    tmp[0] = x_s
    tmp[1] = p_h
    n_td = NPH.shape[0]
    for i in range(n_td):
        tmp[2] = NPH[i]
        reduced_rhs(tmp, 0.0, c_no, P, dx)  # tau_el does not enter dx_s, dp_h
        tmp[0] += T_s * dx[0]
        tmp[1] += T_s * dx[1]
    out[0] = tmp[0]
    out[1] = tmp[1]
    out[2] = NPH[n_td - 1] if n_td > 0 else tmp[2]


# -- the flat buffers of mpc_core -------------------------------------------------------------
# Each buffer's layout is one table (immhil.control.layout): the offsets, the lengths and the
# views functions below are derived from it, never written out by hand.

AUX = FlatLayout(
    "aux_views",
    ("N",),
    (
        ("S0", ("N + 1", NS)),  # the line search's iterate: its rollout
        ("JA", ("N", NX, NX)),  # its Jacobians (30) per stage
        ("JB", ("N", NX)),
        ("lam", ("N + 1", NS)),  # the adjoints
        ("grad", ("N",)),  # the exact gradient
        ("T0", ("N",)),  # the iterate's inputs
        ("act", ("N + 1",)),  # the iterate's active set per stage
        ("act_t", ("N + 1",)),  # the last trial's
        ("gm", ("N",)),  # the corrected model's gradient (scratch)
        ("dt0", ("N",)),  # the uncorrected step
        ("hm", ("N + 1",)),  # the active set of the last corrected model
    ),
)
"""The work vector ``aux`` of :func:`ocp_solve`: the arrays of :func:`_iterate_line_search`."""

WORK = FlatLayout(
    "work_views",
    ("N",),
    (
        ("S", ("N + 1", NS)),
        ("XD", ("N + 1",)),
        ("PD", ("N + 1",)),
        ("Phi", ("N", NS, NS)),
        ("Gam", ("N", NS)),
        ("Om", ("N + 1", NS, NS)),
        ("g", ("N + 1", NS)),
        ("b", ("N + 1", NS)),
        ("R", ("N + 1",)),
        ("d", ("N + 1",)),
        ("C", ("N + 1", NS)),
        ("ds", ("N + 1", NS)),
        ("dtau", ("N",)),
        ("Pm", ("N + 1", NS, NS)),
        ("pv", ("N + 1", NS)),
        ("K", ("N", NS)),
        ("kv", ("N",)),
        ("tmp", (8, 3)),
        ("aux", AUX),
    ),
)
"""The OCP's arrays with the shapes of :func:`ocp_solve`. One buffer keeps the per-cycle call
into numba short."""

STATE = FlatLayout(
    "state_views",
    ("N", "Np", "Ntd"),
    (
        ("T", ("N",)),  # warm start tau~_{j|k}
        ("ZH", ("Np",)),  # tau~*_0 of the last N_p samples (Remark 5)
        ("NPH", ("Ntd",)),  # n_p^d sent in the last N_td samples
    ),
)
"""The controller state of :func:`mpc_core`."""

MEMORY = FlatLayout(
    "memory_views",
    ("N", "Np", "Ntd"),
    (
        ("ES", (N_EST_STATE,)),  # the load estimator's state (immhil.control.estimator)
        ("info", (N_INFO,)),  # the step's report (F_*)
        ("SB", STATE),
        ("WB", WORK),
    ),
)
"""The controller's memory ``MB``: everything :func:`mpc_core` writes."""

CONST = FlatLayout(
    "const_views",
    (),
    (
        ("P", (N_PARAMS,)),  # machine (immhil.plant.model.pack_machine)
        ("W", (N_W,)),  # weights, limits, references (W_*)
        ("EG", (N_EST_GAINS,)),  # the load estimator's gains
        ("RB", REST),  # the references of refs_buffer (their sizes in its head)
    ),
)
"""The controller's constants ``CB``: everything :func:`mpc_core` only reads."""

aux_views = AUX.views_function(__name__, "``aux`` (:data:`AUX`)")
aux_size = AUX.size_function("aux_size", __name__, "Length of ``aux`` (:data:`AUX`).")
work_views = WORK.views_function(__name__, "the work buffer ``WB`` (:data:`WORK`)")
work_size = WORK.size_function("work_size", __name__, "Length of ``WB`` (:data:`WORK`).")
state_views = STATE.views_function(__name__, "the controller state ``SB`` (:data:`STATE`)")
memory_views = MEMORY.views_function(__name__, "the controller's memory ``MB`` (:data:`MEMORY`)")
memory_size = MEMORY.size_function("memory_size", __name__, "Length of ``MB`` (:data:`MEMORY`).")
const_views = CONST.views_function(__name__, "the constants ``CB`` (:data:`CONST`)")


def const_buffer(P: np.ndarray, W: np.ndarray, EG: np.ndarray, RB: np.ndarray) -> np.ndarray:
    """The controller's constants in one flat buffer (:data:`CONST`): machine ``P``, weights
    ``W``, the load estimator's gains ``EG`` and the references ``RB`` (:func:`refs_buffer`)."""
    return CONST.concatenate((P, W, EG, RB))


def refs_buffer(refs: References) -> np.ndarray:
    """One flat buffer of the references: sizes, ``v_s^d`` table, ``p_h^d`` table, x_s^d(t)."""
    head = np.array([refs.vx.size, refs.pt.size, refs.xd_table.size], dtype=np.float64)
    return np.concatenate([head, refs.vx, refs.vv, refs.pt, refs.pp, refs.xd_table])


@kernel(inline="always")
def refs_views(RB: np.ndarray):
    """``(vx, vv, pt, pp, XDT)`` as views of :func:`refs_buffer`."""
    nv = int(RB[0])
    npk = int(RB[1])
    nx = int(RB[2])
    o = 3
    vx = RB[o : o + nv]
    o += nv
    vv = RB[o : o + nv]
    o += nv
    pt = RB[o : o + npk]
    o += npk
    pp = RB[o : o + npk]
    o += npk
    return vx, vv, pt, pp, RB[o : o + nx]


@kernel(inline="always")
def warm_start(T, x0, z0, phase, W, S, K, Phi, Gam, info) -> None:
    """The warm start of sample k in ``T`` from the last sample's solution ``T``: shifted by
    ``T_s`` (1/N_p of a stage) and, with the line search, corrected by the tangential
    predictor; ``x0``, ``z0`` are this sample's initial state (normalised) and ``z_0``.

    The predictor is the last QP's feedback ``dtau_j = -K_j^T ds_j`` on the change of the
    initial state, ``ds_0 = [x0 - x_pred, 0, z0 - z_pred]``, propagated by that QP's model
    ``ds_{j+1} = Phi_j ds_j + Gam_j dtau_j`` (29), (36b), projected on ``|tau~| <= 1``.
    ``S``, ``K``, ``Phi``, ``Gam`` still hold the last sample's solution and its last QP;
    ``x_pred`` is that solution's state at ``t = T_s`` (interpolated on its first stage,
    where the shift puts this sample), ``z_pred`` its ``z_0``. It applies when the last
    sample solved the same phase's OCP (``info[F_PHASE]``) and converged with a sound QP
    (``info`` still holds its report), never with ``iteration: paper`` (App. B as printed).

    At a converged solution the Riccati gains are the first-order sensitivity of the
    optimal inputs to the initial state (active set fixed). The measurement noise and the
    model error move ``x_0`` from sample to sample, the shift and the references move the
    optimum less, so the line search starts nearer to it. Measured on the form-injection
    cycle: median first step 8.9e-3 -> 4.0e-3 in ``tau~`` (steps of 2 iterations),
    iterations 2.34 -> 2.22 mean with exact Jacobians, 2.91 -> 2.85 frozen, the gap to the
    optimum unchanged (docs/mpc.md). The line search converges to the OCP's optimum from any
    warm start; the predictor moves the start, not the fixed point.
    """
    N = T.shape[0]
    a = 1.0 / W[W_NP]
    predict = (
        W[W_SCHEME] == SCHEME_LINE_SEARCH
        and info[F_PHASE] == phase + 1.0
        and info[F_CONVERGED] > 0.5
        and info[F_STATUS] == RICCATI_OK
    )
    for j in range(N - 1):
        T[j] = T[j] + a * (T[j + 1] - T[j])
    if not predict:
        return
    e0 = x0[0] - (S[0, 0] + a * (S[1, 0] - S[0, 0]))
    e1 = x0[1] - (S[0, 1] + a * (S[1, 1] - S[0, 1]))
    e2 = x0[2] - (S[0, 2] + a * (S[1, 2] - S[0, 2]))
    ez = z0 - S[0, IZ]
    y0 = 0.0  # the y block of ds_0 (s_0 = [x_0, 0, z_0]), then ds_y,j+1 = ds_x,j (28a)
    y1 = 0.0
    y2 = 0.0
    for j in range(N):
        u = -(K[j, 0] * e0 + K[j, 1] * e1 + K[j, 2] * e2 + K[j, IY] * y0 + K[j, IY + 1] * y1
              + K[j, IY + 2] * y2 + K[j, IZ] * ez)  # fmt: skip
        n0 = Phi[j, 0, 0] * e0 + Phi[j, 0, 1] * e1 + Phi[j, 0, 2] * e2 + Gam[j, 0] * u
        n1 = Phi[j, 1, 0] * e0 + Phi[j, 1, 1] * e1 + Phi[j, 1, 2] * e2 + Gam[j, 1] * u
        n2 = Phi[j, 2, 0] * e0 + Phi[j, 2, 1] * e1 + Phi[j, 2, 2] * e2 + Gam[j, 2] * u
        y0, y1, y2 = e0, e1, e2
        e0, e1, e2 = n0, n1, n2
        ez = Gam[j, IZ] * u  # z_{j+1} = tau_j (28b)
        t = T[j] + u
        T[j] = 1.0 if t > 1.0 else (-1.0 if t < -1.0 else t)


@kernel(inline="always")
def hold_torque(p_h: float, P: np.ndarray, W: np.ndarray) -> float:
    """The torque that holds the pressure ``p_h`` [Pa] at rest, ``V_th (p_h - p_0) /
    (2 pi eta_hm)``, normalised by tau_ref and not clipped: the warm start at start-up, after
    a fallback and among the starts at the switch-over (:func:`phase_start`)."""
    return P[I_V_TH] * (p_h - P[I_P_0]) / (TWO_PI * P[I_ETA_HM]) / W[W_TAUREF]


@kernel(inline="always")
def phase_start(x0, z0, T, c_no, phase, XD, PD, P, W, vx, vv, S, g, Om, b, R, d, tmp, B) -> int:
    """The warm start at a phase change (the switch-over): the cheapest of four starts.

    The shifted filling solution in ``T`` plans for the filling's cost, which packing no
    longer has (the velocity tracking of (24a) gives way to the pressure tracking); what it
    knows of packing is its first input. The starts: that solution, its first input held
    over the horizon, and the torques that hold the initial pressure ``x0`` and the first
    stage's ``p_h^d`` (the torque of :meth:`MPCController._start`), each projected on
    ``|tau~| <= 1``. The one of the lowest cost (24a) is written to ``T``; ``B`` (N,) is
    scratch; the stage data left in ``S, g, Om, b, R, d`` are the solve's to overwrite.
    Returns the index of the start taken (0: the shifted solution).

    Measured at the switch-over of the form-injection cycle with N = 48 (docs/mpc.md, "The
    warm start at the switch-over"): from the shifted filling solution the line search
    stopped at N_it = 10, 10.8 Nm off the optimum in tau_0 (it needed 40 iterations); from
    the cheapest start it converged in 8. Over the switch-overs of five scenarios at
    N = 6, 12, 24, 48 the cheapest start took at most 8 iterations, the shifted one 10.
    """
    N = T.shape[0]
    none = B[:0]
    best = 0
    J, _ = _evaluate(x0, z0, T, c_no, phase, XD, PD, P, W, vx, vv, S, g, Om, b, R, d, tmp, none,
                     none)  # fmt: skip
    for j in range(N):
        B[j] = T[j]
    first = T[0]
    for c in range(1, 4):
        if c == 1:
            tc = first
        elif c == 2:
            tc = hold_torque(x0[1] * W[W_PREF], P, W)
        else:
            tc = hold_torque(PD[1] * W[W_PREF], P, W)
        tc = 1.0 if tc > 1.0 else (-1.0 if tc < -1.0 else tc)
        for j in range(N):
            T[j] = tc
        Jc, _ = _evaluate(x0, z0, T, c_no, phase, XD, PD, P, W, vx, vv, S, g, Om, b, R, d, tmp,
                          none, none)  # fmt: skip
        if Jc < J:
            J = Jc
            best = c
            for j in range(N):
                B[j] = tc
    for j in range(N):
        T[j] = B[j]
    return best


@kernel(inline="always")
def _mpc_core(
    x_s: float,
    p_h: float,
    n_p: float,
    phase: int,
    t_fill: float,
    t_pack: float,
    zi: int,
    CB: np.ndarray,
    MB: np.ndarray,
    scheme: int,
) -> float:
    """Steps 1 and 3-6 of one MPC sample: estimator, delay compensation, OCP, setpoint.

    ``CB`` holds the constants (:func:`const_views`: machine ``P``, weights ``W``, the load
    estimator's gains ``EG``, the references ``RB`` of :func:`refs_views`), ``MB`` the memory
    (:func:`memory_views`): the load estimator's state ``ES`` (:mod:`immhil.control.estimator`),
    updated here with the measured ``x_s``, ``p_h``, ``n_p``; the report ``info``; the
    controller state ``SB`` of :func:`state_views` (warm start ``T``, the ring buffer ``ZH`` of
    ``tau~*_0`` of the last N_p samples with write index ``zi`` (Remark 5), the setpoints
    ``NPH`` sent in the last N_td samples, updated here) and the work buffer ``WB`` of
    :func:`work_views`. ``t_fill`` is the time since the start of filling at sample k,
    ``t_pack`` the time since switch-over. Two flat arrays keep the call from Python short:
    numba unboxes every array argument and wraps it in a new meminfo on each call (measured:
    15 arguments with 8 arrays 1.05 us, 2 arguments 0.31 us). Returns ``n_p,k^d`` [rev/s].
    """
    # views without reference counts (immhil.unowned): CB, MB are the caller's for the call
    P, W, EG, RB = const_views(unowned(CB))
    N_, Np_, Ntd_ = int(W[W_N]), int(W[W_NP]), int(W[W_NTD])
    ES, info, SB, WB = memory_views(unowned(MB), N_, Np_, Ntd_)
    T, ZH, NPH = state_views(SB, N_, Np_, Ntd_)
    vx, vv, pt, pp, XDT = refs_views(RB)
    N = T.shape[0]
    S, XD, PD, Phi, Gam, Om, g, b, R, d, C, ds, dtau, Pm, pv, K, kv, tmp, aux = work_views(WB, N)
    # 1) load estimator (13)-(19) with the measurement of this sample
    estimator_update(ES, x_s, p_h, n_p, P, EG)
    # A negative conductance is unphysical and makes the prediction model unstable (melt
    # would flow back into the antechamber faster the higher the pressure, a positive
    # feedback that explicit Euler over T_p turns into divergence). The estimate keeps its
    # sign (it reports leakage); the prediction uses c_no >= 0.
    c_no = ES[E_CNO] if ES[E_CNO] > 0.0 else 0.0
    if W[W_VSG_T] > 0.0:
        _velocity_gain(x_s, p_h, n_p, c_no, ES, P, W, EG[G_AV], tmp[0], tmp[1])
    T_s = W[W_TS]
    n_p_ = int(W[W_NP])
    Tp = T_s * n_p_
    n_td = NPH.shape[0]
    x0 = tmp[3]
    # 3) delay compensation (21)
    delay_compensation(x_s, p_h, c_no, NPH, P, T_s, x0, tmp[0], tmp[1])
    x0[0] /= W[W_XREF]
    x0[1] /= W[W_PREF]
    x0[2] /= W[W_NREF]
    # 2) references on the stages: t = (k + N_td) T_s + j T_p
    for j in range(N + 1):
        tj = n_td * T_s + j * Tp
        xd = interp_time(t_fill + tj, T_s, XDT)
        lo = x_s - W[W_ESMAX]  # adjusted reference after (25)
        XD[j] = (xd if xd > lo else lo) / W[W_XREF]
        # p_h^d(t), held beyond the profile
        m = pt.shape[0]
        tq = t_pack + tj
        if tq <= pt[0]:
            pdv = pp[0]
        elif tq >= pt[m - 1]:
            pdv = pp[m - 1]
        else:
            i = 1
            while pt[i] < tq:
                i += 1
            w = (tq - pt[i - 1]) / (pt[i] - pt[i - 1])
            pdv = pp[i - 1] + w * (pp[i] - pp[i - 1])
        PD[j] = pdv / W[W_PREF]
    z0 = ZH[zi]  # tau~*_{0|k-N_p}
    changed = info[F_PHASE] > 0.0 and info[F_PHASE] != phase + 1.0
    warm_start(T, x0, z0, phase, W, S, K, Phi, Gam, info)
    if scheme == SCHEME_LINE_SEARCH and changed:
        # the switch-over: the cheapest of four starts (App. B as printed keeps the shift)
        phase_start(x0, z0, T, c_no, phase, XD, PD, P, W, vx, vv, S, g, Om, b, R, d, tmp, dtau)
    info[F_PHASE] = phase + 1.0
    info[F_Z0] = z0
    # 4), 5) the OCP
    _ocp_solve(x0, z0, T, c_no, phase, XD, PD, P, W, vx, vv, S, Phi, Gam, Om, g, b, R, d, C,
               ds, dtau, Pm, pv, K, kv, tmp, aux, info, scheme)  # fmt: skip
    # 6) n_p^d interpolated at t = T_s from the optimal n_p trajectory
    n_d = (S[0, 2] + (T_s / Tp) * (S[1, 2] - S[0, 2])) * W[W_NREF]
    ok = math.isfinite(n_d) and info[F_STATUS] == RICCATI_OK
    for j in range(N):
        if not (math.isfinite(T[j]) and abs(T[j]) < TAU_DIVERGED):
            ok = False
    if not ok:
        # never send garbage: hold the last setpoint and restart the warm start from the
        # torque that holds the measured pressure
        n_d = NPH[n_td - 1] if n_td > 0 else 0.0
        tau_hold = hold_torque(p_h, P, W)
        for j in range(N):
            T[j] = tau_hold
        info[F_STATUS] = STATUS_FALLBACK
    ZH[zi] = T[0]
    for i in range(n_td - 1):
        NPH[i] = NPH[i + 1]
    if n_td > 0:
        NPH[n_td - 1] = n_d
    info[F_NPD] = n_d
    info[F_XS0] = S[0, 0] * W[W_XREF]
    info[F_PH0] = S[0, 1] * W[W_PREF]
    info[F_TAU0] = T[0] * W[W_TAUREF]
    return n_d


@kernel
def mpc_core(x_s, p_h, n_p, phase, t_fill, t_pack, zi, CB, MB) -> float:
    """One MPC sample (:func:`_mpc_core`) with ``iteration: line_search``."""
    return _mpc_core(x_s, p_h, n_p, phase, t_fill, t_pack, zi, CB, MB, SCHEME_LINE_SEARCH)


@kernel
def mpc_core_paper(x_s, p_h, n_p, phase, t_fill, t_pack, zi, CB, MB) -> float:
    """One MPC sample (:func:`_mpc_core`) with ``iteration: paper`` (App. B as printed)."""
    return _mpc_core(x_s, p_h, n_p, phase, t_fill, t_pack, zi, CB, MB, SCHEME_PAPER)


# The iteration is a constant of each kernel, not a run-time branch: numba prunes the other
# one, so a controller compiles only the iteration it runs (docs/mpc.md, "Compile time").
MPC_CORES = {IterationScheme.LINE_SEARCH: mpc_core, IterationScheme.PAPER: mpc_core_paper}
"""The kernel of one MPC sample for each iteration scheme."""


def controller_vector(machine: MachineParams, params: MPCParams, p_limit: float) -> np.ndarray:
    """The parameter vector ``W`` (normalised Tab. IV weights, limits, references)."""
    m, ref, drv = params.mpc, machine.reference, machine.drive
    W = np.zeros(N_W)
    W[W_QXS] = m.Q_xs_norm
    W[W_QPH] = m.Q_ph_norm
    W[W_QPHN] = m.Q_ph_N_norm * m.N
    W[W_R] = m.R_tau_norm
    W[W_GPH] = m.Gamma_ph_norm
    W[W_GNP] = m.Gamma_np_norm
    W[W_GTAU] = m.Gamma_tau_norm
    W[W_GDNP] = m.Gamma_dnp_norm
    W[W_GVS] = m.Gamma_vs_norm
    W[W_VS_STAGES] = m.Gamma_vs_stages
    W[W_PHMAX] = p_limit / ref.p_ref
    W[W_NPMIN] = -drv.n_max / ref.n_ref
    W[W_NPMAX] = drv.n_max / ref.n_ref
    W[W_DNPMIN] = drv.dn_min / ref.dn_ref
    W[W_DNPMAX] = drv.dn_max / ref.dn_ref
    W[W_XREF] = ref.x_ref
    W[W_PREF] = ref.p_ref
    W[W_NREF] = ref.n_ref
    W[W_TAUREF] = drv.tau_max
    W[W_VREF] = ref.v_ref
    W[W_DNREF] = ref.dn_ref
    W[W_TS] = drv.T_s
    W[W_NP] = m.N_p
    W[W_NTD] = m.N_td
    W[W_REIG] = m.r
    W[W_ESMAX] = m.e_s_max_norm * machine.screw.D_s
    W[W_NIT] = m.N_it
    W[W_DTAU] = m.dtau_max_norm
    W[W_EXACT] = 1.0 if m.jacobians is JacobianMode.EXACT else 0.0
    W[W_N] = m.N
    W[W_VS_START] = 1.0 if m.vs_bound_at is VelocityBoundPoint.STAGE_START else 0.0
    W[W_SCHEME] = (
        SCHEME_LINE_SEARCH if m.iteration is IterationScheme.LINE_SEARCH else SCHEME_PAPER
    )
    W[W_DECREASE] = DECREASE_RTOL
    W[W_VSG_T] = m.vs_gain_T_s
    W[W_VSG_MAX] = m.vs_gain_max
    W[W_VSG] = 1.0
    return W


@dataclass(frozen=True)
class MPCStepInfo:
    """What one controller step reports."""

    k: int
    phase: Phase
    n_p_d: float
    """Speed setpoint sent [rev/s]."""
    iterations: int
    converged: bool
    """True if the termination rule ``max |dtau| <= dtau_max`` ended the iterations."""
    active: tuple[str, ...]
    """Soft constraints active at the solution (``tau_el``, ``p_h``, ``n_p``, ...)."""
    cost: float
    solve_us: float
    """Wall time of the controller step [us] (measured, never used by the controller)."""
    c_no_hat: float
    q_no_hat: float
    p_h_hat: float
    riccati_status: int


class MPCController:
    """The paper's MPC with load estimator, one :meth:`step` per cycle ``T_s``.

    Parameters
    ----------
    machine
        :class:`immhil.config.MachineParams` (the controller's model: may differ from the
        plant's, e.g. in Monte-Carlo studies).
    scenario
        :class:`immhil.config.ScenarioParams`.
    params
        :class:`immhil.config.MPCParams`.
    """

    def __init__(
        self, machine: MachineParams, scenario: ScenarioParams, params: MPCParams
    ) -> None:
        self.name = params.name  # "mpc", "mpc-paper", ...: the file's name, in metrics/plots
        self.machine = machine
        self.scenario = scenario
        self.params = params
        m = params.mpc
        T_s = machine.drive.T_s
        self.T_s = T_s
        self.refs = References(scenario, T_s)
        self.logic = PhaseLogic(scenario, T_s)
        est = LoadEstimator(machine, params.estimator, T_s)
        self.estimator = est
        N, Np, Ntd = m.N, m.N_p, m.N_td
        self.N = N
        self._core = MPC_CORES[m.iteration]  # the kernel of this iteration scheme only
        # the constants and the memory of mpc_core, each one buffer; the estimator's state and
        # gains, the controller state and the work arrays are views of them
        self.CB = const_buffer(
            pack_machine(machine),
            controller_vector(machine, params, scenario.p_limit),
            est.G,
            refs_buffer(self.refs),
        )
        # the views in Python by the views functions' own source (py_func): the same slices,
        # and no compile of a kernel for a call the hot path never makes
        self.P, self.W, est.G, self.RB = const_views.py_func(self.CB)
        self.MB = np.zeros(memory_size(N, Np, Ntd))
        ES, self.info, self.SB, self.WB = memory_views.py_func(self.MB, N, Np, Ntd)
        ES[:] = est.S
        est.S = ES
        # tau~_{j|k}; tau~*_0 of the last N_p samples; n_p^d sent in the last N_td samples
        self.T, self.ZH, self.NPH = state_views.py_func(self.SB, N, Np, Ntd)
        # work arrays (no allocation per step), views of the work buffer
        (
            self.S,
            self.XD,
            self.PD,
            self.Phi,
            self.Gam,
            self.Om,
            self.g,
            self.b,
            self.R,
            self.d,
            self.C,
            self.ds,
            self.dtau,
            self.Pm,
            self.pv,
            self.K,
            self.kv,
            self.tmp,
            self.aux,
        ) = work_views.py_func(self.WB, N)
        self.vx = self.refs.vx
        self.vv = self.refs.vv
        self._k: int | None = None
        self._solve_us = 0.0
        self._k0: int | None = None
        self._zi = 0

    @property
    def phase(self) -> Phase:
        """Phase of the injection cycle."""
        return self.logic.phase

    def warm_up(self) -> None:
        """Compile (or load from the numba cache) the hot path once, outside any deadline.

        Runs one step of a throw-away copy; the controller's own state is not touched.
        """
        with compile_report(f"the MPC ({self.params.mpc.iteration.value})"):
            twin = MPCController(self.machine, self.scenario, self.params)
            m0 = Measurement(0, float(self.scenario.x_start), self.machine.hydraulics.p_0, 0.0)
            twin.step(m0)
            # the step after packing (Phase.DONE) runs the estimator on its own, outside the
            # kernel: load it now too, or the run's last cycle pays the cache load (~4 ms)
            twin.estimator.update(m0.x_s, m0.p_h, m0.n_p)

    def _start(self, m: Measurement) -> None:
        """First sample: estimator and warm start from the machine at rest."""
        self._k0 = m.k
        self.estimator.reset(m.x_s, m.p_h)
        self.T[:] = hold_torque.py_func(m.p_h, self.P, self.W)
        self.ZH[:] = self.T[0]
        self.NPH[:] = m.n_p
        self.info[F_PHASE] = 0.0  # no last solution to predict from

    def _predicted(self, m: Measurement) -> Measurement:
        """A held measurement (``fresh=False``, the gateway got no valid TPDOs this cycle)
        replaced by the prediction: ``x_s`` one step further with the estimator's filtered
        velocity, ``p_h`` the estimator's one-step prediction ``p_h_hat`` (so the innovation is
        0 and (13) runs open loop), ``n_p`` the speed reference the drive follows now (the
        setpoint sent ``N_td`` samples ago; the speed loop's lag is neglected for the few
        cycles a hold lasts). The delay compensation (21) then predicts from these."""
        S = self.estimator.S
        n_p = float(self.NPH[0]) if self.NPH.size else m.n_p
        x_s = float(S[E_XPREV] + S[E_VS] * self.T_s)
        return Measurement(m.k, x_s, float(S[E_PH]), n_p, m.tau_el, fresh=False)

    def step(self, m: Measurement) -> float:
        """One cycle: estimator, phase, delay compensation, OCP; returns ``n_p^d`` [rev/s].

        A measurement with ``fresh=False`` is replaced by the prediction (:meth:`_predicted`).
        """
        t0 = time.perf_counter_ns()
        k0 = self._k0
        if k0 is None:
            self._start(m)
            k0 = m.k
        elif not m.fresh:
            m = self._predicted(m)
        k = m.k - k0
        phase = self.logic.update(k, m.x_s, m.p_h)
        self._k = k
        if phase is DONE:
            self.estimator.update(m.x_s, m.p_h, m.n_p)
            self.NPH[:-1] = self.NPH[1:]
            if self.NPH.size:
                self.NPH[-1] = 0.0
            self.info[:] = 0.0
            self.info[F_CONVERGED] = 1.0
            self._solve_us = (time.perf_counter_ns() - t0) / 1e3
            return 0.0
        n_d = self._core(
            m.x_s, m.p_h, m.n_p, PHASE_FILL if phase is FILL else PHASE_PACK, k * self.T_s,
            self.logic.t_pack(k), self._zi, self.CB, self.MB,
        )  # fmt: skip
        zi = self._zi
        self._zi = (zi + 1) % self.ZH.size
        if k < self.ZH.size:  # no tau*_0|k-N_p yet: the latest serves (module docstring)
            self.ZH[zi + 1 :] = self.T[0]
        self._solve_us = (time.perf_counter_ns() - t0) / 1e3
        return n_d

    def predicted_p_h(self) -> float:
        """The estimator's one-step prediction ``p_h_hat`` (13a) after the last step [Pa]:
        with a held measurement (13) runs open loop, so this is the model's pressure."""
        return self.estimator.p_h_hat

    @property
    def last(self) -> MPCStepInfo | None:
        """What the last :meth:`step` reports (built on demand, off the hot path)."""
        if self._k is None:
            return None
        info = self.info
        act = int(info[F_ACTIVE])
        est = self.estimator
        return MPCStepInfo(
            self._k, self.logic.phase, float(info[F_NPD]), int(info[F_ITER]),
            bool(info[F_CONVERGED]),
            tuple(name for bit, name in ACTIVE_NAMES.items() if act & bit), float(info[F_COST]),
            self._solve_us, est.c_no_hat, est.q_no_hat, est.p_h_hat, int(info[F_STATUS]),
        )  # fmt: skip


__all__ = [
    "MPCController",
    "MPCStepInfo",
    "const_buffer",
    "controller_vector",
    "aux_size",
    "delay_compensation",
    "evaluate",
    "hold_torque",
    "mpc_core",
    "mpc_core_paper",
    "ocp_solve",
    "phase_start",
    "warm_start",
]
