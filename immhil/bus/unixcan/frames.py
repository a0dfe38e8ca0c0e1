"""Frame packing of the ``immhil_unix`` interface, as plain functions.

A python-can message becomes the frame part of a ring slot (:func:`pack_wire`,
:data:`~immhil.bus.unixcan.constants.WIRE_FORMAT`), and the fields of a slot become a message
(:func:`slot_message`) or the ``can_id`` of the direct receive (:func:`slot_can_id`), as
python-can's socketcan interface packs a ``can_frame`` (``build_can_frame``,
``dissect_can_frame``). :func:`is_malformed` is the check both receive paths make.
"""

from __future__ import annotations

import can

from immhil.bus.unixcan.constants import (
    FD_LENGTHS,
    FLAG_BRS,
    FLAG_ERROR,
    FLAG_ESI,
    FLAG_EXTENDED,
    FLAG_FD,
    FLAG_REMOTE,
    FLAGS_KNOWN,
    RAW_FLAGS,
    WIRE_FORMAT,
    WIRE_VERSION,
)
from immhil.bus.unixcan.errors import UnixCanOperationError


def is_malformed(
    version: int, reserved: int, flags: int, length: int, aid: int, is_fd: bool,
    is_remote: bool, is_extended: bool,
) -> bool:  # fmt: skip
    """A slot that no sender of this wire version writes (both receive paths check it)."""
    return bool(
        version != WIRE_VERSION
        or reserved
        or flags & ~FLAGS_KNOWN
        or length > (64 if is_fd else 8)
        or (is_fd and is_remote)
        or aid > (0x1FFFFFFF if is_extended else 0x7FF)
    )


def pack_wire(msg: can.Message, fd: bool) -> bytes:
    """Pack a python-can message into the frame part of a slot (:data:`WIRE_FORMAT`).

    Parameters
    ----------
    msg
        The frame.
    fd
        Whether the bus was opened for CAN FD (``fd=True``).

    Raises
    ------
    UnixCanOperationError
        For an id out of range, a CAN FD frame on a bus without ``fd``, a CAN FD remote frame,
        or too many data bytes.
    """
    data = bytes(msg.data) if msg.data is not None else b""
    flags = 0
    if msg.is_extended_id:
        flags |= FLAG_EXTENDED
        id_max = 0x1FFFFFFF
    else:
        id_max = 0x7FF
    if not 0 <= msg.arbitration_id <= id_max:
        raise UnixCanOperationError(
            f"arbitration id 0x{msg.arbitration_id:X} out of range for a "
            f"{'29' if msg.is_extended_id else '11'}-bit id"
        )
    if msg.is_error_frame:
        flags |= FLAG_ERROR
    if msg.is_fd:
        if not fd:
            raise UnixCanOperationError("CAN FD frame on a bus opened without fd=True")
        if msg.is_remote_frame:
            raise UnixCanOperationError("CAN FD has no remote frames")
        flags |= FLAG_FD
        if msg.bitrate_switch:
            flags |= FLAG_BRS
        if msg.error_state_indicator:
            flags |= FLAG_ESI
        if len(data) > 64:
            raise UnixCanOperationError(f"CAN FD frame with {len(data)} > 64 data bytes")
        length = next(n for n in FD_LENGTHS if n >= len(data))
        data = data.ljust(length, b"\0")
    elif msg.is_remote_frame:
        flags |= FLAG_REMOTE
        length = msg.dlc
        data = b""
        if not 0 <= length <= 8:
            raise UnixCanOperationError(f"remote frame with DLC {length} > 8")
    else:
        length = len(data)
        if length > 8:
            raise UnixCanOperationError(f"classic CAN frame with {length} > 8 data bytes")
    return WIRE_FORMAT.pack(WIRE_VERSION, flags, length, 0, msg.arbitration_id, data)


def slot_message(
    ts: float, flags: int, length: int, aid: int, data: bytes, channel: str, is_rx: bool
) -> can.Message:
    """The python-can message of a slot's fields (checked by :func:`is_malformed` before)."""
    is_remote = bool(flags & FLAG_REMOTE)
    return can.Message(
        timestamp=ts,
        arbitration_id=aid,
        is_extended_id=bool(flags & FLAG_EXTENDED),
        is_remote_frame=is_remote,
        is_error_frame=bool(flags & FLAG_ERROR),
        is_fd=bool(flags & FLAG_FD),
        bitrate_switch=bool(flags & FLAG_BRS),
        error_state_indicator=bool(flags & FLAG_ESI),
        dlc=length,
        data=None if is_remote else data[:length],
        channel=channel,
        is_rx=is_rx,
    )


def slot_can_id(aid: int, flags: int) -> int:
    """The SocketCAN ``can_id`` of a slot: the id with the ``RAW_*_FLAG`` bits of its flags."""
    can_id = aid
    for bit, flag in RAW_FLAGS:
        if flags & bit:
            can_id |= flag
    return can_id
