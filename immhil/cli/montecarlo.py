"""``immhil montecarlo``: the sensitivity study of the paper's Sec. IV-C.

The study itself is :func:`immhil.experiments.montecarlo.run_montecarlo`; this module is its
command line (docs/design.md section 5).
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from immhil.cli.common import (
    EXIT_OK,
    Out,
    add_command,
    add_controller_argument,
    add_json_argument,
    add_machine_argument,
    add_mold_argument,
    add_run_dir_arguments,
    add_scenario_argument,
    add_seed_argument,
    claim_out,
)
from immhil.experiments.montecarlo import (
    METRICS_SOURCES,
    TABLES,
    format_table,
    run_montecarlo,
    write_result,
)


def cmd_montecarlo(args: argparse.Namespace, out: Out) -> int:
    """The ``montecarlo`` subcommand: run the study, print the table, optionally write files."""
    out_dir = claim_out(args, out, "montecarlo", reserve=0, optional=True)
    out.text(
        f"Monte-Carlo: {args.runs} runs of '{args.scenario}' with {args.controller}, "
        f"seed {args.seed}, spread +-{args.spread * 100:g} %"
        + (f", scheduler {args.scheduler}" if args.scheduler else "")
    )
    result = run_montecarlo(
        args.machine,
        args.scenario,
        args.mold,
        controller=args.controller,
        runs=args.runs,
        seed=args.seed,
        spread=args.spread,
        workers=args.workers,
        scheduler=args.scheduler,
        allow_remote=getattr(args, "allow_remote", False),
        progress=not args.no_progress and not getattr(args, "quiet", 0),
        table=args.table,
        metrics_source=args.metrics,
    )
    out.text(format_table(result))
    if out_dir is not None:
        for f in write_result(result, out_dir):
            out.text(f"  wrote {f}")
    out.result(json.loads(result.to_json()))  # NaN (a failed run) as null
    return EXIT_OK


def add_subparser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``immhil montecarlo``; returns its parser."""
    p = add_command(
        subparsers,
        "montecarlo",
        help="Monte-Carlo sensitivity to unknown model parameters (paper Tab. I/II)",
        description="Paper Sec. IV-C: the plant is the nominal machine; in each run the "
        "controller's model has beta_0, n, beta_p and beta_ci each multiplied by a factor "
        "drawn from U[1 - spread, 1 + spread] (run i draws from the seed pair (seed, i), so "
        "the result does not depend on the workers). Prints the nominal case and the worst "
        "case per column next to the paper's Tab. I (open mold) or Tab. II (closed nozzle). "
        "Runs on local processes, or on a dask.distributed cluster with --scheduler "
        "(pip install 'immhil[dask]').",
        epilog="Examples:\n  immhil montecarlo --scenario form-injection --runs 40 --out runs/mc"
        "\n  immhil montecarlo --scenario melt-cushion-soft --runs 50 --json"
        "\n  immhil montecarlo --runs 200 --scheduler tcp://127.0.0.1:8786"
        "\n  immhil montecarlo --runs 200 --scheduler tcp://10.0.0.5:8786 --allow-remote",
    )
    add_machine_argument(p)
    add_scenario_argument(p)
    add_mold_argument(p)
    add_controller_argument(p)
    p.add_argument("--runs", type=int, default=50, help="number of perturbed runs")
    add_seed_argument(p, help="seed of the study")
    p.add_argument(
        "--spread", type=float, default=0.5, help="relative half-width of the factor range"
    )
    p.add_argument(
        "--workers", type=int, default=None, help="local worker processes (None: the CPU count)"
    )
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="dask.distributed scheduler address (loopback only unless --allow-remote)",
    )
    p.add_argument(
        "--allow-remote",
        action="store_true",
        help="accept a --scheduler on another host (the runs and configs go over the network)",
    )
    p.add_argument(
        "--table",
        choices=tuple(TABLES),
        default=None,
        help="table of the paper (default: II for a closed mold, else I)",
    )
    p.add_argument(
        "--metrics",
        choices=METRICS_SOURCES,
        default="received",
        help="metrics from the gateway's signals or from the true plant states",
    )
    add_run_dir_arguments(p, "directory for montecarlo.json and .png", default="none written")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_json_argument(p)
    p.set_defaults(func=cmd_montecarlo)
    return p
