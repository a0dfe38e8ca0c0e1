"""Tests of the complete model (1)-(6), the reduced model (9)-(12) and their Jacobians."""

from __future__ import annotations

import math

import numpy as np
import pytest

from immhil.config import load_machine, load_mold
from immhil.plant import model as M
from immhil.units import BAR, MM

FILL = dict(x_s=50 * MM, v_s=-48 * MM, p_h=45 * BAR)  # the reference filling point


@pytest.fixture(scope="module")
def P() -> np.ndarray:
    return M.pack_machine(load_machine("default"))


@pytest.fixture(scope="module")
def plate() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return M.pack_mold(load_mold("plate"))


def fd_jacobian(P, x, tau, c_no):
    """Central differences of the reduced rhs, relative steps per state."""
    scale = np.array([1e-2, 1e6, 1.0])
    A = np.empty((3, 3))
    for i in range(3):
        h = 1e-6 * max(abs(x[i]), scale[i])
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        A[:, i] = (M.reduced_rhs_py(xp, tau, c_no, P) - M.reduced_rhs_py(xm, tau, c_no, P)) / (
            2 * h
        )
    h = 1e-3
    B = (M.reduced_rhs_py(x, tau + h, c_no, P) - M.reduced_rhs_py(x, tau - h, c_no, P)) / (2 * h)
    return A, B


@pytest.mark.parametrize(
    ("x_s", "p_h", "n_p", "tau", "c_no_scale"),
    [
        (0.05, 45e5, -15.0, -40.0, 1.0),
        (0.10, 20e5, -40.0, -100.0, 3.0),
        (0.02, 80e5, -2.0, 10.0, 0.05),
        (0.03, 30e5, 0.3, -25.0, 0.0),  # melt cushion, |n_p| inside the friction smoothing
        (0.12, 5e5, 10.0, 5.0, 1.0),  # sucking back
    ],
)
def test_reduced_jacobian_matches_finite_differences(P, x_s, p_h, n_p, tau, c_no_scale):
    _, _, c_fill = M.steady_state(P, FILL["x_s"], FILL["v_s"], p_h=FILL["p_h"])
    c_no = c_fill * c_no_scale
    x = np.array([x_s, p_h, n_p])
    A, B = M.reduced_jacobian_py(x, tau, c_no, P)
    A_fd, B_fd = fd_jacobian(P, x, tau, c_no)
    # compare column-scaled so that entries of very different units are weighed alike
    scale = np.array([1e-2, 1e6, 10.0])
    np.testing.assert_allclose(
        A * scale, A_fd * scale, rtol=1e-5, atol=1e-6 * np.abs(A_fd * scale).max()
    )
    np.testing.assert_allclose(B, B_fd, rtol=1e-8)


def test_estimator_phi_is_the_reduced_pressure_equation(P):
    """(13a) without correctors is (11b): dp_h/dt = Phi_q q_no + Phi_p n_p."""
    _, _, c_no = M.steady_state(P, FILL["x_s"], FILL["v_s"], p_h=FILL["p_h"])
    rng = np.random.default_rng(1)
    for _ in range(20):
        x = np.array([rng.uniform(0.01, 0.14), rng.uniform(2e5, 150e5), rng.uniform(-50, 20)])
        dx = M.reduced_rhs_py(x, 0.0, c_no, P)
        Phi_q, Phi_p = M.estimator_phi(x[0], x[1], P)
        p_ac = 2 * P[M.I_A_CI] * (x[1] - P[M.I_P_0]) / P[M.I_A_AC] + P[M.I_P_0]
        q_no = M.melt_flow(c_no, p_ac, P)
        assert dx[1] == pytest.approx(Phi_q * q_no + Phi_p * x[2], rel=1e-10, abs=1e-3)
        assert Phi_q < 0.0 and Phi_p < 0.0  # flow out lowers p_h, n_p < 0 raises it


def test_steady_state_balances_pump_screw_and_mold(P, plate):
    X, tau, c_no = M.steady_state(P, 0.08, -0.1, mold_arrays=plate)
    dX = M.complete_rhs_py(X, tau, P, *plate)
    assert dX[0] == pytest.approx(-0.1)
    # residuals at rounding level: m/s^2, Pa/s, Pa/s, rev/s^2
    assert np.all(np.abs(dX[1:]) < [1e-9, 1e-3, 1e-3, 1e-9])
    A_ac, A_ci = P[M.I_A_AC], P[M.I_A_CI]
    eta = 1 - P[M.I_C_VOL] * X[3]
    # the pump delivers what the cylinders take; the mold takes what the screw displaces
    assert P[M.I_V_TH] * -X[4] * eta == pytest.approx(2 * A_ci * 0.1, rel=1e-12)
    q = M.melt_flow(M.mold_conductance(0.08, *plate, P), X[2], P)
    assert q == pytest.approx(A_ac * 0.1, rel=1e-12)
    assert 40 * BAR < X[3] < 70 * BAR  # the plate mold sits near the paper's limits at 100 mm/s


def simulate_complete(P, mold_arrays, X0, tau_of_t, t_end, h=1e-4):
    X = np.array(X0, dtype=float)
    work = np.zeros((5, 5))
    n = round(t_end / h)
    out = np.empty((n + 1, 5))
    out[0] = X
    for i in range(n):
        M.complete_rk4(X, tau_of_t(i * h), h, P, *mold_arrays, work)
        out[i + 1] = X
    return out


def simulate_reduced(P, mold_arrays, x0, tau_of_t, t_end, h=1e-4):
    """RK4 of (12) with c_no(x_s) taken from the mold table at every stage."""
    xk, kk, mold = mold_arrays
    x = np.array(x0, dtype=float)
    n = round(t_end / h)
    out = np.empty((n + 1, 3))
    out[0] = x
    for i in range(n):
        t = i * h
        tau_t = tau_of_t(t)  # zero-order hold like the complete model

        def g(y, tau_t=tau_t):
            c = M.mold_conductance(y[0], xk, kk, mold, P)
            return M.reduced_rhs_py(y, tau_t, c, P)

        k1 = g(x)
        k2 = g(x + 0.5 * h * k1)
        k3 = g(x + 0.5 * h * k2)
        k4 = g(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out[i + 1] = x
    return out


def test_mass_balance_over_a_stroke(P, plate):
    """Oil pumped = cylinder volume gained + oil compressed; melt displaced = flow + compressed."""
    X0, tau0, _ = M.steady_state(P, 0.10, -0.05, mold_arrays=plate)
    h = 5e-5

    def tau(t):
        return tau0 * (1.0 + 0.3 * math.sin(20 * t))

    out = simulate_complete(P, plate, X0, tau, 0.4, h=h)
    x, v, pac, ph, n = out.T
    A_ci, A_ac = P[M.I_A_CI], P[M.I_A_AC]
    eta = 1 - P[M.I_C_VOL] * ph
    pumped = np.trapezoid(P[M.I_V_TH] * -n * eta, dx=h)
    Vc = P[M.I_V_P] / P[M.I_BETA_P] + 2 * (P[M.I_V_CI0] - A_ci * x) / P[M.I_BETA_CI]
    stored = -2 * A_ci * (x[-1] - x[0]) + np.trapezoid(Vc, ph)
    assert pumped > 1e-4  # a real stroke happened
    assert stored == pytest.approx(pumped, rel=1e-4)
    xk, kk, mold = plate
    q = np.array(
        [
            M.melt_flow(M.mold_conductance(xi, xk, kk, mold, P), pi, P)
            for xi, pi in zip(x, pac, strict=True)
        ]
    )
    b = P[M.I_BETA_0] + P[M.I_BETA_1] * pac + P[M.I_BETA_2] * pac**2
    vol = (P[M.I_X_0] + x + P[M.I_R_S] * (pac + b)) * A_ac / b
    displaced = -A_ac * (x[-1] - x[0])
    assert np.trapezoid(q, dx=h) + np.trapezoid(vol, pac) == pytest.approx(displaced, rel=1e-4)


def _compare_reduced_complete(P, mold_arrays, X0, tau, t_end, skip):
    h = 1e-4
    c = simulate_complete(P, mold_arrays, X0, tau, t_end, h)
    r = simulate_reduced(P, mold_arrays, [X0[0], X0[3], X0[4]], tau, t_end, h)
    i0 = round(skip / h)
    return c[i0:], r[i0:]


def test_reduced_tracks_complete_injection_with_mold(P, plate):
    """Like the paper's Fig. 2: the same torque input, a filling stroke into the plate mold."""
    X0, tau0, _ = M.steady_state(P, 0.11, -0.06, mold_arrays=plate)

    def tau(t):  # accelerate, hold, slow down: the torque of a filling profile
        return tau0 * (1.4 if t < 0.15 else (1.0 if t < 0.4 else 0.7))

    c, r = _compare_reduced_complete(P, plate, X0, tau, 0.7, skip=0.03)
    # The reduced model neglects F_fr, so it runs a little lighter (the paper's "small
    # stationary offsets"): within 5 % of the 45 mm stroke and of the 32 rev/s peak speed.
    assert np.max(np.abs(c[:, 0] - r[:, 0])) < 2.5 * MM
    assert np.max(np.abs(c[:, 3] - r[:, 1])) < 2.0 * BAR
    assert np.max(np.abs(c[:, 4] - r[:, 2])) < 1.6  # rev/s
    assert c[0, 3] > 30 * BAR and c[-1, 0] < 0.08  # it was a real filling stroke
    # without friction in the plant, what remains is the singular perturbation error alone
    P0 = P.copy()
    P0[M.I_F_C] = 0.0
    P0[M.I_D_S] = 0.0
    X0, tau0, _ = M.steady_state(P0, 0.11, -0.06, mold_arrays=plate)
    c, r = _compare_reduced_complete(P0, plate, X0, tau, 0.7, skip=0.03)
    assert np.max(np.abs(c[:, 0] - r[:, 0])) < 0.2 * MM
    assert np.max(np.abs(c[:, 3] - r[:, 1])) < 0.5 * BAR
    assert np.max(np.abs(c[:, 4] - r[:, 2])) < 0.2


def test_reduced_tracks_complete_melt_cushion(P):
    """Like the paper's Fig. 3: a closed nozzle (q_no = 0), compression and relief."""
    closed = M.pack_mold(load_mold("melt-cushion"))
    X0 = np.array([45 * MM, 0.0, P[M.I_P_0], P[M.I_P_0], 0.0])

    def tau(t):
        return -20.0 if t < 0.3 else (-40.0 if t < 0.6 else -25.0)

    c, r = _compare_reduced_complete(P, closed, X0, tau, 1.0, skip=0.05)
    assert np.max(np.abs(c[:, 3] - r[:, 1])) < 2.0 * BAR
    assert np.max(np.abs(c[:, 0] - r[:, 0])) < 0.2 * MM
    assert c[:, 3].max() > 30 * BAR  # it was compressed


def test_fast_pair_and_slow_eigenvalues_at_the_filling_point(P):
    X, tau, c_no = M.steady_state(P, FILL["x_s"], FILL["v_s"], p_h=FILL["p_h"])
    ec, er, _ = M.eigenvalues_at(P, X, tau, M.open_mold_arrays(c_no, P))
    fast = ec[np.abs(ec.imag) > 0.0]
    fast = fast[np.argsort(-np.abs(fast.imag))][:2]
    assert np.isclose(fast[0], np.conj(fast[1]))
    slow = np.array([e for e in ec if not np.any(np.isclose(e, fast))])
    assert len(slow) == 3
    assert np.abs(fast[0].imag) > 10 * np.abs(slow).max()
    for e in er:
        d = np.abs(slow - e)
        j = int(np.argmin(d))
        tol = 0.1 if abs(slow[j]) < 1.0 else 0.1 * abs(slow[j])
        assert d[j] <= tol, (e, slow)


def test_no_flow_at_zero_pressure_difference(P):
    assert M.melt_flow(1e-26, P[M.I_P_0], P) == 0.0
    assert M.melt_flow(1e-26, P[M.I_P_0] - 1e4, P) == 0.0
    assert M.melt_flow(1e-26, P[M.I_P_0] + 1e6, P) > 0.0


def test_pressures_never_negative_when_the_pump_sucks(P):
    closed = M.pack_mold(load_mold("melt-cushion"))
    X0 = np.array([40 * MM, 0.0, 5 * BAR, 2 * BAR, 0.0])
    out = simulate_complete(P, closed, X0, lambda t: 30.0, 0.5)  # accelerates n_p > 0: suction
    assert out[:, 4].max() > 5.0
    assert out[:, 2].min() >= 0.0 and out[:, 3].min() >= 0.0
    assert out[-1, 3] == 0.0  # the cylinder cavitated instead of going negative


def test_screw_stops_at_the_front_end_stop(P):
    """Driven into the front stop, the screw stays at x_s = 0 while the pump presses it there."""
    wide_open = M.open_mold_arrays(1e-20, P)
    X0, tau0, _ = M.steady_state(P, 5 * MM, -0.08, mold_arrays=wide_open)
    h = 1e-4
    out = simulate_complete(P, wide_open, X0, lambda t: tau0, 0.3, h=h)
    assert out[:, 0].min() >= 0.0
    t = np.arange(out.shape[0]) * h
    pressed = (t > 5 * MM / 0.08 + 0.002) & (out[:, 3] > 10 * BAR)
    assert pressed.sum() * h > 0.05  # pressure built up against the stop for > 50 ms
    assert np.all(out[pressed, 0] == 0.0) and np.all(out[pressed, 1] == 0.0)


def test_eigenvalues_print_round_off_as_zero():
    from immhil.plant.analysis import format_eigenvalues

    text = format_eigenvalues(np.array([2.396e-15, -7.56, -35.64 + 653.4j, -35.64 - 653.4j]))
    assert text == "{0, -7.56, -35.64 +- 653.4i}"
