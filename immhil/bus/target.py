"""Where the drive is: the bus, its channel, the device descriptions and the node ids.

:class:`Target` is the one options object of every command that talks to a drive (``run``,
``identify``, ``bus check``, ``drive``, ``params``, ``sensors``, ``log``, ``fake-inverter``,
the soak and the loop benchmark). Every command fills it from one argument group (``--bus``,
``--channel``, ``--devices``, ``--drive-node``, ``--sensor-node``: :func:`add_target_arguments`
and :func:`target_of`, here so that the fake inverter's command line below the CLI uses the
same), the tools and tests build it in code.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from immhil.bus.busconfig import BusConfig, open_bus
from immhil.errors import ConfigError

__all__ = ["DEVICE_NAMES", "Target", "add_target_arguments", "device_options", "target_of"]

DEVICE_NAMES = ("drive", "sensor")
"""The two nodes of a target, by the names of their EDS files (``drive.eds``, ``sensor.eds``)."""


@dataclass(frozen=True)
class Target:
    """A drive and its sensor interface on a bus.

    Attributes
    ----------
    bus
        The bus configuration (``configs/bus/*.yaml``).
    channel
        Override of the bus file's channel (tests and the demo use a private one); None: the
        file's.
    devices_dir
        Directory of the target's ``drive.eds`` and ``sensor.eds``; None: immhil's own
        ``devices/`` (the fake inverter's).
    drive_node, sensor_node
        CANopen node ids, 1..127, different.

    Raises
    ------
    ConfigError
        A node id outside 1..127, or both the same.
    """

    bus: BusConfig
    channel: str | None = None
    devices_dir: Path | None = None
    drive_node: int = 1
    sensor_node: int = 2

    def __post_init__(self) -> None:
        for key, node in (("drive_node", self.drive_node), ("sensor_node", self.sensor_node)):
            if not isinstance(node, int) or not 1 <= node <= 127:
                raise ConfigError("a CANopen node id is 1..127", key=key, value=node)
        if self.drive_node == self.sensor_node:
            raise ConfigError(
                "the drive and the sensor interface need different node ids",
                key="sensor_node",
                value=self.sensor_node,
            )

    @property
    def nodes(self) -> dict[str, int]:
        """``{"drive": drive_node, "sensor": sensor_node}``."""
        return {"drive": self.drive_node, "sensor": self.sensor_node}

    @property
    def channel_name(self) -> str:
        """The channel the buses open: the override, else the bus file's."""
        return str(self.channel if self.channel is not None else self.bus.channel)

    def where(self) -> str:
        """``bus 'local' (channel immhil0)``, for messages."""
        return f"bus '{self.bus.name}' (channel {self.channel_name})"

    def eds(self, name: str) -> Path:
        """The EDS file of node ``name`` (``"drive"`` or ``"sensor"``)."""
        from immhil.bus.eds import default_devices_dir

        if name not in DEVICE_NAMES:
            raise ConfigError("no such node of a target", key="node", value=name)
        root = self.devices_dir if self.devices_dir is not None else default_devices_dir()
        return Path(root) / f"{name}.eds"

    def open(self, **overrides: Any) -> can.BusABC:
        """A python-can bus on the target's channel (:func:`~immhil.bus.busconfig.open_bus`)."""
        if self.channel is not None:
            overrides.setdefault("channel", self.channel)
        return open_bus(self.bus, **overrides)


BUS_HELP = "bus config: a name under configs/bus/ (local, vcan, virtual) or a YAML path"
CHANNEL_HELP = "override the bus file's channel (e.g. a private directory of the socket transport)"


def _node_id(value: str) -> int:
    """argparse type of ``--drive-node`` / ``--sensor-node``: a CANopen node id 1..127."""
    try:
        node = int(value, 0)
    except ValueError:
        node = 0
    if not 1 <= node <= 127:
        raise argparse.ArgumentTypeError(f"{value!r} is not a CANopen node id (1..127)")
    return node


def add_target_arguments(
    p: argparse.ArgumentParser,
    *,
    devices_help: str | None = None,
    bus_default: str | None = "local",
    bus_help: str = BUS_HELP,
) -> argparse._ArgumentGroup:
    """The one argument group of every command that talks to a drive (and of the fake
    inverter, which is one): ``--bus``, ``--channel``, ``--devices DIR``, ``--drive-node N``,
    ``--sensor-node N`` (:func:`target_of` makes the :class:`Target` of them). A tool that
    runs on several buses (``tools/bench_loop.py``) gives its own ``bus_default`` and
    ``bus_help``."""
    g = p.add_argument_group(
        "bus and drive", "where the drive is: the bus, its channel, its EDS files, its node ids"
    )
    g.add_argument("--bus", default=bus_default, help=bus_help)
    g.add_argument("--channel", default=None, help=CHANNEL_HELP)
    g.add_argument(
        "--devices",
        default=None,
        metavar="DIR",
        help=devices_help
        or "directory with the drive's drive.eds and sensor.eds (a shipped name such as "
        "'vendor', or a path; default: immhil's own devices/); the bring-up writes immhil's "
        "PDO mapping adapted to them (objects the drive lacks, such as the SYNC counter echo "
        "0x2010, are left out), e.g. --devices vendor --drive-node 5",
    )
    g.add_argument(
        "--drive-node", type=_node_id, default=1, metavar="N",
        help="CANopen node id of the drive, 1..127",
    )  # fmt: skip
    g.add_argument(
        "--sensor-node", type=_node_id, default=2, metavar="N",
        help="CANopen node id of the sensor interface, 1..127",
    )  # fmt: skip
    return g


def target_of(
    args: argparse.Namespace, *, bus: str | None = None, channel: str | None = None
) -> Target:
    """The :class:`Target` of :func:`add_target_arguments`; ``bus`` and ``channel`` replace
    the options' (a tool that starts its own fake inverter on a private channel).

    Raises
    ------
    ConfigError
        A bus file or a device directory that does not load, or equal node ids.
    """
    from immhil.bus.busconfig import load_bus
    from immhil.bus.eds import resolve_devices_dir

    return Target(
        load_bus(bus if bus is not None else args.bus),
        channel=channel if channel is not None else args.channel,
        devices_dir=resolve_devices_dir(args.devices) if args.devices else None,
        drive_node=args.drive_node,
        sensor_node=args.sensor_node,
    )


def device_options(args: argparse.Namespace) -> list[str]:
    """The ``--devices``, ``--drive-node``, ``--sensor-node`` of :func:`add_target_arguments`
    as options of a fake inverter that a tool starts for the same target."""
    out = ["--drive-node", str(args.drive_node), "--sensor-node", str(args.sensor_node)]
    return (["--devices", str(args.devices)] if args.devices else []) + out
