"""One receive buffer of an ``immhil_unix`` bus: a memory-mapped ring of frame slots.

The ring's layout (header and slots) is described in :mod:`immhil.bus.unixcan`; the owner
reads it, senders write into it while they hold the channel's bus lock.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import mmap
import os
import secrets
import socket
import stat
import struct
from pathlib import Path

from immhil.bus.unixcan.constants import (
    OFF_LOST,
    OFF_READ,
    OFF_WRITE,
    RING_HEAD,
    RING_HEADER,
    RING_MAGIC,
    RING_SUFFIX,
    RING_VERSION,
    SHM_DIR,
    SHM_PREFIX,
    SLOT_FORMAT,
    SLOT_HEAD,
    SOCKET_SUFFIX,
    SUN_PATH_MAX,
    U64,
    WIRE_VERSION,
    U64x2,
)
from immhil.bus.unixcan.errors import UnixCanInitializationError
from immhil.bus.unixcan.utils import FileId, file_id, open_ring_memory, unlink_if_same

logger = logging.getLogger(__name__)


class Ring:
    """One receive buffer, memory-mapped (see :mod:`immhil.bus.unixcan` for the layout).

    The owner creates it (:meth:`create`) and reads it; senders open it (:meth:`open`) and
    write into it while they hold the channel's bus lock, so there is one writer at a time.
    ``made`` are the files that :meth:`create` made, by path and
    :data:`~immhil.bus.unixcan.utils.FileId`: the ones :meth:`unlink` removes (none for a
    peer's ring).
    """

    __slots__ = ("made", "mm", "n", "path")

    def __init__(
        self, path: str, mm: mmap.mmap, n: int, made: tuple[tuple[str, FileId | None], ...] = ()
    ) -> None:
        self.path, self.mm, self.n, self.made = path, mm, n, made

    @classmethod
    def create(cls, path: str, n: int) -> Ring:
        """Create a new ring of ``n`` slots at ``path`` (``O_EXCL``: never someone else's).

        The memory is a file in ``/dev/shm`` (tmpfs) where there is one, and ``path`` a
        symbolic link to it: a shared mapping of a file on a disk file system is written back
        to the disk, and a write to a page under write-back waits for it (milliseconds). The
        pages are touched here, so that no frame pays a page fault. The link is made with
        ``symlink`` (which never replaces a file), the memory with ``O_EXCL``.
        """
        size = RING_HEADER + n * SLOT_FORMAT.size
        backing = shm_file(path)
        target = backing or path
        fd = os.open(target, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
        made: tuple[tuple[str, FileId | None], ...] = ((target, file_id(target, os.fstat(fd))),)
        try:
            os.ftruncate(fd, size)
            mm = mmap.mmap(fd, size)
            zeros = bytes(1 << 16)
            for off in range(0, size, len(zeros)):
                mm[off : off + len(zeros)] = zeros[: size - off]
            RING_HEAD.pack_into(mm, 0, RING_MAGIC, RING_VERSION, n, SLOT_FORMAT.size, os.getpid())
            if backing is not None:
                os.symlink(backing, path)
                made += ((path, file_id(path)),)
        except BaseException:
            os.close(fd)
            unlink_if_same(target, made[0][1])
            raise
        os.close(fd)
        return cls(path, mm, n, made)

    @classmethod
    def open(cls, path: str) -> Ring | None:
        """Map a peer's ring, or None if it is missing or of another layout.

        Raises
        ------
        UnixCanUnsafePathError
            If it is not a file that a bus of this user made
            (:func:`~immhil.bus.unixcan.utils.ring_memory`): a planted link is never followed.
        """
        fd = open_ring_memory(path)
        if fd is None:
            return None
        try:
            size = os.fstat(fd).st_size
            if size < RING_HEADER:
                return None
            mm = mmap.mmap(fd, size)
        except OSError:
            return None
        finally:
            os.close(fd)
        magic, version, n, slot, _pid = RING_HEAD.unpack_from(mm, 0)
        if (
            magic != RING_MAGIC
            or version != RING_VERSION
            or slot != SLOT_FORMAT.size
            or size != RING_HEADER + n * slot
        ):
            mm.close()
            logger.debug("ring %s has another layout: not a peer", path)
            return None
        return cls(path, mm, n)

    def put(self, wire: bytes, ts: float, pid: int, bus_id: int) -> int:
        """Write one frame; its index, or -1 if the ring is full (the frame is dropped).

        Only with the bus lock held. The slot is complete before the write index moves on.
        """
        mm = self.mm
        w, lost = U64x2.unpack_from(mm, OFF_WRITE)
        if w - U64.unpack_from(mm, OFF_READ)[0] >= self.n:
            U64.pack_into(mm, OFF_LOST, lost + 1)
            return -1
        off = RING_HEADER + (w % self.n) * SLOT_FORMAT.size
        SLOT_HEAD.pack_into(mm, off, lost, ts, pid, bus_id)
        mm[off + SLOT_HEAD.size : off + SLOT_FORMAT.size] = wire
        U64.pack_into(mm, OFF_WRITE, w + 1)
        return w

    def put_raw(
        self, length: int, aid: int, data: bytes | bytearray, ts: float, pid: int, bus_id: int
    ) -> int:
        """:meth:`put` of a classic data frame with an 11-bit id: the slot in one step."""
        mm = self.mm
        w, lost = U64x2.unpack_from(mm, OFF_WRITE)
        if w - U64.unpack_from(mm, OFF_READ)[0] >= self.n:
            U64.pack_into(mm, OFF_LOST, lost + 1)
            return -1
        off = RING_HEADER + (w % self.n) * SLOT_FORMAT.size
        SLOT_FORMAT.pack_into(
            mm, off, lost, ts, pid, bus_id, WIRE_VERSION, 0, length, 0, aid, data
        )
        U64.pack_into(mm, OFF_WRITE, w + 1)
        return w

    def read_index(self) -> int:
        """The owner's read index (how far it has read)."""
        return U64.unpack_from(self.mm, OFF_READ)[0]

    def close(self) -> None:
        with contextlib.suppress(BufferError, ValueError):
            self.mm.close()

    def unlink(self) -> None:
        """Unlink the files that :meth:`create` made, those that are still those files."""
        for path, ident in self.made:
            unlink_if_same(path, ident)


def shm_file(ring_path: str) -> str | None:
    """A new file name in ``/dev/shm`` for a ring, or None where there is no such directory."""
    if not (os.path.isdir(SHM_DIR) and os.access(SHM_DIR, os.W_OK | os.X_OK)):
        return None
    uid = os.geteuid() if hasattr(os, "geteuid") else 0
    name = f"{SHM_PREFIX}{uid}-{secrets.token_hex(6)}-{os.path.basename(ring_path)}"
    return os.path.join(SHM_DIR, name)


def sweep_shm() -> None:
    """Remove the rings in ``/dev/shm`` of this user whose owner process is gone.

    A killed bus leaves its ring behind; its peers remove it when they find its socket dead,
    but a channel directory that was deleted leaves nobody to do that. Only regular files of
    this user are looked at (opened without following a link; ``/dev/shm`` is writable by
    everyone).
    """
    uid = os.geteuid() if hasattr(os, "geteuid") else 0
    try:
        names = [n for n in os.listdir(SHM_DIR) if n.startswith(f"{SHM_PREFIX}{uid}-")]
    except OSError:
        return
    for name in names:
        path = os.path.join(SHM_DIR, name)
        ident = None
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
            try:
                st = os.fstat(fd)
                if not stat.S_ISREG(st.st_mode) or st.st_uid != uid:
                    continue
                ident = file_id(path, st)
                head = os.read(fd, RING_HEAD.size)
            finally:
                os.close(fd)
            magic, _v, _n, _slot, pid = RING_HEAD.unpack(head)
            if magic != RING_MAGIC or pid <= 0:
                continue
            os.kill(pid, 0)
        except ProcessLookupError:
            unlink_if_same(path, ident)
        except (OSError, struct.error):
            continue


def create_receiver(
    directory: Path, channel: str, pid: int, n: int
) -> tuple[socket.socket, Ring, str, FileId | None]:
    """Create a bus's ring of ``n`` slots, then bind its wake-up socket next to it.

    The ring exists before the socket: a sender that finds the socket finds the ring.

    Returns
    -------
    tuple
        ``(socket, ring, socket path, FileId of the socket file)``.

    Raises
    ------
    UnixCanInitializationError
        If the socket path is too long, or the ring or the socket cannot be made.
    """
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        for _attempt in range(8):
            stem = os.path.join(directory, f"{pid}-{secrets.token_hex(4)}")
            path = stem + SOCKET_SUFFIX
            if len(os.fsencode(path)) > SUN_PATH_MAX:
                raise UnixCanInitializationError(
                    f"channel {channel!r}: socket path {path!r} is longer than the "
                    f"{SUN_PATH_MAX} bytes AF_UNIX allows; use a shorter directory"
                )
            try:
                ring = Ring.create(stem + RING_SUFFIX, n)
            except FileExistsError:
                continue
            except OSError as err:
                raise UnixCanInitializationError(
                    f"channel {channel!r}: cannot create the receive buffer "
                    f"{stem + RING_SUFFIX}: {err.strerror or err}"
                ) from err
            try:
                sock.bind(path)
            except OSError as err:
                ring.close()
                ring.unlink()  # the socket file is not ours
                if err.errno == errno.EADDRINUSE:
                    continue
                raise UnixCanInitializationError(
                    f"channel {channel!r}: cannot bind {path}: {err.strerror or err}"
                ) from err
            return sock, ring, path, file_id(path)
        raise UnixCanInitializationError(
            f"channel {channel!r}: no free socket name in {directory}"
        )
    except BaseException:
        sock.close()
        raise
