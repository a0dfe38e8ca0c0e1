"""CiA 301 / CiA 402 conformance of the fake inverter, with the canopen library as the master.

The master is python-canopen as a commissioning engineer would use it: ``BaseNode402`` with
``setup_402_state_machine``, its SYNC producer, ``tpdo.read()/save()``, on its own
``immhil_unix`` bus in the channel of a fake inverter that runs in a thread. The EDS files
drive the SDO conformance check: every writable object takes its default (and refuses values
outside its LowLimit/HighLimit), every read-only one refuses writes with 0x06010002, and the
device reports the defaults the EDS promises. Waiting is done with timeouts and polling; an
SDO round trip serves as a barrier. No test asserts wall-clock precision (event timer counts
have wide bounds).
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable, Iterator
from typing import Any

import canopen
import pytest
from canopen.objectdictionary import ODArray, ODRecord, ODVariable
from canopen.objectdictionary import datatypes as dt
from canopen.profiles.p402 import BaseNode402
from canopen.sdo import SdoAbortedError
from emuspy import write_sync_counter
from hilspy import wait_until

from immhil.bus.busconfig import load_bus, open_bus
from immhil.bus.cia402 import DriveState, state_from_statusword
from immhil.bus.codec import FrameCodec
from immhil.bus.eds import default_devices_dir
from immhil.emulator.fake_inverter import EMCY_COMMUNICATION, EMCY_SYNC_LENGTH, EMCY_SYNC_LOST
from immhil.emulator.inverter import FakeInverter
from immhil.units import RPM

S = DriveState
DEVICES = default_devices_dir()
WAIT = 3.0  # s: generous upper bound for one frame or state change
READ_ONLY = 0x06010002
WATCHED = (0x181, 0x281, 0x182, 0x191)


class Master:
    """python-canopen on its own bus: the drive as ``BaseNode402``, the sensor as a
    ``RemoteNode``, and a raw frame collector per watched COB-ID."""

    def __init__(self, channel: str) -> None:
        self.bus = open_bus(load_bus("local"), channel=channel)
        self.network = canopen.Network(self.bus)
        self.network.NOTIFIER_CYCLE = 0.05
        self.drive = BaseNode402(1, str(DEVICES / "drive.eds"))
        self.network.add_node(self.drive)
        self.sensor = self.network.add_node(2, str(DEVICES / "sensor.eds"))
        for node in (self.drive, self.sensor):
            node.sdo.RESPONSE_TIMEOUT = 2.0
        self.drive.TIMEOUT_SWITCH_STATE_FINAL = 3.0  # a loaded CI machine
        self.drive.TIMEOUT_SWITCH_STATE_SINGLE = 1.5
        self.drive.TIMEOUT_CHECK_TPDO = 1.0
        self.frames: dict[int, queue.Queue[bytes]] = {}
        for cob in WATCHED:
            self.watch(cob)
        self.network.connect()

    def watch(self, cob: int) -> None:
        q: queue.Queue[bytes] = queue.Queue()
        self.frames[cob] = q
        self.network.subscribe(cob, lambda _id, data, _ts: q.put(bytes(data)))

    def close(self) -> None:
        self.network.sync.stop()
        for node in (self.drive, self.sensor):
            node.pdo.stop()
        self.network.disconnect()

    def get(self, cob: int, timeout: float = WAIT) -> bytes:
        return self.frames[cob].get(timeout=timeout)

    def drain(self, cob: int) -> list[bytes]:
        out = []
        while True:
            try:
                out.append(self.frames[cob].get_nowait())
            except queue.Empty:
                return out

    def barrier(self) -> None:
        """An SDO round trip to the drive: frames sent before its response have arrived."""
        self.drive.sdo[0x1000].raw  # noqa: B018

    def operational(self) -> None:
        self.network.send_message(0, bytes([0x01, 0]))
        assert wait_until(lambda: self.drive.nmt.state == "OPERATIONAL")
        assert wait_until(lambda: self.sensor.nmt.state == "OPERATIONAL")

    def sync_without_counter(self) -> None:
        """0x1019 = 0 on both nodes, by the CiA 301 rule (0x1006 = 0 first)."""
        for node in (self.drive, self.sensor):
            node.sdo[0x1006].raw = 0
            node.sdo[0x1019].raw = 0

    def state(self) -> DriveState:
        return state_from_statusword(self.drive.sdo[0x6041].raw)

    def controlword(self, *words: int) -> DriveState:
        for word in words:
            self.drive.sdo[0x6040].raw = word
        return self.state()


@pytest.fixture
def master(unix_channel: str) -> Iterator[Master]:
    m = Master(unix_channel)
    yield m
    m.close()


@pytest.fixture
def start_inverter(
    unix_channel: str, master: Master, machine: Any, mold: Any, codec: FrameCodec
) -> Iterator[Callable[..., FakeInverter]]:
    made: list[tuple[FakeInverter, Any]] = []

    def start(sync_counter: bool = True, **kwargs: Any) -> FakeInverter:
        kwargs.setdefault("sync_timeout_ms", 10_000.0)
        kwargs.setdefault("codec", codec)
        bus = open_bus(load_bus("local"), channel=unix_channel)
        inverter = FakeInverter(bus, machine, mold, **kwargs)
        made.append((inverter, bus))
        inverter.start()
        assert wait_until(lambda: master.drive.nmt.state == "PRE-OPERATIONAL")
        if sync_counter:  # immhil's SYNC counter, as its bring-up writes it
            write_sync_counter((master.drive, master.sensor), 240)
        return inverter

    yield start
    master.network.sync.stop()
    for inverter, bus in made:
        inverter.close()
        bus.shutdown()
        assert inverter.exception is None


@pytest.fixture
def inverter(start_inverter: Callable[..., FakeInverter]) -> FakeInverter:
    return start_inverter()


def transitions_of(inverter: FakeInverter) -> list[int]:
    """Record the numbers of the CiA 402 transitions the drive takes from now on."""
    taken: list[int] = []
    servo = inverter.servo
    enter = servo.enter

    def spy(transitions: tuple) -> None:
        taken.extend(t.number for t in transitions)
        enter(transitions)

    servo.enter = spy  # type: ignore[method-assign]
    return taken


# -- the EDS against the device, object by object ------------------------------------------------


def _variables(od: Any) -> Iterator[Any]:
    for obj in od.values():
        if isinstance(obj, ODVariable):
            yield obj
        elif isinstance(obj, (ODRecord, ODArray)):
            yield from obj.values()


def _sdo(node: Any, var: Any) -> Any:
    if isinstance(node.object_dictionary[var.index], ODVariable):
        return node.sdo[var.index]
    return node.sdo[var.index][var.subindex]


def _type_range(var: Any) -> tuple[int, int] | None:
    bits = {dt.INTEGER8: 8, dt.INTEGER16: 16, dt.INTEGER32: 32}.get(var.data_type)
    if bits is not None:
        return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    bits = {dt.UNSIGNED8: 8, dt.UNSIGNED16: 16, dt.UNSIGNED32: 32}.get(var.data_type)
    return (0, (1 << bits) - 1) if bits is not None else None


@pytest.mark.parametrize(("name", "node_id"), [("drive", 1), ("sensor", 2)])
def test_eds_defaults_and_access_match_the_device(
    master: Master, start_inverter: Callable[..., FakeInverter], name: str, node_id: int
) -> None:
    start_inverter(sync_counter=False)  # the devices as they boot
    node = master.drive if name == "drive" else master.sensor
    od = canopen.import_od(str(DEVICES / f"{name}.eds"), node_id)
    variables = list(_variables(od))
    writable = [v for v in variables if v.writable]
    read_only = [v for v in variables if not v.writable]
    assert len(writable) >= 20 and len(read_only) >= 8  # the check is not vacuous
    # the device reports what the EDS promises for its parameters, right after boot
    for var in variables:
        if var.access_type in ("rw", "const", "rww") and var.data_type != dt.VISIBLE_STRING:
            assert _sdo(node, var).raw == var.default, f"0x{var.index:04X}sub{var.subindex}"
    # read-only objects refuse writes
    for var in read_only:
        with pytest.raises(SdoAbortedError) as err:
            node.sdo.download(var.index, var.subindex, var.encode_raw(var.default))
        assert err.value.code == READ_ONLY, f"0x{var.index:04X}sub{var.subindex}"
    # writable objects take their default and read it back; values beyond the limits abort
    node.sdo[0x1006].raw = 0  # 0x1019 is writable only while 0x1006 is 0
    for var in writable:
        sdo = _sdo(node, var)
        where = f"0x{var.index:04X}sub{var.subindex}"
        value = 0 if var.index == 0x1006 else var.default
        sdo.raw = value
        assert sdo.raw == value, where
        type_range = _type_range(var)
        assert type_range is not None, where
        for limit, step in ((var.min, -1), (var.max, +1)):
            if limit is None or not type_range[0] <= limit + step <= type_range[1]:
                continue
            with pytest.raises(SdoAbortedError):
                sdo.raw = limit + step
            assert sdo.raw == value, where
    # mapping entries by the CiA 301 procedure: another order, read back, then the defaults
    for comm in [i for i in od if 0x1400 <= i < 0x1600 or 0x1800 <= i < 0x1A00]:
        cob = node.sdo[comm][1].raw
        mapping = node.sdo[comm + 0x200]
        count = mapping[0].raw
        defaults = [od[comm + 0x200][sub].default for sub in range(1, count + 1)]
        for entries in (defaults[::-1], defaults):
            node.sdo[comm][1].raw = cob | 0x80000000
            mapping[0].raw = 0
            for sub, entry in enumerate(entries, 1):
                mapping[sub].raw = entry
            mapping[0].raw = count
            node.sdo[comm][1].raw = cob
            assert [mapping[sub].raw for sub in range(count + 1)] == [count, *entries]
    node.sdo[0x1006].raw = od[0x1006].default
    with pytest.raises(SdoAbortedError) as err:
        node.sdo[0x1019].raw = od[0x1019].default  # even the same value, now
    assert err.value.code == 0x08000022


def test_mapping_aborts_name_the_cia301_reason(master: Master, inverter: FakeInverter) -> None:
    sdo = master.drive.sdo
    sdo[0x1400][1].raw = 0x80000201  # RPDO1 invalid
    sdo[0x1600][0].raw = 0
    for entry, code in (
        (0x60410010, 0x06040041),  # a read-only object in an RPDO
        (0x10010008, 0x06040041),  # read-only too
        (0x60760020, 0x06040041),  # not PDO mappable
        (0x21000020, 0x06020000),  # the drive has no such object
    ):
        with pytest.raises(SdoAbortedError) as err:
            sdo[0x1600][1].raw = entry
        assert err.value.code == code, hex(entry)
    with pytest.raises(SdoAbortedError) as err:
        sdo[0x1400][1].raw = 0x00000701  # restricted CAN-ID (heartbeat range)
    assert err.value.code == 0x06090030
    with pytest.raises(SdoAbortedError) as err:
        sdo[0x1800][2].raw = 252  # RTR-only transmission types are not supported
    assert err.value.code == 0x06090030


# -- SYNC -----------------------------------------------------------------------------------------


def test_sync_counter_rules_of_1019_and_1005(master: Master, inverter: FakeInverter) -> None:
    drive = master.drive
    master.operational()
    with pytest.raises(SdoAbortedError) as err:
        drive.sdo[0x1019].raw = 0
    assert err.value.code == 0x08000022  # 0x1006 is not 0
    drive.sdo[0x1006].raw = 0
    for bad in (1, 241):
        with pytest.raises(SdoAbortedError) as err:
            drive.sdo[0x1019].raw = bad
        assert err.value.code == 0x06090030
    drive.sdo[0x1019].raw = 5
    echoes = []
    for k in range(1, 7):
        master.network.sync.transmit(k % 5 + 1 if k > 5 else k)
        echoes.append(master.get(0x181)[-1])
    assert echoes == [1, 2, 3, 4, 5, 2]
    master.network.sync.transmit(6)  # outside 1..5: malformed
    assert wait_until(lambda: any(e.code == EMCY_SYNC_LENGTH for e in drive.emcy.log))
    master.network.sync.transmit()  # no counter: malformed while 0x1019 > 0
    master.barrier()
    assert master.drain(0x181) == []
    assert inverter.counters.bad_syncs == 2
    # 0x1005: bit 30 (generate) aborts; another CAN-ID moves the drive's SYNC
    with pytest.raises(SdoAbortedError) as err:
        drive.sdo[0x1005].raw = 0x40000080
    assert err.value.code == 0x06090030
    drive.sdo[0x1005].raw = 0x0F0
    master.drain(0x182)
    master.network.send_message(0x0F0, bytes([1]))
    assert master.get(0x181)[-1] == 1  # the drive on 0x0F0 (0x1019 = 5)
    master.barrier()
    assert master.drain(0x182) == []  # the sensor still listens on 0x080 (0x1019 = 240)
    master.network.sync.transmit(7)
    assert master.get(0x182)[-1] == 1  # with the sample of the drive's last SYNC
    master.barrier()
    assert master.drain(0x181) == []


def test_canopen_sync_producer_without_counter_gives_tpdos(
    master: Master, inverter: FakeInverter
) -> None:
    drive, sensor = master.drive, master.sensor
    master.sync_without_counter()
    master.operational()
    drive.tpdo.read()
    sensor.tpdo.read()
    master.network.sync.start(0.001)
    assert drive.tpdo[1].wait_for_reception(WAIT) is not None
    assert drive.tpdo[2].wait_for_reception(WAIT) is not None
    assert sensor.tpdo[1].wait_for_reception(WAIT) is not None
    for _ in range(5):
        assert drive.tpdo[1].wait_for_reception(WAIT) is not None
    master.network.sync.stop()
    master.barrier()
    echoes = [data[-1] for data in master.drain(0x181)]
    assert len(echoes) >= 6
    # the node's own count 1..240 fills the echo: consecutive, as with a counter
    assert all(b == a % 240 + 1 for a, b in zip(echoes, echoes[1:], strict=False))
    assert not any(e.code == EMCY_SYNC_LENGTH for e in drive.emcy.log)
    master.network.sync.transmit(1)  # a counter byte is now the malformed SYNC
    assert wait_until(lambda: any(e.code == EMCY_SYNC_LENGTH for e in drive.emcy.log))


# -- CiA 402 state machine with BaseNode402 ------------------------------------------------------

# (target state, transitions the drive takes on the way)
_PATH = [
    ("READY TO SWITCH ON", [2]),
    ("SWITCHED ON", [3]),
    ("OPERATION ENABLED", [4]),
    ("SWITCHED ON", [5]),
    ("READY TO SWITCH ON", [6]),
    ("OPERATION ENABLED", [3, 4]),
    ("READY TO SWITCH ON", [8]),
    ("SWITCH ON DISABLED", [7]),
    ("OPERATION ENABLED", [2, 3, 4]),
    ("SWITCH ON DISABLED", [9]),
    ("SWITCHED ON", [2, 3]),
    ("SWITCH ON DISABLED", [10]),
    ("OPERATION ENABLED", [2, 3, 4]),
    ("QUICK STOP ACTIVE", [11]),
    ("OPERATION ENABLED", [16]),  # 0x605A = 6: stays in quick stop active
    ("QUICK STOP ACTIVE", [11]),
    ("SWITCH ON DISABLED", [12]),
]


def _walk(master: Master, inverter: FakeInverter) -> None:
    master.drive.sdo[0x605A].raw = 6
    taken = transitions_of(inverter)
    for target, numbers in _PATH:
        start = len(taken)
        master.drive.state = target
        assert master.drive.state == target
        assert inverter.state.name.replace("_", " ") == target
        assert taken[start:] == numbers, target
    # 13, 14: a fault (the drive node leaves OPERATIONAL while enabled), 15: fault reset
    master.drive.state = "OPERATION ENABLED"
    start = len(taken)
    master.network.send_message(0, bytes([0x80, 1]))
    assert wait_until(lambda: inverter.state is S.FAULT)
    assert taken[start:] == [13, 14]
    master.operational()
    assert wait_until(lambda: master.drive.state == "FAULT")  # the master sees it too
    master.drive.state = "SWITCH ON DISABLED"
    assert taken[-1] == 15 and inverter.state is S.SWITCH_ON_DISABLED


def test_base_node_402_every_transition_by_rpdo(master: Master, inverter: FakeInverter) -> None:
    drive = master.drive
    master.sync_without_counter()
    drive.setup_402_state_machine()  # reads the PDO configuration by SDO
    assert 0x6040 in drive.rpdo_pointers and 0x6041 in drive.tpdo_values
    master.operational()
    master.network.sync.start(0.002)
    drive.rpdo[1].start(0.002)  # the controlword goes by RPDO1
    sdo_writes = inverter.counters.rpdos
    _walk(master, inverter)
    assert inverter.counters.rpdos > sdo_writes + 10  # it went by RPDO
    drive.rpdo[1].stop()


def test_base_node_402_every_transition_by_sdo(master: Master, inverter: FakeInverter) -> None:
    drive = master.drive
    drive.setup_402_state_machine(read_pdos=False)  # no PDOs: controlword and statusword by SDO
    assert drive.rpdo_pointers == {} and drive.tpdo_values == {}
    master.operational()
    _walk(master, inverter)
    assert inverter.counters.rpdos == 0 and inverter.counters.syncs == 0


# -- PDO configuration with canopen's tpdo.read() / save() ---------------------------------------


def test_tpdo_remap_read_back_and_received(master: Master, inverter: FakeInverter) -> None:
    drive = master.drive
    drive.tpdo.read()
    tpdo = drive.tpdo[1]
    tpdo.clear()
    for index in (0x6041, 0x6061, 0x606C, 0x2010):
        tpdo.add_variable(index)
    tpdo.cob_id = 0x191
    tpdo.enabled = True
    tpdo.save()
    drive.tpdo.read()  # from the device again
    assert [(v.index, v.length) for v in drive.tpdo[1].map] == [
        (0x6041, 16), (0x6061, 8), (0x606C, 32), (0x2010, 8)
    ]  # fmt: skip
    assert drive.tpdo[1].cob_id == 0x191
    master.operational()
    drive.state = "SWITCHED ON"  # by SDO (no RPDO configured in this master)
    master.network.sync.transmit(17)
    master.get(0x191)
    master.barrier()  # canopen's PDO callback has run
    assert drive.tpdo[1].is_received
    assert drive.tpdo[1][0x6061].raw == 9
    assert drive.tpdo[1][0x2010].raw == 17
    assert state_from_statusword(drive.tpdo[1][0x6041].raw) is S.SWITCHED_ON
    master.barrier()
    assert master.drain(0x181) == []  # the old CAN-ID is silent
    assert master.drain(0x191) == [] and len(master.drain(0x281)) == 1  # one SYNC, one each


def test_rpdo_remap_writes_exactly_its_objects(master: Master, inverter: FakeInverter) -> None:
    drive = master.drive
    drive.rpdo.read()
    rpdo = drive.rpdo[1]
    rpdo.clear()
    rpdo.add_variable(0x60FF)
    rpdo.add_variable(0x6040)  # no setpoint counter, other order
    rpdo.enabled = True
    rpdo.save()
    drive.rpdo.read()
    assert [v.index for v in drive.rpdo[1].map] == [0x60FF, 0x6040]
    master.operational()
    for word in (0x06, 0x07, 0x0F):
        drive.rpdo[1][0x6040].raw = word
        drive.rpdo[1][0x60FF].raw = -123_456  # 0.01 rpm
        drive.rpdo[1].transmit()
    master.barrier()
    assert inverter.state is S.OPERATION_ENABLED
    assert drive.sdo[0x60FF].raw == -123_456
    master.network.sync.transmit(1)
    master.barrier()
    assert inverter.drive.latched_cycles == [1]
    assert inverter.drive.unit._line[-1] == pytest.approx(-1234.56 * RPM)
    with pytest.raises(SdoAbortedError):
        drive.sdo[0x1600][1].raw = 0x60400010  # the RPDO exists: disable it first


def test_transmission_type_2_sends_every_second_sync(
    master: Master, inverter: FakeInverter
) -> None:
    drive = master.drive
    drive.tpdo.read()
    drive.tpdo[1].trans_type = 2
    drive.tpdo[1].save()
    drive.tpdo.read()
    assert drive.tpdo[1].trans_type == 2
    master.operational()
    for counter in range(1, 21):
        master.network.sync.transmit(counter)
    master.barrier()
    tpdo1 = [data[-1] for data in master.drain(0x181)]
    tpdo2 = [data[-1] for data in master.drain(0x281)]
    assert tpdo1 == list(range(1, 21, 2))  # the first SYNC, then every second
    assert tpdo2 == list(range(1, 21))


def test_event_driven_tpdo_follows_its_event_timer(master: Master, inverter: FakeInverter) -> None:
    drive = master.drive
    drive.tpdo.read()
    tpdo = drive.tpdo[2]
    tpdo.trans_type = 255
    tpdo.event_timer = 20  # ms
    tpdo.save()
    drive.tpdo.read()
    assert (drive.tpdo[2].trans_type, drive.tpdo[2].event_timer) == (255, 20)
    master.operational()
    master.network.sync.transmit(9)
    assert master.get(0x181)[-1] == 9
    master.drain(0x281)
    time.sleep(0.5)
    frames = master.drain(0x281)
    assert 8 <= len(frames) <= 40, len(frames)  # about 25, without any SYNC
    assert all(f[-1] == 9 for f in frames)  # the values of the last SYNC
    assert master.drain(0x181) == []  # the synchronous TPDO1 waits for SYNCs
    with pytest.raises(SdoAbortedError) as err:
        drive.sdo[0x1801][3].raw = 10  # inhibit time only while the PDO is invalid
    assert err.value.code == 0x06090030
    drive.sdo[0x1801][5].raw = 0  # event timer 0: no events
    time.sleep(0.1)
    master.drain(0x281)
    time.sleep(0.3)
    assert master.drain(0x281) == []


def test_rtr_only_where_the_cob_id_allows_it(master: Master, inverter: FakeInverter) -> None:
    drive = master.drive
    drive.tpdo.read()
    master.operational()
    master.network.sync.transmit(3)
    master.get(0x181)
    assert not drive.tpdo[1].rtr_allowed  # the EDS default: bit 30 set
    master.network.send_message(0x181, b"", remote=True)
    master.barrier()
    assert master.drain(0x181) == []
    drive.tpdo[1].rtr_allowed = True
    drive.tpdo[1].save()
    assert drive.sdo[0x1800][1].raw == 0x181
    drive.tpdo[1].remote_request()
    assert master.get(0x181)[-1] == 3


# -- option codes -------------------------------------------------------------------------------


def _run_pump(master: Master, codec: FrameCodec, inverter: FakeInverter, n: int = 60) -> int:
    """Enable by RPDO and run the pump up to about -1000 rpm with SYNCs; the last counter."""
    master.controlword(0x06)
    counter = 0
    for k in range(n):
        counter = k % 240 + 1
        master.network.send_message(0x201, codec.encode_setpoint(-1000.0 * RPM, 0x0F, counter))
        master.network.sync.transmit(counter)
        master.get(0x181)
    master.barrier()
    assert inverter.state is S.OPERATION_ENABLED
    assert inverter.drive.unit.sample().n_p < -500.0 * RPM
    return counter


def _stop_by_syncs(
    master: Master, codec: FrameCodec, counter: int, word: int
) -> list[tuple[DriveState, float]]:
    """100 SYNCs (the ramp needs about 35) with RPDOs of ``word``; state and speed [rev/s]
    as TPDO1 told them."""
    seen = []
    for _ in range(100):
        counter = counter % 240 + 1
        master.network.send_message(0x201, codec.encode_setpoint(-1000.0 * RPM, word, counter))
        master.network.sync.transmit(counter)
        status, n_p, _ = codec.decode_drive_tpdo1(master.get(0x181))
        seen.append((state_from_statusword(status), n_p))
    return seen


@pytest.mark.parametrize("option", [0, 2, 6])
def test_quick_stop_option_code(
    master: Master, inverter: FakeInverter, codec: FrameCodec, option: int
) -> None:
    drive = master.drive
    drive.sdo[0x605A].raw = option
    assert drive.sdo[0x605A].raw == option
    master.operational()
    counter = _run_pump(master, codec, inverter)
    master.network.send_message(0x201, codec.encode_setpoint(0.0, 0x02, counter))  # quick stop
    master.barrier()
    unit = inverter.drive.unit
    if option == 0:  # disable drive function: torque off at once, the pump coasts
        assert inverter.state is S.SWITCH_ON_DISABLED and not unit.enabled
        return
    assert inverter.state is S.QUICK_STOP_ACTIVE and unit.enabled
    seen = _stop_by_syncs(master, codec, counter, 0x02)
    ramp = [n for state, n in seen if state is S.QUICK_STOP_ACTIVE]
    assert len(ramp) > 10 and ramp[0] < -500.0 * RPM  # slowed down on the ramp ...
    assert abs(ramp[-1]) <= 10.0 * RPM  # ... to standstill
    if option == 2:  # then switch on disabled (transition 12), torque off
        assert seen[-1][0] is S.SWITCH_ON_DISABLED and not unit.enabled
    else:  # 6: stays in quick stop active, holding 0; enable operation returns (16)
        assert seen[-1][0] is S.QUICK_STOP_ACTIVE and unit.enabled
        assert abs(seen[-1][1]) <= 10.0 * RPM
        assert master.controlword(0x0F) is S.OPERATION_ENABLED


def test_quick_stop_option_codes_3_4_are_refused(master: Master, inverter: FakeInverter) -> None:
    for index, value in ((0x605A, 3), (0x605A, 8), (0x605E, 3), (0x6007, 4), (0x6007, -1)):
        with pytest.raises(SdoAbortedError) as err:
            master.drive.sdo[index].raw = value
        assert err.value.code == 0x06090030, (hex(index), value)


@pytest.mark.parametrize("option", [0, 2])
def test_fault_reaction_option_code(
    master: Master, inverter: FakeInverter, codec: FrameCodec, option: int
) -> None:
    drive = master.drive
    drive.sdo[0x605E].raw = option
    master.operational()
    _run_pump(master, codec, inverter)
    unit = inverter.drive.unit
    master.network.send_message(0, bytes([0x80, 1]))  # a fault: NMT leaves OPERATIONAL
    assert wait_until(lambda: any(e.code == EMCY_COMMUNICATION for e in drive.emcy.log))
    assert wait_until(lambda: inverter.state is S.FAULT)
    assert not unit.enabled
    if option == 0:  # disable drive function: FAULT at once, the pump coasting
        assert unit.sample().n_p < -500.0 * RPM
        assert inverter.counters.fault_reaction_steps == 0
    else:  # quick stop ramp (without SYNC: on the drive's own clock), then torque off
        assert abs(unit.sample().n_p) <= 10.0 * RPM
        assert inverter.counters.fault_reaction_steps > 10


@pytest.mark.parametrize(
    ("option", "state"),
    [
        (0, S.OPERATION_ENABLED),  # no action (EMCY event only)
        (1, S.FAULT),
        (2, S.SWITCH_ON_DISABLED),  # disable voltage: the pump coasts
        (3, S.SWITCH_ON_DISABLED),  # quick stop (0x605A = 2), on the drive's own clock
    ],
)
def test_abort_connection_option_code_on_sync_loss(
    master: Master,
    start_inverter: Callable[..., FakeInverter],
    codec: FrameCodec,
    option: int,
    state: DriveState,
) -> None:
    inverter = start_inverter(sync_timeout_ms=150.0)
    drive = master.drive
    drive.sdo[0x6007].raw = option
    master.operational()
    _run_pump(master, codec, inverter, n=40)
    assert wait_until(lambda: any(e.code == EMCY_SYNC_LOST for e in drive.emcy.log))
    assert wait_until(lambda: inverter.state is state)
    master.barrier()
    assert inverter.state is state
    unit = inverter.drive.unit
    warning = drive.sdo[0x6041].raw & 0x0080
    if option == 1:
        assert drive.sdo[0x1001].raw == 0x11 and drive.sdo[0x603F].raw == EMCY_SYNC_LOST
    else:  # an event: the warning bit, no error code
        assert warning and drive.sdo[0x603F].raw == 0
    if option == 3:
        assert abs(unit.sample().n_p) <= 10.0 * RPM and inverter.counters.fault_reaction_steps
    if option == 2:
        assert not unit.enabled and unit.sample().n_p < -100.0 * RPM  # coasting
    if option == 0:
        assert unit.enabled
        master.network.sync.transmit(1)  # the SYNC is back: the warning ends
        master.barrier()
        assert not drive.sdo[0x6041].raw & 0x0080


def test_abort_connection_no_action_on_nmt_stop(
    master: Master, inverter: FakeInverter, codec: FrameCodec
) -> None:
    drive = master.drive
    drive.sdo[0x6007].raw = 0
    master.operational()
    _run_pump(master, codec, inverter, n=20)
    master.network.send_message(0, bytes([0x80, 1]))
    assert wait_until(lambda: any(e.code == EMCY_COMMUNICATION for e in drive.emcy.log))
    assert inverter.state is S.OPERATION_ENABLED  # 0x6007 = 0: no action
    assert drive.sdo[0x603F].raw == 0


def test_nmt_reset_node_restores_the_option_codes(master: Master, inverter: FakeInverter) -> None:
    drive = master.drive
    for index, value in ((0x605A, 6), (0x605E, 0), (0x6007, 3)):
        drive.sdo[index].raw = value
    assert inverter.servo.sm.quick_stop_option_code == 6
    master.network.send_message(0, bytes([0x81, 1]))  # reset node; the SDO below comes after
    assert [drive.sdo[i].raw for i in (0x605A, 0x605E, 0x6007)] == [2, 2, 1]
    assert inverter.servo.sm.quick_stop_option_code == 2
    assert inverter.servo.abort_connection_option == 1


# processes on the bus: deselect with -m "not slow" for a quick run (README)
pytestmark = pytest.mark.slow
