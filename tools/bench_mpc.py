"""Benchmark: per-cycle time of the whole MPC step, and how far the paper's scheme is from optimal.

Usage::

    python tools/bench_mpc.py [--scenario form-injection] [--mold plate] [--seed 1]
                              [--gap-every 10] [--no-gap]

Runs one closed form-injection + packing cycle in the offline simulation (the HIL cycle
schedule through the frame codec, sensor noise on) and times ``MPCController.step`` (load
estimator, references and phase logic, delay compensation, linearisation, up to N_it Riccati
iterations, setpoint) after JIT warm-up. Prints median, p99 and max in microseconds and the
histogram of iterations.

Optimality gap: every ``--gap-every``-th cycle the same OCP (same initial state, estimate,
references, z_0) is re-solved with ``jacobians: exact``, r = 1 and iterations to convergence;
the benchmark prints the relative cost gap of the paper's solution (frozen Jacobians, r, N_it)
and ``max_j |tau_j - tau_j*|`` and the setpoint difference.

Like the real-time gateway, the benchmark calls ``gc.freeze()`` after warm-up, so the cyclic
garbage collector does not pause the timed loop. Targets (issue 3, 2-core dev machine):
median <= 25 us, p99 <= 75 us.
"""

from __future__ import annotations

import argparse
import gc
import time

import numpy as np

from immhil.bus.codec import FrameCodec
from immhil.config import load_controller, load_machine, load_mold, load_scenario
from immhil.control import mpc
from immhil.control.references import Phase
from immhil.emulator.sync import DriveEmulation
from immhil.gateway.decode import GatewayCodec
from immhil.units import RPM


def _gap(ctrl: mpc.MPCController) -> tuple[float, float, float, float]:
    """(relative cost gap, max |tau - tau*| Nm, |n_d - n_d*| rpm, paper cost) at this step."""
    W = ctrl.W.copy()
    W[mpc.W_EXACT] = 1.0
    W[mpc.W_REIG] = 1.0
    W[mpc.W_NIT] = 300
    W[mpc.W_DTAU] = 1e-12
    x0 = ctrl.tmp[3].copy()
    z0 = float(ctrl.info[mpc.F_Z0])
    c_no = ctrl.estimator.c_no_hat
    phase = mpc.PHASE_FILL if ctrl.phase is Phase.FILL else mpc.PHASE_PACK
    XD, PD = ctrl.XD.copy(), ctrl.PD.copy()
    T_paper = ctrl.T.copy()
    S_paper = ctrl.S.copy()
    N = ctrl.N
    S = np.zeros((N + 1, mpc.NS))
    g, Om, b = (
        np.zeros((N + 1, mpc.NS)),
        np.zeros((N + 1, mpc.NS, mpc.NS)),
        np.zeros((N + 1, mpc.NS)),
    )
    tmp = np.zeros((8, 3))
    J_paper = mpc.ocp_cost(
        x0, z0, T_paper, c_no, phase, XD, PD, ctrl.P, W, ctrl.vx, ctrl.vv, S, g, Om, b, tmp
    )
    T = T_paper.copy()
    work = [
        np.zeros_like(a)
        for a in (
            ctrl.S,
            ctrl.Phi,
            ctrl.Gam,
            ctrl.Om,
            ctrl.g,
            ctrl.b,
            ctrl.R,
            ctrl.d,
            ctrl.C,
            ctrl.ds,
            ctrl.dtau,
            ctrl.Pm,
            ctrl.pv,
            ctrl.K,
            ctrl.kv,
        )
    ]
    info = np.zeros(mpc.N_INFO)
    mpc.ocp_solve(
        x0, z0, T, c_no, phase, XD, PD, ctrl.P, W, ctrl.vx, ctrl.vv, *work, np.zeros((8, 3)), info
    )

    def cost(tt: np.ndarray) -> float:
        return mpc.ocp_cost(
            x0,
            z0,
            np.ascontiguousarray(tt),
            c_no,
            phase,
            XD,
            PD,
            ctrl.P,
            W,
            ctrl.vx,
            ctrl.vv,
            S,
            g,
            Om,
            b,
            tmp,
        )

    J_opt = cost(T)
    # the reference optimizer on the same OCP, timed: scipy BFGS (single shooting) from the
    # same warm start as the MPC (CasADi/IPOPT would go here where installed)
    from scipy.optimize import minimize

    t0 = time.perf_counter()
    minimize(cost, T_paper, method="BFGS", options={"gtol": 1e-8, "maxiter": 2000})
    t_ref = time.perf_counter() - t0
    ok = info[mpc.F_CONVERGED] == 1.0 and np.all(np.isfinite(T)) and J_opt <= J_paper
    if not ok:
        # full Newton-type steps without globalisation can diverge far from the warm start;
        # then the reference is a quasi-Newton minimisation of the same OCP cost instead
        res = minimize(cost, T_paper, method="BFGS", options={"gtol": 1e-10, "maxiter": 2000})
        T = np.ascontiguousarray(res.x)
        J_opt = cost(T)
    mpc.ocp_cost(
        x0, z0, T, c_no, phase, XD, PD, ctrl.P, W, ctrl.vx, ctrl.vv, work[0], g, Om, b, tmp
    )
    S_opt = work[0]
    Tp_ratio = W[mpc.W_TS] / (W[mpc.W_TS] * W[mpc.W_NP])
    nd_p = S_paper[0, 2] + Tp_ratio * (S_paper[1, 2] - S_paper[0, 2])
    nd_o = S_opt[0, 2] + Tp_ratio * (S_opt[1, 2] - S_opt[0, 2])
    rel = (J_paper - J_opt) / max(abs(J_opt), 1e-300)
    return (
        rel,
        float(np.max(np.abs(T_paper - T))) * W[mpc.W_TAUREF],
        abs(nd_p - nd_o) * W[mpc.W_NREF] / RPM,
        J_paper - J_opt,
        t_ref * 1e6,
    )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--scenario", default="form-injection")
    ap.add_argument("--mold", default=None)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--gap-every", type=int, default=10)
    ap.add_argument("--no-gap", action="store_true")
    args = ap.parse_args()
    machine = load_machine("default")
    sc = load_scenario(args.scenario)
    mold = load_mold(args.mold or sc.mold or "plate")

    def closed_loop(with_gap: bool):
        """One closed cycle; the optimality samples in a separate pass, so that the heavy
        reference solves do not disturb the timed steps (caches, CPU frequency)."""
        ctrl = mpc.MPCController(machine, sc, load_controller("mpc"))
        ctrl.warm_up()
        # as the real-time gateway does after start-up: no cyclic GC pauses in the timed loop
        gc.collect()
        gc.freeze()
        codec = FrameCodec.from_devices(rated_torque_Nm=machine.drive.tau_max)
        drive = DriveEmulation(machine, mold, codec, sc.x_start, seed=args.seed)
        gw = GatewayCodec(codec)
        times, iters, gaps = [], [], []
        counter = 0
        clock = time.perf_counter_ns
        k = 0
        while True:
            counter = codec.next_sync_counter(counter)
            m = gw.measurement(k, drive.sync(counter))
            t0 = clock()
            n_d = ctrl.step(m)
            t1 = clock()
            if ctrl.phase is Phase.DONE:
                break
            times.append((t1 - t0) / 1e3)
            iters.append(ctrl.last.iterations)
            if with_gap and k % args.gap_every == 0:
                gaps.append(_gap(ctrl))
            drive.receive_setpoint(gw.setpoint(n_d, counter))
            k += 1
        gc.unfreeze()
        return ctrl, times, iters, gaps

    ctrl, times, iters, _ = closed_loop(False)
    gaps = [] if args.no_gap else closed_loop(True)[3]
    t = np.array(times)
    it = np.array(iters)
    print(
        f"MPC controller step, scenario {sc.name}, mold {mold.name}: {t.size} cycles "
        f"(fill + pack) after warm-up"
    )
    print(
        f"  median {np.median(t):7.2f} us   p99 {np.percentile(t, 99):7.2f} us   "
        f"max {t.max():8.2f} us"
    )
    hist = np.bincount(it)
    print("  iterations histogram: " + ", ".join(f"{i}: {c}" for i, c in enumerate(hist) if c))
    print(
        f"  termination rule ended {np.mean(it < ctrl.params.mpc.N_it) * 100:.1f} % of the "
        f"steps (the rest used N_it = {ctrl.params.mpc.N_it})"
    )
    if gaps:
        g = np.array(gaps)
        print(
            f"optimality of the paper's scheme (frozen Jacobians, r = {ctrl.params.mpc.r}, "
            f"N_it = {ctrl.params.mpc.N_it}) vs exact Jacobians, r = 1, converged; "
            f"{len(g)} samples:"
        )
        print(
            f"  relative cost gap: median {np.median(g[:, 0]):.3g}, p99 "
            f"{np.percentile(g[:, 0], 99):.3g}, max {g[:, 0].max():.3g} (large where the "
            "optimal cost is ~0)"
        )
        print(
            f"  absolute cost gap: median {np.median(g[:, 3]):.3g}, p99 "
            f"{np.percentile(g[:, 3], 99):.3g}, max {g[:, 3].max():.3g}"
        )
        print(
            f"  max_j |tau_j - tau_j*|: median {np.median(g[:, 1]):.3g} Nm, p99 "
            f"{np.percentile(g[:, 1], 99):.3g} Nm, max {g[:, 1].max():.3g} Nm"
        )
        print(
            f"  reference optimizer (scipy BFGS on the same OCP): median "
            f"{np.median(g[:, 4]):.0f} us per solve, {np.median(g[:, 4]) / np.median(t):.0f}x "
            "the median MPC step"
        )
        print(
            f"  |n_p^d - n_p^d*|: median {np.median(g[:, 2]):.3g} rpm, p99 "
            f"{np.percentile(g[:, 2], 99):.3g} rpm, max {g[:, 2].max():.3g} rpm"
        )


if __name__ == "__main__":
    main()
