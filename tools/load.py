"""Other work beside a benchmark: N CPU-bound processes of ordinary priority (``--load N``).

A HIL bench PC runs logging, plotting and an editor beside the loop; the CI machine runs the
rest of a test suite. :func:`cpu_load` stands for that: N processes that spin in a Python
loop (the work of ``yes > /dev/null``), as SCHED_OTHER with nice 0 on every CPU of the machine
(:func:`immhil.rt.normal_scheduling`, as a child process gets it), started before the measured
part and killed after it on every exit. ``describe(n)`` is what a benchmark's JSON says of it.

Usage (a 30 s load from a shell, e.g. beside ``immhil demo --realtime``)::

    python tools/load.py 2 --seconds 30
"""

from __future__ import annotations

import argparse
import contextlib
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

if not __package__:  # run as ``python tools/X.py``: import the tools as ``python -m`` does
    sys.path[0] = str(Path(__file__).resolve().parents[1])

SPIN = "while True: pass"
"""What each load process runs."""


def describe(n: int) -> dict:
    """How the load of a run was made (for a benchmark's JSON)."""
    return {
        "processes": n,
        "kind": f"python -c {SPIN!r}: CPU-bound, SCHED_OTHER nice 0, on every CPU (not pinned)",
    }


@contextlib.contextmanager
def cpu_load(n: int) -> Iterator[list[subprocess.Popen]]:
    """``n`` CPU-bound processes for the duration of a ``with`` block (none for ``n`` 0);
    killed and reaped on every exit, Ctrl-C included."""
    if n < 0:
        raise ValueError(f"the load is 0 or more processes, got {n}")
    from immhil.rt import normal_scheduling

    procs: list[subprocess.Popen] = []
    try:
        for _ in range(n):
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-c", SPIN],
                    preexec_fn=normal_scheduling,
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )  # fmt: skip
            )
        yield procs
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        for p in procs:
            p.wait()


def main(argv: list[str] | None = None) -> int:
    """The command (``--help``)."""
    ap = argparse.ArgumentParser(
        prog="load.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("processes", type=int, help="CPU-bound processes to run")
    ap.add_argument("--seconds", type=float, default=60.0, help="how long (default 60)")
    args = ap.parse_args(argv)
    if args.processes < 0 or not args.seconds > 0:
        ap.error("processes must be 0 or more and --seconds positive")
    print(f"load.py: {args.processes} CPU-bound processes for {args.seconds:g} s", flush=True)
    with contextlib.suppress(KeyboardInterrupt), cpu_load(args.processes):
        time.sleep(args.seconds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
