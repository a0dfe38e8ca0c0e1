"""Consecutive real-time HIL runs against lockstep: do they complete, and control as well?

Usage::

    python tools/rt_runs.py [--runs 10] [--load 2] [--scenario form-injection] [--seed 5]
        [--json] [--keep DIR]

One lockstep run, then ``--runs`` real-time runs of the same scenario with the MPC, each
``immhil run`` against a fake inverter of its own with the same noise seed, the default safety
supervision and each side's default placement (:mod:`immhil.testing.hil`, what the pytest
plugin's ``hil_run`` does); ``--load N`` runs N CPU-bound processes of ordinary priority for
the whole time (tools/load.py). Prints per real-time run: its exit status and stop reason,
deadline misses and held cycles, and the largest deviation of a control metric (the
``fill`` and ``pack`` blocks of metrics.json) from the lockstep run; then how many runs
completed without a safe stop and with every control metric within :data:`REL_TOL` of the
lockstep run's (or within the metric's resolution, :data:`RESOLUTION`, where the lockstep value
is too small for a share of it to mean anything).

Target (issue 31, this 2-core machine, ``--load 2``): 10 of 10 runs complete without a safe
stop, every control metric within 1 %. Exit status 0 when every run met it.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
from pathlib import Path

if not __package__:  # run as ``python tools/X.py``: import the tools as ``python -m`` does
    sys.path[0] = str(Path(__file__).resolve().parents[1])

from tools import load

REL_TOL = 0.01
"""A control metric of a real-time run within this share of the lockstep run's."""
RESOLUTION = {"_mm_s": 0.01, "_bar": 0.01, "_s": 0.002}
"""The smallest difference that means anything, by the metric's unit suffix: 0.01 mm/s,
0.01 bar, 2 cycles."""
BLOCKS = ("fill", "pack")
INTERRUPTED = (130, 143)
"""``immhil run``'s exit statuses after SIGINT / SIGTERM: the series stops with that status."""


def _resolution(key: str) -> float:
    return next((v for suffix, v in RESOLUTION.items() if key.endswith(suffix)), 0.0)


def deviations(run: dict, ref: dict) -> dict[str, float]:
    """Per control metric ``block.key``: ``|run - ref| / max(|ref|, resolution / REL_TOL)``
    (within :data:`REL_TOL` of the lockstep value, or within the resolution where that is
    smaller than the resolution; inf for a metric missing in the run: its phase never ran)."""
    out: dict[str, float] = {}
    for block in BLOCKS:
        for key, want in (ref.get(block) or {}).items():
            got = (run.get(block) or {}).get(key)
            if got is None:
                out[f"{block}.{key}"] = math.inf
                continue
            scale = max(abs(want), _resolution(key) / REL_TOL)
            if scale:
                out[f"{block}.{key}"] = abs(got - want) / scale
            else:  # a metric of no known unit that is 0 in lockstep: equal or not
                out[f"{block}.{key}"] = 0.0 if got == want else math.inf
    return out


def one_run(root: Path, scenario: str, seed: int, realtime: bool) -> dict:
    """``immhil run`` against a fake inverter of its own under ``root``: the HilResult's
    figures."""
    from immhil.testing.hil import run_gateway, start_fake_inverter

    fake = start_fake_inverter(root, mold="plate", seed=seed, lockstep=not realtime,
                               record=False)  # fmt: skip
    res = run_gateway(fake, root / "run", scenario=scenario, realtime=realtime)
    return {
        "exit_status": res.exit_status,
        "completed": res.completed,
        "stop_reason": res.stop_reason,
        "metrics": res.metrics,
        "held": int((res.metrics.get("safety") or {}).get("held_cycles", 0) or 0),
        "timing": res.timing,
    }


def main(argv: list[str] | None = None) -> int:
    """The command (``--help``)."""
    ap = argparse.ArgumentParser(
        prog="rt_runs.py", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    ap.add_argument("--runs", type=int, default=10, help="real-time runs (default 10)")
    ap.add_argument("--load", type=int, default=0, metavar="N", help="CPU-bound processes beside")
    ap.add_argument("--scenario", default="form-injection", help="scenario name or YAML path")
    ap.add_argument("--seed", type=int, default=5, help="the fake inverter's noise seed")
    ap.add_argument("--keep", default=None, metavar="DIR", help="keep the run directories here")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if args.runs < 1 or args.load < 0:
        ap.error("--runs must be 1 or more, --load 0 or more")
    say = (lambda *a, **k: None) if args.json else print
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="rt-runs-"))
    if args.keep:
        root.mkdir(parents=True, exist_ok=True)
        if any(root.iterdir()):
            ap.error(f"--keep {root}: not empty (a previous run's directories?)")
    rows = []
    try:
        with load.cpu_load(args.load):
            ref = one_run(root / "lockstep", args.scenario, args.seed, realtime=False)
            if not ref["completed"]:
                print(f"rt_runs.py: the lockstep run did not complete: {ref}", file=sys.stderr)
                return 1
            say(f"lockstep: {ref['metrics'].get('cycles')} cycles; {args.runs} real-time runs"
                f" with {args.load} CPU-bound processes beside")  # fmt: skip
            for i in range(args.runs):
                r = one_run(root / f"rt-{i}", args.scenario, args.seed, realtime=True)
                dev = deviations(r["metrics"], ref["metrics"])
                worst = max(dev, key=dev.get) if dev else None
                r_ok = (
                    r["completed"]
                    and r["stop_reason"] is None
                    and all(v <= REL_TOL for v in dev.values())
                )
                t = r["timing"]
                row = {
                    "run": i, "ok": r_ok, "exit_status": r["exit_status"],
                    "stop_reason": r["stop_reason"], "deadline_misses": t["deadline_misses"],
                    "held_cycles": r["held"], "tpdo_late": t["tpdo_late"],
                    "rx_latency_p99_us": t["rx_latency_p99_us"],
                    "worst_metric": worst,
                    "worst_deviation_pct": None if worst is None else round(100 * dev[worst], 3),
                }  # fmt: skip
                rows.append(row)
                if r["exit_status"] in INTERRUPTED:  # Ctrl-C or SIGTERM ended that run
                    say(f"  run {i}: interrupted (exit {r['exit_status']}): no more runs")
                    return r["exit_status"]
                say(
                    f"  run {i}: exit {r['exit_status']}"
                    f"{' (' + str(r['stop_reason']) + ')' if r['stop_reason'] else ''}, "
                    f"{t['deadline_misses']} deadline misses, {r['held']} held cycles, "
                    f"worst metric {worst} {row['worst_deviation_pct']} % of lockstep's "
                    f"-> {'ok' if r_ok else 'NOT OK'}",
                    flush=True,
                )
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    ok = sum(r["ok"] for r in rows)
    summary = {
        "runs": args.runs, "ok": ok, "scenario": args.scenario, "seed": args.seed,
        "load": load.describe(args.load) if args.load else None,
        "rel_tol": REL_TOL, "rows": rows,
    }  # fmt: skip
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{ok} of {args.runs} real-time runs completed without a safe stop, every "
              f"control metric within {REL_TOL:.0%} of lockstep")  # fmt: skip
    return 0 if ok == args.runs else 1


if __name__ == "__main__":
    sys.exit(main())
