"""``immhil compare``: one scenario with the MPC and the baseline (docs/design.md section 5)."""

from __future__ import annotations

import argparse
from typing import Any

from immhil.cli.common import (
    EXIT_OK,
    Out,
    add_command,
    add_json_argument,
    add_machine_argument,
    add_mold_argument,
    add_noise_arguments,
    add_out_argument,
    add_scenario_argument,
    noise_seed,
    progress_enabled,
)


def cmd_compare(args: argparse.Namespace, out: Out) -> int:
    """The same scenario with the MPC and the industrial baseline: a table and a figure."""
    from pathlib import Path

    from immhil.config import load_machine
    from immhil.experiments.families import compare, format_table, metrics_rows
    from immhil.progress import bar_factory
    from immhil.record.plots import plot_compare

    bars = bar_factory(progress_enabled(args), out.stderr)
    runs = compare(args.machine, args.scenario, mold=args.mold, seed=noise_seed(args), bars=bars)
    out.text(format_table(runs))
    files = []
    if args.out:
        out_dir = Path(args.out)
        machine = load_machine(args.machine)
        files.append(
            plot_compare(
                [(r.controller.upper(), r.result.columns) for r in runs],
                machine,
                f"MPC vs SOA: {runs[0].scenario} / {runs[0].mold}",
                out_dir / "compare.png",
            )
        )
        for r in runs:
            files.append(r.result.write_csv(out_dir / f"cycles-{r.controller}.csv"))
        for f in files:
            out.text(f"wrote {f}")
    out.result({"runs": metrics_rows(runs), "files": [str(f) for f in files]})
    return EXIT_OK


def add_subparser(subparsers: Any) -> None:
    """Register ``immhil compare``."""
    p = add_command(
        subparsers,
        "compare",
        help="one scenario with the MPC and the industrial baseline",
        description="Simulate a scenario with the MPC and with the state-of-the-art (SOA) "
        "baseline and print one table; with --out also one figure (the paper's Fig. 8).",
        epilog="Example:\n  immhil compare --scenario form-injection-p40 --out runs/cmp",
    )
    add_machine_argument(p)
    add_scenario_argument(p)
    add_mold_argument(p, help="mold (default: the scenario's)")
    add_out_argument(p, "directory for the figure and CSVs")
    add_noise_arguments(p)
    add_json_argument(p)
    p.set_defaults(func=cmd_compare)
