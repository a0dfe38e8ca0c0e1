"""Tests of the Riccati recursion (App. B) against a dense KKT solve of the QP (36)."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numba import njit

from immhil.control.riccati import (
    RICCATI_NONFINITE,
    RICCATI_NONPOSITIVE_CURVATURE,
    RICCATI_OK,
    RiccatiWorkspace,
    qp_cost,
    riccati_solve,
)

RTOL = 1e-9


class QP(NamedTuple):
    """Stage data of (36) in the array layout of :func:`riccati_solve`."""

    Phi: np.ndarray  # (N, ns, ns)
    Gam: np.ndarray  # (N, ns)
    Omega: np.ndarray  # (N+1, ns, ns)
    g: np.ndarray  # (N+1, ns)
    b: np.ndarray  # (N+1, ns)
    R: np.ndarray  # (N+1,)
    d: np.ndarray  # (N+1,)
    c: np.ndarray  # (N+1, ns)

    @property
    def N(self) -> int:
        return self.Gam.shape[0]

    @property
    def ns(self) -> int:
        return self.Gam.shape[1]


# --------------------------------------------------------------------------------------------
# problem generators
# --------------------------------------------------------------------------------------------


def random_qp(
    rng: np.random.Generator, N: int, ns: int, *, remark5: bool = False, frozen: bool = False
) -> QP:
    """A well-conditioned random QP (36).

    Every stage Hessian ``[[Omega_j, b_j], [b_j^T, R_j]] = M M^T + 0.1 I (+ e e^T)`` is positive
    definite with ``R_j >= 1``, hence so is the reduced Hessian. ``remark5`` sets
    ``Omega_0 = 0, g_0 = 0`` as in Remark 5 of the paper.
    """
    rho = rng.uniform(0.5, 1.3)  # spectral radius of Phi roughly rho: stable and unstable cases
    Phi = rng.normal(size=(1 if frozen else N, ns, ns)) * rho / math.sqrt(ns)
    Gam = rng.normal(size=(1 if frozen else N, ns))
    if frozen:
        Phi = np.repeat(Phi, N, axis=0)
        Gam = np.repeat(Gam, N, axis=0)
    M = rng.normal(size=(N + 1, ns + 1, ns + 1)) / math.sqrt(ns + 1)
    H = M @ M.transpose(0, 2, 1) + 0.1 * np.eye(ns + 1)
    Omega = np.ascontiguousarray(H[:, :ns, :ns])
    b = np.ascontiguousarray(H[:, :ns, ns])
    R = H[:, ns, ns] + 1.0
    g = rng.normal(size=(N + 1, ns))
    d = rng.normal(size=N + 1)
    c = rng.normal(size=(N + 1, ns))
    b[N] = 0.0
    R[N] = 0.0
    d[N] = 0.0
    c[0] = 0.0
    if remark5:
        Omega[0] = 0.0
        g[0] = 0.0
    return QP(Phi, Gam, Omega, g, b, R, d, c)


T_P = 0.01
P_REF = 2e7


def application_qp(rng: np.random.Generator, *, per_stage: bool = False) -> QP:
    """QP (36) shaped like the application: ``ns = 7``, ``N = 6``, ``s = [x, y, z]``.

    ``x = [x_s (m), p_h (Pa), n_p (rev/s)]``, ``Phi = [[Phi_x, 0, 0], [I, 0, 0], [0, 0, 0]]``,
    ``Gam = [Gam_x; 0; 1]`` with ``Phi_x = I + T_p A``; the cost is the Gauss-Newton model of
    (25) with penalty weights of very different scales (``1/p_ref^2`` with ``p_ref = 2e7``,
    ``1/T_p^2`` for the rate penalties), switched on and off stage by stage like active and
    inactive penalty functions. ``Omega_0 = 0``, ``g_0 = 0`` (Remark 5).
    """
    N, nx = 6, 3
    ns = 2 * nx + 1
    A = np.array([[0.0, -1e-3, -2e-3], [0.0, -25.0, -2.6e6], [0.0, 5e-5, -0.4]])
    Gam_x = T_P * np.array([0.0, 0.0, 3.2])
    Phi = np.zeros((N, ns, ns))
    Gam = np.zeros((N, ns))
    for j in range(N):
        Aj = A * (1.0 + 0.05 * rng.standard_normal((nx, nx))) if per_stage else A
        Phi[j, :nx, :nx] = np.eye(nx) + T_P * Aj
        Phi[j, nx : 2 * nx, :nx] = np.eye(nx)
        Gam[j, :nx] = Gam_x * (1.0 + 0.05 * rng.standard_normal()) if per_stage else Gam_x
        Gam[j, ns - 1] = 1.0
    Omega = np.zeros((N + 1, ns, ns))
    g = np.zeros((N + 1, ns))
    b = np.zeros((N + 1, ns))
    R = np.zeros(N + 1)
    d = np.zeros(N + 1)
    xs, ph, npp, yxs, ynp, z = 0, 1, 2, 3, 5, 6

    def quad(j: int, idx: list[int], coef: list[float], w: float, resid: float) -> None:
        """Add ``w/2 (coef . s[idx] - ...)^2`` linearised with residual ``resid``."""
        v = np.zeros(ns)
        v[idx] = coef
        Omega[j] += w * np.outer(v, v)
        g[j] += w * resid * v

    Q_xs, R_tau, tau_ref = 1e5, 1e-2, 100.0
    for j in range(N + 1):
        if j > 0:  # Remark 5: no weighting of s_0
            quad(j, [xs], [1.0], Q_xs, rng.normal(scale=1e-3))
            if rng.random() < 0.6:  # pressure penalty P_ph active
                quad(j, [ph], [1.0], 1e2 / P_REF**2, rng.normal(scale=1e6))
            if rng.random() < 0.5:  # speed penalty P_np
                quad(j, [npp], [1.0], 1.0 / 50.0**2, rng.normal(scale=5.0))
            if rng.random() < 0.5:  # acceleration penalty on (n_p - y_np)/T_p
                quad(j, [npp, ynp], [1.0, -1.0], 1.0 / (1e3 * T_P) ** 2, rng.normal(0.0, 1.0))
            if rng.random() < 0.5:  # velocity penalty P_vs on (x_s - y_xs)/T_p
                quad(j, [xs, yxs], [1.0, -1.0], 1e4 / T_P**2, rng.normal(scale=1e-4))
        if j < N:  # smoothness R_tau (tau_j - z_j)^2 and torque penalty P_tau
            e_tau = rng.normal(scale=5.0)
            w_tau = 1e2 / tau_ref**2 if rng.random() < 0.5 else 0.0
            R[j] = R_tau + w_tau
            d[j] = R_tau * e_tau + w_tau * rng.normal(scale=20.0)
            if j > 0:
                Omega[j, z, z] += R_tau
                g[j, z] -= R_tau * e_tau
            b[j, z] = -R_tau
    c = np.zeros((N + 1, ns))
    c[1:, :nx] = rng.normal(size=(N, nx)) * np.array([1e-5, 1e4, 0.1])
    c[1:, nx : 2 * nx] = rng.normal(size=(N, nx)) * np.array([1e-5, 1e4, 0.1])
    c[1:, z] = rng.normal(size=N)
    return QP(Phi, Gam, Omega, g, b, R, d, c)


# --------------------------------------------------------------------------------------------
# dense reference
# --------------------------------------------------------------------------------------------


def dense_kkt(qp: QP) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Stacked Hessian ``H``, gradient ``f``, constraint matrix ``A`` and rhs ``e`` of (36).

    Variables ``z = [ds_0, ..., ds_N, dtau_0, ..., dtau_{N-1}]``; constraints ``A z = e`` are
    ``ds_0 = 0`` (36c) and ``ds_{j+1} - Phi_j ds_j - Gam_j dtau_j = -c_{j+1}`` (36b).
    Returns ``H, f, A, e`` and the Lagrangian-row layout is ``H z + f + A^T lam = 0``.
    """
    N, ns = qp.N, qp.ns
    n = (N + 1) * ns + N
    m = (N + 1) * ns
    H = np.zeros((n, n))
    f = np.zeros(n)
    A = np.zeros((m, n))
    e = np.zeros(m)

    def S(j: int) -> slice:
        return slice(j * ns, (j + 1) * ns)

    for j in range(N + 1):
        H[S(j), S(j)] = 0.5 * (qp.Omega[j] + qp.Omega[j].T)
        f[S(j)] = qp.g[j]
        if j < N:
            u = (N + 1) * ns + j
            H[u, u] = qp.R[j]
            H[S(j), u] = qp.b[j]
            H[u, S(j)] = qp.b[j]
            f[u] = qp.d[j]
    A[S(0), S(0)] = np.eye(ns)
    for j in range(N):
        rows = S(j + 1)
        A[rows, S(j + 1)] = np.eye(ns)
        A[rows, S(j)] = -qp.Phi[j]
        A[rows, (N + 1) * ns + j] = -qp.Gam[j]
        e[rows] = -qp.c[j + 1]
    return H, f, A, e


def dense_solve(qp: QP, *, equilibrate: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Solve the KKT system of (36) densely; return ``ds (N+1, ns)`` and ``dtau (N,)``.

    With ``equilibrate`` the symmetric KKT matrix is scaled as ``D K D`` by symmetric Ruiz
    iterations (each row and column to unit max norm) before ``numpy.linalg.solve``. This is
    needed for the application-shaped data whose variables and weights span ~20 orders of
    magnitude; the Riccati recursion itself is not scaled.
    """
    H, f, A, e = dense_kkt(qp)
    n, m = H.shape[0], A.shape[0]
    Kkt = np.block([[H, A.T], [A, np.zeros((m, m))]])
    rhs = np.concatenate([-f, e])
    D = np.ones(n + m)
    if equilibrate:
        Ks = Kkt.copy()
        for _ in range(50):
            s = np.sqrt(np.max(np.abs(Ks), axis=1))
            s[s == 0.0] = 1.0
            D /= s
            Ks = Ks / s[:, None] / s[None, :]
            if np.all(np.abs(s - 1.0) < 1e-3):
                break
        Kkt = D[:, None] * Kkt * D[None, :]
    x = D * np.linalg.solve(Kkt, D * rhs)
    N, ns = qp.N, qp.ns
    return x[: (N + 1) * ns].reshape(N + 1, ns), x[(N + 1) * ns : n]


def solve_riccati(qp: QP, r: float = 1.0) -> tuple[int, RiccatiWorkspace]:
    ws = RiccatiWorkspace(qp.N, qp.ns)
    status = ws.solve(*qp, r)
    return status, ws


def assert_close_per_variable(
    ds: np.ndarray, dtau: np.ndarray, ds_ref: np.ndarray, dtau_ref: np.ndarray
) -> None:
    """``|x - x_ref| <= 1e-9 |x_ref| + 1e-9 scale_i`` with ``scale_i`` = max over the stages of
    the reference magnitude of state component ``i`` (resp. of ``dtau``): variables with
    different units are compared against their own scale."""
    tiny = np.finfo(float).tiny
    s_scale = np.maximum(np.max(np.abs(ds_ref), axis=0), tiny)
    u_scale = max(float(np.max(np.abs(dtau_ref))), tiny)
    np.testing.assert_allclose(ds / s_scale, ds_ref / s_scale, rtol=RTOL, atol=RTOL)
    np.testing.assert_allclose(dtau / u_scale, dtau_ref / u_scale, rtol=RTOL, atol=RTOL)


def dynamics_residual(qp: QP, ds: np.ndarray, dtau: np.ndarray) -> float:
    """Max over stages/components of |(36b)| relative to the magnitude of its terms."""
    worst = 0.0
    for j in range(qp.N):
        t1 = qp.Phi[j] @ ds[j]
        t2 = qp.Gam[j] * dtau[j]
        res = qp.c[j + 1] + ds[j + 1] - t1 - t2
        mag = np.abs(qp.c[j + 1]) + np.abs(ds[j + 1]) + np.abs(t1) + np.abs(t2)
        worst = max(worst, float(np.max(np.abs(res) / np.maximum(mag, np.finfo(float).tiny))))
    return worst


# --------------------------------------------------------------------------------------------
# exactness (r = 1)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("N", "ns", "seed"),
    [(1, 1, 0), (1, 3, 1), (2, 2, 2), (6, 7, 3), (6, 7, 4), (8, 5, 5), (20, 4, 6), (6, 1, 7)],
)
@pytest.mark.parametrize("remark5", [False, True])
@pytest.mark.parametrize("frozen", [False, True])
def test_matches_dense_kkt(N: int, ns: int, seed: int, remark5: bool, frozen: bool) -> None:
    qp = random_qp(np.random.default_rng(seed), N, ns, remark5=remark5, frozen=frozen)
    status, ws = solve_riccati(qp)
    assert status == RICCATI_OK
    ds_ref, dtau_ref = dense_solve(qp)
    assert_close_per_variable(ws.ds, ws.dtau, ds_ref, dtau_ref)
    assert np.all(ws.ds[0] == 0.0)


@settings(max_examples=300, deadline=None)
@given(
    N=st.integers(1, 8),
    ns=st.integers(1, 8),
    seed=st.integers(0, 2**63 - 1),
    remark5=st.booleans(),
    frozen=st.booleans(),
)
def test_matches_dense_kkt_hypothesis(
    N: int, ns: int, seed: int, remark5: bool, frozen: bool
) -> None:
    qp = random_qp(np.random.default_rng(seed), N, ns, remark5=remark5, frozen=frozen)
    status, ws = solve_riccati(qp)
    assert status == RICCATI_OK
    ds_ref, dtau_ref = dense_solve(qp)
    assert_close_per_variable(ws.ds, ws.dtau, ds_ref, dtau_ref)


def test_indefinite_stage_hessians_with_positive_reduced_hessian() -> None:
    """Exactness needs only a positive definite reduced Hessian, not convex stages."""
    rng = np.random.default_rng(11)
    N, ns = 6, 4
    done = 0
    for _ in range(50):
        qp = random_qp(rng, N, ns)
        Omega = qp.Omega - 1.0 * np.eye(ns)  # indefinite Omega_j
        qp = qp._replace(Omega=Omega, R=qp.R + 20.0)
        H, _, A, _ = dense_kkt(qp)
        Z = np.linalg.svd(A)[2][A.shape[0] :].T  # null-space basis of the constraints
        if np.min(np.linalg.eigvalsh(Z.T @ H @ Z)) < 0.05:
            continue
        assert np.sum(np.linalg.eigvalsh(Omega)[:, 0] < 0.0) >= N // 2
        status, ws = solve_riccati(qp)
        assert status == RICCATI_OK
        assert_close_per_variable(ws.ds, ws.dtau, *dense_solve(qp))
        done += 1
    assert done >= 5


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("per_stage", [False, True])
def test_application_shaped_matches_dense_kkt(seed: int, per_stage: bool) -> None:
    qp = application_qp(np.random.default_rng(100 + seed), per_stage=per_stage)
    status, ws = solve_riccati(qp)
    assert status == RICCATI_OK
    ds_ref, dtau_ref = dense_solve(qp, equilibrate=True)
    assert_close_per_variable(ws.ds, ws.dtau, ds_ref, dtau_ref)
    assert dynamics_residual(qp, ws.ds, ws.dtau) < 1e-12


def test_comparison_detects_a_wrong_solution() -> None:
    """The per-variable comparison rejects an error of 1e-8 of a variable's own scale."""
    qp = application_qp(np.random.default_rng(5))
    _, ws = solve_riccati(qp)
    ds_ref, dtau_ref = dense_solve(qp)
    for i in range(qp.ns):  # every state component, including the tiny x_s (m)
        ds_bad = ws.ds.copy()
        ds_bad[3, i] += 1e-8 * np.max(np.abs(ds_ref[:, i]))
        with pytest.raises(AssertionError):
            assert_close_per_variable(ds_bad, ws.dtau, ds_ref, dtau_ref)
    dtau_bad = ws.dtau.copy()
    dtau_bad[-1] += 1e-8 * np.max(np.abs(dtau_ref))
    with pytest.raises(AssertionError):
        assert_close_per_variable(ws.ds, dtau_bad, ds_ref, dtau_ref)


def _kkt_residuals(qp: QP, ws: RiccatiWorkspace) -> tuple[float, float]:
    """Relative stationarity and feasibility residuals of the Riccati solution.

    The multipliers are read off the recursion: ``lambda_j = -(P_j ds_j + p_j)`` (the
    negative gradient of the cost-to-go), so this also checks the outputs ``P`` and ``p``.
    """
    H, f, A, e = dense_kkt(qp)
    N, ns = qp.N, qp.ns
    z = np.concatenate([ws.ds.ravel(), ws.dtau])
    lam = -(np.einsum("jab,jb->ja", ws.P, ws.ds) + ws.p).ravel()
    # magnitudes bounding the rounding error of each term, including that of forming lam
    lam_mag = (np.einsum("jab,jb->ja", np.abs(ws.P), np.abs(ws.ds)) + np.abs(ws.p)).ravel()
    stat_mag = np.abs(H) @ np.abs(z) + np.abs(f) + np.abs(A.T) @ lam_mag
    stat = np.abs(H @ z + f + A.T @ lam) / np.maximum(stat_mag, 1e-300)
    feas = np.abs(A @ z - e) / np.maximum(np.abs(A) @ np.abs(z) + np.abs(e), 1e-300)
    assert z.shape[0] == (N + 1) * ns + N
    return float(np.max(stat)), float(np.max(feas))


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("kind", ["random", "application"])
def test_kkt_stationarity_residual(seed: int, kind: str) -> None:
    rng = np.random.default_rng(200 + seed)
    qp = random_qp(rng, 6, 7, remark5=seed % 2 == 0) if kind == "random" else application_qp(rng)
    status, ws = solve_riccati(qp)
    assert status == RICCATI_OK
    stat, feas = _kkt_residuals(qp, ws)
    assert stat < 1e-12
    assert feas < 1e-13
    # P_j symmetric, K_j and k_j consistent with the feedback law of App. B
    np.testing.assert_array_equal(ws.P, ws.P.transpose(0, 2, 1))
    for j in range(qp.N):
        assert ws.dtau[j] == pytest.approx(-ws.K[j] @ ws.ds[j] - ws.k[j], rel=1e-12, abs=1e-300)


def test_kkt_residual_detects_wrong_multipliers() -> None:
    qp = random_qp(np.random.default_rng(3), 6, 7)
    _, ws = solve_riccati(qp)
    ws.p[2, 0] *= 1.0 + 1e-9
    assert _kkt_residuals(qp, ws)[0] > 1e-12


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("kind", ["random", "application"])
def test_optimal_against_feasible_perturbations(seed: int, kind: str) -> None:
    """``cost(z + dz) - cost(z) = 1/2 dz^T H dz > 0`` for every feasible direction ``dz``."""
    rng = np.random.default_rng(300 + seed)
    qp = random_qp(rng, 6, 7) if kind == "random" else application_qp(rng)
    status, ws = solve_riccati(qp)
    assert status == RICCATI_OK
    J0 = qp_cost(ws.ds, ws.dtau, qp.Omega, qp.g, qp.b, qp.R, qp.d)
    zero_g, zero_d = np.zeros_like(qp.g), np.zeros_like(qp.d)
    for _ in range(20):
        # feasible direction: ds_0 = 0 and the homogeneous dynamics (36b) with c = 0
        du = rng.normal(size=qp.N) * np.max(np.abs(ws.dtau)) * rng.uniform(1e-3, 1.0)
        dsv = np.zeros_like(ws.ds)
        for j in range(qp.N):
            dsv[j + 1] = qp.Phi[j] @ dsv[j] + qp.Gam[j] * du[j]
        J1 = qp_cost(ws.ds + dsv, ws.dtau + du, qp.Omega, qp.g, qp.b, qp.R, qp.d)
        curv = qp_cost(dsv, du, qp.Omega, zero_g, qp.b, qp.R, zero_d)  # 1/2 dz^T H dz
        assert curv > 0.0
        assert J1 > J0
        assert J1 - J0 == pytest.approx(curv, rel=1e-6, abs=1e-9 * abs(J0))


def test_qp_cost_matches_dense_form() -> None:
    rng = np.random.default_rng(8)
    qp = random_qp(rng, 5, 3)
    H, f, _, _ = dense_kkt(qp)
    ds = rng.normal(size=(6, 3))
    dtau = rng.normal(size=5)
    z = np.concatenate([ds.ravel(), dtau])
    J = qp_cost(ds, dtau, qp.Omega, qp.g, qp.b, qp.R, qp.d)
    assert J == pytest.approx(0.5 * z @ H @ z + f @ z, rel=1e-12)
    # the stage-N input data do not enter (stage N has no input)
    b, R, d = qp.b.copy(), qp.R.copy(), qp.d.copy()
    b[-1], R[-1], d[-1] = 1.0, 5.0, 3.0
    assert qp_cost(ds, dtau, qp.Omega, qp.g, b, R, d) == J


# --------------------------------------------------------------------------------------------
# input handling
# --------------------------------------------------------------------------------------------


def test_unused_entries_are_ignored() -> None:
    """``c[0]`` and ``b[N], d[N], R[N]`` do not enter (36)."""
    qp = random_qp(np.random.default_rng(9), 6, 7)
    _, ws0 = solve_riccati(qp)
    c, b, R, d = qp.c.copy(), qp.b.copy(), qp.R.copy(), qp.d.copy()
    c[0], b[-1], R[-1], d[-1] = 7.0, 3.0, -4.0, 2.0
    _, ws1 = solve_riccati(qp._replace(c=c, b=b, R=R, d=d))
    np.testing.assert_array_equal(ws0.ds, ws1.ds)
    np.testing.assert_array_equal(ws0.dtau, ws1.dtau)


def test_frozen_jacobians_as_broadcast_view() -> None:
    """``np.broadcast_to(Phi_k, (N, ns, ns))`` (no copy) gives the same result as a copy."""
    qp = random_qp(np.random.default_rng(10), 6, 7, frozen=True)
    _, ws_copy = solve_riccati(qp)
    Phi_v = np.broadcast_to(qp.Phi[0], qp.Phi.shape)
    Gam_v = np.broadcast_to(qp.Gam[0], qp.Gam.shape)
    _, ws_view = solve_riccati(qp._replace(Phi=Phi_v, Gam=Gam_v))
    np.testing.assert_array_equal(ws_copy.ds, ws_view.ds)
    np.testing.assert_array_equal(ws_copy.dtau, ws_view.dtau)


def test_only_symmetric_part_of_omega_is_used() -> None:
    rng = np.random.default_rng(12)
    qp = random_qp(rng, 6, 7)
    skew = rng.normal(size=qp.Omega.shape)
    skew -= skew.transpose(0, 2, 1)
    _, ws_sym = solve_riccati(qp)
    _, ws_ns = solve_riccati(qp._replace(Omega=qp.Omega + skew))
    np.testing.assert_allclose(
        ws_ns.ds, ws_sym.ds, rtol=1e-12, atol=1e-12 * np.abs(ws_sym.ds).max()
    )
    np.testing.assert_allclose(ws_ns.dtau, ws_sym.dtau, rtol=1e-12, atol=1e-12)


def test_workspace_equals_direct_call() -> None:
    qp = random_qp(np.random.default_rng(13), 4, 3)
    status, ws = solve_riccati(qp, 0.8)
    out = [np.empty_like(a) for a in (ws.ds, ws.dtau, ws.P, ws.p, ws.K, ws.k)]
    assert riccati_solve(*qp, 0.8, *out) == status == RICCATI_OK
    for a, b in zip(out, (ws.ds, ws.dtau, ws.P, ws.p, ws.K, ws.k), strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError):
        RiccatiWorkspace(0, 3)


@pytest.mark.parametrize("r", [0.0, -0.5, 1.5, float("nan")])
def test_invalid_radius_raises(r: float) -> None:
    qp = random_qp(np.random.default_rng(14), 3, 2)
    ws = RiccatiWorkspace(3, 2)
    with pytest.raises(ValueError, match="r must be"):
        ws.solve(*qp, r)


@pytest.mark.parametrize("which", ["Phi", "Gam", "Omega", "g", "b", "R", "d", "c", "ds", "K"])
def test_shape_mismatch_raises(which: str) -> None:
    N, ns = 4, 3
    qp = random_qp(np.random.default_rng(15), N, ns)
    ws = RiccatiWorkspace(N, ns)
    args = dict(qp._asdict(), r=1.0, ds=ws.ds, dtau=ws.dtau, P=ws.P, p=ws.p, K=ws.K, k=ws.k)
    args[which] = args[which][:-1]  # one stage short
    with pytest.raises(ValueError):
        riccati_solve(*args.values())
    with pytest.raises(ValueError):
        qp_cost(ws.ds[:-1], ws.dtau, qp.Omega, qp.g, qp.b, qp.R, qp.d)


# --------------------------------------------------------------------------------------------
# eigenvalue scaling r < 1
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("r", [0.95, 0.8, 0.5, 0.2])
@pytest.mark.parametrize("kind", ["random", "application"])
def test_scaled_recursion_is_feasible_not_optimal(r: float, kind: str) -> None:
    rng = np.random.default_rng(int(400 + 100 * r))
    qp = random_qp(rng, 6, 7) if kind == "random" else application_qp(rng)
    status, ws = solve_riccati(qp, r)
    assert status == RICCATI_OK
    for a in (ws.ds, ws.dtau, ws.P, ws.p, ws.K, ws.k):
        assert np.all(np.isfinite(a))
    assert np.all(ws.ds[0] == 0.0)
    # the forward pass uses the unscaled Phi_j, Gam_j: (36b) holds to rounding
    assert dynamics_residual(qp, ws.ds, ws.dtau) < 1e-12
    # ... but the point is no longer the optimum of (36)
    _, ws1 = solve_riccati(qp, 1.0)
    J_r = qp_cost(ws.ds, ws.dtau, qp.Omega, qp.g, qp.b, qp.R, qp.d)
    J_1 = qp_cost(ws1.ds, ws1.dtau, qp.Omega, qp.g, qp.b, qp.R, qp.d)
    assert J_r > J_1 + 1e-9 * abs(J_1)
    assert not np.allclose(ws.dtau, ws1.dtau, rtol=1e-6, atol=0.0)


def test_scaled_gains_place_eigenvalues_inside_radius() -> None:
    """Long horizon: the gain K_0 of the scaled recursion gives rho(Phi - Gam K_0^T) < r."""
    rng = np.random.default_rng(16)
    N, ns = 400, 3
    V = rng.normal(size=(ns, ns))
    Phi_k = V @ np.diag([1.1, 0.95, 0.9]) @ np.linalg.inv(V)
    Gam_k = rng.normal(size=ns)
    qp = QP(
        np.broadcast_to(Phi_k, (N, ns, ns)),
        np.broadcast_to(Gam_k, (N, ns)),
        np.broadcast_to(np.eye(ns), (N + 1, ns, ns)),
        np.zeros((N + 1, ns)),
        np.zeros((N + 1, ns)),
        np.full(N + 1, 10.0),
        np.zeros(N + 1),
        np.zeros((N + 1, ns)),
    )
    radius = {}
    for r in (1.0, 0.6):
        status, ws = solve_riccati(qp, r)
        assert status == RICCATI_OK
        radius[r] = np.max(np.abs(np.linalg.eigvals(Phi_k - np.outer(Gam_k, ws.K[0]))))
    assert radius[1.0] < 1.0
    assert radius[1.0] > 0.6  # so the next assertion is not trivially true
    assert radius[0.6] < 0.6


# --------------------------------------------------------------------------------------------
# failures
# --------------------------------------------------------------------------------------------


def _poisoned_workspace(N: int, ns: int) -> RiccatiWorkspace:
    ws = RiccatiWorkspace(N, ns)
    for a in (ws.ds, ws.dtau, ws.P, ws.p, ws.K, ws.k):
        a.fill(np.nan)
    return ws


@pytest.mark.parametrize("case", ["negative_R", "zero_R_zero_Gam", "concave_terminal", "nan"])
def test_nonpositive_curvature(case: str) -> None:
    N, ns = 6, 7
    qp = random_qp(np.random.default_rng(17), N, ns)
    R, Gam, Omega = qp.R.copy(), qp.Gam.copy(), qp.Omega.copy()
    if case == "negative_R":
        R[2], Gam[2] = -1.0, 0.0
    elif case == "zero_R_zero_Gam":
        R[4], Gam[4] = 0.0, 0.0
    elif case == "concave_terminal":
        Omega[N] = -1e3 * np.eye(ns)
    else:
        Omega[N, 0, 0] = np.nan
    qp = qp._replace(R=R, Gam=Gam, Omega=Omega)
    ws = _poisoned_workspace(N, ns)
    with np.errstate(all="raise"):
        status = ws.solve(*qp, 1.0)
    assert status == RICCATI_NONPOSITIVE_CURVATURE
    np.testing.assert_array_equal(ws.ds, 0.0)  # no step, and no NaN handed back
    np.testing.assert_array_equal(ws.dtau, 0.0)


def test_curvature_zero_up_to_cancellation_is_rejected() -> None:
    """R_j + Gam^T P Gam = 1e-16 relative to its terms is treated as non-positive."""
    N, ns = 1, 2
    qp = random_qp(np.random.default_rng(18), N, ns)
    Omega = qp.Omega.copy()
    Omega[1] = np.eye(ns)
    Gam = np.array([[1.0, 0.0]])
    R = np.array([-1.0 + 1e-16, 0.0])  # den = R_0 + 1 ~ 1e-16
    ws = _poisoned_workspace(N, ns)
    assert ws.solve(*qp._replace(Omega=Omega, Gam=Gam, R=R), 1.0) == RICCATI_NONPOSITIVE_CURVATURE
    R = np.array([-1.0 + 1e-6, 0.0])  # small but genuine curvature is accepted
    assert ws.solve(*qp._replace(Omega=Omega, Gam=Gam, R=R), 1.0) == RICCATI_OK


@pytest.mark.parametrize("field", ["c", "g", "d"])
@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_nonfinite_data_is_reported(field: str, value: float) -> None:
    N, ns = 6, 7
    qp = random_qp(np.random.default_rng(19), N, ns)
    arr = getattr(qp, field).copy()
    arr[3] = value
    ws = _poisoned_workspace(N, ns)
    status = ws.solve(*qp._replace(**{field: arr}), 1.0)
    assert status == RICCATI_NONFINITE
    np.testing.assert_array_equal(ws.ds, 0.0)
    np.testing.assert_array_equal(ws.dtau, 0.0)


# --------------------------------------------------------------------------------------------
# allocation freedom
# --------------------------------------------------------------------------------------------


@njit
def _solve_many(n, Phi, Gam, Omega, g, b, R, d, c, r, ds, dtau, P, p, K, k):  # noqa: ANN001, ANN202
    status = 0
    for _ in range(n):
        status += riccati_solve(Phi, Gam, Omega, g, b, R, d, c, r, ds, dtau, P, p, K, k)
    return status


def test_allocation_free() -> None:
    """The NRT allocation count of n calls inside njit does not grow with n."""
    nrt = pytest.importorskip("numba.core.runtime._nrt_python")
    from numba.core.runtime import rtsys

    qp = random_qp(np.random.default_rng(20), 6, 7)
    ws = RiccatiWorkspace(6, 7)
    args = (*qp, 0.9, ws.ds, ws.dtau, ws.P, ws.p, ws.K, ws.k)
    _solve_many(1, *args)  # compile
    was_enabled = nrt.memsys_stats_enabled()
    nrt.memsys_enable_stats()
    try:
        deltas = []
        for n in (1, 1000):
            before = rtsys.get_allocation_stats()
            assert _solve_many(n, *args) == 0
            after = rtsys.get_allocation_stats()
            deltas.append((after.alloc - before.alloc, after.mi_alloc - before.mi_alloc))
    finally:
        if not was_enabled:
            nrt.memsys_disable_stats()
    assert deltas[0] == deltas[1]


# --------------------------------------------------------------------------------------------
# the augmented model's recursion (riccati_solve(..., augmented=True))
# --------------------------------------------------------------------------------------------


def augmented_qp(rng: np.random.Generator, N: int) -> QP:
    """A random QP with the structure of (29): ``Phi_j = [[A_j, 0, 0], [I, 0, 0], 0]``,
    ``Gam_j = [B_j, 0, gamma_z]``, and otherwise dense random data (general ``Omega``, ``b``,
    defects ``c`` in every component)."""
    qp = random_qp(rng, N, 7)
    Phi = np.zeros_like(qp.Phi)
    Gam = np.zeros_like(qp.Gam)
    for j in range(N):
        Phi[j, :3, :3] = rng.normal(size=(3, 3)) * rng.uniform(0.3, 1.3)
        Phi[j, 3:6, :3] = np.eye(3)
        Gam[j, :3] = rng.normal(size=3)
        Gam[j, 6] = rng.uniform(0.5, 2.0)
    return qp._replace(Phi=Phi, Gam=Gam)


def _solve_both(qp: QP, r: float) -> tuple[tuple, tuple]:
    out = []
    for augmented in (False, True):
        ws = RiccatiWorkspace(qp.N, qp.ns)
        out.append((ws.solve(*qp, r, augmented=augmented), ws))
    return out[0], out[1]


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("r", [1.0, 0.95])
@pytest.mark.parametrize("kind", ["random", "application"])
def test_the_augmented_recursion_equals_the_general_one(seed: int, r: float, kind: str) -> None:
    """Same step, Riccati matrices, gains and status as the general recursion on data with
    the structure (29), with defects and eigenvalue scaling."""
    rng = np.random.default_rng(seed)
    N = (1, 2, 6, 6, 12, 24, 48, 6)[seed]
    qp = augmented_qp(rng, N) if kind == "random" else application_qp(rng, per_stage=True)
    (s_ref, ref), (s_aug, aug) = _solve_both(qp, r)
    assert s_ref == s_aug == RICCATI_OK
    assert_close_per_variable(aug.ds, aug.dtau, ref.ds, ref.dtau)
    for name in ("P", "p", "K", "k"):
        a, b = getattr(aug, name), getattr(ref, name)
        scale = np.maximum(np.abs(b), np.max(np.abs(b)) * 1e-12)
        assert np.max(np.abs(a - b) / scale) < 1e-9, name


def test_the_augmented_recursion_reads_only_the_structures_blocks() -> None:
    """Entries outside A_j, B_j, gamma_z are not read (garbage there changes nothing), and a
    change inside them does change the step (the comparison above can fail)."""
    rng = np.random.default_rng(11)
    qp = augmented_qp(rng, 6)
    (_, ref), (_, aug) = _solve_both(qp, 1.0)
    Phi, Gam = qp.Phi.copy(), qp.Gam.copy()
    Phi[:, 3:, 3:] = 7.0
    Phi[:, :3, 3:] = -3.0
    Gam[:, 3:6] = 5.0
    ws = RiccatiWorkspace(qp.N, qp.ns)
    ws.solve(Phi, Gam, *qp[2:], 1.0, augmented=True)
    np.testing.assert_array_equal(ws.dtau, aug.dtau)
    Phi = qp.Phi.copy()
    Phi[2, 1, 0] += 0.1
    ws.solve(Phi, qp.Gam, *qp[2:], 1.0, augmented=True)
    assert np.max(np.abs(ws.dtau - ref.dtau)) > 1e-6


def test_the_augmented_recursion_reports_failures_as_the_general_one() -> None:
    rng = np.random.default_rng(3)
    qp = augmented_qp(rng, 6)
    R = qp.R.copy()
    R[4] = -1e6  # curvature negative at stage 4
    bad = qp._replace(R=R)
    (s_ref, ref), (s_aug, aug) = _solve_both(bad, 1.0)
    assert s_ref == s_aug == RICCATI_NONPOSITIVE_CURVATURE
    assert not aug.dtau.any() and not aug.ds.any()
    g = qp.g.copy()
    g[5, 0] = np.inf
    (s_ref, _), (s_aug, aug) = _solve_both(qp._replace(g=g), 1.0)
    assert s_ref == s_aug == RICCATI_NONFINITE
    ws = RiccatiWorkspace(6, 5)
    with pytest.raises(ValueError, match="ns = 7"):
        ws.solve(*random_qp(rng, 6, 5), 1.0, augmented=True)
