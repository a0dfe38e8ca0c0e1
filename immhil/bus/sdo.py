"""Expedited SDO access to a remote CANopen node as plain integers (CiA 301).

One implementation of "read / write / write and read back an integer object" for the
commissioning commands and the gateway's bring-up. Every failure (abort, timeout) becomes a
:class:`~immhil.errors.DriveFault` that names the node, the object and the value.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from immhil.bus.cia301 import ABORT_NO_OBJECT, ABORT_NO_SUBINDEX
from immhil.errors import DriveFault

if TYPE_CHECKING:
    from canopen import RemoteNode


class SdoAbsent(DriveFault):
    """The node has no such object (abort 0x06020000 or 0x06090011)."""


def _abort_code(err: Exception) -> int | None:
    return getattr(err, "code", None)


def sdo_read(node: RemoteNode, index: int, sub: int = 0, *, signed: bool = False) -> int:
    """Read object ``index:sub`` of ``node`` (a :class:`canopen.RemoteNode`) as an integer.

    Raises
    ------
    SdoAbsent
        If the node has no such object.
    DriveFault
        On any other abort or a timeout.
    """
    try:
        raw = node.sdo.upload(index, sub)
    except Exception as err:  # canopen raises SdoAbortedError, SdoCommunicationError
        cls = SdoAbsent if _abort_code(err) in (ABORT_NO_OBJECT, ABORT_NO_SUBINDEX) else DriveFault
        raise cls(f"node {node.id}: SDO read 0x{index:04X}:{sub} failed: {err}") from err
    return int.from_bytes(raw, "little", signed=signed)


def sdo_write(
    node: RemoteNode, index: int, sub: int, value: int, size: int, *, signed: bool = False
) -> None:
    """Write the integer ``value`` as ``size`` bytes to object ``index:sub`` of ``node``.

    Raises
    ------
    DriveFault
        On an abort (value out of range, read-only object, ...) or a timeout.
    """
    try:
        data = int(value).to_bytes(size, "little", signed=signed)
    except OverflowError as err:
        raise DriveFault(
            f"node {node.id}: {value} does not fit 0x{index:04X}:{sub} ({size} bytes)"
        ) from err
    try:
        node.sdo.download(index, sub, data)
    except Exception as err:
        raise DriveFault(
            f"node {node.id}: SDO write 0x{index:04X}:{sub} = {value} failed: {err}"
        ) from err


def sdo_write_verify(
    node: RemoteNode, index: int, sub: int, value: int, size: int, *, signed: bool = False
) -> None:
    """:func:`sdo_write`, then read back; a different value is a :class:`DriveFault`."""
    sdo_write(node, index, sub, value, size, signed=signed)
    back = sdo_read(node, index, sub, signed=signed)
    if back != value:
        raise DriveFault(f"node {node.id}: 0x{index:04X}:{sub} reads back {back}, wrote {value}")
