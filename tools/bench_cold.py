"""Benchmark: the first run after an install (empty numba cache) and the next one (warm cache).

Usage::

    python tools/bench_cold.py [--commands demo sim] [--repeat 1] [--json]

Example: ``python tools/bench_cold.py --json``.

For each command (``immhil demo``, ``immhil sim --scenario form-injection --controller mpc``)
and each repetition: a cache directory of its own, empty (``NUMBA_CACHE_DIR``, numba's own
variable: the benchmark's, not the package's), a cold run, then a warm run with that cache.
Each run is the command's console script in a fresh process, in an empty working directory,
its output in a run directory there; measured are its wall time and its peak RSS (the largest
of the process and its children, e.g. the demo's fake inverters: ``ru_maxrss`` of a process
that only waits for it). The cold run's compile seconds per kernel come from its own report
(``immhil.jit.compile_report``, the ``INFO immhil.jit`` lines: a kernel's seconds include the
kernels it calls). Prints median, p99 and max of wall time and peak RSS per command and phase
(with ``--repeat 1`` all three are the one run), and the compile seconds of the kernels.
Timings depend on the machine and its load; docs/mpc.md ("Compile time") gives the figures
measured on the 2-core development VM.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

if not __package__:  # run as ``python tools/X.py``: import the tools as ``python -m`` does
    sys.path[0] = str(Path(__file__).resolve().parents[1])

from tools.stats import summarize

COMMANDS = {
    "demo": ["demo"],
    "sim": ["sim", "--scenario", "form-injection", "--controller", "mpc"],
}
"""The measured commands (arguments of the ``immhil`` console script)."""

# runs the command in a child and reports the child's peak RSS (the largest descendant that
# was waited for: the command, or a fake inverter it started)
_WRAPPER = """
import json, resource, subprocess, sys, time
t = time.perf_counter()
done = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
wall = time.perf_counter() - t
rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
print(json.dumps({"rc": done.returncode, "wall_s": wall, "peak_rss_mb": rss,
                  "stderr": done.stderr}))
"""

_KERNEL_LINE = re.compile(r"INFO immhil\.jit:\s+(\S+) ([0-9.]+) s \(")


def immhil_script() -> str:
    """The ``immhil`` console script beside this Python (the venv's), else on PATH."""
    here = Path(sys.executable).with_name("immhil")
    found = str(here) if here.exists() else shutil.which("immhil")
    if found is None:
        raise SystemExit("bench_cold: no immhil console script (pip install . first)")
    return found


def run_once(args: list[str], cache: Path, work: Path) -> dict:
    """One run of ``immhil args`` with numba's cache in ``cache``, in ``work``."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    done = subprocess.run(
        [sys.executable, "-c", _WRAPPER, immhil_script(), *args],
        env=env,
        cwd=work,
        capture_output=True,
        text=True,
        check=True,
    )
    out = json.loads(done.stdout)
    if out["rc"] != 0:
        raise SystemExit(f"bench_cold: immhil {' '.join(args)} exited {out['rc']}:\n"
                         f"{out['stderr'][-2000:]}")  # fmt: skip
    out["kernels_s"] = {m[1]: float(m[2]) for m in _KERNEL_LINE.finditer(out.pop("stderr"))}
    return out


def measure(name: str, repeat: int, say) -> dict:
    """Cold and warm runs of one command, ``repeat`` times, each with an empty cache."""
    runs: dict[str, list[dict]] = {"cold": [], "warm": []}
    for i in range(repeat):
        with tempfile.TemporaryDirectory(prefix="immhil-bench-cold-") as tmp:
            cache, work = Path(tmp) / "numba-cache", Path(tmp) / "work"
            work.mkdir()
            for phase in ("cold", "warm"):
                t = time.perf_counter()
                out = run_once([*COMMANDS[name], "--out", f"run-{phase}"], cache, work)
                runs[phase].append(out)
                took = time.perf_counter() - t
                say(f"{name} {phase} {i + 1}/{repeat}: {out['wall_s']:.1f} s wall, "
                    f"{out['peak_rss_mb']:.0f} MB peak ({took:.0f} s)")  # fmt: skip
    result: dict = {}
    for phase, rs in runs.items():
        result[phase] = {
            "wall_s": summarize([r["wall_s"] for r in rs]).as_dict(),
            "peak_rss_mb": summarize([r["peak_rss_mb"] for r in rs]).as_dict(),
        }
    kernels = sorted({k for r in runs["cold"] for k in r["kernels_s"]})
    result["cold"]["compile_s"] = {
        k: summarize([r["kernels_s"].get(k, float("nan")) for r in runs["cold"]]).as_dict()
        for k in kernels
    }
    result["warm"]["kernels_compiled"] = sorted({k for r in runs["warm"] for k in r["kernels_s"]})
    return result


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--commands", nargs="+", choices=sorted(COMMANDS), default=list(COMMANDS))
    ap.add_argument("--repeat", type=int, default=1, help="cold+warm pairs per command")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    if args.repeat < 1:
        ap.error("--repeat must be at least 1")
    say = (lambda s: print(s, file=sys.stderr)) if args.json else print
    out = {
        "how": "per repetition an empty NUMBA_CACHE_DIR of its own, a cold run then a warm "
        "run of the immhil console script in a fresh process and an empty directory; wall "
        "time and peak RSS (ru_maxrss of the command and its children); compile seconds per "
        "kernel from the cold run's INFO immhil.jit report (callees included)",
        "python": sys.version.split()[0],
        "cpus": os.cpu_count(),
        "repeat": args.repeat,
        "commands": {name: measure(name, args.repeat, say) for name in args.commands},
    }
    if args.json:
        print(json.dumps(out, indent=1))
        return
    for name, res in out["commands"].items():
        for phase in ("cold", "warm"):
            w, m = res[phase]["wall_s"], res[phase]["peak_rss_mb"]
            print(f"{name:5s} {phase}: wall median {w['median']:.1f} s p99 {w['p99']:.1f} s "
                  f"max {w['max']:.1f} s; peak RSS median {m['median']:.0f} MB "
                  f"p99 {m['p99']:.0f} MB max {m['max']:.0f} MB")  # fmt: skip
        for k, s in res["cold"]["compile_s"].items():
            print(f"      compile {k:36s} median {s['median']:5.1f} s  max {s['max']:5.1f} s")


if __name__ == "__main__":
    main()
