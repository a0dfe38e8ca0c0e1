"""``immhil sensors check``: the sensors at rest (docs/design.md section 5)."""

from __future__ import annotations

import argparse
from typing import Any

from immhil.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    Out,
    add_actions,
    add_command,
    add_json_argument,
    add_machine_argument,
    add_target_arguments,
    target_of,
)


def cmd_sensors_check(args: argparse.Namespace, out: Out) -> int:
    """Sample the sensors at rest and grade them against the machine YAML."""
    from immhil.commissioning.checks import FAIL, sensor_check
    from immhil.config import load_machine
    from immhil.units import MM

    target = target_of(args)
    machine = load_machine(args.machine)
    res = sensor_check(
        target,
        machine,
        duration=args.duration,
        x_expected=None if args.x_expected_mm is None else args.x_expected_mm * MM,
        timeout=args.timeout,
    )
    out.text(
        f"sensors at rest on {target.where()}, machine '{machine.name}', "
        f"{res['stats'].get('syncs', 0)} SYNCs; drive node {target.drive_node} "
        f"({target.eds('drive')}), sensor node {target.sensor_node} ({target.eds('sensor')})"
    )
    for it in res["items"]:
        out.text(f"  [{it.verdict.upper():>4}] {it.node:<7} {it.item:<17} {it.detail}")
    failed = [it for it in res["items"] if it.verdict == FAIL]
    out.text("verdict: " + ("FAIL" if failed else "OK"))
    out.result(
        {"items": [it.__dict__ for it in res["items"]], "stats": res["stats"], "ok": not failed}
    )
    return EXIT_FAILED if failed else EXIT_OK


def add_subparser(subparsers: Any) -> None:
    """Register ``immhil sensors check``."""
    p_sen = add_command(
        subparsers,
        "sensors",
        help="commissioning checks of the sensors at rest",
        description="Check the sensor interface's signals with the machine at rest.",
        epilog="Example:\n  immhil sensors check --bus local --machine default",
    )
    p = add_command(
        add_actions(p_sen, "sensors_command"),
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
    )
    add_target_arguments(p)
    add_machine_argument(p)
    p.add_argument("--duration", type=float, default=1.0, help="seconds of SYNC")
    p.add_argument(
        "--x-expected-mm", type=float, default=None, help="where the screw is known to be"
    )
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait per node")
    add_json_argument(p)
    p.set_defaults(func=cmd_sensors_check)
