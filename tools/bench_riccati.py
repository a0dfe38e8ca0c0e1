"""Benchmark :func:`immhil.control.riccati.riccati_solve` for the application size N = 6, ns = 7.

Times the solve after warm-up (a) inside a small njit loop, each call timed with
``clock_gettime(CLOCK_MONOTONIC)`` through ctypes (the clock call is part of the figure), and
(b) as individual Python calls of the njit function and of :meth:`RiccatiWorkspace.solve` (the
real use: dispatch and array unboxing included), timed with ``time.perf_counter_ns`` (whose own
cost the last line prints). Prints median, p99 and max in microseconds. docs/mpc.md gives the
recursion's time inside the MPC step (``riccati_us_median``) as measured.

Usage: ``python tools/bench_riccati.py [--calls 20000] [--seed 0] [--augmented]``
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import gc
import sys
import time
from pathlib import Path

if not __package__:  # run as ``python tools/X.py``: import the tools as ``python -m`` does
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import numpy as np
from numba import njit

from immhil.control.riccati import RiccatiWorkspace, riccati_solve
from tools.stats import summarize

N_STAGES = 6
N_STATES = 7
CLOCK_MONOTONIC = 1  # Linux

_libc = ctypes.CDLL(ctypes.util.find_library("c"))
_clock_gettime = _libc.clock_gettime
_clock_gettime.argtypes = [ctypes.c_int, ctypes.c_void_p]
_clock_gettime.restype = ctypes.c_int


@njit
def _now_ns(ts: np.ndarray) -> int:
    """Monotonic time in ns; ``ts`` is an int64 array of length 2 (a struct timespec)."""
    _clock_gettime(CLOCK_MONOTONIC, ts.ctypes)
    return ts[0] * 1_000_000_000 + ts[1]


@njit
def _timed_loop(  # noqa: PLR0913
    n: int,
    out_ns: np.ndarray,
    ts: np.ndarray,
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
    augmented: bool,
) -> int:
    """Call ``riccati_solve`` ``n`` times, storing each call's duration in ``out_ns``."""
    failures = 0
    for i in range(n):
        t0 = _now_ns(ts)
        status = riccati_solve(Phi, Gam, Omega, g, b, R, d, c, r, ds, dtau, P, p, K, k, augmented)
        out_ns[i] = _now_ns(ts) - t0
        failures += status != 0
    return failures


def make_qp(
    rng: np.random.Generator, N: int, ns: int, augmented: bool = False
) -> tuple[np.ndarray, ...]:
    """Random well-posed stage data of (36) (values do not affect the run time); with
    ``augmented`` the structure of (29): ``Phi = [[A, 0, 0], [I, 0, 0], 0]``,
    ``Gam = [B, 0, 1]``."""
    Phi = np.ascontiguousarray(np.broadcast_to(np.eye(ns) + 0.1 * rng.normal(size=(ns, ns)),
                                               (N, ns, ns)))  # fmt: skip
    Gam = np.ascontiguousarray(np.broadcast_to(rng.normal(size=ns), (N, ns)))
    if augmented:
        Phi[:, :, 3:] = 0.0
        Phi[:, 3:, :] = 0.0
        Phi[:, 3:6, :3] = np.eye(3)
        Gam[:, 3:] = 0.0
        Gam[:, 6] = 1.0
    M = rng.normal(size=(N + 1, ns, ns))
    Omega = M @ M.transpose(0, 2, 1) + 0.1 * np.eye(ns)
    g = rng.normal(size=(N + 1, ns))
    b = 0.1 * rng.normal(size=(N + 1, ns))
    R = 1.0 + rng.random(N + 1)
    d = rng.normal(size=N + 1)
    c = rng.normal(size=(N + 1, ns))
    return Phi, Gam, Omega, g, b, R, d, c


def summary(name: str, t_ns: np.ndarray) -> str:
    """One line with median, p99 and max in microseconds."""
    return f"{name:<34s} {summarize(t_ns / 1e3).line(digits=3)}"


def main(argv: list[str] | None = None) -> None:
    """Run the benchmark and print the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--r", type=float, default=1.0)
    ap.add_argument(
        "--augmented", action="store_true",
        help="data of the augmented model (29) and its recursion, as the MPC's line search",
    )  # fmt: skip
    args = ap.parse_args(argv)
    n = args.calls
    aug = args.augmented

    qp = make_qp(np.random.default_rng(args.seed), N_STAGES, N_STATES, aug)
    ws = RiccatiWorkspace(N_STAGES, N_STATES)
    outs = (ws.ds, ws.dtau, ws.P, ws.p, ws.K, ws.k)
    ts = np.zeros(2, dtype=np.int64)
    t_loop = np.zeros(n, dtype=np.int64)

    # warm-up (compilation / cache load, caches, branch predictors); a buffer of its own: the
    # njit loop does not check bounds, and t_loop holds only --calls entries
    _timed_loop(1000, np.zeros(1000, dtype=np.int64), ts, *qp, args.r, *outs, aug)
    for _ in range(1000):
        riccati_solve(*qp, args.r, *outs, aug)
        ws.solve(*qp, args.r, augmented=aug)

    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        assert _timed_loop(n, t_loop, ts, *qp, args.r, *outs, aug) == 0

        t_call = np.zeros(n, dtype=np.int64)
        clock = time.perf_counter_ns
        for i in range(n):
            t0 = clock()
            riccati_solve(*qp, args.r, *outs, aug)
            t_call[i] = clock() - t0

        t_ws = np.zeros(n, dtype=np.int64)
        Phi, Gam, Omega, g, b, R, d, c = qp
        r = args.r
        for i in range(n):
            t0 = clock()
            ws.solve(Phi, Gam, Omega, g, b, R, d, c, r, augmented=aug)
            t_ws[i] = clock() - t0

        t_clock = np.zeros(n, dtype=np.int64)
        for i in range(n):
            t0 = clock()
            t_clock[i] = clock() - t0
    finally:
        if gc_was_enabled:
            gc.enable()

    print(f"riccati_solve, N = {N_STAGES}, ns = {N_STATES}, r = {args.r}, {n} calls each")
    print(summary("njit loop (per call)", t_loop))
    print(summary("Python call riccati_solve(...)", t_call))
    print(summary("Python call RiccatiWorkspace.solve", t_ws))
    print(summary("(perf_counter_ns overhead)", t_clock))


if __name__ == "__main__":
    main()
