"""The fake inverter survives any frame (issue 26): malformed, short, long, unknown or hostile
frames on any of its services are counted and ignored, or answered with the SDO abort of
CiA 301, never an exception (docs/faults.md, "Hostile frames").

In process the frames go to :meth:`FakeInverter.handle` with a python-can ``virtual`` bus
for the answers (as tests/emulator/test_fake_inverter.py does it); then through the receive loop
(:meth:`FakeInverter.serve`): in a thread over the ``virtual`` bus, and in a real
``python -m immhil.emulator.fake_inverter`` process from a bus of the test's own on its private
``immhil_unix`` channel.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any

import can
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from immhil.bus.busconfig import load_bus, open_bus
from immhil.bus.cia301 import ABORT_COMMAND, NmtService
from immhil.bus.codec import FrameCodec
from immhil.emulator.fake_inverter import FakeInverter
from immhil.emulator.process import stop_line

SDO_1000 = bytes([0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0])  # SDO upload of 0x1000 (device type)
OWN_IDS = (0x081, 0x082, 0x581, 0x582, 0x701, 0x702)  # EMCY, SDO response, heartbeat
SERVICE_IDS = (
    0x000, 0x080, *OWN_IDS, 0x181, 0x182, 0x281, 0x282, 0x381, 0x481,  # NMT, SYNC, TPDOs
    0x201, 0x202, 0x301, 0x401, 0x501, 0x601, 0x602, 0x603, 0x67F,  # RPDOs, SDO requests
)  # fmt: skip
FUZZ = settings(
    max_examples=200,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


def _std(cob: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=cob, is_extended_id=False, data=data)


class Rig:
    """A fake inverter on a virtual bus, fed frame by frame, and the answers it sends."""

    def __init__(self, machine: Any, mold: Any, codec: FrameCodec) -> None:
        channel = f"frames-{os.getpid()}-{time.monotonic_ns()}"
        self.bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
        self.probe = can.Bus(interface="virtual", channel=channel, ignore_config=True)
        self.now = 100.0
        self.codec = codec
        self.counter = 0
        self.inv = FakeInverter(
            self.bus, machine, mold, codec=codec, sync_timeout_ms=None, clock=lambda: self.now
        )
        self.inv.boot()
        self.answers()  # the boot-ups

    def close(self) -> None:
        try:
            self.inv.close()
        finally:
            self.bus.shutdown()
            self.probe.shutdown()

    def send(self, msg: can.Message) -> list[tuple[int, bytes]]:
        """One frame into the inverter; what it sent in return."""
        self.now += 0.001
        self.inv.handle(msg, self.now)
        self.inv.check(self.now)
        return self.answers()

    def frame(self, cob: int, data: bytes) -> list[tuple[int, bytes]]:
        return self.send(_std(cob, data))

    def answers(self) -> list[tuple[int, bytes]]:
        return [
            (m.arbitration_id, bytes(m.data)) for m in iter(lambda: self.probe.recv(0.0), None)
        ]

    def sync(self) -> list[tuple[int, bytes]]:
        self.counter = self.codec.next_sync_counter(self.counter)
        return self.frame(0x080, self.codec.encode_sync(self.counter))

    def sync_counter(self) -> None:
        """The SYNC counter the codec sends, written as a bring-up does (0x1019 defaults to
        0 and is writable only while 0x1006 is 0): 0x1006 = 0, 0x1019, 0x1006 = 1000 us."""
        overflow = self.codec.sync_overflow
        writes = ((0x23, 0x1006, 0), (0x2F, 0x1019, overflow), (0x23, 0x1006, 1000))
        for sdo_rx in (0x601, 0x602):
            for command, index, value in writes:
                self.frame(sdo_rx, struct.pack("<BHBI", command, index, 0, value))

    def bring_up(self) -> None:
        """The SYNC counter, NMT start, the drive enabled by SDO, a few SYNCs and
        setpoints."""
        self.sync_counter()
        self.frame(0x000, bytes([0x01, 0x00]))
        for word in (0x06, 0x07, 0x0F):
            self.frame(0x601, bytes([0x2B, 0x40, 0x60, 0x00, word, 0, 0, 0]))
        for _ in range(3):
            self.sync()
            self.frame(0x201, self.codec.encode_setpoint(100.0, 0x0F, self.counter))

    def upload_1000(self) -> list[tuple[int, bytes]]:
        return [(cob, data) for cob, data in self.frame(0x601, SDO_1000) if cob == 0x581]


@pytest.fixture
def rig(machine: Any, mold: Any, codec: FrameCodec) -> Iterator[Rig]:
    r = Rig(machine, mold, codec)
    try:
        yield r
    finally:
        r.close()


def _abort(answers: list[tuple[int, bytes]], cob: int, index: int, sub: int) -> None:
    assert answers == [(cob, struct.pack("<BHBL", 0x80, index, sub, ABORT_COMMAND))]


# -- the cases of the issue, one by one ---------------------------------------------------------


def test_a_zero_byte_sdo_request_is_dropped_and_counted(rig: Rig) -> None:
    rig.bring_up()
    assert rig.frame(0x601, b"") == []
    assert rig.frame(0x602, b"") == []
    assert rig.inv.counters.malformed_frames == 2
    ((cob, data),) = rig.upload_1000()
    assert data[:4] == bytes([0x43, 0x00, 0x10, 0x00])


def test_sdo_requests_too_short_or_long_or_unknown_are_aborted_or_dropped(rig: Rig) -> None:
    for n in (1, 2, 3):  # too short for a multiplexer
        assert rig.frame(0x601, SDO_1000[:n]) == []
    for n in (4, 5, 7):  # the multiplexer is there, the frame not of CiA 301
        _abort(rig.frame(0x601, SDO_1000[:n]), 0x581, 0x1000, 0)
    _abort(rig.frame(0x602, SDO_1000 + b"\x00" * 4), 0x582, 0x1000, 0)  # 12 bytes (CAN FD)
    _abort(rig.frame(0x601, bytes([0xE0, 0x41, 0x60, 0x02, 0, 0, 0, 0])), 0x581, 0x6041, 2)
    assert rig.inv.counters.malformed_frames == 8
    assert rig.inv.counters.malformed == 8


def test_a_block_upload_switches_to_a_normal_upload_only_if_the_client_allows(rig: Rig) -> None:
    """CiA 301: the protocol switch threshold (byte 5 of the initiate) 0 forbids the switch
    (canopen's client sends 0): abort 0x05040001; 8 allows it for the 4 bytes of 0x1000."""
    block = bytes([0xA4, 0x00, 0x10, 0x00, 127, 0, 0, 0])  # ccs 5, CRC, initiate; blksize 127
    _abort(rig.frame(0x601, block), 0x581, 0x1000, 0)
    answers = rig.frame(0x601, block[:5] + bytes([8]) + block[6:])
    assert [data[:4] for _, data in answers] == [bytes([0x43, 0x00, 0x10, 0x00])]
    assert rig.inv.counters.malformed_frames == 0


def test_a_segment_outside_a_transfer(rig: Rig) -> None:
    # no transfer ever: no multiplexer to answer with, dropped
    assert rig.frame(0x601, bytes([0x60, 0, 0, 0, 0, 0, 0, 0])) == []  # upload segment
    assert rig.frame(0x601, bytes([0x00, 1, 2, 3, 4, 5, 6, 7])) == []  # download segment
    # after an expedited upload: the abort names that transfer's multiplexer
    assert len(rig.upload_1000()) == 1
    _abort(rig.frame(0x601, bytes([0x60, 0, 0, 0, 0, 0, 0, 0])), 0x581, 0x1000, 0)
    _abort(rig.frame(0x601, bytes([0x0B, 1, 2, 3, 4, 5, 6, 7])), 0x581, 0x1000, 0)
    assert rig.inv.counters.malformed_frames == 4
    # a segmented upload (0x1008, the device name) with a short segment request in it
    ((_, init),) = rig.frame(0x601, bytes([0x40, 0x08, 0x10, 0x00, 0, 0, 0, 0]))
    assert init[0] == 0x41
    _abort(rig.frame(0x601, bytes([0x60])), 0x581, 0x1008, 0)
    assert rig.inv.counters.malformed_frames == 5


def test_an_abort_request_is_never_answered(rig: Rig) -> None:
    assert rig.frame(0x601, bytes([0x80, 0x00, 0x10, 0x00])) == []  # short: malformed
    assert rig.frame(0x601, struct.pack("<BHBL", 0x80, 0x1000, 0, 0x08000000)) == []
    assert rig.inv.counters.malformed_frames == 1
    assert len(rig.upload_1000()) == 1


def test_malformed_nmt_frames_change_nothing(rig: Rig) -> None:
    for data in (b"", b"\x01", b"\x01\x00\x00", b"\x03\x00", b"\x81\x80", bytes(8)):
        assert rig.frame(0x000, data) == []
    assert rig.inv.counters.malformed_frames == 6
    assert not rig.inv.drive_node.operational
    assert len(rig.upload_1000()) == 1  # still PRE-OPERATIONAL
    rig.frame(0x000, b"\x01\x05")  # to another node: well formed, not ours
    assert rig.inv.counters.malformed_frames == 6 and not rig.inv.drive_node.operational


def test_frames_of_another_sender_on_its_own_ids(rig: Rig) -> None:
    rig.bring_up()
    k = rig.inv.drive.k
    for cob in (*OWN_IDS, 0x181, 0x281, 0x182):
        assert rig.frame(cob, bytes(8)) == []
    assert rig.inv.counters.foreign_frames == 9
    assert rig.inv.drive.k == k  # none of them stepped the plant
    rig.inv.close()
    assert stop_line(rig.inv).endswith(", frames of another sender on its own CAN-IDs: 9")


def test_frames_for_no_service_are_ignored_and_counted(rig: Rig) -> None:
    rig.bring_up()
    frames = [
        _std(0x123, bytes(3)),
        _std(0x603, SDO_1000),  # another node's SDO
        can.Message(arbitration_id=0x601, is_extended_id=True, data=b""),
        can.Message(arbitration_id=0x000, is_error_frame=True, data=bytes(8)),
        can.Message(arbitration_id=0x601, is_extended_id=False, is_remote_frame=True, dlc=0),
        can.Message(arbitration_id=0x701, is_extended_id=False, is_remote_frame=True, dlc=1),
        can.Message(arbitration_id=0x281, is_extended_id=False, is_remote_frame=True, dlc=8),
    ]
    for msg in frames:
        assert rig.send(msg) == []
    c = rig.inv.counters
    assert (c.ignored_frames, c.malformed, c.foreign_frames) == (7, 0, 0)


def test_bad_syncs_and_rpdos_count_as_malformed_in_the_stop_line(rig: Rig) -> None:
    rig.bring_up()
    k = rig.inv.drive.k
    assert [cob for cob, _ in rig.frame(0x080, b"")] == [0x081]  # EMCY 0x8240, once
    rig.frame(0x080, bytes([1, 2]))
    rig.frame(0x080, bytes([0]))  # counter 0
    rig.frame(0x201, b"\x00")
    rig.frame(0x601, b"")
    assert rig.inv.drive.k == k
    c = rig.inv.counters
    assert (c.bad_syncs, c.bad_rpdos, c.malformed_frames, c.malformed) == (3, 1, 1, 5)
    assert stop_line(rig.inv).endswith(", malformed frames ignored: 5")
    assert len(rig.sync()) == 3  # the next good SYNC: the three TPDOs
    assert rig.inv.drive.k == k + 1


# -- fuzz: arbitrary frames on every service, interleaved with SYNCs ----------------------------

_SDO_COMMANDS = (0x00, 0x10, 0x21, 0x23, 0x2B, 0x2F, 0x40, 0x60, 0x70, 0x80, 0xA0, 0xA4, 0xC0,
                 0xC6, 0xE0, 0xFF)  # fmt: skip
_OBJECTS = (0x1000, 0x1001, 0x1008, 0x1017, 0x1018, 0x6040, 0x6041, 0x1800, 0x1A00, 0x1400)


@st.composite
def _payload(draw: st.DrawFn, cob: int) -> bytes:
    if 0x601 <= cob <= 0x67F and draw(st.booleans()):  # an SDO request that looks like one
        index = draw(st.sampled_from(_OBJECTS) | st.integers(0, 0xFFFF))
        head = bytes([draw(st.sampled_from(_SDO_COMMANDS)), index & 0xFF, index >> 8])
        head += bytes([draw(st.integers(0, 3) | st.integers(0, 255))])
        raw = head + draw(st.binary(min_size=4, max_size=4))
        return raw[: draw(st.integers(0, 8) | st.just(8))]
    if cob == 0x000 and draw(st.booleans()):
        return bytes([draw(st.sampled_from((0, 1, 2, 3, 0x80, 0x81, 0x82, 0xFF))),
                      draw(st.sampled_from((0, 1, 2, 3, 127, 128, 255)))])  # fmt: skip
    return draw(st.binary(max_size=8) | st.binary(min_size=9, max_size=64))


@st.composite
def _frame(draw: st.DrawFn) -> can.Message | None:
    """A frame on any service id (None: a good SYNC and setpoint of the master instead)."""
    kind = draw(st.sampled_from(("std", "std", "std", "std", "sync", "rtr", "ext", "err")))
    if kind == "sync":
        return None
    cob = draw(st.sampled_from(SERVICE_IDS) | st.integers(0, 0x7FF))
    if kind == "std":
        return _std(cob, draw(_payload(cob)))
    if kind == "rtr":
        return can.Message(
            arbitration_id=cob,
            is_extended_id=False,
            is_remote_frame=True,
            dlc=draw(st.integers(0, 8)),
        )
    data = draw(st.binary(max_size=8))
    if kind == "ext":
        return can.Message(arbitration_id=draw(st.integers(0, 0x1FFFFFFF)), data=data)
    return can.Message(arbitration_id=cob, is_error_frame=True, data=data)


class _Tracebacks(logging.Handler):
    """The exceptions canopen's SDO server caught and logged (a bug of the object handlers)."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        if record.exc_info:
            self.records.append(record)


def _foreign(rig: Rig, cob: int) -> bool:
    """True if only the two nodes send on ``cob`` and no service of theirs takes it."""
    pdo = rig.inv.pdo
    return (
        (cob in OWN_IDS or cob in pdo.tx_ids)
        and cob not in (pdo.sync_id, pdo.sensor_sync_id, 0)
        and cob not in pdo.rx
    )


def _accounted(
    rig: Rig, msg: can.Message, before: dict[str, int], foreign: bool, answers: list
) -> None:
    """The frame moved a counter, was answered, or is a well-formed command with no answer;
    the clear cases in the counter they belong to."""
    after = dataclasses.asdict(rig.inv.counters)
    moved = {k for k in after if after[k] != before[k]} - {
        "tpdos",
        "faults",
        "fault_reaction_steps",
    }
    data, cob = bytes(msg.data), msg.arbitration_id
    if msg.is_error_frame or msg.is_extended_id:
        assert moved == {"ignored_frames"}, (msg, moved)
        return
    if msg.is_remote_frame:
        assert moved == ({"ignored_frames"} if not answers else set()), (msg, moved)
        return
    if cob == 0x000 and (
        len(data) != 2 or data[0] not in (1, 2, 0x80, 0x81, 0x82) or data[1] > 127
    ):
        assert moved == {"malformed_frames"}, (msg, moved)
        return
    if foreign:
        assert moved == {"foreign_frames"} and answers == [], (msg, moved)
        return
    sdo = cob in (0x601, 0x602)
    if sdo and moved == {"sdo_dropped"}:
        return
    if sdo and (not data or data[0] >> 5 in (1, 2, 5, 6, 7) and len(data) < 4):
        assert moved == {"malformed_frames"} and answers == [], (msg, moved, answers)
        return
    if sdo and data[0] >> 5 in (1, 2, 5, 6, 7) and (len(data) != 8 or data[0] >> 5 == 7):
        assert moved == {"malformed_frames"}, (msg, moved)
        abort = b"\x80" + data[1:4] + ABORT_COMMAND.to_bytes(4, "little")
        assert answers == [(cob - 0x80, abort)], (msg, answers)
        return
    if moved:
        assert len(moved) == 1 or moved <= {"rpdos", "rpdos_ignored", "late_rpdos", "cycles"}, (
            msg,
            moved,
        )
        return
    well_formed_silent = (
        cob == 0x000  # an NMT command: no answer
        or (sdo and data[0] >> 5 == 4)  # an SDO abort request: never answered
    )
    assert answers or well_formed_silent, (msg, answers)


@FUZZ
@given(steps=st.lists(_frame(), min_size=1, max_size=30))
@example(steps=[_std(0x601, b"")])  # what killed the process (issue 26)
@example(  # a short segment request and a bad command specifier within a segmented upload
    steps=[_std(0x601, bytes([0x40, 0x08, 0x10, 0, 0, 0, 0, 0])), _std(0x601, b"\x60\x00"),
           _std(0x601, bytes([0xE0, 0x08, 0x10, 0])), None, _std(0x000, b"\x02\x00"),
           _std(0x601, b"")]
)  # fmt: skip
def test_any_frames_on_every_service(
    machine: Any, mold: Any, codec: FrameCodec, steps: list
) -> None:
    tracebacks = _Tracebacks()
    canopen_log = logging.getLogger("canopen")
    canopen_log.addHandler(tracebacks)
    rig = Rig(machine, mold, codec)
    try:
        rig.bring_up()
        for msg in steps:
            if msg is None:
                rig.sync()
                rig.frame(0x201, codec.encode_setpoint(50.0, 0x0F, rig.counter))
                continue
            before = dataclasses.asdict(rig.inv.counters)
            foreign = _foreign(rig, msg.arbitration_id)
            answers = rig.send(msg)  # no exception
            _accounted(rig, msg, before, foreign, answers)
        # the drive answers a valid SDO read, if its NMT state allows SDO, else it counts it
        dropped = rig.inv.counters.sdo_dropped
        answer = rig.upload_1000()
        if rig.inv.drive_node.allows(NmtService.SDO):
            assert [data[:4] for _, data in answer] == [bytes([0x43, 0x00, 0x10, 0x00])]
        else:
            assert answer == [] and rig.inv.counters.sdo_dropped == dropped + 1
        # and after the master's bring-up again: the SDO read, the plant steps on SYNC
        rig.frame(0x000, bytes([0x81, 0x00]))  # reset both nodes
        assert [data[:4] for _, data in rig.upload_1000()] == [bytes([0x43, 0x00, 0x10, 0x00])]
        rig.sync_counter()
        rig.frame(0x000, bytes([0x01, 0x00]))
        k = rig.inv.drive.k
        assert {cob for cob, _ in rig.sync()} == {0x181, 0x281, 0x182}
        assert rig.inv.drive.k == k + 1
        assert tracebacks.records == []
    finally:
        canopen_log.removeHandler(tracebacks)
        rig.close()


# -- serve: the receive loop, in a thread and in a real process ---------------------------------

HOSTILE = (
    _std(0x601, b""),  # what killed the process (issue 26)
    _std(0x601, b"\x40\x00"),
    _std(0x602, bytes([0xE0, 0, 0x10, 0, 0, 0, 0, 0])),
    _std(0x601, bytes([0x60, 0, 0, 0, 0, 0, 0, 0])),
    _std(0x000, b"\x01"),
    _std(0x080, bytes([1, 2, 3])),
    _std(0x181, bytes(8)),
    can.Message(arbitration_id=0x601, is_extended_id=False, is_remote_frame=True, dlc=8),
    can.Message(arbitration_id=0x601, is_extended_id=True, data=b""),
    can.Message(arbitration_id=0x601, is_extended_id=False, is_fd=True, data=bytes(64)),
    can.Message(arbitration_id=0x000, is_extended_id=False, is_fd=True, data=bytes(12)),
    can.Message(arbitration_id=0x080, is_extended_id=False, is_error_frame=True),
)
"""Malformed: the SDO of 0, 2 and 64 bytes, 0xE0, the segment, two NMT, the SYNC (8); on its
own id: 0x181 (1); for no service: the remote, extended and error frame (3)."""


def _receive(bus: can.BusABC, cob: int, timeout: float) -> bytes | None:
    """The data of the next frame on ``cob`` within ``timeout`` (None: none came)."""
    end = time.monotonic() + timeout
    while (left := end - time.monotonic()) > 0:
        msg = bus.recv(left)
        if msg is not None and msg.arbitration_id == cob and not msg.is_error_frame:
            return bytes(msg.data)
    return None


def _device_type(bus: can.BusABC) -> bytes | None:
    """The answer of an SDO upload of 0x1000 after the aborts of the hostile frames."""
    bus.send(_std(0x601, SDO_1000))
    answer = _receive(bus, 0x581, 10.0)
    while answer is not None and answer[0] == 0x80:  # the aborts of the hostile requests
        answer = _receive(bus, 0x581, 10.0)
    return answer


def test_serve_in_a_thread_survives_hostile_frames(
    machine: Any, mold: Any, codec: FrameCodec
) -> None:
    channel = f"frames-serve-{os.getpid()}-{time.monotonic_ns()}"
    bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    peer = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    inv = FakeInverter(bus, machine, mold, codec=codec)
    try:
        inv.start()
        assert _receive(peer, 0x701, 10.0) == b"\x00"
        for msg in HOSTILE:
            peer.send(msg)
        answer = _device_type(peer)
        assert answer is not None and answer[:4] == bytes([0x43, 0x00, 0x10, 0x00])
        inv.stop()
        assert inv.exception is None
        c = inv.counters
        assert (c.malformed, c.foreign_frames, c.ignored_frames) == (8, 1, 3)
    finally:
        inv.close()
        bus.shutdown()
        peer.shutdown()


def test_the_process_survives_hostile_frames(unix_channel: str) -> None:
    bus = open_bus(load_bus("local"), channel=unix_channel, fd=True)  # FD frames too
    cmd = [
        sys.executable, "-m", "immhil.emulator.fake_inverter", "--bus", "local", "--channel",
        unix_channel, "--machine", "default", "--mold", "plate", "--no-noise",
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert _receive(bus, 0x701, 60.0) == b"\x00", "no boot-up from the fake inverter"
        for msg in HOSTILE:
            bus.send(msg)
        answer = _device_type(bus)
        assert answer is not None and answer[:4] == bytes([0x43, 0x00, 0x10, 0x00])
        assert proc.poll() is None
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        bus.shutdown()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 143, err
    assert "Traceback" not in err
    assert "malformed frames ignored: 8, frames of another sender on its own CAN-IDs: 1" in err
