"""``immhil devices dbc``: the DBC of any EDS set (docs/design.md section 5).

The shipped ``devices/immhil.dbc`` is this command's output for immhil's own drive and sensor
at nodes 1 and 2 (``tests/bus/test_devices.py`` regenerates and compares it).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from immhil.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    Out,
    add_actions,
    add_command,
    add_json_argument,
)


def cmd_devices_dbc(args: argparse.Namespace, out: Out) -> int:
    """Write the DBC of the EDS set (or, with ``--check``, compare a DBC file with it)."""
    import cantools

    from immhil.bus.dbc import build_database, compare_databases, dbc_text, load_devices
    from immhil.errors import ConfigError

    devices = load_devices(args.eds)
    db = build_database(devices)
    text = dbc_text(db)
    path = Path(args.out)
    names = ", ".join(f"{d.path} (node {d.node_id})" for d in devices)
    result: dict[str, Any] = {"file": str(path), "messages": len(db.messages), "eds": names}
    if args.check:
        if not path.is_file():
            raise ConfigError("no such DBC file to check", file=str(path))
        try:
            other = cantools.database.load_file(str(path))
        except Exception as err:  # cantools raises its own parse errors
            raise ConfigError(f"cannot read the DBC: {err}", file=str(path)) from err
        if not isinstance(other, cantools.database.can.Database):
            raise ConfigError("not a CAN database", file=str(path))
        diffs = compare_databases(db, other)
        same = not diffs and path.read_text(encoding="utf-8") == text
        for line in diffs:
            out.text(f"  {line}")
        out.text(
            f"{path} {'agrees with' if same else 'differs from'} the DBC of {names}"
            + ("" if same else f": write it with immhil devices dbc ... -o {path}")
        )
        out.result(result | {"ok": same, "differences": diffs})
        return EXIT_OK if same else EXIT_FAILED
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    out.text(f"wrote {path}: {len(db.messages)} messages of {names}")
    out.result(result | {"ok": True})
    return EXIT_OK


def add_subparser(subparsers: Any) -> None:
    """Register ``immhil devices dbc``."""
    p = add_command(
        subparsers,
        "devices",
        help="device descriptions: the DBC of an EDS set",
        description="Tools for the device descriptions (EDS files) of a bus.",
        epilog="Example:\n  immhil devices dbc devices/vendor/drive.eds:5 "
        "devices/vendor/sensor.eds:6 -o vendor.dbc",
    )
    p_dbc = add_command(
        add_actions(p, "devices_command"),
        "dbc",
        help="write the DBC of EDS files at their node ids (for cantools, log viewers)",
        description="Write the DBC of a set of EDS files at their node ids: the SYNC, every "
        "enabled PDO with one signal per mapped object (scale, unit and comment from the units "
        "file beside the EDS), and each node's EMCY and heartbeat. The shipped "
        "devices/immhil.dbc is its output for devices/drive.eds:1 devices/sensor.eds:2. "
        "--check compares an existing DBC file instead (exit status 1 if it differs).",
        epilog="Examples:\n  immhil devices dbc devices/drive.eds:1 devices/sensor.eds:2 "
        "-o devices/immhil.dbc\n  immhil devices dbc my/drive.eds:5 my/sensor.eds:6 -o my.dbc"
        "\n  immhil devices dbc --check -o devices/immhil.dbc",
    )
    p_dbc.add_argument(
        "eds", nargs="*", metavar="EDS[:NODE]",
        help="EDS files with their node ids (drive.eds and sensor.eds default to 1 and 2; "
        "none: immhil's own drive and sensor)",
    )  # fmt: skip
    p_dbc.add_argument("-o", "--out", required=True, metavar="FILE", help="the DBC file")
    p_dbc.add_argument("--check", action="store_true", help="do not write: exit 1 if FILE differs")
    add_json_argument(p_dbc)
    p_dbc.set_defaults(func=cmd_devices_dbc)
