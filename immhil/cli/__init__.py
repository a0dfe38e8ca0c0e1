"""The ``immhil`` command line (docs/design.md section 5).

Every subcommand prints human text on stdout, or with ``--json`` one JSON object on stdout and
the human text on stderr. A user mistake (missing file, bad value, unknown name) gives a
one-line error and exit status 2, with no traceback unless ``--debug``.

One module per command (group) registers its parser with ``add_subparser(subparsers)`` and
sets its handler ``func(args, out) -> exit status``; what they share is
:mod:`immhil.cli.common`.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence

from immhil import __version__
from immhil.cli import (
    bus,
    compare,
    demo,
    devices,
    drive,
    experiments,
    fake_inverter,
    identify,
    montecarlo,
    params,
    report,
    run,
    sensors,
    sim,
)
from immhil.cli.common import EXIT_INTERRUPTED, Formatter, Out, unrecognized_arguments
from immhil.errors import ImmHilError, exit_status

log = logging.getLogger("immhil")

COMMANDS = (
    params,
    sim,
    compare,
    experiments,
    montecarlo,
    identify,
    run,
    fake_inverter,
    bus,  # log, bus check
    sensors,
    drive,
    devices,
    report,
    demo,
)
"""The command modules in the order of ``immhil --help``."""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    parser = argparse.ArgumentParser(
        prog="immhil",
        description="Fieldbus HIL gateway and model-predictive control for servo-pump driven "
        "injection molding machines.",
        epilog="Config names are looked up in ./configs/<kind>/ and in the installed "
        "configs/ directory; a path to a YAML file works everywhere a name does.\n"
        "Example: immhil params check --machine default --mold plate",
        formatter_class=Formatter,
    )
    parser.add_argument("--version", action="version", version=f"immhil {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    parser.add_argument("-q", "--quiet", action="count", default=0, help="less log output")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for command in COMMANDS:
        command.add_subparser(sub)
    return parser


def _setup_logging(verbose: int, quiet: int) -> None:
    level = logging.WARNING - 10 * verbose + 10 * quiet
    logging.basicConfig(
        level=max(logging.DEBUG, level),
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    # what numba compiles on a first run (immhil.jit.compile_report), unless -q: a first run
    # after an install compiles for half a minute, and says so as it goes
    logging.getLogger("immhil.jit").setLevel(logging.INFO if quiet == 0 else level)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``immhil`` console script; returns the exit status."""
    parser = build_parser()
    args, extras = parser.parse_known_args(argv)
    if extras:  # the command's usage and a suggestion, not the top-level usage
        command = getattr(args, "command_parser", parser)
        command.error(unrecognized_arguments(command, extras))
    _setup_logging(args.verbose, args.quiet)
    out = Out(getattr(args, "json", False))
    func: Callable[[argparse.Namespace, Out], int] = args.func
    try:
        return func(args, out)
    except ImmHilError as err:
        if args.debug:
            raise
        print(f"immhil: error: {err}", file=sys.stderr)
        return exit_status(err)
    except KeyboardInterrupt:
        print("immhil: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


__all__ = ["COMMANDS", "Out", "build_parser", "main"]

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
