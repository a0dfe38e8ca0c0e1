"""The bus layer: transports, device descriptions and the frame codec.

Submodules
----------
unixcan
    ``immhil_unix``: a python-can interface over AF_UNIX datagram sockets (the default
    transport of tests and demo).
codec
    :class:`~immhil.bus.codec.FrameCodec`: SI values <-> CANopen PDO bytes, compiled from the
    EDS files in ``devices/``.
busconfig
    Bus YAML files (``configs/bus/*.yaml``): :func:`~immhil.bus.busconfig.load_bus`,
    :func:`~immhil.bus.busconfig.open_bus`.

The names below are imported lazily, so that loading the ``immhil_unix`` interface through
python-can's entry point does not import canopen or cantools.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["BusConfig", "FrameCodec", "UnixCanBus", "load_bus", "open_bus", "vcan_available"]

_LAZY = {
    "BusConfig": "immhil.bus.busconfig",
    "load_bus": "immhil.bus.busconfig",
    "open_bus": "immhil.bus.busconfig",
    "vcan_available": "immhil.bus.busconfig",
    "FrameCodec": "immhil.bus.codec",
    "UnixCanBus": "immhil.bus.unixcan",
}


def __getattr__(name: str) -> Any:
    """Import the public names of the submodules on first use (PEP 562)."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
