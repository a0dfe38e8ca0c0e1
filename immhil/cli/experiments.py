"""``immhil experiments``: the paper's validation families (docs/design.md section 5)."""

from __future__ import annotations

import argparse
from typing import Any

from immhil.cli.common import (
    EXIT_OK,
    Out,
    add_command,
    add_json_argument,
    add_machine_argument,
    add_noise_arguments,
    add_run_dir_arguments,
    claim_out,
    noise_seed,
    progress_enabled,
)


def cmd_experiments(args: argparse.Namespace, out: Out) -> int:
    """The paper's validation families with both controllers: plots and results.md."""
    from immhil.experiments.families import FAMILIES, validation_suite
    from immhil.progress import progress_bar

    out_dir = claim_out(args, out, "experiments", reserve=0)
    assert out_dir is not None
    n = sum(len(c) for _, c, _ in FAMILIES.values()) * 2
    bar = progress_bar(n, "experiments", "run", enabled=progress_enabled(args), file=out.stderr)

    def step(label: str) -> None:
        bar.set_postfix_str(label[-40:])
        bar.update(1)

    try:
        res = validation_suite(
            out_dir, machine_name=args.machine, seed=noise_seed(args), progress=step
        )
    finally:
        bar.close()
    out.text((out_dir / "results.md").read_text())
    for f in res["files"]:
        out.text(f"wrote {f}")
    out.result(res)
    return EXIT_OK


def add_subparser(subparsers: Any) -> None:
    """Register ``immhil experiments``."""
    p = add_command(
        subparsers,
        "experiments",
        help="the paper's validation families (Figs. 7-13) with both controllers",
        description="Run form injection at four pressure limits, into three molds, and the "
        "two melt cushion tests, with the MPC and the SOA baseline; write the figures and a "
        "Markdown table (results.md) against the paper's Tab. I / II.",
        epilog="Example:\n  immhil experiments --out runs/exp",
    )
    add_machine_argument(p)
    add_run_dir_arguments(p, "output directory")
    add_noise_arguments(p)
    add_json_argument(p)
    p.set_defaults(func=cmd_experiments)
