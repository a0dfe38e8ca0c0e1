"""The constants of the ``immhil_unix`` interface: slot and ring layout, flags, file names.

The layout of a ring slot and of the ring header is described in :mod:`immhil.bus.unixcan`;
the ``can_id`` flags of :meth:`~immhil.bus.unixcan.UnixCanBus.recv_raw` are SocketCAN's. The
word structs (:data:`U64`, ...) are the one way the transport reads and writes the words of a
ring, so a test can stand in for them.
"""

from __future__ import annotations

import errno
import struct

from immhil.bus.errframes import CAN_ERR_CRTL

WIRE_VERSION = 1
"""Version byte of the frame layout."""
WIRE_FORMAT = struct.Struct("<BBBBI64s")
"""Layout of one frame (72 bytes) inside a slot, see :mod:`immhil.bus.unixcan`."""
SLOT_HEAD = struct.Struct("<QdII")
SLOT_FORMAT = struct.Struct("<QdIIBBBBI64s")
"""Layout of one ring slot (96 bytes): :data:`SLOT_HEAD` then :data:`WIRE_FORMAT`."""
SLOT_FIELDS = struct.Struct("<QdIIBBBBI")  # a slot without its data (the direct receive)
DATA_AT = SLOT_FIELDS.size  # 32: the data of a slot

# Ring header: magic, layout version, slots, slot size, owner pid | write index, drop count
# (written by senders, one cache line) | read index, polling-until time (written by the owner,
# another line; a ring of a bus that never polls, or of an older immhil, holds 0.0 there).
RING_MAGIC = b"IMHRING1"
RING_VERSION = 1
RING_HEAD = struct.Struct("<8sIIII")
OFF_WRITE = 64
OFF_LOST = 72
OFF_READ = 128
OFF_POLL = 136
RING_HEADER = 192
U64 = struct.Struct("<Q")
U64x2 = struct.Struct("<QQ")
F64 = struct.Struct("<d")
READ_POLL = struct.Struct("<Qd")  # read index and polling-until, read by a sender at once
POLL_WINDOW_S = 2e-3
"""A bus that polled with :meth:`UnixCanBus.recv_raw` (timeout 0) this long ago is still
looking at its ring: senders do not wake it (``time.monotonic``, the same clock in every
process)."""
DEFAULT_RX_BUFFER_FRAMES = 16384
RX_BUFFER_LIMITS = (16, 1 << 22)

OVERRUN_ID = CAN_ERR_CRTL
"""``arbitration_id`` of the overrun error frame (:mod:`immhil.bus.errframes`)."""

FLAG_EXTENDED = 0x01
FLAG_REMOTE = 0x02
FLAG_ERROR = 0x04
FLAG_FD = 0x08
FLAG_BRS = 0x10
FLAG_ESI = 0x20
FLAGS_KNOWN = 0x3F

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
RAW_FLAGS = (
    (FLAG_EXTENDED, RAW_EFF_FLAG), (FLAG_REMOTE, RAW_RTR_FLAG), (FLAG_ERROR, RAW_ERR_FLAG),
    (FLAG_FD, RAW_FD_FLAG),
)  # fmt: skip

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
SOCKET_SUFFIX = ".sock"
RING_SUFFIX = ".ring"
SHM_DIR = "/dev/shm"
SHM_PREFIX = "immhil-ring-"
FILTER_SUFFIX = ".flt"
BASE_DIRNAME = "immhil-can"
# AF_UNIX sun_path holds 108 bytes including the terminating NUL on Linux.
SUN_PATH_MAX = 107
# How long after a directory change its mtime cannot prove that nothing changed since: wider
# than the timestamp granularity. A whole-second mtime may come from a file system with 1 s
# timestamps (ext3, HFS+); others stamp with the kernel's coarse clock (a tick, <= 10 ms).
RACY_WINDOW_NS = 2_000_000_000
RACY_WINDOW_FINE_NS = 50_000_000
# A blocked receive looks at its ring at least this often, wake-up or not (a sender that died
# between writing a frame and waking the receiver cannot leave it waiting longer).
RESCAN_S = 0.5
WAKE = b"\x00"
FULL_ERRNOS = frozenset({errno.EAGAIN, errno.EWOULDBLOCK, errno.ENOBUFS})
DEAD_ERRNOS = frozenset({errno.ECONNREFUSED, errno.ENOENT, errno.ENOTSOCK})
