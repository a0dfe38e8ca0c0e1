"""``immhil fake-inverter``: the emulated drive and sensor interface as a CANopen process.

Only the command-line wiring: the options are :func:`immhil.emulator.fake_inverter.add_arguments`
(shared with ``python -m immhil.emulator.fake_inverter``), the process is
:func:`immhil.emulator.fake_inverter.run_fake_inverter` (docs/design.md sections 1 and 5).
"""

from __future__ import annotations

import argparse
from typing import Any

from immhil.cli.common import Out, add_command


def cmd_fake_inverter(args: argparse.Namespace, out: Out) -> int:
    """The fake inverter process (:mod:`immhil.emulator.fake_inverter`)."""
    from immhil.emulator.fake_inverter import run_fake_inverter

    return int(run_fake_inverter(args, out) or 0)


def add_subparser(subparsers: Any) -> None:
    """Register ``immhil fake-inverter`` (no ``--json``: it runs until a signal)."""
    from immhil.emulator.fake_inverter import add_arguments

    p = add_command(
        subparsers,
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
    )
    add_arguments(p)
    p.set_defaults(func=cmd_fake_inverter)
