"""Commissioning checks against the fake-inverter process, driven as a user runs them."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from immhil.bus.codec import FrameCodec
from immhil.commissioning import cyclic_bus_load, frame_bits
from immhil.hil import FakeInverterProcess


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
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "immhil.cli",
            "bus",
            "check",
            "--bus",
            "local",
            "--channel",
            chan,
            "--json",
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_bus_check_finds_both_nodes_and_flags_a_missing_one(tmp_path_factory):
    chan = str(tmp_path_factory.mktemp("can"))
    with FakeInverterProcess("local", "default", "plate", channel=chan, seed=0):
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


def test_drive_state_transitions_from_the_cli(tmp_path_factory):
    chan = str(tmp_path_factory.mktemp("can"))
    with FakeInverterProcess("local", "default", "plate", channel=chan, seed=0):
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
    assert r.returncode == 2
    assert "immhil: error:" in r.stderr and "Traceback" not in r.stderr
