"""Network-facing options are local by default and refuse others unless explicitly allowed.

Validation only: nothing here opens a network socket.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pytest

from immhil.bus.busconfig import BusConfig, load_bus, open_bus
from immhil.cli.montecarlo import add_subparser, cmd_montecarlo
from immhil.endpoints import address_host, is_loopback_host
from immhil.errors import ConfigError, ImmHilError
from immhil.experiments.montecarlo import check_scheduler_address, run_montecarlo


@pytest.mark.parametrize(
    "host", ["localhost", "LOCALHOST", "127.0.0.1", "127.1.2.3", "::1", "[::1]", "a.localhost"]
)
def test_loopback_hosts(host: str) -> None:
    assert is_loopback_host(host)


@pytest.mark.parametrize(
    "host", ["", "0.0.0.0", "::", "10.0.0.5", "192.168.1.1", "example.com", "2001:db8::1", "*"]
)
def test_non_loopback_hosts(host: str) -> None:
    assert not is_loopback_host(host)


@pytest.mark.parametrize(
    ("address", "expected"),
    [
        ("tcp://127.0.0.1:8786", ("tcp", "127.0.0.1")),
        ("10.0.0.5:8786", (None, "10.0.0.5")),
        ("tls://[::1]:8786", ("tls", "::1")),
        ("ws://user:pw@host.example:80/path", ("ws", "host.example")),
        ("tcp://:8786", ("tcp", "")),
        ("socket://localhost:5000", ("socket", "localhost")),
    ],
)
def test_address_host(address: str, expected: tuple) -> None:
    assert address_host(address) == expected


# --- montecarlo --scheduler ------------------------------------------------------------------

LOCAL = ["tcp://127.0.0.1:8786", "localhost:8786", "tcp://[::1]:8786", "inproc://x/1"]
REMOTE = [
    "tcp://10.0.0.5:8786",
    "10.0.0.5:8786",
    "tcp://scheduler.example.com:8786",
    "tls://[2001:db8::1]:8786",
    "tcp://0.0.0.0:8786",
    "tcp://:8786",
]


@pytest.mark.parametrize("address", LOCAL)
def test_local_scheduler_is_accepted(address: str) -> None:
    assert check_scheduler_address(address) == address


@pytest.mark.parametrize("address", REMOTE)
def test_remote_scheduler_is_refused(address: str) -> None:
    with pytest.raises(ConfigError) as info:
        check_scheduler_address(address)
    text = str(info.value)
    assert repr(address) in text and "--allow-remote" in text and "\n" not in text
    assert check_scheduler_address(address, allow_remote=True) == address


def test_empty_scheduler_is_refused() -> None:
    with pytest.raises(ConfigError, match="non-empty"):
        check_scheduler_address("  ", allow_remote=True)


def test_run_montecarlo_refuses_before_connecting(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "dask.distributed", None)  # reaching dask would fail
    with pytest.raises(ConfigError, match="allow-remote"):
        run_montecarlo("default", "form-injection", runs=1, scheduler="tcp://10.0.0.5:1")
    # allowed: the check passes and the run gets as far as importing dask
    with pytest.raises(ImmHilError, match="pip install"):
        run_montecarlo(
            "default",
            "form-injection",
            runs=1,
            scheduler="tcp://10.0.0.5:1",
            allow_remote=True,
            progress=False,
        )


class _Out:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def text(self, line: str) -> None:
        self.lines.append(line)

    def result(self, obj: object) -> None:  # pragma: no cover - not reached
        raise AssertionError(obj)


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_subparser(parser.add_subparsers())
    return parser.parse_args(["montecarlo", *argv])


def test_cli_flag(monkeypatch: pytest.MonkeyPatch) -> None:
    assert _args().allow_remote is False
    assert _args("--allow-remote").allow_remote is True
    with pytest.raises(ConfigError, match="10.0.0.5.*--allow-remote"):
        cmd_montecarlo(_args("--runs", "1", "--scheduler", "tcp://10.0.0.5:8786"), _Out())
    monkeypatch.setitem(sys.modules, "dask.distributed", None)
    args = _args("--runs", "1", "--no-progress", "--scheduler", "10.0.0.5:1", "--allow-remote")
    with pytest.raises(ImmHilError, match="pip install"):
        cmd_montecarlo(args, _Out())


# --- bus files -------------------------------------------------------------------------------


def _bus(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "bus.yaml"
    path.write_text("name: t\nbitrate: 1000000\n" + body)
    return path


REMOTE_BUSES = [
    "interface: udp_multicast\nchannel: 239.74.163.2\n",
    "interface: socketcand\nchannel: can0\noptions: {host: 192.168.1.5, port: 29536}\n",
    "interface: slcan\nchannel: socket://10.1.1.1:3333\n",
    "interface: serial\nchannel: rfc2217://serial.example.com:4000\n",
    "interface: socketcand\nchannel: can0\noptions: {host: 0.0.0.0}\n",
]
LOCAL_BUSES = [
    "interface: socketcand\nchannel: can0\noptions: {host: 127.0.0.1, port: 29536}\n",
    "interface: slcan\nchannel: socket://localhost:3333\n",
    "interface: slcan\nchannel: /dev/ttyACM0\n",
    "interface: immhil_unix\nchannel: immhil0\n",
    "interface: socketcan\nchannel: vcan0\n",
]


@pytest.mark.parametrize("body", REMOTE_BUSES)
def test_remote_bus_is_refused_unless_allowed(tmp_path: Path, body: str) -> None:
    path = _bus(tmp_path, body)
    with pytest.raises(ConfigError) as info:
        load_bus(path)
    text = str(info.value)
    assert str(path) in text and "allow_remote: true" in text and "\n" not in text
    cfg = load_bus(_bus(tmp_path, body + "allow_remote: true\n"))
    assert cfg.allow_remote and cfg.remote_endpoints()


@pytest.mark.parametrize("body", LOCAL_BUSES)
def test_local_bus_is_accepted(tmp_path: Path, body: str) -> None:
    cfg = load_bus(_bus(tmp_path, body))
    assert not cfg.allow_remote and cfg.remote_endpoints() == []


@pytest.mark.parametrize("value", ["yes", 1, None, "true"])
def test_allow_remote_must_be_a_bool(tmp_path: Path, value: object) -> None:
    path = _bus(tmp_path, f"interface: virtual\nchannel: x\nallow_remote: {value!r}\n")
    with pytest.raises(ConfigError, match="allow_remote.*true or false"):
        load_bus(path)


def test_shipped_bus_files_are_local() -> None:
    for name in ("local", "vcan", "virtual"):
        assert load_bus(name).remote_endpoints() == []


def test_open_bus_checks_a_channel_override() -> None:
    cfg = BusConfig("t", "slcan", "/dev/ttyACM0", 1_000_000)
    with pytest.raises(ConfigError, match="socket://10.0.0.9:1"):
        open_bus(cfg, channel="socket://10.0.0.9:1")
    cfg = BusConfig("t", "socketcand", "can0", 1_000_000, options={"host": "127.0.0.1"})
    with pytest.raises(ConfigError, match="host '10.0.0.9'"):
        open_bus(cfg, host="10.0.0.9")


# --- the socket transport --------------------------------------------------------------------


def test_unix_channels_are_local_files(monkeypatch: pytest.MonkeyPatch) -> None:
    """AF_UNIX never leaves the host: a name is a directory under the user's base directory
    in the temp dir (no runtime directory set here), anything with "/" is the directory the
    user names (it must be theirs: checked when the bus opens)."""
    import os
    import tempfile

    from immhil.bus.unixcan import UnixCanInitializationError, channel_directory

    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    base = Path(tempfile.gettempdir()) / f"immhil-can-{os.geteuid()}"
    assert channel_directory(load_bus("local").channel) == base / "immhil0"
    assert channel_directory("./here") == Path("./here")
    for bad in ("..", ".", "", "a\0b"):
        with pytest.raises(UnixCanInitializationError):
            channel_directory(bad)
