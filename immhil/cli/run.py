"""``immhil run``: the gateway over the bus (docs/design.md sections 1-3 and 5)."""

from __future__ import annotations

import argparse
import contextlib
from typing import Any

from immhil.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    EXIT_OUTPUT,
    EXIT_SAFE_STOP,
    Out,
    add_command,
    add_controller_argument,
    add_json_argument,
    add_machine_argument,
    add_run_dir_arguments,
    add_scenario_argument,
    add_target_arguments,
    claim_out,
    print_metrics,
    progress_enabled,
    release_reserve,
    stop_on_signals,
    target_of,
)
from immhil.rt import Facts, Placement, cpu_number


def _print_safety(out: Out, m: dict) -> None:
    """The safety supervision's verdict of a run: safe stop, held cycles, rejected TPDOs."""
    sv = m.get("safety") or {}
    if sv.get("stop_reason"):
        out.text(
            f"  SAFE STOP in cycle {sv['stop_cycle']}: {sv['stop_reason']} ({sv['stop_detail']})"
        )
    held = sv.get("held_cycles", 0)
    rejected = {k: v for k, v in (sv.get("rejected") or {}).items() if v}
    if held or rejected:
        what = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in rejected.items())
        out.text(f"  held cycles {held}; rejected frames: {what or 'none'}")


FRAME_LOG_HELP = (
    "file name of the frame log inside the output directory; its extension picks the "
    "format: .log (candump), .asc (Vector ASC), .blf (Vector binary). It holds every frame "
    "on the bus during the run (bring-up NMT and SDO, heartbeats, EMCY, the cycle, the "
    "ramp-down), in bus order; 'immhil report' finds it in the run directory when it is "
    "called frames.<ext> (default: frames.log)"
)


def _frame_log_arg(value: str) -> str:
    """argparse type of ``--frame-log``: a plain file name ending in .log, .asc or .blf."""
    from immhil.errors import ConfigError
    from immhil.gateway.runlog import FRAME_LOG_SUFFIXES, frame_log_name

    try:
        return frame_log_name(value)
    except ConfigError:
        raise argparse.ArgumentTypeError(
            f"{value!r} is not a frame log file name: give a plain file name (no directory) "
            f"ending in {', '.join(FRAME_LOG_SUFFIXES)}, e.g. --frame-log frames.asc"
        ) from None


def add_frame_log_argument(p: argparse.ArgumentParser) -> None:
    """``--frame-log NAME.ext`` (``immhil run`` and ``immhil demo``); ``args.frame_log`` is
    only set when it is given (:func:`frame_log_of`)."""
    p.add_argument(
        "--frame-log",
        type=_frame_log_arg,
        default=argparse.SUPPRESS,
        metavar="NAME.ext",
        help=FRAME_LOG_HELP,
    )


def frame_log_of(args: argparse.Namespace) -> str | None:
    """The ``--frame-log`` given, None if not."""
    return getattr(args, "frame_log", None)


def add_placement_arguments(p: argparse.ArgumentParser) -> None:
    """``--cpu``, ``--policy``, ``--no-realtime``: the gateway loop's real-time placement."""
    g = p.add_argument_group(
        "real-time placement",
        "in real time the loop runs SCHED_FIFO 50 on the second CPU of the process's CPUs "
        "when permitted, else SCHED_OTHER with 1 ns timer slack (decided at start, one log "
        "line; a fake inverter on this machine paces on the first CPU, docs/realtime.md). "
        "--cpu and --policy "
        "place the loop thread only (the log writer and the other threads stay where they "
        "are), e.g. --cpu 3 --policy other",
    )
    g.add_argument(
        "--cpu", type=cpu_number, default=None, metavar="N",
        help="CPU of the gateway loop (default: the second of the process's CPUs)",
    )  # fmt: skip
    g.add_argument(
        "--policy", choices=("fifo", "other"), default=None,
        help="fifo: SCHED_FIFO when permitted (the default); other: the default scheduler",
    )  # fmt: skip
    g.add_argument(
        "--no-realtime", action="store_true",
        help="leave scheduling and CPUs as they are (no SCHED_FIFO, no affinity)",
    )  # fmt: skip


def gateway_placement(
    args: argparse.Namespace, out: Out, facts: Facts | None = None
) -> Placement | None:
    """The run's real-time placement, decided once from the options and said in one line,
    for ``LoopOptions.placement`` (None: nothing is placed: lockstep or ``--no-realtime``).

    The placement (:class:`immhil.rt.Placement`) reaches the loop thread alone
    (:func:`immhil.rt.realtime`), for the cycle, and keeps the run's other threads off the
    fake inverter's CPU (:func:`immhil.rt.off_the_inverter`); the process stays as it is.
    """
    from immhil.errors import ConfigError
    from immhil.rt import decide, probe

    if getattr(args, "lockstep", False):
        return None
    if args.no_realtime:
        if args.cpu is not None or args.policy is not None:
            raise ConfigError("--no-realtime leaves the placement alone: no --cpu or --policy")
        out.text("real time: gateway loop not placed (--no-realtime)")
        return None
    try:
        placement = decide(
            probe() if facts is None else facts, gateway_cpu=args.cpu, gateway_policy=args.policy
        )
    except ValueError as err:
        raise ConfigError(str(err)) from None
    out.text(placement.gateway_line())  # the drive's process is not this command's
    return placement


def cmd_run(args: argparse.Namespace, out: Out) -> int:
    """The gateway: bring-up, one injection cycle over the bus, shut-down."""
    from immhil.config import load_machine, load_safety, load_scenario
    from immhil.control.factory import build_controller
    from immhil.control.references import max_cycles
    from immhil.errors import OutputError
    from immhil.gateway.hil import run_hil, write_metrics
    from immhil.gateway.loop import LoopOptions
    from immhil.gateway.runlog import log_bytes
    from immhil.gateway.session import Session
    from immhil.progress import cycles_bar

    frame_log = frame_log_of(args) or "frames.log"
    target = target_of(args)
    machine = load_machine(args.machine)
    scenario = load_scenario(args.scenario)
    safety = load_safety(args.safety)
    ctrl = build_controller(args.controller, machine, scenario)
    options = LoopOptions(lockstep=args.lockstep, safety=safety)
    cycles = max_cycles(scenario, machine.drive.T_s, options.fill_timeout)  # at most
    needed = log_bytes(cycles, frame_log, target.channel_name)
    out_dir = claim_out(args, out, "run", needed=needed)  # before the bus is touched
    assert out_dir is not None
    mode = "lockstep" if args.lockstep else "real-time"
    with stop_on_signals() as stop:
        out.text(
            f"gateway: {target.where()}, drive node {target.drive_node}, {mode}, scenario "
            f"'{scenario.name}', controller {args.controller}"
        )
        placement = gateway_placement(args, out)
        session = Session(
            target, machine, node_timeout=args.node_timeout, log_dir=out_dir,
            frame_log=frame_log, stop=stop,
        )  # fmt: skip
        options = LoopOptions(lockstep=args.lockstep, safety=safety, placement=placement)
        enabled = progress_enabled(args)
        with (
            cycles_bar(scenario.name, enabled=enabled, file=out.stderr) as progress,
            _failed_run_marked(out_dir),
        ):
            m = run_hil(session, scenario, ctrl, options, progress=progress)
        # still under the handlers: a late signal cannot cut the metrics or the summary
        print_metrics(out, m)
        out.text(f"  cycles {m['cycles']}, setpoints_sha256 {m['setpoints_sha256'][:16]}...")
        release_reserve(out_dir)  # metrics.json finds room even if the disk filled up
        try:
            out.text(f"  wrote {write_metrics(m, out_dir)}")
        except OutputError as err:
            out.text(f"  {err}")
            m.setdefault("write_error", {"file": err.path, "error": str(err)})
        fl = m.get("frame_log") or {}
        errors = f", {fl['error_frames']} error frames" if fl.get("error_frames") else ""
        if "write_error" not in m:
            out.text(
                f"  wrote {fl.get('file')} ({fl.get('frames', 0)} frames{errors}) and "
                f"{out_dir / 'cycles.csv'}"
            )
        _print_safety(out, m)
        status, outcome = run_outcome(m, stop)
        out.text(outcome)
        out.result(m)
        return status


def run_outcome(m: dict, stop: Any) -> tuple[int, str]:
    """The exit status of a gateway run (the table of ``EXIT_STATUS_HELP``) and its last
    console line, which says the outcome in words."""
    cycles = m.get("cycles", 0)
    sv = m.get("safety") or {}
    if sv.get("stop_reason"):
        return EXIT_SAFE_STOP, (
            f"outcome: SAFE STOP in cycle {sv.get('stop_cycle')} ({sv['stop_reason']}): "
            "the cycle did not complete"
        )
    if stop is not None and stop.is_set() and not m.get("completed"):
        return stop.exit_status, (
            f"outcome: interrupted by {stop.name} after {cycles} cycles, ramped down: the "
            "cycle did not complete"
        )
    failed = m.get("write_error")
    if failed:
        if m.get("completed"):
            return EXIT_OUTPUT, (
                f"outcome: the cycle completed ({cycles} cycles), but {failed['error']}: the "
                "logs are incomplete"
            )
        return EXIT_OUTPUT, (
            f"outcome: {failed['error']}: ramped down after {cycles} cycles, the cycle did "
            "not complete"
        )
    if m.get("completed"):
        return EXIT_OK, f"outcome: the cycle completed ({cycles} cycles)"
    why = m.get("stop_reason") or "unknown"
    return EXIT_FAILED, f"outcome: the cycle did not complete ({why}, {cycles} cycles)"


@contextlib.contextmanager
def _failed_run_marked(out_dir: Any):
    """A run that failed before it could write its metrics (no drive, a bus error) leaves a
    ``metrics.json`` that says so, so the directory never looks like a completed run (if it
    can be written: the error that ended the run is the one reported)."""
    from immhil.errors import ImmHilError, OutputError
    from immhil.gateway.hil import write_metrics

    try:
        yield
    except ImmHilError as err:
        if out_dir is not None:
            release_reserve(out_dir)
            with contextlib.suppress(OutputError):
                write_metrics(
                    {"completed": False, "stop_reason": type(err).__name__, "error": str(err),
                     "cycles": 0},
                    out_dir,
                )  # fmt: skip
        raise


def add_subparser(subparsers: Any) -> None:
    """Register ``immhil run``."""
    p = add_command(
        subparsers,
        "run",
        help="the gateway: bring the drive up and run a scenario over the bus",
        description="Bring-up over CANopen (boot-up/heartbeat, identity, limits and cycle "
        "time by SDO with read-back, cyclic synchronous velocity mode, CiA 402 to operation "
        "enabled), then one injection cycle at 1 kHz with SYNC, TPDOs and RPDO, then ramp "
        "down and disable. With --out it logs every frame on the bus (a listener of its own "
        "opened before the bring-up, so the service traffic is in it too, in bus order; "
        "--frame-log picks name and format) and every cycle. Every cycle is "
        "supervised (--safety): missing, stale or malformed TPDOs are rejected and the last "
        "measurement held; too many in a row, a pressure trip, a position outside the stroke, "
        "an EMCY, a drive fault, a lost heartbeat or a misbehaving controller stop the machine "
        "(quick stop) with exit status 3; events.csv says what happened in which cycle.",
        epilog="Example (fake inverter in another terminal):\n"
        "  immhil fake-inverter --bus local --machine default --mold plate\n"
        "  immhil run --bus local --machine default --scenario form-injection "
        "--controller mpc --out runs/hil1\n"
        "  immhil run --bus local --scenario form-injection --lockstep --out runs/hil2 "
        "--frame-log frames.asc\n"
        "Another drive (its EDS files in a directory, its node id):\n"
        "  immhil fake-inverter --bus local --mold plate --devices vendor "
        "--drive-node 5\n"
        "  immhil run --bus local --scenario form-injection --lockstep --devices "
        "vendor --drive-node 5\n"
        "A run that ends early says why in its last line and in metrics.json (completed, "
        "stop_reason). Without --out every run gets a new directory runs/run-<UTC time>; "
        "before the bus is touched the free space is checked against what the run can write "
        "(its longest cycle's rows and frames); a log that cannot be written during the run "
        "(a full disk) ends the cycle with the ramp-down, exit status 5.",
    )
    add_target_arguments(p)
    add_machine_argument(p)
    add_scenario_argument(p)
    add_controller_argument(p)
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="next SYNC as soon as the setpoint is sent (virtual time)",
    )
    add_run_dir_arguments(p, "directory for the logs and metrics.json")
    add_frame_log_argument(p)
    add_placement_arguments(p)
    p.add_argument(
        "--node-timeout", type=float, default=10.0, help="seconds to wait for the nodes' heartbeat"
    )
    p.add_argument(
        "--safety",
        default="default",
        help="safety supervision: name under configs/safety/ or YAML path",
    )
    add_json_argument(p)
    p.set_defaults(func=cmd_run)
