"""Bus configuration files (``configs/bus/*.yaml``) and opening a python-can bus from them.

A bus file names a python-can interface and channel::

    name: local
    interface: immhil_unix      # python-can interface name (entry points included)
    channel: immhil0
    bitrate: 1000000            # bit/s; ignored by transports without bit timing
    options: {}                 # optional: further python-can keyword arguments
    allow_remote: false         # optional: accept a network endpoint that is not loopback

``configs/bus/local.yaml`` (the AF_UNIX socket transport, :mod:`immhil.bus.unixcan`) is the
default; ``vcan.yaml`` is SocketCAN on ``vcan0``; ``virtual.yaml`` is python-can's in-process
virtual bus, for unit tests only.

Network endpoints are local by default: an interface or option that opens IP sockets
(``udp_multicast``; ``socketcand`` and any ``host``/``address``/``url`` option; a pyserial
``socket://`` or ``rfc2217://`` URL, or a ``tcp://``/``ws://`` URL as the channel) must name a
loopback host (``localhost``, ``127.0.0.1``, ``::1``) unless the file says
``allow_remote: true``. ``udp_multicast`` always reaches the network and so always needs it.
Host names are not resolved (:mod:`immhil.endpoints`).
"""

from __future__ import annotations

import errno
import logging
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import can

from immhil.config import read_yaml, resolve_config
from immhil.endpoints import address_host, is_loopback_host
from immhil.errors import BusError, ConfigError

__all__ = ["BusConfig", "load_bus", "open_bus", "vcan_available"]

logger = logging.getLogger(__name__)

_REQUIRED = ("name", "interface", "channel", "bitrate")
_OPTIONAL = ("options", "allow_remote")
_ALWAYS_REMOTE = frozenset({"udp_multicast"})  # IP multicast: leaves the host by design
_HOST_OPTIONS = ("host", "address", "ip", "url", "server")
_NET_SCHEMES = frozenset({"socket", "rfc2217", "tcp", "udp", "ws", "wss", "http", "https"})
_RESERVED_OPTIONS = frozenset({"interface", "channel", "bitrate", "bustype"})

_VCAN_HINT = (
    "sudo modprobe vcan && sudo ip link add dev {ch} type vcan && sudo ip link set up {ch}"
)


@dataclass(frozen=True)
class BusConfig:
    """A validated bus configuration.

    Attributes
    ----------
    name
        Name of the configuration (``"local"``).
    interface
        python-can interface name (``"immhil_unix"``, ``"socketcan"``, ``"virtual"``, ...).
    channel
        python-can channel (``"immhil0"``, ``"vcan0"``); interfaces with numbered channels
        may take an int.
    bitrate
        Nominal bit rate, bit/s.
    options
        Further python-can keyword arguments (read-only mapping).
    source
        The file the configuration came from, None if built in code.
    allow_remote
        Accept network endpoints that are not loopback (see the module docstring).

    Raises
    ------
    ConfigError
        On construction, for a value of the wrong type or an impossible value.
    """

    name: str
    interface: str
    channel: str | int
    bitrate: int
    options: Mapping[str, Any] = field(default_factory=dict, hash=False)
    source: Path | None = None
    allow_remote: bool = False

    def __post_init__(self) -> None:
        file = str(self.source) if self.source is not None else None
        for key in ("name", "interface"):
            value = getattr(self, key)
            if not isinstance(value, str) or not value.strip():
                raise ConfigError("must be a non-empty string", file=file, key=key, value=value)
        if isinstance(self.channel, bool) or not isinstance(self.channel, (str, int)):
            raise ConfigError(
                "must be a string or an int", file=file, key="channel", value=self.channel
            )
        if isinstance(self.channel, str) and not self.channel:
            raise ConfigError("must not be empty", file=file, key="channel", value=self.channel)
        if isinstance(self.bitrate, bool) or not isinstance(self.bitrate, int):
            raise ConfigError(
                "must be an integer (bit/s)", file=file, key="bitrate", value=self.bitrate
            )
        if not 1_000 <= self.bitrate <= 10_000_000:
            raise ConfigError(
                "must be between 1000 and 10000000 bit/s",
                file=file,
                key="bitrate",
                value=self.bitrate,
            )
        if not isinstance(self.options, Mapping):
            raise ConfigError("must be a mapping", file=file, key="options", value=self.options)
        for key in self.options:
            if not isinstance(key, str):
                raise ConfigError(
                    "option names must be strings", file=file, key="options", value=key
                )
            if key in _RESERVED_OPTIONS:
                raise ConfigError(
                    f"set {key!r} at the top level, not under options",
                    file=file,
                    key=f"options.{key}",
                    value=self.options[key],
                )
        from can.interfaces import VALID_INTERFACES

        if self.interface not in VALID_INTERFACES:
            raise ConfigError(
                f"unknown python-can interface; known: {', '.join(sorted(VALID_INTERFACES))}",
                file=file,
                key="interface",
                value=self.interface,
            )
        if not isinstance(self.allow_remote, bool):
            raise ConfigError(
                "must be true or false", file=file, key="allow_remote", value=self.allow_remote
            )
        if not self.allow_remote:
            for key, endpoint in self.remote_endpoints():
                raise ConfigError(
                    f"{endpoint} is not a local endpoint; only loopback hosts (localhost, "
                    "127.0.0.1, ::1) are accepted unless the bus file says 'allow_remote: true'",
                    file=file,
                    key=key,
                )
        object.__setattr__(self, "options", MappingProxyType(dict(self.options)))

    def remote_endpoints(self) -> list[tuple[str, str]]:
        """The network endpoints of this configuration that are not loopback.

        Returns ``(key, description)`` pairs; empty for a local bus.
        """
        found: list[tuple[str, str]] = []
        if self.interface in _ALWAYS_REMOTE:
            found.append(
                ("interface", f"interface {self.interface!r} (IP multicast on the network)")
            )
        if isinstance(self.channel, str) and "://" in self.channel:
            scheme, host = address_host(self.channel)
            if scheme in _NET_SCHEMES and not is_loopback_host(host):
                found.append(("channel", f"channel {self.channel!r}"))
        for key in _HOST_OPTIONS:
            value = self.options.get(key)
            if value is None:
                continue
            host = address_host(value)[1] if isinstance(value, str) else ""
            if not is_loopback_host(host):
                found.append((f"options.{key}", f"{key} {value!r}"))
        return found

    def bus_kwargs(self, **overrides: Any) -> dict[str, Any]:
        """The keyword arguments for :func:`can.Bus`, with ``overrides`` applied last."""
        kwargs: dict[str, Any] = {
            "interface": self.interface,
            "channel": self.channel,
            "bitrate": self.bitrate,
            **self.options,
        }
        kwargs.update(overrides)
        return kwargs


def load_bus(name_or_path: str | Path) -> BusConfig:
    """Load a bus configuration by file path or by name.

    Parameters
    ----------
    name_or_path
        A YAML file, or a name looked up by :func:`immhil.config.resolve_config` (kind
        ``"bus"``): ``./configs/bus/<name>.yaml``, then the bus files shipped with immhil.

    Returns
    -------
    BusConfig

    Raises
    ------
    ConfigError
        If the file is not found or not valid YAML, or on an unknown key, a missing key or a
        wrong value (the error names file, key and value).
    """
    path = resolve_config("bus", name_or_path)
    file = str(path)
    raw = read_yaml(path)  # the one bounded reading of a config file
    if not isinstance(raw, dict):
        kind = "null (empty file)" if raw is None else type(raw).__name__
        raise ConfigError(
            f"a bus config must be a mapping of keys to values, got {kind}", file=file
        )
    for key in raw:
        if key not in _REQUIRED and key not in _OPTIONAL:
            raise ConfigError(
                f"unknown key (allowed: {', '.join(_REQUIRED + _OPTIONAL)})",
                file=file,
                key=str(key),
                value=raw[key],
            )
    for key in _REQUIRED:
        if key not in raw:
            raise ConfigError("missing key", file=file, key=key)
    options = raw.get("options")
    if options is None:
        options = {}
    return BusConfig(
        name=raw["name"],
        interface=raw["interface"],
        channel=raw["channel"],
        bitrate=raw["bitrate"],
        options=options,
        source=path,
        allow_remote=raw.get("allow_remote", False),
    )


def _hint(cfg: BusConfig, err: BaseException) -> str:
    """A sentence telling the user how to fix a failed bus open."""
    code = getattr(err, "errno", None)
    if code is None and isinstance(err.__cause__, OSError):
        code = err.__cause__.errno
    if cfg.interface == "socketcan":
        ch = cfg.channel
        if code == errno.ENODEV:
            return f"{ch} does not exist: " + _VCAN_HINT.format(ch=ch)
        if code == errno.ENETDOWN:
            return f"{ch} is down: sudo ip link set up {ch}"
        if code == errno.EAFNOSUPPORT:
            return (
                "this kernel has no SocketCAN (AF_CAN): sudo modprobe can_raw vcan, or use the "
                "socket transport (--bus local)"
            )
        if not sys.platform.startswith("linux"):
            return "SocketCAN exists on Linux only: use the socket transport (--bus local)"
    if isinstance(err, can.CanInterfaceNotImplementedError):
        return f"python-can cannot load interface {cfg.interface!r} here"
    return "check the bus config"


def open_bus(cfg: BusConfig, **overrides: Any) -> can.BusABC:
    """Open the python-can bus a configuration describes.

    Parameters
    ----------
    cfg
        The configuration.
    **overrides
        python-can keyword arguments that replace the configured ones (``channel=...``,
        ``receive_own_messages=True``, ...).

    Returns
    -------
    can.BusABC
        The open bus; the caller shuts it down.

    Raises
    ------
    BusError
        If python-can cannot open the bus; the message says what to do.
    ConfigError
        If an override names a network endpoint that is not loopback and the configuration
        does not say ``allow_remote``.
    """
    if "channel" in overrides or any(k in overrides for k in _HOST_OPTIONS):
        BusConfig(  # the same endpoint check as the file's (raises ConfigError)
            name=cfg.name,
            interface=cfg.interface,
            channel=overrides.get("channel", cfg.channel),
            bitrate=cfg.bitrate,
            options={**cfg.options, **{k: overrides[k] for k in _HOST_OPTIONS if k in overrides}},
            source=cfg.source,
            allow_remote=cfg.allow_remote,
        )
    kwargs = cfg.bus_kwargs(**overrides)
    try:
        bus = can.Bus(ignore_config=True, **kwargs)
    except BusError:
        raise
    except (can.CanError, OSError, ValueError, TypeError, NotImplementedError) as err:
        where = f"{kwargs['interface']} channel {kwargs.get('channel')!r}"
        source = f" ({cfg.source})" if cfg.source is not None else ""
        raise BusError(f"cannot open {where}{source}: {err}. {_hint(cfg, err)}") from err
    logger.debug("opened %s", bus.channel_info)
    return bus


def vcan_available(channel: str = "vcan0") -> bool:
    """True if SocketCAN and the interface ``channel`` exist and a bus on it can be opened.

    For test skips: ``pytest.mark.skipif(not vcan_available(), reason=...)``.
    """
    if not sys.platform.startswith("linux"):
        return False
    if not Path("/sys/class/net", channel).exists():
        return False
    try:
        bus = can.Bus(interface="socketcan", channel=channel, ignore_config=True)
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError):
        return False
    bus.shutdown()
    return True
