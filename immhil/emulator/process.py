"""The fake inverter process: options, signals, bus, and ``main``.

Command line::

    python -m immhil.emulator.fake_inverter --bus local --machine default --mold plate \\
        [--channel C] [--delay-cycles 2] [--seed N | --no-noise] [--record FILE] \\
        [--cpu N | --cpu any] [--poll | --block] [--policy other|fifo]

(or ``python -m immhil.emulator``, or ``immhil fake-inverter``) runs until SIGINT or SIGTERM
(exit status 0, bus shut down); see :func:`add_arguments` and :func:`run_fake_inverter`
(docs/design.md sections 1 and 5). Where it runs (CPU, policy, poll or block) is decided at
start by :func:`immhil.rt.decide` and said in one line (docs/realtime.md).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
import threading
from collections.abc import Sequence
from typing import Any

from immhil.emulator.inverter import FakeInverter
from immhil.errors import ImmHilError
from immhil.rt import cpu_or_any
from immhil.signals import stop_on_signals

__all__ = [
    "POLL_WINDOW_S",
    "add_arguments",
    "add_placement_arguments",
    "main",
    "placement_of",
    "run_fake_inverter",
]


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the fake inverter's options to ``parser`` (``immhil fake-inverter`` uses this)."""
    parser.add_argument("--bus", default="local", help="bus config name or YAML path")
    parser.add_argument("--channel", default=None, help="override the bus config's channel")
    parser.add_argument("--machine", default="default", help="machine name or YAML path")
    parser.add_argument("--mold", default="plate", help="mold name or YAML path")
    parser.add_argument("--drive-node", type=int, default=1, help="CANopen node id of the drive")
    parser.add_argument(
        "--sensor-node", type=int, default=2, help="CANopen node id of the sensor interface"
    )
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
    parser.add_argument(
        "--devices",
        default=None,
        help="drive.eds and sensor.eds of the emulated devices: a directory or a shipped name "
        "(e.g. vendor); default the built-in ones",
    )
    return parser


def add_placement_arguments(parser: argparse.ArgumentParser) -> None:
    """``--cpu``, ``--poll``/``--block``, ``--policy`` (and the deprecated ``--realtime``,
    ``--spin``): overrides of the placement :func:`immhil.rt.decide` makes at start."""
    g = parser.add_argument_group(
        "real-time placement",
        "decided at start from the CPUs and permissions the process has (one log line says "
        "what and why): with two CPUs or more the fake inverter busy-polls the bus as "
        "SCHED_OTHER on the first CPU (the gateway loop takes the second); with one CPU it "
        "blocks in receive. These options override each part, e.g. --cpu 3 --block "
        "--policy fifo (docs/realtime.md)",
    )
    g.add_argument(
        "--cpu", type=cpu_or_any, default=None, metavar="N",
        help="pin the fake inverter to CPU N ('any': do not pin; default: the first CPU)",
    )  # fmt: skip
    poll = g.add_mutually_exclusive_group()
    poll.add_argument(
        "--poll", dest="poll", action="store_const", const=True, default=None,
        help="busy-poll the bus while SYNCs come (default with two CPUs or more)",
    )  # fmt: skip
    poll.add_argument(
        "--block", dest="poll", action="store_const", const=False,
        help="block in receive (default with one CPU)",
    )  # fmt: skip
    g.add_argument(
        "--policy", choices=("fifo", "other"), default=None,
        help="scheduling policy: other (default when polling) or fifo (SCHED_FIFO when "
        "permitted, the default when blocking)",
    )  # fmt: skip
    g.add_argument(
        "--realtime", action="store_true",
        help="deprecated: --policy fifo --block (with --spin: --policy fifo --poll)",
    )  # fmt: skip
    g.add_argument("--spin", action="store_true", help="deprecated: --poll")


def placement_of(args: argparse.Namespace, facts: Any = None) -> Any:
    """The :class:`immhil.rt.Placement` of the options (the deprecated ones mapped), decided
    from ``facts`` (default :func:`immhil.rt.probe` now).

    Raises
    ------
    ConfigError
        For a CPU this process cannot use.
    """
    from immhil.errors import ConfigError
    from immhil.rt import FIFO, decide, probe

    poll = getattr(args, "poll", None)
    policy = getattr(args, "policy", None)
    if getattr(args, "spin", False) and poll is None:
        poll = True
    if getattr(args, "realtime", False):
        policy = policy or FIFO
        poll = False if poll is None else poll
    try:
        return decide(
            probe() if facts is None else facts,
            inverter_cpu=getattr(args, "cpu", None),
            inverter_poll=poll,
            inverter_policy=policy,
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
        0 after a clean stop.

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
        return _serve(args, cfg, machine, mold, plan, timeout, overrides, stop, say)


def _serve(args, cfg, machine, mold, plan, timeout, overrides, stop, say) -> int:  # noqa: PLR0913
    """Open the bus, run the fake inverter until ``stop`` where :func:`placement_of` puts it,
    close; 0."""
    from immhil.bus.busconfig import open_bus
    from immhil.bus.eds import resolve_devices_dir
    from immhil.rt import apply

    placement = placement_of(args)
    deprecated = [f"--{o}" for o in ("realtime", "spin") if getattr(args, o, False)]
    if deprecated:
        say(f"fake inverter: {' and '.join(deprecated)} deprecated: see --cpu, --poll, --policy")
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
            c = inverter.counters
            say(
                f"fake inverter: stopped after {c.syncs} SYNCs, {c.rpdos} setpoints, "
                f"{c.cycles} cycles, {c.faults} faults"
            )
    finally:
        bus.shutdown()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m immhil.emulator[.fake_inverter]``: parse ``argv``, run; the exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m immhil.emulator.fake_inverter",
        description="Emulate the servo drive (CiA 402), the sensor interface and the "
        "injection unit as CANopen slaves until SIGINT or SIGTERM.",
    )
    add_arguments(parser)
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=max(logging.DEBUG, logging.WARNING - 10 * args.verbose),
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        return run_fake_inverter(args)
    except ImmHilError as err:
        sys.stderr.write(f"fake inverter: error: {err}\n")
        return 2
