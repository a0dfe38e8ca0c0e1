"""A python-can interface over AF_UNIX datagram sockets: many processes, one host, no server.

The interface is registered as ``immhil_unix`` through the ``can.interface`` entry point, so
``can.Bus(interface="immhil_unix", channel="demo")``, ``python -m can.logger -i immhil_unix -c
demo`` and ``python -m can.viewer -i immhil_unix -c demo`` work like with any other interface.

How it works
------------
The channel names a directory: a channel that contains ``"/"`` is that path, any other channel
``c`` is ``<tempfile.gettempdir()>/immhil-can/<c>``. The directory is created with mode 0700
and must belong to the user, so only processes of the same user can take part (the shared
``immhil-can`` base directory is sticky and world-writable, like ``/tmp``). Every bus instance
binds its own ``SOCK_DGRAM`` socket file ``<pid>-<random>.sock`` in the directory, and
:meth:`UnixCanBus.send` sends each frame as one datagram to every *other* socket file there: a
broadcast medium like a CAN bus, without arbitration (the kernel keeps the order per sender).

AF_UNIX sockets are local by nature: the bus never leaves the host and needs no kernel
module, no daemon and no network configuration. That makes it the default transport of the
tests and the demo (many kernels, CI here included, have no ``vcan``).

Sends never block (``MSG_DONTWAIT``). A receiver whose queue is full (``EAGAIN``/``ENOBUFS``)
loses that frame, and the sender counts it in :attr:`UnixCanBus.tx_dropped`, as a real CAN
controller would report an overrun. How far a receiver may fall behind is the kernel's
per-socket datagram queue limit ``net.unix.max_dgram_qlen`` (the Linux default is 10 frames,
systemd raises it to 512: ``sudo sysctl -w net.unix.max_dgram_qlen=512``). A peer whose socket
is gone (``ECONNREFUSED``/``ENOENT``) is dropped from the peer cache and its stale socket file
is unlinked.

Peer discovery is cheap on the hot path: the peer list is cached and re-read only when the
directory's modification time changes (one ``os.stat`` per send), after a send error, or while
the last change is too recent for the file system's timestamp granularity to prove that
nothing changed since (the "racy timestamp" rule that git uses for its index).

Wire format: one fixed-size little-endian datagram per frame, :data:`WIRE_FORMAT`::

    offset size field
    0      1    version (1)
    1      1    flags: bit0 extended id, bit1 remote, bit2 error, bit3 FD, bit4 BRS, bit5 ESI
    2      1    data length in bytes (0..8, FD 0..64; the requested DLC for remote frames)
    3      1    reserved (0)
    4      4    arbitration id
    8      64   data, zero padded

No sender timestamp travels: the receiver stamps ``msg.timestamp = time.time()`` on receipt.
Datagrams of another size or with invalid fields are counted in :attr:`UnixCanBus.rx_malformed`
and skipped.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import secrets
import select
import socket
import stat
import struct
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import can
from can.bus import BusState, CanProtocol
from can.typechecking import AutoDetectedConfig, CanFilters

from immhil.errors import BusError

__all__ = [
    "WIRE_FORMAT",
    "UnixCanBus",
    "UnixCanError",
    "UnixCanInitializationError",
    "UnixCanOperationError",
    "channel_directory",
]

logger = logging.getLogger(__name__)

WIRE_VERSION = 1
"""Version byte of the datagram layout."""
WIRE_FORMAT = struct.Struct("<BBBBI64s")
"""Layout of one frame datagram (72 bytes), see the module docstring."""

_FLAG_EXTENDED = 0x01
_FLAG_REMOTE = 0x02
_FLAG_ERROR = 0x04
_FLAG_FD = 0x08
_FLAG_BRS = 0x10
_FLAG_ESI = 0x20
_FLAGS_KNOWN = 0x3F

_FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
_SOCKET_SUFFIX = ".sock"
_BASE_DIRNAME = "immhil-can"
# AF_UNIX sun_path holds 108 bytes including the terminating NUL on Linux.
_SUN_PATH_MAX = 107
# Wider than any file system's timestamp granularity that /tmp lives on (ext3/HFS+: 1 s).
_RACY_WINDOW_NS = 2_000_000_000
# Sender buffer: unix datagrams are charged to the sender until read; a larger buffer keeps one
# stalled receiver from exhausting it and starving the others. The kernel caps it at wmem_max.
_SNDBUF_BYTES = 1 << 20
_QLEN_SYSCTL = Path("/proc/sys/net/unix/max_dgram_qlen")
_DROP_ERRNOS = frozenset({errno.EAGAIN, errno.EWOULDBLOCK, errno.ENOBUFS})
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


def _read_max_dgram_qlen() -> int | None:
    """Return the kernel's AF_UNIX datagram queue limit, or None where it cannot be read."""
    try:
        return int(_QLEN_SYSCTL.read_text().strip())
    except (OSError, ValueError):
        return None


_FILTER_SUFFIX = ".flt"


def _read_filters(path: str) -> tuple[tuple[int, int, bool | None], ...] | None:
    """A peer's published receive filters, or None (receives everything / unreadable)."""
    try:
        with open(path) as fh:
            rows = json.load(fh)
        return tuple((int(i), int(m), None if e is None else bool(e)) for i, m, e in rows)
    except (OSError, ValueError, TypeError):
        return None


class UnixCanBus(can.BusABC):
    """python-can bus over AF_UNIX datagram sockets in one directory (see the module docs).

    Parameters
    ----------
    channel
        Directory path (contains ``"/"``) or channel name (see :func:`channel_directory`).
    can_filters
        python-can acceptance filters, applied by :class:`can.BusABC`.
    receive_own_messages
        Also receive the frames this bus sends (``msg.is_rx`` is False for them).
    fd
        Allow sending CAN FD frames. Received FD frames are always delivered.
    **kwargs
        Other python-can arguments (``bitrate``, ``data_bitrate``, ``single_handle``, ...) are
        accepted and ignored: the socket transport has no bit timing.

    Attributes
    ----------
    tx_frames : int
        Frames passed to :meth:`send`.
    tx_dropped : int
        Deliveries lost because a receiver's queue was full (one per frame and receiver).
    rx_frames : int
        Frames received.
    rx_malformed : int
        Datagrams rejected (wrong size or invalid fields).
    peers_lost : int
        Peers removed because their socket was gone.
    rx_queue_limit : int or None
        The kernel's per-receiver datagram queue limit (``net.unix.max_dgram_qlen``).

    Notes
    -----
    :meth:`send` may be called from several threads; receive from one thread at a time (as
    :class:`can.Notifier` does): the receive buffer is reused.

    Raises
    ------
    UnixCanInitializationError
        If the channel directory cannot be created or used, or the socket path is too long.
    """

    def __init__(
        self,
        channel: str | os.PathLike[str] | None = None,
        can_filters: CanFilters | None = None,
        receive_own_messages: bool = False,
        fd: bool = False,
        **kwargs: Any,
    ) -> None:
        self._sock: socket.socket | None = None
        self._own_path: str = ""
        if channel is None:
            raise UnixCanInitializationError(
                "immhil_unix needs a channel: a name (e.g. 'immhil0') or a directory path"
            )
        self.directory = channel_directory(channel)
        self.channel = os.fspath(channel)
        self.receive_own_messages = bool(receive_own_messages)
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self._state = BusState.ACTIVE
        self.tx_frames = 0
        self.tx_dropped = 0
        self.rx_frames = 0
        self.rx_malformed = 0
        self.peers_lost = 0
        self.rx_queue_limit = _read_max_dgram_qlen()
        self._peers: tuple[str, ...] = ()
        self._peer_filters: tuple[tuple[tuple[int, int, bool | None], ...] | None, ...] = ()
        self._dir_mtime_ns: int | None = None
        self._peers_racy = True
        self._rxbuf = bytearray(WIRE_FORMAT.size + 1)
        self._rxview = memoryview(self._rxbuf)
        self._prepare_directory()
        self._sock = self._bind()
        self.channel_info = f"immhil_unix AF_UNIX datagram bus in {self.directory}"
        if self.rx_queue_limit is not None and self.rx_queue_limit < 64:
            logger.info(
                "net.unix.max_dgram_qlen is %d: a receiver more than %d frames behind loses "
                "frames (sudo sysctl -w net.unix.max_dgram_qlen=512 raises the limit)",
                self.rx_queue_limit,
                self.rx_queue_limit,
            )
        try:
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

    def _bind(self) -> socket.socket:
        """Bind this bus's own datagram socket file in the channel directory."""
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        try:
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, _SNDBUF_BYTES)
            except OSError:
                logger.debug("could not enlarge SO_SNDBUF", exc_info=True)
            for _attempt in range(8):
                name = f"{os.getpid()}-{secrets.token_hex(4)}{_SOCKET_SUFFIX}"
                path = os.path.join(self.directory, name)
                if len(os.fsencode(path)) > _SUN_PATH_MAX:
                    raise UnixCanInitializationError(
                        f"channel {self.channel!r}: socket path {path!r} is longer than the "
                        f"{_SUN_PATH_MAX} bytes AF_UNIX allows; use a shorter directory"
                    )
                try:
                    sock.bind(path)
                except OSError as err:
                    if err.errno == errno.EADDRINUSE:
                        continue
                    raise UnixCanInitializationError(
                        f"channel {self.channel!r}: cannot bind {path}: {err.strerror or err}"
                    ) from err
                self._own_path = path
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
        """Re-read the socket files of the channel directory into the peer cache."""
        try:
            names = os.listdir(self.directory)
        except OSError as err:
            raise UnixCanOperationError(
                f"cannot list channel directory {self.directory}: {err.strerror or err}"
            ) from err
        own = self._own_path
        peers = [
            path
            for path in (
                os.path.join(self.directory, n) for n in names if n.endswith(_SOCKET_SUFFIX)
            )
            if path != own
        ]
        if self.receive_own_messages and own:
            peers.append(own)
        self._peers = tuple(sorted(peers))
        self._peer_filters = tuple(_read_filters(p + _FILTER_SUFFIX) for p in self._peers)
        self._dir_mtime_ns = mtime_ns
        # A change in the same timestamp tick as the one we saw would not move the mtime.
        self._peers_racy = time.time_ns() - mtime_ns < _RACY_WINDOW_NS

    def _drop_peer(self, path: str, err: OSError) -> None:
        """Remove a dead peer from the cache and unlink its stale socket file."""
        keep = [i for i, p in enumerate(self._peers) if p != path]
        self._peers = tuple(self._peers[i] for i in keep)
        self._peer_filters = tuple(self._peer_filters[i] for i in keep)
        self._peers_racy = True
        self.peers_lost += 1
        if err.errno == errno.ECONNREFUSED and path != self._own_path:
            # Nobody is bound to the file any more: its owner is gone.
            try:
                os.unlink(path)
            except OSError:
                logger.debug("could not unlink stale socket %s", path, exc_info=True)
        logger.debug("peer %s dropped: %s", path, err.strerror or err)

    @property
    def peers(self) -> tuple[str, ...]:
        """The socket paths that the next frame will be sent to (refreshes the cache)."""
        self._check_open()
        return self._current_peers()

    # -- python-can contract ------------------------------------------------------------------

    def _check_open(self) -> socket.socket:
        sock = self._sock
        if sock is None:
            raise UnixCanOperationError(f"bus on {self.directory} is shut down")
        return sock

    def _pack(self, msg: can.Message) -> bytes:
        """Pack a python-can message into one datagram."""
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
        """Send a frame to every other bus on the channel, never blocking.

        Parameters
        ----------
        msg
            The frame.
        timeout
            Ignored: sends never block. A receiver with a full queue loses the frame and
            :attr:`tx_dropped` counts it.

        Raises
        ------
        UnixCanOperationError
            If the bus is shut down or passive, the frame is invalid, or a send fails for a
            reason other than a full or vanished receiver.
        """
        sock = self._check_open()
        if self._state is BusState.PASSIVE:
            raise UnixCanOperationError("bus is passive (listen only): cannot send")
        datagram = self._pack(msg)
        peers = self._current_peers()
        pfilters = self._peer_filters
        sendto = sock.sendto
        aid = msg.arbitration_id
        ext = msg.is_extended_id
        for path, flt in zip(peers, pfilters, strict=True):
            if flt is not None and not any(
                ((aid ^ fid) & mask) == 0 and (fext is None or fext == ext)
                for fid, mask, fext in flt
            ):
                continue  # sender-side filtering: do not wake a peer that would drop it
            try:
                sendto(datagram, socket.MSG_DONTWAIT, path)
            except OSError as err:
                if err.errno in _DROP_ERRNOS:
                    self.tx_dropped += 1
                elif err.errno in _DEAD_ERRNOS:
                    self._drop_peer(path, err)
                else:
                    raise UnixCanOperationError(
                        f"send to {path} failed: {err.strerror or err}"
                    ) from err
        self.tx_frames += 1

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """Receive one frame.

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
        size = WIRE_FORMAT.size
        while True:
            try:
                nbytes, address = sock.recvfrom_into(self._rxbuf, size + 1, socket.MSG_DONTWAIT)
            except BlockingIOError:
                if deadline is None:
                    wait: float | None = None
                else:
                    wait = deadline - time.monotonic()
                    if wait <= 0.0:
                        return None, True
                try:
                    readable, _, _ = select.select([sock], [], [], wait)
                except (OSError, ValueError) as err:
                    raise UnixCanOperationError(f"select on {self.directory} failed") from err
                if not readable:
                    return None, True
                continue
            except OSError as err:
                raise UnixCanOperationError(
                    f"receive on {self.directory} failed: {err.strerror or err}"
                ) from err
            msg = self._unpack(nbytes, address)
            # Filter here rather than in BusABC.recv, so that recv(0) skips non-matching frames
            # that are queued before a matching one instead of returning None.
            if msg is not None and self._matches_filters(msg):
                return msg, True

    def _unpack(self, nbytes: int, address: Any) -> can.Message | None:
        """Decode a received datagram; count and drop it if malformed."""
        if nbytes != WIRE_FORMAT.size:
            return self._malformed(f"{nbytes} bytes instead of {WIRE_FORMAT.size}")
        version, flags, length, reserved, arbitration_id, _ = WIRE_FORMAT.unpack_from(self._rxbuf)
        if version != WIRE_VERSION or reserved or flags & ~_FLAGS_KNOWN:
            return self._malformed(f"version {version}, flags 0x{flags:02X}")
        is_fd = bool(flags & _FLAG_FD)
        is_remote = bool(flags & _FLAG_REMOTE)
        is_extended = bool(flags & _FLAG_EXTENDED)
        if length > (64 if is_fd else 8) or (is_fd and is_remote):
            return self._malformed(f"length {length} (fd={is_fd}, remote={is_remote})")
        if arbitration_id > (0x1FFFFFFF if is_extended else 0x7FF):
            return self._malformed(f"arbitration id 0x{arbitration_id:X}")
        self.rx_frames += 1
        return can.Message(
            timestamp=time.time(),
            arbitration_id=arbitration_id,
            is_extended_id=is_extended,
            is_remote_frame=is_remote,
            is_error_frame=bool(flags & _FLAG_ERROR),
            is_fd=is_fd,
            bitrate_switch=bool(flags & _FLAG_BRS),
            error_state_indicator=bool(flags & _FLAG_ESI),
            dlc=length,
            data=None if is_remote else bytes(self._rxview[8 : 8 + length]),
            channel=self.channel,
            is_rx=address != self._own_path,
        )

    def _malformed(self, why: str) -> None:
        self.rx_malformed += 1
        logger.debug("malformed datagram on %s: %s", self.directory, why)
        return None

    def fileno(self) -> int:
        """Return the socket's file descriptor (readable when a frame is waiting)."""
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
        """Nothing to flush: frames are handed to the receivers at once."""

    def _apply_filters(self, filters: CanFilters | None) -> None:
        """Publish the receive filters next to the socket, so senders can skip this bus.

        The filters live in ``<socket>.flt`` (JSON ``[[can_id, can_mask, extended|null],
        ...]``, written atomically); a sender that reads them does not send a frame this bus
        would drop, so a blocked receiver is not woken for nothing (waking a thread costs
        0.1-0.4 ms on a virtual machine). Receive-side filtering stays as the backstop.
        """
        path = self._own_path + _FILTER_SUFFIX if self._own_path else ""
        if not path:
            return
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
        """Close the socket and unlink its file; safe to call more than once."""
        sock, self._sock = self._sock, None
        if sock is not None:
            with contextlib.suppress(OSError):
                os.unlink(self._own_path + _FILTER_SUFFIX)
            sock.close()
            try:
                os.unlink(self._own_path)
            except FileNotFoundError:
                pass
            except OSError:
                logger.debug("could not unlink %s", self._own_path, exc_info=True)
        super().shutdown()

    @staticmethod
    def _detect_available_configs() -> Sequence[AutoDetectedConfig]:
        """List the named channels under the default base directory that have live sockets."""
        base = Path(tempfile.gettempdir()) / _BASE_DIRNAME
        configs: list[AutoDetectedConfig] = []
        try:
            entries = sorted(base.iterdir())
        except OSError:
            return configs
        for entry in entries:
            try:
                if entry.is_dir() and any(p.suffix == _SOCKET_SUFFIX for p in entry.iterdir()):
                    configs.append({"interface": "immhil_unix", "channel": entry.name})
            except OSError:
                continue
        return configs
