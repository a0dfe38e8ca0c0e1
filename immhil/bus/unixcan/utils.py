"""The files of an ``immhil_unix`` channel: its directory, published filters, sockets.

Plain functions, as python-can's ``socketcan.utils``: where a channel's directory is and how it
is made, the receive filters a bus publishes for the senders, the unlinking of a bus's files and
the look for live buses on the channels of the default base directory.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import stat
import tempfile
from pathlib import Path

from can.typechecking import AutoDetectedConfig, CanFilters

from immhil.bus.unixcan.constants import (
    BASE_DIRNAME,
    FILTER_SUFFIX,
    RING_SUFFIX,
    SOCKET_SUFFIX,
)
from immhil.bus.unixcan.errors import UnixCanInitializationError

logger = logging.getLogger(__name__)


def channel_directory(channel: str | os.PathLike[str]) -> Path:
    """Return the directory that a channel names.

    Parameters
    ----------
    channel
        A path (anything containing ``"/"``) or a plain name.

    Returns
    -------
    Path
        ``channel`` itself if it contains ``"/"``, else
        ``<tempfile.gettempdir()>/immhil-can/<channel>``.

    Raises
    ------
    UnixCanInitializationError
        For an empty name, ``"."``/``".."`` or a name with a NUL byte.
    """
    if not isinstance(channel, (str, os.PathLike)):
        raise UnixCanInitializationError(
            f"channel must be a name or a directory path, got {channel!r}"
        )
    text = os.fspath(channel)
    if not isinstance(text, str):
        raise UnixCanInitializationError(f"channel must be a str path, got {channel!r}")
    if "\0" in text:
        raise UnixCanInitializationError(f"channel {text!r} contains a NUL byte")
    if "/" in text:
        return Path(text)
    if text in ("", ".", ".."):
        raise UnixCanInitializationError(
            f"channel {text!r} is not a valid name: use a plain name such as 'immhil0' "
            "or a directory path"
        )
    return Path(tempfile.gettempdir()) / BASE_DIRNAME / text


def read_filters(path: str) -> tuple[tuple[int, int, bool | None], ...] | None:
    """A peer's published receive filters, or None (receives everything / unreadable)."""
    try:
        with open(path) as fh:
            rows = json.load(fh)
        return tuple((int(i), int(m), None if e is None else bool(e)) for i, m, e in rows)
    except (OSError, ValueError, TypeError):
        return None


def accepts(flt: tuple[tuple[int, int, bool | None], ...] | None, aid: int, ext: bool) -> bool:
    """Whether published filters let a frame through (None: no filters, everything)."""
    return flt is None or any(
        ((aid ^ fid) & mask) == 0 and (fext is None or fext == ext) for fid, mask, fext in flt
    )


def unlink_ring(stem: str) -> None:
    """Unlink a bus's ring and the ring's memory in /dev/shm."""
    ring = stem + RING_SUFFIX
    try:
        target = os.readlink(ring)
    except OSError:
        target = None
    unlink_paths(ring, target)


def unlink_files(stem: str) -> None:
    """Unlink a bus's socket, filter and ring files."""
    unlink_paths(stem + SOCKET_SUFFIX, stem + FILTER_SUFFIX)
    unlink_ring(stem)


def unlink_paths(*paths: str | None) -> None:
    for path in paths:
        if path is None:
            continue
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass
        except OSError:
            logger.debug("could not unlink %s", path, exc_info=True)


def file_stem(sock_path: str) -> str:
    """The common stem of a bus's files: its socket path without ``.sock``."""
    return sock_path[: -len(SOCKET_SUFFIX)]


def is_live(path: Path) -> bool:
    """Whether a process is bound to the socket file ``path`` (nothing is sent to it)."""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        probe.connect(os.fspath(path))
    except OSError:
        return False
    finally:
        probe.close()
    return True


def prepare_channel_directory(directory: Path, channel: str) -> None:
    """Create the channel directory (mode 0700) or check that an existing one is usable.

    A named channel's base directory is created first (:func:`prepare_base_directory`).

    Raises
    ------
    UnixCanInitializationError
        If the directory cannot be created, is no directory, belongs to another user or is
        not accessible.
    """
    if "/" not in channel:
        prepare_base_directory(directory.parent, channel)
    try:
        directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    except FileExistsError as err:
        raise UnixCanInitializationError(
            f"channel {channel!r}: {directory} exists and is not a directory"
        ) from err
    except OSError as err:
        raise UnixCanInitializationError(
            f"channel {channel!r}: cannot create directory {directory}: {err.strerror or err}"
        ) from err
    try:
        st = os.stat(directory)
    except OSError as err:
        raise UnixCanInitializationError(
            f"channel {channel!r}: cannot stat {directory}: {err.strerror or err}"
        ) from err
    if not stat.S_ISDIR(st.st_mode):
        raise UnixCanInitializationError(f"channel {channel!r}: {directory} is not a directory")
    if hasattr(os, "geteuid") and st.st_uid != os.geteuid():
        raise UnixCanInitializationError(
            f"channel {channel!r}: {directory} belongs to uid {st.st_uid}, not to this "
            "user; channels are per user (choose another channel name or path)"
        )
    if not os.access(directory, os.R_OK | os.W_OK | os.X_OK):
        raise UnixCanInitializationError(
            f"channel {channel!r}: no read/write access to {directory} "
            "(it belongs to another user?)"
        )


def prepare_base_directory(base: Path, channel: str) -> None:
    """Create the shared base directory of named channels like /tmp: sticky, mode 1777.

    Every user can then create channels in it; each channel directory is mode 0700 and
    owned by its user, so frames never cross users.
    """
    if base.is_dir():
        return
    try:
        base.mkdir(mode=0o1777, parents=True, exist_ok=True)
        os.chmod(base, 0o1777)  # mkdir's mode is masked by the umask
    except OSError as err:
        raise UnixCanInitializationError(
            f"channel {channel!r}: cannot create {base}: {err.strerror or err}"
        ) from err


def publish_filters(path: str, filters: CanFilters | None) -> None:
    """Write a bus's receive filters to ``path`` for the senders, or remove them (None/empty).

    The file holds JSON ``[[can_id, can_mask, extended|null], ...]``, written atomically; a
    sender reads it with :func:`read_filters`.
    """
    if not filters:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        return
    rows = [
        [
            int(f["can_id"]),
            int(f["can_mask"]),
            None if f.get("extended") is None else bool(f["extended"]),
        ]
        for f in filters
    ]
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(rows, fh)
    os.replace(tmp, path)


def raw_matches(filters: CanFilters | None, aid: int, ext: bool) -> bool:
    """python-can's acceptance filters (:meth:`can.BusABC._matches_filters`) for an id."""
    for f in filters or ():
        if "extended" in f and f["extended"] != ext:
            continue
        if (f["can_id"] ^ aid) & f["can_mask"] == 0:
            return True
    return filters is None


def find_available_channels() -> list[AutoDetectedConfig]:
    """The named channels under the default base directory with a live bus on them.

    A socket file counts when a process is bound to it (``connect`` succeeds); files that a
    killed process left behind do not.
    """
    base = Path(tempfile.gettempdir()) / BASE_DIRNAME
    configs: list[AutoDetectedConfig] = []
    try:
        entries = sorted(base.iterdir())
    except OSError:
        return configs
    for entry in entries:
        try:
            if entry.is_dir() and any(
                is_live(p) for p in entry.iterdir() if p.suffix == SOCKET_SUFFIX
            ):
                configs.append({"interface": "immhil_unix", "channel": entry.name})
        except OSError:
            continue
    return configs
