"""A CANopen master (python-canopen) and fake inverters in threads on one socket-bus channel,
for tests/emulator/test_fake_inverter.py and tests/gateway/test_loop_timing.py.

tests/conftest.py makes the fixtures ``master``, ``start_inverter`` and ``inverter`` every
test's; they use the ``unix_channel``, ``codec``, ``machine`` and ``mold`` fixtures of
tests/conftest.py.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable, Iterator
from typing import Any

import can
import canopen
import pytest
from hilspy import wait_until

from immhil.bus.busconfig import load_bus, open_bus
from immhil.bus.cia402 import DriveState, state_from_statusword
from immhil.bus.codec import FrameCodec
from immhil.bus.eds import default_devices_dir
from immhil.emulator.fake_inverter import FakeInverter

S = DriveState
DEVICES = default_devices_dir()
WAIT = 3.0  # s: generous upper bound for any single frame to arrive
TPDOS = (0x181, 0x281, 0x182)


def write_sync_counter(nodes: Any, overflow: int) -> None:
    """0x1019 by SDO as a gateway's bring-up writes it (the devices default to 0, CiA 301,
    and it is writable only while 0x1006 is 0): 0x1006 = 0, 0x1019, 0x1006 = 1 ms."""
    for node in nodes:
        node.sdo[0x1006].raw = 0
        node.sdo[0x1019].raw = overflow
        node.sdo[0x1006].raw = 1000


def counted(inv: FakeInverter, overflow: int = 240) -> FakeInverter:
    """A fake inverter whose nodes take SYNC with immhil's counter, written into their object
    dictionaries as an SDO download (:func:`write_sync_counter`) would; for the tests that
    drive a :class:`FakeInverter` by ``handle`` without a master."""
    for node in (inv.drive_node, inv.sensor_node):
        for index, value in ((0x1006, 0), (0x1019, overflow), (0x1006, 1000)):
            raw = node.od[index].encode_raw(value)
            node.local.set_data(index, 0, raw, check_writable=True)
    return inv


class Master:
    """The CANopen master's view: python-canopen network on its own immhil_unix bus."""

    WATCHED = (*TPDOS, 0x701, 0x702, 0x081, 0x082)

    def __init__(self, channel: str, codec: FrameCodec) -> None:
        self.codec = codec
        self.bus = open_bus(load_bus("local"), channel=channel)
        self.network = canopen.Network(self.bus)
        self.network.NOTIFIER_CYCLE = 0.05  # quick disconnect
        self.drive = self.network.add_node(1, str(DEVICES / "drive.eds"))
        self.sensor = self.network.add_node(2, str(DEVICES / "sensor.eds"))
        for node in (self.drive, self.sensor):
            node.sdo.RESPONSE_TIMEOUT = 2.0
        self.frames: dict[int, queue.Queue[tuple[float, bytes]]] = {}
        for cob in self.WATCHED:
            q: queue.Queue[tuple[float, bytes]] = queue.Queue()
            self.frames[cob] = q
            self.network.subscribe(cob, self._collector(q))
        self.network.connect()
        self.counter = 0

    @staticmethod
    def _collector(q: queue.Queue) -> Callable[[int, bytearray, float], None]:
        def collect(can_id: int, data: bytearray, timestamp: float) -> None:
            q.put((time.monotonic(), bytes(data)))

        return collect

    def close(self) -> None:
        self.network.disconnect()

    def get(self, cob: int, timeout: float = WAIT) -> bytes:
        return self.frames[cob].get(timeout=timeout)[1]

    def wait_for(self, cob: int, data: bytes, timeout: float = WAIT) -> None:
        """Read frames of ``cob`` until one with ``data`` arrives."""
        end = time.monotonic() + timeout
        while self.get(cob, max(0.0, end - time.monotonic())) != data:
            pass

    def drain(self, cob: int) -> list[bytes]:
        out = []
        q = self.frames[cob]
        while True:
            try:
                out.append(q.get_nowait()[1])
            except queue.Empty:
                return out

    def drain_all(self) -> None:
        for cob in self.WATCHED:
            self.drain(cob)

    def barrier(self) -> None:
        """An SDO round trip to the drive: frames sent before its response have arrived."""
        self.drive.sdo[0x1000].raw  # noqa: B018

    def send(self, cob: int, data: bytes) -> None:
        self.network.send_message(cob, data)

    def sync_counter(self, overflow: int) -> None:
        """The SYNC counter on both nodes, as a bring-up writes it (:func:`write_sync_counter`)."""
        write_sync_counter((self.drive, self.sensor), overflow)

    def sync(self, counter: int | None = None) -> int:
        if counter is None:
            counter = self.codec.next_sync_counter(self.counter)
        self.counter = counter
        self.send(0x080, bytes([counter]))
        return counter

    def sync_frames(self, cobs: tuple[int, ...] = TPDOS) -> tuple[int, dict[int, bytes]]:
        """One SYNC and the TPDOs ``cobs`` it produces."""
        counter = self.sync()
        return counter, {cob: self.get(cob) for cob in cobs}

    def setpoint(self, n_p_d: float, word: int = 0x0F, counter: int = 0) -> None:
        self.send(0x201, self.codec.encode_setpoint(n_p_d, word, counter))

    def nmt(self, command: int, node: int = 0) -> None:
        self.send(0x000, bytes([command, node]))

    @property
    def statusword(self) -> int:
        return self.drive.sdo[0x6041].raw

    @property
    def state(self) -> DriveState:
        return state_from_statusword(self.statusword)

    def controlword(self, *words: int) -> DriveState:
        for word in words:
            self.drive.sdo[0x6040].raw = word
        return self.state

    def enable(self) -> None:
        assert self.controlword(0x06, 0x07, 0x0F) is S.OPERATION_ENABLED


@pytest.fixture
def master(unix_channel: str, codec: FrameCodec) -> Iterator[Master]:
    m = Master(unix_channel, codec)
    yield m
    m.close()


@pytest.fixture
def start_inverter(
    unix_channel: str, master: Master, machine: Any, mold: Any, codec: FrameCodec
) -> Iterator[Callable[..., FakeInverter]]:
    """Start a fake inverter in a thread on the master's channel (after the master exists);
    with ``sync_counter`` (the default) the master then writes the codec's SYNC counter to
    both nodes, as a bring-up does (``False``: the devices' own default, 0x1019 = 0)."""
    made: list[tuple[FakeInverter, can.BusABC]] = []

    def start(sync_counter: bool = True, **kwargs: Any) -> FakeInverter:
        kwargs.setdefault("sync_timeout_ms", 10_000.0)
        kwargs.setdefault("codec", codec)
        bus = open_bus(load_bus("local"), channel=unix_channel)
        inverter = FakeInverter(bus, machine, mold, **kwargs)
        made.append((inverter, bus))
        inverter.start()
        if sync_counter:  # the master's SYNC has the codec's counter, as after a bring-up
            master.sync_counter(codec.sync_overflow)
        return inverter

    yield start
    for inverter, bus in made:
        inverter.close()
        bus.shutdown()
        assert inverter.exception is None


@pytest.fixture
def inverter(start_inverter: Callable[..., FakeInverter]) -> FakeInverter:
    return start_inverter()


def operational(master: Master) -> None:
    master.nmt(0x01)
    assert wait_until(lambda: master.drive.nmt.state == "OPERATIONAL")
    assert wait_until(lambda: master.sensor.nmt.state == "OPERATIONAL")
