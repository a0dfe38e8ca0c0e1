"""Mathematical model of the servo-pump driven injection unit (the paper's Sec. II).

Two models share every constitutive law written here once:

* the complete model, eqs. (1)-(6), state ``X = [x_s, v_s, p_ac, p_h, n_p]`` and input
  ``tau_el``; it is the "true" plant of the offline simulation and of the fake inverter;
* the reduced model, eqs. (9)-(12), state ``x = [x_s, p_h, n_p]``, with ``v_s`` from the
  quasi-stationary solution (9) and ``p_ac`` from (10); it is the controller's and the
  estimator's model. Its Jacobians ``df/dx`` and ``df/dtau_el`` are analytic (tested against
  finite differences), and the estimator's ``Phi_q``, ``Phi_p`` of eq. (13a) come from the same
  intermediate quantities.

Sign conventions are the paper's: ``x_s`` is the screw position with ``x_s = 0`` at the front
(nozzle side) and falls while injecting, so ``v_s < 0`` injects; ``n_p < 0`` pumps oil into the
injection cylinders. Pressures are absolute (``p_0`` is ambient). All quantities are SI: m, m/s,
Pa, m^3, m^3/s, rev/s (``n_p``), Nm, kg.

The hot path is compiled with numba (``cache=True``). Parameters travel as one float64 vector
``P`` (indices ``I_*`` below) built once by :func:`pack_machine`; a mold travels as its
conductance table ``(xk, kk)`` plus ``mold = [q_ref, p_ref]`` built by :func:`pack_mold`.

Gaps the paper leaves and how they are closed here:

* ``F_fr`` (1b): Coulomb plus viscous friction, ``F_c tanh(v_s / v_eps) + d_s v_s``. The sign
  function is smoothed so that fixed-step integration stays well posed at ``v_s = 0``.
* ``tau_fr`` (6): likewise ``tau_c tanh(n_p / n_eps) + b_p 2 pi n_p``.
* ``eta_vol(p_h) = 1 - c_vol p_h`` and a constant ``eta_hm``, as in the reference parameters.
* Edges: no flow through the nozzle at ``p_ac <= p_0`` (no back flow out of the mold), a
  pressure never falls below 0 Pa absolute (the fluid cavitates instead of sustaining
  tension), and the screw stops at its mechanical end stops ``0 <= x_s <= x_max`` instead of
  integrating through them.
* The density ``rho_h`` is kept where the paper writes it; note that it cancels exactly in
  (4), (9) and (11b) (every term carries one factor ``rho_h``), so the reduced model's
  Jacobian uses the cancelled form.
"""

from __future__ import annotations

import math

import numpy as np

from immhil.errors import ConfigError
from immhil.jit import kernel
from immhil.plant.params import MachineLike, MoldLike

TWO_PI = 2.0 * math.pi

# --- indices into the parameter vector P ---------------------------------------------------
I_A_AC = 0  # antechamber area A_ac = D_s^2 pi / 4 [m^2]
I_A_CI = 1  # injection side area of one cylinder A_ci [m^2] (two cylinders)
I_M_S = 2  # moving mass m_s [kg]
I_D_S = 3  # viscous friction of F_fr [N s/m]
I_F_C = 4  # Coulomb friction of F_fr [N]
I_V_EPS = 5  # smoothing velocity of sign(v_s) [m/s]
I_X_0 = 6  # dead volume length x_0 [m]
I_X_MAX = 7  # rear end stop [m]
I_R_S = 8  # screw stiffness term r_s of (2) [m/Pa]
I_V_P = 9  # piping volume V_p [m^3]
I_V_CI0 = 10  # cylinder volume at x_s = 0, per cylinder, V_ci0 [m^3]
I_BETA_P = 11  # bulk modulus of the supply line beta_p [Pa]
I_BETA_CI = 12  # bulk modulus in the cylinders beta_ci [Pa]
I_RHO_0 = 13  # oil density at 0 Pa [kg/m^3]
I_RHO_K = 14  # rho_h = rho_0 (1 + p_h / rho_K) [Pa]
I_P_0 = 15  # ambient pressure p_0 [Pa]
I_V_TH = 16  # pump displacement V_th [m^3/rev]
I_J_P = 17  # inertia of motor and pump J_p [kg m^2]
I_C_VOL = 18  # eta_vol = 1 - c_vol p_h [1/Pa]
I_ETA_HM = 19  # hydro-mechanical efficiency eta_hm [-]
I_TAU_C = 20  # Coulomb friction torque [Nm]
I_B_P = 21  # viscous friction torque [Nm s/rad]
I_N_EPS = 22  # smoothing speed of sign(n_p) [rev/s]
I_BETA_0 = 23  # polymer bulk modulus beta_ac = beta_0 + beta_1 p + beta_2 p^2 [Pa]
I_BETA_1 = 24  # [-]
I_BETA_2 = 25  # [1/Pa]
I_N_FLOW = 26  # power-law flow index n of (3) [-]
N_PARAMS = 27

# --- indices of the complete state X and the reduced state x --------------------------------
X_XS, X_VS, X_PAC, X_PH, X_NP = 0, 1, 2, 3, 4
R_XS, R_PH, R_NP = 0, 1, 2

# mold vector
M_QREF, M_PREF = 0, 1


def pack_machine(machine: MachineLike) -> np.ndarray:
    """Pack a :class:`immhil.config.MachineParams` into the parameter vector ``P``.

    Parameters
    ----------
    machine
        The machine parameters (SI, validated).

    Returns
    -------
    numpy.ndarray, shape (N_PARAMS,)
        float64 parameter vector indexed by the ``I_*`` constants of this module.
    """
    s, h, p, pol = machine.screw, machine.hydraulics, machine.pump, machine.polymer
    P = np.zeros(N_PARAMS)
    P[I_A_AC] = s.A_ac
    P[I_A_CI] = s.A_ci
    P[I_M_S] = s.m_s
    P[I_D_S] = s.d_s
    P[I_F_C] = s.F_c
    P[I_V_EPS] = s.v_eps
    P[I_X_0] = s.x_0
    P[I_X_MAX] = s.x_max
    P[I_R_S] = s.r_s
    P[I_V_P] = h.V_p
    P[I_V_CI0] = h.V_ci0
    P[I_BETA_P] = h.beta_p
    P[I_BETA_CI] = h.beta_ci
    P[I_RHO_0] = h.rho_0
    P[I_RHO_K] = h.rho_K
    P[I_P_0] = h.p_0
    P[I_V_TH] = p.V_th
    P[I_J_P] = p.J_p
    P[I_C_VOL] = p.c_vol
    P[I_ETA_HM] = p.eta_hm
    P[I_TAU_C] = p.tau_c
    P[I_B_P] = p.b_p
    P[I_N_EPS] = p.n_eps
    P[I_BETA_0] = pol.beta_0
    P[I_BETA_1] = pol.beta_1
    P[I_BETA_2] = pol.beta_2
    P[I_N_FLOW] = pol.n
    if not np.all(np.isfinite(P)):
        raise ConfigError("machine parameters are not all finite", file=machine.source)
    return P


def pack_mold(mold: MoldLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pack a :class:`immhil.config.MoldParams` into ``(xk, kk, mold)``.

    Returns
    -------
    xk : numpy.ndarray, shape (m,)
        Screw positions of the conductance table, ascending [m].
    kk : numpy.ndarray, shape (m,)
        Relative conductance ``k`` at ``xk`` [-].
    mold : numpy.ndarray, shape (2,)
        ``[q_ref, p_ref]``: the flow [m^3/s] through the open mold (``k = 1``) at the melt
        pressure difference ``p_ref`` [Pa], eq. (3) in the normalised form of docs/design.md
        section 4.
    """
    xk = np.ascontiguousarray(mold.x_tab, dtype=np.float64)
    kk = np.ascontiguousarray(mold.k_tab, dtype=np.float64)
    return xk, kk, np.array([mold.q_ref, mold.p_ref], dtype=np.float64)


# --- constitutive laws, written once ---------------------------------------------------------


@kernel(inline="always")
def beta_ac(p_ac: float, P: np.ndarray) -> float:
    """Polymer bulk modulus ``beta_ac = beta_0 + beta_1 p_ac + beta_2 p_ac^2`` [Pa] (Sec. II)."""
    return P[I_BETA_0] + P[I_BETA_1] * p_ac + P[I_BETA_2] * p_ac * p_ac


@kernel(inline="always")
def dbeta_ac(p_ac: float, P: np.ndarray) -> float:
    """``d beta_ac / d p_ac`` [-]."""
    return P[I_BETA_1] + 2.0 * P[I_BETA_2] * p_ac


@kernel(inline="always")
def antechamber_stiffness(x_s: float, p_ac: float, P: np.ndarray) -> float:
    """``beta_ac / (x_0 + x_s + r_s (p_ac + beta_ac))`` [Pa/m], the factor of eq. (2)."""
    b = beta_ac(p_ac, P)
    return b / (P[I_X_0] + x_s + P[I_R_S] * (p_ac + b))


@kernel(inline="always")
def melt_flow(c_no: float, p_ac: float, P: np.ndarray) -> float:
    """Power-law nozzle flow ``q_no = c_no (p_ac - p_0)^(1/n)`` [m^3/s], eq. (3).

    Zero for ``p_ac <= p_0``: no flow at zero pressure difference, no back flow.
    """
    dp = p_ac - P[I_P_0]
    if dp <= 0.0:
        return 0.0
    return c_no * dp ** (1.0 / P[I_N_FLOW])


@kernel(inline="always")
def dmelt_flow(c_no: float, p_ac: float, P: np.ndarray) -> float:
    """``d q_no / d p_ac`` [m^3/(s Pa)] of eq. (3)."""
    dp = p_ac - P[I_P_0]
    if dp <= 0.0:
        return 0.0
    inv_n = 1.0 / P[I_N_FLOW]
    return c_no * inv_n * dp ** (inv_n - 1.0)


@kernel(inline="always")
def oil_density(p_h: float, P: np.ndarray) -> float:
    """``rho_h(p_h) = rho_0 (1 + p_h / rho_K)`` [kg/m^3]."""
    return P[I_RHO_0] * (1.0 + p_h / P[I_RHO_K])


@kernel(inline="always")
def compliance_volume(x_s: float, P: np.ndarray) -> float:
    """``V_p / beta_p + 2 (V_ci0 - A_ci x_s) / beta_ci`` [m^3/Pa].

    The denominator of (4) is ``rho_h`` times this.
    """
    return P[I_V_P] / P[I_BETA_P] + 2.0 * (P[I_V_CI0] - P[I_A_CI] * x_s) / P[I_BETA_CI]


@kernel(inline="always")
def eta_vol(p_h: float, P: np.ndarray) -> float:
    """Volumetric efficiency ``eta_vol(p_h) = 1 - c_vol p_h`` [-]."""
    return 1.0 - P[I_C_VOL] * p_h


@kernel(inline="always")
def pump_mass_flow(n_p: float, p_h: float, P: np.ndarray) -> float:
    """Pump mass flow ``m_p = -rho_h V_th n_p eta_vol`` [kg/s], eq. (5)."""
    return -oil_density(p_h, P) * P[I_V_TH] * n_p * eta_vol(p_h, P)


@kernel(inline="always")
def friction_torque(n_p: float, P: np.ndarray) -> float:
    """Pump and motor friction ``tau_fr`` [Nm]: smoothed Coulomb plus viscous."""
    return P[I_TAU_C] * math.tanh(n_p / P[I_N_EPS]) + P[I_B_P] * TWO_PI * n_p


@kernel(inline="always")
def dfriction_torque(n_p: float, P: np.ndarray) -> float:
    """``d tau_fr / d n_p`` [Nm s/rev]."""
    t = math.tanh(n_p / P[I_N_EPS])
    return P[I_TAU_C] * (1.0 - t * t) / P[I_N_EPS] + P[I_B_P] * TWO_PI


@kernel(inline="always")
def pump_speed_rhs(n_p: float, p_h: float, tau_el: float, P: np.ndarray) -> float:
    """``d n_p / dt`` [rev/s^2], eq. (6) (= (11c)).

    ``tau_p,hm = -V_th (p_h - p_0) / (2 pi eta_hm)`` is the hydro-mechanical pump torque.
    """
    tau_phm = -P[I_V_TH] * (p_h - P[I_P_0]) / (TWO_PI * P[I_ETA_HM])
    return (-tau_phm - friction_torque(n_p, P) + tau_el) / (TWO_PI * P[I_J_P])


@kernel(inline="always")
def interp_table(x: float, xk: np.ndarray, yk: np.ndarray) -> float:
    """Piecewise-linear interpolation in an ascending table, constant beyond its ends."""
    m = xk.shape[0]
    if x <= xk[0]:
        return yk[0]
    if x >= xk[m - 1]:
        return yk[m - 1]
    i = 1
    while xk[i] < x:
        i += 1
    w = (x - xk[i - 1]) / (xk[i] - xk[i - 1])
    return yk[i - 1] + w * (yk[i] - yk[i - 1])


@kernel(inline="always")
def mold_conductance(
    x_s: float, xk: np.ndarray, kk: np.ndarray, mold: np.ndarray, P: np.ndarray
) -> float:
    """Flow conductance ``c_no(x_s) = q_ref k(x_s) / p_ref^(1/n)`` of eq. (3) [SI]."""
    k = interp_table(x_s, xk, kk)
    return mold[M_QREF] * k / mold[M_PREF] ** (1.0 / P[I_N_FLOW])


# --- complete model (1)-(6) ------------------------------------------------------------------


@kernel
def complete_rhs(
    X: np.ndarray,
    tau_el: float,
    P: np.ndarray,
    xk: np.ndarray,
    kk: np.ndarray,
    mold: np.ndarray,
    dX: np.ndarray,
) -> None:
    """Right-hand side of the complete model, eqs. (1)-(6), written into ``dX``.

    Parameters
    ----------
    X : shape (5,)
        ``[x_s, v_s, p_ac, p_h, n_p]`` in m, m/s, Pa, Pa, rev/s.
    tau_el
        Electric motor torque [Nm].
    P, xk, kk, mold
        Machine and mold, see :func:`pack_machine` and :func:`pack_mold`.
    dX : shape (5,)
        Output, time derivative of ``X``.
    """
    x_s = X[X_XS]
    v_s = X[X_VS]
    p_ac = X[X_PAC]
    p_h = X[X_PH]
    n_p = X[X_NP]
    p_0 = P[I_P_0]
    A_ac = P[I_A_AC]
    A_ci = P[I_A_CI]

    # (1a), (1b) with F_fr = F_c tanh(v_s / v_eps) + d_s v_s
    F_fr = P[I_F_C] * math.tanh(v_s / P[I_V_EPS]) + P[I_D_S] * v_s
    dv_s = (A_ac * (p_ac - p_0) - 2.0 * A_ci * (p_h - p_0) - F_fr) / P[I_M_S]
    # mechanical end stops: the stop takes the force instead of the screw moving through it
    if (x_s <= 0.0 and v_s <= 0.0 and dv_s < 0.0) or (
        x_s >= P[I_X_MAX] and v_s >= 0.0 and dv_s > 0.0
    ):
        dv_s = 0.0
    dX[X_XS] = v_s
    dX[X_VS] = dv_s

    # (2) with q_no from (3), c_no(x_s) from the mold table
    c_no = mold_conductance(x_s, xk, kk, mold, P)
    q_no = melt_flow(c_no, p_ac, P)
    dp_ac = antechamber_stiffness(x_s, p_ac, P) * (-v_s - q_no / A_ac)
    if p_ac <= 0.0 and dp_ac < 0.0:
        dp_ac = 0.0  # the melt cannot sustain tension
    dX[X_PAC] = dp_ac

    # (4) with (5)
    rho_h = oil_density(p_h, P)
    m_p = pump_mass_flow(n_p, p_h, P)
    dp_h = (m_p + 2.0 * A_ci * v_s * rho_h) / (rho_h * compliance_volume(x_s, P))
    if p_h <= 0.0 and dp_h < 0.0:
        dp_h = 0.0  # the oil cavitates instead of sustaining tension
    dX[X_PH] = dp_h

    # (6)
    dX[X_NP] = pump_speed_rhs(n_p, p_h, tau_el, P)


@kernel(inline="always")
def project_complete(X: np.ndarray, P: np.ndarray) -> None:
    """Keep ``X`` physical after an integration step: end stops and non-negative pressures."""
    if X[X_XS] < 0.0:
        X[X_XS] = 0.0
        if X[X_VS] < 0.0:
            X[X_VS] = 0.0
    elif X[X_XS] > P[I_X_MAX]:
        X[X_XS] = P[I_X_MAX]
        if X[X_VS] > 0.0:
            X[X_VS] = 0.0
    if X[X_PAC] < 0.0:
        X[X_PAC] = 0.0
    if X[X_PH] < 0.0:
        X[X_PH] = 0.0


@kernel
def complete_rk4(
    X: np.ndarray,
    tau_el: float,
    h: float,
    P: np.ndarray,
    xk: np.ndarray,
    kk: np.ndarray,
    mold: np.ndarray,
    work: np.ndarray,
) -> None:
    """One classical RK4 step of length ``h`` [s] of the complete model, in place.

    ``work`` is a scratch array of shape (5, 5) (no allocation per call).
    """
    k1 = work[0]
    k2 = work[1]
    k3 = work[2]
    k4 = work[3]
    Xt = work[4]
    complete_rhs(X, tau_el, P, xk, kk, mold, k1)
    for i in range(5):
        Xt[i] = X[i] + 0.5 * h * k1[i]
    complete_rhs(Xt, tau_el, P, xk, kk, mold, k2)
    for i in range(5):
        Xt[i] = X[i] + 0.5 * h * k2[i]
    complete_rhs(Xt, tau_el, P, xk, kk, mold, k3)
    for i in range(5):
        Xt[i] = X[i] + h * k3[i]
    complete_rhs(Xt, tau_el, P, xk, kk, mold, k4)
    for i in range(5):
        X[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    project_complete(X, P)


# --- reduced model (9)-(12) ------------------------------------------------------------------


@kernel(inline="always")
def _reduced_terms(x_s: float, p_h: float, P: np.ndarray):
    """Intermediate quantities of the reduced model shared by (9), (11b), (13a), Jacobian.

    Returns ``(p_ac, K, Vc, M, eta)`` with ``p_ac`` from (10), ``K`` the antechamber factor of
    (2), ``Vc`` the compliance volume (denominator of (4) over ``rho_h``),
    ``M = A_ac K + 4 A_ci^2 / Vc`` the bracket of (9) (``rho_h`` cancelled) and ``eta_vol``.
    """
    A_ac = P[I_A_AC]
    A_ci = P[I_A_CI]
    p_0 = P[I_P_0]
    p_ac = 2.0 * A_ci * (p_h - p_0) / A_ac + p_0  # (10)
    K = antechamber_stiffness(x_s, p_ac, P)
    Vc = compliance_volume(x_s, P)
    M = A_ac * K + 4.0 * A_ci * A_ci / Vc
    return p_ac, K, Vc, M, eta_vol(p_h, P)


@kernel
def reduced_rhs(x: np.ndarray, tau_el: float, c_no: float, P: np.ndarray, dx: np.ndarray) -> float:
    """Right-hand side ``f(x, tau_el, c_no)`` of the reduced model (11)/(12), into ``dx``.

    Parameters
    ----------
    x : shape (3,)
        ``[x_s, p_h, n_p]`` in m, Pa, rev/s.
    tau_el
        Motor torque [Nm].
    c_no
        Mold flow conductance of (3) [SI], constant over the prediction.
    P
        Machine parameter vector.
    dx : shape (3,)
        Output.

    Returns
    -------
    float
        The screw velocity ``v_s`` [m/s] of the quasi-stationary solution (9).
    """
    x_s = x[R_XS]
    p_h = x[R_PH]
    n_p = x[R_NP]
    A_ac = P[I_A_AC]
    A_ci = P[I_A_CI]
    p_ac, K, Vc, M, eta = _reduced_terms(x_s, p_h, P)
    rho_h = oil_density(p_h, P)
    C_h = rho_h * Vc  # denominator of (4) and (11b)
    q_no = melt_flow(c_no, p_ac, P)  # (3)
    m_p = pump_mass_flow(n_p, p_h, P)  # (5)
    # (9): [A_ac K + 4 A_ci^2 rho_h / C_h]^-1 (-K q_no - 2 A_ci m_p / C_h)
    v_s = (-K * q_no - 2.0 * A_ci * m_p / C_h) / (A_ac * K + 4.0 * A_ci * A_ci * rho_h / C_h)
    dx[R_XS] = v_s  # (11a)
    dx[R_PH] = (m_p + 2.0 * A_ci * v_s * rho_h) / C_h  # (11b)
    dx[R_NP] = pump_speed_rhs(n_p, p_h, tau_el, P)  # (11c)
    return v_s


@kernel
def estimator_phi(x_s: float, p_h: float, P: np.ndarray):
    """``Phi_q(x_s, p_h)`` and ``Phi_p(x_s, p_h)`` of eq. (13a).

    ``dp_h/dt = Phi_q q_no + Phi_p n_p`` holds exactly for the reduced model (11b) with (9):
    ``Phi_q = -2 A_ci K / (Vc M)``, ``Phi_p = -V_th eta_vol A_ac K / (Vc M)``.

    Returns
    -------
    (float, float)
        ``Phi_q`` [Pa/m^3], ``Phi_p`` [Pa/rev].
    """
    _, K, Vc, M, eta = _reduced_terms(x_s, p_h, P)
    Phi_q = -2.0 * P[I_A_CI] * K / (Vc * M)
    Phi_p = -P[I_V_TH] * eta * P[I_A_AC] * K / (Vc * M)
    return Phi_q, Phi_p


@kernel
def reduced_jacobian(
    x: np.ndarray, tau_el: float, c_no: float, P: np.ndarray, A: np.ndarray, B: np.ndarray
) -> None:
    """Analytic Jacobians ``A = df/dx`` (3, 3) and ``B = df/dtau_el`` (3,) of (11)/(12).

    Uses the ``rho_h``-free form of (9) and (11b): with ``Q_p = V_th n_p eta_vol``,
    ``v_s = (-K q_no + 2 A_ci Q_p / Vc) / M`` and ``dp_h/dt = (-Q_p + 2 A_ci v_s) / Vc``.
    """
    x_s = x[R_XS]
    p_h = x[R_PH]
    n_p = x[R_NP]
    A_ac = P[I_A_AC]
    A_ci = P[I_A_CI]
    V_th = P[I_V_TH]
    a = 2.0 * A_ci / A_ac  # d p_ac / d p_h, eq. (10)
    p_ac, K, Vc, M, eta = _reduced_terms(x_s, p_h, P)

    # derivatives of K = beta / den, den = x_0 + x_s + r_s (p_ac + beta)
    b = beta_ac(p_ac, P)
    db = dbeta_ac(p_ac, P)
    den = P[I_X_0] + x_s + P[I_R_S] * (p_ac + b)
    K_x = -b / (den * den)
    K_ph = a * (db * den - b * P[I_R_S] * (1.0 + db)) / (den * den)
    Vc_x = -2.0 * A_ci / P[I_BETA_CI]
    q = melt_flow(c_no, p_ac, P)
    q_ph = a * dmelt_flow(c_no, p_ac, P)
    Q_p = V_th * n_p * eta
    Q_ph = -V_th * n_p * P[I_C_VOL]
    Q_n = V_th * eta

    M_x = A_ac * K_x - 4.0 * A_ci * A_ci * Vc_x / (Vc * Vc)
    M_ph = A_ac * K_ph
    num = -K * q + 2.0 * A_ci * Q_p / Vc
    num_x = -K_x * q - 2.0 * A_ci * Q_p * Vc_x / (Vc * Vc)
    num_ph = -K_ph * q - K * q_ph + 2.0 * A_ci * Q_ph / Vc
    num_n = 2.0 * A_ci * Q_n / Vc
    v = num / M
    v_x = (num_x - v * M_x) / M
    v_ph = (num_ph - v * M_ph) / M
    v_n = num_n / M

    G = (-Q_p + 2.0 * A_ci * v) / Vc
    A[0, 0] = v_x
    A[0, 1] = v_ph
    A[0, 2] = v_n
    A[1, 0] = 2.0 * A_ci * v_x / Vc - G * Vc_x / Vc
    A[1, 1] = (-Q_ph + 2.0 * A_ci * v_ph) / Vc
    A[1, 2] = (-Q_n + 2.0 * A_ci * v_n) / Vc
    inv_J = 1.0 / (TWO_PI * P[I_J_P])
    A[2, 0] = 0.0
    A[2, 1] = V_th / (TWO_PI * P[I_ETA_HM]) * inv_J
    A[2, 2] = -dfriction_torque(n_p, P) * inv_J
    B[0] = 0.0
    B[1] = 0.0
    B[2] = inv_J


# --- operating points and linearisation (Python, off the hot path) ---------------------------


def complete_rhs_py(
    X: np.ndarray, tau_el: float, P: np.ndarray, xk: np.ndarray, kk: np.ndarray, mold: np.ndarray
) -> np.ndarray:
    """Allocating convenience wrapper of :func:`complete_rhs` (tests, analysis)."""
    dX = np.empty(5)
    complete_rhs(np.asarray(X, dtype=np.float64), float(tau_el), P, xk, kk, mold, dX)
    return dX


def reduced_rhs_py(x: np.ndarray, tau_el: float, c_no: float, P: np.ndarray) -> np.ndarray:
    """Allocating convenience wrapper of :func:`reduced_rhs` (tests, analysis)."""
    dx = np.empty(3)
    reduced_rhs(np.asarray(x, dtype=np.float64), float(tau_el), float(c_no), P, dx)
    return dx


def open_mold_arrays(c_no: float, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A mold of constant conductance ``c_no`` as ``(xk, kk, mold)`` for :func:`complete_rhs`."""
    p_ref = 1.0e7
    q_ref = c_no * p_ref ** (1.0 / P[I_N_FLOW])
    return np.array([0.0, 1.0]), np.array([1.0, 1.0]), np.array([q_ref, p_ref])


def steady_state(
    P: np.ndarray,
    x_s: float,
    v_s: float,
    *,
    p_h: float | None = None,
    mold_arrays: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, float, float]:
    """Quasi-steady operating point of the complete model at screw position and velocity.

    Every derivative but ``dx_s/dt = v_s`` vanishes: the mold takes the melt the screw
    displaces (``q_no = -A_ac v_s``), the hydraulic force balances the melt force and the
    friction, the pump delivers what the cylinders take (``V_th n_p eta_vol = 2 A_ci v_s``),
    and the motor torque balances the pump torque.

    Parameters
    ----------
    P
        Machine parameter vector.
    x_s, v_s
        Screw position [m] and velocity [m/s] (``v_s <= 0`` while injecting).
    p_h
        Hydraulic pressure [Pa]. Either this (the mold conductance then follows from (3)) or
        ``mold_arrays`` (the pressures then follow from the mold) must be given.
    mold_arrays
        ``(xk, kk, mold)`` of :func:`pack_mold`.

    Returns
    -------
    X : numpy.ndarray, shape (5,)
        ``[x_s, v_s, p_ac, p_h, n_p]``.
    tau_el : float
        Motor torque [Nm].
    c_no : float
        Mold conductance at the point [SI].
    """
    A_ac, A_ci, p_0 = P[I_A_AC], P[I_A_CI], P[I_P_0]
    F_fr = P[I_F_C] * math.tanh(v_s / P[I_V_EPS]) + P[I_D_S] * v_s
    q_no = -A_ac * v_s
    inv_n = 1.0 / P[I_N_FLOW]
    if mold_arrays is not None:
        xk, kk, mold = mold_arrays
        c_no = float(mold_conductance(x_s, xk, kk, mold, P))
        if q_no > 0.0:
            if c_no <= 0.0:
                raise ValueError("a closed mold takes no melt: v_s must be 0")
            p_ac = p_0 + (q_no / c_no) ** P[I_N_FLOW]
        elif p_h is not None:
            p_ac = p_0 + (2.0 * A_ci * (p_h - p_0) + F_fr) / A_ac
        else:
            raise ValueError("at v_s = 0 the pressure p_h must be given")
        p_h_ = p_0 + (A_ac * (p_ac - p_0) - F_fr) / (2.0 * A_ci)
    else:
        if p_h is None:
            raise ValueError("give p_h or a mold")
        p_h_ = p_h
        p_ac = p_0 + (2.0 * A_ci * (p_h - p_0) + F_fr) / A_ac
        c_no = q_no / (p_ac - p_0) ** inv_n if q_no > 0.0 else 0.0
    eta = 1.0 - P[I_C_VOL] * p_h_
    n_p = 2.0 * A_ci * v_s / (P[I_V_TH] * eta)
    tau_phm = -P[I_V_TH] * (p_h_ - p_0) / (TWO_PI * P[I_ETA_HM])
    tau_fr = P[I_TAU_C] * math.tanh(n_p / P[I_N_EPS]) + P[I_B_P] * TWO_PI * n_p
    tau_el = tau_phm + tau_fr
    return np.array([x_s, v_s, p_ac, p_h_, n_p]), float(tau_el), float(c_no)


def complete_jacobian_fd(
    X: np.ndarray,
    tau_el: float,
    P: np.ndarray,
    mold_arrays: tuple[np.ndarray, np.ndarray, np.ndarray],
    rel_step: float = 1e-6,
) -> np.ndarray:
    """Jacobian ``df/dX`` (5, 5) of the complete model by central differences.

    Step per state ``h_i = rel_step * max(|X_i|, scale_i)`` with the typical magnitudes
    ``scale = [1e-2 m, 1e-2 m/s, 1e6 Pa, 1e6 Pa, 1 rev/s]``.
    """
    xk, kk, mold = mold_arrays
    scale = np.array([1e-2, 1e-2, 1e6, 1e6, 1.0])
    J = np.empty((5, 5))
    for i in range(5):
        hi = rel_step * max(abs(X[i]), scale[i])
        Xp = np.array(X, dtype=np.float64)
        Xm = np.array(X, dtype=np.float64)
        Xp[i] += hi
        Xm[i] -= hi
        J[:, i] = (
            complete_rhs_py(Xp, tau_el, P, xk, kk, mold)
            - complete_rhs_py(Xm, tau_el, P, xk, kk, mold)
        ) / (2.0 * hi)
    return J


def reduced_jacobian_py(
    x: np.ndarray, tau_el: float, c_no: float, P: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Allocating wrapper of :func:`reduced_jacobian`: returns ``(A (3, 3), B (3,))``."""
    A = np.empty((3, 3))
    B = np.empty(3)
    reduced_jacobian(np.asarray(x, dtype=np.float64), float(tau_el), float(c_no), P, A, B)
    return A, B


def eigenvalues_at(
    P: np.ndarray,
    X: np.ndarray,
    tau_el: float,
    mold_arrays: tuple[np.ndarray, np.ndarray, np.ndarray],
) -> tuple[np.ndarray, np.ndarray, float]:
    """Eigenvalues [1/s] of the complete and the reduced model linearised at one point.

    The reduced model is linearised at the same ``(x_s, p_h, n_p)`` with the conductance
    the estimator would see there, eq. (19): ``c_no = q_no / (p_ac - p_0)^(1/n)`` with the
    complete model's flow ``q_no`` and ``p_ac`` from (10). (Using the complete model's own
    ``c_no`` instead would compare two different operating points, because (10) neglects
    the friction force and ``q_no`` grows with ``(p_ac - p_0)^(1/n)``.)

    Returns
    -------
    (numpy.ndarray, numpy.ndarray, float)
        Complete model (5 values), reduced model (3 values), each sorted by real part, and
        the reduced model's ``c_no``.
    """
    xk, kk, mold = mold_arrays
    Jc = complete_jacobian_fd(X, tau_el, P, mold_arrays)
    q_no = melt_flow(mold_conductance(X[X_XS], xk, kk, mold, P), X[X_PAC], P)
    p_ac10 = 2.0 * P[I_A_CI] * (X[X_PH] - P[I_P_0]) / P[I_A_AC] + P[I_P_0]
    c_no = q_no / (p_ac10 - P[I_P_0]) ** (1.0 / P[I_N_FLOW]) if p_ac10 > P[I_P_0] else 0.0
    xr = np.array([X[X_XS], X[X_PH], X[X_NP]])
    Ar, _ = reduced_jacobian_py(xr, tau_el, c_no, P)
    ec = np.linalg.eigvals(Jc)
    er = np.linalg.eigvals(Ar)
    return ec[np.argsort(ec.real)], er[np.argsort(er.real)], float(c_no)
