"""Tests of the AF_UNIX datagram python-can interface (immhil.bus.unixcan)."""

from __future__ import annotations

import contextlib
import os
import select
import signal
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from pathlib import Path

import can
import pytest
from tooling import start_can_logger

from immhil.bus.busconfig import load_bus, open_bus, vcan_available
from immhil.bus.unixcan import (
    OVERRUN_ID,
    RAW_ERR_FLAG,
    SLOT_FORMAT,
    WIRE_FORMAT,
    UnixCanBus,
    UnixCanError,
    UnixCanInitializationError,
    UnixCanOperationError,
    channel_directory,
    constants,
    ring,
)
from immhil.bus.unixcan import bus as unixcan_bus
from immhil.bus.unixcan.utils import unlink_files
from immhil.errors import BusError, ConfigError

Factory = Callable[..., UnixCanBus]
RECV_TIMEOUT = 5.0  # generous upper bound for a frame that is already on its way


def _msg(arbitration_id: int = 0x123, data: bytes = b"\x01\x02", **kw: object) -> can.Message:
    kw.setdefault("is_extended_id", arbitration_id > 0x7FF)
    return can.Message(arbitration_id=arbitration_id, data=data, **kw)


def _drain(bus: UnixCanBus) -> list[can.Message]:
    out = []
    while (msg := bus.recv(0)) is not None:
        out.append(msg)
    return out


def test_two_buses_exchange_frames(unix_bus_factory: Factory) -> None:
    a, b = unix_bus_factory(), unix_bus_factory()
    a.send(_msg(0x181, b"\xaa\xbb\xcc"))
    got = b.recv(RECV_TIMEOUT)
    assert got is not None
    assert (got.arbitration_id, bytes(got.data), got.dlc) == (0x181, b"\xaa\xbb\xcc", 3)
    # a bus of the same process sent it: not received from another node (SocketCAN's rule
    # for frames created on the local host, with a process in the place of a host)
    assert not got.is_rx and got.channel == a.channel
    assert got.timestamp > 0
    assert a.recv(0) is None, "the sender must not receive its own frame"
    b.send(_msg(0x201, b"\x07"))
    back = a.recv(RECV_TIMEOUT)
    assert back is not None and back.arbitration_id == 0x201
    assert (a.tx_frames, b.rx_frames, a.rx_frames) == (1, 1, 1)


def test_three_buses_each_frame_exactly_once(unix_bus_factory: Factory) -> None:
    buses = [unix_bus_factory() for _ in range(3)]
    for i, bus in enumerate(buses):
        bus.send(_msg(0x100 + i, bytes([i])))
    for i, bus in enumerate(buses):
        received = []
        for _ in range(2):
            msg = bus.recv(RECV_TIMEOUT)
            assert msg is not None
            received.append(msg.arbitration_id)
        assert bus.recv(0) is None
        assert sorted(received) == [0x100 + j for j in range(3) if j != i]


def test_peer_that_joins_after_a_send_receives_later_frames(unix_bus_factory: Factory) -> None:
    a, b = unix_bus_factory(), unix_bus_factory()
    a.send(_msg(0x1))
    c = unix_bus_factory()  # joins within the same timestamp tick, most likely
    a.send(_msg(0x2))
    assert [m.arbitration_id for m in _drain(b)] == [0x1, 0x2]
    assert [m.arbitration_id for m in _drain(c)] == [0x2]


@pytest.mark.parametrize(
    "msg",
    [
        pytest.param(_msg(0x000, b""), id="std-id0-dlc0"),
        pytest.param(_msg(0x7FF, bytes(range(8))), id="std-max-id"),
        pytest.param(_msg(0x1FFFFFFF, b"\x11\x22", is_extended_id=True), id="ext-max-id"),
        pytest.param(_msg(0x10, b"\x01", is_extended_id=True), id="ext-small-id"),
        *[pytest.param(_msg(0x700 + n, bytes(range(n))), id=f"dlc{n}") for n in range(9)],
        *[
            pytest.param(
                can.Message(
                    arbitration_id=0x601, is_remote_frame=True, dlc=n, is_extended_id=False
                ),
                id=f"rtr-dlc{n}",
            )
            for n in (0, 1, 8)
        ],
        pytest.param(_msg(0x05, b"", is_error_frame=True), id="error-frame"),
    ],
)
def test_frame_kinds_round_trip(unix_bus_factory: Factory, msg: can.Message) -> None:
    a, b = unix_bus_factory(), unix_bus_factory()
    a.send(msg)
    got = b.recv(RECV_TIMEOUT)
    assert got is not None
    assert got.arbitration_id == msg.arbitration_id
    assert got.is_extended_id == msg.is_extended_id
    assert got.is_remote_frame == msg.is_remote_frame
    assert got.is_error_frame == msg.is_error_frame
    assert got.dlc == msg.dlc
    assert bytes(got.data) == (b"" if msg.is_remote_frame else bytes(msg.data))
    assert not got.is_fd


def test_fd_frame_with_64_bytes(unix_bus_factory: Factory) -> None:
    a, b = unix_bus_factory(fd=True), unix_bus_factory(fd=True)
    payload = bytes(range(64))
    a.send(
        can.Message(
            arbitration_id=0x18FF1234,
            data=payload,
            is_fd=True,
            bitrate_switch=True,
            error_state_indicator=True,
            is_extended_id=True,
        )
    )
    got = b.recv(RECV_TIMEOUT)
    assert got is not None
    assert got.is_fd and got.bitrate_switch and got.error_state_indicator
    assert bytes(got.data) == payload and got.dlc == 64
    assert a.protocol is can.CanProtocol.CAN_FD


def test_fd_frame_is_padded_to_a_valid_fd_length(unix_bus_factory: Factory) -> None:
    a, b = unix_bus_factory(fd=True), unix_bus_factory()
    a.send(
        can.Message(arbitration_id=0x10, data=bytes(range(9)), is_fd=True, is_extended_id=False)
    )
    got = b.recv(RECV_TIMEOUT)
    assert got is not None and got.dlc == 12 and bytes(got.data) == bytes(range(9)) + b"\0\0\0"


def test_invalid_frames_are_refused_on_send(unix_bus_factory: Factory) -> None:
    a = unix_bus_factory()
    with pytest.raises(UnixCanOperationError, match="fd=True"):
        a.send(can.Message(arbitration_id=1, data=bytes(16), is_fd=True, is_extended_id=False))
    with pytest.raises(UnixCanOperationError, match="> 8"):
        a.send(can.Message(arbitration_id=1, data=bytes(9), is_extended_id=False))
    with pytest.raises(UnixCanOperationError, match="out of range"):
        a.send(can.Message(arbitration_id=0x800, data=b"", is_extended_id=False))
    assert a.tx_frames == 0


def test_receive_timeouts(unix_bus_factory: Factory) -> None:
    a, b = unix_bus_factory(), unix_bus_factory()
    assert b.recv(0) is None
    assert b.recv(0.001) is None
    assert b.recv(0.02) is None
    a.send(_msg())
    # a unix datagram is in the receiver's queue when sendto returns: polling finds it
    got = b.recv(0)
    assert got is not None and got.arbitration_id == 0x123
    assert b.recv(0) is None


def test_fileno_works_with_select(unix_bus_factory: Factory) -> None:
    a, b = unix_bus_factory(), unix_bus_factory()
    assert isinstance(b.fileno(), int)
    assert select.select([b], [], [], 0)[0] == []
    a.send(_msg())
    readable, _, _ = select.select([b.fileno()], [], [], RECV_TIMEOUT)
    assert readable == [b.fileno()]
    assert b.recv(0) is not None
    assert b.recv(0) is None  # everything read: the wake-ups are taken
    assert select.select([b], [], [], 0)[0] == []


def test_fileno_stays_readable_while_frames_wait(unix_bus_factory: Factory) -> None:
    """select() on fileno() then one recv(0) per readiness (asyncio Notifier) gets them all."""
    a, b = unix_bus_factory(), unix_bus_factory()
    for i in range(5):
        a.send(_msg(0x180 + i))
    got = []
    while select.select([b], [], [], 0.5)[0]:
        msg = b.recv(0)
        if msg is not None:
            got.append(msg.arbitration_id)
    assert got == [0x180 + i for i in range(5)]


def test_notifier_delivers_frames(unix_bus_factory: Factory) -> None:
    a, b = unix_bus_factory(), unix_bus_factory()
    reader = can.BufferedReader()
    notifier = can.Notifier(b, [reader], timeout=0.05)
    try:
        a.send(_msg(0x42))
        got = reader.get_message(RECV_TIMEOUT)
    finally:
        notifier.stop()
    assert got is not None and got.arbitration_id == 0x42


def test_full_receiver_gets_an_overrun_error_frame_at_the_gap(unix_bus_factory: Factory) -> None:
    sender = unix_bus_factory()
    stuck = unix_bus_factory(rx_buffer_frames=16)
    reader = unix_bus_factory()
    read = []
    for i in range(40):
        sender.send(_msg(0x100 + i))
        read += [m.arbitration_id for m in _drain(reader)]
    assert sender.tx_dropped == 24, "a 16-frame buffer that is never read loses the rest"
    assert read == [0x100 + i for i in range(40)], "the stalled receiver starved nobody"
    got = _drain(stuck)
    # the 16 oldest frames, then the gap as SocketCAN reports it
    assert [m.arbitration_id for m in got[:16]] == [0x100 + i for i in range(16)]
    assert len(got) == 17
    err = got[16]
    assert err.is_error_frame and err.arbitration_id == OVERRUN_ID == 0x004
    assert err.dlc == 8 and err.data[1] == 0x01  # CAN_ERR_CRTL_RX_OVERFLOW
    assert err.channel == stuck.channel
    assert (stuck.rx_overruns, stuck.rx_lost) == (1, 24)
    # drained, it has room again: later frames arrive in order, the gap is reported once
    sender.send(_msg(0x1FE))
    sender.send(_msg(0x1FF))
    assert [m.arbitration_id for m in _drain(stuck)] == [0x1FE, 0x1FF]
    assert stuck.rx_overruns == 1


def test_gap_after_the_last_frame_is_reported_when_caught_up(unix_bus_factory: Factory) -> None:
    sender = unix_bus_factory()
    stuck = unix_bus_factory(rx_buffer_frames=16, ignore_rx_error_frames=False)
    quiet = unix_bus_factory(rx_buffer_frames=16, ignore_rx_error_frames=True)
    for i in range(20):
        sender.send(_msg(0x100 + i))
    got = _drain(stuck)
    assert len(got) == 17 and got[-1].is_error_frame and stuck.rx_lost == 4
    got_quiet = _drain(quiet)
    assert len(got_quiet) == 16 and not any(m.is_error_frame for m in got_quiet)
    assert (quiet.rx_overruns, quiet.rx_lost) == (1, 4), "ignored, but still counted"


@pytest.mark.parametrize("path", ["recv", "recv_raw"])
def test_overrun_error_frames_carry_the_time_of_their_gap(
    unix_bus_factory: Factory, path: str
) -> None:
    """Issue 27: an error frame stamped when it was read came later than the frame after its
    gap. It carries the bus time of the last frame before the gap: the stamps of everything
    received are non-decreasing in bus order, for a gap before a frame and one at the end."""
    sender = unix_bus_factory()
    stuck = unix_bus_factory(rx_buffer_frames=16)
    for i in range(20):  # 16 in the ring, 4 lost
        sender.send(_msg(0x100 + i))
    got = [getattr(stuck, path)(0)]  # one read: room for one frame after the gap
    sender.send(_msg(0x1F0))
    while (m := getattr(stuck, path)(0)) is not None:
        got.append(m)
    for i in range(18):  # 16 more in the ring, 2 lost at its end
        sender.send(_msg(0x200 + i))
    while (m := getattr(stuck, path)(0)) is not None:
        got.append(m)
    if path == "recv":
        rows = [("err" if m.is_error_frame else m.arbitration_id, m.timestamp) for m in got]
    else:
        rows = [("err" if m[0] & RAW_ERR_FLAG else m[0], m[3]) for m in got]
    ids = [i for i, _ in rows]
    assert ids == [
        *[0x100 + i for i in range(16)],
        "err",
        0x1F0,
        *[0x200 + i for i in range(16)],
        "err",
    ]
    assert (stuck.rx_overruns, stuck.rx_lost) == (2, 6)
    stamps = [t for _, t in rows]
    assert stamps == sorted(stamps), "bus timestamps are non-decreasing, error frames included"
    errors = [k for k, i in enumerate(ids) if i == "err"]
    assert [stamps[k] for k in errors] == [stamps[k - 1] for k in errors], (
        "the time of the gap: the last frame before it"
    )


def _ids_until_empty(bus: UnixCanBus, path: str) -> list:
    """Poll ``bus.recv`` or ``bus.recv_raw`` until nothing is left: the frames' ids, "err"
    for an overrun error frame."""
    got: list = []
    while (m := getattr(bus, path)(0)) is not None:
        if path == "recv_raw":
            got.append("err" if m[0] & RAW_ERR_FLAG else m[0])
        else:
            got.append("err" if m.is_error_frame else m.arbitration_id)
    return got


def _stand_in(monkeypatch: pytest.MonkeyPatch, name: str, hook: object) -> None:
    """Replace the word struct ``name`` of the transport (:mod:`immhil.bus.unixcan.constants`)
    where the bus and the ring read it."""
    for module in (unixcan_bus, ring):
        assert getattr(module, name) is getattr(constants, name)
        monkeypatch.setattr(module, name, hook)


class _PreemptedAtTheWriteIndex:
    """A stand-in for the transport's word structs: the receiver's first look at its write
    index returns that index as it was, and the senders' burst ``burst`` happens right after
    it, before the receiver reads the drop count (a receiver descheduled there)."""

    def __init__(self, real, mm, state: dict) -> None:
        self.real, self.mm, self.state = real, mm, state

    def unpack_from(self, buf, offset: int = 0):
        if self.state["armed"] and buf is self.mm and offset == constants.OFF_WRITE:
            self.state["armed"] = False
            w = constants.U64.unpack_from(buf, offset)[0]
            self.state["burst"]()
            return (w, *self.real.unpack_from(buf, offset)[1:])
        return self.real.unpack_from(buf, offset)

    def __getattr__(self, name: str):
        return getattr(self.real, name)


@pytest.mark.parametrize("path", ["recv", "recv_raw"])
def test_a_gap_while_the_receiver_looked_at_an_empty_ring_comes_after_the_frames_before_it(
    unix_bus_factory: Factory, monkeypatch: pytest.MonkeyPatch, path: str
) -> None:
    """CI saw a 64-frame logger get its overrun error frame 64 frames early: senders filled
    its ring and dropped a frame between its look at the write index and at the drop count."""
    sender = unix_bus_factory()
    stuck = unix_bus_factory(rx_buffer_frames=16)
    state = {"armed": True, "burst": lambda: [sender.send(_msg(0x100 + i)) for i in range(20)]}
    for name in ("U64", "U64x2"):
        real = getattr(constants, name)
        _stand_in(monkeypatch, name, _PreemptedAtTheWriteIndex(real, stuck._ring.mm, state))
    got = _ids_until_empty(stuck, path)
    assert not state["armed"] and sender.tx_dropped == 4
    assert got == [0x100 + i for i in range(16)] + ["err"], "the gap is after the 16 frames"
    assert (stuck.rx_overruns, stuck.rx_lost) == (1, 4)


class _PreemptedBeforeTheDropCount:
    """The transport's word struct, with the receiver running (``drain``) while a sender that
    found the ring full has not counted its drop yet (a sender descheduled there)."""

    def __init__(self, real, drain) -> None:
        self.real, self.drain = real, drain

    def pack_into(self, buf, offset: int, *values) -> None:
        if self.drain is not None and offset == constants.OFF_LOST:
            drain, self.drain = self.drain, None
            drain()
        self.real.pack_into(buf, offset, *values)

    def __getattr__(self, name: str):
        return getattr(self.real, name)


@pytest.mark.parametrize("path", ["recv", "recv_raw"])
def test_a_drop_counted_after_the_receiver_reported_its_gap_is_the_same_gap(
    unix_bus_factory: Factory, monkeypatch: pytest.MonkeyPatch, path: str
) -> None:
    """CI saw a 64-frame logger get two overrun error frames in a row for one gap: a sender
    saw the ring full, and before it counted its drop the receiver read the ring empty and
    reported the drops counted so far."""
    sender = unix_bus_factory()
    stuck = unix_bus_factory(rx_buffer_frames=16)
    got: list = []

    def take() -> None:
        got.extend(_ids_until_empty(stuck, path))

    for i in range(18):  # 16 in the ring, 2 dropped
        sender.send(_msg(0x100 + i))
    hook = _PreemptedBeforeTheDropCount(constants.U64, take)
    _stand_in(monkeypatch, "U64", hook)
    sender.send(_msg(0x1F0))  # dropped: the ring was full when the sender looked
    monkeypatch.undo()
    assert hook.drain is None and sender.tx_dropped == 3
    sender.send(_msg(0x1FF))
    take()
    assert got == [0x100 + i for i in range(16)] + ["err", 0x1FF], "one gap, one error frame"
    assert (stuck.rx_overruns, stuck.rx_lost) == (1, 3)
    sender.send(_msg(0x1F1))  # a gap after a frame is a gap of its own
    for i in range(17):
        sender.send(_msg(0x200 + i))
    take()
    assert got[18:] == [0x1F1, *[0x200 + i for i in range(15)], "err"]
    assert (stuck.rx_overruns, stuck.rx_lost) == (2, 5)


class _PreemptedAfterTheReadIndex:
    """The transport's word struct, with a burst of the senders right after the receiver
    moved its read index (a receiver descheduled there)."""

    def __init__(self, real, mm, burst) -> None:
        self.real, self.mm, self.burst = real, mm, burst

    def pack_into(self, buf, offset: int, *values) -> None:
        self.real.pack_into(buf, offset, *values)
        if self.burst is not None and buf is self.mm and offset == constants.OFF_READ:
            burst, self.burst = self.burst, None
            burst()

    def __getattr__(self, name: str):
        return getattr(self.real, name)


def test_recv_raw_returns_the_frame_it_read_when_senders_reuse_its_slot_at_once(
    unix_bus_factory: Factory, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A full ring's oldest slot is free for the senders as soon as the read index passes
    it: the data must have been taken out before."""
    sender = unix_bus_factory()
    stuck = unix_bus_factory(rx_buffer_frames=16)
    for i in range(16):
        sender.send(_msg(0x100 + i, bytes([i] * 8)))
    hook = _PreemptedAfterTheReadIndex(
        constants.U64, stuck._ring.mm, lambda: sender.send(_msg(0x1FF, b"\xee" * 8))
    )
    _stand_in(monkeypatch, "U64", hook)
    got = [stuck.recv_raw(0) for _ in range(17)]
    assert hook.burst is None and sender.tx_dropped == 0
    assert [(g[0], bytes(g[2])) for g in got] == [
        *[(0x100 + i, bytes([i] * 8)) for i in range(16)],
        (0x1FF, b"\xee" * 8),
    ]


def test_one_order_for_every_receiver_and_the_own_echo(unix_bus_factory: Factory) -> None:
    """Frames of several senders (threads) reach every receiver in one order, with one
    timestamp each, non-decreasing in that order."""
    import threading

    senders = [unix_bus_factory(receive_own_messages=True) for _ in range(3)]
    listeners = [unix_bus_factory() for _ in range(2)]

    def burst(i: int) -> None:
        for k in range(300):
            senders[i].send(_msg(0x100 + i, k.to_bytes(2, "little")))

    threads = [threading.Thread(target=burst, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    seqs = []
    for bus in senders + listeners:
        got = _drain(bus)
        seqs.append([(m.arbitration_id, bytes(m.data), m.timestamp) for m in got])
    assert all(len(q) == 900 for q in seqs)
    assert all(q == seqs[0] for q in seqs), "every receiver, echo included, in one order"
    stamps = [t for _, _, t in seqs[0]]
    assert stamps == sorted(stamps)
    # each sender's frames stay in its own order
    for i in range(3):
        mine = [int.from_bytes(d, "little") for a, d, _ in seqs[0] if a == 0x100 + i]
        assert mine == list(range(300))


def test_filtered_receiver_buffers_only_what_it_accepts(unix_bus_factory: Factory) -> None:
    """Cyclic frames that a filtered bus would drop never fill its buffer (no false overrun)."""
    a = unix_bus_factory()
    b = unix_bus_factory(
        rx_buffer_frames=16, can_filters=[{"can_id": 0x581, "can_mask": 0x7FF, "extended": False}]
    )
    for k in range(200):
        a.send(_msg(0x181 + k % 3))
        if k % 50 == 0:
            a.send(_msg(0x581, bytes([k])))
    got = _drain(b)
    assert [bytes(m.data)[0] for m in got] == [0, 50, 100, 150]
    assert b.rx_overruns == 0


def test_peer_that_shut_down_is_dropped(unix_bus_factory: Factory) -> None:
    a, b, c = unix_bus_factory(), unix_bus_factory(), unix_bus_factory()
    a.send(_msg(0x1))  # caches b and c
    b.shutdown()
    assert not Path(b._own_path).exists()
    a.send(_msg(0x2))
    assert [m.arbitration_id for m in _drain(c)] == [0x1, 0x2]
    assert all(p != b._own_path for p in a.peers)
    b.shutdown()  # idempotent


def test_stale_socket_file_of_a_dead_process_is_unlinked(
    unix_bus_factory: Factory, unix_channel: str
) -> None:
    a, b = unix_bus_factory(), unix_bus_factory()
    ghost = UnixCanBus(unix_channel)
    stale = ghost._own_path
    memory = os.readlink(ghost._ring.path)  # the ring's memory (/dev/shm where there is one)
    assert os.path.exists(memory)
    ghost._sock.close()  # a crash: the files stay, nobody is bound to the socket
    ghost._sock = None
    a.send(_msg(0x3))
    assert a.peers_lost == 1
    assert not os.path.exists(stale)
    ring = stale[: -len(".sock")] + ".ring"
    assert not os.path.lexists(ring)
    assert not os.path.exists(memory), "the ring's memory is freed too"
    assert [m.arbitration_id for m in _drain(b)] == [0x3]
    a.send(_msg(0x4))
    assert a.peers_lost == 1


def test_rings_of_dead_processes_are_swept_from_dev_shm(unix_channel: str) -> None:
    """A killed bus whose channel directory is gone leaves its ring's memory in /dev/shm;
    the next bus of the user removes it (its owner pid is dead), and no live one."""
    if not os.path.isdir("/dev/shm"):
        pytest.skip("no /dev/shm on this host: rings live in the channel directory")
    live = UnixCanBus(unix_channel)
    try:
        orphan = f"/dev/shm/immhil-ring-{os.geteuid()}-000000000000-test.ring"
        with open(os.readlink(live._ring.path), "rb") as fh:
            head = bytearray(fh.read(192))
        child = subprocess.Popen([sys.executable, "-c", "pass"])
        child.wait()
        head[20:24] = child.pid.to_bytes(4, "little")  # owner: a process that has exited
        with open(orphan, "wb") as fh:
            fh.write(head)
        UnixCanBus(unix_channel).shutdown()
        assert not os.path.exists(orphan)
        assert os.path.exists(os.readlink(live._ring.path))
    finally:
        live.shutdown()


def test_datagrams_are_only_wake_ups(unix_bus_factory: Factory) -> None:
    """Whatever arrives on the socket only wakes the bus: frames come from its buffer."""
    a, b = unix_bus_factory(), unix_bus_factory()
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        raw.sendto(b"short", b._own_path)
        raw.sendto(WIRE_FORMAT.pack(1, 0, 1, 0, 0x10, b"x"), b._own_path)  # an old-style frame
    finally:
        raw.close()
    assert b.recv(0.05) is None and b.rx_frames == 0
    a.send(_msg(0x55))
    got = b.recv(RECV_TIMEOUT)
    assert got is not None and got.arbitration_id == 0x55
    assert b.recv(0) is None


def test_malformed_slots_are_counted_and_skipped(unix_bus_factory: Factory) -> None:
    a, b = unix_bus_factory(), unix_bus_factory()
    for aid in (0x10, 0x11, 0x12, 0x13):
        a.send(_msg(aid))
    mm, size = b._ring.mm, SLOT_FORMAT.size
    base = len(mm) - b.rx_buffer_frames * size  # the slots follow the header
    head = 24  # the frame part of a slot follows lost, timestamp, pid, bus id
    mm[base + head] = 9  # slot 0: bad version
    mm[base + size + head + 2] = 9  # slot 1: classic DLC 9
    mm[base + 2 * size + head + 1] = 0x40  # slot 2: unknown flag
    got = _drain(b)
    assert [m.arbitration_id for m in got] == [0x13]
    assert b.rx_malformed == 3 and b.rx_frames == 1


def test_receive_own_messages(unix_bus_factory: Factory) -> None:
    a, b = unix_bus_factory(receive_own_messages=True), unix_bus_factory()
    a.send(_msg(0x77))
    own = a.recv(RECV_TIMEOUT)
    assert own is not None and own.arbitration_id == 0x77 and not own.is_rx
    other = b.recv(RECV_TIMEOUT)
    assert other is not None and other.arbitration_id == 0x77
    assert a.recv(0) is None, "exactly one echo"


def test_filters_are_applied(unix_bus_factory: Factory) -> None:
    a = unix_bus_factory()
    b = unix_bus_factory(can_filters=[{"can_id": 0x180, "can_mask": 0x780}])
    for arbitration_id in (0x080, 0x181, 0x201, 0x182):
        a.send(_msg(arbitration_id))
    assert [m.arbitration_id for m in _drain(b)] == [0x181, 0x182]


def test_passive_bus_refuses_to_send(unix_bus_factory: Factory) -> None:
    a = unix_bus_factory()
    a.state = can.BusState.PASSIVE
    with pytest.raises(UnixCanOperationError, match="passive"):
        a.send(_msg())
    a.state = can.BusState.ACTIVE
    a.send(_msg())


def test_operations_after_shutdown_raise(unix_bus_factory: Factory) -> None:
    a = unix_bus_factory()
    a.shutdown()
    with pytest.raises(UnixCanOperationError, match="shut down"):
        a.send(_msg())
    with pytest.raises(UnixCanOperationError):
        a.recv(0)


def test_unusable_channel_paths(tmp_path: Path) -> None:
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("x")
    with pytest.raises(UnixCanInitializationError, match="not a directory") as info:
        UnixCanBus(str(not_a_dir))
    assert isinstance(info.value, BusError) and isinstance(info.value, can.CanInitializationError)
    long_dir = tmp_path / ("d" * 120)
    with pytest.raises(UnixCanInitializationError, match="107 bytes"):
        UnixCanBus(str(long_dir))
    with pytest.raises(UnixCanError):
        channel_directory("..")
    with pytest.raises(UnixCanInitializationError, match="name or a directory"):
        UnixCanBus(3)  # type: ignore[arg-type]
    with pytest.raises(UnixCanInitializationError, match="needs a channel"):
        can.Bus(interface="immhil_unix", ignore_config=True)


def test_entry_point_opens_the_bus(unix_channel: str) -> None:
    with (
        can.Bus(interface="immhil_unix", channel=unix_channel) as a,
        can.Bus(interface="immhil_unix", channel=unix_channel, bitrate=1_000_000) as b,
    ):
        assert isinstance(a, UnixCanBus)
        a.send(_msg(0x99))
        got = b.recv(RECV_TIMEOUT)
        assert got is not None and got.arbitration_id == 0x99
    assert os.listdir(unix_channel) == []


def test_detect_available_configs_lists_named_channels(tmp_path: Path, monkeypatch) -> None:
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    bus = UnixCanBus("chanx")
    dead = UnixCanBus("chandead")
    dead._sock.close()  # killed: its files stay behind, nobody is bound to them
    dead._sock = None
    (tmp_path / f"immhil-can-{os.geteuid()}" / "chanempty").mkdir()
    try:
        configs = can.detect_available_configs(interfaces=["immhil_unix"])
    finally:
        bus.shutdown()
        dead.shutdown()
        unlink_files(dead._own_path[: -len(".sock")])  # what the dead process left
    assert [c["channel"] for c in configs] == ["chanx"], "only channels with a live bus"
    assert {"interface": "immhil_unix", "channel": "chanx"} in configs


CHILD = textwrap.dedent(
    """
    import sys
    import can
    from immhil.bus.unixcan import UnixCanBus

    bus = UnixCanBus(sys.argv[1])
    try:
        bus.send(can.Message(arbitration_id=0x100, data=b"ready", is_extended_id=False))
        msg = bus.recv(timeout=60)
        if msg is None:
            sys.exit(3)
        reply = can.Message(
            arbitration_id=msg.arbitration_id + 1,
            data=bytes(reversed(msg.data)),
            is_extended_id=False,
        )
        bus.send(reply)
    finally:
        bus.shutdown()
    """
)


def test_second_process_exchanges_frames(unix_bus_factory: Factory, unix_channel: str) -> None:
    bus = unix_bus_factory()
    child = subprocess.Popen([sys.executable, "-c", CHILD, unix_channel])
    try:
        ready = bus.recv(60)
        assert ready is not None and bytes(ready.data) == b"ready"
        assert ready.is_rx, "a frame of another process (node) is received"
        bus.send(_msg(0x200, b"\x01\x02\x03"))
        reply = bus.recv(60)
        assert reply is not None
        assert (reply.arbitration_id, bytes(reply.data)) == (0x201, b"\x03\x02\x01")
        assert child.wait(60) == 0
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()


def test_can_logger_records_frames(
    unix_bus_factory: Factory, unix_channel: str, tmp_path: Path
) -> None:
    log = tmp_path / "frames.log"
    logger = start_can_logger(unix_channel, log)
    try:
        bus = unix_bus_factory()
        sent = [_msg(0x180 + i, bytes([i, 2 * i])) for i in range(20)]
        for msg in sent:  # spread over about a second, as a slow cyclic sender
            bus.send(msg)
            time.sleep(0.05)
        time.sleep(0.5)  # let the logger read the last frames before it is interrupted
        logger.send_signal(signal.SIGINT)
        logger.wait(30)
    finally:
        if logger.poll() is None:
            logger.kill()
            logger.wait()
    assert bus.tx_dropped == 0
    logged = list(can.LogReader(str(log)))
    assert [(m.arbitration_id, bytes(m.data)) for m in logged] == [
        (m.arbitration_id, bytes(m.data)) for m in sent
    ]


def test_can_player_replays_a_log_onto_the_bus(
    unix_bus_factory: Factory, unix_channel: str, tmp_path: Path
) -> None:
    """python-can's player puts a recorded log on the bus, in order and paced by its times."""
    log = tmp_path / "replay.log"
    sent = [_msg(0x180 + i, bytes([i, 3 * i])) for i in range(20)]
    writer = can.Logger(str(log))
    for i, msg in enumerate(sent):
        msg.timestamp = 1000.0 + 0.01 * i  # 10 ms apart
        msg.channel = "can0"
        writer.on_message_received(msg)
    writer.stop()
    listener = unix_bus_factory()
    player = subprocess.run(
        [sys.executable, "-m", "can.player", "-i", "immhil_unix", "-c", unix_channel, str(log)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert player.returncode == 0, player.stderr
    got = _drain(listener)
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (m.arbitration_id, bytes(m.data)) for m in sent
    ]
    assert all(m.is_rx for m in got), "frames of another process"
    span = got[-1].timestamp - got[0].timestamp
    assert span >= 0.15, f"replayed at the log's pace (190 ms), got {span * 1e3:.0f} ms"


def test_can_viewer_shows_the_frames_on_the_bus(unix_bus_factory: Factory, unix_channel: str):
    """python-can's curses viewer, in a pseudo terminal, lists a frame sent on the bus."""
    import pty

    pid, fd = pty.fork()
    if pid == 0:  # the child: the viewer on the pseudo terminal
        os.environ["TERM"] = "xterm"
        os.execv(
            sys.executable,
            [sys.executable, "-m", "can.viewer", "-i", "immhil_unix", "-c", unix_channel],
        )
    sender = unix_bus_factory()
    screen = b""
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (b"0x5A5" in screen and b"DE AD" in screen):
            sender.send(_msg(0x5A5, b"\xde\xad"))
            readable, _, _ = select.select([fd], [], [], 0.2)
            if readable:
                try:
                    screen += os.read(fd, 65536)
                except OSError:
                    break
        assert b"0x5A5" in screen, screen[-2000:]
        assert b"DE AD" in screen
        os.write(fd, b"q")  # the viewer's quit key
        deadline = time.monotonic() + 30
        status = None
        while time.monotonic() < deadline:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                break
            if select.select([fd], [], [], 0.1)[0]:
                with contextlib.suppress(OSError):
                    os.read(fd, 65536)
        assert status is not None and os.waitstatus_to_exitcode(status) == 0
    finally:
        with contextlib.suppress(ChildProcessError, ProcessLookupError):
            if os.waitpid(pid, os.WNOHANG) == (0, 0):
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
        os.close(fd)


# -- bus configs (immhil.bus.busconfig): the YAML files that select this transport -------------


@pytest.mark.parametrize(
    ("name", "interface", "channel"),
    [
        ("local", "immhil_unix", "immhil0"),
        ("vcan", "socketcan", "vcan0"),
        ("virtual", "virtual", "immhil-virtual"),
    ],
)
def test_shipped_bus_configs_load(name: str, interface: str, channel: str) -> None:
    cfg = load_bus(name)
    assert (cfg.name, cfg.interface, cfg.channel, cfg.bitrate) == (
        name,
        interface,
        channel,
        1_000_000,
    )
    assert cfg.source is not None and cfg.source.name == f"{name}.yaml"
    assert load_bus(cfg.source) == cfg


def test_open_bus_local_with_channel_override(unix_channel: str) -> None:
    cfg = load_bus("local")
    a = open_bus(cfg, channel=unix_channel)
    b = open_bus(cfg, channel=unix_channel)
    try:
        assert isinstance(a, UnixCanBus) and a.directory == Path(unix_channel)
        a.send(_msg(0x80, b"\x01"))
        got = b.recv(RECV_TIMEOUT)
        assert got is not None and bytes(got.data) == b"\x01"
    finally:
        a.shutdown()
        b.shutdown()


def test_open_bus_virtual() -> None:
    bus = open_bus(load_bus("virtual"), channel="immhil-test-virtual")
    try:
        assert "Virtual" in type(bus).__name__
    finally:
        bus.shutdown()


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bus.yaml"
    path.write_text(textwrap.dedent(text))
    return path


BASE = "name: x\ninterface: virtual\nchannel: c\n"


@pytest.mark.parametrize(
    ("text", "key", "message"),
    [
        (BASE + "bitrate: 1000000\nspeed: 3\n", "speed", "unknown"),
        ("name: x\ninterface: virtual\nchannel: c\n", "bitrate", "missing"),
        ("name: x\ninterface: virtual\nchannel: c\nbitrate: fast\n", "bitrate", "integer"),
        ("name: x\ninterface: virtual\nchannel: c\nbitrate: true\n", "bitrate", "integer"),
        ("name: x\ninterface: virtual\nchannel: c\nbitrate: 10\n", "bitrate", "between"),
        ("name: x\ninterface: nope\nchannel: c\nbitrate: 1000000\n", "interface", "unknown"),
        ("name: x\ninterface: virtual\nchannel: [1]\nbitrate: 1000000\n", "channel", "string"),
        (
            "name: x\ninterface: virtual\nchannel: c\nbitrate: 1000000\noptions: {channel: d}\n",
            "options.channel",
            "top level",
        ),
        (BASE + "bitrate: 1000000\noptions: 3\n", "options", "mapping"),
    ],
)  # fmt: skip
def test_bad_bus_configs_name_file_key_value(
    tmp_path: Path, text: str, key: str, message: str
) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError, match=message) as info:
        load_bus(path)
    assert info.value.key == key and info.value.file == str(path)


def test_unknown_bus_name_and_bad_yaml(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no bus config") as info:
        load_bus("no-such-bus")
    assert info.value.value == "no-such-bus"
    with pytest.raises(ConfigError, match="YAML syntax error"):
        load_bus(_write(tmp_path, "name: [unclosed\n"))
    with pytest.raises(ConfigError, match="mapping"):
        load_bus(_write(tmp_path, "- 1\n- 2\n"))


def test_options_are_passed_to_python_can(unix_channel: str, tmp_path: Path) -> None:
    path = _write(
        tmp_path,
        f"""
        name: own
        interface: immhil_unix
        channel: {unix_channel}
        bitrate: 500000
        options: {{receive_own_messages: true}}
        """,
    )
    cfg = load_bus(path)
    assert cfg.bus_kwargs(bitrate=250000)["bitrate"] == 250000
    bus = open_bus(cfg)
    try:
        bus.send(_msg(0x11))
        own = bus.recv(RECV_TIMEOUT)
        assert own is not None and not own.is_rx
    finally:
        bus.shutdown()


def test_open_bus_wraps_python_can_errors_with_a_hint(tmp_path: Path) -> None:
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("")
    with pytest.raises(BusError, match="not a directory"):
        open_bus(load_bus("local"), channel=str(not_a_dir))
    if not vcan_available():
        with pytest.raises(BusError, match="vcan0|SocketCAN|Linux") as info:
            open_bus(load_bus("vcan"))
        assert "sudo" in str(info.value) or "local" in str(info.value)


@pytest.mark.vcan
@pytest.mark.skipif(not vcan_available(), reason="no SocketCAN vcan0 interface on this host")
def test_vcan_exchanges_frames() -> None:
    cfg = load_bus("vcan")
    a, b = open_bus(cfg), open_bus(cfg)
    try:
        a.send(_msg(0x181, b"\x01\x02"))
        got = b.recv(RECV_TIMEOUT)
        assert got is not None and got.arbitration_id == 0x181
    finally:
        a.shutdown()
        b.shutdown()


def test_sender_side_filtering_skips_peers_that_would_drop(tmp_path_factory):
    """A bus with receive filters publishes them; senders do not even send it other frames."""
    chan = str(tmp_path_factory.mktemp("flt"))
    a = UnixCanBus(chan)
    b = UnixCanBus(chan, can_filters=[{"can_id": 0x181, "can_mask": 0x7FF, "extended": False}])
    c = UnixCanBus(chan)
    try:
        flt = Path(b._own_path[: -len(".sock")] + ".flt")
        assert flt.exists()
        for aid in (0x080, 0x181, 0x201):
            a.send(can.Message(arbitration_id=aid, data=[1], is_extended_id=False))
        got_b = [m.arbitration_id for m in iter(lambda: b.recv(0.05), None)]
        got_c = [m.arbitration_id for m in iter(lambda: c.recv(0.05), None)]
        assert got_b == [0x181]
        assert got_c == [0x080, 0x181, 0x201]
        # only one frame reached b's buffer: the other two were never written into it
        assert b.rx_frames == 1
        b.set_filters(None)  # filters removed: b receives everything again
        assert not flt.exists()
        a.send(can.Message(arbitration_id=0x080, data=[1], is_extended_id=False))
        assert b.recv(0.5).arbitration_id == 0x080
    finally:
        for bus in (a, b, c):
            bus.shutdown()
    assert not list(Path(chan).glob("*.flt"))
