"""The fake inverter process: options, signals, bus, and ``main``.

Command line (``immhil fake-inverter`` for a user, ``python -m immhil.emulator.fake_inverter``
for the child that :class:`immhil.gateway.hil.FakeInverterProcess` starts: the same options,
the same :func:`run_fake_inverter`, the same exit statuses)::

    python -m immhil.emulator.fake_inverter --bus local --machine default --mold plate \\
        [--channel C] [--delay-cycles 2] [--seed N | --no-noise] [--record FILE] \\
        [--cpu N | --cpu any] [--poll | --block] [--pace | --no-pace] [--policy other|fifo]

runs until SIGINT or SIGTERM, shuts the bus down and exits with the status of the signal
(130, 143); a bad option or configuration exits with 2, a bus that cannot be opened with 4
(:data:`immhil.errors.EXIT_STATUS_HELP`, :func:`immhil.errors.exit_status`); see
:func:`add_arguments` and :func:`run_fake_inverter` (docs/design.md sections 1 and 5). Where it
runs (CPU, policy, poll or block) is decided at start by :func:`immhil.rt.decide` and said in
one line (docs/realtime.md).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
import threading
from collections.abc import Sequence
from typing import Any

from immhil.bus.target import add_target_arguments
from immhil.emulator.inverter import FakeInverter
from immhil.errors import EXIT_OK, EXIT_STATUS_HELP, ImmHilError, exit_status
from immhil.rt import cpu_or_any
from immhil.signals import StopRequest, stop_on_signals

__all__ = [
    "DESCRIPTION",
    "EXAMPLES",
    "HELP",
    "POLL_WINDOW_S",
    "PROG",
    "add_arguments",
    "add_placement_arguments",
    "main",
    "placement_of",
    "run_fake_inverter",
    "stop_line",
]


HELP = "emulate the servo drive, sensor interface and injection unit on a bus"
"""The one-line help of the command."""

DESCRIPTION = (
    "A CANopen slave process (drive node 1, sensor node 2): NMT, heartbeat, SDO, CiA 402, "
    "synchronous PDOs, the setpoint delay line, plant + drive + mold. Runs until SIGINT/SIGTERM. "
    "--faults injects the seeded faults of a plan (configs/faults/): lost, late, duplicated, "
    "stale, corrupted or cut TPDOs, stuck, out-of-range or failing sensors, an inverter fault "
    "with EMCY, heartbeat loss, or the process's own death (SIGKILL)."
)
"""The description of the command's ``--help``."""

EXAMPLES = (
    "Examples:\n  {prog} --bus local --machine default --mold plate"
    "\n  {prog} --bus local --faults tpdo-loss --fault-log faults.csv"
)
"""The examples of the command's ``--help``, for ``prog`` the command's spelling."""


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the fake inverter's options to ``parser`` (``immhil fake-inverter`` and
    :func:`main` both use this)."""
    add_target_arguments(
        parser,
        devices_help="drive.eds and sensor.eds of the emulated devices: a directory or a "
        "shipped name (e.g. vendor); default the built-in ones",
    )
    parser.add_argument("--machine", default="default", help="machine name or YAML path")
    parser.add_argument("--mold", default="plate", help="mold name or YAML path")
    parser.add_argument(
        "--delay-cycles", type=int, default=None, help="setpoint delay D (default: machine's)"
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="noise seed of cycle 0 (cycle i: seed + i)"
    )
    parser.add_argument("--no-noise", action="store_true", help="noise-free sensors")
    parser.add_argument(
        "--sync-timeout-ms",
        type=float,
        default=100.0,
        help="SYNC watchdog while the power stage is on; 0 disables it",
    )
    parser.add_argument("--record", default=None, help="CSV file for the true plant states")
    add_placement_arguments(parser)
    parser.add_argument(
        "--faults",
        default=None,
        metavar="F",
        help="fault injection plan: name under configs/faults/ or YAML path (seeded)",
    )
    parser.add_argument(
        "--fault-log", default=None, metavar="CSV", help="write every injected fault to CSV"
    )
    return parser


def add_placement_arguments(parser: argparse.ArgumentParser) -> None:
    """``--cpu``, ``--poll``/``--block``, ``--policy``: overrides of the placement
    :func:`immhil.rt.decide` makes at start."""
    g = parser.add_argument_group(
        "real-time placement",
        "decided at start from the CPUs and permissions the process has (one log line says "
        "what and why): with two CPUs or more and SCHED_FIFO permitted the fake inverter "
        "paces on the first CPU (sleeps until shortly before each SYNC, then polls, as "
        "SCHED_FIFO; the gateway loop takes the second); without SCHED_FIFO it busy-polls as "
        "SCHED_OTHER; with one CPU it blocks in receive. These options override each part, "
        "e.g. --cpu 3 --block --policy fifo (docs/realtime.md)",
    )
    g.add_argument(
        "--cpu", type=cpu_or_any, default=None, metavar="N",
        help="pin the fake inverter to CPU N ('any': do not pin; default: the first CPU)",
    )  # fmt: skip
    poll = g.add_mutually_exclusive_group()
    poll.add_argument(
        "--poll", dest="poll", action="store_const", const=True, default=None,
        help="busy-poll the bus while frames come (default with two CPUs or more and no "
        "SCHED_FIFO)",
    )  # fmt: skip
    poll.add_argument(
        "--block", dest="poll", action="store_const", const=False,
        help="block in receive (default with one CPU)",
    )  # fmt: skip
    pace = g.add_mutually_exclusive_group()
    pace.add_argument(
        "--pace", dest="pace", action="store_const", const=True, default=None,
        help="sleep until shortly before each SYNC expected, then poll, as SCHED_FIFO "
        "(default with two CPUs or more and SCHED_FIFO permitted; while no SYNC comes, or in "
        "lockstep, as --poll)",
    )  # fmt: skip
    pace.add_argument(
        "--no-pace", dest="pace", action="store_const", const=False,
        help="do not pace: poll or block as decided without it",
    )  # fmt: skip
    g.add_argument(
        "--policy", choices=("fifo", "other"), default=None,
        help="scheduling policy: other (default when polling) or fifo (SCHED_FIFO when "
        "permitted, the default when blocking)",
    )  # fmt: skip


def placement_of(args: argparse.Namespace, facts: Any = None) -> Any:
    """The :class:`immhil.rt.Placement` of the options, decided from ``facts`` (default
    :func:`immhil.rt.probe` now).

    Raises
    ------
    ConfigError
        For a CPU this process cannot use.
    """
    from immhil.errors import ConfigError
    from immhil.rt import decide, probe

    try:
        return decide(
            probe() if facts is None else facts,
            inverter_cpu=getattr(args, "cpu", None),
            inverter_poll=getattr(args, "poll", None),
            inverter_policy=getattr(args, "policy", None),
            inverter_pace=getattr(args, "pace", None),
        )
    except ValueError as err:
        raise ConfigError(str(err)) from None


POLL_WINDOW_S = 0.5
"""A polling fake inverter polls this long after the last frame, then blocks until the next
(idle between runs, it burns no CPU)."""


def run_fake_inverter(args: argparse.Namespace, out: Any = None) -> int:
    """Run the fake inverter from parsed arguments until SIGINT or SIGTERM.

    Parameters
    ----------
    args
        The options of :func:`add_arguments`.
    out
        Optional :class:`immhil.cli.Out` for the start and stop lines (default: stderr).

    Returns
    -------
    int
        The exit status: 130 after SIGINT, 143 after SIGTERM (the first signal's,
        :attr:`immhil.signals.StopRequest.exit_status`), 0 after a stop by code (not in the
        main thread: a :class:`threading.Event`).

    Raises
    ------
    ImmHilError
        For a bad configuration (``ConfigError``) or a bus that cannot be opened
        (``BusError``).
    """
    from immhil.bus.busconfig import load_bus
    from immhil.config import load_faults, load_machine, load_mold

    def say(line: str) -> None:
        if out is not None:
            out.text(line)
        else:
            sys.stderr.write(line + "\n")
            sys.stderr.flush()

    machine = load_machine(args.machine)
    mold = load_mold(args.mold)
    cfg = load_bus(args.bus)
    plan = load_faults(args.faults) if getattr(args, "faults", None) else None
    timeout = None if not args.sync_timeout_ms else args.sync_timeout_ms
    overrides = {} if args.channel is None else {"channel": args.channel}
    # In the main thread SIGINT/SIGTERM only record the stop (immhil.signals: no lock, so any
    # number of signals in any order ends the process; an Event's lock could deadlock a
    # handler that interrupts Event.set itself). Elsewhere (tests) a plain Event.
    if threading.current_thread() is threading.main_thread():
        handlers: Any = stop_on_signals(ignore_after_stop=True)
    else:
        handlers = contextlib.nullcontext(threading.Event())
    with handlers as stop:
        _serve(args, cfg, machine, mold, plan, timeout, overrides, stop, say)
    if isinstance(stop, StopRequest) and stop.signum is not None:
        return stop.exit_status
    return EXIT_OK


def _serve(args, cfg, machine, mold, plan, timeout, overrides, stop, say) -> None:  # noqa: PLR0913
    """Open the bus, run the fake inverter until ``stop`` where :func:`placement_of` puts it,
    close."""
    from immhil.bus.busconfig import open_bus
    from immhil.bus.eds import resolve_devices_dir
    from immhil.rt import apply

    placement = placement_of(args)
    bus = open_bus(cfg, **overrides)
    try:
        with FakeInverter(
            bus,
            machine,
            mold,
            drive_node=args.drive_node,
            sensor_node=args.sensor_node,
            delay_cycles=args.delay_cycles,
            seed=None if args.no_noise else args.seed,
            sync_timeout_ms=timeout,
            record_path=args.record,
            devices_dir=None if args.devices is None else resolve_devices_dir(args.devices),
            faults=plan,
            fault_log=getattr(args, "fault_log", None),
            poll_window_s=POLL_WINDOW_S if placement.inverter.poll else 0.0,
            pace=placement.inverter if placement.inverter.pace else None,
        ) as inverter:
            say(f"fake inverter: {placement.line()}")
            for note in apply(placement.inverter):  # after the warm-up of the plant code
                say(f"fake inverter: {note}")
            say(
                f"fake inverter: drive node {args.drive_node}, sensor node "
                f"{args.sensor_node}, machine '{machine.name}', mold '{mold.name}' on "
                f"{getattr(bus, 'channel_info', cfg.name)}"
            )
            inverter.serve(stop)
        say(f"fake inverter: {stop_line(inverter, stop)}")
    finally:
        bus.shutdown()


def stop_line(inverter: FakeInverter, stop: Any = None) -> str:
    """``stopped by SIGTERM after 812 SYNCs, 810 setpoints, 1 injection cycle, 0 drive
    faults, 25 faults injected``: the counters of the run (``injection cycle``: a 0x2200
    write, not a SYNC; ``drive faults``: the drive's own CiA 402 faults; ``faults injected``:
    the lines of the fault log, only with ``--faults``; ``N SYNCs paced (M of them early)``,
    only when it paces: the SYNCs it expected, and those that came while it slept), then, if
    there were any, ``malformed
    frames ignored: N`` (bad SYNCs, bad RPDOs, malformed NMT and SDO frames; an SDO request
    among them answered with an abort) and ``frames of another sender on its own CAN-IDs: N``
    (:class:`~immhil.emulator.counters.InverterCounters`)."""
    c = inverter.counters
    why = f" by {stop.name}" if isinstance(stop, StopRequest) and stop.signum else ""
    line = (
        f"stopped{why} after {_n(c.syncs, 'SYNC')}, {_n(c.rpdos, 'setpoint')}, "
        f"{_n(c.cycles, 'injection cycle')}, {_n(c.faults, 'drive fault')}"
    )
    if inverter.injector is not None:
        line += f", {_n(inverter.injector.injected, 'fault')} injected"
    if inverter.pacer is not None:
        line += f", {_n(c.syncs_paced, 'SYNC')} paced ({c.syncs_early} of them early)"
    if c.malformed:
        line += f", malformed frames ignored: {c.malformed}"
    if c.foreign_frames:
        line += f", frames of another sender on its own CAN-IDs: {c.foreign_frames}"
    return line


def _n(count: int, word: str) -> str:
    return f"{count} {word}{'' if count == 1 else 's'}"


PROG = "python -m immhil.emulator.fake_inverter"


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m immhil.emulator.fake_inverter``: parse ``argv`` (the options of
    ``immhil fake-inverter``, and ``-v``, ``--debug``), :func:`run_fake_inverter`; the exit
    status of ``immhil fake-inverter`` (:func:`immhil.errors.exit_status`: 2 for a bad option
    or configuration, 4 for a bus that cannot be opened, 130/143 for SIGINT/SIGTERM)."""
    parser = argparse.ArgumentParser(
        prog=PROG,
        description=DESCRIPTION,
        epilog=f"{EXAMPLES.format(prog=PROG)}\n{EXIT_STATUS_HELP}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=max(logging.DEBUG, logging.WARNING - 10 * args.verbose),
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    logging.getLogger("immhil.jit").setLevel(logging.INFO)  # what a first run compiles
    try:
        return run_fake_inverter(args)
    except (ImmHilError, KeyboardInterrupt) as err:
        if args.debug:
            raise
        sys.stderr.write(
            "fake inverter: interrupted\n"
            if isinstance(err, KeyboardInterrupt)
            else f"fake inverter: error: {err}\n"
        )
        return exit_status(err)
