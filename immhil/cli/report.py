"""``immhil report``: plots and a report from a run's logs (docs/design.md section 5)."""

from __future__ import annotations

import argparse
from typing import Any

from immhil.cli.common import (
    EXIT_OK,
    Out,
    add_command,
    add_json_argument,
    add_machine_argument,
    add_out_argument,
)


def cmd_report(args: argparse.Namespace, out: Out) -> int:
    """Regenerate the plot and report.md of a run directory or a frame log; the last line is
    the verdict (how the run ended, whether its record is whole)."""
    from pathlib import Path

    from immhil.config import load_machine, load_scenario
    from immhil.experiments.report import build_report, console_lines

    machine = load_machine(args.machine)
    scenario = load_scenario(args.scenario) if args.scenario else None
    res = build_report(
        Path(args.run), Path(args.out) if args.out else None, machine=machine, scenario=scenario
    )
    for line in console_lines(res):
        out.text(line)
    for f in res["files"]:
        out.text(f"wrote {f}")
    out.text(f"verdict: {res['verdict']}")
    out.result(res)
    return EXIT_OK


def add_subparser(subparsers: Any) -> None:
    """Register ``immhil report``."""
    p = add_command(
        subparsers,
        "report",
        help="regenerate plots and a report from a run's logs (or a plain frame log)",
        description="Rebuild report.png and report.md from a run directory (cycles.csv of "
        "immhil sim / run / demo) or from a python-can frame log (.log, .asc, .blf) decoded "
        "with the frame codec. The report opens with a one-line verdict (complete, safe stop, "
        "interrupted, incomplete, no cycle; PARTIAL when the record is cut or metrics.json is "
        "missing), then mode, deadline misses and held cycles (count and per 10^4 cycles), "
        "receive latency, events and trips, and the paper's metrics recomputed from the "
        "signals (a phase that never ran has none). Any run directory gives a report, also "
        "one cut by a crash or stopped before its first cycle; the exit status is 0 when the "
        "report was written, whatever the verdict. With --scenario the metrics are "
        "recomputed for a frame log too (the phase logic is replayed on the measurements).",
        epilog="Examples:\n  immhil report runs/first/form-injection\n"
        "  immhil report bus.log --scenario form-injection --out runs/review",
    )
    p.add_argument("run", help="run directory or frame log file")
    add_out_argument(p, "output directory (default: next to it)")
    add_machine_argument(p)
    p.add_argument("--scenario", default=None, help="scenario (needed for a frame log)")
    add_json_argument(p)
    p.set_defaults(func=cmd_report)
