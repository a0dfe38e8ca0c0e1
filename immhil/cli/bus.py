"""``immhil log`` and ``immhil bus check``: the bus itself (docs/design.md sections 3 and 5)."""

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
    add_target_arguments,
    stop_on_signals,
    target_of,
)


def _frame_line(db: Any, msg: Any) -> str:
    """One received frame, decoded by the DBC ``db`` where it knows the id, else as hex."""
    if msg.is_error_frame:
        from immhil.bus.errframes import is_rx_overrun

        what = "receiver overrun" if is_rx_overrun(msg) else f"class 0x{msg.arbitration_id:03X}"
        return f"{msg.timestamp:.6f} error frame ({what}) {bytes(msg.data or b'').hex()}"
    try:
        dec = db.decode_message(msg.arbitration_id, msg.data)
        return f"{msg.timestamp:.6f} 0x{msg.arbitration_id:03X} {dec}"
    except (KeyError, ValueError):
        return f"{msg.timestamp:.6f} 0x{msg.arbitration_id:03X} {bytes(msg.data).hex()}"


def _list_channels(cfg: Any, out: Out) -> int:
    """``immhil log --list``: the live channels of the configured interface."""
    import can

    found = can.detect_available_configs(interfaces=[cfg.interface])
    channels = [c.get("channel") for c in found]
    if channels:
        out.text(f"live channels of {cfg.interface}:")
        for ch in channels:
            out.text(f"  {ch}")
    else:
        out.text(f"no live channels of {cfg.interface} (nobody is on any channel yet)")
    out.result({"interface": cfg.interface, "channels": channels})
    return EXIT_OK


def _warn_if_alone(cfg: Any, bus: Any, channel: Any, out: Out) -> None:
    """A one-line warning on stderr when nobody else is on an ``immhil_unix`` channel (the
    sockets the next frame goes to; other interfaces cannot tell)."""
    if cfg.interface != "immhil_unix":
        return
    peers = getattr(bus, "peers", None)
    if peers is not None and len(peers) == 0:
        print(
            f"immhil log: warning: nobody is on channel {channel} yet (no other live socket); "
            "recording anyway, frames appear when a node starts",
            file=out.stderr,
        )


def _summary(n: int, errors: int, overruns: int, lost: object, file: str) -> str:
    """``logged N frames (M error frames: receiver overrun) to FILE``."""
    if not errors:
        return f"logged {n} frames to {file}"
    if overruns == errors:
        what = "receiver overrun"
    else:
        what = f"{overruns} receiver overrun, {errors - overruns} other bus errors"
    lost_txt = f", {lost} frames lost" if isinstance(lost, int) and lost > 0 else ""
    return f"logged {n} frames ({errors} error frames: {what}{lost_txt}) to {file}"


def _decoder(target: Any, out: Out) -> Any:
    """The DBC database of the target's EDS files at its node ids, with the PDO mapping a
    bring-up writes (immhil's frames, :func:`~immhil.gateway.bringup.gateway_codec`) if the
    drive can carry them, else its EDS default mapping."""
    from immhil.bus.dbc import build_database
    from immhil.bus.eds import load_device
    from immhil.gateway.bringup import FRAME_PDOS, gateway_codec, missing_objects

    devices = [load_device(target.eds(name), node) for name, node in target.nodes.items()]
    pdos = {}
    how = "their EDS default mapping (not a drive immhil runs)"
    args = (target.devices_dir, target.drive_node, target.sensor_node)
    if not missing_objects(*args):
        codec = gateway_codec(*args)
        pdos = {
            (device, name): pdo
            for frame, device, name in FRAME_PDOS
            if (pdo := codec.layouts[frame].pdo) is not None
        }
        how = "the mapping a bring-up writes"
    out.text(
        f"decoding with {target.eds('drive')} (node {target.drive_node}) and "
        f"{target.eds('sensor')} (node {target.sensor_node}), {how}"
    )
    return build_database(devices, pdos)


def cmd_log(args: argparse.Namespace, out: Out) -> int:
    """Record a bus like candump into a python-can log file, optionally printing decoded."""
    import time as _time

    import can

    from immhil.bus.busconfig import load_bus, open_bus
    from immhil.bus.errframes import is_rx_overrun
    from immhil.errors import ConfigError

    cfg = load_bus(args.bus)
    if args.list:
        return _list_channels(cfg, out)
    if not args.file:
        raise ConfigError("give the output log file (e.g. bus.log), or --list")
    kw = {"channel": args.channel} if args.channel else {}
    db = _decoder(target_of(args), out) if args.decode else None
    # the handlers cover everything from the open to the summary: a signal at any point ends
    # the recording with the file complete and the summary printed
    with stop_on_signals() as stop:
        bus = open_bus(cfg, **kw)
        _warn_if_alone(cfg, bus, args.channel or cfg.channel, out)
        n = errors = overruns = 0
        lost = None
        try:
            writer = can.Logger(args.file)
        except BaseException:
            bus.shutdown()
            raise
        t_end = _time.monotonic() + args.duration if args.duration else None
        try:
            while not stop.is_set() and (t_end is None or _time.monotonic() < t_end):
                msg = bus.recv(0.1)
                if msg is None:
                    continue
                writer.on_message_received(msg)
                n += 1
                if msg.is_error_frame:
                    errors += 1
                    overruns += is_rx_overrun(msg)
                if db is not None:
                    out.text(_frame_line(db, msg))
        finally:
            writer.stop()
            lost = getattr(bus, "rx_lost", None)
            bus.shutdown()
        out.text(_summary(n, errors, overruns, lost, args.file))
        result = {"frames": n, "error_frames": errors, "overruns": overruns, "file": args.file}
        if isinstance(lost, int):
            result["rx_lost"] = lost
        out.result(result)
        return EXIT_OK


def cmd_bus_check(args: argparse.Namespace, out: Out) -> int:
    """Which nodes answer, who they are, errors, PDO mapping against the EDS, bus load."""
    from immhil.commissioning.checks import FAIL, bus_check

    target = target_of(args)
    items = bus_check(target, timeout=args.timeout)
    out.text(
        f"{target.where()}, interface {target.bus.interface}; EDS {target.eds('drive')} and "
        f"{target.eds('sensor')}"
    )
    for it in items:
        out.text(f"  [{it.verdict.upper():>4}] {it.node:<7} {it.item:<15} {it.detail}")
    failed = [it for it in items if it.verdict == FAIL]
    out.text("verdict: " + ("FAIL" if failed else "OK"))
    out.result({"items": [it.__dict__ for it in items], "ok": not failed})
    return EXIT_FAILED if failed else EXIT_OK


def add_subparser(subparsers: Any) -> None:
    """Register ``immhil log`` and ``immhil bus check``."""
    p_log = add_command(
        subparsers,
        "log",
        help="record a bus like candump (optionally decoded with the DBC)",
        description="Record every frame on a bus into a python-can log file (.log candump "
        "format, .asc or .blf by extension) until Ctrl-C or --duration. A receiver that "
        "falls behind gets an error frame (controller overrun): it is logged and counted in "
        "the summary. On the socket transport a warning says when nobody else is on the "
        "channel yet (it records anyway: a listener may start first). --list prints the "
        "live channels of the bus config's interface.",
        epilog="Example:\n  immhil log --bus local --decode --duration 5 bus.log\n"
        "  immhil log --bus local --list\n"
        "Exit status: 0 when --duration ends or SIGINT/SIGTERM stop the recording (it is "
        "complete up to then), 2 usage or config error, 4 bus not reachable.",
    )
    p_log.add_argument("file", nargs="?", help="output log file (.log, .asc, .blf)")
    p_log.add_argument(
        "--list",
        action="store_true",
        help="print the live channels of the configured interface and exit",
    )
    add_target_arguments(p_log)
    p_log.add_argument(
        "--decode", action="store_true",
        help="print frames decoded by the DBC of the target's EDS files at its node ids "
        "(immhil devices dbc), with the PDO mapping a bring-up writes",
    )  # fmt: skip
    p_log.add_argument("--duration", type=float, default=None, help="stop after seconds")
    add_json_argument(p_log)
    p_log.set_defaults(func=cmd_log)

    p_bus = add_command(
        subparsers,
        "bus",
        help="commissioning checks of the nodes on a bus",
        description="Check the drive and the sensor interface on a bus.",
        epilog="Example:\n  immhil bus check --bus local --timeout 5",
    )
    p_bc = add_command(
        add_actions(p_bus, "bus_command"),
        "check",
        help="which nodes answer, identity, errors, PDO mapping vs EDS, bus load",
        description="Wait for each node's boot-up or heartbeat, read identity (0x1018), "
        "device type (0x1000) and error register (0x1001) by SDO, compare the PDO mapping "
        "with the EDS, and compute the bus load of the 1 kHz cyclic frames. Exit status 1 if "
        "any item fails.",
        epilog="Example:\n  immhil bus check --bus local",
    )
    add_target_arguments(p_bc)
    p_bc.add_argument("--timeout", type=float, default=2.0, help="seconds to wait per node")
    add_json_argument(p_bc)
    p_bc.set_defaults(func=cmd_bus_check)
