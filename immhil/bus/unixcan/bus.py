"""The ``immhil_unix`` bus: :class:`UnixCanBus`, python-can's interface class of the transport.

How the transport works is described in :mod:`immhil.bus.unixcan`. The class holds what is
per bus (its ring, its socket, the peer cache, the counters) and the send and receive paths;
the slot and ring layout are in :mod:`~immhil.bus.unixcan.constants`, the frame packing in
:mod:`~immhil.bus.unixcan.frames`, the ring in :mod:`~immhil.bus.unixcan.ring` and the channel's
files in :mod:`~immhil.bus.unixcan.utils`.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import os
import secrets
import select
import socket
import threading
import time
from collections.abc import Sequence
from typing import Any

import can
from can.bus import BusState, CanProtocol
from can.typechecking import AutoDetectedConfig, CanFilters

from immhil.bus.errframes import overrun_frame
from immhil.bus.unixcan.constants import (
    DATA_AT,
    DEAD_ERRNOS,
    DEFAULT_RX_BUFFER_FRAMES,
    F64,
    FILTER_SUFFIX,
    FLAG_EXTENDED,
    FLAG_FD,
    FLAG_REMOTE,
    FULL_ERRNOS,
    OFF_LOST,
    OFF_POLL,
    OFF_READ,
    OFF_WRITE,
    POLL_WINDOW_S,
    RACY_WINDOW_FINE_NS,
    RACY_WINDOW_NS,
    RAW_ERR_FLAG,
    READ_POLL,
    RESCAN_S,
    RING_HEADER,
    RING_SUFFIX,
    RX_BUFFER_LIMITS,
    SLOT_FIELDS,
    SLOT_FORMAT,
    SOCKET_SUFFIX,
    U64,
    WAKE,
    WIRE_VERSION,
    U64x2,
)
from immhil.bus.unixcan.errors import (
    UnixCanInitializationError,
    UnixCanOperationError,
    UnixCanUnsafePathError,
)
from immhil.bus.unixcan.frames import is_malformed, pack_wire, slot_can_id, slot_message
from immhil.bus.unixcan.ring import Ring, create_receiver, sweep_shm
from immhil.bus.unixcan.utils import (
    FileId,
    accepts,
    channel_directory,
    file_stem,
    find_available_channels,
    open_channel_directory,
    publish_filters,
    raw_matches,
    read_filters,
    unlink_files,
    unlink_if_same,
)

__all__ = ["UnixCanBus", "direct_path"]

logger = logging.getLogger(__name__)

_SKIP = object()  # a slot that was read but yields no message (filtered, malformed)


class UnixCanBus(can.BusABC):
    """python-can bus over shared-memory rings in one directory (see :mod:`immhil.bus.unixcan`).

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
    peers_refused : int
        Sockets in the channel directory whose ring was not taken: not a file that a bus of
        this user made (a link elsewhere, another user's file; a warning names it, once).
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
    UnixCanUnsafePathError
        (an :class:`UnixCanInitializationError`) If another user could change the channel
        directory, the base directory or the way to them (see :func:`open_channel_directory`).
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
        self._ring: Ring | None = None
        self._dir_fd: int | None = None
        self._own_path: str = ""
        self._sock_id: FileId | None = None  # the files this bus made (unlinked at shutdown)
        self._flt_id: FileId | None = None
        if channel is None:
            raise UnixCanInitializationError(
                "immhil_unix needs a channel: a name (e.g. 'immhil0') or a directory path"
            )
        n = rx_buffer_frames
        if (
            isinstance(n, bool)
            or not isinstance(n, int)
            or not (RX_BUFFER_LIMITS[0] <= n <= RX_BUFFER_LIMITS[1])
        ):
            raise UnixCanInitializationError(
                f"rx_buffer_frames must be an integer from {RX_BUFFER_LIMITS[0]} to "
                f"{RX_BUFFER_LIMITS[1]}, got {rx_buffer_frames!r}"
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
        self.peers_refused = 0
        self._refused: set[str] = set()  # socket paths whose ring was refused
        self._last_ts = 0.0  # bus timestamp of the last frame read (the time of a gap)
        self._pid = os.getpid()
        self._bus_id = secrets.randbits(32)
        self._tx_lock = threading.Lock()
        self._rd = 0  # read index of the own ring (mirrors the one in the ring)
        self._polling = False  # recv_raw(0) announced in the ring that it polls
        self._seen_lost = 0  # drop count of the own ring already reported
        self._gap_at = -1  # read index at the last reported gap (see _overrun)
        self._wbuf = bytearray(64)
        self._peers: tuple[str, ...] = ()
        self._peer_rings: tuple[Ring, ...] = ()
        self._peer_filters: tuple[tuple[tuple[int, int, bool | None], ...] | None, ...] = ()
        self._dir_mtime_ns: int | None = None
        self._peers_racy = True
        self._dir_fd = open_channel_directory(self.directory, self.channel)
        sweep_shm()
        try:
            self._sock, self._ring, self._own_path, self._sock_id = create_receiver(
                self.directory, self.channel, self._pid, n
            )
            self.channel_info = f"immhil_unix shared-memory bus in {self.directory}"
            super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)
        except BaseException:
            self.shutdown()
            raise

    # -- set-up -------------------------------------------------------------------------------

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
            for p in (os.path.join(self.directory, n) for n in names if n.endswith(SOCKET_SUFFIX))
            if p != own
        )
        if self.receive_own_messages and own:
            paths.append(own)
        known = dict(zip(self._peers, self._peer_rings, strict=True))
        peers, rings = [], []
        for path in paths:
            if path == own:
                ring = self._ring
            elif path in self._refused:
                continue
            else:
                ring = known.pop(path, None) or self._open_peer(path)
            if ring is not None:
                peers.append(path)
                rings.append(ring)
        for path, ring in known.items():  # peers that are gone
            if path != own:
                ring.close()
        self._peers, self._peer_rings = tuple(peers), tuple(rings)
        self._peer_filters = tuple(read_filters(file_stem(p) + FILTER_SUFFIX) for p in self._peers)
        self._dir_mtime_ns = mtime_ns
        # A change in the same timestamp tick as the one we saw would not move the mtime.
        window = RACY_WINDOW_NS if mtime_ns % 1_000_000_000 == 0 else RACY_WINDOW_FINE_NS
        self._peers_racy = time.time_ns() - mtime_ns < window

    def _open_peer(self, path: str) -> Ring | None:
        """Map the ring of the peer whose socket is ``path``, or None. A ring that is no file of
        a bus of this user (a link elsewhere: :func:`.utils.ring_memory`) is refused with a
        warning, and that peer is not looked at again; a missing ring is looked for again at
        the next look at the directory."""
        try:
            return Ring.open(file_stem(path) + RING_SUFFIX)
        except UnixCanUnsafePathError as err:
            self._refused.add(path)
            self.peers_refused += 1
            logger.warning("immhil_unix channel %r: %s", self.channel, err)
            return None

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
            unlink_files(file_stem(path))  # nobody is bound to the socket: its owner is gone
        logger.debug("peer %s dropped: %s", path, err.strerror or err)

    @property
    def peers(self) -> tuple[str, ...]:
        """The socket paths of the buses that the next frame will be sent to."""
        self._check_open()
        return self._current_peers()

    # -- python-can contract ------------------------------------------------------------------

    def _own_ring(self) -> Ring:
        """The bus's own receive ring (raises once the bus is shut down)."""
        ring = self._ring
        if ring is None:
            raise UnixCanOperationError(f"bus on {self.directory} is shut down")
        return ring

    def _check_open(self) -> socket.socket:
        sock = self._sock
        if sock is None:
            raise UnixCanOperationError(f"bus on {self.directory} is shut down")
        return sock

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
        wire = pack_wire(msg, self._can_protocol is not CanProtocol.CAN_20)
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
    ) -> list[tuple[str, Ring, int]]:
        """Write a frame (``wire``, or with None the classic frame ``length``, ``aid``,
        ``data``) into every receiver's buffer under the bus lock; the receivers to wake."""
        woken = []
        with self._tx_lock:  # flock does not exclude the threads of one open file
            peers = self._current_peers()
            rings, filters = self._peer_rings, self._peer_filters
            dir_fd = self._dir_fd
            if dir_fd is None:
                raise UnixCanOperationError(f"bus on {self.directory} is shut down")
            fcntl.flock(dir_fd, fcntl.LOCK_EX)  # the bus is ours: arbitration won
            try:
                ts = time.time()
                pid, bus_id = self._pid, self._bus_id
                for path, ring, flt in zip(peers, rings, filters, strict=True):
                    if flt is not None and not accepts(flt, aid, ext):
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
                fcntl.flock(dir_fd, fcntl.LOCK_UN)
            self.tx_frames += 1
        return woken

    def _wake(self, sock: socket.socket, woken: list[tuple[str, Ring, int]]) -> None:
        """Wake the receivers that may be asleep (those that had read everything before)."""
        now = time.monotonic()
        for path, ring, index in woken:
            # A receiver that has not read up to this frame has older ones to read: it is
            # awake or already woken; one that polls (recv_raw) looks without a wake-up. (The
            # unlock above orders our write before this read; the receiver clears its polling
            # time before it looks once more and blocks.)
            read, polling_until = READ_POLL.unpack_from(ring.mm, OFF_READ)
            if read < index or polling_until > now:
                continue
            try:
                sock.sendto(WAKE, socket.MSG_DONTWAIT, path)
            except OSError as err:
                if err.errno in FULL_ERRNOS:
                    continue  # wake-ups are queued there already
                if err.errno in DEAD_ERRNOS:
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
                wait = RESCAN_S
            else:
                wait = deadline - time.monotonic()
                if wait <= 0.0:
                    return None, True
                wait = min(wait, RESCAN_S)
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
                # polling: senders need not wake this bus for a while (POLL_WINDOW_S)
                until = time.monotonic() + POLL_WINDOW_S
                F64.pack_into(self._own_ring().mm, OFF_POLL, until)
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
                wait = RESCAN_S
            else:
                wait = deadline - time.monotonic()
                if wait <= 0.0:
                    return None
                wait = min(wait, RESCAN_S)
            try:
                select.select([sock], [], [], wait)
            except (OSError, ValueError) as err:
                raise UnixCanOperationError(f"select on {self.directory} failed") from err

    def _stop_polling(self) -> None:
        """Senders wake this bus again (before it looks at its ring once more and blocks)."""
        F64.pack_into(self._own_ring().mm, OFF_POLL, 0.0)
        self._polling = False

    def _take_raw(self) -> Any:
        """:meth:`_take` as a tuple ``(can_id, dlc, data, timestamp)``, :data:`_SKIP` or None."""
        ring = self._ring
        if ring is None:
            raise UnixCanOperationError(f"bus on {self.directory} is shut down")
        mm, r = ring.mm, self._rd
        w, lost = U64x2.unpack_from(mm, OFF_WRITE)
        if w <= r and (lost <= self._seen_lost or self._nothing_before_the_gap(mm, r)):
            return self._overrun_raw(lost) if lost > self._seen_lost else None
        off = RING_HEADER + (r % ring.n) * SLOT_FORMAT.size
        lost, ts, _pid, _bus, version, flags, length, reserved, aid = SLOT_FIELDS.unpack_from(
            mm, off
        )
        if lost > self._seen_lost:
            return self._overrun_raw(lost)  # the gap comes before this frame
        # the data out of the slot before the read index frees it for the senders
        data = mm[off + DATA_AT : off + DATA_AT + length]  # (malformed lengths are dropped)
        self._rd = r + 1
        U64.pack_into(mm, OFF_READ, r + 1)
        if flags:
            return self._odd_raw(r, data, ts, version, flags, length, reserved, aid)
        if version != WIRE_VERSION or reserved or length > 8 or aid > 0x7FF:
            self.rx_malformed += 1
            logger.debug("malformed slot %d on %s", r, self.directory)
            return _SKIP
        self.rx_frames += 1
        self._last_ts = ts
        if self._filters is not None and not raw_matches(self._filters, aid, False):
            return _SKIP
        return aid, length, data, ts

    def _odd_raw(
        self, r: int, data: bytes, ts: float, version: int, flags: int, length: int,
        reserved: int, aid: int,
    ) -> Any:  # fmt: skip
        """A slot with flags (extended, remote, error, FD) for :meth:`recv_raw`."""
        is_fd = bool(flags & FLAG_FD)
        is_remote = bool(flags & FLAG_REMOTE)
        is_extended = bool(flags & FLAG_EXTENDED)
        if is_malformed(version, reserved, flags, length, aid, is_fd, is_remote, is_extended):
            self.rx_malformed += 1
            logger.debug("malformed slot %d on %s", r, self.directory)
            return _SKIP
        self.rx_frames += 1
        self._last_ts = ts
        if self._filters is not None and not raw_matches(self._filters, aid, is_extended):
            return _SKIP
        return slot_can_id(aid, flags), length, b"" if is_remote else data, ts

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
        return U64.unpack_from(mm, OFF_WRITE)[0] <= r

    def _overrun_raw(self, lost: int) -> Any:
        """:meth:`_overrun` as a tuple: the overrun error frame's ``can_id``, dlc, data."""
        msg = self._overrun(lost)
        if msg is _SKIP:
            return _SKIP
        return RAW_ERR_FLAG | msg.arbitration_id, msg.dlc, bytes(msg.data), msg.timestamp

    def _pending(self) -> bool:
        """Whether the own ring holds frames not read yet (or an unreported gap)."""
        mm = self._own_ring().mm
        return (
            U64.unpack_from(mm, OFF_WRITE)[0] > self._rd
            or U64.unpack_from(mm, OFF_LOST)[0] > self._seen_lost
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
            sock.sendto(WAKE, socket.MSG_DONTWAIT, self._own_path)

    def _take(self) -> Any:
        """The next message of the own ring: a frame, an overrun error frame, :data:`_SKIP`
        (read but filtered or malformed) or None (nothing new)."""
        ring = self._ring
        if ring is None:
            raise UnixCanOperationError(f"bus on {self.directory} is shut down")
        mm, r = ring.mm, self._rd
        w, lost = U64x2.unpack_from(mm, OFF_WRITE)
        if w <= r and (lost <= self._seen_lost or self._nothing_before_the_gap(mm, r)):
            return self._overrun(lost) if lost > self._seen_lost else None
        off = RING_HEADER + (r % ring.n) * SLOT_FORMAT.size
        lost, ts, pid, _bus, version, flags, length, reserved, aid, data = SLOT_FORMAT.unpack_from(
            mm, off
        )
        if lost > self._seen_lost:
            return self._overrun(lost)  # the gap comes before this frame
        self._rd = r + 1
        U64.pack_into(mm, OFF_READ, r + 1)
        is_fd = bool(flags & FLAG_FD)
        is_remote = bool(flags & FLAG_REMOTE)
        is_extended = bool(flags & FLAG_EXTENDED)
        if is_malformed(version, reserved, flags, length, aid, is_fd, is_remote, is_extended):
            self.rx_malformed += 1
            logger.debug("malformed slot %d on %s", r, self.directory)
            return _SKIP
        self.rx_frames += 1
        self._last_ts = ts
        msg = slot_message(ts, flags, length, aid, data, self.channel, pid != self._pid)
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

        The error frame carries the time of the gap, not of the read: the bus timestamp of the
        last frame read before it (the frames lost entered the bus after it; a drop needs a
        full ring, so that frame is always there). The stamps stay non-decreasing in bus order,
        the error frames' included (a time of the read came later than the frames after the
        gap: 2 of 4 error frames of a logger with a small buffer, issue 27).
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
        return overrun_frame(self.channel, self._last_ts or time.time())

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
        if self._own_path:
            path = file_stem(self._own_path) + FILTER_SUFFIX
            self._flt_id = publish_filters(path, filters, self._flt_id)

    def shutdown(self) -> None:
        """Close the socket and the buffers and unlink the files it made (those that are still
        the files it made: device, inode, type, a link's target); safe to call more than
        once."""
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()
            unlink_if_same(self._own_path, self._sock_id)
            unlink_if_same(file_stem(self._own_path) + FILTER_SUFFIX, self._flt_id)
            self._sock_id = self._flt_id = None
            if self._ring is not None:
                self._ring.unlink()
        for peer in self._peer_rings:
            if peer is not self._ring:
                peer.close()
        self._peers, self._peer_rings, self._peer_filters = (), (), ()
        own, self._ring = self._ring, None
        if own is not None:
            own.close()
        fd, self._dir_fd = self._dir_fd, None
        if fd is not None:
            os.close(fd)
        super().shutdown()

    @staticmethod
    def _detect_available_configs() -> Sequence[AutoDetectedConfig]:
        """The named channels with a live bus on them (:func:`.utils.find_available_channels`)."""
        return find_available_channels()


def direct_path(bus: object) -> UnixCanBus | None:
    """``bus`` if its cyclic frames may take the direct path (:meth:`UnixCanBus.send_raw`,
    :meth:`UnixCanBus.recv_raw`): an ``immhil_unix`` bus whose ``send`` and ``recv`` are its
    own; None for any other bus, and for one whose ``send`` or ``recv`` is replaced on the
    instance (a spy, a wrapper): those go through python-can's API."""
    if not isinstance(bus, UnixCanBus):
        return None
    own = vars(bus)
    return None if "send" in own or "recv" in own else bus
