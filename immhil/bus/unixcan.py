"""A python-can interface over shared memory and AF_UNIX sockets: one host, no server.

The interface is registered as ``immhil_unix`` through the ``can.interface`` entry point, so
``can.Bus(interface="immhil_unix", channel="demo")``, ``python -m can.logger -i immhil_unix -c
demo`` and ``python -m can.viewer -i immhil_unix -c demo`` work like with any other interface.

What a receiver sees (the promises of a CAN bus)
------------------------------------------------
- **One order.** Every bus on a channel, the sender's own echo included
  (``receive_own_messages``), receives the frames in the same order, and no frame is received
  before a frame that caused it: a TPDO that answers a SYNC comes after that SYNC everywhere.
- **No silent loss.** Every receiver has a buffer of ``rx_buffer_frames`` frames (default
  16384: 3 s of a 1 kHz loop with 5 frames per cycle). A receiver that falls further behind
  loses the newest frames, as a SocketCAN socket whose queue is full does, and is told: at the
  place of the gap it receives an error frame in SocketCAN form (``is_error_frame``,
  ``arbitration_id`` 0x004 = ``CAN_ERR_CRTL``, 8 data bytes, ``data[1]`` 0x01 =
  ``CAN_ERR_CRTL_RX_OVERFLOW``), and :attr:`UnixCanBus.rx_overruns` / ``rx_lost`` count the
  gaps and the frames. ``ignore_rx_error_frames=True`` suppresses the error frames (as with
  python-can's socketcan interface); the counters still count.
- **Bus timestamps.** ``msg.timestamp`` is the wall-clock time (``time.time()``) at which the
  frame entered the bus, the same for every receiver, taken while the sender holds the bus:
  the timestamps are non-decreasing in bus order. This is the moment the frame reached every
  receiver's buffer (a hardware timestamp of one shared controller); a time taken when the
  receiving process gets round to reading would mostly measure its scheduling (frames queued
  during a bring-up were stamped 64 ms late and squeezed into 0.4 ms that way).
- **Who sent it.** ``msg.is_rx`` is False for frames sent by any bus of the receiving process,
  True for frames of other processes. This is SocketCAN's rule (python-can sets
  ``is_rx = not MSG_DONTROUTE``: False for frames created on the local host) with a process in
  the place of a host: on this transport every process is one node. A gateway's log tap thus
  marks the gateway's SYNC, RPDO, NMT and SDO requests as sent.
- **Sends never wait for a receiver.** A full receiver buffer drops the frame for that
  receiver (counted in :attr:`UnixCanBus.tx_dropped`) and nobody else.

How it works
------------
The channel names a directory: a channel that contains ``"/"`` is that path, any other channel
``c`` is ``<tempfile.gettempdir()>/immhil-can/<c>``. The directory is created with mode 0700
and must belong to the user, so only processes of the same user can take part (the shared
``immhil-can`` base directory is sticky and world-writable, like ``/tmp``).

Every bus instance owns two files in the directory, ``<pid>-<random>.ring`` and
``<pid>-<random>.sock``:

- the **ring**, its receive buffer: a memory-mapped file with a fixed-size slot per frame
  (:data:`SLOT_FORMAT`), a write index that senders advance and a read index that the owner
  advances (single reader; the senders write one at a time, see below);
- the **socket**, an AF_UNIX datagram socket that only carries wake-ups: a sender sends one
  byte to a receiver that has read everything before the new frame (and so may be asleep in
  ``select``); the owner reads the wake-ups, then the ring. ``fileno()`` is that socket, so
  ``select`` and python-can's ``Notifier`` work.

A sender takes the channel's **bus lock** (``flock`` on the channel directory), stamps the
time, writes the frame into the ring of every receiver whose published filters accept it
(and its own, with ``receive_own_messages``), and releases the lock; then it sends the
wake-ups. The lock is the arbitration of this bus: the frames enter all rings in the order in
which the senders got the lock, which is the one order that every receiver reads. It is held
for a few microseconds per frame; a process that dies holding it releases it (the kernel
drops the locks of closed files).

The design was chosen by measurement (docs/design.md section 3): one ring shared by all
receivers would make receivers with filters (the gateway's SDO bus) scan every cyclic frame;
a sequence number stamped from a shared counter still needs the receivers to re-order; a
server process would cost a wake-up of 0.3 ms per frame on a virtual machine.

Peer discovery is cheap on the hot path: the peer list is cached and re-read only when the
directory's modification time changes (one ``os.stat`` per send), after a send error, or while
the last change is too recent for the file system's timestamp granularity to prove that
nothing changed since (the "racy timestamp" rule that git uses for its index). A peer whose
socket is gone (``ECONNREFUSED``/``ENOENT``) is dropped from the cache and its stale files are
unlinked.

A bus with receive filters publishes them in ``<pid>-<random>.flt``; senders do not write
frames that it would drop into its ring, nor wake it for them.

Slot layout, :data:`SLOT_FORMAT` (96 bytes, little-endian)::

    offset size field
    0      8    lost: the ring's drop count when the frame was written (gaps are where it grows)
    8      8    timestamp, seconds since the epoch (float64)
    16     4    pid of the sending process
    20     4    id of the sending bus (random)
    24     1    version (1)
    25     1    flags: bit0 extended id, bit1 remote, bit2 error, bit3 FD, bit4 BRS, bit5 ESI
    26     1    data length in bytes (0..8, FD 0..64; the requested DLC for remote frames)
    27     1    reserved (0)
    28     4    arbitration id
    32     64   data, zero padded

Slots with invalid fields are counted in :attr:`UnixCanBus.rx_malformed` and skipped.

The direct path of the cyclic frames
------------------------------------
:meth:`UnixCanBus.send_raw` and :meth:`UnixCanBus.recv_raw` do what ``send`` and ``recv`` do,
for a 1 kHz loop, without python-can's per-frame objects: ``send_raw(arbitration_id, data)``
puts a classic data frame with an 11-bit id on the bus (the slot written in one step, no
:class:`can.Message`), ``recv_raw(timeout)`` returns ``(can_id, dlc, data, timestamp)`` (the
SocketCAN ``can_id`` flags for extended, remote and error frames, see :data:`RAW_EFF_FLAG`),
and an empty poll (``timeout`` 0) reads two words of the ring and makes no system call. Bus
order, lock, timestamps, filters, overrun reports and the counters are those of
``send``/``recv``: every other bus on the channel (a python-can logger included) receives the
same slots, and both paths may be mixed on one bus. A bus that polls with ``recv_raw`` says so
in its ring (a "polling until" time, 2 ms after its last empty poll, in the owner's line of
the header), and senders do not send it wake-ups meanwhile: a wake-up is a system call of the
sender per frame and receiver, on the path from SYNC to TPDO. Before it waits, a receive
clears that time, then looks at the ring once more (the same order as for the wake-ups
themselves), so a bus that blocks is always woken.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import mmap
import os
import secrets
import select
import socket
import stat
import struct
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import can
from can.bus import BusState, CanProtocol
from can.typechecking import AutoDetectedConfig, CanFilters

from immhil.bus.errframes import CAN_ERR_CRTL, overrun_frame
from immhil.errors import BusError

__all__ = [
    "OVERRUN_ID",
    "RAW_EFF_FLAG",
    "RAW_ERR_FLAG",
    "RAW_FD_FLAG",
    "RAW_ID_MASK",
    "RAW_RTR_FLAG",
    "SLOT_FORMAT",
    "WIRE_FORMAT",
    "UnixCanBus",
    "UnixCanError",
    "UnixCanInitializationError",
    "UnixCanOperationError",
    "channel_directory",
    "direct_path",
]

logger = logging.getLogger(__name__)

WIRE_VERSION = 1
"""Version byte of the frame layout."""
WIRE_FORMAT = struct.Struct("<BBBBI64s")
"""Layout of one frame (72 bytes) inside a slot, see the module docstring."""
_SLOT_HEAD = struct.Struct("<QdII")
SLOT_FORMAT = struct.Struct("<QdIIBBBBI64s")
"""Layout of one ring slot (96 bytes): :data:`_SLOT_HEAD` then :data:`WIRE_FORMAT`."""
_SLOT_FIELDS = struct.Struct("<QdIIBBBBI")  # a slot without its data (the direct receive)
_DATA_AT = _SLOT_FIELDS.size  # 32: the data of a slot

# Ring header: magic, layout version, slots, slot size, owner pid | write index, drop count
# (written by senders, one cache line) | read index, polling-until time (written by the owner,
# another line; a ring of a bus that never polls, or of an older immhil, holds 0.0 there).
_RING_MAGIC = b"IMHRING1"
_RING_VERSION = 1
_RING_HEAD = struct.Struct("<8sIIII")
_OFF_WRITE = 64
_OFF_LOST = 72
_OFF_READ = 128
_OFF_POLL = 136
_RING_HEADER = 192
_U64 = struct.Struct("<Q")
_U64x2 = struct.Struct("<QQ")
_F64 = struct.Struct("<d")
_READ_POLL = struct.Struct("<Qd")  # read index and polling-until, read by a sender at once
_POLL_WINDOW_S = 2e-3
"""A bus that polled with :meth:`UnixCanBus.recv_raw` (timeout 0) this long ago is still
looking at its ring: senders do not wake it (``time.monotonic``, the same clock in every
process)."""
DEFAULT_RX_BUFFER_FRAMES = 16384
_RX_BUFFER_LIMITS = (16, 1 << 22)

OVERRUN_ID = CAN_ERR_CRTL
"""``arbitration_id`` of the overrun error frame (:mod:`immhil.bus.errframes`)."""

_FLAG_EXTENDED = 0x01
_FLAG_REMOTE = 0x02
_FLAG_ERROR = 0x04
_FLAG_FD = 0x08
_FLAG_BRS = 0x10
_FLAG_ESI = 0x20
_FLAGS_KNOWN = 0x3F

RAW_EFF_FLAG = 0x80000000
"""``can_id`` flag of :meth:`UnixCanBus.recv_raw`: an extended (29-bit) id (SocketCAN's
``CAN_EFF_FLAG``)."""
RAW_RTR_FLAG = 0x40000000
"""``can_id`` flag: a remote frame (``CAN_RTR_FLAG``; ``dlc`` is the requested length)."""
RAW_ERR_FLAG = 0x20000000
"""``can_id`` flag: an error frame (``CAN_ERR_FLAG``; the id bits are the error class)."""
RAW_FD_FLAG = 1 << 32
"""``can_id`` flag: a CAN FD frame (above the 32 bits of SocketCAN's ``can_id``, which has
another struct for those)."""
RAW_ID_MASK = 0x1FFFFFFF
"""The id bits of a ``can_id``."""
_RAW_FLAGS = (
    (_FLAG_EXTENDED, RAW_EFF_FLAG), (_FLAG_REMOTE, RAW_RTR_FLAG), (_FLAG_ERROR, RAW_ERR_FLAG),
    (_FLAG_FD, RAW_FD_FLAG),
)  # fmt: skip

_FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
_SOCKET_SUFFIX = ".sock"
_RING_SUFFIX = ".ring"
_SHM_DIR = "/dev/shm"
_SHM_PREFIX = "immhil-ring-"
_FILTER_SUFFIX = ".flt"
_BASE_DIRNAME = "immhil-can"
# AF_UNIX sun_path holds 108 bytes including the terminating NUL on Linux.
_SUN_PATH_MAX = 107
# How long after a directory change its mtime cannot prove that nothing changed since: wider
# than the timestamp granularity. A whole-second mtime may come from a file system with 1 s
# timestamps (ext3, HFS+); others stamp with the kernel's coarse clock (a tick, <= 10 ms).
_RACY_WINDOW_NS = 2_000_000_000
_RACY_WINDOW_FINE_NS = 50_000_000
# A blocked receive looks at its ring at least this often, wake-up or not (a sender that died
# between writing a frame and waking the receiver cannot leave it waiting longer).
_RESCAN_S = 0.5
_WAKE = b"\x00"
_FULL_ERRNOS = frozenset({errno.EAGAIN, errno.EWOULDBLOCK, errno.ENOBUFS})
_DEAD_ERRNOS = frozenset({errno.ECONNREFUSED, errno.ENOENT, errno.ENOTSOCK})


class UnixCanError(BusError, can.CanError):
    """An ``immhil_unix`` bus could not be opened or used."""


class UnixCanInitializationError(UnixCanError, can.CanInitializationError):
    """An ``immhil_unix`` bus could not be opened (unusable channel directory)."""


class UnixCanOperationError(UnixCanError, can.CanOperationError):
    """An operation on an open ``immhil_unix`` bus failed."""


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
    return Path(tempfile.gettempdir()) / _BASE_DIRNAME / text


def _read_filters(path: str) -> tuple[tuple[int, int, bool | None], ...] | None:
    """A peer's published receive filters, or None (receives everything / unreadable)."""
    try:
        with open(path) as fh:
            rows = json.load(fh)
        return tuple((int(i), int(m), None if e is None else bool(e)) for i, m, e in rows)
    except (OSError, ValueError, TypeError):
        return None


def _accepts(flt: tuple[tuple[int, int, bool | None], ...] | None, aid: int, ext: bool) -> bool:
    """Whether published filters let a frame through (None: no filters, everything)."""
    return flt is None or any(
        ((aid ^ fid) & mask) == 0 and (fext is None or fext == ext) for fid, mask, fext in flt
    )


class _Ring:
    """One receive buffer, memory-mapped (see the module docstring for the layout).

    The owner creates it (:meth:`create`) and reads it; senders open it (:meth:`open`) and
    write into it while they hold the channel's bus lock, so there is one writer at a time.
    """

    __slots__ = ("mm", "n", "path")

    def __init__(self, path: str, mm: mmap.mmap, n: int) -> None:
        self.path, self.mm, self.n = path, mm, n

    @classmethod
    def create(cls, path: str, n: int) -> _Ring:
        """Create a new ring of ``n`` slots at ``path`` (``O_EXCL``: never someone else's).

        The memory is a file in ``/dev/shm`` (tmpfs) where there is one, and ``path`` a
        symbolic link to it: a shared mapping of a file on a disk file system is written back
        to the disk, and a write to a page under write-back waits for it (milliseconds). The
        pages are touched here, so that no frame pays a page fault.
        """
        size = _RING_HEADER + n * SLOT_FORMAT.size
        backing = _shm_file(path)
        target = backing or path
        fd = os.open(target, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.ftruncate(fd, size)
            mm = mmap.mmap(fd, size)
            zeros = bytes(1 << 16)
            for off in range(0, size, len(zeros)):
                mm[off : off + len(zeros)] = zeros[: size - off]
            _RING_HEAD.pack_into(
                mm, 0, _RING_MAGIC, _RING_VERSION, n, SLOT_FORMAT.size, os.getpid()
            )
            if backing is not None:
                os.symlink(backing, path)
        except BaseException:
            os.close(fd)
            with contextlib.suppress(OSError):
                os.unlink(target)
            raise
        os.close(fd)
        return cls(path, mm, n)

    @classmethod
    def open(cls, path: str) -> _Ring | None:
        """Map a peer's ring, or None if it is missing or of another layout."""
        try:
            fd = os.open(path, os.O_RDWR)
        except OSError:
            return None
        try:
            size = os.fstat(fd).st_size
            if size < _RING_HEADER:
                return None
            mm = mmap.mmap(fd, size)
        except OSError:
            return None
        finally:
            os.close(fd)
        magic, version, n, slot, _pid = _RING_HEAD.unpack_from(mm, 0)
        if (
            magic != _RING_MAGIC
            or version != _RING_VERSION
            or slot != SLOT_FORMAT.size
            or size != _RING_HEADER + n * slot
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
        w, lost = _U64x2.unpack_from(mm, _OFF_WRITE)
        if w - _U64.unpack_from(mm, _OFF_READ)[0] >= self.n:
            _U64.pack_into(mm, _OFF_LOST, lost + 1)
            return -1
        off = _RING_HEADER + (w % self.n) * SLOT_FORMAT.size
        _SLOT_HEAD.pack_into(mm, off, lost, ts, pid, bus_id)
        mm[off + _SLOT_HEAD.size : off + SLOT_FORMAT.size] = wire
        _U64.pack_into(mm, _OFF_WRITE, w + 1)
        return w

    def put_raw(self, length: int, aid: int, data: bytes, ts: float, pid: int, bus_id: int) -> int:
        """:meth:`put` of a classic data frame with an 11-bit id: the slot in one step."""
        mm = self.mm
        w, lost = _U64x2.unpack_from(mm, _OFF_WRITE)
        if w - _U64.unpack_from(mm, _OFF_READ)[0] >= self.n:
            _U64.pack_into(mm, _OFF_LOST, lost + 1)
            return -1
        off = _RING_HEADER + (w % self.n) * SLOT_FORMAT.size
        SLOT_FORMAT.pack_into(
            mm, off, lost, ts, pid, bus_id, WIRE_VERSION, 0, length, 0, aid, data
        )
        _U64.pack_into(mm, _OFF_WRITE, w + 1)
        return w

    def read_index(self) -> int:
        """The owner's read index (how far it has read)."""
        return _U64.unpack_from(self.mm, _OFF_READ)[0]

    def close(self) -> None:
        with contextlib.suppress(BufferError, ValueError):
            self.mm.close()


_SKIP = object()  # a slot that was read but yields no message (filtered, malformed)


def _malformed(
    version: int, reserved: int, flags: int, length: int, aid: int, is_fd: bool,
    is_remote: bool, is_extended: bool,
) -> bool:  # fmt: skip
    """A slot that no sender of this wire version writes (both receive paths check it)."""
    return bool(
        version != WIRE_VERSION
        or reserved
        or flags & ~_FLAGS_KNOWN
        or length > (64 if is_fd else 8)
        or (is_fd and is_remote)
        or aid > (0x1FFFFFFF if is_extended else 0x7FF)
    )


class UnixCanBus(can.BusABC):
    """python-can bus over shared-memory rings in one directory (see the module docs).

    Parameters
    ----------
    channel
        Directory path (contains ``"/"``) or channel name (see :func:`channel_directory`).
    can_filters
        python-can acceptance filters. They are published so that senders skip this bus for
        frames it would drop, and applied again on receipt. Error frames pass every filter
        (as SocketCAN's error mask is apart from its filters).
    receive_own_messages
        Also receive the frames this bus sends (``msg.is_rx`` is False for them), in their
        place in the bus order.
    fd
        Allow sending CAN FD frames. Received FD frames are always delivered.
    rx_buffer_frames
        Depth of this bus's receive buffer in frames (16 to 4194304, default 16384).
    ignore_rx_error_frames
        Do not deliver the error frames of receive overruns (they are still counted).
    **kwargs
        Other python-can arguments (``bitrate``, ``data_bitrate``, ``single_handle``, ...) are
        accepted and ignored: the socket transport has no bit timing.

    Attributes
    ----------
    tx_frames : int
        Frames passed to :meth:`send`.
    tx_dropped : int
        Deliveries lost because a receiver's buffer was full (one per frame and receiver).
    rx_frames : int
        Frames received.
    rx_overruns : int
        Gaps in the received frames: receive overruns of this bus (each one error frame).
    rx_lost : int
        Frames lost in those gaps.
    rx_malformed : int
        Ring slots rejected (invalid fields).
    peers_lost : int
        Peers removed because their socket was gone.
    rx_buffer_frames : int
        Depth of the receive buffer.

    Notes
    -----
    :meth:`send` may be called from several threads; receive from one thread at a time (as
    :class:`can.Notifier` does). Do not use a bus in a process forked after it was opened
    (the bus lock is per open file, which a fork shares): open a new one there.

    Raises
    ------
    UnixCanInitializationError
        If the channel directory cannot be created or used, the socket path is too long, or
        ``rx_buffer_frames`` is out of range.
    """

    def __init__(
        self,
        channel: str | os.PathLike[str] | None = None,
        can_filters: CanFilters | None = None,
        receive_own_messages: bool = False,
        fd: bool = False,
        rx_buffer_frames: int = DEFAULT_RX_BUFFER_FRAMES,
        ignore_rx_error_frames: bool = False,
        **kwargs: Any,
    ) -> None:
        self._sock: socket.socket | None = None
        self._ring: _Ring | None = None
        self._dir_fd: int | None = None
        self._own_path: str = ""
        if channel is None:
            raise UnixCanInitializationError(
                "immhil_unix needs a channel: a name (e.g. 'immhil0') or a directory path"
            )
        n = rx_buffer_frames
        if (
            isinstance(n, bool)
            or not isinstance(n, int)
            or not (_RX_BUFFER_LIMITS[0] <= n <= _RX_BUFFER_LIMITS[1])
        ):
            raise UnixCanInitializationError(
                f"rx_buffer_frames must be an integer from {_RX_BUFFER_LIMITS[0]} to "
                f"{_RX_BUFFER_LIMITS[1]}, got {rx_buffer_frames!r}"
            )
        self.directory = channel_directory(channel)
        self.channel = os.fspath(channel)
        self.receive_own_messages = bool(receive_own_messages)
        self.ignore_rx_error_frames = bool(ignore_rx_error_frames)
        self.rx_buffer_frames = n
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self._state = BusState.ACTIVE
        self.tx_frames = 0
        self.tx_dropped = 0
        self.rx_frames = 0
        self.rx_overruns = 0
        self.rx_lost = 0
        self.rx_malformed = 0
        self.peers_lost = 0
        self._pid = os.getpid()
        self._bus_id = secrets.randbits(32)
        self._tx_lock = threading.Lock()
        self._rd = 0  # read index of the own ring (mirrors the one in the ring)
        self._polling = False  # recv_raw(0) announced in the ring that it polls
        self._seen_lost = 0  # drop count of the own ring already reported
        self._gap_at = -1  # read index at the last reported gap (see _overrun)
        self._wbuf = bytearray(64)
        self._peers: tuple[str, ...] = ()
        self._peer_rings: tuple[_Ring, ...] = ()
        self._peer_filters: tuple[tuple[tuple[int, int, bool | None], ...] | None, ...] = ()
        self._dir_mtime_ns: int | None = None
        self._peers_racy = True
        self._prepare_directory()
        _sweep_shm()
        try:
            self._dir_fd = os.open(self.directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        except OSError as err:
            raise UnixCanInitializationError(
                f"channel {self.channel!r}: cannot open {self.directory}: {err.strerror or err}"
            ) from err
        try:
            self._sock = self._bind(n)
            self.channel_info = f"immhil_unix shared-memory bus in {self.directory}"
            super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)
        except BaseException:
            self.shutdown()
            raise

    # -- set-up -------------------------------------------------------------------------------

    def _prepare_directory(self) -> None:
        """Create the channel directory (mode 0700) or check that an existing one is usable."""
        directory = self.directory
        if "/" not in self.channel:
            self._prepare_base(directory.parent)
        try:
            directory.mkdir(mode=0o700, parents=True, exist_ok=True)
        except FileExistsError as err:
            raise UnixCanInitializationError(
                f"channel {self.channel!r}: {directory} exists and is not a directory"
            ) from err
        except OSError as err:
            raise UnixCanInitializationError(
                f"channel {self.channel!r}: cannot create directory {directory}: "
                f"{err.strerror or err}"
            ) from err
        try:
            st = os.stat(directory)
        except OSError as err:
            raise UnixCanInitializationError(
                f"channel {self.channel!r}: cannot stat {directory}: {err.strerror or err}"
            ) from err
        if not stat.S_ISDIR(st.st_mode):
            raise UnixCanInitializationError(
                f"channel {self.channel!r}: {directory} is not a directory"
            )
        if hasattr(os, "geteuid") and st.st_uid != os.geteuid():
            raise UnixCanInitializationError(
                f"channel {self.channel!r}: {directory} belongs to uid {st.st_uid}, not to this "
                "user; channels are per user (choose another channel name or path)"
            )
        if not os.access(directory, os.R_OK | os.W_OK | os.X_OK):
            raise UnixCanInitializationError(
                f"channel {self.channel!r}: no read/write access to {directory} "
                "(it belongs to another user?)"
            )

    def _prepare_base(self, base: Path) -> None:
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
                f"channel {self.channel!r}: cannot create {base}: {err.strerror or err}"
            ) from err

    def _bind(self, n: int) -> socket.socket:
        """Create this bus's ring, then bind its wake-up socket next to it.

        The ring exists before the socket: a sender that finds the socket finds the ring.
        """
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        try:
            for _attempt in range(8):
                stem = os.path.join(self.directory, f"{self._pid}-{secrets.token_hex(4)}")
                path = stem + _SOCKET_SUFFIX
                if len(os.fsencode(path)) > _SUN_PATH_MAX:
                    raise UnixCanInitializationError(
                        f"channel {self.channel!r}: socket path {path!r} is longer than the "
                        f"{_SUN_PATH_MAX} bytes AF_UNIX allows; use a shorter directory"
                    )
                try:
                    ring = _Ring.create(stem + _RING_SUFFIX, n)
                except FileExistsError:
                    continue
                except OSError as err:
                    raise UnixCanInitializationError(
                        f"channel {self.channel!r}: cannot create the receive buffer "
                        f"{stem + _RING_SUFFIX}: {err.strerror or err}"
                    ) from err
                try:
                    sock.bind(path)
                except OSError as err:
                    ring.close()
                    _unlink_ring(stem)  # the socket file is not ours
                    if err.errno == errno.EADDRINUSE:
                        continue
                    raise UnixCanInitializationError(
                        f"channel {self.channel!r}: cannot bind {path}: {err.strerror or err}"
                    ) from err
                self._ring, self._own_path = ring, path
                return sock
            raise UnixCanInitializationError(
                f"channel {self.channel!r}: no free socket name in {self.directory}"
            )
        except BaseException:
            sock.close()
            raise

    # -- peers --------------------------------------------------------------------------------

    def _current_peers(self) -> tuple[str, ...]:
        """Return the cached peer paths, re-reading the directory only when it changed."""
        try:
            mtime_ns = os.stat(self.directory).st_mtime_ns
        except OSError as err:
            raise UnixCanOperationError(
                f"channel directory {self.directory} is gone: {err.strerror or err}"
            ) from err
        if mtime_ns != self._dir_mtime_ns or self._peers_racy:
            self._refresh_peers(mtime_ns)
        return self._peers

    def _refresh_peers(self, mtime_ns: int) -> None:
        """Re-read the sockets of the channel directory; map the rings of new peers."""
        try:
            names = os.listdir(self.directory)
        except OSError as err:
            raise UnixCanOperationError(
                f"cannot list channel directory {self.directory}: {err.strerror or err}"
            ) from err
        own = self._own_path
        paths = sorted(
            p
            for p in (os.path.join(self.directory, n) for n in names if n.endswith(_SOCKET_SUFFIX))
            if p != own
        )
        if self.receive_own_messages and own:
            paths.append(own)
        known = dict(zip(self._peers, self._peer_rings, strict=True))
        peers, rings = [], []
        for path in paths:
            if path == own:
                ring = self._ring
            else:
                ring = known.pop(path, None) or _Ring.open(_stem(path) + _RING_SUFFIX)
            if ring is not None:
                peers.append(path)
                rings.append(ring)
        for path, ring in known.items():  # peers that are gone
            if path != own:
                ring.close()
        self._peers, self._peer_rings = tuple(peers), tuple(rings)
        self._peer_filters = tuple(_read_filters(_stem(p) + _FILTER_SUFFIX) for p in self._peers)
        self._dir_mtime_ns = mtime_ns
        # A change in the same timestamp tick as the one we saw would not move the mtime.
        window = _RACY_WINDOW_NS if mtime_ns % 1_000_000_000 == 0 else _RACY_WINDOW_FINE_NS
        self._peers_racy = time.time_ns() - mtime_ns < window

    def _drop_peer(self, path: str, err: OSError) -> None:
        """Remove a dead peer from the cache and unlink its stale files."""
        keep = [i for i, p in enumerate(self._peers) if p != path]
        for i, p in enumerate(self._peers):
            if p == path and p != self._own_path:
                self._peer_rings[i].close()
        self._peers = tuple(self._peers[i] for i in keep)
        self._peer_rings = tuple(self._peer_rings[i] for i in keep)
        self._peer_filters = tuple(self._peer_filters[i] for i in keep)
        self._peers_racy = True
        self.peers_lost += 1
        if err.errno == errno.ECONNREFUSED and path != self._own_path:
            _unlink_files(_stem(path))  # nobody is bound to the socket: its owner is gone
        logger.debug("peer %s dropped: %s", path, err.strerror or err)

    @property
    def peers(self) -> tuple[str, ...]:
        """The socket paths of the buses that the next frame will be sent to."""
        self._check_open()
        return self._current_peers()

    # -- python-can contract ------------------------------------------------------------------

    def _check_open(self) -> socket.socket:
        sock = self._sock
        if sock is None:
            raise UnixCanOperationError(f"bus on {self.directory} is shut down")
        return sock

    def _pack(self, msg: can.Message) -> bytes:
        """Pack a python-can message into the frame part of a slot."""
        data = bytes(msg.data) if msg.data is not None else b""
        flags = 0
        if msg.is_extended_id:
            flags |= _FLAG_EXTENDED
            id_max = 0x1FFFFFFF
        else:
            id_max = 0x7FF
        if not 0 <= msg.arbitration_id <= id_max:
            raise UnixCanOperationError(
                f"arbitration id 0x{msg.arbitration_id:X} out of range for a "
                f"{'29' if msg.is_extended_id else '11'}-bit id"
            )
        if msg.is_error_frame:
            flags |= _FLAG_ERROR
        if msg.is_fd:
            if self._can_protocol is CanProtocol.CAN_20:
                raise UnixCanOperationError("CAN FD frame on a bus opened without fd=True")
            if msg.is_remote_frame:
                raise UnixCanOperationError("CAN FD has no remote frames")
            flags |= _FLAG_FD
            if msg.bitrate_switch:
                flags |= _FLAG_BRS
            if msg.error_state_indicator:
                flags |= _FLAG_ESI
            if len(data) > 64:
                raise UnixCanOperationError(f"CAN FD frame with {len(data)} > 64 data bytes")
            length = next(n for n in _FD_LENGTHS if n >= len(data))
            data = data.ljust(length, b"\0")
        elif msg.is_remote_frame:
            flags |= _FLAG_REMOTE
            length = msg.dlc
            data = b""
            if not 0 <= length <= 8:
                raise UnixCanOperationError(f"remote frame with DLC {length} > 8")
        else:
            length = len(data)
            if length > 8:
                raise UnixCanOperationError(f"classic CAN frame with {length} > 8 data bytes")
        return WIRE_FORMAT.pack(WIRE_VERSION, flags, length, 0, msg.arbitration_id, data)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Put a frame on the bus: into every receiver's buffer, in bus order, never waiting.

        Parameters
        ----------
        msg
            The frame.
        timeout
            Ignored: sends never wait for a receiver. A receiver with a full buffer loses
            the frame (it gets an overrun error frame) and :attr:`tx_dropped` counts it. The
            only wait is for the bus lock, held by another sender for microseconds.

        Raises
        ------
        UnixCanOperationError
            If the bus is shut down or passive, the frame is invalid, or a wake-up fails for a
            reason other than a queued wake-up or a vanished receiver.
        """
        sock = self._check_open()
        if self._state is BusState.PASSIVE:
            raise UnixCanOperationError("bus is passive (listen only): cannot send")
        wire = self._pack(msg)
        self._wake(sock, self._deliver(msg.arbitration_id, msg.is_extended_id, wire, 0, b""))

    def send_raw(self, arbitration_id: int, data: bytes | bytearray) -> None:
        """:meth:`send` of a classic CAN data frame with an 11-bit id, without a message.

        The same slot in every receiver's buffer, in bus order, with the same lock, timestamp,
        filters, wake-ups and counters as ``send(can.Message(arbitration_id=arbitration_id,
        data=data, is_extended_id=False))``; for the cyclic frames of a 1 kHz loop.

        Parameters
        ----------
        arbitration_id
            The 11-bit id (0..0x7FF).
        data
            0 to 8 data bytes (bytes or bytearray; it is copied into the buffers at once, so
            a preallocated bytearray may be refilled after the call).

        Raises
        ------
        UnixCanOperationError
            As :meth:`send`; also for an id beyond 11 bits or more than 8 bytes.
        """
        sock = self._check_open()
        if self._state is BusState.PASSIVE:
            raise UnixCanOperationError("bus is passive (listen only): cannot send")
        length = len(data)
        if length > 8 or not 0 <= arbitration_id <= 0x7FF:
            raise UnixCanOperationError(
                f"send_raw takes an 11-bit id and 0..8 bytes, got 0x{arbitration_id:X} with "
                f"{length} bytes (send() a can.Message for other frames)"
            )
        if not isinstance(data, (bytes, bytearray)):
            data = bytes(data)
        woken = self._deliver(arbitration_id, False, None, length, data)
        if woken:
            self._wake(sock, woken)

    def _deliver(
        self, aid: int, ext: bool, wire: bytes | None, length: int, data: bytes | bytearray
    ) -> list[tuple[str, _Ring, int]]:
        """Write a frame (``wire``, or with None the classic frame ``length``, ``aid``,
        ``data``) into every receiver's buffer under the bus lock; the receivers to wake."""
        woken = []
        with self._tx_lock:  # flock does not exclude the threads of one open file
            peers = self._current_peers()
            rings, filters = self._peer_rings, self._peer_filters
            fcntl.flock(self._dir_fd, fcntl.LOCK_EX)  # the bus is ours: arbitration won
            try:
                ts = time.time()
                pid, bus_id = self._pid, self._bus_id
                for path, ring, flt in zip(peers, rings, filters, strict=True):
                    if flt is not None and not _accepts(flt, aid, ext):
                        continue  # it would drop the frame: do not buffer it, do not wake it
                    if wire is None:
                        index = ring.put_raw(length, aid, data, ts, pid, bus_id)
                    else:
                        index = ring.put(wire, ts, pid, bus_id)
                    if index < 0:
                        self.tx_dropped += 1
                    else:
                        woken.append((path, ring, index))
            finally:
                fcntl.flock(self._dir_fd, fcntl.LOCK_UN)
            self.tx_frames += 1
        return woken

    def _wake(self, sock: socket.socket, woken: list[tuple[str, _Ring, int]]) -> None:
        """Wake the receivers that may be asleep (those that had read everything before)."""
        now = time.monotonic()
        for path, ring, index in woken:
            # A receiver that has not read up to this frame has older ones to read: it is
            # awake or already woken; one that polls (recv_raw) looks without a wake-up. (The
            # unlock above orders our write before this read; the receiver clears its polling
            # time before it looks once more and blocks.)
            read, polling_until = _READ_POLL.unpack_from(ring.mm, _OFF_READ)
            if read < index or polling_until > now:
                continue
            try:
                sock.sendto(_WAKE, socket.MSG_DONTWAIT, path)
            except OSError as err:
                if err.errno in _FULL_ERRNOS:
                    continue  # wake-ups are queued there already
                if err.errno in _DEAD_ERRNOS:
                    self._drop_peer(path, err)
                    continue
                raise UnixCanOperationError(
                    f"wake-up of {path} failed: {err.strerror or err}"
                ) from err

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """Receive one frame from the own ring.

        Parameters
        ----------
        timeout
            Seconds to wait; None blocks, 0 polls.

        Returns
        -------
        tuple
            ``(message or None on timeout, True)``: the acceptance filters are applied here.
        """
        sock = self._check_open()
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            msg = self._take()
            if msg is _SKIP:
                continue
            if msg is not None:
                return msg, True
            # Read everything: take the wake-ups, then look again (a frame may have come
            # between the look and the wake-ups; its wake-up is then gone, so wake ourselves
            # to keep fileno() readable while frames wait).
            if self._polling:
                self._stop_polling()
            self._drain_wakes(sock)
            if self._pending():
                self._wake_self(sock)
                continue
            if deadline is None:
                wait = _RESCAN_S
            else:
                wait = deadline - time.monotonic()
                if wait <= 0.0:
                    return None, True
                wait = min(wait, _RESCAN_S)
            try:
                select.select([sock], [], [], wait)
            except (OSError, ValueError) as err:
                raise UnixCanOperationError(f"select on {self.directory} failed") from err

    def recv_raw(self, timeout: float | None = 0.0) -> tuple[int, int, bytes, float] | None:
        """:meth:`recv` without a message: the next frame as ``(can_id, dlc, data, timestamp)``.

        The same frames in the same order as ``recv`` (filters, overrun error frames, the
        counters); ``can_id`` is the id with :data:`RAW_EFF_FLAG`, :data:`RAW_RTR_FLAG`,
        :data:`RAW_ERR_FLAG` or :data:`RAW_FD_FLAG` set for such frames (a classic data frame
        with an 11-bit id: the id itself), ``data`` its ``dlc`` bytes (empty for a remote
        frame), ``timestamp`` the bus timestamp. ``msg.is_rx`` has no counterpart.

        Parameters
        ----------
        timeout
            Seconds to wait; None blocks; 0 (default) polls: an empty poll makes no system
            call, and announces in the ring that this bus polls, so that for the next 2 ms
            senders do not wake it (a wake-up is a system call of the sender's; a receive that
            waits, ``recv_raw`` or ``recv``, ends that first). So, after polling, wait in a
            receive, not in ``select`` on :meth:`fileno` alone.

        Returns
        -------
        tuple or None
            The frame, or None on timeout.
        """
        deadline = None
        while True:
            got = self._take_raw()
            if got is _SKIP:
                continue
            if got is not None:
                return got
            if timeout == 0.0:
                # polling: senders need not wake this bus for a while (_POLL_WINDOW_S)
                until = time.monotonic() + _POLL_WINDOW_S
                _F64.pack_into(self._ring.mm, _OFF_POLL, until)
                self._polling = True
                return None
            # as _recv_internal: no longer polling, the wake-ups, then look again (see there)
            sock = self._check_open()
            if self._polling:
                self._stop_polling()
            self._drain_wakes(sock)
            if self._pending():
                self._wake_self(sock)
                continue
            if deadline is None and timeout is not None:
                deadline = time.monotonic() + timeout
            if deadline is None:
                wait = _RESCAN_S
            else:
                wait = deadline - time.monotonic()
                if wait <= 0.0:
                    return None
                wait = min(wait, _RESCAN_S)
            try:
                select.select([sock], [], [], wait)
            except (OSError, ValueError) as err:
                raise UnixCanOperationError(f"select on {self.directory} failed") from err

    def _stop_polling(self) -> None:
        """Senders wake this bus again (before it looks at its ring once more and blocks)."""
        _F64.pack_into(self._ring.mm, _OFF_POLL, 0.0)
        self._polling = False

    def _take_raw(self) -> Any:
        """:meth:`_take` as a tuple ``(can_id, dlc, data, timestamp)``, :data:`_SKIP` or None."""
        ring = self._ring
        if ring is None:
            self._check_open()
        mm, r = ring.mm, self._rd
        w, lost = _U64x2.unpack_from(mm, _OFF_WRITE)
        if w <= r and (lost <= self._seen_lost or self._nothing_before_the_gap(mm, r)):
            return self._overrun_raw(lost) if lost > self._seen_lost else None
        off = _RING_HEADER + (r % ring.n) * SLOT_FORMAT.size
        lost, ts, _pid, _bus, version, flags, length, reserved, aid = _SLOT_FIELDS.unpack_from(
            mm, off
        )
        if lost > self._seen_lost:
            return self._overrun_raw(lost)  # the gap comes before this frame
        # the data out of the slot before the read index frees it for the senders
        data = mm[off + _DATA_AT : off + _DATA_AT + length]  # (malformed lengths are dropped)
        self._rd = r + 1
        _U64.pack_into(mm, _OFF_READ, r + 1)
        if flags:
            return self._odd_raw(r, data, ts, version, flags, length, reserved, aid)
        if version != WIRE_VERSION or reserved or length > 8 or aid > 0x7FF:
            self.rx_malformed += 1
            logger.debug("malformed slot %d on %s", r, self.directory)
            return _SKIP
        self.rx_frames += 1
        if self._filters is not None and not self._raw_matches(aid, False):
            return _SKIP
        return aid, length, data, ts

    def _odd_raw(
        self, r: int, data: bytes, ts: float, version: int, flags: int, length: int,
        reserved: int, aid: int,
    ) -> Any:  # fmt: skip
        """A slot with flags (extended, remote, error, FD) for :meth:`recv_raw`."""
        is_fd = bool(flags & _FLAG_FD)
        is_remote = bool(flags & _FLAG_REMOTE)
        is_extended = bool(flags & _FLAG_EXTENDED)
        if _malformed(version, reserved, flags, length, aid, is_fd, is_remote, is_extended):
            self.rx_malformed += 1
            logger.debug("malformed slot %d on %s", r, self.directory)
            return _SKIP
        self.rx_frames += 1
        if self._filters is not None and not self._raw_matches(aid, is_extended):
            return _SKIP
        can_id = aid
        for bit, flag in _RAW_FLAGS:
            if flags & bit:
                can_id |= flag
        return can_id, length, b"" if is_remote else data, ts

    def _raw_matches(self, aid: int, ext: bool) -> bool:
        """python-can's acceptance filters (:meth:`can.BusABC._matches_filters`) for an id."""
        for f in self._filters or ():
            if "extended" in f and f["extended"] != ext:
                continue
            if (f["can_id"] ^ aid) & f["can_mask"] == 0:
                return True
        return self._filters is None

    @staticmethod
    def _nothing_before_the_gap(mm: Any, r: int) -> bool:
        """Whether a grown drop count, read while the ring looked empty at read index ``r``,
        is a gap after every frame read so far: the write index read once more is still ``r``.

        Senders may fill the ring and drop a frame between the reader's look at the write
        index and its look at the drop count (a receiver descheduled there for as long as its
        buffer takes to fill: seen in CI, with a 64-frame buffer). The frames written before
        the drop are then in the ring, and the gap comes after them, where their successor's
        slot (its ``lost`` field) reports it. A drop needs a full ring, so while nothing was
        written beyond ``r`` every drop came after the frames already read.
        """
        return _U64.unpack_from(mm, _OFF_WRITE)[0] <= r

    def _overrun_raw(self, lost: int) -> Any:
        """:meth:`_overrun` as a tuple: the overrun error frame's ``can_id``, dlc, data."""
        msg = self._overrun(lost)
        if msg is _SKIP:
            return _SKIP
        return RAW_ERR_FLAG | msg.arbitration_id, msg.dlc, bytes(msg.data), msg.timestamp

    def _pending(self) -> bool:
        """Whether the own ring holds frames not read yet (or an unreported gap)."""
        mm = self._ring.mm
        return (
            _U64.unpack_from(mm, _OFF_WRITE)[0] > self._rd
            or _U64.unpack_from(mm, _OFF_LOST)[0] > self._seen_lost
        )

    def _drain_wakes(self, sock: socket.socket) -> None:
        buf = self._wbuf
        while True:
            try:
                sock.recv_into(buf, len(buf), socket.MSG_DONTWAIT)
            except BlockingIOError:
                return
            except OSError as err:
                raise UnixCanOperationError(
                    f"receive on {self.directory} failed: {err.strerror or err}"
                ) from err

    def _wake_self(self, sock: socket.socket) -> None:
        with contextlib.suppress(OSError):
            sock.sendto(_WAKE, socket.MSG_DONTWAIT, self._own_path)

    def _take(self) -> Any:
        """The next message of the own ring: a frame, an overrun error frame, :data:`_SKIP`
        (read but filtered or malformed) or None (nothing new)."""
        ring = self._ring
        mm, r = ring.mm, self._rd
        w, lost = _U64x2.unpack_from(mm, _OFF_WRITE)
        if w <= r and (lost <= self._seen_lost or self._nothing_before_the_gap(mm, r)):
            return self._overrun(lost) if lost > self._seen_lost else None
        off = _RING_HEADER + (r % ring.n) * SLOT_FORMAT.size
        lost, ts, pid, _bus, version, flags, length, reserved, aid, data = SLOT_FORMAT.unpack_from(
            mm, off
        )
        if lost > self._seen_lost:
            return self._overrun(lost)  # the gap comes before this frame
        self._rd = r + 1
        _U64.pack_into(mm, _OFF_READ, r + 1)
        is_fd = bool(flags & _FLAG_FD)
        is_remote = bool(flags & _FLAG_REMOTE)
        is_extended = bool(flags & _FLAG_EXTENDED)
        if _malformed(version, reserved, flags, length, aid, is_fd, is_remote, is_extended):
            self.rx_malformed += 1
            logger.debug("malformed slot %d on %s", r, self.directory)
            return _SKIP
        self.rx_frames += 1
        msg = can.Message(
            timestamp=ts,
            arbitration_id=aid,
            is_extended_id=is_extended,
            is_remote_frame=is_remote,
            is_error_frame=bool(flags & _FLAG_ERROR),
            is_fd=is_fd,
            bitrate_switch=bool(flags & _FLAG_BRS),
            error_state_indicator=bool(flags & _FLAG_ESI),
            dlc=length,
            data=None if is_remote else data[:length],
            channel=self.channel,
            is_rx=pid != self._pid,
        )
        # Filtered here rather than in BusABC.recv, so that recv(0) skips non-matching frames
        # that are queued before a matching one instead of returning None.
        return msg if self._matches_filters(msg) else _SKIP

    def _overrun(self, lost: int) -> Any:
        """Report a gap of ``lost - seen`` frames: count it, return the error frame.

        Frames lost right after a reported gap, with no frame read in between, belong to that
        gap: they are counted in :attr:`rx_lost`, without a second error frame. That happens
        when a sender saw the ring full, decided to drop its frame and was descheduled before
        it counted the drop, while the receiver emptied the ring and reported the drops
        counted so far (seen in the CI's 64-frame logger: two error frames in a row).
        """
        gap = lost - self._seen_lost
        self._seen_lost = lost
        self.rx_lost += gap
        if self._rd == self._gap_at:
            logger.debug("receive overrun on %s: %d more frames lost", self.directory, gap)
            return _SKIP
        self._gap_at = self._rd
        self.rx_overruns += 1
        logger.debug("receive overrun on %s: %d frames lost", self.directory, gap)
        if self.ignore_rx_error_frames:
            return _SKIP
        return overrun_frame(self.channel, time.time())

    def fileno(self) -> int:
        """Return the wake-up socket's file descriptor (readable when frames are waiting)."""
        return self._check_open().fileno()

    @property
    def state(self) -> BusState:
        """ACTIVE, or PASSIVE (listen only: :meth:`send` raises)."""
        return self._state

    @state.setter
    def state(self, new_state: BusState) -> None:
        if new_state not in (BusState.ACTIVE, BusState.PASSIVE):
            raise UnixCanOperationError(f"unsupported bus state {new_state!r}")
        self._state = new_state

    def flush_tx_buffer(self) -> None:
        """Nothing to flush: frames are in the receivers' buffers when send returns."""

    def _apply_filters(self, filters: CanFilters | None) -> None:
        """Publish the receive filters next to the socket, so senders can skip this bus.

        The filters live in ``<stem>.flt`` (JSON ``[[can_id, can_mask, extended|null],
        ...]``, written atomically); a sender that reads them neither buffers a frame this bus
        would drop nor wakes it for one (waking a thread costs 0.1-0.4 ms on a virtual
        machine). Receive-side filtering stays as the backstop.
        """
        if not self._own_path:
            return
        path = _stem(self._own_path) + _FILTER_SUFFIX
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

    def shutdown(self) -> None:
        """Close the socket and the buffers and unlink the files; safe to call more than once."""
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()
            _unlink_files(_stem(self._own_path))
        for ring in self._peer_rings:
            if ring is not self._ring:
                ring.close()
        self._peers, self._peer_rings, self._peer_filters = (), (), ()
        ring, self._ring = self._ring, None
        if ring is not None:
            ring.close()
        fd, self._dir_fd = self._dir_fd, None
        if fd is not None:
            os.close(fd)
        super().shutdown()

    @staticmethod
    def _detect_available_configs() -> Sequence[AutoDetectedConfig]:
        """List the named channels under the default base directory with a live bus on them.

        A socket file counts when a process is bound to it (``connect`` succeeds); files that
        a killed process left behind do not.
        """
        base = Path(tempfile.gettempdir()) / _BASE_DIRNAME
        configs: list[AutoDetectedConfig] = []
        try:
            entries = sorted(base.iterdir())
        except OSError:
            return configs
        for entry in entries:
            try:
                if entry.is_dir() and any(
                    _is_live(p) for p in entry.iterdir() if p.suffix == _SOCKET_SUFFIX
                ):
                    configs.append({"interface": "immhil_unix", "channel": entry.name})
            except OSError:
                continue
        return configs


def direct_path(bus: object) -> UnixCanBus | None:
    """``bus`` if its cyclic frames may take the direct path (:meth:`UnixCanBus.send_raw`,
    :meth:`UnixCanBus.recv_raw`): an ``immhil_unix`` bus whose ``send`` and ``recv`` are its
    own; None for any other bus, and for one whose ``send`` or ``recv`` is replaced on the
    instance (a spy, a wrapper): those go through python-can's API."""
    if not isinstance(bus, UnixCanBus):
        return None
    own = vars(bus)
    return None if "send" in own or "recv" in own else bus


def _shm_file(ring_path: str) -> str | None:
    """A new file name in ``/dev/shm`` for a ring, or None where there is no such directory."""
    if not (os.path.isdir(_SHM_DIR) and os.access(_SHM_DIR, os.W_OK | os.X_OK)):
        return None
    uid = os.geteuid() if hasattr(os, "geteuid") else 0
    name = f"{_SHM_PREFIX}{uid}-{secrets.token_hex(6)}-{os.path.basename(ring_path)}"
    return os.path.join(_SHM_DIR, name)


def _sweep_shm() -> None:
    """Remove the rings in ``/dev/shm`` of this user whose owner process is gone.

    A killed bus leaves its ring behind; its peers remove it when they find its socket dead,
    but a channel directory that was deleted leaves nobody to do that.
    """
    uid = os.geteuid() if hasattr(os, "geteuid") else 0
    try:
        names = [n for n in os.listdir(_SHM_DIR) if n.startswith(f"{_SHM_PREFIX}{uid}-")]
    except OSError:
        return
    for name in names:
        path = os.path.join(_SHM_DIR, name)
        try:
            with open(path, "rb") as fh:
                head = fh.read(_RING_HEAD.size)
            magic, _v, _n, _slot, pid = _RING_HEAD.unpack(head)
            if magic != _RING_MAGIC:
                continue
            os.kill(pid, 0)
        except ProcessLookupError:
            with contextlib.suppress(OSError):
                os.unlink(path)
        except (OSError, struct.error):
            continue


def _unlink_ring(stem: str) -> None:
    """Unlink a bus's ring and the ring's memory in /dev/shm."""
    ring = stem + _RING_SUFFIX
    try:
        target = os.readlink(ring)
    except OSError:
        target = None
    _unlink(ring, target)


def _unlink_files(stem: str) -> None:
    """Unlink a bus's socket, filter and ring files."""
    _unlink(stem + _SOCKET_SUFFIX, stem + _FILTER_SUFFIX)
    _unlink_ring(stem)


def _unlink(*paths: str | None) -> None:
    for path in paths:
        if path is None:
            continue
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass
        except OSError:
            logger.debug("could not unlink %s", path, exc_info=True)


def _stem(sock_path: str) -> str:
    """The common stem of a bus's files: its socket path without ``.sock``."""
    return sock_path[: -len(_SOCKET_SUFFIX)]


def _is_live(path: Path) -> bool:
    """Whether a process is bound to the socket file ``path`` (nothing is sent to it)."""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        probe.connect(os.fspath(path))
    except OSError:
        return False
    finally:
        probe.close()
    return True
