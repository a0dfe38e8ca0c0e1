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
  ``CAN_ERR_CRTL_RX_OVERFLOW``), stamped with the time of the gap (the bus timestamp of the
  last frame before it), and :attr:`UnixCanBus.rx_overruns` / ``rx_lost`` count the gaps and
  the frames. ``ignore_rx_error_frames=True`` suppresses the error frames (as with
  python-can's socketcan interface); the counters still count.
- **Bus timestamps.** ``msg.timestamp`` is the wall-clock time (``time.time()``) at which the
  frame entered the bus, the same for every receiver, taken while the sender holds the bus:
  the timestamps are non-decreasing in bus order (the error frames of gaps included). This
  is the moment the frame reached every receiver's buffer (a hardware timestamp of one shared
  controller); a time taken when the receiving process gets round to reading would mostly
  measure its scheduling (frames queued during a bring-up were stamped 64 ms late and squeezed
  into 0.4 ms that way).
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
``c`` is ``<base>/c`` in the user's base directory (:func:`base_directory`):
``$XDG_RUNTIME_DIR/immhil-can`` where that is a usable runtime directory of the user (the
user's own, not a link, mode 0700), else ``<tempfile.gettempdir()>/immhil-can-<uid>``. That one
environment variable is read because it is the OS's convention for a user's runtime files
(``/run/user/<uid>``, made by the login manager), not a setting of immhil's; processes that
share a named channel must see the same value, or use a path channel.

Only processes of the same user take part: the base directory and the channel directory are
created with mode 0700 and must belong to the user and not be writable by others; on the way
to them (a path channel, the temp directory) every directory must belong to the user or root
and not be writable by others unless sticky (like ``/tmp``), and a symbolic link is followed
only if it belongs to the user or root. Anything else is refused when the bus opens with
:class:`UnixCanUnsafePathError`, one line naming the path, its owner and mode, and the fix.
(The shared, world-writable ``immhil-can`` base directory of the earlier transport let another
user who made it first swap a channel's directory for their own: issue 26.) A bus maps a
peer's ring, and unlinks a dead peer's files, only if they are files that a bus of the user
made (owner, name; the ring's memory a file of the user in ``/dev/shm`` named after the ring),
and at shut-down unlinks only its own files that are still the files it made (device and
inode): a planted ``.ring`` link never makes a bus write or unlink anything it points at.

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

Modules
-------
Laid out as python-can's own interfaces (``can/interfaces/socketcan/``):

bus
    :class:`UnixCanBus` (the python-can interface class, the entry point
    ``immhil.bus.unixcan:UnixCanBus``) and :func:`direct_path`.
constants
    The slot and ring layout (:data:`SLOT_FORMAT`, :data:`WIRE_FORMAT`, the ring header's
    offsets and word structs), the slot flags, the ``can_id`` flags, the file names.
frames
    Frame packing as plain functions: a message into a slot's frame and a slot back into a
    message or a ``can_id``.
ring
    The memory-mapped receive buffer of one bus, and its memory in ``/dev/shm``.
utils
    The channel's files: :func:`base_directory`, :func:`channel_directory`, the checked
    opening of the directories, the published filters, unlinking, the search for live
    channels.
errors
    :class:`UnixCanError` and its kinds (initialization, unsafe path, operation).
"""

from __future__ import annotations

from immhil.bus.unixcan.bus import UnixCanBus, direct_path
from immhil.bus.unixcan.constants import (
    OVERRUN_ID,
    RAW_EFF_FLAG,
    RAW_ERR_FLAG,
    RAW_FD_FLAG,
    RAW_ID_MASK,
    RAW_RTR_FLAG,
    SLOT_FORMAT,
    WIRE_FORMAT,
)
from immhil.bus.unixcan.errors import (
    UnixCanError,
    UnixCanInitializationError,
    UnixCanOperationError,
    UnixCanUnsafePathError,
)
from immhil.bus.unixcan.utils import base_directory, channel_directory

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
    "UnixCanUnsafePathError",
    "base_directory",
    "channel_directory",
    "direct_path",
]
