"""Tests of the load estimator (13), (16b), (17)-(19), App. A, Sec. IV-A (Figs. 5, 6)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from immhil.config import load_controller, load_machine, load_mold
from immhil.control.estimator import (
    E_CNO,
    E_EP,
    E_PH,
    E_QNO,
    LoadEstimator,
    estimator_rk3,
    gain_factor,
)
from immhil.errors import ConfigError
from immhil.plant.drive import InjectionUnit, Sample
from immhil.plant.model import (
    I_A_AC,
    I_A_CI,
    I_N_FLOW,
    I_P_0,
    estimator_phi,
    pack_machine,
    reduced_rhs_py,
)
from immhil.units import BAR, MM

T_S = 1.0e-3


@pytest.fixture(scope="module")
def machine():
    return load_machine("default")


@pytest.fixture(scope="module")
def tuning():
    return load_controller("mpc").estimator


@pytest.fixture(scope="module")
def P(machine):
    return pack_machine(machine)


def p_ac_10(p_h: float, P: np.ndarray) -> float:
    """Antechamber pressure of eq. (10) [Pa]."""
    return 2.0 * P[I_A_CI] * (p_h - P[I_P_0]) / P[I_A_AC] + P[I_P_0]


def speed_setpoint(machine, v_s: float) -> float:
    """Pump speed [rev/s] that displaces the cylinder volume of screw velocity ``v_s`` [m/s]."""
    return 2.0 * machine.screw.A_ci * v_s / machine.pump.V_th


def window_means(t: np.ndarray, y: np.ndarray, t0: float, t1: float, width: float) -> np.ndarray:
    """Means of ``y`` over consecutive windows of ``width`` [s] in ``[t0, t1)``."""
    edges = np.arange(t0, t1 - 0.5 * width, width)
    return np.array([y[(t >= a) & (t < a + width)].mean() for a in edges])


# --- 1. App. A on a synthetic plant that follows (11b) exactly -----------------------------


def synthetic_run(machine, tuning, P, q_no: float, x0: float, p_h0: float, T_end: float):
    """Reduced model (11a), (11b) with (9) at a constant load ``q_no``, integrated finely.

    The conductance is chosen at every instant as ``c_no = q_no / (p_ac - p_0)^(1/n)``, so
    ``melt_flow`` gives exactly ``q_no`` and ``dp_h/dt = Phi_q q_no + Phi_p n_p``. The pump
    speed is the constant ``n_p = -Phi_q q_no / Phi_p`` of the initial point (the pump delivers
    what the moving screw frees), so ``p_h`` stays put while ``x_s`` moves and ``Phi_q(x_s)``
    varies. Returns ``t, e_p, e_q, f`` per sample, ``e_p = p_h(t_k) - p_h_hat(t_k)``.
    """
    Phi_q, Phi_p = estimator_phi(x0, p_h0, P)
    n_p = -Phi_q * q_no / Phi_p
    inv_n = 1.0 / P[I_N_FLOW]

    def rhs(_t: float, y: np.ndarray) -> np.ndarray:
        c_no = q_no / (p_ac_10(y[1], P) - P[I_P_0]) ** inv_n
        return reduced_rhs_py(np.array([y[0], y[1], n_p]), 0.0, c_no, P)[:2]

    n = int(round(T_end / T_S))
    t = np.arange(n + 1) * T_S
    sol = solve_ivp(rhs, (0.0, t[-1]), [x0, p_h0], t_eval=t, method="DOP853", rtol=1e-12,
                    atol=[1e-12, 1e-6])  # fmt: skip
    assert sol.success
    x_s, p_h = sol.y
    est = LoadEstimator(machine, tuning, T_S)
    est.reset(x_s[0], p_h[0])
    out = np.empty((n, 3))
    for k in range(n):
        e_p = p_h[k] - est.p_h_hat
        est.update(x_s[k], p_h[k], n_p)
        out[k] = (e_p, q_no - est.q_no_hat, est.f)
    return t[:n], out[:, 0], out[:, 1], out[:, 2], x_s, p_h


def slow_eigenvalue(P, est: LoadEstimator, x_s: float, p_h: float, f: float) -> float:
    """The eigenvalue of (37) closest to 0 [1/s]."""
    Phi_q, _ = estimator_phi(x_s, p_h, P)
    A = np.array([[-est.lambda_p, Phi_q], [-f * est.lambda_q * Phi_q, 0.0]])
    return float(np.max(np.linalg.eigvals(A).real))


def test_error_system_converges_for_constant_load_fast_and_slow(machine, tuning, P):
    est = LoadEstimator(machine, tuning, T_S)
    x0, p_h0 = 100 * MM, 100 * BAR
    # fast screw: q_no = 0.4 q_ref, v_s ~ -50 mm/s > v_s,q1 = 25 mm/s, so f = 1
    q_fast = 0.4 * est.q_ref
    t, ep_f, eq_f, f_f, x_f, p_f = synthetic_run(machine, tuning, P, q_fast, x0, p_h0, 0.6)
    # slow screw: q_no = 0.01 q_ref, v_s ~ -1.2 mm/s, so f ~ f_min
    q_slow = 0.01 * est.q_ref
    ts, ep_s, eq_s, f_s, x_sl, _ = synthetic_run(machine, tuning, P, q_slow, x0, p_h0, 3.0)

    assert np.all(f_f[20:] == 1.0)
    assert np.all(np.abs(f_s[20:] - tuning.f_min) < 0.01)
    assert np.ptp(p_f) < 1e-3 * BAR and np.ptp(x_f) > 25 * MM  # Phi_q(x_s) really varies

    # fast: after 0.5 s both errors are at round-off level
    late = t >= 0.5
    assert np.max(np.abs(eq_f[late])) < 1e-6 * q_fast
    assert np.max(np.abs(ep_f[late])) < 1e-3  # Pa
    # slow: converges as well, after 3 s
    assert abs(eq_s[-1]) < 1e-4 * q_slow
    assert abs(ep_s[-1]) < 1e-2  # Pa
    # ... but more slowly: after two time constants of the slow case the fast case is far
    # below it
    lam_s0 = slow_eigenvalue(P, est, x0, p_h0, tuning.f_min)
    i = int(round(2.0 / abs(lam_s0) / T_S))
    assert abs(eq_s[i]) / q_slow > 1e3 * abs(eq_f[i]) / q_fast
    assert abs(eq_s[i]) / q_slow > 0.05

    # the decay rate is the slow eigenvalue of (37) at the operating point, measured between
    # 2 and 6 time constants (before round-off), whatever the tuning
    i0, i1 = (int(round(c / abs(lam_s0) / T_S)) for c in (2.0, 6.0))
    rate = math.log(abs(eq_s[i1]) / abs(eq_s[i0])) / (ts[i1] - ts[i0])
    lam = slow_eigenvalue(P, est, x_sl[i0], p_h0, f_s[i0])
    assert rate == pytest.approx(lam, rel=0.05)
    lam_f0 = slow_eigenvalue(P, est, x0, p_h0, 1.0)
    i0, i1 = (int(round(c / abs(lam_f0) / T_S)) for c in (2.0, 6.0))
    rate = math.log(abs(eq_f[i1]) / abs(eq_f[i0])) / (t[i1] - t[i0])
    lam = slow_eigenvalue(P, est, x_f[(i0 + i1) // 2], p_h0, 1.0)
    assert rate == pytest.approx(lam, rel=0.15)
    assert rate < 5.0 * slow_eigenvalue(P, est, x_sl[i0], p_h0, f_s[i0])  # 5x faster


# --- 2. error system matrix (37) --------------------------------------------------------------


def test_error_system_matrix_37_is_hurwitz_and_has_a_common_lyapunov_function(machine, tuning, P):
    est = LoadEstimator(machine, tuning, T_S)
    lp, lq = est.lambda_p, est.lambda_q
    xs = np.linspace(0.0, machine.screw.x_max, 13)
    ps = np.linspace(machine.hydraulics.p_0, machine.hydraulics.p_h_max, 15)
    fs = np.array([tuning.f_min, 0.3, 0.6, 1.0])
    phis = np.array([estimator_phi(x, p, P)[0] for x in xs for p in ps])
    assert np.all(phis < 0.0)  # more melt out of the nozzle lowers p_h
    h = est.T_s
    for Phi_q in phis:
        for f in fs:
            A = np.array([[-lp, Phi_q], [-f * lq * Phi_q, 0.0]])
            assert np.max(np.linalg.eigvals(A).real) < 0.0
            # and the RK3 discretisation (stability polynomial of any 3-stage RK3) is stable
            hA = h * A
            R = np.eye(2) + hA + hA @ hA / 2.0 + hA @ hA @ hA / 6.0
            assert np.max(np.abs(np.linalg.eigvals(R))) < 1.0

    # App. A: a G = [[a1/(2 lp), -a2], [-a2, a3/lq]] > 0 with H = -(GA + A^T G) > 0 on the
    # whole range. Here G = [[1, s], [s, c/lq]] (a1 = 2 lp, a2 = -s: a2 < 0 since Phi_q < 0 in
    # our sign convention). H is affine in f and in Phi_q separately, so PD at the corners of
    # the (f, Phi_q) box implies PD on it; the grid contains the corners.
    Phi = np.abs(phis)[:, None]
    F = np.linspace(tuning.f_min, 1.0, 10)[None, :]
    s0 = math.sqrt(Phi.min() * Phi.max()) / lp
    found = None
    for c in np.linspace(1.0, 3.0, 21):
        for s in s0 * np.logspace(-1.0, 1.0, 41):
            H11 = 2.0 * (lp - s * F * lq * Phi)
            H22 = 2.0 * s * Phi
            H12 = Phi * (1.0 - c * F) + s * lp
            if c / lq > s * s and np.all(H11 > 0.0) and np.all(H11 * H22 - H12**2 > 0.0):
                found = (c, s)
                break
        if found:
            break
    assert found is not None
    c, s = found
    G = np.array([[1.0, s], [s, c / lq]])
    assert np.all(np.linalg.eigvalsh(G) > 0.0)
    for Phi_q in phis[[0, -1, int(np.argmin(phis)), int(np.argmax(phis))]]:
        for f in (tuning.f_min, 1.0):
            A = np.array([[-lp, Phi_q], [-f * lq * Phi_q, 0.0]])
            H = -(G @ A + A.T @ G)
            assert np.all(np.linalg.eigvalsh(H) > 0.0)


def test_kutta_rk3_is_third_order_against_exact_zoh_solution(machine, tuning, P):
    """One step of :func:`estimator_rk3` vs. the matrix exponential of the held linear ODE."""
    est = LoadEstimator(machine, tuning, T_S)
    x_s, p_h, n_p, v_s = 60 * MM, 50 * BAR, -20.0, -0.03
    Phi_q, Phi_p = estimator_phi(x_s, p_h, P)
    f = gain_factor(v_s, est.v_sq1, est.f_min)
    assert f == 1.0
    # z = [p_h_hat, q_no_hat, 1]: dz/dt = M z with the held measurements
    M = np.array(
        [
            [-est.lambda_p, Phi_q, Phi_p * n_p + est.lambda_p * p_h],
            [-f * est.lambda_q * Phi_q, 0.0, f * est.lambda_q * Phi_q * p_h],
            [0.0, 0.0, 0.0],
        ]
    )
    z0 = np.array([p_h - 0.5 * BAR, 0.3 * est.q_ref, 1.0])
    errors = []
    for h in (1e-4, 5e-5):
        e = z0[:2].copy()
        ep = estimator_rk3(e, x_s, p_h, n_p, v_s, h, est.lambda_p, est.lambda_q, est.v_sq1,
                           est.f_min, P)  # fmt: skip
        assert ep == p_h - z0[0]
        exact = expm(M * h) @ z0
        errors.append(abs(e[1] - exact[1]) / (0.3 * est.q_ref))
    assert errors[0] / errors[1] == pytest.approx(16.0, rel=0.1)  # local error O(h^4)


# --- 3. Fig. 5: filling runs on the complete plant ---------------------------------------------


def plant_run(
    machine,
    tuning,
    mold: str,
    x_start: float,
    setpoint: Callable[[int, Sample], float],
    n: int,
    seed: int = 7,
) -> dict[str, np.ndarray]:
    """Complete plant with drive and sensor noise, estimator on the noisy x_s, p_h.

    SYNC order: advance, sample, estimator update, latch. Columns per sample ``t_k``: true
    ``x_s``, ``p_h``, ``q_no``; ``p_hat`` = the estimator's prediction for ``t_k`` (from the
    update at ``t_{k-1}``); ``q_hat`` after the update at ``t_k``.
    """
    u = InjectionUnit(machine, load_mold(mold), x_start, seed=seed)
    est = LoadEstimator(machine, tuning, machine.drive.T_s)
    s = u.sample()
    est.reset(*u.noisy(s))
    rows = np.empty((n, 6))
    for k in range(n):
        u.advance()
        s = u.sample()
        x_m, p_m = u.noisy(s)
        p_pred = est.p_h_hat
        est.update(x_m, p_m, s.n_p)
        u.latch(setpoint(k, s))
        rows[k] = ((k + 1) * u.T_s, s.x_s, s.p_h, u.q_no, est.q_no_hat, p_pred)
    names = ("t", "x_s", "p_h", "q_no", "q_hat", "p_hat")
    out = {name: rows[:, i] for i, name in enumerate(names)}
    out["q_ref"] = np.array(est.q_ref)
    return out


def test_fig5_filling_late_rise_mold(machine, tuning):
    """Constant speed setpoint (-60 mm/s) into the late-rise mold, noisy x_s and p_h.

    The true q_no steps up from 0 while the melt is compressed (t < 0.3 s, cf. the open
    non-return valve phase of Fig. 5) and dips from 95 to ~20 cm^3/s when the conductance
    drops 1.4 -> 0.6 -> 0.02 (x_s 60 -> 28 mm, t = 1.0 ... 1.6 s).
    """
    n_d = speed_setpoint(machine, -60 * MM)
    r = plant_run(machine, tuning, "late-rise", 120 * MM, lambda k, s: n_d, 1750)
    t, q, qh, q_ref = r["t"], r["q_no"], r["q_hat"], float(r["q_ref"])
    assert r["x_s"][-1] < 25 * MM and q.max() > 0.45 * q_ref

    # after a settling time of 0.45 s, steady flow (k = 1.4): 50 ms window means agree to
    # 0.5 % of q_ref. The friction of the complete model shifts p_ac by ~10 bar against (10);
    # it cancels in the stationary balance and only biases transients (by ~1 % via beta_ac).
    err_steady = window_means(t, qh - q, 0.45, 1.0, 0.05)
    assert np.max(np.abs(err_steady)) < 0.005 * q_ref
    # through the conductance drop the estimate lags the true flow by < 6 % of q_ref and
    # follows the dip down to < 0.25 q_ref
    err_drop = window_means(t, qh - q, 1.0, 1.75, 0.05)
    assert np.max(np.abs(err_drop)) < 0.06 * q_ref
    assert window_means(t, qh, 1.5, 1.7, 0.02).min() < 0.25 * q_ref
    # single samples are noisy but stay close (noise: 2 um, 0.05 bar)
    late = (t >= 0.45) & (t < 1.0)
    assert np.std(qh[late] - q[late]) < 0.005 * q_ref

    # p_h_hat tracks p_h: one-step prediction error vs. the true pressure
    dp = r["p_hat"] - r["p_h"]
    assert np.sqrt(np.mean(dp[t >= 0.05] ** 2)) < 0.15 * BAR
    assert np.max(np.abs(dp[t >= 0.05])) < 1.0 * BAR


def test_fig5_step_in_q_no_settles(machine, tuning):
    """Plate mold, speed setpoint step -60 -> -100 mm/s at t = 0.6 s: a step of q_no."""
    n1, n2 = speed_setpoint(machine, -60 * MM), speed_setpoint(machine, -100 * MM)
    r = plant_run(machine, tuning, "plate", 120 * MM, lambda k, s: n1 if k < 600 else n2, 950)
    t, q, qh, q_ref = r["t"], r["q_no"], r["q_hat"], float(r["q_ref"])
    before, after = (t >= 0.45) & (t < 0.6), (t >= 0.8) & (t < 0.95)
    assert q[after].mean() - q[before].mean() > 0.25 * q_ref  # a real step
    assert r["x_s"][-1] > 45 * MM  # still in the k = 1 part of the plate mold
    # settled before the step and 0.2 s after it: window means within 0.5 % of q_ref
    for t0, t1 in ((0.45, 0.6), (0.8, 0.95)):
        assert np.max(np.abs(window_means(t, qh - q, t0, t1, 0.05))) < 0.005 * q_ref
    # in between the estimate lags (it is a first-order-like response, not a jump)
    transient = (t >= 0.6) & (t < 0.8)
    assert np.max(np.abs(qh[transient] - q[transient])) > 0.02 * q_ref
    dp = r["p_hat"] - r["p_h"]
    assert np.sqrt(np.mean(dp[t >= 0.05] ** 2)) < 0.15 * BAR


# --- 4. Fig. 6: melt cushion ------------------------------------------------------------------


def test_fig6_melt_cushion_estimate_stays_bounded(machine, tuning):
    """Closed nozzle (q_no = 0): compress at -20 mm/s to 40 bar, hold, -50 mm/s to 80 bar,
    hold. ``q_no_hat`` stays within 2 % of q_ref and returns to ~0 in the holds."""
    n_slow, n_fast = speed_setpoint(machine, -20 * MM), speed_setpoint(machine, -50 * MM)
    phase = {"k_hold1": None, "k_hold2": None}

    def setpoint(k: int, s: Sample) -> float:
        if phase["k_hold1"] is None:
            if s.p_h < 40 * BAR:
                return n_slow
            phase["k_hold1"] = k
        if k < phase["k_hold1"] + 600:
            return 0.0
        if phase["k_hold2"] is None:
            if s.p_h < 80 * BAR:
                return n_fast
            phase["k_hold2"] = k
        return 0.0

    r = plant_run(machine, tuning, "melt-cushion", 90 * MM, setpoint, 2000)
    t, q, qh, q_ref = r["t"], r["q_no"], r["q_hat"], float(r["q_ref"])
    assert np.all(q == 0.0)
    assert phase["k_hold2"] is not None and r["p_h"][-1] > 79 * BAR  # both phases happened
    # bounded: spikes at the compression starts stay below 5 % of q_ref (the paper's Fig. 6
    # shows such spikes too; measured 3.7 % with the default p_ref = 100 bar)
    assert np.max(np.abs(qh)) < 0.05 * q_ref
    # at the end of the second hold (f = f_min, slow) the estimate has decayed
    assert abs(qh[t >= 1.8].mean()) < 0.005 * q_ref
    dp = r["p_hat"] - r["p_h"]
    assert np.sqrt(np.mean(dp**2)) < 0.15 * BAR
    assert np.max(np.abs(dp)) < 1.0 * BAR


# --- 5. c_no of (19), guard, reset --------------------------------------------------------------


def test_c_no_estimate_formula_guard_and_reset(machine, tuning, P):
    est = LoadEstimator(machine, tuning, T_S)
    inv_n = 1.0 / P[I_N_FLOW]
    # a load: screw moving, pressure constant -> q_no_hat > 0; check (19) at normal pressures
    for p_h in (20 * BAR, 50 * BAR, 150 * BAR):
        est.reset(80 * MM, p_h)
        for k in range(300):
            est.update(80 * MM - 0.05 * k * T_S, p_h, speed_setpoint(machine, -0.05))
        assert est.q_no_hat > 0.0
        expected = est.q_no_hat / (p_ac_10(p_h, P) - P[I_P_0]) ** inv_n
        assert est.c_no_hat == pytest.approx(expected, rel=1e-12, abs=0.0)

    # pressure rising faster than the model explains with q_no = 0 -> negative estimate; the
    # sign is not clamped and carries over to c_no_hat
    est.reset(80 * MM, 30 * BAR)
    for k in range(200):
        p_h = 30 * BAR + 20 * BAR * k * T_S  # 20 bar/s with the pump at rest
        est.update(80 * MM, p_h, 0.0)
    assert est.q_no_hat < 0.0 and est.c_no_hat < 0.0
    expected = est.q_no_hat / (p_ac_10(p_h, P) - P[I_P_0]) ** inv_n
    assert est.c_no_hat == pytest.approx(expected, rel=1e-12, abs=0.0)

    # near (and, with noise, below) ambient pressure the guard dp_min bounds c_no_hat
    p_0 = machine.hydraulics.p_0
    bound = None
    for p_h in (p_0 - 0.2 * BAR, p_0, p_0 + 1.0, p_0 + 0.05 * BAR):
        est.reset(80 * MM, 30 * BAR)
        for k in range(100):
            est.update(80 * MM - 0.05 * k * T_S, 30 * BAR, speed_setpoint(machine, -0.05))
        est.update(80 * MM - 0.05 * 100 * T_S, p_h, speed_setpoint(machine, -0.05))
        assert math.isfinite(est.c_no_hat)
        bound = abs(est.q_no_hat) / est.dp_min**inv_n
        assert abs(est.c_no_hat) == pytest.approx(bound, rel=1e-12, abs=0.0)
    assert est.dp_min == 10 * BAR
    # above the guard the formula is back
    est.update(80 * MM, p_0 + 2.0 * BAR, 0.0)
    expected = est.q_no_hat / (p_ac_10(p_0 + 2.0 * BAR, P) - P[I_P_0]) ** inv_n
    assert est.c_no_hat == pytest.approx(expected, rel=1e-12, abs=0.0)

    # reset restores the initial state exactly
    fresh = LoadEstimator(machine, tuning, T_S)
    fresh.reset(70 * MM, 40 * BAR)
    est.reset(70 * MM, 40 * BAR)
    assert np.array_equal(est.S, fresh.S)
    assert (est.p_h_hat, est.q_no_hat, est.c_no_hat, est.v_s_hat, est.e_p) == (
        40 * BAR,
        0.0,
        0.0,
        0.0,
        0.0,
    )
    assert est.S[E_PH] == 40 * BAR and est.S[E_QNO] == 0.0 and est.S[E_CNO] == 0.0


def test_velocity_estimate_and_innovation(machine, tuning):
    est = LoadEstimator(machine, tuning, T_S)
    est.reset(100 * MM, 30 * BAR)
    for k in range(200):  # 20 T_v: the low-pass has settled
        est.update(100 * MM - 0.01 * k * T_S, 30 * BAR, 0.0)
    assert est.v_s_hat == pytest.approx(-0.01, rel=1e-6)
    assert est.f == pytest.approx((0.01 / est.v_sq1) ** 2 + est.f_min, rel=1e-5)  # eq. (18)
    p_pred = est.p_h_hat
    est.update(100 * MM - 0.01 * 200 * T_S, 31 * BAR, 0.0)
    assert est.e_p == 31 * BAR - p_pred
    assert est.S[E_EP] == est.e_p


def test_invalid_arguments_raise_config_error(machine, tuning):
    with pytest.raises(ConfigError):
        LoadEstimator(machine, tuning, 0.0)
    with pytest.raises(ConfigError):
        LoadEstimator(machine, tuning, T_S, dp_min=-1.0)
    with pytest.raises(ConfigError):  # lambda_p T_s beyond the RK3 stability interval
        LoadEstimator(machine, tuning, 3.0e-3)


# --- 6. determinism -----------------------------------------------------------------------------


def test_two_runs_with_same_inputs_are_bitwise_equal(machine, tuning):
    def run() -> np.ndarray:
        u = InjectionUnit(machine, load_mold("plate"), 120 * MM, seed=11)
        est = LoadEstimator(machine, tuning, T_S)
        est.reset(*u.noisy(u.sample()))
        n_d = speed_setpoint(machine, -80 * MM)
        states = np.empty((400, est.S.size))
        for k in range(400):
            u.advance()
            s = u.sample()
            x_m, p_m = u.noisy(s)
            est.update(x_m, p_m, s.n_p)
            u.latch(n_d)
            states[k] = est.S
        return states

    a, b = run(), run()
    assert a.tobytes() == b.tobytes()
    assert np.all(np.isfinite(a)) and np.ptp(a[:, E_QNO]) > 0.0
