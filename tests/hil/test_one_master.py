"""The gateway is the only master on its bus (issue 26, docs/faults.md "Another master").

A hostile third node (tests/hostile.py, a python-can process of its own on the same channel)
produces SYNC or forges the drive's RPDO in the middle of a run:
the gateway stops the machine within a few cycles with a trip reason that names what it saw,
and the fake inverter's own record of the true plant shows the pressure never above the trip.
A second gateway started beside a running one refuses the bus (exit status 4) and leaves the
first one alone.

A forged sensor TPDO with the right echo, racing the drive (``tpdo``) or sent before the SYNC it
claims to answer (``ahead``), is a second producer whichever comes first: two payloads for one
SYNC in the cycle, the drive's own answer read a cycle late with another payload than the one
taken, or a frame stamped before its SYNC was sent (freshness by time). Every case runs in
lockstep and in real time (marked ``realtime``).
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hilspy import long_scenario

from immhil.config import load_machine
from immhil.testing.hil import run_gateway, start_fake_inverter

pytestmark = pytest.mark.slow

HOSTILE = Path(__file__).resolve().parents[1] / "hostile.py"
AFTER = 300  # SYNCs of the gateway before the hostile node acts: mid-fill


def _hostile(
    mode: str, channel: str, after: int = AFTER, wait: str = "poll"
) -> subprocess.Popen[str]:
    p = subprocess.Popen(
        [sys.executable, str(HOSTILE), mode, channel, str(after), wait],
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


def _true_pressure_bar(record: Path) -> dict[int, float]:
    """SYNC number (1-based: the gateway's cycle k is SYNC k+1) -> the plant's true p_h
    [bar], from the fake inverter's record."""
    with record.open() as f:
        return {
            int(r["k"]): float(r["p_h_bar"]) for r in csv.DictReader(f) if r["event"] == "sync"
        }


TOLERANT = """\
name: tolerant
max_missing: 100000
max_missing_rate: 1.0
max_overruns: 100000
heartbeat_timeout_ms: 5000
p_trip_bar: 1000
"""
"""The real-time runs' supervision: a loaded 2-core machine's own delays (held cycles, late
steps) must not trip before the hostile node acts; the pressure trip is off for the same
reason (the blind worst case trips a long held burst). What protects the plant here is the
one-master supervision: the plant's true pressure is checked against the machine's p_h_max."""

CASES = [
    ("sync", "another_master", "0x080 SYNC"),
    ("rpdo", "another_master", "0x201 RPDO (the drive's setpoint)"),
    ("tpdo", "second_producer", "0x182"),
    ("ahead", "second_producer", "0x182"),
]
"""Hostile mode (tests/hostile.py), the trip it must cause, what the trip must name."""


@pytest.mark.parametrize(("mode", "reason", "seen"), CASES, ids=[c[0] for c in CASES])
@pytest.mark.parametrize(
    "realtime", [False, pytest.param(True, marks=pytest.mark.realtime)],
    ids=["lockstep", "realtime"],
)  # fmt: skip
def test_a_hostile_node_mid_run_stops_the_machine(tmp_path, mode, realtime, reason, seen):
    fake = start_fake_inverter(tmp_path / "drive", mold="plate", lockstep=not realtime)
    # in real time it waits in recv: a polling process would take a core from the loop
    hostile = _hostile(mode, fake.channel, wait="block" if realtime else "poll")
    safety = None
    if realtime:
        safety = str(tmp_path / "tolerant.yaml")
        Path(safety).write_text(TOLERANT)
    try:
        r = run_gateway(
            fake, tmp_path / "run", scenario="form-injection", realtime=realtime, safety=safety
        )
    finally:
        _stop(hostile)
    r.expect(3, stop_reason=reason)
    foreign = [int(e["cycle"]) for e in r.events if e["kind"] == "foreign"]
    assert foreign[0] >= AFTER - 2, r.describe()  # the hostile node acts after AFTER SYNCs
    # the gateway stops in the cycle it sees the third foreign frame (max_foreign_frames);
    # how far apart the hostile node's frames come is its own process's lag
    assert r.stop_cycle == foreign[2], r.describe()
    detail = r.metrics["safety"]["stop_detail"]
    assert seen in detail, detail  # names the id and what it was
    assert any(e["kind"] == f"trip:{reason}" for e in r.events)
    truth = _true_pressure_bar(fake.record)
    p_max_bar = load_machine("default").hydraulics.p_h_max / 1e5
    assert max(truth.values()) < p_max_bar  # the plant's own truth
    if mode in ("tpdo", "ahead"):  # the forged +8 bar reached the controller at most in
        # the cycles that won the race, each of them one of the three foreign counts
        p = r.cycles["p_h_bar"]
        fresh = r.cycles["fresh"] > 0.5
        forged = [
            k for k in range(len(p))
            if fresh[k] and k + 1 in truth and abs(p[k] - truth[k + 1]) > 4.0
        ]  # fmt: skip
        assert len(forged) <= 3, (forged, r.describe())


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
    # the first one long (21 000 cycles): a lockstep form-injection (2761 cycles, ~1 s) could
    # end before the second one has started up and listens (it did, in a CI rehearsal)
    first = subprocess.Popen(
        [sys.executable, "-m", "immhil.cli", "-q", "run", "--bus", "local", "--channel",
         fake.channel, "--scenario", long_scenario(tmp_path), "--lockstep", "--out",
         str(out1)],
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
    assert m["cycles"] > 20000  # the long cycle ran to its end, not cut
