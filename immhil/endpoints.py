"""Network endpoints: local by default, others only when the user explicitly allows them.

immhil talks to other processes over AF_UNIX sockets (the default bus, local by construction).
The options that can reach a network -- a dask scheduler address (``immhil montecarlo
--scheduler``), a python-can interface that opens IP sockets (``udp_multicast``,
``socketcand``, a pyserial ``socket://`` / ``rfc2217://`` URL as the channel of ``slcan`` or
``serial``) -- accept loopback endpoints only, unless the user says ``--allow-remote`` (CLI) or
``allow_remote: true`` (bus file). Names are never resolved (a lookup could point anywhere, and
the check must not touch the network): ``localhost`` and loopback IP literals are local,
everything else counts as remote.
"""

from __future__ import annotations

import ipaddress
import re

__all__ = ["address_host", "is_loopback_host"]

_SCHEME = re.compile(r"^(?P<scheme>[A-Za-z][A-Za-z0-9+.-]*)://(?P<rest>.*)$")


def is_loopback_host(host: str) -> bool:
    """True for ``localhost`` and loopback IP literals (``127.0.0.0/8``, ``::1``)."""
    host = host.strip().rstrip(".").lower()
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if host == "localhost" or host.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(host.split("%", 1)[0]).is_loopback
    except ValueError:
        return False


def address_host(address: str) -> tuple[str | None, str]:
    """Split ``scheme://host:port/path`` (or ``host:port``) into ``(scheme, host)``.

    The host is ``""`` when the address names none (``tcp://:8786``); IPv6 literals keep their
    brackets off (``tcp://[::1]:8786`` -> ``"::1"``).
    """
    text = address.strip()
    scheme = None
    m = _SCHEME.match(text)
    if m is not None:
        scheme, text = m["scheme"].lower(), m["rest"]
    text = text.split("/", 1)[0].split("?", 1)[0]
    text = text.rsplit("@", 1)[-1]  # user:password@host
    if text.startswith("["):
        return scheme, text[1:].split("]", 1)[0]
    if text.count(":") > 1:  # a bare IPv6 literal without port
        return scheme, text
    return scheme, text.split(":", 1)[0]
