"""The ``immhil`` command line (docs/design.md section 5).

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
EXIT_SAFE_STOP = 3  # the gateway stopped the machine (a fault: metrics "safety.stop_reason")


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
    from immhil.config import load_machine, load_mold
    from immhil.plant.analysis import derived_quantities, format_eigenvalues, operating_points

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


def _drive_params_table(out: Out, res: dict, compare: bool) -> None:
    out.text(f"  {'parameter':<20} {'objects':<20} {'drive':>12} {'machine YAML':>14}  verdict")
    for r in res["params"]:
        drive = "absent" if r.drive_value is None else f"{r.drive_value:.6g}"
        yaml_v = "" if r.yaml_value is None else f"{r.yaml_value:.6g}"
        verdict = r.verdict.value if (compare and r.verdict is not None) else ""
        note = " (HIL emulation)" if r.emulation else ""
        out.text(
            f"  {r.key:<20} {r.objects:<20} {drive:>12} {yaml_v:>14}  {verdict}{note}  [{r.unit}]"
        )


def cmd_params_drive(args: argparse.Namespace, out: Out) -> int:
    """upload / download / verify the drive parameters of the machine YAML by SDO."""
    import datetime as _dt
    from pathlib import Path

    from immhil.bus import driveparams
    from immhil.bus.busconfig import load_bus
    from immhil.commissioning.checks import params_command
    from immhil.config import load_machine

    action = args.params_command
    cfg = load_bus(args.bus)
    machine = load_machine(args.machine) if (args.machine or action != "upload") else None
    res = params_command(
        cfg,
        action,
        machine,
        channel=args.channel,
        drive_node=args.drive_node,
        timeout=args.timeout,
    )
    where = f"drive node {args.drive_node} on bus '{cfg.name}' ({args.channel or cfg.channel})"
    what = {
        "upload": "read from",
        "download": "written to and read back from",
        "verify": "compared on",
    }[action]
    against = f" against machine '{machine.name}' ({machine.source})" if machine else ""
    out.text(f"drive parameters {what} {where}{against}")
    out.text(f"  rated torque 0x6076: {res['rated_torque_Nm']:g} Nm")
    _drive_params_table(out, res, machine is not None)
    mismatches = [r for r in res["params"] if r.verdict is driveparams.Verdict.MISMATCH]
    if machine is not None:
        out.text("verdict: " + ("OK" if not mismatches else f"{len(mismatches)} MISMATCH"))
    files = []
    if action == "upload" and args.out:
        header = (
            f"drive parameters uploaded from {where}\n"
            f"at {_dt.datetime.now().isoformat(timespec='seconds')} by immhil params upload;\n"
            "merge over a machine file (the drive section) or compare with it"
        )
        path = Path(args.out)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(driveparams.yaml_fragment(res["params"], header))
        files.append(str(path))
        out.text(f"wrote {path}")
    out.result(
        {
            "action": action,
            "machine": machine.name if machine else None,
            "rated_torque_Nm": res["rated_torque_Nm"],
            "params": [r.as_dict() for r in res["params"]],
            "ok": res["ok"],
            "files": files,
        }
    )
    if action == "upload":
        return EXIT_OK
    return EXIT_OK if res["ok"] else EXIT_FAILED


def cmd_sensors_check(args: argparse.Namespace, out: Out) -> int:
    """Sample the sensors at rest and grade them against the machine YAML."""
    from immhil.bus.busconfig import load_bus
    from immhil.commissioning.checks import FAIL, sensor_check
    from immhil.config import load_machine
    from immhil.units import MM

    cfg = load_bus(args.bus)
    machine = load_machine(args.machine)
    res = sensor_check(
        cfg,
        machine,
        channel=args.channel,
        nodes={"drive": args.drive_node, "sensor": args.sensor_node},
        duration=args.duration,
        x_expected=None if args.x_expected_mm is None else args.x_expected_mm * MM,
        timeout=args.timeout,
    )
    out.text(
        f"sensors at rest on bus '{cfg.name}' ({args.channel or cfg.channel}), machine "
        f"'{machine.name}', {res['stats'].get('syncs', 0)} SYNCs"
    )
    for it in res["items"]:
        out.text(f"  [{it.verdict.upper():>4}] {it.node:<7} {it.item:<17} {it.detail}")
    failed = [it for it in res["items"] if it.verdict == FAIL]
    out.text("verdict: " + ("FAIL" if failed else "OK"))
    out.result(
        {"items": [it.__dict__ for it in res["items"]], "stats": res["stats"], "ok": not failed}
    )
    return EXIT_FAILED if failed else EXIT_OK


# --- sim -----------------------------------------------------------------------------------


def _print_metrics(out: Out, m: dict) -> None:
    if "fill" not in m:
        out.text("  no cycles ran")
        return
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
    from immhil.experiments.sim import build_controller, simulate, write_run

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
    from immhil.progress import cycles_bar

    with cycles_bar(args.controller, enabled=args.quiet == 0, file=out.stderr) as progress:
        res = simulate(machine, mold, scenario, ctrl, seed=seed, progress=progress)
    _print_metrics(out, res.metrics)
    if args.out:
        title = f"{args.controller}: {scenario.name} / {mold.name}"
        for f in write_run(res, Path(args.out), machine, title):
            out.text(f"  wrote {f}")
    out.result(res.metrics)
    return EXIT_OK


# --- compare, experiments -------------------------------------------------------------------


def cmd_compare(args: argparse.Namespace, out: Out) -> int:
    """The same scenario with the MPC and the industrial baseline: a table and a figure."""
    from pathlib import Path

    from immhil.config import load_machine
    from immhil.experiments.families import compare, format_table, metrics_rows
    from immhil.progress import bar_factory
    from immhil.record.plots import plot_compare

    seed = None if args.no_noise else args.seed
    bars = bar_factory(args.quiet == 0, out.stderr)
    runs = compare(args.machine, args.scenario, mold=args.mold, seed=seed, bars=bars)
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


def cmd_experiments(args: argparse.Namespace, out: Out) -> int:
    """The paper's validation families with both controllers: plots and results.md."""
    from pathlib import Path

    from immhil.experiments.families import FAMILIES, validation_suite
    from immhil.progress import progress_bar

    n = sum(len(c) for _, c, _ in FAMILIES.values()) * 2
    bar = progress_bar(n, "experiments", "run", enabled=args.quiet == 0, file=out.stderr)

    def step(label: str) -> None:
        bar.set_postfix_str(label[-40:])
        bar.update(1)

    seed = None if args.no_noise else args.seed
    try:
        res = validation_suite(Path(args.out), machine_name=args.machine, seed=seed, progress=step)
    finally:
        bar.close()
    out.text((Path(args.out) / "results.md").read_text())
    for f in res["files"]:
        out.text(f"wrote {f}")
    out.result(res)
    return EXIT_OK


# --- HIL: run, fake-inverter, log -----------------------------------------------------------


def cmd_run(args: argparse.Namespace, out: Out) -> int:
    """The gateway: bring-up, one injection cycle over the bus, shut-down."""
    import signal
    import threading
    from pathlib import Path

    from immhil.bus.busconfig import load_bus
    from immhil.config import load_machine, load_safety, load_scenario
    from immhil.experiments.sim import build_controller
    from immhil.gateway.hil import run_hil, write_metrics

    cfg = load_bus(args.bus)
    machine = load_machine(args.machine)
    scenario = load_scenario(args.scenario)
    safety = load_safety(args.safety)
    ctrl = build_controller(args.controller, machine, scenario)
    stop = threading.Event()

    def _stop(signum, frame):  # noqa: ARG001 - signal handler signature
        stop.set()

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    out_dir = Path(args.out) if args.out else None
    mode = "lockstep" if args.lockstep else "real-time"
    out.text(
        f"gateway: bus '{cfg.name}' ({cfg.interface}:{args.channel or cfg.channel}), "
        f"{mode}, scenario '{scenario.name}', controller {args.controller}"
    )
    from immhil.progress import cycles_bar

    try:
        with cycles_bar(scenario.name, enabled=args.quiet == 0, file=out.stderr) as progress:
            m = run_hil(
                cfg,
                machine,
                scenario,
                ctrl,
                lockstep=args.lockstep,
                out_dir=out_dir,
                channel=args.channel,
                stop=stop,
                realtime_sched=not args.no_realtime,
                node_timeout=args.node_timeout,
                progress=progress,
                safety=safety,
            )
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    _print_metrics(out, m)
    out.text(
        f"  cycles {m['cycles']}, deadline misses {m['deadline_misses']}, "
        f"setpoints_sha256 {m['setpoints_sha256'][:16]}..."
    )
    if out_dir is not None:
        out.text(f"  wrote {write_metrics(m, out_dir)}")
        out.text(f"  wrote {out_dir / 'frames.log'} and {out_dir / 'cycles.csv'}")
    sv = m.get("safety") or {}
    if sv.get("stop_reason"):
        out.text(
            f"  SAFE STOP in cycle {sv['stop_cycle']}: {sv['stop_reason']} ({sv['stop_detail']})"
        )
    held = sv.get("held_cycles", 0)
    rejected = {k: v for k, v in (sv.get("rejected") or {}).items() if v}
    if held or rejected:
        out.text(f"  held cycles {held}, rejected {rejected or 'nothing'}")
    out.result(m)
    if sv.get("stop_reason"):
        return EXIT_SAFE_STOP
    return EXIT_OK if m.get("completed") or stop.is_set() else EXIT_FAILED


def cmd_fake_inverter(args: argparse.Namespace, out: Out) -> int:
    """The fake inverter process (:mod:`immhil.emulator.fake_inverter`)."""
    from immhil.emulator.fake_inverter import run_fake_inverter

    return int(run_fake_inverter(args, out) or 0)


def cmd_log(args: argparse.Namespace, out: Out) -> int:
    """Record a bus like candump into a python-can log file, optionally printing decoded."""
    import signal
    import time as _time

    import can

    from immhil.bus.busconfig import load_bus, open_bus

    cfg = load_bus(args.bus)
    kw = {"channel": args.channel} if args.channel else {}
    bus = open_bus(cfg, **kw)
    db = None
    if args.decode:
        import cantools

        from immhil.bus.codec import default_devices_dir

        db = cantools.database.load_file(str(default_devices_dir() / "immhil.dbc"))
    stopped = []
    old = {
        s: signal.signal(s, lambda *a: stopped.append(1)) for s in (signal.SIGINT, signal.SIGTERM)
    }
    writer = can.Logger(args.file)
    n = 0
    t_end = _time.monotonic() + args.duration if args.duration else None
    try:
        while not stopped and (t_end is None or _time.monotonic() < t_end):
            msg = bus.recv(0.1)
            if msg is None:
                continue
            writer.on_message_received(msg)
            n += 1
            if db is not None:
                try:
                    dec = db.decode_message(msg.arbitration_id, msg.data)
                    out.text(f"{msg.timestamp:.6f} 0x{msg.arbitration_id:03X} {dec}")
                except (KeyError, ValueError):
                    out.text(
                        f"{msg.timestamp:.6f} 0x{msg.arbitration_id:03X} {bytes(msg.data).hex()}"
                    )
    finally:
        writer.stop()
        bus.shutdown()
        for s, h in old.items():
            signal.signal(s, h)
    out.text(f"logged {n} frames to {args.file}")
    out.result({"frames": n, "file": args.file})
    return EXIT_OK


# --- commissioning ----------------------------------------------------------------------------


def cmd_bus_check(args: argparse.Namespace, out: Out) -> int:
    """Which nodes answer, who they are, errors, PDO mapping against the EDS, bus load."""
    from immhil.bus.busconfig import load_bus
    from immhil.commissioning.checks import FAIL, bus_check

    cfg = load_bus(args.bus)
    nodes = {"drive": args.drive_node, "sensor": args.sensor_node}
    items = bus_check(cfg, channel=args.channel, nodes=nodes, timeout=args.timeout)
    out.text(f"bus '{cfg.name}' ({cfg.interface}:{args.channel or cfg.channel})")
    for it in items:
        out.text(f"  [{it.verdict.upper():>4}] {it.node:<7} {it.item:<15} {it.detail}")
    failed = [it for it in items if it.verdict == FAIL]
    out.text("verdict: " + ("FAIL" if failed else "OK"))
    out.result({"items": [it.__dict__ for it in items], "ok": not failed})
    return EXIT_FAILED if failed else EXIT_OK


def cmd_drive(args: argparse.Namespace, out: Out) -> int:
    """Read or step the drive's CiA 402 state machine."""
    from immhil.bus.busconfig import load_bus
    from immhil.commissioning.checks import drive_command
    from immhil.errors import DriveFault

    try:
        res = drive_command(
            load_bus(args.bus), args.action, channel=args.channel, timeout=args.timeout
        )
    except Exception as err:
        if isinstance(err, DriveFault | ImmHilError):
            raise
        raise DriveFault(f"the drive does not answer: {err}") from err
    if args.action == "state":
        out.text(f"drive: {res['state']} (statusword 0x{res['statusword']:04X})")
    else:
        out.text(
            f"drive: {res['state_before']} -> {res['state']} (statusword "
            f"0x{res['statusword']:04X})"
        )
    out.result(res)
    return EXIT_OK


# --- report ----------------------------------------------------------------------------------


def cmd_report(args: argparse.Namespace, out: Out) -> int:
    """Regenerate the plot and report.md of a run directory or a frame log."""
    from pathlib import Path

    from immhil.config import load_machine, load_scenario
    from immhil.experiments.report import build_report

    machine = load_machine(args.machine)
    scenario = load_scenario(args.scenario) if args.scenario else None
    res = build_report(
        Path(args.run), Path(args.out) if args.out else None, machine=machine, scenario=scenario
    )
    if res["metrics"] is not None:
        _print_metrics(out, res["metrics"] | {"solver": {}})
    out.text(f"{res['cycles']} cycles from {res['source']}")
    for f in res["files"]:
        out.text(f"wrote {f}")
    out.result(res)
    return EXIT_OK


# --- demo ----------------------------------------------------------------------------------


def cmd_demo(args: argparse.Namespace, out: Out) -> int:
    """The demo: fake inverter process, MPC over the bus, logs, metrics, plots, report."""
    import datetime as _dt
    import signal
    import threading
    from pathlib import Path

    from immhil.experiments.demo import run_demo
    from immhil.progress import bar_factory

    out_dir = (
        Path(args.out)
        if args.out
        else Path("runs") / ("demo-" + _dt.datetime.now().strftime("%Y%m%d-%H%M%S"))
    )
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *a: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        res = run_demo(
            out_dir,
            realtime=args.realtime,
            seed=args.seed,
            say=out.text,
            stop=stop,
            bars=bar_factory(args.quiet == 0, out.stderr),
        )
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    for name, m in res["tests"].items():
        out.text(f"{name}:")
        _print_metrics(out, m)
    out.text(
        f"results in {out_dir}/ (report.md, and per test frames.log, cycles.csv, "
        "metrics.json, run.png, plant.csv)"
    )
    out.result(res)
    if stop.is_set():
        return 130
    return EXIT_OK if all(m.get("completed") for m in res["tests"].values()) else EXIT_FAILED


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
    from immhil.config import CONTROLLER_HELP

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
        help="check machine parameters; upload, download, verify them on the drive",
        description="Validate machine and mold files and show what follows from them; "
        "write the drive limits they define to the drive, read them back, compare them.",
        epilog="Examples:\n  immhil params check --machine default\n"
        "  immhil params verify --bus local --machine default",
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

    for action, hlp, desc, example in (
        (
            "download",
            "write the machine YAML's drive limits to the drive by SDO and read them back",
            "Write the drive parameters the machine YAML defines (max motor speed 0x6080, max "
            "torque 0x6072 in per mille of the rated torque 0x6076, interpolation period "
            "0x60C2, slew limits 0x2201) by SDO, read each back, then compare all of them "
            "(0x2202, the emulated delay, is compared but never written). Exit status 1 on a "
            "mismatch.",
            "immhil params download --bus local --machine default",
        ),
        (
            "upload",
            "read the drive's limits by SDO and print them in machine YAML units",
            "Read the drive parameters the machine YAML defines from the drive and print them "
            "in the YAML's units (next to the machine YAML's values with --machine); --out "
            "writes them as a machine YAML fragment (the drive section).",
            "immhil params upload --bus local --machine default --out drive-upload.yaml",
        ),
        (
            "verify",
            "compare the drive's limits with the machine YAML (exit 1 on a mismatch)",
            "Read the drive parameters from the drive and compare each with the machine YAML "
            "(as the raw values a download would write): ok, or mismatch with both values. "
            "0x2202 (the emulated delay) is compared if the drive has it. Exit status 1 on a "
            "mismatch.",
            "immhil params verify --bus local --machine default --json",
        ),
    ):
        p_a = psub.add_parser(
            action,
            help=hlp,
            description=desc,
            epilog=f"Example:\n  {example}",
            formatter_class=_Formatter,
        )
        p_a.add_argument(
            "--machine",
            default=None if action == "upload" else "default",
            help="machine name or YAML path" + (" (optional)" if action == "upload" else ""),
        )
        p_a.add_argument("--bus", default="local", help="bus config name or YAML path")
        p_a.add_argument("--channel", default=None, help="override the bus channel")
        p_a.add_argument("--drive-node", type=int, default=1, help="node id of the drive")
        p_a.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for it")
        if action == "upload":
            p_a.add_argument("--out", default=None, help="write a machine YAML fragment here")
        _add_common(p_a)
        p_a.set_defaults(func=cmd_params_drive)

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
    p_sim.add_argument("--controller", default="mpc", help=CONTROLLER_HELP)
    p_sim.add_argument("--out", default=None, help="directory for CSV, metrics and plots")
    p_sim.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    p_sim.add_argument("--no-noise", action="store_true", help="noise-free sensors")
    _add_common(p_sim)
    p_sim.set_defaults(func=cmd_sim)

    p_cmp = sub.add_parser(
        "compare",
        help="one scenario with the MPC and the industrial baseline",
        description="Simulate a scenario with the MPC and with the state-of-the-art (SOA) "
        "baseline and print one table; with --out also one figure (the paper's Fig. 8).",
        epilog="Example:\n  immhil compare --scenario form-injection-p40 --out runs/cmp",
        formatter_class=_Formatter,
    )
    p_cmp.add_argument("--machine", default="default", help="machine name or YAML path")
    p_cmp.add_argument("--scenario", default="form-injection", help="scenario name or path")
    p_cmp.add_argument("--mold", default=None, help="mold (default: the scenario's)")
    p_cmp.add_argument("--out", default=None, help="directory for the figure and CSVs")
    p_cmp.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    p_cmp.add_argument("--no-noise", action="store_true", help="noise-free sensors")
    _add_common(p_cmp)
    p_cmp.set_defaults(func=cmd_compare)

    p_exp = sub.add_parser(
        "experiments",
        help="the paper's validation families (Figs. 7-13) with both controllers",
        description="Run form injection at four pressure limits, into three molds, and the "
        "two melt cushion tests, with the MPC and the SOA baseline; write the figures and a "
        "Markdown table (results.md) against the paper's Tab. I / II.",
        epilog="Example:\n  immhil experiments --out docs/results",
        formatter_class=_Formatter,
    )
    p_exp.add_argument("--machine", default="default", help="machine name or YAML path")
    p_exp.add_argument("--out", default="runs/experiments", help="output directory")
    p_exp.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    p_exp.add_argument("--no-noise", action="store_true", help="noise-free sensors")
    _add_common(p_exp)
    p_exp.set_defaults(func=cmd_experiments)

    from immhil.experiments.montecarlo import register as register_montecarlo

    register_montecarlo(sub, _Formatter)
    from immhil.commissioning.identify import register as register_identify

    register_identify(sub, _Formatter)

    p_run = sub.add_parser(
        "run",
        help="the gateway: bring the drive up and run a scenario over the bus",
        description="Bring-up over CANopen (boot-up/heartbeat, identity, limits and cycle "
        "time by SDO with read-back, cyclic synchronous velocity mode, CiA 402 to operation "
        "enabled), then one injection cycle at 1 kHz with SYNC, TPDOs and RPDO, then ramp "
        "down and disable. Logs every frame and every cycle with --out. Every cycle is "
        "supervised (--safety): missing, stale or malformed TPDOs are rejected and the last "
        "measurement held; too many in a row, a pressure trip, a position outside the stroke, "
        "an EMCY, a drive fault, a lost heartbeat or a misbehaving controller stop the machine "
        "(quick stop) with exit status 3; events.csv says what happened in which cycle.",
        epilog="Example (fake inverter in another terminal):\n"
        "  immhil fake-inverter --bus local --machine default --mold plate\n"
        "  immhil run --bus local --machine default --scenario form-injection "
        "--controller mpc --out runs/hil1\n"
        "Exit status: 0 done, 1 cycle not completed, 2 usage/config error, 3 safe stop.",
        formatter_class=_Formatter,
    )
    p_run.add_argument("--bus", default="local", help="bus config name or YAML path")
    p_run.add_argument("--channel", default=None, help="override the bus channel")
    p_run.add_argument("--machine", default="default", help="machine name or YAML path")
    p_run.add_argument("--scenario", default="form-injection", help="scenario name or path")
    p_run.add_argument("--controller", default="mpc", help=CONTROLLER_HELP)
    p_run.add_argument(
        "--lockstep",
        action="store_true",
        help="next SYNC as soon as the setpoint is sent (virtual time)",
    )
    p_run.add_argument("--out", default=None, help="directory for logs and metrics")
    p_run.add_argument(
        "--no-realtime", action="store_true", help="do not ask for SCHED_FIFO and CPU affinity"
    )
    p_run.add_argument(
        "--node-timeout", type=float, default=10.0, help="seconds to wait for the nodes' heartbeat"
    )
    p_run.add_argument(
        "--safety",
        default="default",
        help="safety supervision: name under configs/safety/ or YAML path",
    )
    _add_common(p_run)
    p_run.set_defaults(func=cmd_run)

    p_fi = sub.add_parser(
        "fake-inverter",
        help="emulate the servo drive, sensor interface and injection unit on a bus",
        description="A CANopen slave process (drive node 1, sensor node 2): NMT, heartbeat, "
        "SDO, CiA 402, synchronous PDOs, the setpoint delay line, plant + drive + mold. "
        "Runs until SIGINT/SIGTERM. --faults injects the seeded faults of a plan "
        "(configs/faults/): lost, late, duplicated, stale, corrupted or cut TPDOs, stuck, "
        "out-of-range or failing sensors, an inverter fault with EMCY, heartbeat loss, or the "
        "process's own death (SIGKILL).",
        epilog="Examples:\n  immhil fake-inverter --bus local --machine default --mold plate"
        "\n  immhil fake-inverter --bus local --faults tpdo-loss --fault-log faults.csv",
        formatter_class=_Formatter,
    )
    from immhil.emulator.fake_inverter import add_arguments as fake_inverter_arguments

    fake_inverter_arguments(p_fi)
    p_fi.set_defaults(func=cmd_fake_inverter)

    p_log = sub.add_parser(
        "log",
        help="record a bus like candump (optionally decoded with the DBC)",
        description="Record every frame on a bus into a python-can log file (.log candump "
        "format, .asc or .blf by extension) until Ctrl-C or --duration.",
        epilog="Example:\n  immhil log --bus local --decode --duration 5 bus.log",
        formatter_class=_Formatter,
    )
    p_log.add_argument("file", help="output log file (.log, .asc, .blf)")
    p_log.add_argument("--bus", default="local", help="bus config name or YAML path")
    p_log.add_argument("--channel", default=None, help="override the bus channel")
    p_log.add_argument("--decode", action="store_true", help="print frames decoded by the DBC")
    p_log.add_argument("--duration", type=float, default=None, help="stop after seconds")
    _add_common(p_log)
    p_log.set_defaults(func=cmd_log)

    p_bus = sub.add_parser(
        "bus",
        help="commissioning checks of the nodes on a bus",
        description="Check the drive and the sensor interface on a bus.",
        epilog="Example:\n  immhil bus check --bus local --timeout 5",
        formatter_class=_Formatter,
    )
    bsub = p_bus.add_subparsers(dest="bus_command", metavar="ACTION")
    bsub.required = True
    p_bc = bsub.add_parser(
        "check",
        help="which nodes answer, identity, errors, PDO mapping vs EDS, bus load",
        description="Wait for each node's boot-up or heartbeat, read identity (0x1018), "
        "device type (0x1000) and error register (0x1001) by SDO, compare the PDO mapping "
        "with the EDS, and compute the bus load of the 1 kHz cyclic frames. Exit status 1 if "
        "any item fails.",
        epilog="Example:\n  immhil bus check --bus local",
        formatter_class=_Formatter,
    )
    p_bc.add_argument("--bus", default="local", help="bus config name or YAML path")
    p_bc.add_argument("--channel", default=None, help="override the bus channel")
    p_bc.add_argument("--drive-node", type=int, default=1, help="CANopen node id of the drive")
    p_bc.add_argument("--sensor-node", type=int, default=2, help="node id of the sensor interface")
    p_bc.add_argument("--timeout", type=float, default=2.0, help="seconds to wait per node")
    _add_common(p_bc)
    p_bc.set_defaults(func=cmd_bus_check)

    p_sen = sub.add_parser(
        "sensors",
        help="commissioning checks of the sensors at rest",
        description="Check the sensor interface's signals with the machine at rest.",
        epilog="Example:\n  immhil sensors check --bus local --machine default",
        formatter_class=_Formatter,
    )
    ssub = p_sen.add_subparsers(dest="sensors_command", metavar="ACTION")
    ssub.required = True
    p_sc = ssub.add_parser(
        "check",
        help="position, pressure, pump speed, offset and noise at rest vs the machine YAML",
        description="With the drive not enabled: put the nodes OPERATIONAL, send SYNC at "
        "1/T_s for --duration, decode the sensor and drive TPDOs and grade them: frames "
        "fresh, sensor status, x_s inside 0..x_max (and against --x-expected-mm), p_h near "
        "the ambient p_0 (the offset) and below p_h_max, n_p at rest, and the noise (std "
        "around a fitted line) against sensors.x_noise_um / p_noise_bar. Exit status 1 if "
        "any item fails.",
        epilog="Examples:\n  immhil sensors check --bus local --machine default\n"
        "  immhil sensors check --bus local --x-expected-mm 120 --json",
        formatter_class=_Formatter,
    )
    p_sc.add_argument("--bus", default="local", help="bus config name or YAML path")
    p_sc.add_argument("--channel", default=None, help="override the bus channel")
    p_sc.add_argument("--machine", default="default", help="machine name or YAML path")
    p_sc.add_argument("--drive-node", type=int, default=1, help="CANopen node id of the drive")
    p_sc.add_argument("--sensor-node", type=int, default=2, help="node id of the sensor interface")
    p_sc.add_argument("--duration", type=float, default=1.0, help="seconds of SYNC")
    p_sc.add_argument(
        "--x-expected-mm", type=float, default=None, help="where the screw is known to be"
    )
    p_sc.add_argument("--timeout", type=float, default=5.0, help="seconds to wait per node")
    _add_common(p_sc)
    p_sc.set_defaults(func=cmd_sensors_check)

    p_drv = sub.add_parser(
        "drive",
        help="read or step the drive's CiA 402 state machine (enable, disable, fault reset)",
        description="Read the drive's state (statusword 0x6041) or step its CiA 402 state "
        "machine by SDO: enable (fault reset if needed, shutdown, switch on, enable "
        "operation), disable (disable operation, shutdown: power stage off), fault-reset.",
        epilog="Examples:\n  immhil drive state --bus local\n  immhil drive enable --bus local",
        formatter_class=_Formatter,
    )
    p_drv.add_argument("action", choices=("state", "enable", "disable", "fault-reset"))
    p_drv.add_argument("--bus", default="local", help="bus config name or YAML path")
    p_drv.add_argument("--channel", default=None, help="override the bus channel")
    p_drv.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the drive")
    _add_common(p_drv)
    p_drv.set_defaults(func=cmd_drive)

    p_rep = sub.add_parser(
        "report",
        help="regenerate plots and a report from a run's logs (or a plain frame log)",
        description="Rebuild report.png and report.md from a run directory (cycles.csv of "
        "immhil sim / run / demo) or from a python-can frame log (.log, .asc, .blf) decoded "
        "with the frame codec. With --scenario the metrics of the paper are recomputed for a "
        "frame log too (the phase logic is replayed on the measurements).",
        epilog="Examples:\n  immhil report runs/first/form-injection\n"
        "  immhil report bus.log --scenario form-injection --out runs/review",
        formatter_class=_Formatter,
    )
    p_rep.add_argument("run", help="run directory or frame log file")
    p_rep.add_argument("--out", default=None, help="output directory (default: next to it)")
    p_rep.add_argument("--machine", default="default", help="machine name or YAML path")
    p_rep.add_argument("--scenario", default=None, help="scenario (needed for a frame log)")
    _add_common(p_rep)
    p_rep.set_defaults(func=cmd_report)

    p_demo = sub.add_parser(
        "demo",
        help="the whole HIL loop: fake inverter process, MPC over the bus, logs and plots",
        description="Start the fake inverter as a separate process on the socket transport "
        "(no kernel modules needed), bring the drive up over CANopen, run a form-injection "
        "cycle and a melt-cushion test with the MPC over the bus, stop everything and leave "
        "the frame logs, cycle CSVs, metrics, plots and a short report in --out. Runs in "
        "lockstep (virtual time, deterministic) unless --realtime.",
        epilog="Example:\n  immhil demo --out runs/first",
        formatter_class=_Formatter,
    )
    p_demo.add_argument(
        "--out", default=None, help="output directory (default: runs/demo-<timestamp>)"
    )
    p_demo.add_argument(
        "--realtime",
        action="store_true",
        help="pace SYNC by the wall clock at 1 kHz instead of lockstep",
    )
    p_demo.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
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
