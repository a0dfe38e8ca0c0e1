"""Fault injection end to end: one test per fault class over the socket transport.

Each test starts the fake-inverter process with a seeded fault plan (``--faults``), runs the
gateway as a user does (``immhil run --lockstep``, a subprocess), and checks the injected
fault (the fake inverter's fault log), the gateway's reaction and the cycle it came in, the
exit status, the final CiA 402 state of the drive (read by SDO afterwards) and what the logs
(``events.csv``, ``cycles.csv``, ``metrics.json``) record. Lockstep makes the cycle numbers
deterministic; the fault windows are in cycle time (cycle k starts at k ms).
"""

from __future__ import annotations

import csv
import json
import math
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import can
import pytest
import yaml
from hilspy import Wrapped, placement_of

from immhil.bus.busconfig import load_bus
from immhil.bus.cia402 import DriveState
from immhil.bus.codec import FrameCodec
from immhil.bus.target import Target
from immhil.commissioning.checks import drive_command
from immhil.config import SafetyParams, load_machine, load_mold, load_scenario, resolve_config
from immhil.control.factory import build_controller
from immhil.experiments.sim import simulate
from immhil.gateway.hil import run_hil
from immhil.gateway.loop import LoopOptions
from immhil.gateway.session import Session
from immhil.testing.hil import FakeInverterHandle

SCENARIO = "form-injection"  # fill (~0.7 s, pump at up to 2000 rpm) and 1.5 s of packing
EXIT_SAFE_STOP = 3


def _drive_state(chan: str) -> DriveState:
    """The drive's CiA 402 state by SDO, as ``immhil drive state`` reads it after a run."""
    res = drive_command(Target(load_bus("local"), channel=chan), "state", timeout=0.3)
    return DriveState(res["state"])


def _run(
    fake_inverter: Callable[..., FakeInverterHandle],
    tmp: Path,
    faults: list[dict] | None,
    *,
    safety: dict | None = None,
    scenario: str | Path = SCENARIO,
    record: bool = False,
):
    """Fake inverter (the ``fake_inverter`` fixture's) with ``faults``, then ``immhil run
    --lockstep``; returns a result dict (``truth``: the fake inverter's record of the true
    plant, with ``record``)."""
    tmp.mkdir(parents=True, exist_ok=True)
    out = tmp / "run"
    plan = None
    if faults is not None:
        plan = tmp / "plan.yaml"
        plan.write_text(yaml.safe_dump({"name": "test", "seed": 3, "faults": faults}))
    # no record unless asked: in lockstep its CSV row per SYNC is on every cycle's path
    fake = fake_inverter(faults=None if plan is None else str(plan), seed=0, record=record)
    chan = fake.channel
    cmd = [
        sys.executable, "-m", "immhil.cli", "--quiet", "run", "--bus", "local",
        "--channel", chan, "--scenario", str(scenario), "--lockstep", "--out", str(out), "--json",
    ]  # fmt: skip
    if safety is not None:
        sp = tmp / "safety.yaml"
        sp.write_text(yaml.safe_dump({"name": "test", **safety}))
        cmd += ["--safety", str(sp)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    state = _drive_state(chan) if fake.alive else None
    fake_status = fake.stop()  # stopped here: one its plan killed ("die") fails no teardown
    assert r.stdout, r.stderr[-3000:]
    m = json.loads(r.stdout)
    events = list(csv.DictReader((out / "events.csv").open()))
    fault_log = fake.fault_log
    injected = (
        list(csv.DictReader(fault_log.open()))
        if fault_log is not None and fault_log.exists()
        else []
    )
    rows = list(csv.DictReader((out / "cycles.csv").open()))
    truth = list(csv.DictReader(fake.record.open())) if record and fake.record else []
    return {
        "truth": truth,
        "status": r.returncode, "stderr": r.stderr, "metrics": m, "safety": m["safety"],
        "events": events, "injected": injected, "rows": rows, "state": state,
        "fake_status": fake_status, "out": out,
    }  # fmt: skip


def _trip(res: dict, reason: str, start_cycle: int, within: int) -> int:
    """The run ended with a safe stop for ``reason`` within ``within`` cycles of the fault."""
    sv = res["safety"]
    assert sv["stop_reason"] == reason, (sv, res["stderr"][-2000:])
    assert res["status"] == EXIT_SAFE_STOP
    assert not res["metrics"]["completed"]
    k = sv["stop_cycle"]
    assert start_cycle <= k <= start_cycle + within, k
    trips = [e for e in res["events"] if e["kind"] == f"trip:{reason}"]
    assert len(trips) == 1 and int(trips[0]["cycle"]) == k
    assert f"SAFE STOP in cycle {k}: {reason}" in res["stderr"]
    # the quick stop went out: RPDOs with controlword 'quick stop' (0x0002) and target 0
    codec = FrameCodec.from_devices()
    frames = list(can.LogReader(str(res["out"] / "frames.log")))
    stops = [
        codec.decode_setpoint(bytes(f.data)) for f in frames if f.arbitration_id == codec.rpdo_id
    ]
    quick = [s for s in stops if s[1] == 0x0002]
    assert len(quick) >= 100 and all(s[0] == 0.0 for s in quick)
    return k


def _rode_through(res: dict, held: int) -> None:
    """The run completed despite the fault, holding the measurement ``held`` cycles."""
    sv = res["safety"]
    assert sv["stop_reason"] is None, sv
    assert res["status"] == 0, res["stderr"][-2000:]
    assert res["metrics"]["completed"]
    assert sv["held_cycles"] == held
    assert sum(1 for r in res["rows"] if float(r["fresh"]) == 0.0) == held
    assert res["state"] is DriveState.READY_TO_SWITCH_ON  # disabled after the cycle


def _clean_sha() -> str:
    machine = load_machine("default")
    sc = load_scenario(SCENARIO)
    ctrl = build_controller("mpc", machine, sc)
    return simulate(machine, load_mold("plate"), sc, ctrl, seed=0).metrics["setpoints_sha256"]


# -- frames lost, late, repeated, damaged ------------------------------------------------------


def test_a_burst_of_lost_sensor_frames_stops_the_machine(fake_inverter, tmp_path):
    res = _run(
        fake_inverter, tmp_path, [{"kind": "tpdo_loss", "frames": "sensor", "start_s": 0.2}]
    )
    assert res["injected"] and int(res["injected"][0]["sync"]) == 200
    # cycles 200..209 are held (max_missing = 10), the 11th trips
    k = _trip(res, "tpdo_loss", 200, 10)
    assert k == 210
    assert res["safety"]["held_cycles"] == 11
    assert res["safety"]["rejected"]["missing"] == 11
    assert res["state"] is DriveState.SWITCH_ON_DISABLED  # quick stop completed (option 2)


def test_a_high_loss_rate_stops_the_machine(fake_inverter, tmp_path):
    # the sensor frames only: with all three lost a lockstep cycle waits the full 2 s timeout
    res = _run(
        fake_inverter,
        tmp_path,
        [{"kind": "tpdo_loss", "frames": "sensor", "rate": 0.45, "start_s": 0.1}],
    )
    k = _trip(res, "tpdo_rate", 100, 100)
    held = res["safety"]["held_cycles"]
    assert held > 30  # more than 30 % of the 100-cycle window, the trip cycle included
    # every held cycle but the tripping one is in cycles.csv (the trip sends no setpoint)
    assert sum(1 for r in res["rows"] if float(r["fresh"]) == 0.0) == held - 1
    assert k > 130
    assert res["state"] is DriveState.SWITCH_ON_DISABLED


def test_single_lost_frames_are_held_and_predicted_over(fake_inverter, tmp_path):
    res = _run(
        fake_inverter,
        tmp_path,
        [{"kind": "tpdo_loss", "frames": "drive2", "rate": 0.05, "start_s": 0.1, "end_s": 0.6}],
    )
    cycles = res["metrics"]["cycles"]  # the plan goes on during the ramp-down SYNCs
    n = len([i for i in res["injected"] if int(i["sync"]) < cycles])
    assert n > 15
    _rode_through(res, held=n)
    assert res["metrics"]["fill"]["max_p_overshoot_bar"] < 5.0  # it still controlled
    # held cycles are interpolated for the metrics: no phantom velocity spikes (clean: 3 mm/s)
    assert res["metrics"]["fill"]["max_v_violation_mm_s"] < 6.0


def test_late_frames_are_rejected_as_stale(fake_inverter, tmp_path):
    res = _run(fake_inverter, tmp_path, [{"kind": "tpdo_late", "start_s": 0.2, "end_s": 0.2045}])
    assert len(res["injected"]) == 5  # cycles 200..204, all three frames each
    _rode_through(res, held=5)
    assert res["safety"]["rejected"]["stale"] == 15
    held = [int(r["k"]) for r in res["rows"] if float(r["fresh"]) == 0.0]
    assert held == [200, 201, 202, 203, 204]


def test_duplicated_frames_are_rejected_and_change_nothing(fake_inverter, tmp_path):
    res = _run(fake_inverter, tmp_path, [{"kind": "duplicate", "start_s": 0.2, "end_s": 0.2095}])
    _rode_through(res, held=0)
    rej = res["safety"]["rejected"]
    # a copy that arrives before the set is complete is a duplicate, one after it is stale
    # in the next cycle: 10 cycles x 3 copies either way
    assert rej["duplicate"] + rej["stale"] == 30 and rej["duplicate"] >= 10
    assert res["metrics"]["setpoints_sha256"] == _clean_sha()  # no effect on the control


def test_stale_frames_are_held(fake_inverter, tmp_path):
    res = _run(
        fake_inverter,
        tmp_path,
        [{"kind": "stale", "frames": "sensor", "start_s": 0.3, "end_s": 0.3035}],
    )
    _rode_through(res, held=4)
    assert res["safety"]["rejected"]["stale"] == 4


def test_corrupted_frames_never_reach_the_controller(fake_inverter, tmp_path):
    res = _run(fake_inverter, tmp_path, [{"kind": "corrupt", "start_s": 0.25, "end_s": 0.2525}])
    _rode_through(res, held=3)
    assert res["safety"]["rejected"]["stale"] == 9  # the XORed echo matches no SYNC


def test_wrong_dlc_is_rejected(fake_inverter, tmp_path):
    res = _run(
        fake_inverter,
        tmp_path,
        [{"kind": "wrong_dlc", "frames": "sensor", "dlc": 5, "start_s": 0.2, "end_s": 0.2015}],
    )
    _rode_through(res, held=2)
    assert res["safety"]["rejected"]["wrong_dlc"] == 2
    assert [e["kind"] for e in res["events"]].count("wrong_dlc") == 2


# -- sensor values -------------------------------------------------------------------------------


def test_a_stuck_position_sensor_stops_the_machine(fake_inverter, tmp_path):
    res = _run(
        fake_inverter, tmp_path, [{"kind": "sensor_stuck", "signal": "position", "start_s": 0.1}]
    )
    _trip(res, "stuck_sensor", 100, 60)  # 50 cycles unchanged while the pump turns
    assert res["state"] is DriveState.SWITCH_ON_DISABLED


def test_out_of_range_values_are_rejected_then_stop(fake_inverter, tmp_path):
    # 600 bar: the transducer saturates at 400 bar and sets its overrange bit
    short = _run(
        fake_inverter,
        tmp_path / "a",
        [{"kind": "sensor_out_of_range", "signal": "pressure", "start_s": 0.2, "end_s": 0.2025}],
    )
    _rode_through(short, held=3)
    assert short["safety"]["rejected"]["sensor_error"] == 3
    # 200 mm: inside what the frame can carry, outside the encoder's -5..155 mm, no status bit
    long = _run(
        fake_inverter,
        tmp_path / "b",
        [{"kind": "sensor_out_of_range", "signal": "position", "value": 200.0, "start_s": 0.2}],
    )
    _trip(long, "tpdo_loss", 200, 10)
    assert long["safety"]["rejected"]["out_of_range"] == 11
    assert "out_of_range" in long["safety"]["stop_detail"]


def test_a_sensor_error_status_stops_the_machine(fake_inverter, tmp_path):
    res = _run(
        fake_inverter, tmp_path, [{"kind": "sensor_error", "signal": "pressure", "start_s": 0.15}]
    )
    _trip(res, "tpdo_loss", 150, 10)
    assert "sensor_error" in res["safety"]["stop_detail"]
    assert res["safety"]["rejected"]["sensor_error"] == 11


def test_pressure_above_the_trip_limit_stops_the_machine(fake_inverter, tmp_path):
    # no fault injected: the form-injection cycle reaches its 55 bar limit, the trip is at 40
    res = _run(fake_inverter, tmp_path, None, safety={"p_trip_bar": 40.0})
    k = _trip(res, "pressure_trip", 1, 2000)
    p = [float(r["p_h_bar"]) for r in res["rows"]]
    assert len(p) == k and max(p) <= 40.0  # the first cycle above the limit trips
    p_trip = float(res["safety"]["stop_detail"].split()[1])
    assert 40.0 < p_trip < 45.0
    assert res["state"] is DriveState.SWITCH_ON_DISABLED


def test_a_pressure_rise_while_blind_trips_on_the_prediction(fake_inverter, tmp_path):
    """Blind is not safe (issue 26): every sensor frame is lost from 70 ms on, during the
    pressure rise (25 bar then; the true pressure crosses 40 bar near 100 ms), and the
    supervision tolerates the loss (``max_missing`` 100000). The held measurement stays at
    25 bar; the worst-case prediction (the pump's flow into a blocked screw) trips within a
    few held cycles, before the true pressure (the fake inverter's record) reaches the trip."""
    lost = [{"kind": "tpdo_loss", "frames": "sensor", "rate": 1.0, "burst": 1000,
             "start_s": 0.07, "end_s": 0.071}]  # fmt: skip
    tolerant = {"p_trip_bar": 40.0, "max_missing": 100000, "max_missing_rate": 1.0}
    res = _run(fake_inverter, tmp_path, lost, safety=tolerant, record=True)
    _trip(res, "pressure_trip", 70, 10)
    detail = res["safety"]["stop_detail"]
    assert "worst-case p_h" in detail and "while the measurement is held" in detail, detail
    held = [float(r["p_h_bar"]) for r in res["rows"][70:]]
    assert max(held) < 30.0  # what the frames showed
    true_p = [float(r["p_h_bar"]) for r in res["truth"] if r["event"] == "sync"]
    assert max(true_p) < 40.0, max(true_p)  # the plant's own truth, the stop included


def test_a_position_outside_the_stroke_stops_the_machine(fake_inverter, tmp_path):
    res = _run(
        fake_inverter,
        tmp_path,
        [{"kind": "sensor_out_of_range", "signal": "position", "value": 152.0, "start_s": 0.2}],
        safety={"max_dx_mm": 100.0},  # let the jump through to the stroke check
    )
    assert _trip(res, "stroke", 200, 0) == 200


# -- the drive and the fake-inverter process -----------------------------------------------------


def test_an_inverter_fault_with_emcy_stops_the_gateway(fake_inverter, tmp_path):
    res = _run(
        fake_inverter, tmp_path, [{"kind": "inverter_fault", "emcy_code": 0x2310, "start_s": 0.3}]
    )
    k = _trip(res, "emcy", 300, 1)
    assert "0x2310" in res["safety"]["stop_detail"]
    assert k == 301  # the EMCY follows the TPDOs of SYNC 300
    assert res["state"] is DriveState.FAULT


def test_the_fake_inverter_dying_mid_cycle_stops_the_gateway(fake_inverter, tmp_path):
    res = _run(fake_inverter, tmp_path, [{"kind": "die", "start_s": 0.4}])
    assert res["fake_status"] == -9  # SIGKILL
    _trip(res, "heartbeat_loss", 400, 1)  # the first cycle without TPDOs waits 2 s, then
    assert res["injected"][0]["kind"] == "die"  # the fault log survived the SIGKILL


def test_heartbeat_loss_stops_the_gateway(fake_inverter, tmp_path):
    """The heartbeat is wall-clock time, the lockstep cycle virtual time: the gateway trips
    when the drive's heartbeat has been silent for the lockstep heartbeat timeout (1 s of
    wall time, however many cycles that is), so the scenario packs long enough (8 s of cycle
    time) for any lockstep speed to reach the trip, and the silence is checked, not a cycle."""
    sc = yaml.safe_load(resolve_config("scenarios", SCENARIO).read_text())
    sc["packing_profile"] = [[0.0, 30.0], [8.0, 30.0]]
    long_scenario = tmp_path / "long-packing.yaml"
    long_scenario.write_text(yaml.safe_dump(sc))
    res = _run(
        fake_inverter,
        tmp_path,
        [{"kind": "heartbeat_loss", "start_s": 0.3}],
        scenario=long_scenario,
    )
    _trip(res, "heartbeat_loss", 300, 9000)
    (trip,) = [e for e in res["events"] if e["kind"] == "trip:heartbeat_loss"]
    silent_ms = float(re.search(r"for (\d+) ms", trip["detail"]).group(1))
    assert 1000 <= silent_ms < 2000, trip  # the lockstep heartbeat timeout, 1 s
    assert res["state"] is DriveState.SWITCH_ON_DISABLED


# -- the controller ------------------------------------------------------------------------------


class _Faulty(Wrapped):
    """Wraps the MPC: from cycle ``k_bad`` it returns ``value`` or sleeps ``sleep_s``."""

    def __init__(self, inner, k_bad: int, value: float | None = None, sleep_s: float = 0.0):
        super().__init__(inner, name="faulty")
        self.k_bad = k_bad
        self.value = value
        self.sleep_s = sleep_s
        self.k = 0

    def step(self, m) -> float:
        import time

        n = self.inner.step(m)
        self.k = m.k
        if m.k < self.k_bad:
            return n
        if self.sleep_s:
            time.sleep(self.sleep_s)
            return n
        return self.value


def _run_inproc(fake_inverter, tmp_path, controller, *, lockstep: bool, safety=None):
    machine = load_machine("default")
    sc = load_scenario(SCENARIO)
    # the relaxed SYNC watchdog in real time too: the test is about the controller's faults;
    # no record (a CSV row per SYNC is time a real-time fake inverter may not have)
    # (it paces in real time, as a fake inverter started for a real-time run does)
    pace = {} if lockstep else {"pace": None}
    chan = fake_inverter(seed=0, lockstep=True, record=False, **pace).channel
    session = Session(Target(load_bus("local"), channel=chan), machine, log_dir=tmp_path / "run")
    options = LoopOptions(lockstep=lockstep, safety=safety, placement=placement_of(lockstep))
    m = run_hil(session, sc, controller, options)
    state = _drive_state(chan)
    return m, state


def test_non_finite_setpoints_are_never_sent(fake_inverter, tmp_path):
    machine = load_machine("default")
    sc = load_scenario(SCENARIO)
    ctrl = _Faulty(build_controller("mpc", machine, sc), k_bad=300, value=math.nan)
    m, state = _run_inproc(fake_inverter, tmp_path, ctrl, lockstep=True)
    sv = m["safety"]
    assert sv["stop_reason"] == "controller_invalid" and sv["stop_cycle"] == 302
    assert sv["rejected"]["bad_setpoint"] == 3
    codec = FrameCodec.from_devices()
    frames = list(can.LogReader(str(tmp_path / "run" / "frames.log")))
    sp = [codec.decode_setpoint(bytes(f.data)) for f in frames if f.arbitration_id == 0x201]
    assert all(math.isfinite(n) for n, _, _ in sp)
    # cycles 300..302: the last valid setpoint ramped toward 0 by the deceleration limit
    n299, n300, n301 = sp[299][0], sp[300][0], sp[301][0]
    step = abs(machine.drive.dn_min) * machine.drive.T_s
    assert abs(n300) == pytest.approx(max(abs(n299) - step, 0.0), abs=1e-3)
    assert abs(n301) == pytest.approx(max(abs(n300) - step, 0.0), abs=1e-3)
    assert state is DriveState.SWITCH_ON_DISABLED


@pytest.mark.realtime
def test_a_controller_that_overruns_its_deadline_is_stopped(fake_inverter, tmp_path):
    machine = load_machine("default")
    sc = load_scenario(SCENARIO)
    ctrl = _Faulty(build_controller("mpc", machine, sc), k_bad=200, sleep_s=2e-3)
    # real time (overruns need a deadline); the TPDO supervision is relaxed so that a loaded
    # CI machine cannot trip it first, and so is the pressure trip: each late step holds the
    # next cycle's measurement, and the blind worst case (the pump's flow into a blocked
    # screw, about 6 bar per held cycle while filling) would reach 210 bar before 20 overruns
    safety = SafetyParams(max_missing=100_000, max_missing_rate=1.0, p_trip=1000e5)
    m, state = _run_inproc(fake_inverter, tmp_path, ctrl, lockstep=False, safety=safety)
    sv = m["safety"]
    assert sv["stop_reason"] == "controller_overrun"
    assert 200 + 19 <= sv["stop_cycle"] <= 200 + 19 + 5
    assert state is DriveState.SWITCH_ON_DISABLED


# processes on the bus: deselect with -m "not slow" for a quick run (README)
pytestmark = pytest.mark.slow
