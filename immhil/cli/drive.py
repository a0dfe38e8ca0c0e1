"""``immhil drive``: the drive's CiA 402 state machine by SDO (docs/design.md section 5)."""

from __future__ import annotations

import argparse
from typing import Any

from immhil.cli.common import (
    EXIT_OK,
    Out,
    add_command,
    add_json_argument,
    add_target_arguments,
    target_of,
)


def cmd_drive(args: argparse.Namespace, out: Out) -> int:
    """Read or step the drive's CiA 402 state machine."""
    from immhil.commissioning.checks import drive_command
    from immhil.errors import DriveFault, ImmHilError

    target = target_of(args)
    try:
        res = drive_command(target, args.action, timeout=args.timeout)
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


def add_subparser(subparsers: Any) -> None:
    """Register ``immhil drive``."""
    p = add_command(
        subparsers,
        "drive",
        help="read or step the drive's CiA 402 state machine (enable, disable, fault reset)",
        description="Read the drive's state (statusword 0x6041) or step its CiA 402 state "
        "machine by SDO: enable (fault reset if needed, shutdown, switch on, enable "
        "operation), disable (disable operation, shutdown: power stage off), fault-reset.",
        epilog="Examples:\n  immhil drive state --bus local\n  immhil drive enable --bus local",
    )
    p.add_argument("action", choices=("state", "enable", "disable", "fault-reset"))
    add_target_arguments(p)
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the drive")
    add_json_argument(p)
    p.set_defaults(func=cmd_drive)
