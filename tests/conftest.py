"""Shared pytest fixtures (bus fixtures only; other modules add their own)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest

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
