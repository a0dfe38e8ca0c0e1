"""The files of an ``immhil_unix`` channel: its directory, published filters, sockets.

Plain functions, as python-can's ``socketcan.utils``: where a channel's directory is and how it
is opened (checked, so that no other user can plant or swap anything in it), the receive filters
a bus publishes for the senders, the unlinking of a bus's files and the look for live buses on
the channels of the base directory.

The channel's directory and the base directory of named channels must belong to the user and
not be writable by others; no symbolic link that the user (or root) does not own is followed on
the way to them; a link or file of a peer is opened or unlinked only when it is one that a bus
of this user made (by owner, name, and for a bus's own files by device and inode). Anything else
is refused with :class:`~immhil.bus.unixcan.errors.UnixCanUnsafePathError`, one line that
names the path, its owner and mode, and the fix.
"""

from __future__ import annotations

import json
import logging
import os
import pwd
import re
import socket
import stat
import tempfile
from pathlib import Path

from can.typechecking import AutoDetectedConfig, CanFilters

from immhil.bus.unixcan.constants import (
    BASE_DIRNAME,
    FILTER_SUFFIX,
    RING_SUFFIX,
    SHM_DIR,
    SHM_PREFIX,
    SOCKET_SUFFIX,
)
from immhil.bus.unixcan.errors import UnixCanInitializationError, UnixCanUnsafePathError

logger = logging.getLogger(__name__)

FileId = tuple[int, int, int, str | None]
"""Which file a bus made, whatever its name names later: ``st_dev``, ``st_ino``, the file type
(``S_IFMT``) and, for a link, its target (an inode number may be reused at once)."""

STEM = re.compile(r"[0-9]+-[0-9a-f]{8}")
"""The stem of a bus's files: ``<pid>-<random>`` (see ``create_receiver`` in ``ring``)."""
HEX12 = re.compile(r"[0-9a-f]{12}")
MAX_LINKS = 40  # symbolic links followed on one path (the kernel's limit)
MAX_FILTER_BYTES = 1 << 20


def base_directory() -> Path:
    """The base directory of named channels (a channel ``c`` is ``<base>/c``).

    ``$XDG_RUNTIME_DIR/immhil-can`` where the environment names a usable runtime directory of
    the user (an absolute path to a directory, not a link, owned by the user, mode 0700: the
    OS's per-user runtime directory, e.g. ``/run/user/1000``), else
    ``<tempfile.gettempdir()>/immhil-can-<uid>``. Nothing is created or checked here beyond
    that: :func:`open_channel_directory` does.
    """
    runtime = os.environ.get("XDG_RUNTIME_DIR", "")
    if runtime and os.path.isabs(runtime):
        try:
            st = os.lstat(runtime)
        except OSError:
            st = None
        if (
            st is not None
            and stat.S_ISDIR(st.st_mode)
            and st.st_uid == os.geteuid()
            and stat.S_IMODE(st.st_mode) & 0o077 == 0
        ):
            return Path(runtime) / BASE_DIRNAME
        logger.debug("XDG_RUNTIME_DIR=%s is not a private directory of this user", runtime)
    return Path(tempfile.gettempdir()) / f"{BASE_DIRNAME}-{os.geteuid()}"


def channel_directory(channel: str | os.PathLike[str]) -> Path:
    """Return the directory that a channel names.

    Parameters
    ----------
    channel
        A path (anything containing ``"/"``) or a plain name.

    Returns
    -------
    Path
        ``channel`` itself if it contains ``"/"``, else ``<base>/<channel>`` in the
        :func:`base_directory`.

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
    return base_directory() / text


# -- the channel's directory ------------------------------------------------------------------


def _who(uid: int) -> str:
    try:
        return f"uid {uid} ({pwd.getpwuid(uid).pw_name})"
    except KeyError:
        return f"uid {uid}"


def _what(st: os.stat_result) -> str:
    """``owner uid 65534 (nobody), mode 0777``."""
    return f"owner {_who(st.st_uid)}, mode {stat.S_IMODE(st.st_mode):04o}"


def _refuse(channel: str, path: str | os.PathLike[str], why: str, fix: str):
    return UnixCanUnsafePathError(f"channel {channel!r}: refusing {path}: {why}; {fix}")


def _trusted(uid: int) -> bool:
    """The user and root: the owners whose directories and links a bus follows."""
    return uid in (0, os.geteuid())


def _check_on_the_way(path: str, st: os.stat_result, channel: str) -> None:
    """A directory on the way to a channel's directory: nobody but the user or root may
    replace what is in it (owned by one of them, not writable by others unless sticky)."""
    if not _trusted(st.st_uid):
        raise _refuse(
            channel, path, f"a directory on its path belongs to another user ({_what(st)}), "
            "who could replace what is in it",
            "use a directory whose parents belong to you or root",
        )  # fmt: skip
    if stat.S_IMODE(st.st_mode) & 0o022 and not st.st_mode & stat.S_ISVTX:
        raise _refuse(
            channel, path, f"a directory on its path is writable by others and not sticky "
            f"({_what(st)})", f"chmod go-w {path}, or use another directory",
        )  # fmt: skip


def _check_own(path: str | os.PathLike[str], st: os.stat_result, channel: str) -> None:
    """The channel's directory or the base directory: a real directory of the user that
    nobody else may write into."""
    if stat.S_ISLNK(st.st_mode):
        raise _refuse(
            channel, path, f"it is a symbolic link ({_what(st)}), not a directory",
            f"remove the link (rm {path}) or give the real directory as the channel",
        )  # fmt: skip
    if not stat.S_ISDIR(st.st_mode):
        raise _refuse(
            channel, path, f"it exists and is not a directory ({_what(st)})",
            f"remove it (rm {path}) or choose another channel",
        )  # fmt: skip
    if st.st_uid != os.geteuid():
        raise _refuse(
            channel, path, f"it belongs to another user ({_what(st)}), not to "
            f"{_who(os.geteuid())}; channels are per user",
            "remove it (as its owner or root) or choose another channel name or directory",
        )  # fmt: skip
    if stat.S_IMODE(st.st_mode) & 0o022:
        raise _refuse(
            channel, path, f"others may write into it ({_what(st)})",
            f"chmod 700 {path}, or choose another channel",
        )  # fmt: skip
    if os.geteuid() != 0 and stat.S_IMODE(st.st_mode) & 0o700 != 0o700:
        raise UnixCanInitializationError(
            f"channel {channel!r}: no read/write access to {path} ({_what(st)}): chmod 700 {path}"
        )


def _lstat(path: str, channel: str, dir_fd: int | None = None) -> os.stat_result:
    try:
        return os.stat(path, dir_fd=dir_fd, follow_symlinks=False)
    except OSError as err:
        raise UnixCanInitializationError(
            f"channel {channel!r}: cannot stat {path}: {err.strerror or err}"
        ) from err


def _mkdir(path: str, channel: str, dir_fd: int | None = None) -> None:
    try:
        os.mkdir(path, 0o700, dir_fd=dir_fd)
    except FileExistsError:
        pass
    except OSError as err:
        raise UnixCanInitializationError(
            f"channel {channel!r}: cannot create directory {path}: {err.strerror or err}"
        ) from err


def resolve_safely(path: str, channel: str, create: bool) -> str:
    """``os.path.realpath(path)``, followed only through what nobody but the user or root may
    change: every directory on the way passes the check for that (owned by the user or root,
    not writable by others unless sticky), every symbolic link belongs to the user or root.

    Missing directories are created (mode 0700) with ``create``; the last component is not
    checked (the caller opens it with ``O_NOFOLLOW`` and checks what it opened).

    Raises
    ------
    UnixCanUnsafePathError
        For another user's link or a directory on the way that another user could change.
    UnixCanInitializationError
        If a component is missing (without ``create``), no directory or cannot be read.
    """
    todo = os.path.abspath(path).split("/")[::-1]  # a stack: the next component last
    cur, st, links = "/", _lstat("/", channel), 0
    while todo:
        name = todo.pop()
        if name in ("", "."):
            continue
        if name == "..":
            cur = os.path.dirname(cur)
            st = _lstat(cur, channel)
            continue
        if not stat.S_ISDIR(st.st_mode):
            raise UnixCanInitializationError(
                f"channel {channel!r}: {cur} (on the way to {path}) is not a directory"
            )
        _check_on_the_way(cur, st, channel)
        nxt = os.path.join(cur, name)
        if create and not os.path.lexists(nxt):
            _mkdir(nxt, channel)
        st_next = _lstat(nxt, channel)
        if stat.S_ISLNK(st_next.st_mode):
            links += 1
            if not _trusted(st_next.st_uid):
                raise _refuse(
                    channel, nxt, f"a symbolic link on its path belongs to another user "
                    f"({_what(st_next)}); such links are never followed",
                    "give the real directory as the channel",
                )  # fmt: skip
            if links > MAX_LINKS:
                raise UnixCanInitializationError(
                    f"channel {channel!r}: too many symbolic links on the way to {path}"
                )
            target = os.readlink(nxt)
            if target.startswith("/"):
                cur, st = "/", _lstat("/", channel)
            todo.extend(target.split("/")[::-1])
            continue
        cur, st = nxt, st_next
    return cur


def _open_own(name: str, shown: str | os.PathLike[str], channel: str, dir_fd: int | None) -> int:
    """Create (0700) and open the directory ``name`` (relative to ``dir_fd``) without
    following a link, check that it is the user's own; its descriptor."""
    _mkdir(name, channel, dir_fd)
    st = _lstat(name, channel, dir_fd)
    _check_own(shown, st, channel)
    try:
        fd = os.open(name, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW, dir_fd=dir_fd)
    except OSError as err:
        raise UnixCanInitializationError(
            f"channel {channel!r}: cannot open {shown}: {err.strerror or err}"
        ) from err
    opened = os.fstat(fd)
    if (opened.st_dev, opened.st_ino) != (st.st_dev, st.st_ino):
        os.close(fd)
        raise _refuse(channel, shown, "it was replaced while it was checked", "try again")
    return fd


def open_channel_directory(directory: Path, channel: str) -> int:
    """Create the channel directory (mode 0700) or check an existing one; its descriptor.

    A named channel's base directory (:func:`base_directory`) is created and checked first,
    and the channel directory is opened relative to it; a path channel is resolved by
    :func:`resolve_safely`. Each must be a real directory of the user that others cannot
    write into; the descriptor is opened with ``O_NOFOLLOW``.

    Raises
    ------
    UnixCanUnsafePathError
        If the directory, the base directory or the way to them could be changed by another
        user: one line that names the path, its owner and mode, and the fix.
    UnixCanInitializationError
        If the directory cannot be created, is no directory or is not accessible.
    """
    if "/" in channel:
        real = resolve_safely(os.fspath(directory), channel, create=True)
        fd = _open_own(real, directory, channel, None)
    else:
        base = directory.parent
        parent = resolve_safely(os.fspath(base.parent), channel, create=False)
        _check_on_the_way(parent, _lstat(parent, channel), channel)
        base_fd = _open_own(os.path.join(parent, base.name), base, channel, None)
        try:
            fd = _open_own(directory.name, directory, channel, base_fd)
        finally:
            os.close(base_fd)
    return fd


# -- the files of a bus -----------------------------------------------------------------------


def file_id(path: str, st: os.stat_result | None = None) -> FileId | None:
    """The :data:`FileId` of ``path`` itself (a link is not followed; ``st`` its lstat if
    known), None if missing."""
    try:
        st = os.lstat(path) if st is None else st
        target = os.readlink(path) if stat.S_ISLNK(st.st_mode) else None
    except OSError:
        return None
    return st.st_dev, st.st_ino, stat.S_IFMT(st.st_mode), target


def unlink_if_same(path: str, ident: FileId | None) -> None:
    """Unlink ``path`` if it is still the file ``ident`` (one that the bus made)."""
    if ident is None or file_id(path) != ident:
        return
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
    except OSError:
        logger.debug("could not unlink %s", path, exc_info=True)


def _bus_file(path: str, kind, what: str) -> os.stat_result | None:
    """The lstat of a peer's file if it is one a bus of this user made (owner, name, kind);
    None if it is missing.

    Raises
    ------
    UnixCanUnsafePathError
        For anything else.
    """
    stem = os.path.basename(path).rsplit(".", 1)[0]
    try:
        st = os.lstat(path)
    except OSError:
        return None
    if STEM.fullmatch(stem) and st.st_uid == os.geteuid() and kind(st.st_mode):
        return st
    raise UnixCanUnsafePathError(
        f"ignoring {path}: not a {what} that a bus of {_who(os.geteuid())} made ({_what(st)})"
    )


def _is_memory_name(memory: str, ring: str) -> bool:
    """Whether ``memory`` is ``immhil-ring-<uid>-<12 hex digits>-<ring>`` (a string compare:
    a regular expression per ring name would be compiled per peer, 0.1 ms each)."""
    prefix, suffix = f"{SHM_PREFIX}{os.geteuid()}-", f"-{ring}"
    random = memory[len(prefix) : -len(suffix)]
    return (
        memory.startswith(prefix)
        and memory.endswith(suffix)
        and len(memory) == len(prefix) + 12 + len(suffix)
        and HEX12.fullmatch(random) is not None
    )


def ring_memory(ring_path: str) -> tuple[str, os.stat_result] | None:
    """The file that holds a peer's ring, if it is one that a bus of this user made for it.

    That is the ring itself (a regular file of the user where there is no ``/dev/shm``) or the
    target of the ring's link (a link of the user), a regular file of the user in ``/dev/shm``
    named ``immhil-ring-<uid>-<random>-<ring's name>``
    (:func:`~immhil.bus.unixcan.ring.shm_file`). None if the ring is missing.

    Raises
    ------
    UnixCanUnsafePathError
        For a link elsewhere, another user's link or file, or anything else: never opened,
        written or unlinked.
    """
    st = _bus_file(ring_path, lambda m: stat.S_ISREG(m) or stat.S_ISLNK(m), "ring")
    if st is None or stat.S_ISREG(st.st_mode):
        return None if st is None else (ring_path, st)
    try:
        target = os.readlink(ring_path)
    except OSError:
        return None
    name = os.path.basename(ring_path)
    if os.path.dirname(target) != SHM_DIR or not _is_memory_name(os.path.basename(target), name):
        raise UnixCanUnsafePathError(
            f"ignoring {ring_path}: a link to {target}, not to the memory of this ring in "
            f"{SHM_DIR} ({SHM_PREFIX}{os.geteuid()}-<random>-{name})"
        )
    try:
        mst = os.lstat(target)
    except OSError:
        return None
    if not stat.S_ISREG(mst.st_mode) or mst.st_uid != os.geteuid():
        raise UnixCanUnsafePathError(
            f"ignoring {ring_path}: its memory {target} is not a file of "
            f"{_who(os.geteuid())} ({_what(mst)})"
        )
    return target, mst


def open_ring_memory(ring_path: str) -> int | None:
    """Open (read/write) the file of a peer's ring that :func:`ring_memory` finds, without
    following a link; its descriptor, or None if it is missing.

    Raises
    ------
    UnixCanUnsafePathError
        As :func:`ring_memory`.
    """
    found = ring_memory(ring_path)
    if found is None:
        return None
    path, st = found
    try:
        fd = os.open(path, os.O_RDWR | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError:
        return None
    opened = os.fstat(fd)
    if (opened.st_dev, opened.st_ino) != (st.st_dev, st.st_ino):
        os.close(fd)
        return None
    return fd


def unlink_files(stem: str) -> None:
    """Unlink the files that a dead peer left (its ring and the ring's memory, socket and
    filters): only when they are files that a bus of this user made (owner, name, kind; the
    ring's memory as :func:`ring_memory` finds it). A peer with anything else (a ring linked
    elsewhere) is left as it is, with a warning."""
    ring = stem + RING_SUFFIX
    try:
        found = ring_memory(ring)
        files = [
            (stem + suffix, _bus_file(stem + suffix, kind, what))
            for suffix, kind, what in (
                (SOCKET_SUFFIX, stat.S_ISSOCK, "socket"),
                (FILTER_SUFFIX, stat.S_ISREG, "filter file"),
            )
        ]
    except UnixCanUnsafePathError as err:
        logger.warning("immhil_unix: %s", err)
        return
    if found is not None:
        path, st = found
        unlink_if_same(path, file_id(path, st))
        if path != ring:
            unlink_if_same(ring, file_id(ring))  # the link itself (checked by ring_memory)
    for name, found_st in files:
        if found_st is not None:
            unlink_if_same(name, file_id(name, found_st))


def read_filters(path: str) -> tuple[tuple[int, int, bool | None], ...] | None:
    """A peer's published receive filters, or None (receives everything / unreadable, or not
    a filter file of this user)."""
    try:
        if _bus_file(path, stat.S_ISREG, "filter file") is None:
            return None
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
        with os.fdopen(fd, "rb") as fh:
            rows = json.loads(fh.read(MAX_FILTER_BYTES))
        return tuple((int(i), int(m), None if e is None else bool(e)) for i, m, e in rows)
    except (OSError, ValueError, TypeError, UnixCanUnsafePathError):
        return None


def accepts(flt: tuple[tuple[int, int, bool | None], ...] | None, aid: int, ext: bool) -> bool:
    """Whether published filters let a frame through (None: no filters, everything)."""
    return flt is None or any(
        ((aid ^ fid) & mask) == 0 and (fext is None or fext == ext) for fid, mask, fext in flt
    )


def file_stem(sock_path: str) -> str:
    """The common stem of a bus's files: its socket path without ``.sock``."""
    return sock_path[: -len(SOCKET_SUFFIX)]


def is_live(path: str | os.PathLike[str]) -> bool:
    """Whether a process is bound to the socket file ``path`` (nothing is sent to it)."""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        probe.connect(os.fspath(path))
    except OSError:
        return False
    finally:
        probe.close()
    return True


def publish_filters(path: str, filters: CanFilters | None, ident: FileId | None) -> FileId | None:
    """Write a bus's receive filters to ``path`` for the senders, or remove them (None/empty).

    The file holds JSON ``[[can_id, can_mask, extended|null], ...]``, written atomically
    (a new file, ``O_EXCL``, renamed over ``path``); a sender reads it with
    :func:`read_filters`. ``ident`` is the file the bus published last (removed only if it is
    still that file); returns the new one.
    """
    if not filters:
        unlink_if_same(path, ident)
        return None
    rows = [
        [
            int(f["can_id"]),
            int(f["can_mask"]),
            None if f.get("extended") is None else bool(f["extended"]),
        ]
        for f in filters
    ]
    tmp = path + ".tmp"
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW
    try:
        fd = os.open(tmp, flags, 0o600)
    except FileExistsError:  # left by a bus of this pid that died while publishing
        os.unlink(tmp)  # the name itself (a link is not followed)
        fd = os.open(tmp, flags, 0o600)
    with os.fdopen(fd, "w") as fh:
        json.dump(rows, fh)
    os.replace(tmp, path)
    return file_id(path)


def raw_matches(filters: CanFilters | None, aid: int, ext: bool) -> bool:
    """python-can's acceptance filters (:meth:`can.BusABC._matches_filters`) for an id."""
    for f in filters or ():
        if "extended" in f and f["extended"] != ext:
            continue
        if (f["can_id"] ^ aid) & f["can_mask"] == 0:
            return True
    return filters is None


def find_available_channels() -> list[AutoDetectedConfig]:
    """The named channels under the :func:`base_directory` with a live bus on them.

    A socket file counts when a process is bound to it (``connect`` succeeds); files that a
    killed process left behind do not. A base directory or channel directory that is a link
    or belongs to another user is not looked into.
    """
    base = base_directory()
    configs: list[AutoDetectedConfig] = []
    try:
        st = os.lstat(base)
        if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.geteuid():
            return configs
        entries = sorted(os.scandir(base), key=lambda e: e.name)
    except OSError:
        return configs
    for entry in entries:
        try:
            if entry.is_dir(follow_symlinks=False) and any(
                is_live(p.path)
                for p in os.scandir(entry.path)
                if p.name.endswith(SOCKET_SUFFIX)
                and stat.S_ISSOCK(p.stat(follow_symlinks=False).st_mode)
            ):
                configs.append({"interface": "immhil_unix", "channel": entry.name})
        except OSError:
            continue
    return configs
