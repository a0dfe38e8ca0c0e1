"""Tests of the device descriptions (devices/*.eds, devices/immhil.dbc) and the DBC of an EDS set
(immhil/bus/dbc.py, ``immhil devices dbc``)."""

from __future__ import annotations

from pathlib import Path

import canopen
import cantools
import pytest
from canopen.objectdictionary import datatypes as dt

from immhil.bus import dbc as eds2dbc
from immhil.bus.codec import FrameCodec
from immhil.bus.eds import default_devices_dir, load_device, read_od
from immhil.cli import main as immhil_main
from immhil.errors import ConfigError

DEVICES = default_devices_dir()


@pytest.fixture(scope="module")
def committed_dbc() -> cantools.database.can.Database:
    return cantools.database.load_file(str(DEVICES / "immhil.dbc"))


# -- the DBC is derived from the EDS ------------------------------------------------------------


def test_committed_dbc_equals_the_one_derived_from_the_eds(committed_dbc) -> None:
    regenerated = eds2dbc.build_database(eds2dbc.load_devices())
    assert eds2dbc.compare_databases(regenerated, committed_dbc) == []
    # and the comparison is not vacuous: it covers every message and signal
    assert len(regenerated.messages) == len(committed_dbc.messages) == 9
    assert sum(len(m.signals) for m in committed_dbc.messages) == 22


def test_the_shipped_dbc_is_the_output_of_immhil_devices_dbc(tmp_path: Path) -> None:
    out = tmp_path / "out.dbc"
    eds = [f"{DEVICES / 'drive.eds'}:1", f"{DEVICES / 'sensor.eds'}:2"]
    assert immhil_main(["devices", "dbc", *eds, "-o", str(out)]) == 0
    assert out.read_text() == (DEVICES / "immhil.dbc").read_text()  # byte for byte
    again = cantools.database.load_file(str(out))
    assert eds2dbc.compare_databases(eds2dbc.build_database(eds2dbc.load_devices()), again) == []
    assert immhil_main(["devices", "dbc", "--check", "-o", str(DEVICES / "immhil.dbc")]) == 0


def test_the_dbc_of_the_vendor_drive_at_its_node_ids(tmp_path: Path) -> None:
    out = tmp_path / "vendor.dbc"
    vendor = DEVICES / "vendor"
    args = [f"{vendor / 'drive.eds'}:5", f"{vendor / 'sensor.eds'}:6", "-o", str(out)]
    assert immhil_main(["devices", "dbc", *args]) == 0
    db = cantools.database.load_file(str(out))
    ids = {m.frame_id: m.name for m in db.messages}
    assert (ids[0x205], ids[0x185], ids[0x186]) == ("DRIVE_RPDO1", "DRIVE_TPDO1", "SENSOR_TPDO1")
    assert ids[0x705] == "DRIVE_HEARTBEAT" and ids[0x085] == "DRIVE_EMCY"
    tpdo1 = db.get_message_by_frame_id(0x185)
    assert [s.name for s in tpdo1.signals] == ["velocity_actual_value", "statusword"]
    assert tpdo1.get_signal_by_name("velocity_actual_value").unit == "rpm"


def test_comparison_detects_a_changed_signal(committed_dbc) -> None:
    text = (DEVICES / "immhil.dbc").read_text()
    changed = text.replace(
        "SG_ velocity_actual_value : 16|32@1- (0.01,0)",
        "SG_ velocity_actual_value : 16|32@1- (0.1,0)",
    )
    assert changed != text
    diffs = eds2dbc.compare_databases(committed_dbc, cantools.database.load_string(changed))
    assert any("velocity_actual_value: scale" in d for d in diffs)


def test_check_mode_reports_a_stale_dbc(tmp_path: Path) -> None:
    stale = tmp_path / "stale.dbc"
    stale.write_text((DEVICES / "immhil.dbc").read_text().replace('"rpm"', '"1/min"', 1))
    assert immhil_main(["devices", "dbc", "--check", "-o", str(stale)]) == 1


EXPECTED_MESSAGES = {
    # id: (name, length, {signal: (start, length, signed, scale, unit)})
    0x080: ("SYNC", 1, {"sync_counter": (0, 8, False, 1, None)}),
    0x201: ("DRIVE_RPDO1", 7, {
        "controlword": (0, 16, False, 1, None),
        "target_velocity": (16, 32, True, 0.01, "rpm"),
        "setpoint_counter": (48, 8, False, 1, None)}),
    0x181: ("DRIVE_TPDO1", 7, {
        "statusword": (0, 16, False, 1, None),
        "velocity_actual_value": (16, 32, True, 0.01, "rpm"),
        "sync_counter_echo": (48, 8, False, 1, None)}),
    0x281: ("DRIVE_TPDO2", 7, {
        "torque_actual_value": (0, 16, True, 0.1, "%"),
        "velocity_demand_value": (16, 32, True, 0.01, "rpm"),
        "sync_counter_echo": (48, 8, False, 1, None)}),
    0x182: ("SENSOR_TPDO1", 8, {
        "screw_position": (0, 32, True, 1, "um"),
        "hydraulic_pressure": (32, 16, False, 0.01, "bar"),
        "sensor_status": (48, 8, False, 1, None),
        "sync_counter_echo": (56, 8, False, 1, None)}),
}  # fmt: skip


@pytest.mark.parametrize("frame_id", sorted(EXPECTED_MESSAGES))
def test_dbc_cyclic_frames_have_the_documented_layout(committed_dbc, frame_id: int) -> None:
    name, length, signals = EXPECTED_MESSAGES[frame_id]
    msg = committed_dbc.get_message_by_frame_id(frame_id)
    assert (msg.name, msg.length, msg.cycle_time) == (name, length, 1)
    got = {s.name: (s.start, s.length, s.is_signed, s.scale, s.unit or None) for s in msg.signals}
    assert got == signals
    assert all(s.byte_order == "little_endian" and s.offset == 0 for s in msg.signals)


def test_dbc_names_emcy_and_heartbeat_frames(committed_dbc) -> None:
    for node, prefix in ((1, "DRIVE"), (2, "SENSOR")):
        assert committed_dbc.get_message_by_frame_id(0x80 + node).name == f"{prefix}_EMCY"
        heartbeat = committed_dbc.get_message_by_frame_id(0x700 + node)
        assert heartbeat.decode(b"\x05") == {"nmt_state": "operational"}


# -- canopen reads the EDS files ----------------------------------------------------------------

DRIVE_OBJECTS = {
    0x1000: dt.UNSIGNED32, 0x1001: dt.UNSIGNED8, 0x1008: dt.VISIBLE_STRING,
    0x1017: dt.UNSIGNED16, 0x1019: dt.UNSIGNED8, 0x603F: dt.UNSIGNED16,
    0x6040: dt.UNSIGNED16, 0x6041: dt.UNSIGNED16, 0x6060: dt.INTEGER8, 0x6061: dt.INTEGER8,
    0x606B: dt.INTEGER32, 0x606C: dt.INTEGER32, 0x6072: dt.UNSIGNED16, 0x6076: dt.UNSIGNED32,
    0x6077: dt.INTEGER16, 0x6080: dt.UNSIGNED32, 0x60FF: dt.INTEGER32, 0x2010: dt.UNSIGNED8,
    0x2011: dt.UNSIGNED8, 0x2200: dt.INTEGER32, 0x2202: dt.UNSIGNED8,
}  # fmt: skip
DRIVE_RECORDS = {
    0x1018: {1: dt.UNSIGNED32, 2: dt.UNSIGNED32, 3: dt.UNSIGNED32, 4: dt.UNSIGNED32},
    0x60C2: {1: dt.UNSIGNED8, 2: dt.INTEGER8},
    0x2201: {1: dt.INTEGER32, 2: dt.INTEGER32},
    0x1400: {1: dt.UNSIGNED32, 2: dt.UNSIGNED8},
    0x1600: {1: dt.UNSIGNED32, 2: dt.UNSIGNED32, 3: dt.UNSIGNED32},
    0x1800: {1: dt.UNSIGNED32, 2: dt.UNSIGNED8},
    0x1801: {1: dt.UNSIGNED32, 2: dt.UNSIGNED8},
    0x1A00: {1: dt.UNSIGNED32, 2: dt.UNSIGNED32, 3: dt.UNSIGNED32},
    0x1A01: {1: dt.UNSIGNED32, 2: dt.UNSIGNED32, 3: dt.UNSIGNED32},
}
SENSOR_OBJECTS = {
    0x1000: dt.UNSIGNED32, 0x1001: dt.UNSIGNED8, 0x1008: dt.VISIBLE_STRING,
    0x1017: dt.UNSIGNED16, 0x2100: dt.INTEGER32, 0x2101: dt.UNSIGNED16, 0x2102: dt.UNSIGNED8,
    0x2103: dt.UNSIGNED8, 0x2104: dt.INTEGER16,
}  # fmt: skip
SENSOR_RECORDS = {
    0x1018: {1: dt.UNSIGNED32, 2: dt.UNSIGNED32, 3: dt.UNSIGNED32, 4: dt.UNSIGNED32},
    0x1800: {1: dt.UNSIGNED32, 2: dt.UNSIGNED8},
    0x1A00: {1: dt.UNSIGNED32, 2: dt.UNSIGNED32, 3: dt.UNSIGNED32, 4: dt.UNSIGNED32},
}


@pytest.mark.parametrize(
    ("name", "node_id", "objects", "records"),
    [
        ("drive", 1, DRIVE_OBJECTS, DRIVE_RECORDS),
        ("sensor", 2, SENSOR_OBJECTS, SENSOR_RECORDS),
    ],
)
def test_canopen_imports_the_eds(name: str, node_id: int, objects: dict, records: dict) -> None:
    od = canopen.import_od(str(DEVICES / f"{name}.eds"), node_id)
    for index, data_type in objects.items():
        var = od.get_variable(index)
        assert var is not None, f"{name}: 0x{index:04X} missing"
        assert var.data_type == data_type, f"{name}: 0x{index:04X}"
    for index, subs in records.items():
        record = od[index]
        assert isinstance(record, canopen.objectdictionary.ODRecord), hex(index)
        for sub, data_type in subs.items():
            assert record[sub].data_type == data_type, f"{name}: 0x{index:04X}sub{sub}"


def test_drive_eds_values() -> None:
    od = read_od(DEVICES / "drive.eds", 1)  # the EDS and its units file (CiA 306 has no keys)
    assert od[0x1000].default == 0x00020192  # CiA 402 servo drive
    assert od[0x6060].default == 9  # cyclic synchronous velocity
    assert od[0x1019].default == 0  # CiA 301: SYNC without counter (the gateway writes 240)
    assert od[0x1005].default == 0x80
    assert (od[0x60C2][1].default, od[0x60C2][2].default) == (1, -3)  # 1 ms
    assert od[0x6076].default * od[0x6076].factor == pytest.approx(220.0)  # Nm
    # the codec's default rated torque is the drive's 0x6076
    assert FrameCodec.from_devices().rated_torque_Nm == pytest.approx(
        od[0x6076].default * od[0x6076].factor
    )
    for index in (0x606B, 0x606C, 0x60FF):
        assert (od[index].factor, od[index].unit) == (0.01, "rpm")
    assert (od[0x6077].factor, od[0x6077].unit) == (0.1, "%")
    assert od[0x6040].pdo_mappable and od[0x60FF].pdo_mappable and od[0x2011].pdo_mappable


def test_sensor_eds_values() -> None:
    od = read_od(DEVICES / "sensor.eds", 2)
    assert (od[0x2100].factor, od[0x2100].unit) == (1.0, "um")
    assert (od[0x2101].factor, od[0x2101].unit) == (0.01, "bar")
    assert (od[0x2104].factor, od[0x2104].unit) == (0.01, "bar")
    assert od[0x2104].access_type == "rw"


EDS_FILES = sorted(
    p.relative_to(DEVICES).as_posix() for p in DEVICES.rglob("*.eds")
)  # fmt: skip


@pytest.mark.parametrize("name", EDS_FILES)
def test_every_eds_has_only_cia306_keys_and_its_units_beside_it(name: str) -> None:
    """CiA 306 has no keys for units, scale factors or descriptions of objects (eds-validate
    of eds-utils reports each as an error): they are in the units file beside the EDS."""
    eds = DEVICES / name
    section = ""
    for line in eds.read_text().splitlines():
        if line.startswith("["):
            section = line.strip("[]")
        key = line.split("=", 1)[0]
        if section not in ("FileInfo", "Comments", "DeviceInfo"):
            assert key not in ("Factor", "Unit", "Description"), f"{name} [{section}] {key}"
    od = read_od(eds, 1)
    units = [v for o in od.values() for v in ([o] if not hasattr(o, "subindices") else o.values())
             if getattr(v, "unit", "")]  # fmt: skip
    assert units, f"{name}: no unit came from {eds.stem}.units.yaml"


def test_a_units_file_naming_an_unknown_object_is_a_config_error(tmp_path: Path) -> None:
    import shutil

    shutil.copy(DEVICES / "sensor.eds", tmp_path / "sensor.eds")
    (tmp_path / "sensor.units.yaml").write_text("'2999':\n  unit: bar\n")
    with pytest.raises(ConfigError, match="no such object"):
        read_od(tmp_path / "sensor.eds", 2)
    (tmp_path / "sensor.units.yaml").write_text("'2100':\n  scale: 2\n")
    with pytest.raises(ConfigError, match="the keys of an object"):
        read_od(tmp_path / "sensor.eds", 2)


EXPECTED_PDOS = {
    # (eds, node): {cob_id: [(index, bits), ...]}
    ("drive", 1): {
        0x201: [(0x6040, 16), (0x60FF, 32), (0x2011, 8)],
        0x181: [(0x6041, 16), (0x606C, 32), (0x2010, 8)],
        0x281: [(0x6077, 16), (0x606B, 32), (0x2010, 8)],
    },
    ("sensor", 2): {0x182: [(0x2100, 32), (0x2101, 16), (0x2102, 8), (0x2103, 8)]},
}


@pytest.mark.parametrize(("name", "node_id"), sorted(EXPECTED_PDOS))
def test_canopen_reads_the_pdo_mapping_the_codec_uses(name: str, node_id: int) -> None:
    network = canopen.Network()
    node = network.add_node(canopen.RemoteNode(node_id, str(DEVICES / f"{name}.eds")))
    node.tpdo.read(from_od=True)
    node.rpdo.read(from_od=True)
    maps = {
        m.cob_id: m
        for m in (*node.tpdo.map.values(), *node.rpdo.map.values())
        if m.cob_id is not None and m.enabled
    }
    assert set(maps) == set(EXPECTED_PDOS[(name, node_id)])
    for cob_id, entries in EXPECTED_PDOS[(name, node_id)].items():
        assert [(v.index, v.length) for v in maps[cob_id].map] == entries
        assert maps[cob_id].trans_type == 1  # synchronous, every SYNC
    # our own reader agrees with canopen's
    device = load_device(DEVICES / f"{name}.eds", node_id)
    ours = {
        p.cob_id: [(e.index, e.bits) for e in p.entries] for p in (*device.rpdos, *device.tpdos)
    }
    assert ours == EXPECTED_PDOS[(name, node_id)]


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # canopen's logger.warn
def test_load_device_reports_a_broken_eds(tmp_path: Path) -> None:
    broken = tmp_path / "drive.eds"
    broken.write_text("[1000]\nParameterName=Device type\n")
    with pytest.raises(ConfigError) as info:
        load_device(broken, 1)
    assert str(broken) in str(info.value)
    with pytest.raises(ConfigError, match="node id"):
        load_device(DEVICES / "drive.eds", 0)


# -- EDS syntax that third-party parsers rely on --------------------------------------------------


@pytest.mark.parametrize("name", ["drive.eds", "sensor.eds"])
def test_eds_values_contain_no_equals_sign(name: str) -> None:
    """Some EDS parsers split a line on every ``=``: a value must not contain one."""
    lines = (DEVICES / name).read_text().splitlines()
    entries = [line for line in lines if line and not line.startswith(("[", ";"))]
    assert len(entries) > 200
    bad = [line for line in entries if line.count("=") != 1]
    assert bad == []


@pytest.mark.parametrize(("name", "node_id"), [("drive", 1), ("sensor", 2)])
def test_eds_pdo_mappings_have_eight_slots(name: str, node_id: int) -> None:
    od = canopen.import_od(str(DEVICES / f"{name}.eds"), node_id)
    mappings = [i for i in od if 0x1600 <= i < 0x1800 or 0x1A00 <= i < 0x1C00]
    assert mappings
    for index in mappings:
        assert sorted(od[index].subindices) == list(range(9)), hex(index)
        assert (od[index][0].min, od[index][0].max) == (0, 8)
        assert all(od[index][s].access_type == "rw" for s in range(9))


def test_drive_eds_option_codes() -> None:
    od = canopen.import_od(str(DEVICES / "drive.eds"), 1)
    for index, default, high in ((0x605A, 2, 6), (0x605E, 2, 2), (0x6007, 1, 3)):
        var = od[index]
        assert (var.data_type, var.access_type, var.default) == (dt.INTEGER16, "rw", default)
        assert (var.min, var.max, var.pdo_mappable) == (0, high, False)
    assert (od[0x1019].min, od[0x1019].max) == (0, 240)


@pytest.mark.parametrize("name", EDS_FILES)
def test_eds_validate_finds_no_error(name: str) -> None:
    """``eds-validate`` of eds-utils (PyPI, not a dependency: skipped where it is not
    installed) exits 0 on every shipped EDS."""
    import shutil
    import subprocess

    tool = shutil.which("eds-validate")
    if tool is None:
        pytest.skip("eds-validate (pip install eds-utils) is not installed")
    r = subprocess.run([tool, str(DEVICES / name)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
