"""Benchmark: wall time of one 1 ms plant + drive advance (complete model, RK4 substeps).

Usage::

    python tools/bench_plant.py [--cycles 20000] [--machine default] [--mold plate]

Prints median, p99 and max in microseconds of ``InjectionUnit.advance()`` (the call the
fake inverter and the offline simulation make once per cycle), measured over a filling
stroke after JIT warm-up. Target (issue 2): median <= 10 us.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

if not __package__:  # run as ``python tools/X.py``: import the tools as ``python -m`` does
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import numpy as np

from immhil.config import load_machine, load_mold
from immhil.plant.drive import InjectionUnit
from immhil.units import MM, RPM
from tools.stats import summarize


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--cycles", type=int, default=20000)
    ap.add_argument("--machine", default="default")
    ap.add_argument("--mold", default="plate")
    args = ap.parse_args()
    machine = load_machine(args.machine)
    unit = InjectionUnit(machine, load_mold(args.mold), 120 * MM)
    unit.advance()  # JIT warm-up (or load from the numba cache)
    t = np.empty(args.cycles)
    clock = time.perf_counter_ns
    for k in range(args.cycles):
        if k % 1500 == 0:  # a fresh stroke every 1.5 s so the whole range is exercised
            unit.reset(120 * MM)
        t0 = clock()
        unit.advance()
        t[k] = clock() - t0
        unit.latch(-2000 * RPM if k % 1500 < 900 else 0.0)
    us = summarize(t / 1e3)
    print(
        f"plant + drive advance, 1 ms cycle, {machine.drive.substeps} RK4 substeps, "
        f"{args.cycles} cycles"
    )
    print(f"  {us.line()}")
    print(f"  share of a 1 ms cycle (median): {us.median / 10:.2f} %")


if __name__ == "__main__":
    main()
