"""The direct path of the ``immhil_unix`` transport (``send_raw``/``recv_raw``, issue 17 item
2): the same frames, order, filters, wake-ups and overrun reports as ``send``/``recv``."""

from __future__ import annotations

import select
import threading
import time
from collections.abc import Callable

import can
import pytest

from immhil.bus.unixcan import (
    OVERRUN_ID,
    RAW_EFF_FLAG,
    RAW_ERR_FLAG,
    RAW_RTR_FLAG,
    UnixCanBus,
    UnixCanOperationError,
    direct_path,
)

Factory = Callable[..., UnixCanBus]


def _raw_all(bus: UnixCanBus) -> list[tuple[int, int, bytes, float]]:
    out = []
    while (f := bus.recv_raw(0.0)) is not None:
        out.append(f)
    return out


def _msgs_all(bus: UnixCanBus) -> list[can.Message]:
    out = []
    while (m := bus.recv(0.0)) is not None:
        out.append(m)
    return out


def test_send_raw_gives_every_listener_what_send_gives(unix_bus_factory: Factory) -> None:
    a = unix_bus_factory(receive_own_messages=True)
    listener = unix_bus_factory()  # a python-can listener, as a logger is
    a.send(can.Message(arbitration_id=0x080, data=b"\x05", is_extended_id=False))
    a.send_raw(0x181, b"\x01\x02\x03")
    a.send_raw(0x281, bytearray(b"\x09" * 8))
    a.send(can.Message(arbitration_id=0x381, data=b"", is_extended_id=False))
    a.send_raw(0x201, memoryview(b"\x07\x08"))
    got = _msgs_all(listener)
    assert [(m.arbitration_id, bytes(m.data), m.dlc) for m in got] == [
        (0x080, b"\x05", 1), (0x181, b"\x01\x02\x03", 3), (0x281, b"\x09" * 8, 8),
        (0x381, b"", 0), (0x201, b"\x07\x08", 2),
    ]  # fmt: skip
    # is_rx False: the sender is a bus of this process (the transport's rule)
    assert all(not (m.is_extended_id or m.is_remote_frame or m.is_rx) for m in got)
    ts = [m.timestamp for m in got]
    assert ts == sorted(ts) and ts[0] > time.time() - 60
    assert a.tx_frames == 5 and listener.rx_frames == 5
    own = _msgs_all(a)  # its own echo, in its place, marked as sent
    assert [m.arbitration_id for m in own] == [0x080, 0x181, 0x281, 0x381, 0x201]
    assert not any(m.is_rx for m in own)


def test_recv_raw_returns_what_recv_returns(unix_bus_factory: Factory) -> None:
    tx = unix_bus_factory(fd=True)
    by_msg, by_raw = unix_bus_factory(), unix_bus_factory()
    frames = [
        can.Message(arbitration_id=0x181, data=b"\x01\x02", is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE, data=b"\x03", is_extended_id=True),
        can.Message(arbitration_id=0x701, is_remote_frame=True, dlc=1, is_extended_id=False),
        can.Message(
            arbitration_id=0x004, is_error_frame=True, data=bytes(8), is_extended_id=False
        ),
        can.Message(arbitration_id=0x123, data=bytes(range(12)), is_fd=True, is_extended_id=False),
    ]
    for f in frames:
        tx.send(f)
    msgs, raws = _msgs_all(by_msg), _raw_all(by_raw)
    assert len(msgs) == len(raws) == 5
    for m, (can_id, dlc, data, ts) in zip(msgs, raws, strict=True):
        assert can_id & 0x1FFFFFFF == m.arbitration_id and dlc == m.dlc
        assert bool(can_id & RAW_EFF_FLAG) == m.is_extended_id
        assert bool(can_id & RAW_RTR_FLAG) == m.is_remote_frame
        assert bool(can_id & RAW_ERR_FLAG) == m.is_error_frame
        assert data == (b"" if m.is_remote_frame else bytes(m.data)) and ts == m.timestamp
    assert raws[0][:3] == (0x181, 2, b"\x01\x02")  # a classic 11-bit data frame: the id itself
    assert by_raw.rx_frames == by_msg.rx_frames == 5
    assert by_raw.recv_raw(0.0) is None


def test_recv_and_recv_raw_share_the_read_position(unix_bus_factory: Factory) -> None:
    tx, rx = unix_bus_factory(), unix_bus_factory()
    for i in range(4):
        tx.send_raw(0x100 + i, bytes([i]))
    assert rx.recv_raw(0.0)[0] == 0x100
    assert rx.recv(0.0).arbitration_id == 0x101
    assert rx.recv_raw(0.0)[0] == 0x102
    assert rx.recv(0.0).arbitration_id == 0x103
    assert rx.recv_raw(0.0) is None and rx.recv(0.0) is None


def test_recv_raw_applies_the_filters(unix_bus_factory: Factory) -> None:
    tx = unix_bus_factory()
    rx = unix_bus_factory(can_filters=[{"can_id": 0x180, "can_mask": 0x780, "extended": False}])
    tx.send_raw(0x080, b"")  # not through the filter: not even buffered
    tx.send_raw(0x181, b"\x01")
    tx.send(can.Message(arbitration_id=0x181, data=b"\x02", is_extended_id=True))
    tx.send_raw(0x1FF, b"\x03")
    assert [f[:3] for f in _raw_all(rx)] == [(0x181, 1, b"\x01"), (0x1FF, 1, b"\x03")]


def test_a_blocked_recv_raw_wakes_for_send_raw(unix_bus_factory: Factory) -> None:
    tx, rx = unix_bus_factory(), unix_bus_factory()
    got: list = []
    t = threading.Thread(target=lambda: got.append(rx.recv_raw(5.0)))
    t.start()
    time.sleep(0.1)  # it is asleep in select
    t0 = time.monotonic()
    tx.send_raw(0x181, b"\x2a")
    t.join(5.0)
    assert got and got[0][:3] == (0x181, 1, b"\x2a")
    assert time.monotonic() - t0 < 0.4  # woken, not found by the 0.5 s rescan
    assert rx.recv_raw(0.01) is None  # a timeout


def test_a_polling_bus_gets_no_wake_ups_until_it_waits(unix_bus_factory: Factory) -> None:
    tx, rx = unix_bus_factory(), unix_bus_factory()
    assert rx.recv_raw(0.0) is None  # polls: says so in its ring
    for i in range(3):
        tx.send_raw(0x181, bytes([i]))
    assert select.select([rx], [], [], 0)[0] == []  # no wake-up was sent
    assert [f[2] for f in _raw_all(rx)] == [b"\x00", b"\x01", b"\x02"]
    got: list = []
    t = threading.Thread(target=lambda: got.append(rx.recv_raw(5.0)))
    t.start()  # it waits: polling ends, so it is woken
    time.sleep(0.1)
    t0 = time.monotonic()
    tx.send_raw(0x182, b"")
    t.join(5.0)
    assert got and got[0][0] == 0x182 and time.monotonic() - t0 < 0.4
    assert rx.recv_raw(0.0) is None
    assert rx.recv(0.0) is None  # python-can's receive ends polling too
    tx.send_raw(0x183, b"")
    assert select.select([rx], [], [], 1.0)[0] == [rx]


def test_wake_ups_queued_while_polling_are_read_by_the_next_wait(
    unix_bus_factory: Factory,
) -> None:
    tx, rx = unix_bus_factory(), unix_bus_factory()
    for i in range(50):  # rx is caught up each time (and never polls empty): woken each time
        tx.send_raw(0x181, bytes([i]))
        assert rx.recv_raw(0.0)[2] == bytes([i])
    assert select.select([rx], [], [], 0)[0] == [rx]
    assert rx.recv_raw(0.0) is None  # a poll leaves the wake-ups queued
    t0 = time.monotonic()
    assert rx.recv_raw(0.05) is None  # a wait reads them and waits its time, no spurious frame
    assert time.monotonic() - t0 >= 0.045
    tx.send_raw(0x182, b"")
    assert rx.recv(1.0).arbitration_id == 0x182


def test_recv_raw_reports_an_overrun_at_the_gap(unix_bus_factory: Factory) -> None:
    tx = unix_bus_factory()
    stuck = unix_bus_factory(rx_buffer_frames=16)
    for i in range(20):
        tx.send_raw(0x181, bytes([i]))
    got = _raw_all(stuck)
    assert [f[2][0] for f in got[:16]] == list(range(16))
    can_id, dlc, data, _ = got[16]
    assert can_id == RAW_ERR_FLAG | OVERRUN_ID and dlc == 8 and data[1] == 0x01
    assert len(got) == 17 and (stuck.rx_overruns, stuck.rx_lost) == (1, 4)
    assert tx.tx_dropped == 4


def test_send_raw_refuses_what_it_does_not_carry(unix_bus_factory: Factory) -> None:
    bus = unix_bus_factory()
    with pytest.raises(UnixCanOperationError, match="11-bit id and 0..8 bytes"):
        bus.send_raw(0x800, b"")
    with pytest.raises(UnixCanOperationError, match="11-bit id and 0..8 bytes"):
        bus.send_raw(0x181, bytes(9))
    from can.bus import BusState

    bus.state = BusState.PASSIVE
    with pytest.raises(UnixCanOperationError, match="passive"):
        bus.send_raw(0x181, b"")
    bus.shutdown()
    with pytest.raises(UnixCanOperationError, match="shut down"):
        bus.send_raw(0x181, b"")
    with pytest.raises(UnixCanOperationError, match="shut down"):
        bus.recv_raw(0.0)


def test_the_direct_path_is_for_an_unwrapped_immhil_unix_bus(unix_bus_factory: Factory) -> None:
    bus = unix_bus_factory()
    assert direct_path(bus) is bus
    spied = unix_bus_factory()
    spied.send = lambda msg, timeout=None: None  # a spy replaces send on the instance
    assert direct_path(spied) is None
    assert direct_path(can.Bus(interface="virtual", channel="raw-test")) is None
