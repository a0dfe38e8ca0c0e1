"""The gateway is the only master on its bus (issue 26, docs/faults.md "Another master").

A hostile third node (tests/hostile.py, a python-can process of its own on the same channel)
produces SYNC or forges the drive's RPDO in the middle of a run:
the gateway stops the machine within a few cycles with a trip reason that names what it saw,
and the fake inverter's own record of the true plant shows the pressure never above the trip.
A second gateway started beside a running one refuses the bus (exit status 4) and leaves the
first one alone.

A forged sensor TPDO with the right echo (a second producer) is tested on the supervision
itself (tests/gateway/test_safety.py): a forger in Python lags a lockstep bus by cycles, so
its frames are stale there, and in real time the run with it did not hold its deadlines here
(the forger's process beside the fake inverter's poller on a 2-core machine: tpdo_loss
first).
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from immhil.config import load_machine
from immhil.testing.hil import run_gateway, start_fake_inverter

pytestmark = pytest.mark.slow

HOSTILE = Path(__file__).resolve().parents[1] / "hostile.py"
AFTER = 300  # SYNCs of the gateway before the hostile node acts: mid-fill


def _hostile(mode: str, channel: str, after: int = AFTER) -> subprocess.Popen[str]:
    p = subprocess.Popen(
        [sys.executable, str(HOSTILE), mode, channel, str(after)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert p.stdout is not None and p.stdout.readline().strip() == "ready", p.stderr
    return p


def _stop(p: subprocess.Popen[str]) -> None:
    p.terminate()
    try:
        p.wait(10)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait(10)


def _max_true_pressure_bar(record: Path) -> float:
    with record.open() as f:
        return max(float(r["p_h_bar"]) for r in csv.DictReader(f))


@pytest.mark.parametrize(
    ("mode", "realtime", "reason", "seen"),
    [
        ("sync", False, "another_master", "0x080 SYNC"),
        ("rpdo", False, "another_master", "0x201 RPDO (the drive's setpoint)"),
        # real time (True) passes on a quiet machine; beside the rest of the suite on 2 cores
        # the fake inverter with its record misses its deadlines first (tpdo_rate): issue 31
    ],
    ids=["sync-lockstep", "rpdo-lockstep"],
)
def test_a_hostile_node_mid_run_stops_the_machine(tmp_path, mode, realtime, reason, seen):
    fake = start_fake_inverter(tmp_path / "drive", mold="plate", lockstep=not realtime)
    hostile = _hostile(mode, fake.channel)
    # in real time the lenient supervision: a shared CI machine's own delays must not trip first
    safety = "lenient" if realtime else None
    try:
        r = run_gateway(
            fake, tmp_path / "run", scenario="form-injection", realtime=realtime, safety=safety
        )
    finally:
        _stop(hostile)
    r.expect(3, stop_reason=reason)
    first = min(int(e["cycle"]) for e in r.events if e["kind"] == "foreign")
    assert first >= AFTER - 2, r.describe()  # the hostile node acts after AFTER SYNCs ...
    assert r.stop_cycle - first <= 3, r.describe()  # ... the gateway stops within 3 cycles
    detail = r.metrics["safety"]["stop_detail"]
    assert seen in detail, detail  # names the id and what it was
    assert any(e["kind"] == f"trip:{reason}" for e in r.events)
    assert any(e["kind"] == "foreign" for e in r.events)
    p_trip_bar = load_machine("default").hydraulics.p_h_max / 1e5
    assert _max_true_pressure_bar(fake.record) < p_trip_bar  # the plant's own truth


def test_a_bus_with_another_sync_producer_is_refused(tmp_path):
    fake = start_fake_inverter(tmp_path / "drive", mold="plate")
    hostile = _hostile("sync", fake.channel, after=0)
    try:
        r = run_gateway(fake, tmp_path / "run", scenario="form-injection")
    finally:
        _stop(hostile)
    assert r.exit_status == 4, r.describe()
    assert r.metrics.get("cycles", 0) == 0
    with fake.record.open() as f:  # the drive was never enabled
        assert all(int(row["statusword"]) & 0x6F != 0x27 for row in csv.DictReader(f))


def test_a_second_gateway_refuses_and_leaves_the_first_alone(tmp_path):
    fake = start_fake_inverter(tmp_path / "drive", mold="plate")
    out1 = tmp_path / "first"
    first = subprocess.Popen(
        [sys.executable, "-m", "immhil.cli", "-q", "run", "--bus", "local", "--channel",
         fake.channel, "--scenario", "form-injection", "--lockstep", "--out", str(out1)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        t_end = time.monotonic() + 180
        cycles = out1 / "cycles.csv"
        while time.monotonic() < t_end:  # the first one is in its cycle
            if cycles.exists() and len(cycles.read_text().splitlines()) > 300:
                break
            assert first.poll() is None, first.communicate()
            time.sleep(0.05)
        second = subprocess.run(
            [sys.executable, "-m", "immhil.cli", "run", "--bus", "local", "--channel",
             fake.channel, "--scenario", "form-injection", "--lockstep", "--out",
             str(tmp_path / "second")],
            capture_output=True, text=True, timeout=120, check=False,
        )  # fmt: skip
        stdout, stderr = first.communicate(timeout=300)
    finally:
        if first.poll() is None:
            first.kill()
        fake.stop()
    assert second.returncode == 4, second.stderr
    assert "another master is on bus 'local'" in second.stderr
    assert "SYNC (0x080)" in second.stderr
    assert first.returncode == 0, stderr[-2000:]
    m = json.loads((out1 / "metrics.json").read_text())
    assert m["completed"] and m["safety"]["stop_reason"] is None
    assert m["safety"]["foreign"] == {}  # the second one sent nothing: no master frame seen
    assert m["cycles"] == 2761  # the nominal cycle, not cut or stretched
