"""Shared pytest fixtures (bus fixtures only; other modules add their own)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest
from emuspy import inverter, master, start_inverter  # noqa: F401 (fixtures, tests/emuspy.py)

from immhil.bus.unixcan import UnixCanBus


@pytest.fixture
def unix_channel(tmp_path_factory: pytest.TempPathFactory) -> str:
    """A fresh ``immhil_unix`` channel directory (a path, so it contains "/").

    ``tmp_path_factory`` keeps the path short: AF_UNIX socket paths are limited to 107 bytes
    and ``tmp_path`` embeds the (long) test name.
    """
    return str(tmp_path_factory.mktemp("can"))


@pytest.fixture
def unix_bus_factory(unix_channel: str) -> Iterator[Callable[..., UnixCanBus]]:
    """Open ``UnixCanBus`` instances on :func:`unix_channel`; all are shut down afterwards."""
    buses: list[UnixCanBus] = []

    def make(**kwargs: Any) -> UnixCanBus:
        bus = UnixCanBus(kwargs.pop("channel", unix_channel), **kwargs)
        buses.append(bus)
        return bus

    yield make
    for bus in buses:
        bus.shutdown()


# -- the default machine, mold and frame codec of the tests against the fake inverter --------


@pytest.fixture(scope="module")
def machine() -> Any:
    """The ``default`` machine (a test module may define its own)."""
    from immhil.config import load_machine

    return load_machine("default")


@pytest.fixture(scope="module")
def mold() -> Any:
    """The ``plate`` mold."""
    from immhil.config import load_mold

    return load_mold("plate")


@pytest.fixture(scope="module")
def codec(machine: Any) -> Any:
    """The frame codec of the shipped device descriptions for :func:`machine`."""
    from immhil.bus.codec import FrameCodec

    return FrameCodec.from_devices(rated_torque_Nm=machine.drive.tau_max)
