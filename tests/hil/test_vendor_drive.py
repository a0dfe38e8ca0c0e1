"""The gateway against a drive that is not immhil's: ``devices/vendor`` (issue 14, item 2).

The vendor drive differs the way vendor drives do: another default PDO mapping (objects in
another order, no echo), no SYNC counter echo and setpoint counter objects (0x2010, 0x2011),
another identity, node id 5. The gateway's bring-up writes the mapping it needs by the CiA 301
procedure (immhil's frames without the objects the drive lacks) and runs the form-injection
cycle in lockstep without an echo in the drive's TPDOs.
"""

from __future__ import annotations

import re
from pathlib import Path

import can
import pytest

from immhil.bus.busconfig import load_bus
from immhil.bus.cia402 import DriveState, state_from_statusword
from immhil.bus.eds import default_devices_dir, load_device, resolve_devices_dir
from immhil.bus.target import Target
from immhil.cli import main as cli_main
from immhil.config import load_machine, load_scenario
from immhil.control.factory import build_controller
from immhil.gateway.bringup import FRAME_PDOS, gateway_codec, pdo_objects
from immhil.gateway.hil import run_hil
from immhil.gateway.loop import LoopOptions
from immhil.gateway.session import Session
from immhil.testing.hil import start_fake_inverter

VENDOR = Path(__file__).resolve().parents[2] / "devices" / "vendor"
DRIVE_NODE, SENSOR_NODE = 5, 2
SCENARIO = "form-injection"
SEED = 1


def _codec():
    return gateway_codec(
        VENDOR, DRIVE_NODE, SENSOR_NODE, rated_torque_Nm=load_machine("default").drive.tau_max
    )


def _read_pdos(channel: str) -> dict[str, dict]:
    """The PDO configuration of both nodes, read by SDO by a master of our own."""
    import canopen

    bus = can.Bus(interface="immhil_unix", channel=channel)
    net = canopen.Network(bus)
    net.connect()
    try:
        nodes = {
            "drive": net.add_node(DRIVE_NODE, str(VENDOR / "drive.eds")),
            "sensor": net.add_node(SENSOR_NODE, str(VENDOR / "sensor.eds")),
        }
        out = {}
        codec = _codec()
        for frame, device, _ in FRAME_PDOS:
            node = nodes[device]
            comm, mapi = pdo_objects(codec.layouts[frame].pdo)
            count = int.from_bytes(node.sdo.upload(mapi, 0), "little")
            out[frame] = {
                "cob_id": int.from_bytes(node.sdo.upload(comm, 1), "little"),
                "transmission_type": int.from_bytes(node.sdo.upload(comm, 2), "little"),
                "mapping": [
                    int.from_bytes(node.sdo.upload(mapi, s), "little") for s in range(1, count + 1)
                ],
            }
        return out
    finally:
        net.disconnect()
        bus.shutdown()


@pytest.fixture(scope="module")
def vendor_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("vendor")
    machine = load_machine("default")
    sc = load_scenario(SCENARIO)
    fake = start_fake_inverter(
        tmp_path_factory.mktemp("fake-inverter"), mold=sc.mold, devices=str(VENDOR),
        drive_node=DRIVE_NODE, seed=SEED,
    )  # fmt: skip
    try:
        target = Target(
            load_bus("local"), channel=fake.channel, devices_dir=VENDOR, drive_node=DRIVE_NODE,
            sensor_node=SENSOR_NODE,
        )  # fmt: skip
        session = Session(target, machine, log_dir=out, check_alive=fake.process.check_alive)
        m = run_hil(session, sc, build_controller("mpc", machine, sc), LoopOptions(lockstep=True))
        read_back = _read_pdos(fake.channel)
    finally:
        fake.stop()
    return m, out, read_back


def test_the_vendor_drive_differs_from_immhils():
    own = load_device(default_devices_dir() / "drive.eds", 1)
    vendor = load_device(VENDOR / "drive.eds", DRIVE_NODE)
    for pdo in ("RPDO1", "TPDO1", "TPDO2"):
        assert vendor.pdo(pdo).mapping != own.pdo(pdo).mapping
    assert 0x2010 not in vendor.od and 0x2011 not in vendor.od
    assert vendor.od[0x1018][1].default != own.od[0x1018][1].default


def test_gateway_mapping_leaves_out_what_the_drive_lacks():
    codec = _codec()
    lay = codec.layouts
    assert lay["drive_tpdo1"].pdo.mapping == (0x60410010, 0x606C0020)
    assert lay["drive_tpdo2"].pdo.mapping == (0x60770010, 0x606B0020)
    assert lay["setpoint"].pdo.mapping == (0x60400010, 0x60FF0020)
    assert not lay["drive_tpdo1"].has_echo and not lay["setpoint"].has_echo
    assert lay["sensor"].has_echo  # the vendor sensor keeps its echo 0x2103
    assert lay["drive_tpdo1"].cob_id == 0x185 and lay["setpoint"].cob_id == 0x205
    assert codec.decode_drive_tpdo1(codec.encode_drive_tpdo1(0x0637, 10.0, 7))[2] is None


def test_lockstep_run_completes_against_the_vendor_drive(vendor_run):
    m, _, _ = vendor_run
    assert m["completed"], m.get("stop_reason")
    assert m["safety"]["stop_reason"] is None
    assert m["safety"]["held_cycles"] == 0
    assert not any(m["safety"]["rejected"].values())
    assert m["bring_up"]["identity"]["drive"]["vendor_id"] == 0x1A5


def test_vendor_run_equals_offline_simulation(vendor_run):
    """The same plant behind another mapping: the cycle is the simulation's (the setpoint
    hash differs: the vendor RPDO has no setpoint counter byte)."""
    from immhil.config import load_mold
    from immhil.experiments.sim import simulate

    m, _, _ = vendor_run
    machine = load_machine("default")
    sc = load_scenario(SCENARIO)
    sim = simulate(
        machine, load_mold(sc.mold), sc, build_controller("mpc", machine, sc), seed=SEED
    ).metrics
    assert m["cycles"] == sim["cycles"]
    for part in ("fill", "pack", "extra"):
        assert m[part] == sim[part], part


def test_mapping_read_back_equals_what_the_gateway_wrote(vendor_run):
    m, _, read_back = vendor_run
    codec = _codec()
    for frame, _, _ in FRAME_PDOS:
        pdo = codec.layouts[frame].pdo
        assert read_back[frame]["mapping"] == list(pdo.mapping), frame
        assert read_back[frame]["cob_id"] & 0x7FF == pdo.cob_id
        assert not read_back[frame]["cob_id"] & 0x80000000  # valid
        assert read_back[frame]["transmission_type"] == 1
        assert m["bring_up"]["pdos"][frame] == read_back[frame]


def test_frame_log_tpdos_have_the_gateways_mapping(vendor_run):
    m, out, _ = vendor_run
    codec = _codec()
    frames = list(can.LogReader(str(out / "frames.log")))
    t1 = [f for f in frames if f.arbitration_id == codec.drive_tpdo1_id]
    t2 = [f for f in frames if f.arbitration_id == codec.drive_tpdo2_id]
    rpdo = [f for f in frames if f.arbitration_id == codec.rpdo_id]
    assert len(t1) >= m["cycles"] and len(t2) >= m["cycles"] and len(rpdo) >= m["cycles"]
    assert {len(f.data) for f in t1 + t2 + rpdo} == {6}  # no echo, no setpoint counter
    enabled = 0
    for f in t1:
        sw, n_p, counter = codec.decode_drive_tpdo1(bytes(f.data))
        assert counter is None
        enabled += state_from_statusword(sw) is DriveState.OPERATION_ENABLED
    assert enabled >= m["cycles"]  # statusword first: the vendor default had it last
    n_max = load_machine("default").drive.n_max
    for f in t2:
        _, n_demand, _ = codec.decode_drive_tpdo2(bytes(f.data))
        assert abs(n_demand) <= 1.01 * n_max
    words = {codec.decode_setpoint(bytes(f.data))[1] for f in rpdo}
    assert 0x000F in words  # controlword first (enable operation)


def test_run_help_names_the_target_options(capsys):
    with pytest.raises(SystemExit):
        cli_main(["run", "--help"])
    text = capsys.readouterr().out
    assert "--devices" in text and "--drive-node" in text and "--sensor-node" in text


def _cycle_frames(codec, k: int, counter: int) -> list[tuple[int, bytes]]:
    x = 0.1 - 1e-5 * k
    return [
        (codec.drive_tpdo1_id, codec.encode_drive_tpdo1(0x0637, 10.0, counter)),
        (codec.drive_tpdo2_id, codec.encode_drive_tpdo2(50.0, 10.0, counter)),
        (codec.sensor_tpdo_id, codec.encode_sensor(x, 30e5, 0, counter)),
    ]


def test_monitor_without_echo_takes_the_tpdos_after_this_sync():
    """No echo field: a TPDO after this cycle's SYNC answers it; a second one is a
    duplicate; the sensor's echo is still checked."""
    from immhil.config import SafetyParams
    from immhil.gateway.safety import RX_COMPLETE, RX_OTHER, RX_TPDO, SafetyMonitor

    codec = _codec()
    mon = SafetyMonitor(
        SafetyParams(), load_machine("default"), codec, drive_node=DRIVE_NODE,
        sensor_node=SENSOR_NODE,
    )  # fmt: skip
    assert mon.echo_at[:2] == (None, None) and mon.echo_at[2] == 7
    counter = 0
    for k in range(3):
        counter = codec.next_sync_counter(counter)
        mon.begin_cycle(k, counter)
        got = [mon.frame(aid, data, 0.0) for aid, data in _cycle_frames(codec, k, counter)]
        assert got == [RX_TPDO, RX_TPDO, RX_COMPLETE]
        m, _ = mon.measurement(k)
        assert m is not None and m.fresh
    counter = codec.next_sync_counter(counter)
    mon.begin_cycle(3, counter)
    t1 = _cycle_frames(codec, 3, counter)[0]
    assert mon.frame(*t1, 0.0) == RX_TPDO
    assert mon.frame(*t1, 0.0) == RX_OTHER  # twice for this SYNC
    stale = _cycle_frames(codec, 3, counter - 1)[2]
    assert mon.frame(*stale, 0.0) == RX_OTHER  # the sensor echoes another SYNC
    assert mon.counters.rejected["duplicate"] == 1 and mon.counters.rejected["stale"] == 1


def test_default_codec_keeps_the_echo_check_on_the_last_byte():
    """immhil's own drive: the gateway's codec is the EDS default one, echoes in the last
    byte of every TPDO (the identity test in tests/hil/test_hil.py runs it)."""
    from immhil.bus.codec import FrameCodec
    from immhil.config import SafetyParams
    from immhil.gateway.safety import SafetyMonitor

    machine = load_machine("default")
    codec = gateway_codec(rated_torque_Nm=machine.drive.tau_max)
    default = FrameCodec.from_devices(rated_torque_Nm=machine.drive.tau_max)
    for name, frame in default.layouts.items():
        assert codec.layouts[name].pdo.mapping == frame.pdo.mapping
        assert codec.layouts[name].cob_id == frame.cob_id
    assert codec.sync_overflow == default.sync_overflow == 240
    mon = SafetyMonitor(SafetyParams(), machine, codec)
    assert mon.echo_at == tuple(n - 1 for n in mon.lengths)


class _Sdo:
    """An SDO server that keeps what it is given, except for mapping sub 2 of 0x1A00."""

    def __init__(self, od: dict) -> None:
        self.od = od

    def upload(self, index: int, sub: int) -> bytes:
        return self.od.get((index, sub), 0).to_bytes(4, "little")

    def download(self, index: int, sub: int, data: bytes) -> None:
        if (index, sub) != (0x1A00, 2):
            self.od[index, sub] = int.from_bytes(data, "little")


class _Node:
    id = DRIVE_NODE

    def __init__(self) -> None:
        self.sdo = _Sdo({(0x1800, 1): 0x40000185})


def test_a_mapping_that_reads_back_otherwise_is_a_drive_fault():
    from immhil.errors import DriveFault
    from immhil.gateway.bringup import write_pdo

    node = _Node()
    pdo = _codec().layouts["drive_tpdo1"].pdo
    with pytest.raises(DriveFault, match=r"TPDO1 \(0x1800/0x1A00\) reads back mapping"):
        write_pdo(node, pdo)
    eds = resolve_devices_dir("vendor") / "drive.eds"
    with pytest.raises(DriveFault, match=re.escape(f"(immhil's frames mapped for {eds})")):
        write_pdo(_Node(), pdo, eds)  # the EDS it was mapped for, named
    ok = _Node()
    ok.sdo.download = lambda i, s, d: ok.sdo.od.__setitem__((i, s), int.from_bytes(d, "little"))
    back = write_pdo(ok, pdo)
    assert back == {"cob_id": 0x40000185, "transmission_type": 1, "mapping": list(pdo.mapping)}


def test_devices_are_found_by_a_shipped_name_or_a_directory(tmp_path, monkeypatch):
    from immhil.bus.eds import default_devices_dir, resolve_devices_dir
    from immhil.errors import ConfigError

    monkeypatch.chdir(tmp_path)  # no ./vendor here: the shipped one
    assert resolve_devices_dir("vendor") == default_devices_dir() / "vendor"
    own = tmp_path / "mine"
    own.mkdir()
    assert resolve_devices_dir(str(own)) == own
    with pytest.raises(ConfigError, match="shipped: vendor"):
        resolve_devices_dir("nosuch")
