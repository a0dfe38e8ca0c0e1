"""The ``immhil`` command line (DESIGN.md section 5).

Every subcommand prints human text on stdout, or with ``--json`` one JSON object on stdout and
the human text on stderr. A user mistake (missing file, bad value, unknown name) gives a
one-line error and exit status 2, with no traceback unless ``--debug``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Callable, Sequence
from typing import TextIO

from immhil import __version__
from immhil.errors import ImmHilError

log = logging.getLogger("immhil")

EXIT_OK = 0
EXIT_FAILED = 1  # the command ran, but its verdict is negative (e.g. a check failed)
EXIT_USAGE = 2  # user mistake: bad arguments, bad config, missing file


class Out:
    """Where a subcommand writes: human text, and the JSON object if ``--json``."""

    def __init__(
        self, as_json: bool, stdout: TextIO | None = None, stderr: TextIO | None = None
    ) -> None:
        self.as_json = as_json
        self.stdout = stdout or sys.stdout
        self.stderr = stderr or sys.stderr

    def text(self, line: str = "") -> None:
        """A line for the human reader (stderr when ``--json``)."""
        print(line, file=self.stderr if self.as_json else self.stdout)

    def result(self, obj: dict) -> None:
        """The JSON result (printed only with ``--json``)."""
        if self.as_json:
            json.dump(obj, self.stdout, indent=2, default=_json_default)
            self.stdout.write("\n")


def _json_default(o: object) -> object:
    if isinstance(o, complex):
        return [o.real, o.imag]
    if hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# --- params ----------------------------------------------------------------------------------


def cmd_params_check(args: argparse.Namespace, out: Out) -> int:
    """Validate a machine (and mold) file, print derived quantities and eigenvalues."""
    from immhil.analysis import derived_quantities, format_eigenvalues, operating_points
    from immhil.config import load_machine, load_mold

    machine = load_machine(args.machine)
    mold = load_mold(args.mold) if args.mold else None
    derived = derived_quantities(machine)
    out.text(f"machine '{machine.name}' ({machine.source}): valid")
    if mold is not None:
        out.text(f"mold '{mold.name}' ({mold.source}): valid")
    out.text("")
    out.text("derived quantities")
    labels = {
        "A_ac_cm2": ("antechamber area A_ac", "cm^2"),
        "A_ci_cm2": ("cylinder area A_ci (each of 2)", "cm^2"),
        "intensification_2Aci_over_Aac": ("intensification 2 A_ci / A_ac", "-"),
        "v_s_max_mm_s": ("max screw speed (n_max, no leakage)", "mm/s"),
        "q_pump_max_l_min": ("max pump flow", "l/min"),
        "p_ac_at_p_h_max_bar": ("melt pressure at p_h,max", "bar"),
        "tau_pump_at_p_h_max_Nm": ("pump torque at p_h,max", "Nm"),
        "tau_max_Nm": ("motor torque limit", "Nm"),
        "p_h_reachable_at_tau_max_bar": ("p_h the torque limit can hold", "bar"),
        "eta_vol_at_p_h_max": ("eta_vol at p_h,max", "-"),
        "time_to_n_max_ms": ("0 -> n_max at dn_min", "ms"),
    }
    for key, (label, unit) in labels.items():
        out.text(f"  {label:<38} {derived[key]:>10.4g} {unit}")
    if derived["tau_pump_at_p_h_max_Nm"] > derived["tau_max_Nm"]:
        out.text("  note: the motor cannot hold p_h,max; the torque limit bounds the pressure")
    out.text("")
    pts = operating_points(machine, mold)
    out.text("eigenvalues of the linearised models [1/s] (paper Sec. II)")
    for pt in pts:
        out.text(f"  {pt.name}")
        out.text(f"    complete (1)-(6): {format_eigenvalues(pt.complete)}")
        out.text(f"    reduced (11):     {format_eigenvalues(pt.reduced)}")
    out.text("  the fast complex pair of the complete model (v_s and F_s, eq. (8)) is what the")
    out.text("  reduction removes; paper, filling: reduced {-25.7, -7.47, -0.04}, complete")
    out.text("  {-35.5 +- 696i, -25.0, -7.49, -0.04}")
    out.result(
        {
            "machine": machine.name,
            "mold": mold.name if mold else None,
            "valid": True,
            "derived": derived,
            "operating_points": [
                {
                    "name": pt.name,
                    "state": list(pt.X),
                    "tau_el_Nm": pt.tau_el,
                    "eigenvalues_complete": list(pt.complete),
                    "eigenvalues_reduced": list(pt.reduced),
                }
                for pt in pts
            ],
        }
    )
    return EXIT_OK


# --- sim -----------------------------------------------------------------------------------


def _print_metrics(out: Out, m: dict) -> None:
    f, p, s = m["fill"], m["pack"], m["solver"]
    out.text(
        f"  filling  {f['duration_s']:.3f} s: mean |v_s - v_s^d| "
        f"{f['mean_abs_v_error_mm_s']:.2f} mm/s, max v_s < v_s^d "
        f"{f['max_v_violation_mm_s']:.2f} mm/s, max p_h over p_h^max "
        f"{f['max_p_overshoot_bar']:.2f} bar"
    )
    out.text(
        f"  packing  {p['duration_s']:.3f} s: mean |p_h - p_h^d| "
        f"{p['mean_abs_p_error_bar']:.3f} bar, max v_s < v_s^d "
        f"{p['max_v_violation_mm_s']:.2f} mm/s"
    )
    if s.get("median_us") is not None:
        out.text(
            f"  controller step: median {s['median_us']:.1f} us, p99 {s['p99_us']:.1f} us, "
            f"max {s['max_us']:.1f} us, max iterations {s['max_iterations']}"
        )
    ex = m.get("extra", {})
    if "switchover_time_s" in ex:
        settle = ex.get("pack_settling_time_s")
        out.text(
            f"  switch-over at {ex['switchover_time_s']:.3f} s, x_s "
            f"{ex['switchover_position_mm']:.1f} mm; pressure rise after it "
            f"{ex['pack_p_rise_after_switchover_bar']:.2f} bar, overshoot beyond p_h^d "
            f"{ex['pack_p_overshoot_bar']:.2f} bar, settling "
            + ("not settled" if settle is None else f"{settle:.3f} s")
        )
    if not m.get("completed", True):
        out.text("  note: the cycle did not complete (filling timed out)")


def cmd_sim(args: argparse.Namespace, out: Out) -> int:
    """Offline simulation of one scenario with one controller."""
    from pathlib import Path

    from immhil.config import load_machine, load_mold, load_scenario
    from immhil.sim import build_controller, simulate, write_run

    machine = load_machine(args.machine)
    scenario = load_scenario(args.scenario)
    mold_name = args.mold or scenario.mold
    if not mold_name:
        from immhil.errors import ConfigError

        raise ConfigError("the scenario names no mold: give --mold", key="mold")
    mold = load_mold(mold_name)
    ctrl = build_controller(args.controller, machine, scenario)
    seed = None if args.no_noise else args.seed
    out.text(
        f"simulating '{scenario.name}' into mold '{mold.name}' with {args.controller} "
        f"(machine '{machine.name}', noise {'off' if seed is None else f'seed {seed}'})"
    )
    res = simulate(machine, mold, scenario, ctrl, seed=seed)
    _print_metrics(out, res.metrics)
    if args.out:
        title = f"{args.controller}: {scenario.name} / {mold.name}"
        for f in write_run(res, Path(args.out), machine, title):
            out.text(f"  wrote {f}")
    out.result(res.metrics)
    return EXIT_OK


# --- demo ----------------------------------------------------------------------------------


def cmd_demo(args: argparse.Namespace, out: Out) -> int:
    """Interim demo: machine check and an open-loop feedforward injection with plots."""
    import datetime as _dt
    from pathlib import Path

    from immhil.config import load_machine, load_mold, load_scenario
    from immhil.openloop import run_open_loop, write_open_loop
    from immhil.units import BAR, MM

    out_dir = (
        Path(args.out)
        if args.out
        else Path("runs") / ("demo-" + _dt.datetime.now().strftime("%Y%m%d-%H%M%S"))
    )
    check = argparse.Namespace(machine="default", mold="plate", json=False)
    cmd_params_check(check, Out(False, stdout=out.stderr if out.as_json else out.stdout))
    machine = load_machine("default")
    scenario = load_scenario("form-injection")
    mold = load_mold(scenario.mold or "plate")
    out.text("")
    out.text(
        f"open-loop feedforward fill: scenario '{scenario.name}', mold '{mold.name}' "
        "(no feedback controller yet)"
    )
    res = run_open_loop(machine, mold, scenario)
    files = write_open_loop(res, out_dir, f"open-loop feedforward: {scenario.name} / {mold.name}")
    fill_err = float(abs(res.v_s - res.v_d).mean() / MM)
    p_over = float(max(0.0, (res.p_h - scenario.p_limit).max()) / BAR)
    out.text(
        f"  fill time {res.t[-1]:.3f} s, mean |v_s - v_s^d| {fill_err:.1f} mm/s, "
        f"max p_h {res.p_h.max() / BAR:.1f} bar (limit {scenario.p_limit / BAR:.0f} bar, "
        f"over by {p_over:.1f} bar)"
    )
    for f in files:
        out.text(f"  wrote {f}")
    out.result(
        {
            "out": str(out_dir),
            "fill": {
                "duration_s": float(res.t[-1]),
                "mean_abs_v_error_mm_s": fill_err,
                "max_p_overshoot_bar": p_over,
            },
        }
    )
    return EXIT_OK


# --- parser ----------------------------------------------------------------------------------


class _Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    pass


def _add_common(p: argparse.ArgumentParser, json_flag: bool = True) -> None:
    if json_flag:
        p.add_argument(
            "--json",
            action="store_true",
            help="print one JSON object on stdout (human text goes to stderr)",
        )


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    parser = argparse.ArgumentParser(
        prog="immhil",
        description="Fieldbus HIL gateway and model-predictive control for servo-pump driven "
        "injection molding machines.",
        epilog="Config names are looked up in ./configs/<kind>/ and in the installed "
        "configs/ directory; a path to a YAML file works everywhere a name does.\n"
        "Example: immhil params check --machine default --mold plate",
        formatter_class=_Formatter,
    )
    parser.add_argument("--version", action="version", version=f"immhil {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    parser.add_argument("-q", "--quiet", action="count", default=0, help="less log output")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p_params = sub.add_parser(
        "params",
        help="check machine parameters",
        description="Validate machine and mold files and show what follows from them.",
        formatter_class=_Formatter,
    )
    psub = p_params.add_subparsers(dest="params_command", metavar="ACTION")
    psub.required = True
    p_check = psub.add_parser(
        "check",
        help="validate, print derived quantities and model eigenvalues",
        description="Validate a machine file (and optionally a mold), print derived quantities "
        "(areas, max screw speed, max pump flow, pump torque at max pressure) and the "
        "eigenvalues of the complete and the reduced model at a filling and a packing point.",
        epilog="Example:\n  immhil params check --machine default --mold plate --json",
        formatter_class=_Formatter,
    )
    p_check.add_argument("--machine", default="default", help="machine name or YAML path")
    p_check.add_argument("--mold", default=None, help="mold name or YAML path (optional)")
    _add_common(p_check)
    p_check.set_defaults(func=cmd_params_check)

    p_sim = sub.add_parser(
        "sim",
        help="offline simulation of a scenario with a controller",
        description="Run one injection cycle (filling and packing) of a scenario with the MPC "
        "or the industrial baseline against the complete plant model and the drive, on the "
        "cycle schedule of the HIL loop and through the frame codec. Prints the metrics of "
        "the paper's Tab. I/II; with --out writes cycles.csv, metrics.json and run.png.",
        epilog="Examples:\n  immhil sim --scenario form-injection --controller mpc --out runs/s1"
        "\n  immhil sim --scenario melt-cushion-soft --controller soa --json",
        formatter_class=_Formatter,
    )
    p_sim.add_argument("--machine", default="default", help="machine name or YAML path")
    p_sim.add_argument(
        "--mold", default=None, help="mold name or YAML path (default: the scenario's mold)"
    )
    p_sim.add_argument("--scenario", default="form-injection", help="scenario name or path")
    p_sim.add_argument("--controller", choices=("mpc", "soa"), default="mpc")
    p_sim.add_argument("--out", default=None, help="directory for CSV, metrics and plots")
    p_sim.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    p_sim.add_argument("--no-noise", action="store_true", help="noise-free sensors")
    _add_common(p_sim)
    p_sim.set_defaults(func=cmd_sim)

    p_demo = sub.add_parser(
        "demo",
        help="run the demo (interim: machine check and an open-loop injection)",
        description="Check the default machine and run an open-loop feedforward injection "
        "into the plate mold; writes a CSV and a plot. (The full HIL demo with the MPC over "
        "the bus replaces this once the controller and the bus exist.)",
        epilog="Example:\n  immhil demo --out runs/first",
        formatter_class=_Formatter,
    )
    p_demo.add_argument(
        "--out", default=None, help="output directory (default: runs/demo-<timestamp>)"
    )
    _add_common(p_demo)
    p_demo.set_defaults(func=cmd_demo)
    return parser


def _setup_logging(verbose: int, quiet: int) -> None:
    level = logging.WARNING - 10 * verbose + 10 * quiet
    logging.basicConfig(
        level=max(logging.DEBUG, level),
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``immhil`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args.verbose, args.quiet)
    out = Out(getattr(args, "json", False))
    func: Callable[[argparse.Namespace, Out], int] = args.func
    try:
        return func(args, out)
    except ImmHilError as err:
        if args.debug:
            raise
        print(f"immhil: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("immhil: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
