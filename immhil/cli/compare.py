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
    add_run_dir_arguments,
    add_scenario_argument,
    claim_out,
    noise_seed,
    progress_enabled,
)


def cmd_compare(args: argparse.Namespace, out: Out) -> int:
    """The same scenario with the MPC and the industrial baseline: a table and, with --out, a
    figure, the cycle CSVs and metrics.json."""
    import json

    from immhil.config import load_machine
    from immhil.experiments.families import compare, format_table, metrics_rows
    from immhil.progress import bar_factory
    from immhil.record.plots import controller_name, plot_compare

    bars = bar_factory(progress_enabled(args), out.stderr)
    seed = noise_seed(args)
    out_dir = claim_out(args, out, "compare", reserve=0, optional=True)
    runs = compare(args.machine, args.scenario, mold=args.mold, seed=seed, bars=bars)
    out.text(format_table(runs))
    files = []
    if out_dir is not None:
        machine = load_machine(args.machine)
        names = [controller_name(r.controller) for r in runs]
        files.append(
            plot_compare(
                [(name, r.result.columns) for name, r in zip(names, runs, strict=True)],
                machine,
                f"{' vs '.join(names)}: {runs[0].scenario} / {runs[0].mold}",
                out_dir / "compare.png",
            )
        )
        for r in runs:
            files.append(r.result.write_csv(out_dir / f"cycles-{r.controller}.csv"))
        mpath = out_dir / "metrics.json"
        mpath.write_text(json.dumps(compare_metrics(runs, args.machine, seed), indent=2) + "\n")
        files.append(mpath)
        for f in files:
            out.text(f"wrote {f}")
    out.result({"runs": metrics_rows(runs), "files": [str(f) for f in files]})
    return EXIT_OK


def compare_metrics(runs: list, machine: str, seed: int | None) -> dict:
    """``metrics.json`` of a comparison: what ran, and each controller's metrics object as
    ``immhil sim`` writes it (``fill``, ``pack`` if packing was reached, ``extra``,
    ``truth``, ``solver``, ...), keyed by controller."""
    return {
        "kind": "compare",
        "machine": machine,
        "scenario": runs[0].scenario,
        "mold": runs[0].mold,
        "seed": seed,
        "mode": "simulation",
        "controllers": [r.controller for r in runs],
        "runs": {r.controller: r.result.metrics for r in runs},
    }


def add_subparser(subparsers: Any) -> None:
    """Register ``immhil compare``."""
    p = add_command(
        subparsers,
        "compare",
        help="one scenario with the MPC and the industrial baseline",
        description="Simulate a scenario with the MPC and with the state-of-the-art (SOA) "
        "baseline, the paper's industrial controller (PID velocity control with trajectory "
        "planning, override PI pressure limiter, PI packing control), and print one table; "
        "with --out also the figure (the paper's Fig. 8: compare.png), the cycle CSV of each "
        "run and metrics.json (each controller's metrics, as immhil sim writes them).",
        epilog="Example:\n  immhil compare --scenario form-injection-p40 --out runs/cmp",
    )
    add_machine_argument(p)
    add_scenario_argument(p)
    add_mold_argument(p, help="mold (default: the scenario's)")
    add_run_dir_arguments(
        p, "directory for compare.png, cycles-<controller>.csv and metrics.json",
        default="none written",
    )  # fmt: skip
    add_noise_arguments(p)
    add_json_argument(p)
    p.set_defaults(func=cmd_compare)
