"""Benchmark: per-cycle time of the whole MPC step, and its gap to the OCP's optimum.

Usage::

    python tools/bench_mpc.py [--scenario form-injection] [--mold plate] [--seed 1]
                              [--horizon N] [--jacobians frozen|exact] [--steps K]
                              [--gap-every 1] [--no-gap] [--json]

Example: ``python tools/bench_mpc.py --horizon 24 --json``.

Runs one closed form-injection + packing cycle in the offline simulation (the HIL cycle
schedule through the frame codec, sensor noise on) and times ``MPCController.step`` (load
estimator, references and phase logic, delay compensation, linearisation, up to N_it Riccati
iterations, setpoint) after JIT warm-up. Prints median, p99 and max in microseconds and the
histogram of iterations; ``--json`` prints one JSON object instead.

Optimality gap, in a second pass of the same (deterministic) closed loop, so that the
reference solves do not disturb the timed steps: after every ``--gap-every``-th step the OCP
the controller has just solved is snapshot (:func:`controller_ocp`: its initial state x_0 after
the delay compensation, z_0, references, weights and the load estimate *as the controller
clipped it*, ``max(c_no_hat, 0)``) and solved to convergence by :func:`reference_solve`: Gauss-
Newton on the single-shooting cost with exact Jacobians on every stage, r = 1, an Armijo line
search on the OCP cost, stopped at ``max_j |dtau~_j| <= 1e-10``, from the controller's solution
and from the previous reference optimum (the better one counts). A step counts as within 1e-3
when ``J - J* <= max(1e-3 |J*|, 1e-9)``. ``tau0_nm`` is ``|tau_0 - tau_0*|`` in Nm.

``--horizon N`` replaces the prediction horizon of the controller file (dataclasses.replace,
the file is not touched); ``--jacobians`` replaces its linearisation mode.

Like the real-time gateway, the benchmark calls ``gc.freeze()`` after warm-up, so the cyclic
garbage collector does not pause the timed loop. Timings depend on the machine and its load:
docs/mpc.md gives the numbers measured on the 2-core development VM.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

if not __package__:  # run as ``python tools/X.py``: import the tools as ``python -m`` does
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import numpy as np

from immhil.bus.codec import FrameCodec
from immhil.config import (
    IterationScheme,
    JacobianMode,
    load_controller,
    load_machine,
    load_mold,
    load_scenario,
)
from immhil.control import mpc
from immhil.control.mpc import NX, _linearise, evaluate, ocp_cost, work_size, work_views
from immhil.control.references import Phase
from immhil.control.riccati import RICCATI_OK, qp_cost, riccati_solve
from immhil.emulator.sync import DriveEmulation
from immhil.errors import ConfigError
from immhil.gateway.decode import GatewayCodec
from immhil.jit import kernel
from tools.stats import Summary, summarize

REF_TOL = 1e-10
"""Convergence of the reference: ``max_j |dtau~_j|`` (normalised torque) of its last step."""
REF_MAX_IT = 500
COST_RTOL = (1e-3, 1e-2)
COST_ATOL = 1e-9


@dataclasses.dataclass(frozen=True)
class OCP:
    """One OCP (24) exactly as the controller posed it at a step (normalised, see mpc.py)."""

    x0: np.ndarray
    z0: float
    c_no: float
    phase: int
    XD: np.ndarray
    PD: np.ndarray
    P: np.ndarray
    W: np.ndarray
    vx: np.ndarray
    vv: np.ndarray


def clipped_c_no(c_no_hat: float) -> float:
    """The load estimate the prediction uses: ``max(c_no_hat, 0)``, as ``mpc.mpc_core``."""
    return c_no_hat if c_no_hat > 0.0 else 0.0


def controller_ocp(ctrl: mpc.MPCController) -> OCP:
    """The OCP the controller solved in its last step (call right after ``step``)."""
    return OCP(
        x0=ctrl.tmp[3].copy(),
        z0=float(ctrl.info[mpc.F_Z0]),
        c_no=clipped_c_no(ctrl.estimator.c_no_hat),
        phase=mpc.PHASE_FILL if ctrl.phase is Phase.FILL else mpc.PHASE_PACK,
        XD=ctrl.XD.copy(),
        PD=ctrl.PD.copy(),
        P=ctrl.P,
        W=ctrl.W.copy(),
        vx=ctrl.vx,
        vv=ctrl.vv,
    )


def cost(ocp: OCP, T: np.ndarray) -> float:
    """Cost (24a) of the normalised input sequence ``T`` (forward integration of (22))."""
    N = T.shape[0]
    S = np.zeros((N + 1, mpc.NS))
    g, b = np.zeros_like(S), np.zeros_like(S)
    Om = np.zeros((N + 1, mpc.NS, mpc.NS))
    return ocp_cost(
        ocp.x0, ocp.z0, np.ascontiguousarray(T, dtype=np.float64), ocp.c_no, ocp.phase,
        ocp.XD, ocp.PD, ocp.P, ocp.W, ocp.vx, ocp.vv, S, g, Om, b, np.zeros((8, 3)),
    )  # fmt: skip


@kernel(error_model="python")
def _reference_kernel(x0, z0, T, c_no, phase, XD, PD, P, W, vx, vv, WB, TB, tol, max_it, out):
    """Globalised Gauss-Newton on the single-shooting cost, in place on ``T``.

    Every iterate is a rollout (defects 0), the linearisation is exact on every stage and
    r = 1, so the Riccati step is the Gauss-Newton step of the condensed problem, a descent
    direction; an Armijo backtracking on the cost accepts it. ``out`` = [cost, iterations,
    converged, max |dtau~| of the last step, Riccati status].
    """
    N = T.shape[0]
    S, _, _, Phi, Gam, Om, g, b, R, d, C, ds, dtau, Pm, pv, K, kv, tmp, _ = work_views(WB, N)
    ST, _, _, _, _, OmT, gT, bT, RT, dT, _, _, TT, _, _, _, _, tmpT, _ = work_views(TB, N)
    J, _ = evaluate(x0, z0, T, c_no, phase, XD, PD, P, W, vx, vv, S, g, Om, b, R, d, tmp)
    it = 0
    converged = 0.0
    status = RICCATI_OK
    dmax = np.inf
    while it < max_it:
        for j in range(N):
            _linearise(S[j, :NX], T[j], c_no, P, W, Phi[j], Gam[j], tmp[1], tmp[5:8], tmp[4])
        C[:, :] = 0.0
        status = riccati_solve(Phi, Gam, Om, g, b, R, d, C, 1.0, ds, dtau, Pm, pv, K, kv)
        if status != RICCATI_OK:
            break
        dmax = np.max(np.abs(dtau))
        if dmax <= tol:
            converged = 1.0
            break
        slope = 2.0 * qp_cost(ds, dtau, Om, g, b, R, d)  # = grad^T dtau at the QP's minimiser
        floor = 1e-13 * abs(J)  # cost changes below round-off of J
        alpha = 1.0
        accepted = False
        while alpha > 1e-12:
            for j in range(N):
                TT[j] = T[j] + alpha * dtau[j]
            Jt, _ = evaluate(x0, z0, TT, c_no, phase, XD, PD, P, W, vx, vv, ST, gT, OmT, bT, RT,
                             dT, tmpT)  # fmt: skip
            if Jt <= J + 1e-4 * alpha * min(slope, 0.0) + floor:
                accepted = True
                break
            alpha *= 0.5
        if not accepted:
            break
        T[:] = TT
        it += 1
        J, _ = evaluate(x0, z0, T, c_no, phase, XD, PD, P, W, vx, vv, S, g, Om, b, R, d, tmp)
    out[0] = J
    out[1] = it
    out[2] = converged
    out[3] = dmax
    out[4] = status


@dataclasses.dataclass(frozen=True)
class Reference:
    """The reference optimum of one OCP."""

    T: np.ndarray
    cost: float
    converged: bool
    iterations: int
    dtau_max: float


def reference_solve(ocp: OCP, starts: Sequence[np.ndarray], tol: float = REF_TOL) -> Reference:
    """The OCP solved to ``max |dtau~| <= tol`` from each start; the lowest converged cost wins
    (the lowest cost when none converged)."""
    N = int(ocp.W[mpc.W_N])
    best: Reference | None = None
    out = np.zeros(5)
    for start in starts:
        T = np.array(start, dtype=np.float64)
        if not np.all(np.isfinite(T)):
            continue
        WB, TB = np.zeros(work_size(N)), np.zeros(work_size(N))
        _reference_kernel(
            ocp.x0, ocp.z0, T, ocp.c_no, ocp.phase, ocp.XD, ocp.PD, ocp.P, ocp.W, ocp.vx,
            ocp.vv, WB, TB, tol, REF_MAX_IT, out,
        )  # fmt: skip
        r = Reference(T, float(out[0]), bool(out[2]), int(out[1]), float(out[3]))
        if best is None or (r.converged, -r.cost) > (best.converged, -best.cost):
            best = r
    if best is None:
        raise ValueError("no finite start for the reference solve")
    return best


def gap(ocp: OCP, T: np.ndarray, ref: Reference) -> tuple[float, float, float]:
    """``(J - J*, J*, |tau_0 - tau_0*| in Nm)`` of the input sequence ``T`` against ``ref``."""
    J = cost(ocp, T)
    return J - ref.cost, ref.cost, abs(float(T[0]) - float(ref.T[0])) * float(ocp.W[mpc.W_TAUREF])


def within(dJ: np.ndarray, J_opt: np.ndarray, rtol: float) -> np.ndarray:
    """Steps whose cost is within ``rtol`` relative (or COST_ATOL absolute) of the optimum."""
    return dJ <= np.maximum(rtol * np.abs(J_opt), COST_ATOL)


def closed_loop(
    machine: object,
    scenario: object,
    mold: object,
    params: object,
    seed: int,
    on_step: Callable[[mpc.MPCController, int], None] | None = None,
    max_steps: int | None = None,
) -> tuple[mpc.MPCController, list[float], list[int]]:
    """One closed cycle; ``(controller, step times [us], iterations)``.

    ``on_step(ctrl, k)`` runs after every step (not timed) until the cycle ends or
    ``max_steps`` steps ran.
    """
    ctrl = mpc.MPCController(machine, scenario, params)
    ctrl.warm_up()
    # as the real-time gateway does after start-up: no cyclic GC pauses in the timed loop
    gc.collect()
    gc.freeze()
    codec = FrameCodec.from_devices(rated_torque_Nm=machine.drive.tau_max)
    drive = DriveEmulation(machine, mold, codec, scenario.x_start, seed=seed)
    gw = GatewayCodec(codec)
    times: list[float] = []
    iters: list[int] = []
    counter = 0
    clock = time.perf_counter_ns
    k = 0
    try:
        while max_steps is None or k < max_steps:
            counter = codec.next_sync_counter(counter)
            m = gw.measurement(k, drive.sync(counter))
            t0 = clock()
            n_d = ctrl.step(m)
            t1 = clock()
            if ctrl.phase is Phase.DONE:
                break
            times.append((t1 - t0) / 1e3)
            iters.append(int(ctrl.info[mpc.F_ITER]))
            if on_step is not None:
                on_step(ctrl, k)
            drive.receive_setpoint(gw.setpoint(n_d, counter))
            k += 1
    finally:
        gc.unfreeze()
    return ctrl, times, iters


class GapRecorder:
    """``on_step`` of :func:`closed_loop`: the controller's gap to the reference optimum."""

    def __init__(self, every: int = 1) -> None:
        self.every = every
        self.rows: list[tuple[float, float, float]] = []
        self.unconverged = 0
        self.reference_worse = 0
        self._prev: np.ndarray | None = None

    def __call__(self, ctrl: mpc.MPCController, k: int) -> None:
        if k % self.every:
            return
        ocp = controller_ocp(ctrl)
        T = ctrl.T.copy()
        starts = [T]
        if self._prev is not None:
            a = 1.0 / int(ocp.W[mpc.W_NP])
            p = self._prev
            starts.append(np.concatenate([p[:-1] + a * (p[1:] - p[:-1]), p[-1:]]))
        ref = reference_solve(ocp, starts)
        self.unconverged += not ref.converged
        self._prev = ref.T
        row = gap(ocp, T, ref)
        self.reference_worse += row[0] < -COST_ATOL  # a sound reference is never worse
        self.rows.append(row)


@kernel(error_model="python")
def _riccati_calls(augmented, n, Phi, Gam, Om, g, b, R, d, C, r, ds, dtau, Pm, pv, K, kv) -> int:
    """``n`` calls of the controller's Riccati recursion in a numba loop (no Python between)."""
    status = 0
    for _ in range(n):
        status |= riccati_solve(Phi, Gam, Om, g, b, R, d, C, r, ds, dtau, Pm, pv, K, kv, augmented)
    return status


def riccati_us(ctrl: mpc.MPCController, blocks: int = 200, calls: int = 50) -> float:
    """Median time of one Riccati recursion, the one the controller runs (``augmented`` in
    the line search, the general one in App. B as printed),
    on the data of its last step, timed in blocks of ``calls`` calls in a numba loop [us]."""
    c = ctrl
    augmented = int(c.W[mpc.W_SCHEME]) == mpc.SCHEME_LINE_SEARCH
    r = 1.0 if augmented else float(c.W[mpc.W_REIG])
    args = (c.Phi, c.Gam, c.Om, c.g, c.b, c.R, c.d, c.C, r, c.ds, c.dtau, c.Pm, c.pv, c.K, c.kv)
    _riccati_calls(augmented, 1, *args)
    t = np.empty(blocks)
    clock = time.perf_counter_ns
    for i in range(blocks):
        t0 = clock()
        _riccati_calls(augmented, calls, *args)
        t[i] = (clock() - t0) / calls
    return float(np.median(t)) / 1e3


def summary(times: list[float], iters: list[int], rec: GapRecorder | None, N: int) -> dict:
    """The JSON object of ``--json``."""
    it = np.asarray(iters)
    out: dict = {
        "step_us": summarize(times).as_dict(),
        "iterations": {"mean": float(it.mean()), "max": int(it.max())},
        "N": N,
        "steps": len(times),
    }
    if rec is not None and rec.rows:
        g = np.asarray(rec.rows)
        tau0 = summarize(g[:, 2])
        out["gap"] = {
            "frac_cost_1e-3": float(np.mean(within(g[:, 0], g[:, 1], COST_RTOL[0]))),
            "frac_cost_1e-2": float(np.mean(within(g[:, 0], g[:, 1], COST_RTOL[1]))),
            "tau0_nm_p99": tau0.p99,
            "tau0_nm_max": tau0.max,
            "samples": len(g),
            "reference_unconverged": rec.unconverged,
            "reference_worse": rec.reference_worse,
        }
    return out


def _print_human(s: dict, step: Summary, it: np.ndarray, params: object, name: str) -> None:
    m = params.mpc
    print(f"MPC controller step, {name}, N = {m.N}: {s['steps']} cycles (fill + pack)")
    print(f"  {step.line()}")
    hist = np.bincount(it)
    print("  iterations histogram: " + ", ".join(f"{i}: {c}" for i, c in enumerate(hist) if c))
    print(f"  iterations mean {s['iterations']['mean']:.2f}, max {s['iterations']['max']}")
    print(f"  one Riccati recursion alone (numba loop): median {s['riccati_us_median']:.2f} us")
    if "gap" in s:
        g = s["gap"]
        print(
            f"gap to the OCP's optimum ({m.jacobians.value} Jacobians, r = {m.r}, "
            f"N_it = {m.N_it}), {g['samples']} steps (reference unconverged in "
            f"{g['reference_unconverged']}, worse than the MPC in {g['reference_worse']}):"
        )
        print(
            f"  cost within 1e-3 of the optimum: {g['frac_cost_1e-3'] * 100:.2f} % of the steps, "
            f"within 1e-2: {g['frac_cost_1e-2'] * 100:.2f} %"
        )
        print(f"  |tau_0 - tau_0*|: p99 {g['tau0_nm_p99']:.3g} Nm, max {g['tau0_nm_max']:.3g} Nm")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--scenario", default="form-injection")
    ap.add_argument("--mold", default=None)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--horizon", type=int, default=None, help="prediction steps N")
    ap.add_argument("--jacobians", choices=[j.value for j in JacobianMode], default=None)
    ap.add_argument(
        "--iteration", choices=[i.value for i in IterationScheme], default=None,
        help="iteration scheme (default: the controller file's)",
    )  # fmt: skip
    ap.add_argument("--steps", type=int, default=None, help="stop after this many steps")
    ap.add_argument("--gap-every", type=int, default=1)
    ap.add_argument("--no-gap", action="store_true")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if args.gap_every < 1:
        ap.error("--gap-every must be >= 1")
    if args.steps is not None and args.steps < 1:
        ap.error("--steps must be >= 1")
    try:
        machine = load_machine("default")
        sc = load_scenario(args.scenario)
        mold = load_mold(args.mold or sc.mold or "plate")
        params = load_controller("mpc")
        tuning = params.mpc
        if args.horizon is not None:
            tuning = dataclasses.replace(tuning, N=args.horizon)
        if args.jacobians is not None:
            tuning = dataclasses.replace(tuning, jacobians=JacobianMode(args.jacobians))
        if args.iteration is not None:
            tuning = dataclasses.replace(tuning, iteration=IterationScheme(args.iteration))
        params = dataclasses.replace(params, mpc=tuning)
    except (ConfigError, ValueError) as e:
        ap.error(str(e).splitlines()[0])
    ctrl, times, iters = closed_loop(machine, sc, mold, params, args.seed, None, args.steps)
    rec = None
    if not args.no_gap:
        rec = GapRecorder(args.gap_every)
        closed_loop(machine, sc, mold, params, args.seed, rec, args.steps)
    s = summary(times, iters, rec, params.mpc.N)
    s["riccati_us_median"] = riccati_us(ctrl)
    if args.json:
        print(json.dumps(s))
    else:
        where = f"scenario {sc.name}, mold {mold.name}"
        _print_human(s, summarize(times), np.asarray(iters), params, where)
    return 0


if __name__ == "__main__":
    sys.exit(main())
