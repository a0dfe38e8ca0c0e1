"""A/B of the MPC step between two checkouts, each with its own venv, at the same time.

Usage::

    python tools/ab_trees.py --a ../immhil-before --b . [--rounds 20] [--json]

Example: ``git worktree add ../before HEAD~3 && (cd ../before && python3 -m venv .venv &&
.venv/bin/pip install -e .) && python tools/ab_trees.py --a ../before --b .``

``tools/ab_mpc.py`` swaps ``mpc.py`` alone; a change that spans modules (the kernels' call
structure, ``riccati.py``, ``immhil/jit.py``) needs two whole trees. This VM's speed drifts by
tens of percent within seconds, for minutes, so two runs one after the other compare the
host's moods. Here both trees replay the same measurements at once, each pinned to one CPU
(``taskset``), then again with the CPUs swapped: the host's mood falls on both.

The measurements are one closed form-injection cycle of tree A's offline simulation
(``immhil sim --seed 0``, its ``cycles.csv``: ``x_s``, ``p_h``, ``n_p`` as recorded). Each tree
replays them ``--rounds`` times through a fresh MPC controller (``build_controller("mpc")``,
warmed up, ``gc.freeze()``), timing each ``step``; a step's figure is its minimum over the
rounds (noise only adds time). Prints per tree and CPU placement the median, p99 and max of
those per-step minima [us], and their sum over the cycle.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

if not __package__:  # run as ``python tools/X.py``: import the tools as ``python -m`` does
    sys.path[0] = str(Path(__file__).resolve().parents[1])

from tools.stats import summarize

# run by each tree's own Python (``-c``, in a directory without a package, so the tree's own
# immhil is imported): the per-step minima of ``rounds`` replays [ns], as JSON
REPLAY = """
import csv, gc, json, sys, time
import numpy as np
from immhil.config import load_machine, load_scenario
from immhil.control.controller import Measurement
from immhil.control.factory import build_controller
cycles, rounds = sys.argv[1], int(sys.argv[2])
with open(cycles) as f:
    rows = list(csv.DictReader(f))
ms = [Measurement(int(r["k"]), float(r["x_s_mm"]) / 1e3, float(r["p_h_bar"]) * 1e5,
                  float(r["n_p_rpm"]) / 60.0, float(r["tau_el_Nm"])) for r in rows]
machine, scenario = load_machine("default"), load_scenario("form-injection")
best = np.full(len(ms), np.inf)
t = np.empty(len(ms))
clock = time.perf_counter_ns
for _ in range(rounds):
    ctrl = build_controller("mpc", machine, scenario)
    ctrl.warm_up()
    gc.collect()
    gc.freeze()
    for i, m in enumerate(ms):
        t0 = clock()
        ctrl.step(m)
        t[i] = clock() - t0
    np.minimum(best, t, out=best)
    gc.unfreeze()
print(json.dumps(best.tolist()))
"""


def _python(tree: Path) -> str:
    py = tree / ".venv" / "bin" / "python"
    if not py.exists():
        raise SystemExit(f"ab_trees: {py} missing (make the tree's venv: pip install -e .)")
    return str(py)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--a", type=Path, help="tree A (with .venv)")
    ap.add_argument("--b", type=Path, help="tree B (with .venv)")
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if args.a is None or args.b is None:
        ap.error("--a and --b are required")
    trees = {"A": args.a.resolve(), "B": args.b.resolve()}
    with tempfile.TemporaryDirectory(prefix="immhil-ab-") as tmp:
        out = Path(tmp) / "sim"
        subprocess.run(
            [_python(trees["A"]), "-m", "immhil", "-q", "sim", "--scenario", "form-injection",
             "--controller", "mpc", "--seed", "0", "--out", str(out)],
            check=True, cwd=tmp, stdout=subprocess.DEVNULL,
        )  # fmt: skip
        results = []
        for swap in (False, True):
            cpus = {"A": "1" if swap else "0", "B": "0" if swap else "1"}
            procs = {
                k: subprocess.Popen(
                    [
                        "taskset",
                        "-c",
                        cpus[k],
                        _python(tree),
                        "-c",
                        REPLAY,
                        str(out / "cycles.csv"),
                        str(args.rounds),
                    ],
                    cwd=tmp,
                    stdout=subprocess.PIPE,
                    text=True,
                )  # fmt: skip
                for k, tree in trees.items()
            }
            row = {}
            for k, p in procs.items():
                ns = json.loads(p.communicate()[0])
                if p.returncode != 0:
                    raise SystemExit(f"ab_trees: the replay in tree {k} failed")
                us = [x / 1e3 for x in ns]
                row[k] = {"cpu": int(cpus[k]), **summarize(us).as_dict(), "sum": sum(us),
                          "steps": len(us)}  # fmt: skip
            results.append(row)
    report = {"how": "replay of one cycle, per-step minimum over the rounds, A and B at once "
              "on one CPU each, then swapped", "rounds": args.rounds,
              "trees": {k: str(v) for k, v in trees.items()}, "runs": results}  # fmt: skip
    if args.json:
        print(json.dumps(report, indent=1))
        return
    for row in results:
        for k in ("A", "B"):
            r = row[k]
            print(f"{k} (cpu {r['cpu']}): median {r['median']:.3f} us  p99 {r['p99']:.2f} us  "
                  f"max {r['max']:.1f} us  sum {r['sum']:.0f} us, {r['steps']} steps")  # fmt: skip


if __name__ == "__main__":
    main()
