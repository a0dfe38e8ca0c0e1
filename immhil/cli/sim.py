"""``immhil sim``: the offline simulation of one scenario (docs/design.md section 5)."""

from __future__ import annotations

import argparse
from typing import Any

from immhil.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    Out,
    add_command,
    add_controller_argument,
    add_json_argument,
    add_machine_argument,
    add_mold_argument,
    add_noise_arguments,
    add_run_dir_arguments,
    add_scenario_argument,
    claim_out,
    noise_seed,
    print_metrics,
    progress_enabled,
)


def cmd_sim(args: argparse.Namespace, out: Out) -> int:
    """Offline simulation of one scenario with one controller."""
    from immhil.config import load_machine, load_mold, load_scenario
    from immhil.control.factory import build_controller
    from immhil.experiments.sim import simulate, write_run
    from immhil.progress import cycles_bar

    machine = load_machine(args.machine)
    scenario = load_scenario(args.scenario)
    mold_name = args.mold or scenario.mold
    if not mold_name:
        from immhil.errors import ConfigError

        raise ConfigError("the scenario names no mold: give --mold", key="mold")
    mold = load_mold(mold_name)
    ctrl = build_controller(args.controller, machine, scenario)
    seed = noise_seed(args)
    out_dir = claim_out(args, out, "sim", reserve=0, optional=True)
    out.text(
        f"simulating '{scenario.name}' into mold '{mold.name}' with {args.controller} "
        f"(machine '{machine.name}', noise {'off' if seed is None else f'seed {seed}'})"
    )
    with cycles_bar(args.controller, enabled=progress_enabled(args), file=out.stderr) as progress:
        res = simulate(machine, mold, scenario, ctrl, seed=seed, progress=progress)
    print_metrics(out, res.metrics)
    if out_dir is not None:
        title = f"{args.controller}: {scenario.name} / {mold.name}"
        try:
            for f in write_run(res, out_dir, machine, title):
                out.text(f"  wrote {f}")
        except OSError as err:
            from immhil.record.rundir import output_error

            raise output_error(err.filename or out_dir, err) from None
    out.result(res.metrics)
    return EXIT_OK if res.metrics.get("completed") else EXIT_FAILED


def add_subparser(subparsers: Any) -> None:
    """Register ``immhil sim``."""
    p = add_command(
        subparsers,
        "sim",
        help="offline simulation of a scenario with a controller",
        description="Run one injection cycle (filling and packing) of a scenario with the MPC "
        "or the industrial baseline against the complete plant model and the drive, on the "
        "cycle schedule of the HIL loop and through the frame codec. Prints the metrics of "
        "the paper's Tab. I/II; with --out writes cycles.csv, metrics.json and run.png. Exits "
        "with 1 when the cycle did not complete (the mold never filled, the switch-over was "
        "never reached).",
        epilog="Examples:\n  immhil sim --scenario form-injection --controller mpc --out runs/s1"
        "\n  immhil sim --scenario melt-cushion-soft --controller soa --json",
    )
    add_machine_argument(p)
    add_mold_argument(p)
    add_scenario_argument(p)
    add_controller_argument(p)
    add_run_dir_arguments(p, "directory for CSV, metrics and plots", default="none written")
    add_noise_arguments(p)
    add_json_argument(p)
    p.set_defaults(func=cmd_sim)
