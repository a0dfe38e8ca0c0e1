"""Benchmark: the MPC step of two versions of ``immhil/control/mpc.py``, side by side.

Usage::

    git show <rev>:immhil/control/mpc.py > /tmp/mpc_a.py
    python tools/ab_mpc.py --a /tmp/mpc_a.py [--rounds 8] [--jacobians frozen] [--json]

Runs the closed form-injection cycle of ``tools/bench_mpc.py`` (``closed_loop``, no gap pass)
alternately with version A (the file given, loaded as a module of its own) and version B (the
installed tree), ``--rounds`` times each, in the order A B B A A B ..., and prints per version
the step median, p99 and max of every round and their means. On a shared VM whose speed
drifts by tens of percent within minutes, only versions timed in the same sitting,
interleaved, can be compared; one run each is not a comparison. Version A must be a whole
``mpc.py`` that works with the rest of the tree (the same ``MPCController`` interface).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import sys
from collections.abc import Sequence
from pathlib import Path

if not __package__:  # run as ``python tools/X.py``: import the tools as ``python -m`` does
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import numpy as np

from immhil.config import JacobianMode, load_controller, load_machine, load_mold, load_scenario
from immhil.control import mpc as tree_mpc
from tools import bench_mpc  # the closed loop of the MPC benchmark
from tools.stats import summarize


def load_version(path: Path) -> object:
    """The file ``path`` as a module named ``immhil_ab_<stem>``."""
    spec = importlib.util.spec_from_file_location(f"immhil_ab_{path.stem}", path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {path}")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def rounds(versions: dict[str, object], n: int, params: object) -> dict[str, list[dict]]:
    """``n`` closed loops of each version, alternating; per version one summary per round."""
    machine = load_machine("default")
    sc = load_scenario("form-injection")
    mold = load_mold(sc.mold or "plate")
    names = list(versions)
    out: dict[str, list[dict]] = {k: [] for k in names}
    for r in range(n):
        for name in names if r % 2 == 0 else names[::-1]:
            bench_mpc.mpc = versions[name]  # closed_loop builds its controller from this module
            try:
                _, times, iters = bench_mpc.closed_loop(machine, sc, mold, params, seed=1)
            finally:
                bench_mpc.mpc = tree_mpc
            out[name].append({**summarize(times).as_dict(), "iterations": int(np.sum(iters))})
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--a", type=Path, required=True, help="an mpc.py to compare with the tree")
    ap.add_argument("--rounds", type=int, default=8, help="closed loops per version")
    ap.add_argument("--jacobians", choices=[j.value for j in JacobianMode], default=None)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if args.rounds < 1:
        ap.error("--rounds must be >= 1")
    if not args.a.is_file():
        ap.error(f"--a {args.a}: no such file")
    params = load_controller("mpc")
    if args.jacobians is not None:
        tuning = dataclasses.replace(params.mpc, jacobians=JacobianMode(args.jacobians))
        params = dataclasses.replace(params, mpc=tuning)
    res = rounds({"A": load_version(args.a), "B": tree_mpc}, args.rounds, params)
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"MPC step, closed form-injection cycle, {args.rounds} rounds each, alternating [us]")
    for name, rows in res.items():
        med = [r["median"] for r in rows]
        p99 = [r["p99"] for r in rows]
        mx = [r["max"] for r in rows]
        label = f"A {args.a}" if name == "A" else "B the tree"
        print(f"  {label}")
        print("    median " + " ".join(f"{v:6.2f}" for v in med) + f"  | mean {np.mean(med):.2f}")
        print("    p99    " + " ".join(f"{v:6.1f}" for v in p99) + f"  | mean {np.mean(p99):.1f}")
        print("    max    " + " ".join(f"{v:6.0f}" for v in mx) + f"  | mean {np.mean(mx):.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
