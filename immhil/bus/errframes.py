"""Error frames in SocketCAN's form, as python-can delivers them (linux/can/error.h).

python-can strips ``CAN_ERR_FLAG`` (0x20000000) of a SocketCAN error frame into
``msg.is_error_frame`` and keeps the error class in ``arbitration_id``; ``data`` holds the
eight detail bytes (``CAN_ERR_DLC``). The one kind that immhil makes and reads is the
controller's receive overrun: a receiver fell behind and frames were lost
(:mod:`immhil.bus.unixcan` reports it like a CAN controller; the gateway loop, the frame log
and ``immhil log`` count it).
"""

from __future__ import annotations

import can

CAN_ERR_CRTL = 0x004
"""Error class: controller problems (details in ``data[1]``)."""
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
"""``data[1]`` bit of :data:`CAN_ERR_CRTL`: receive buffer overflow (frames lost)."""
CAN_ERR_DLC = 8
"""Data length of every error frame."""


def overrun_frame(channel: str | None, timestamp: float) -> can.Message:
    """The error frame of a receive overrun, as python-can's socketcan interface gives it."""
    data = bytearray(CAN_ERR_DLC)
    data[1] = CAN_ERR_CRTL_RX_OVERFLOW
    return can.Message(
        timestamp=timestamp,
        arbitration_id=CAN_ERR_CRTL,
        is_extended_id=False,
        is_error_frame=True,
        dlc=CAN_ERR_DLC,
        data=bytes(data),
        channel=channel,
        is_rx=True,
    )


def is_rx_overrun(msg: can.Message) -> bool:
    """True for an error frame that reports a receiver overrun (:data:`CAN_ERR_CRTL` with
    :data:`CAN_ERR_CRTL_RX_OVERFLOW`): the receiving bus lost frames."""
    data = msg.data
    return bool(
        msg.is_error_frame
        and msg.arbitration_id & CAN_ERR_CRTL
        and data is not None
        and len(data) > 1
        and data[1] & CAN_ERR_CRTL_RX_OVERFLOW
    )


__all__ = [
    "CAN_ERR_CRTL",
    "CAN_ERR_CRTL_RX_OVERFLOW",
    "CAN_ERR_DLC",
    "is_rx_overrun",
    "overrun_frame",
]
