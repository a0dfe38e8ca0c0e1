"""Commissioning checks against the fake-inverter process, driven as a user runs them."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from immhil.bus.codec import FrameCodec
from immhil.commissioning.checks import cyclic_bus_load, frame_bits


def test_frame_bits_worst_case():
    assert frame_bits(0) == 47 + 8  # 34 stuffable bits -> at most 8 stuff bits
    assert frame_bits(8) == 135  # the classic worst case of an 8-byte standard frame


def test_cyclic_bus_load_of_the_default_layout():
    codec = FrameCodec.from_devices()
    load = cyclic_bus_load(codec, 1_000_000, 1e-3)
    # SYNC (1 byte), RPDO (7), TPDO1 (7), TPDO2 (7), sensor (8) at 1 kHz on 1 Mbit/s
    expected = (frame_bits(1) + 3 * frame_bits(7) + frame_bits(8)) * 1000 / 1e6
    assert load == pytest.approx(expected)
    assert 0.4 < load < 0.7
    assert cyclic_bus_load(codec, 500_000, 1e-3) == pytest.approx(2 * load)


def _bus_check(chan, *extra):
    return _cli("bus", "check", "--bus", "local", "--channel", chan, "--json", *extra)


def test_bus_check_finds_both_nodes_and_flags_a_missing_one(fake_inverter):
    # the drive's own SYNC watchdog (100 ms) and no record (its CSV row per SYNC is time the
    # fake inverter spends in its cycle): the commands run in real time, not lockstep
    chan = fake_inverter(seed=0, lockstep=False, record=False).channel
    ok = _bus_check(chan, "--timeout", "10")
    missing = _bus_check(chan, "--sensor-node", "5", "--timeout", "1")
    assert ok.returncode == 0, ok.stderr[-2000:]
    res = json.loads(ok.stdout)
    assert res["ok"]
    got = {(i["node"], i["item"]): i for i in res["items"]}
    for node in ("drive", "sensor"):
        assert got[(node, "answers")]["verdict"] == "ok"
        assert got[(node, "error register")]["verdict"] == "ok"
        assert "vendor 0x" in got[(node, "identity")]["detail"]
    assert got[("drive", "TPDO1 mapping")]["verdict"] == "ok"
    assert got[("drive", "RPDO1 mapping")]["verdict"] == "ok"
    assert got[("sensor", "TPDO1 mapping")]["verdict"] == "ok"
    assert got[("bus", "cyclic load")]["verdict"] == "ok"
    assert missing.returncode == 1
    res = json.loads(missing.stdout)
    got = {(i["node"], i["item"]): i for i in res["items"]}
    assert got[("sensor", "answers")]["verdict"] == "fail"
    assert got[("drive", "answers")]["verdict"] == "ok"


def _drive(chan, action):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "immhil.cli",
            "drive",
            action,
            "--bus",
            "local",
            "--channel",
            chan,
            "--json",
            "--timeout",
            "10",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout)


def test_drive_state_transitions_from_the_cli(fake_inverter):
    chan = fake_inverter(seed=0, lockstep=False, record=False).channel
    first = _drive(chan, "state")
    enabled = _drive(chan, "enable")
    again = _drive(chan, "state")
    disabled = _drive(chan, "disable")
    assert first["state"] == "switch on disabled"
    assert enabled["state"] == "operation enabled"
    assert again["state"] == "operation enabled"
    assert disabled["state"] == "ready to switch on"  # power stage off: a safe state
    assert disabled["statusword"] & 0x6F == 0x21


def test_drive_not_answering_is_a_clear_error(tmp_path_factory):
    chan = str(tmp_path_factory.mktemp("can"))
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "immhil.cli",
            "drive",
            "state",
            "--bus",
            "local",
            "--channel",
            chan,
            "--timeout",
            "0.5",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 4  # node not reachable
    assert "immhil: error:" in r.stderr and "Traceback" not in r.stderr
    # one error line: canopen's own SDO time-out line of the fallback read is not shown
    assert "ERROR canopen" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def _without_target_velocity(tmp_path):
    """The vendor EDS files with 0x60FF (target velocity) removed: not a CSV drive."""
    import re
    import shutil

    from immhil.bus.eds import resolve_devices_dir

    vendor = resolve_devices_dir("vendor")
    for name in ("drive.eds", "sensor.eds", "drive.units.yaml", "sensor.units.yaml"):
        shutil.copy(vendor / name, tmp_path / name)
    eds = tmp_path / "drive.eds"
    text = re.sub(r"\n\[60FF\][^\[]*", "\n", eds.read_text())
    eds.write_text(text.replace("DefaultValue=0x60FF0020", "DefaultValue=0x60400010"))
    units = tmp_path / "drive.units.yaml"  # and its units: the object is gone
    units.write_text(re.sub(r"\n'?60FF'?:\n(  .*\n)+", "\n", units.read_text()))
    return tmp_path


def test_an_unsupported_drive_gets_one_line_saying_what_is_missing(tmp_path):
    from immhil.errors import ConfigError
    from immhil.gateway.bringup import gateway_codec, missing_objects

    assert missing_objects() == []
    assert missing_objects(resolve_vendor(), 5, 6) == []
    devices = _without_target_velocity(tmp_path)
    assert missing_objects(devices, 5, 6) == [
        "drive.eds: 0x60FF Target velocity (mappable into RPDO1)"
    ]
    with pytest.raises(ConfigError, match="lacks drive.eds: 0x60FF Target velocity") as err:
        gateway_codec(devices, 5, 6)
    assert "\n" not in str(err.value) and str(devices) in str(err.value)


def resolve_vendor():
    from immhil.bus.eds import resolve_devices_dir

    return resolve_devices_dir("vendor")


def test_bus_check_names_the_eds_and_what_an_unsupported_drive_lacks(fake_inverter, tmp_path):
    h = fake_inverter(
        seed=0, lockstep=False, record=False, devices="vendor", drive_node=5, sensor_node=6
    )
    nodes = ("--drive-node", "5", "--sensor-node", "6", "--timeout", "10")
    vendor = _bus_check(h.channel, "--devices", "vendor", *nodes)
    assert vendor.returncode == 0, vendor.stderr[-2000:]
    got = {(i["node"], i["item"]): i for i in json.loads(vendor.stdout)["items"]}
    eds = str(resolve_vendor() / "drive.eds")
    for pdo in ("RPDO1", "TPDO1", "TPDO2"):
        assert got[("drive", f"{pdo} mapping")]["verdict"] == "ok"
        assert eds in got[("drive", f"{pdo} mapping")]["detail"]
    assert got[("drive", "supported")]["verdict"] == "ok"
    devices = _without_target_velocity(tmp_path)
    bad = _bus_check(h.channel, "--devices", str(devices), *nodes)
    assert bad.returncode == 1
    items = json.loads(bad.stdout)["items"]
    lacks = [i for i in items if i["item"] == "supported"]
    assert lacks == [
        {
            "node": "drive",
            "item": "supported",
            "verdict": "fail",
            "detail": f"not a drive immhil can run: {devices} lacks drive.eds: 0x60FF Target "
            "velocity (mappable into RPDO1)",
        }
    ]
    # its RPDO1 as the fake inverter has it (0x60FF) is not the EDS's: named with the file
    rpdo = next(i for i in items if i["item"] == "RPDO1 mapping")
    assert rpdo["verdict"] == "fail" and str(devices / "drive.eds") in rpdo["detail"]


def _cli(*args, timeout=120):
    return subprocess.run(
        [sys.executable, "-m", "immhil.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _params(action, chan, *extra):
    return _cli("params", action, "--bus", "local", "--channel", chan, "--json", *extra)


def _verdicts(res):
    return {p["key"]: p["verdict"] for p in res["params"]}


def _modified_machine(tmp_path):
    """configs/machines/default.yaml with other drive limits and cycle time."""
    import yaml

    from immhil.config import resolve_config

    raw = yaml.safe_load(resolve_config("machines", "default").read_text())
    raw["name"] = "modified"
    raw["drive"] |= {
        "n_max_rpm": 2500.0,
        "tau_max_Nm": 200.0,
        "dn_min_rpm_s": -40000.0,
        "dn_max_rpm_s": 25000.0,
        "T_s_ms": 0.5,
    }
    path = tmp_path / "modified.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def test_params_download_verify_upload_round_trip(fake_inverter, tmp_path):
    import yaml

    from immhil.config import load_machine

    modified = _modified_machine(tmp_path)
    fragment = tmp_path / "upload.yaml"
    chan = fake_inverter(seed=0, lockstep=False, record=False).channel
    fresh = _params("verify", chan, "--machine", "default", "--timeout", "10")
    down = _params("download", chan, "--machine", str(modified))
    same = _params("verify", chan, "--machine", str(modified))
    other = _params("verify", chan, "--machine", "default")
    up = _params("upload", chan, "--out", str(fragment))
    for r in (fresh, down, same, up):
        assert r.returncode == 0, r.stderr[-2000:]
    # a fresh fake inverter holds the default machine's limits
    assert set(_verdicts(json.loads(fresh.stdout)).values()) == {"ok"}
    res = json.loads(down.stdout)
    assert res["ok"] and set(_verdicts(res).values()) == {"ok"}
    assert set(_verdicts(json.loads(same.stdout)).values()) == {"ok"}
    # against the default the changed limits are mismatches with both values, exit 1
    assert other.returncode == 1
    res = json.loads(other.stdout)
    assert not res["ok"]
    got = {p["key"]: p for p in res["params"]}
    for key in ("n_max_rpm", "tau_max_Nm", "dn_min_rpm_s", "dn_max_rpm_s", "T_s_ms"):
        assert got[f"drive.{key}"]["verdict"] == "mismatch", key
    assert got["drive.n_max_rpm"]["drive"] == 2500.0
    assert got["drive.n_max_rpm"]["yaml"] == 3000.0
    assert got["drive.T_s_ms"]["drive_raw"] == [5, -4]  # 0x60C2: 5 * 10^-4 s
    assert got["drive.delay_cycles"]["verdict"] == "ok"  # emulation object, not written
    # upload shows the downloaded values (torque in per mille of the 220 Nm rated torque)
    res = json.loads(up.stdout)
    vals = {p["key"]: p["drive"] for p in res["params"]}
    assert vals["drive.n_max_rpm"] == 2500.0
    assert vals["drive.dn_min_rpm_s"] == -40000.0
    assert vals["drive.dn_max_rpm_s"] == 25000.0
    assert vals["drive.T_s_ms"] == pytest.approx(0.5)
    assert vals["drive.tau_max_Nm"] == pytest.approx(200.0, abs=0.22)
    # the fragment merges over the default machine into the modified drive limits
    merged = load_machine("default", overrides=yaml.safe_load(fragment.read_text()))
    want = load_machine(modified)
    assert merged.drive.n_max == pytest.approx(want.drive.n_max)
    assert merged.drive.T_s == pytest.approx(want.drive.T_s)
    assert merged.drive.dn_min == pytest.approx(want.drive.dn_min)
    assert merged.drive.tau_max == pytest.approx(want.drive.tau_max, abs=0.22)


def _sensors(chan, *extra):
    return _cli(
        "sensors",
        "check",
        "--bus",
        "local",
        "--channel",
        chan,
        "--json",
        "--x-expected-mm",
        "120",
        *extra,
    )


def _write_pressure_offset(chan, offset_bar):
    import canopen

    from immhil.bus.busconfig import load_bus, open_bus
    from immhil.bus.eds import default_devices_dir

    bus = open_bus(load_bus("local"), channel=chan)
    net = canopen.Network(bus)
    net.connect()
    try:
        node = canopen.RemoteNode(2, str(default_devices_dir() / "sensor.eds"))
        net.add_node(node)
        raw = round(offset_bar * 100)  # 0x2104 in 0.01 bar, INTEGER16
        node.sdo.download(0x2104, 0, raw.to_bytes(2, "little", signed=True))
        assert int.from_bytes(node.sdo.upload(0x2104, 0), "little", signed=True) == raw
    finally:
        net.disconnect()
        bus.shutdown()


def _items(res):
    return {(i["node"], i["item"]): i for i in res["items"]}


def test_sensor_check_at_rest_detects_a_pressure_offset(fake_inverter):
    chan = fake_inverter(seed=0, lockstep=False, record=False).channel
    clean = _sensors(chan, "--timeout", "10")
    _write_pressure_offset(chan, 1.0)
    small = _sensors(chan, "--duration", "0.3")
    _write_pressure_offset(chan, 3.0)
    large = _sensors(chan, "--duration", "0.3")
    _write_pressure_offset(chan, 0.0)
    _drive(chan, "enable")
    enabled = _sensors(chan)
    _drive(chan, "disable")
    assert clean.returncode == 0, clean.stderr[-2000:]
    res = json.loads(clean.stdout)
    got = _items(res)
    for key in (
        ("drive", "at rest"),
        ("sensor", "TPDO"),
        ("drive", "TPDO"),
        ("sensor", "status"),
        ("sensor", "position range"),
        ("sensor", "position offset"),
        ("sensor", "position noise"),
        ("sensor", "pressure at rest"),
        ("sensor", "pressure noise"),
        ("drive", "pump at rest"),
    ):
        assert got[key]["verdict"] == "ok", (key, got[key])
    st = res["stats"]
    assert st["syncs"] == 1000
    assert abs(st["p_offset_bar"]) < 0.05
    # the noise the fake inverter adds is the machine YAML's (2 um, 0.05 bar) within 20 %
    assert st["x_std_um"] == pytest.approx(2.0, rel=0.2)
    assert st["p_std_bar"] == pytest.approx(0.05, rel=0.2)
    # an offset written by SDO shows up: 1 bar is a warning, 3 bar a failure (exit 1)
    assert small.returncode == 0, small.stderr[-2000:]
    res = json.loads(small.stdout)
    assert _items(res)[("sensor", "pressure at rest")]["verdict"] == "warn"
    assert res["stats"]["p_offset_bar"] == pytest.approx(1.0, abs=0.05)
    assert large.returncode == 1
    res = json.loads(large.stdout)
    assert _items(res)[("sensor", "pressure at rest")]["verdict"] == "fail"
    assert res["stats"]["p_offset_bar"] == pytest.approx(3.0, abs=0.05)
    assert _items(res)[("sensor", "position offset")]["verdict"] == "ok"
    # with the power stage on the check refuses to sample
    assert enabled.returncode == 1
    got = _items(json.loads(enabled.stdout))
    assert got[("drive", "at rest")]["verdict"] == "fail"
    assert "disable it first" in got[("drive", "at rest")]["detail"]


def test_drive_parameter_table_converts_both_ways():
    from immhil.bus import driveparams as dp
    from immhil.config import load_machine

    m = load_machine("default")
    ctx = dp.DriveContext(rated_torque_Nm=250.0)
    by_key = {p.key: p for p in dp.DRIVE_PARAMETERS}
    assert by_key["tau_max_Nm"].to_raw(m, ctx) == (880,)  # 220 Nm of 250 Nm, per mille
    assert by_key["T_s_ms"].to_raw(m, ctx) == (1, -3)
    assert by_key["dn_min_rpm_s"].to_raw(m, ctx) == (-50000,)
    assert [p.key for p in dp.DRIVE_PARAMETERS if p.emulation] == ["delay_cycles"]
    for p in dp.DRIVE_PARAMETERS:
        yaml_value = p.to_yaml(p.to_raw(m, ctx), ctx)
        assert yaml_value == pytest.approx(_yaml_of(m, p.key)), p.key
    assert dp.period_to_60c2(0.5e-3) == (5, -4)
    # the same period in other digits is the same value on the drive
    assert dp.raws_equal(by_key["T_s_ms"], (10, -4), (1, -3))
    assert not dp.raws_equal(by_key["n_max_rpm"], (2999,), (3000,))


def _yaml_of(m, key):
    from immhil.units import RPM

    d = m.drive
    return {
        "n_max_rpm": d.n_max / RPM,
        "tau_max_Nm": d.tau_max,
        "T_s_ms": d.T_s * 1e3,
        "dn_min_rpm_s": d.dn_min / RPM,
        "dn_max_rpm_s": d.dn_max / RPM,
        "delay_cycles": d.delay_cycles,
    }[key]


# processes on the bus: deselect with -m "not slow" for a quick run (README)
pytestmark = pytest.mark.slow
