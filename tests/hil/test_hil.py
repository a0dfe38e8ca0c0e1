"""HIL over the bus: the gateway against the fake-inverter process.

The identity test is the contract of docs/design.md section 1: a lockstep HIL run over the socket
transport gives the same setpoint frames (``setpoints_sha256``) and the same metrics as the
offline simulation of the same scenario. The same over vcan0 where the kernel has it.
"""

from __future__ import annotations

import json
from pathlib import Path

import can
import cantools
import pytest
from hilspy import long_scenario, placement_of

from immhil.bus.busconfig import load_bus, vcan_available
from immhil.bus.eds import default_devices_dir
from immhil.bus.target import Target
from immhil.commissioning.checks import drive_command
from immhil.config import SafetyParams, load_machine, load_mold, load_scenario
from immhil.control.factory import build_controller
from immhil.experiments.sim import simulate
from immhil.gateway.hil import run_hil
from immhil.gateway.loop import LoopOptions
from immhil.gateway.session import Session
from immhil.testing.hil import FakeInverterHandle, start_fake_inverter

RELAXED = SafetyParams(max_missing=100_000, max_missing_rate=1.0, max_overruns=100_000)
SCENARIO = "melt-cushion-stiff"  # short (2.5 s of cycle time); uses filling and packing
MOLD = load_scenario(SCENARIO).mold


def _sim_metrics(seed: int) -> dict:
    machine = load_machine("default")
    sc = load_scenario(SCENARIO)
    return simulate(
        machine, load_mold(sc.mold), sc, build_controller("mpc", machine, sc), seed=seed
    ).metrics


def _hil(fake: FakeInverterHandle, out_dir, lockstep: bool = True) -> dict:
    """One HIL cycle against ``fake`` (started with the same ``lockstep``: lockstep is
    virtual time, a loaded CI machine may pause longer than the drive's default SYNC watchdog
    of 100 ms between two SYNCs, so lockstep fake inverters relax it), which is stopped after
    it. Real time runs with the TPDO supervision relaxed: they check the behaviour of the
    real-time path, and a shared 2-core CI box can starve the fake inverter for more than the
    10 cycles after which the default supervision stops the machine (tests/hil/test_faults.py
    tests that stop)."""
    machine = load_machine("default")
    sc = load_scenario(SCENARIO)
    try:
        session = Session(
            Target(load_bus(fake.bus), channel=fake.channel), machine, log_dir=out_dir,
            check_alive=fake.process.check_alive,
        )  # fmt: skip
        options = LoopOptions(
            lockstep=lockstep, safety=None if lockstep else RELAXED,
            placement=placement_of(lockstep),
        )  # fmt: skip
        return run_hil(session, sc, build_controller("mpc", machine, sc), options)
    finally:
        fake.stop()


def _same_metrics(hil: dict, sim: dict) -> None:
    assert hil["setpoints_sha256"] == sim["setpoints_sha256"]
    assert hil["cycles"] == sim["cycles"]
    for part in ("fill", "pack", "extra"):
        assert hil[part] == sim[part], part


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("hil")
    fake = start_fake_inverter(tmp_path_factory.mktemp("fake-inverter"), mold=MOLD, seed=3)
    return _hil(fake, out), out


def test_lockstep_hil_equals_offline_simulation(lockstep_run):
    hil, _ = lockstep_run
    assert hil["completed"]
    assert hil["deadline_misses"] == 0
    _same_metrics(hil, _sim_metrics(seed=3))


def test_frame_log_counts_and_decodes(lockstep_run):
    hil, out = lockstep_run
    frames = list(can.LogReader(str(out / "frames.log")))
    db = cantools.database.load_file(str(default_devices_dir() / "immhil.dbc"))
    by_id: dict[int, int] = {}
    for f in frames:
        by_id[f.arbitration_id] = by_id.get(f.arbitration_id, 0) + 1
    n = hil["cycles"]
    assert by_id[0x080] >= n and by_id[0x201] >= n  # SYNC and RPDO of every cycle (+ ramp)
    assert by_id[0x181] >= n and by_id[0x281] >= n and by_id[0x182] >= n
    assert len(frames) >= hil["frames_sent"] + hil["frames_received"]
    for f in frames[:200]:
        if f.arbitration_id in (0x181, 0x281, 0x182, 0x201):
            db.decode_message(f.arbitration_id, f.data)  # decodable with the DBC
    rows = (out / "cycles.csv").read_text().splitlines()
    assert len(rows) == n + 1


@pytest.mark.skipif(
    not vcan_available(),
    reason="no SocketCAN vcan0 interface on this host "
    "(the same test runs over the socket transport above)",
)
def test_lockstep_hil_over_vcan_equals_offline_simulation(fake_inverter, tmp_path):
    hil = _hil(fake_inverter(bus="vcan", mold=MOLD, seed=4), tmp_path / "run")
    _same_metrics(hil, _sim_metrics(seed=4))


@pytest.mark.realtime
def test_short_realtime_run_completes_and_shuts_down(fake_inverter, tmp_path_factory):
    """Real-time mode: bring-up, cycles, logs, drive disabled; checks behaviour, not timing."""
    out = tmp_path_factory.mktemp("rt")
    fake = fake_inverter(mold=MOLD, seed=5, lockstep=False, record=False)  # no CSV per SYNC
    hil = _hil(fake, out, lockstep=False)
    assert hil["completed"]
    assert hil["mode"] == "real-time"
    assert hil["cycles"] > 2000
    assert (out / "frames.log").stat().st_size > 0
    assert len((out / "cycles.csv").read_text().splitlines()) == hil["cycles"] + 1
    assert hil["fill"]["max_p_overshoot_bar"] < 5.0  # it controlled the machine


def test_sigterm_mid_cycle_leaves_complete_logs_and_a_disabled_drive(
    fake_inverter, tmp_path_factory
):
    """``immhil run`` stopped by SIGTERM: controlled stop, logs flushed and readable."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path_factory.mktemp("term")
    chan = fake_inverter(seed=0).channel
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "immhil.cli",
            "run",
            "--bus",
            "local",
            "--channel",
            chan,
            "--scenario",
            long_scenario(tmp_path_factory.mktemp("sc")),  # lockstep outruns cycles.csv
            "--lockstep",
            "--out",
            str(out),
            "--json",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    csv_path = out / "cycles.csv"
    t_end = time.monotonic() + 120
    while time.monotonic() < t_end:  # wait until the cycle is well under way
        if csv_path.exists() and len(csv_path.read_text().splitlines()) > 300:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=60)
    state = drive_command(Target(load_bus("local"), channel=chan), "state")["state"]
    assert proc.returncode == 143, stderr[-2000:]  # 128 + SIGTERM: interrupted
    assert state == "ready to switch on"  # ramped down, then disabled: power stage off
    events = (out / "events.csv").read_text()
    assert "stop:signal" in events
    m = json.loads(stdout)
    assert not m["completed"] and 300 < m["cycles"] < 20000  # stopped mid-cycle
    assert m["stop_reason"] == "signal"
    rows = csv_path.read_text().splitlines()
    assert len(rows) == m["cycles"] + 1  # every cycle of the run is in the CSV
    frames = list(can.LogReader(str(out / "frames.log")))
    assert sum(1 for f in frames if f.arbitration_id == 0x080) >= m["cycles"]
    rpdos = [f for f in frames if f.arbitration_id == 0x201]
    assert len(rpdos) >= m["cycles"]
    assert (out / "metrics.json").exists()


def test_report_regenerates_from_the_run_and_from_the_plain_frame_log(lockstep_run, tmp_path):
    from immhil.experiments.report import build_report

    hil, out = lockstep_run
    machine = load_machine("default")
    sc = load_scenario(SCENARIO)
    a = build_report(out, tmp_path / "a", machine=machine)
    b = build_report(out / "frames.log", tmp_path / "b", machine=machine, scenario=sc)
    for r in (a, b):
        assert (tmp_path / Path(r["files"][0]).parent.name / "report.png").exists()
        for part in ("fill", "pack"):
            assert r["metrics"][part] == pytest.approx(hil[part], rel=1e-9, abs=1e-9), part
    # a crash cuts the CSV mid-line: the report reads what is there
    cut = tmp_path / "cut"
    cut.mkdir()
    text = (out / "cycles.csv").read_text()
    (cut / "cycles.csv").write_text(text[: len(text) // 2])
    c = build_report(cut, machine=machine)
    assert 0 < c["cycles"] < hil["cycles"]


# processes on the bus: deselect with -m "not slow" for a quick run (README)
pytestmark = pytest.mark.slow
