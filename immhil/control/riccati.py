"""Riccati recursion for the QP (36) of the MPC (App. B of the paper).

Per MPC iteration the paper solves the equality-constrained QP (36) in the augmented state
increments ``ds_j`` (``Delta s_{j|k}^l``, dimension ``ns``, ``s = [x, y, z]`` of (29)) and the
scalar input increments ``dtau_j`` (``Delta tau_{el,j|k}^l``)::

    min  sum_{j=0}^{N} [ g_j^T ds_j + d_j dtau_j + dtau_j b_j^T ds_j
                         + 1/2 ds_j^T Omega_j ds_j + 1/2 R_j dtau_j^2 ]           (34), (36a)
    s.t. c_{j+1} + ds_{j+1} - Phi_j ds_j - Gam_j dtau_j = 0,   j = 0..N-1        (36b)
         ds_0 = 0                                                                 (36c)

Stage ``N`` has no input (Remark 5: ``b_N = d_N = R_N = 0``); the entries ``b[N]``, ``d[N]``,
``R[N]`` of the arrays are therefore ignored, as is ``c[0]``. In the paper ``Phi_j = Phi_k`` and
``Gam_j = Gam_k`` are frozen over the horizon; here they are per stage, and the frozen case is
served without copying by passing ``np.broadcast_to(Phi_k, (N, ns, ns))`` (a stride-0 view).

:func:`riccati_solve` is the backward/forward recursion of App. B (steps 2 and 3), written with
explicit loops for small dense matrices. It allocates nothing: every output and work array is
passed in (see :class:`RiccatiWorkspace`). During the backward pass the rows ``p[j]`` and
``ds[j+1]`` double as scratch vectors, so no further work memory is needed; outputs must not
alias inputs.

The eigenvalue scaling ``r`` of App. B step 0 (``Phi_bar = Phi/r``, ``Gam_bar = Gam/r``) enters
the backward pass only, exactly as printed in App. B: ``c_{j+1}``, ``g_j``, ``d_j`` are not
scaled, and the forward pass uses the unscaled ``Phi_j``, ``Gam_j``. With ``r = 1`` the
recursion is the dynamic-programming solution of (36), i.e. the exact minimiser, and
``P_j ds + p_j`` is the gradient of the cost-to-go (``-lambda_j``, the negative multiplier of
(36b)). With ``r < 1`` the gains ``K_j`` are those of the LQ problem for ``(Phi/r, Gam/r)``,
which for long horizons (and ``(Phi/r, Gam/r)`` stabilisable) puts the eigenvalues of
``Phi - Gam K^T`` inside the circle of radius ``r``. Scaling consistently (an exponentially
weighted cost ``r^{-2j} J_j``) would also require the stage-dependent factors ``r^{-(j+1)}`` on
``c_{j+1}`` and ``r^{-j}`` on ``g_j``, ``d_j``; App. B does not do that, so for ``r < 1`` the
result is a feasible (the forward pass satisfies (36b) exactly) but not optimal point of (36).
"""

from __future__ import annotations

import math

import numpy as np

from immhil.jit import kernel

__all__ = [
    "CURVATURE_RTOL",
    "RICCATI_NONFINITE",
    "RICCATI_NONPOSITIVE_CURVATURE",
    "RICCATI_OK",
    "RiccatiWorkspace",
    "qp_cost",
    "riccati_solve",
    "riccati_solve_app",
    "riccati_solve_augmented",
]

RICCATI_OK: int = 0
"""Status of :func:`riccati_solve`: success."""
RICCATI_NONPOSITIVE_CURVATURE: int = 1
"""Status: ``R_j + Gam_bar^T P_{j+1} Gam_bar`` is not safely positive (or is NaN) at a stage."""
RICCATI_NONFINITE: int = 2
"""Status: the curvature was fine but a result (``ds``, ``dtau``, ``K``, ``k``) is not finite."""

CURVATURE_RTOL: float = 1e-12
"""Relative guard on the curvature: the stage fails unless
``R_j + Gam_bar^T P Gam_bar > CURVATURE_RTOL * (|R_j| + |Gam_bar|^T |P| |Gam_bar|)``.
The right-hand side bounds the rounding error of the left, so the test is independent of the
units of ``tau`` and ``s`` and catches a curvature that is zero up to cancellation."""

_NS_APP = 7
"""State dimension of the application (``s = [x(3), y(3), z]``), compiled as a constant."""


@kernel(inline="always")
def _check_shapes(
    N: int,
    ns: int,
    Phi: np.ndarray,
    Omega: np.ndarray,
    g: np.ndarray,
    b: np.ndarray,
    R: np.ndarray,
    d: np.ndarray,
    c: np.ndarray,
) -> None:
    """Raise ``ValueError`` unless the stage data have the shapes of (36) (N stages, ns states).

    Numba does not bounds-check indexing, so a wrong shape would otherwise read or write
    out of bounds silently.
    """
    if N < 1 or ns < 1:
        raise ValueError("need N >= 1 stages and ns >= 1 states")
    if Phi.shape[0] != N or Phi.shape[1] != ns or Phi.shape[2] != ns:
        raise ValueError("Phi must have shape (N, ns, ns)")
    if Omega.shape[0] != N + 1 or Omega.shape[1] != ns or Omega.shape[2] != ns:
        raise ValueError("Omega must have shape (N+1, ns, ns)")
    if g.shape[0] != N + 1 or g.shape[1] != ns:
        raise ValueError("g must have shape (N+1, ns)")
    if b.shape[0] != N + 1 or b.shape[1] != ns:
        raise ValueError("b must have shape (N+1, ns)")
    if R.shape[0] != N + 1 or d.shape[0] != N + 1:
        raise ValueError("R and d must have shape (N+1,)")
    if c.shape[0] != N + 1 or c.shape[1] != ns:
        raise ValueError("c must have shape (N+1, ns)")


@kernel(inline="always")
def _check_all(N, ns, Phi, Omega, g, b, R, d, c, r, ds, dtau, P, p, K, k) -> None:
    """:func:`_check_shapes` of the data, the outputs' shapes and ``0 < r <= 1``."""
    _check_shapes(N, ns, Phi, Omega, g, b, R, d, c)
    if ds.shape[0] != N + 1 or ds.shape[1] != ns or dtau.shape[0] != N:
        raise ValueError("ds must have shape (N+1, ns) and dtau shape (N,)")
    if P.shape[0] != N + 1 or P.shape[1] != ns or P.shape[2] != ns or p.shape[0] != N + 1:
        raise ValueError("P must have shape (N+1, ns, ns) and p shape (N+1, ns)")
    if p.shape[1] != ns or K.shape[0] != N or K.shape[1] != ns or k.shape[0] != N:
        raise ValueError("p must have shape (N+1, ns), K shape (N, ns) and k shape (N,)")
    if not (r > 0.0 and r <= 1.0):
        raise ValueError("r must be in (0, 1]")


@kernel
def _zero_step(ds: np.ndarray, dtau: np.ndarray) -> None:
    """Set the step to zero (the result handed back on failure)."""
    for j in range(ds.shape[0]):
        for a in range(ds.shape[1]):
            ds[j, a] = 0.0
    for j in range(dtau.shape[0]):
        dtau[j] = 0.0


@kernel(inline="always")
def _recursion(
    ns: int,
    r: float,
    Phi: np.ndarray,
    Gam: np.ndarray,
    Omega: np.ndarray,
    g: np.ndarray,
    b: np.ndarray,
    R: np.ndarray,
    d: np.ndarray,
    c: np.ndarray,
    ds: np.ndarray,
    dtau: np.ndarray,
    P: np.ndarray,
    p: np.ndarray,
    K: np.ndarray,
    k: np.ndarray,
) -> int:
    """Backward (App. B step 2) and forward (step 3) recursion; arguments as ``riccati_solve``.

    Inlined at numba-IR level into :func:`_solve_app`, with ``ns`` a compile-time
    constant (the application's 7, so LLVM unrolls the small loops), and into
    :func:`_solve_any`, generic.
    Returns ``RICCATI_OK`` or ``RICCATI_NONPOSITIVE_CURVATURE``.
    """
    N = Gam.shape[0]
    ri = 1.0 / r  # Phi_bar = ri * Phi, Gam_bar = ri * Gam (App. B step 0)
    ri2 = ri * ri

    # ---- 2) Backward recursion: P_N = Omega_N, p_N = g_N -------------------------------
    for a in range(ns):
        p[N, a] = g[N, a]
        for e in range(ns):
            P[N, a, e] = 0.5 * (Omega[N, a, e] + Omega[N, e, a])

    for j in range(N - 1, -1, -1):
        # Scratch rows (ds is free until the forward pass): PG := p[j] holds P_{j+1} Gam_j
        # until h is formed, then p_j itself; w := ds[j+1] holds p_{j+1} - P_{j+1} c_{j+1},
        # later one column of P_{j+1} Phi_j; h lives in K[j] until it is scaled to K_j = g h.
        PG = p[j]
        w = ds[j + 1]
        h = K[j]
        # columns of Phi_j that are not all zero (bit mask): the augmented state of (29) has
        # zero columns for y and z, whose products below vanish and are skipped
        nz = 0
        for e in range(ns):
            for m in range(ns):
                if Phi[j, m, e] != 0.0:
                    nz |= 1 << e
                    break

        # nonzero entries of Gam_j (bit mask): in (29) only x and z are driven by tau
        gz = 0
        for m in range(ns):
            if Gam[j, m] != 0.0:
                gz |= 1 << m

        # PG = P_{j+1} Gam_j  (unscaled; the factors 1/r are applied below)
        for a in range(ns):
            acc = 0.0
            for m in range(ns):
                if (gz >> m) & 1:
                    acc += P[j + 1, a, m] * Gam[j, m]
            PG[a] = acc

        # 1/g = R_j + Gam_bar^T P_{j+1} Gam_bar, guarded relative to its rounding error bound
        quad = 0.0
        mag = 0.0
        for a in range(ns):
            if not (gz >> a) & 1:
                continue
            quad += Gam[j, a] * PG[a]
            row = 0.0
            for m in range(ns):
                if (gz >> m) & 1:
                    row += abs(P[j + 1, a, m] * Gam[j, m])
            mag += abs(Gam[j, a]) * row
        den = R[j] + ri2 * quad
        if not (den > CURVATURE_RTOL * (abs(R[j]) + ri2 * mag)):
            return RICCATI_NONPOSITIVE_CURVATURE
        gj = 1.0 / den

        # h = b_j + Phi_bar^T P_{j+1} Gam_bar
        for a in range(ns):
            acc = 0.0
            if (nz >> a) & 1:
                for m in range(ns):
                    acc += Phi[j, m, a] * PG[m]
            h[a] = b[j, a] + ri2 * acc

        # w = p_{j+1} - P_{j+1} c_{j+1}
        for a in range(ns):
            acc = 0.0
            for m in range(ns):
                acc += P[j + 1, a, m] * c[j + 1, m]
            w[a] = p[j + 1, a] - acc

        # q = d_j + Gam_bar^T (p_{j+1} - P_{j+1} c_{j+1})
        acc = 0.0
        for a in range(ns):
            acc += Gam[j, a] * w[a]
        q = d[j] + ri * acc
        gq = gj * q

        # p_j = g_j + Phi_bar^T (p_{j+1} - P_{j+1} c_{j+1}) - g q h   (overwrites PG)
        for a in range(ns):
            acc = 0.0
            if (nz >> a) & 1:
                for m in range(ns):
                    acc += Phi[j, m, a] * w[m]
            p[j, a] = g[j, a] + ri * acc - gq * h[a]

        # P_j = Omega_j + Phi_bar^T P_{j+1} Phi_bar - g h h^T, one column e at a time:
        # w = P_{j+1} Phi_j[:, e], then the lower triangle a >= e, mirrored (P_j symmetric).
        for e in range(ns):
            col = (nz >> e) & 1
            if col:
                for m in range(ns):
                    acc = 0.0
                    for n in range(ns):
                        acc += P[j + 1, m, n] * Phi[j, n, e]
                    w[m] = acc
            for a in range(e, ns):
                acc = 0.0
                if col and (nz >> a) & 1:
                    for m in range(ns):
                        acc += Phi[j, m, a] * w[m]
                val = 0.5 * (Omega[j, a, e] + Omega[j, e, a]) + ri2 * acc - gj * h[a] * h[e]
                P[j, a, e] = val
                P[j, e, a] = val

        # store (bold) k_j = g h and k_j = g q
        for a in range(ns):
            K[j, a] = gj * h[a]
        k[j] = gq

    # ---- 3) Forward recursion with the unscaled Phi_j, Gam_j -----------------------------
    for a in range(ns):
        ds[0, a] = 0.0  # (36c)
    for j in range(N):
        # dtau_j = -K_j^T ds_j - k_j  (linear stabilising feedback law)
        acc = 0.0
        for a in range(ns):
            acc += K[j, a] * ds[j, a]
        u = -acc - k[j]
        dtau[j] = u
        # ds_{j+1} = -c_{j+1} + Phi_j ds_j + Gam_j dtau_j  (36b)
        for a in range(ns):
            acc = 0.0
            for m in range(ns):
                acc += Phi[j, a, m] * ds[j, m]
            ds[j + 1, a] = -c[j + 1, a] + acc + Gam[j, a] * u
    return RICCATI_OK


@kernel
def riccati_solve(
    Phi: np.ndarray,
    Gam: np.ndarray,
    Omega: np.ndarray,
    g: np.ndarray,
    b: np.ndarray,
    R: np.ndarray,
    d: np.ndarray,
    c: np.ndarray,
    r: float,
    ds: np.ndarray,
    dtau: np.ndarray,
    P: np.ndarray,
    p: np.ndarray,
    K: np.ndarray,
    k: np.ndarray,
    augmented: bool = False,
) -> int:
    """Solve the QP (36) by the Riccati recursion of App. B (allocation free).

    Parameters
    ----------
    Phi : ndarray, shape (N, ns, ns)
        Transition matrices ``Phi_j`` of (36b) (``Phi_k`` repeated in the frozen case; a
        ``np.broadcast_to`` view is fine).
    Gam : ndarray, shape (N, ns)
        Input vectors ``Gam_j`` of (36b).
    Omega : ndarray, shape (N+1, ns, ns)
        State Hessians ``Omega_j`` of (34); only the symmetric part is used. ``Omega_0`` may be
        zero (Remark 5).
    g : ndarray, shape (N+1, ns)
        State gradients ``g_j`` of (35).
    b : ndarray, shape (N+1, ns)
        Mixed second derivatives ``b_j``; ``b[N]`` is ignored.
    R : ndarray, shape (N+1,)
        Input curvatures ``R_j``; ``R[N]`` is ignored.
    d : ndarray, shape (N+1,)
        Input gradients ``d_j``; ``d[N]`` is ignored.
    c : ndarray, shape (N+1, ns)
        Defects ``c_{j+1}`` of (36b) in rows ``1..N``; ``c[0]`` is ignored.
    r : float
        Eigenvalue radius of App. B step 0, ``0 < r <= 1``; ``r = 1`` gives the exact solution
        of (36) (see the module docstring for ``r < 1``).
    ds : ndarray, shape (N+1, ns)
        Output: state increments ``ds_j``, ``ds[0] = 0`` (36c). Used as scratch meanwhile.
    dtau : ndarray, shape (N,)
        Output: input increments ``dtau_j``.
    P : ndarray, shape (N+1, ns, ns)
        Output: Riccati matrices ``P_j`` (symmetric).
    p : ndarray, shape (N+1, ns)
        Output: Riccati vectors ``p_j``. Used as scratch meanwhile.
    K : ndarray, shape (N, ns)
        Output: feedback gains ``K_j = g h`` (bold ``k_j`` of App. B), so that
        ``dtau_j = -K_j^T ds_j - k_j``.
    k : ndarray, shape (N,)
        Output: feedforward terms ``k_j = g q``.
    augmented : bool
        The data have the structure of the augmented model (29), ``ns = 7``:
        ``Phi_j = [[A_j, 0, 0], [I, 0, 0], [0, 0, 0]]`` and ``Gam_j = [B_j, 0, gamma_z]`` (the
        ``y_{j+1} = x_j`` and ``z_{j+1} = tau_j`` rows of (28)), which
        :func:`immhil.control.mpc.ocp_solve` writes. The recursion written out for it
        (:func:`_recursion_augmented`) skips the products with the structural zeros and ones,
        on which the general one spends most of its work (the gain: docs/mpc.md, item 7 of
        "Two iteration schemes"); it reads only ``A_j``, ``B_j`` and ``gamma_z``, so data
        without the structure give a wrong result silently. Same results otherwise
        (tests/control/test_riccati.py).

    Returns
    -------
    int
        ``RICCATI_OK`` (0); ``RICCATI_NONPOSITIVE_CURVATURE`` (1) if at some stage
        ``R_j + Gam_bar^T P_{j+1} Gam_bar`` is not safely positive (see ``CURVATURE_RTOL``);
        ``RICCATI_NONFINITE`` (2) if a result is inf/NaN. On failure ``ds`` and ``dtau`` are
        set to zero (no step) and ``P``, ``p``, ``K``, ``k`` are unspecified.

    Raises
    ------
    ValueError
        If a shape does not match (36) or ``r`` is not in ``(0, 1]`` (or ``ns != 7`` with
        ``augmented``).
    """
    if augmented:
        return riccati_solve_augmented(Phi, Gam, Omega, g, b, R, d, c, r, ds, dtau, P, p, K, k)
    ns = Gam.shape[1]
    if ns == _NS_APP:
        return riccati_solve_app(Phi, Gam, Omega, g, b, R, d, c, r, ds, dtau, P, p, K, k)
    _check_all(Gam.shape[0], ns, Phi, Omega, g, b, R, d, c, r, ds, dtau, P, p, K, k)
    return _solve_any(ns, r, Phi, Gam, Omega, g, b, R, d, c, ds, dtau, P, p, K, k)


# The three recursions are kernels of their own, each compiled once, whatever signature
# riccati_solve is called with (an array of another layout, augmented given or not): inlined
# into riccati_solve, every signature of it compiled all three again (docs/mpc.md, "Compile
# time"). The MPC calls the one it needs (riccati_solve_app, riccati_solve_augmented: the
# checks inlined, one call into the recursion's kernel), so it compiles no recursion it does
# not run.


@kernel(inline="always")
def _check_app(Phi, Gam, Omega, g, b, R, d, c, r, ds, dtau, P, p, K, k) -> None:
    """:func:`_check_all`, and ``ns = 7`` (the application's augmented state (29))."""
    ns = Gam.shape[1]
    _check_all(Gam.shape[0], ns, Phi, Omega, g, b, R, d, c, r, ds, dtau, P, p, K, k)
    if ns != _NS_APP:
        raise ValueError("the augmented model has ns = 7 states")


@kernel(inline="always")
def riccati_solve_app(Phi, Gam, Omega, g, b, R, d, c, r, ds, dtau, P, p, K, k) -> int:
    """:func:`riccati_solve` for data with ``ns = 7`` (the application's augmented state),
    general structure; ``ValueError`` for another ``ns``."""
    _check_app(Phi, Gam, Omega, g, b, R, d, c, r, ds, dtau, P, p, K, k)
    return _solve_app(r, Phi, Gam, Omega, g, b, R, d, c, ds, dtau, P, p, K, k)


@kernel(inline="always")
def riccati_solve_augmented(Phi, Gam, Omega, g, b, R, d, c, r, ds, dtau, P, p, K, k) -> int:
    """:func:`riccati_solve` with ``augmented=True`` (the structure of (29), ``ns = 7``)."""
    _check_app(Phi, Gam, Omega, g, b, R, d, c, r, ds, dtau, P, p, K, k)
    return _solve_augmented(r, Phi, Gam, Omega, g, b, R, d, c, ds, dtau, P, p, K, k)


@kernel(inline="always")
def _solve_augmented(r, Phi, Gam, Omega, g, b, R, d, c, ds, dtau, P, p, K, k) -> int:
    """:func:`_recursion_augmented` (a kernel: called, not inlined), checked
    (:func:`_checked`)."""
    status = _recursion_augmented(r, Phi, Gam, Omega, g, b, R, d, c, ds, dtau, P, p, K, k)
    return _checked(status, ds, dtau, K, k)


@kernel
def _solve_app(r, Phi, Gam, Omega, g, b, R, d, c, ds, dtau, P, p, K, k) -> int:
    """:func:`_recursion` with ``ns`` the compile-time constant 7: unrolled loops, ~1.7x
    faster than :func:`_solve_any`; checked."""
    status = _recursion(_NS_APP, r, Phi, Gam, Omega, g, b, R, d, c, ds, dtau, P, p, K, k)
    return _checked(status, ds, dtau, K, k)


@kernel
def _solve_any(ns, r, Phi, Gam, Omega, g, b, R, d, c, ds, dtau, P, p, K, k) -> int:
    """:func:`_recursion` for any ``ns``; checked."""
    status = _recursion(ns, r, Phi, Gam, Omega, g, b, R, d, c, ds, dtau, P, p, K, k)
    return _checked(status, ds, dtau, K, k)


@kernel(inline="always")
def _checked(status: int, ds: np.ndarray, dtau: np.ndarray, K: np.ndarray, k: np.ndarray) -> int:
    """The status of a recursion, ``RICCATI_NONFINITE`` if a result is not finite; the step
    set to zero on failure."""
    N = dtau.shape[0]
    ns = ds.shape[1]
    if status != RICCATI_OK:
        _zero_step(ds, dtau)
        return status
    finite = True
    for j in range(N):
        finite = finite and math.isfinite(dtau[j]) and math.isfinite(k[j])
        for a in range(ns):
            finite = finite and math.isfinite(K[j, a])
    for j in range(N + 1):
        for a in range(ns):
            finite = finite and math.isfinite(ds[j, a])
    if not finite:
        _zero_step(ds, dtau)
        return RICCATI_NONFINITE
    return RICCATI_OK


@kernel(llvm_inline=True)
def _recursion_augmented(
    r: float,
    Phi: np.ndarray,
    Gam: np.ndarray,
    Omega: np.ndarray,
    g: np.ndarray,
    b: np.ndarray,
    R: np.ndarray,
    d: np.ndarray,
    c: np.ndarray,
    ds: np.ndarray,
    dtau: np.ndarray,
    P: np.ndarray,
    p: np.ndarray,
    K: np.ndarray,
    k: np.ndarray,
) -> int:
    """:func:`_recursion` for the augmented model (29), (33) of the application, written
    out: ``Phi_j = [[A_j, 0, 0], [I, 0, 0], [0, 0, 0]]``, ``Gam_j = [B_j, 0, gamma_z]`` with the
    blocks ``x`` (0..2), ``y`` (3..5), ``z`` (6); only ``A_j = Phi[j, :3, :3]``,
    ``B_j = Gam[j, :3]`` and ``gamma_z = Gam[j, 6]`` are read. Same operations as the
    general recursion, without the products with the structural zeros and ones:
    ``Phi^T P Phi`` is the ``x`` block ``A^T P_xx A + A^T P_xy + P_yx A + P_yy`` alone.
    """
    N = Gam.shape[0]
    ri = 1.0 / r
    ri2 = ri * ri
    for a in range(7):
        p[N, a] = g[N, a]
        for e in range(7):
            P[N, a, e] = 0.5 * (Omega[N, a, e] + Omega[N, e, a])
    for j in range(N - 1, -1, -1):
        Pn = P[j + 1]
        PG = p[j]  # scratch as in _recursion: P_{j+1} Gam_j, then p_j
        w = ds[j + 1]  # p_{j+1} - P_{j+1} c_{j+1}
        h = K[j]
        gzz = Gam[j, 6]
        # PG = P Gam = P[:, x] B + P[:, z] gamma_z
        for a in range(7):
            acc = Pn[a, 6] * gzz
            for m in range(3):
                acc += Pn[a, m] * Gam[j, m]
            PG[a] = acc
        # 1/g = R_j + Gam_bar^T P Gam_bar, guarded against its rounding error bound
        quad = gzz * PG[6]
        mag = abs(gzz) * (abs(Pn[6, 6] * gzz) + abs(Pn[6, 0] * Gam[j, 0])
                          + abs(Pn[6, 1] * Gam[j, 1]) + abs(Pn[6, 2] * Gam[j, 2]))  # fmt: skip
        for a in range(3):
            quad += Gam[j, a] * PG[a]
            row = abs(Pn[a, 6] * gzz)
            for m in range(3):
                row += abs(Pn[a, m] * Gam[j, m])
            mag += abs(Gam[j, a]) * row
        den = R[j] + ri2 * quad
        if not (den > CURVATURE_RTOL * (abs(R[j]) + ri2 * mag)):
            return RICCATI_NONPOSITIVE_CURVATURE
        gj = 1.0 / den
        # h = b_j + Phi_bar^T P Gam_bar: (Phi^T v)_x = A^T v_x + v_y, 0 elsewhere
        for a in range(3):
            acc = PG[3 + a]
            for m in range(3):
                acc += Phi[j, m, a] * PG[m]
            h[a] = b[j, a] + ri2 * acc
        for a in range(3, 7):
            h[a] = b[j, a]
        # w = p_{j+1} - P c_{j+1}
        for a in range(7):
            acc = 0.0
            for m in range(7):
                acc += Pn[a, m] * c[j + 1, m]
            w[a] = p[j + 1, a] - acc
        # q = d_j + Gam_bar^T w
        acc = gzz * w[6]
        for a in range(3):
            acc += Gam[j, a] * w[a]
        gq = gj * (d[j] + ri * acc)
        # p_j = g_j + Phi_bar^T w - g q h
        for a in range(3):
            acc = w[3 + a]
            for m in range(3):
                acc += Phi[j, m, a] * w[m]
            p[j, a] = g[j, a] + ri * acc - gq * h[a]
        for a in range(3, 7):
            p[j, a] = g[j, a] - gq * h[a]
        # P_j = Omega_j + Phi_bar^T P Phi_bar - g h h^T (lower triangle, mirrored below);
        # Phi^T P Phi is the x block A^T (P_xx A + P_xy) + (P_yx A + P_yy)
        for e in range(7):
            for a in range(e, 7):
                val = 0.5 * (Omega[j, a, e] + Omega[j, e, a]) - gj * h[a] * h[e]
                P[j, a, e] = val
        for e in range(3):
            # column e of Q = P_xx A[:, e] + P_xy[:, e] and of P_yx A[:, e] + P_yy[:, e]
            qx0 = Pn[0, 3 + e]
            qx1 = Pn[1, 3 + e]
            qx2 = Pn[2, 3 + e]
            qy0 = Pn[3, 3 + e]
            qy1 = Pn[4, 3 + e]
            qy2 = Pn[5, 3 + e]
            for m in range(3):
                am = Phi[j, m, e]
                qx0 += Pn[0, m] * am
                qx1 += Pn[1, m] * am
                qx2 += Pn[2, m] * am
                qy0 += Pn[3, m] * am
                qy1 += Pn[4, m] * am
                qy2 += Pn[5, m] * am
            for a in range(e, 3):
                val = Phi[j, 0, a] * qx0 + Phi[j, 1, a] * qx1 + Phi[j, 2, a] * qx2
                if a == 0:
                    val += qy0
                elif a == 1:
                    val += qy1
                else:
                    val += qy2
                P[j, a, e] += ri2 * val
        for e in range(7):
            for a in range(e + 1, 7):
                P[j, e, a] = P[j, a, e]
        for a in range(7):
            K[j, a] = gj * h[a]
        k[j] = gq
    # forward: dtau_j = -K_j^T ds_j - k_j, ds_{j+1} = -c_{j+1} + Phi_j ds_j + Gam_j dtau_j
    for a in range(7):
        ds[0, a] = 0.0
    for j in range(N):
        acc = 0.0
        for a in range(7):
            acc += K[j, a] * ds[j, a]
        u = -acc - k[j]
        dtau[j] = u
        x0 = ds[j, 0]
        x1 = ds[j, 1]
        x2 = ds[j, 2]
        for a in range(3):
            ds[j + 1, a] = (
                -c[j + 1, a]
                + Phi[j, a, 0] * x0
                + Phi[j, a, 1] * x1
                + Phi[j, a, 2] * x2
                + Gam[j, a] * u
            )
        ds[j + 1, 3] = -c[j + 1, 3] + x0
        ds[j + 1, 4] = -c[j + 1, 4] + x1
        ds[j + 1, 5] = -c[j + 1, 5] + x2
        ds[j + 1, 6] = -c[j + 1, 6] + Gam[j, 6] * u
    return RICCATI_OK


@kernel
def qp_cost(
    ds: np.ndarray,
    dtau: np.ndarray,
    Omega: np.ndarray,
    g: np.ndarray,
    b: np.ndarray,
    R: np.ndarray,
    d: np.ndarray,
) -> float:
    """Objective (36a) of the QP, ``sum_j J_j^l`` of (34) without the constant term.

    Parameters
    ----------
    ds : ndarray, shape (N+1, ns)
        State increments ``ds_j``.
    dtau : ndarray, shape (N,)
        Input increments ``dtau_j``.
    Omega : ndarray, shape (N+1, ns, ns)
        State Hessians ``Omega_j``.
    g : ndarray, shape (N+1, ns)
        State gradients ``g_j``.
    b : ndarray, shape (N+1, ns)
        Mixed terms ``b_j``; ``b[N]`` is ignored (stage ``N`` has no input).
    R : ndarray, shape (N+1,)
        Input curvatures ``R_j``; ``R[N]`` is ignored.
    d : ndarray, shape (N+1,)
        Input gradients ``d_j``; ``d[N]`` is ignored.

    Returns
    -------
    float
        ``sum_{j=0}^{N} [g_j^T ds_j + 1/2 ds_j^T Omega_j ds_j]
        + sum_{j=0}^{N-1} [d_j dtau_j + dtau_j b_j^T ds_j + 1/2 R_j dtau_j^2]``.

    Raises
    ------
    ValueError
        If the shapes do not match.
    """
    N = dtau.shape[0]
    ns = ds.shape[1]
    if ds.shape[0] != N + 1 or ns < 1 or N < 1:
        raise ValueError("ds must have shape (N+1, ns) with N = len(dtau) >= 1")
    if Omega.shape[0] != N + 1 or Omega.shape[1] != ns or Omega.shape[2] != ns:
        raise ValueError("Omega must have shape (N+1, ns, ns)")
    if g.shape[0] != N + 1 or g.shape[1] != ns or b.shape[0] != N + 1 or b.shape[1] != ns:
        raise ValueError("g and b must have shape (N+1, ns)")
    if R.shape[0] != N + 1 or d.shape[0] != N + 1:
        raise ValueError("R and d must have shape (N+1,)")
    total = 0.0
    for j in range(N + 1):
        lin = 0.0
        quad = 0.0
        for a in range(ns):
            lin += g[j, a] * ds[j, a]
            acc = 0.0
            for m in range(ns):
                acc += Omega[j, a, m] * ds[j, m]
            quad += ds[j, a] * acc
        total += lin + 0.5 * quad
        if j < N:
            u = dtau[j]
            bs = 0.0
            for a in range(ns):
                bs += b[j, a] * ds[j, a]
            total += d[j] * u + u * bs + 0.5 * R[j] * u * u
    return total


class RiccatiWorkspace:
    """Preallocated outputs and work arrays of :func:`riccati_solve` for fixed ``(N, ns)``.

    Parameters
    ----------
    N : int
        Number of stages with an input (horizon length), ``N >= 1``.
    ns : int
        Dimension of the augmented state ``s`` (7 in the application).

    Attributes
    ----------
    ds : ndarray, shape (N+1, ns)
        State increments of the last solve.
    dtau : ndarray, shape (N,)
        Input increments of the last solve.
    P : ndarray, shape (N+1, ns, ns)
        Riccati matrices of the last solve.
    p : ndarray, shape (N+1, ns)
        Riccati vectors of the last solve.
    K : ndarray, shape (N, ns)
        Feedback gains of the last solve.
    k : ndarray, shape (N,)
        Feedforward terms of the last solve.
    """

    __slots__ = ("K", "N", "P", "ds", "dtau", "k", "ns", "p")

    def __init__(self, N: int, ns: int) -> None:
        if N < 1 or ns < 1:
            raise ValueError(f"need N >= 1 and ns >= 1, got N={N}, ns={ns}")
        self.N = int(N)
        self.ns = int(ns)
        self.ds = np.zeros((N + 1, ns))
        self.dtau = np.zeros(N)
        self.P = np.zeros((N + 1, ns, ns))
        self.p = np.zeros((N + 1, ns))
        self.K = np.zeros((N, ns))
        self.k = np.zeros(N)

    def solve(
        self,
        Phi: np.ndarray,
        Gam: np.ndarray,
        Omega: np.ndarray,
        g: np.ndarray,
        b: np.ndarray,
        R: np.ndarray,
        d: np.ndarray,
        c: np.ndarray,
        r: float = 1.0,
        *,
        augmented: bool = False,
    ) -> int:
        """Run :func:`riccati_solve` into this workspace.

        Parameters
        ----------
        Phi, Gam, Omega, g, b, R, d, c, r, augmented
            Stage data of (36), the radius ``r`` and the structure, as in
            :func:`riccati_solve`.

        Returns
        -------
        int
            The status of :func:`riccati_solve`; the results are in the attributes.
        """
        return riccati_solve(
            Phi, Gam, Omega, g, b, R, d, c, r,
            self.ds, self.dtau, self.P, self.p, self.K, self.k, augmented,
        )  # fmt: skip
