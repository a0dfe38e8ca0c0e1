"""Send and receive of the cyclic frames on any python-can bus, without a message per frame.

:func:`cyclic_io` gives the gateway's 1 kHz loop (:mod:`immhil.gateway.loop`) and the fake
inverter's receive loop (:meth:`immhil.emulator.inverter.FakeInverter.serve`) one pair of
``send(arbitration_id, data)`` and ``recv(timeout) -> (can_id, dlc, data, timestamp) | None``:
the direct path of an ``immhil_unix`` bus (:meth:`~immhil.bus.unixcan.UnixCanBus.send_raw`,
:meth:`~immhil.bus.unixcan.UnixCanBus.recv_raw`), or adapters over python-can's
``send``/``recv`` for any other bus and for an ``immhil_unix`` bus whose ``send`` or ``recv``
is replaced on the instance (:func:`~immhil.bus.unixcan.direct_path`). Both give the frames
in the same form: ``can_id`` is the id with SocketCAN's flags (:func:`raw_can_id`).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import can

from immhil.bus.unixcan import RAW_EFF_FLAG, RAW_ERR_FLAG, RAW_FD_FLAG, RAW_RTR_FLAG, direct_path

__all__ = ["RawRecv", "RawSend", "cyclic_io", "raw_can_id"]

RawRecv = Callable[[float | None], "tuple[int, int, bytes | bytearray, float] | None"]
"""``recv(timeout) -> (can_id, dlc, data, timestamp) | None`` (None: timeout); ``data`` is
``bytes`` on the direct path, python-can's ``bytearray`` through the adapter."""
RawSend = Callable[[int, bytes], None]
"""``send(arbitration_id, data)``: a classic data frame with an 11-bit id."""


def raw_can_id(msg: can.Message) -> int:
    """The ``can_id`` that :meth:`~immhil.bus.unixcan.UnixCanBus.recv_raw` gives for the frame
    of ``msg``: the arbitration id with :data:`~immhil.bus.unixcan.RAW_ERR_FLAG` for an error
    frame (its id is the error class; no other flag), else with ``RAW_EFF_FLAG``,
    ``RAW_RTR_FLAG`` and ``RAW_FD_FLAG`` for an extended, remote and CAN FD frame."""
    can_id = msg.arbitration_id
    if msg.is_error_frame:
        return can_id | RAW_ERR_FLAG
    if msg.is_extended_id:
        can_id |= RAW_EFF_FLAG
    if msg.is_remote_frame:
        can_id |= RAW_RTR_FLAG
    if msg.is_fd:
        can_id |= RAW_FD_FLAG
    return can_id


def cyclic_io(bus: can.BusABC) -> tuple[RawSend, RawRecv, bool]:
    """The cyclic send and receive on ``bus``: ``send(arbitration_id, data)`` (an 11-bit data
    frame) and ``recv(timeout) -> (can_id, dlc, data, timestamp) | None`` (``can_id`` with
    the flags of :func:`raw_can_id`; ``timeout`` None blocks, 0 polls), and whether they are
    the direct path of an ``immhil_unix`` bus. Other buses, and an ``immhil_unix`` bus whose
    ``send`` or ``recv`` is replaced on the instance (a spy or a logger wrapping it), get
    adapters over python-can's ``send``/``recv``.

    The direct receive's empty poll announces in the bus's ring that it polls (senders skip its
    wake-ups for a while, :meth:`~immhil.bus.unixcan.UnixCanBus.recv_raw`): after polling,
    wait in ``recv``, not in ``select`` on the bus's ``fileno()`` alone."""
    direct = direct_path(bus)
    if direct is not None:
        return direct.send_raw, direct.recv_raw, True

    def send(aid: int, data: bytes) -> None:
        bus.send(
            can.Message(arbitration_id=aid, data=data, is_extended_id=False, timestamp=time.time())
        )

    def recv(timeout: float | None) -> tuple[int, int, bytes | bytearray, float] | None:
        msg = bus.recv(timeout)
        if msg is None:
            return None
        return raw_can_id(msg), msg.dlc, msg.data, msg.timestamp

    return send, recv, False
