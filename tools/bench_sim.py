"""Benchmark: wall time of a simulated injection cycle, and Monte-Carlo throughput.

Usage::

    python tools/bench_sim.py [--repeat 7] [--mc-runs 8] [--workers 2] [--seed 0]

1. One full simulated injection cycle (filling and packing,
   :func:`immhil.experiments.sim.simulate`: the complete plant, the drive, the frame codec and the
   controller on the HIL cycle schedule, sensor noise on) for each controller (mpc, soa) on
   ``form-injection`` and ``melt-cushion-soft``. After one warm-up cycle (JIT / numba cache load)
   the cycle is repeated ``--repeat`` times; prints median, p99 (the max when fewer than 100
   repeats) and max of the wall time, and the real-time factor (simulated time / median wall
   time). Issue target: a real-time factor >= 10 with the MPC.
2. Monte-Carlo throughput (:func:`immhil.experiments.montecarlo.run_montecarlo`, form-injection,
   MPC): ``--mc-runs`` perturbed runs (plus the nominal case) on ``--workers`` local processes. The
   pool start-up (spawning the workers and loading the numba hot paths in each) is timed separately
   from the runs; an end-to-end figure with a fresh pool is printed too.

Wall times only; the tests never assert them (docs/design.md section 6).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import multiprocessing
import os
import sys
import time
from pathlib import Path

if not __package__:  # run as ``python tools/X.py``: import the tools as ``python -m`` does
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import numpy as np

from immhil.config import load_machine, load_mold, load_scenario
from immhil.control.factory import build_controller
from immhil.experiments.montecarlo import run_montecarlo, warm_worker
from immhil.experiments.sim import simulate
from tools.stats import summarize

SCENARIOS = ("form-injection", "melt-cushion-soft")
CONTROLLERS = ("mpc", "soa")


def bench_cycle(scenario_name: str, controller: str, repeat: int, seed: int) -> dict:
    """Time ``repeat`` full cycles after one warm-up; returns the figures."""
    machine = load_machine("default")
    scenario = load_scenario(scenario_name)
    mold = load_mold(scenario.mold)
    ctrl = build_controller(controller, machine, scenario)
    res = simulate(machine, mold, scenario, ctrl, seed=seed)  # warm-up
    walls = []
    for _ in range(repeat):
        ctrl = build_controller(controller, machine, scenario)
        t0 = time.perf_counter()
        res = simulate(machine, mold, scenario, ctrl, seed=seed)
        walls.append(time.perf_counter() - t0)
    sim_t = res.metrics["cycles"] * machine.drive.T_s
    s = summarize(walls)
    return {
        "scenario": scenario_name,
        "controller": controller,
        "sim_s": sim_t,
        "median_s": s.median,
        "p99_s": s.p99 if s.n >= 100 else s.max,  # a p99 of fewer samples is interpolated
        "max_s": s.max,
        "rtf": sim_t / s.median,
        "rtf_worst": sim_t / s.max,
        "completed": res.metrics["completed"],
    }


def _ready(hold_s: float) -> int:
    """Occupy a worker for ``hold_s`` so that the pool starts all its processes."""
    time.sleep(hold_s)
    return os.getpid()


def bench_montecarlo(runs: int, workers: int, seed: int) -> dict:
    """Pool start-up, then ``runs`` Monte-Carlo runs on the warmed pool; and end to end."""
    hold = 0.5
    t0 = time.perf_counter()
    pool = cf.ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=warm_worker,
    )
    try:
        pids = {f.result() for f in [pool.submit(_ready, hold) for _ in range(workers)]}
        startup = time.perf_counter() - t0 - hold
        t1 = time.perf_counter()
        res = run_montecarlo(
            "default", "form-injection", runs=runs, seed=seed, executor=pool, progress=False
        )
        warm = time.perf_counter() - t1
    finally:
        pool.shutdown()
    t2 = time.perf_counter()
    run_montecarlo(
        "default", "form-injection", runs=runs, seed=seed, workers=workers, progress=False
    )
    cold = time.perf_counter() - t2
    per_run = [r.wall_s for r in (res.nominal, *res.records)]
    sims = runs + 1
    return {
        "runs": runs,
        "simulations": sims,
        "workers": workers,
        "started_workers": len(pids),
        "startup_s": startup,
        "warm_s": warm,
        "runs_per_min": 60.0 * sims / warm,
        "cold_s": cold,
        "runs_per_min_cold": 60.0 * sims / cold,
        "median_run_s": float(np.median(per_run)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--repeat", type=int, default=7, help="timed cycles per case")
    ap.add_argument("--mc-runs", type=int, default=8, help="Monte-Carlo runs")
    ap.add_argument("--workers", type=int, default=2, help="Monte-Carlo worker processes")
    ap.add_argument("--seed", type=int, default=0, help="sensor noise / study seed")
    args = ap.parse_args()

    print(f"one full injection cycle (fill + pack), {args.repeat} repeats after warm-up")
    print(f"{os.cpu_count()} CPUs; p99 is the max when fewer than 100 repeats")
    print(
        f"  {'scenario':<18} {'ctrl':<4} {'sim [s]':>8} {'median [s]':>11} {'p99 [s]':>8} "
        f"{'max [s]':>8} {'RTF (median)':>13} {'RTF (max)':>10}"
    )
    for sc in SCENARIOS:
        for c in CONTROLLERS:
            r = bench_cycle(sc, c, args.repeat, args.seed)
            note = "" if r["completed"] else "  (cycle did not complete)"
            print(
                f"  {sc:<18} {c:<4} {r['sim_s']:8.3f} {r['median_s']:11.3f} {r['p99_s']:8.3f} "
                f"{r['max_s']:8.3f} {r['rtf']:12.1f}x {r['rtf_worst']:9.1f}x{note}"
            )
    print("  target: real-time factor >= 10x with the MPC")
    print()
    m = bench_montecarlo(args.mc_runs, args.workers, args.seed)
    print(
        f"Monte-Carlo, form-injection, mpc: {m['runs']} runs + nominal = {m['simulations']} "
        f"simulations on {m['workers']} worker processes"
    )
    print(
        f"  pool start-up (spawn {m['started_workers']} workers + numba cache load): "
        f"{m['startup_s']:.2f} s"
    )
    print(
        f"  runs on the warm pool: {m['warm_s']:.2f} s -> {m['runs_per_min']:.0f} runs/min "
        f"(median {m['median_run_s']:.2f} s per run inside a worker)"
    )
    print(
        f"  end to end with a fresh pool: {m['cold_s']:.2f} s -> "
        f"{m['runs_per_min_cold']:.0f} runs/min"
    )


if __name__ == "__main__":
    main()
