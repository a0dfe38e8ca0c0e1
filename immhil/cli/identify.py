"""``immhil identify``: commissioning experiments and a parameter fit.

The experiments and the fit are :mod:`immhil.commissioning.identify`; this module is their
command line (docs/design.md section 5).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

from immhil.cli.common import (
    EXIT_OK,
    Out,
    add_command,
    add_json_argument,
    add_machine_argument,
    add_mold_argument,
    add_run_dir_arguments,
    add_target_arguments,
    claim_out,
    stop_on_signals,
    target_of,
)
from immhil.commissioning.identify import PARAMETER_NAMES

if TYPE_CHECKING:
    from collections.abc import Sequence

    from immhil.bus.target import Target
    from immhil.commissioning.identify import Experiment, FitResult, Record
    from immhil.config import MachineParams, MoldParams


def _parameter_names(spec: str) -> tuple[str, ...]:
    """The names of ``--params`` (comma-separated), checked against :data:`PARAMETER_NAMES`."""
    from immhil.errors import ConfigError

    names = tuple(n.strip() for n in spec.split(",") if n.strip())
    unknown = [n for n in names if n not in PARAMETER_NAMES]
    if unknown or not names:
        raise ConfigError(f"--params: unknown {unknown}; choose from {','.join(PARAMETER_NAMES)}")
    return names


def _fit_and_write(
    args: argparse.Namespace,
    machine: MachineParams,
    mold: MoldParams,
    records: list[Record],
    names: tuple[str, ...],
    out_dir: Path,
) -> tuple[dict[str, Any], FitResult]:
    """Fit ``names`` to ``records``; write the machine YAML, plot and report; the result."""
    from immhil.commissioning import identify as idf
    from immhil.config import load_machine
    from immhil.progress import progress_bar

    with progress_bar(None, "fit", "eval", enabled=not args.no_progress) as bar:
        fit = idf.fit_parameters(
            machine, mold, records, names=names, progress=lambda i: bar.update(1)
        )
    if not fit.success:
        raise idf.IdentifyError(f"the fit did not converge: {fit.message}")
    reference = load_machine(args.reference) if args.reference else None
    res = idf.result_dict(machine, fit, records, reference)
    new = idf.identified_machine(machine, fit)
    files = [idf.write_machine_yaml(machine, fit, out_dir / "machine-identified.yaml")]
    by = {p.name: p for p in idf.PARAMETERS}
    start_vals = {by[e.name].index: e.start for e in fit.estimates}
    fit_vals = {by[e.name].index: e.value for e in fit.estimates}
    sims0 = [idf.replay(machine, mold, r, start_vals) for r in records]
    sims1 = [idf.replay(new, mold, r, fit_vals) for r in records]
    files.append(idf.plot_fit(records, sims0, sims1, machine, out_dir / "identify.png"))
    files.append(idf.write_report(res, out_dir / "identify.md", "identify.png"))
    res["files"] = [str(f) for f in files] + [
        str(out_dir / r.experiment.name / "cycles.csv") for r in records
    ]
    return res, fit


def _log_bytes(exps: Sequence[Experiment], machine: MachineParams, target: Target) -> int:
    """What the experiments' logs take at most [bytes], for the free-space check."""
    from immhil.commissioning.identify import experiment_scenario
    from immhil.control.references import max_cycles
    from immhil.gateway.runlog import log_bytes

    T_s = machine.drive.T_s
    return sum(
        log_bytes(max_cycles(experiment_scenario(e, machine), T_s, min(e.t_max, 60.0)),
                  "frames.log", target.channel_name)
        for e in exps
    )  # fmt: skip


def cmd_identify(args: argparse.Namespace, out: Out) -> int:
    """The ``identify`` subcommand: experiments over the bus, fit, machine YAML and report."""
    import json
    import time

    import numpy as np

    from immhil.commissioning import identify as idf
    from immhil.config import load_machine, load_mold
    from immhil.gateway.session import Session

    target = target_of(args)
    machine = load_machine(args.machine)
    mold = load_mold(args.mold)
    idf.check_closed_nozzle(mold)
    names = _parameter_names(args.params)
    exps = idf.default_experiments(machine)
    out_dir = claim_out(args, out, "identify", needed=_log_bytes(exps, machine, target))
    assert out_dir is not None
    mode = "real-time" if args.realtime else "lockstep"
    out.text(
        f"identify: {target.where()}, {mode}, "
        f"start values from machine '{machine.name}', mold '{mold.name}' (nozzle must be closed)"
    )
    out.text("experiments (the pump moves the screw a few mm against the closed nozzle):")
    for e in exps:
        out.text(f"  {e.name}: {e.description}")
    t0 = time.monotonic()
    with stop_on_signals() as stop:
        session = Session(target, machine, node_timeout=args.node_timeout, stop=stop)
        records = idf.run_experiments(
            session, exps, lockstep=not args.realtime, out_dir=out_dir,
            progress=not args.no_progress,
        )  # fmt: skip
    t_exp = time.monotonic() - t0
    out.text(f"experiments done in {t_exp:.1f} s; fitting {', '.join(names)}")
    res, fit = _fit_and_write(args, machine, mold, records, names, out_dir)
    res["duration_s"] = {"experiments": t_exp, "total": time.monotonic() - t0}
    jpath = out_dir / "identify.json"
    res["files"].append(str(jpath))
    jpath.write_text(json.dumps(res, indent=2) + "\n")
    out.text(idf.format_table(res))
    off = fit.correlation[~np.eye(len(names), dtype=bool)]
    worst = float(np.max(np.abs(off))) if off.size else 0.0
    if worst > 0.95:
        out.text(f"  note: estimates correlate up to {worst:.2f}; see the report")
    for f in res["files"]:
        out.text(f"  wrote {f}")
    out.result(res)
    return EXIT_OK


def add_subparser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``immhil identify``; returns its parser."""
    p = add_command(
        subparsers,
        "identify",
        help="commissioning experiments and a fit of beta_p, beta_ci, beta_0, eta_vol, J_p",
        description="Runs safe commissioning experiments with the nozzle closed (two "
        "melt-cushion compressions at the rear and the front of the stroke up to 70 bar, and "
        "pump speed steps below 30 bar) through the gateway loop, then fits the parameters "
        "the paper names as uncertain -- beta_p, beta_ci (4), beta_0 (2), the leakage c_vol "
        "of eta_vol = 1 - c_vol p_h (5) and J_p (6) -- by replaying the logged setpoints "
        "through the complete model. Writes machine-identified.yaml, identify.json, "
        "identify.md and identify.png (nominal vs identified with 95 % intervals) and the "
        "logs of each experiment into --out.",
        epilog="Example (fake inverter with a closed nozzle in another terminal):\n"
        "  immhil fake-inverter --bus local --machine default --mold melt-cushion "
        "--sync-timeout-ms 60000\n"
        "  immhil identify --bus local --machine default-off30 --out runs/identify",
    )
    add_target_arguments(p)
    add_machine_argument(p, help="machine name or YAML path (the start values)")
    add_mold_argument(
        p,
        default="melt-cushion",
        help="the closed nozzle as a mold (conductance 0), name or YAML path",
    )
    p.add_argument(
        "--params",
        default=",".join(PARAMETER_NAMES),
        help="comma-separated parameters to fit (the others keep the machine file's values)",
    )
    p.add_argument(
        "--reference",
        default=None,
        metavar="MACHINE",
        help="a machine file to compare the identified values with (e.g. the fake inverter's)",
    )
    add_run_dir_arguments(p, "output directory")
    p.add_argument(
        "--realtime",
        action="store_true",
        help="SYNC on the wall clock (a real drive); default lockstep (virtual time)",
    )
    p.add_argument(
        "--node-timeout", type=float, default=10.0, help="wait this long for the nodes [s]"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_json_argument(p)
    p.set_defaults(func=cmd_identify)
    return p
