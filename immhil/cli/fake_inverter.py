"""``immhil fake-inverter``: the emulated drive and sensor interface as a CANopen process.

Only the command-line wiring: help, options and the process are those of
:mod:`immhil.emulator.process` (:data:`~immhil.emulator.process.DESCRIPTION`,
:func:`~immhil.emulator.process.add_arguments`,
:func:`~immhil.emulator.process.run_fake_inverter`), which
``python -m immhil.emulator.fake_inverter`` runs as well; both end with the exit statuses of
:mod:`immhil.errors` (docs/design.md sections 1 and 5).
"""

from __future__ import annotations

import argparse
from typing import Any

from immhil.cli.common import Out, add_command


def cmd_fake_inverter(args: argparse.Namespace, out: Out) -> int:
    """The fake inverter process (:func:`immhil.emulator.process.run_fake_inverter`)."""
    from immhil.emulator.process import run_fake_inverter

    return run_fake_inverter(args, out)


def add_subparser(subparsers: Any) -> None:
    """Register ``immhil fake-inverter`` (no ``--json``: it runs until a signal)."""
    from immhil.emulator.process import DESCRIPTION, EXAMPLES, HELP, add_arguments

    p = add_command(
        subparsers,
        "fake-inverter",
        help=HELP,
        description=DESCRIPTION,
        epilog=EXAMPLES.format(prog="immhil fake-inverter"),
    )
    add_arguments(p)
    p.set_defaults(func=cmd_fake_inverter)
