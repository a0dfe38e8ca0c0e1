"""``immhil report`` on every kind of run directory, and ``immhil compare``'s files.

A report must say what happened: a one-line verdict in ``report.md`` and as the console's last
line, ``PARTIAL`` for a cut record, ``NO CYCLE`` for a run that stopped before its first
cycle, no packing metrics for a run that never reached packing, and the run's mode, deadline
misses, held cycles, receive latency, events and trips. Records are synthetic (fast); the
assertions are on files and text, never on pixels.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from immhil.config import load_machine, load_scenario
from immhil.errors import ConfigError
from immhil.experiments.report import build_report, console_lines, with_plant_truth
from immhil.record.cycles import write_cycles
from immhil.record.plots import _glossary, _shared_references, run_mode, run_title
from immhil.record.run import ReferenceColumns, RunRecord
from immhil.record.schema import GATEWAY_COLUMNS, REFERENCE_COLUMNS
from immhil.units import BAR, MM, RPM

MACHINE = load_machine("default")
SCENARIO = load_scenario("form-injection")
T_S = MACHINE.drive.T_s
CYCLE = tuple(c for c in GATEWAY_COLUMNS if c not in REFERENCE_COLUMNS)


def _record(n: int, *, pack_from: int | None = 60, slack_us: float = 0.0, held=()) -> dict:
    """A gateway record of ``n`` cycles, filling then (from ``pack_from``) packing."""
    rec = RunRecord(CYCLE, max(n, 1), ReferenceColumns.of(SCENARIO, T_S))
    for k in range(n):
        pack = pack_from is not None and k >= pack_from
        values = {
            "phase": 1.0 if pack else 0.0, "x_s": SCENARIO.x_start - k * 5e-5,
            "p_h": (20 + 0.2 * k) * BAR, "n_p": -10 * k * RPM, "tau_el": -0.5 * k,
            "p_h_hat": math.nan, "q_no_hat": 1e-6 * k, "c_no_hat": 2.0, "n_p_d": -10 * k * RPM,
            "iterations": 3.0, "solve_us": 20.0, "t_pack": (k - pack_from) * T_S if pack else 0.0,
            "slack_us": slack_us, "rx_latency_us": 100.0 + k, "fresh": 0.0 if k in held else 1.0,
        }  # fmt: skip
        rec.row(k, tuple(values[c] for c in CYCLE))
    return rec.columns()


def _run_dir(tmp_path, name: str, n: int, **kw):
    d = tmp_path / name
    d.mkdir()
    write_cycles(d / "cycles.csv", _record(n, **kw))
    (d / "frames.log").write_text("")
    return d


def _metrics_json(d, **kw) -> None:
    m = {
        "controller": "mpc", "scenario": "form-injection", "mold": "plate", "cycles": 100,
        "completed": True, "stop_reason": None, "deadline_misses": 0, "mode": "lockstep",
        "bus_errors": 0, "setpoints_sha256": "ab" * 32,
        "safety": {"stop_reason": None, "stop_cycle": None, "stop_detail": None,
                   "held_cycles": 0, "rejected": {"missing": 0, "stale": 0}},
    }  # fmt: skip
    safety = kw.pop("safety", {})
    m.update(kw)
    m["safety"].update(safety)
    (d / "metrics.json").write_text(json.dumps(m))


def test_empty_run_directory_gives_a_no_cycle_report(tmp_path):
    d = tmp_path / "empty"
    d.mkdir()
    (d / "cycles.csv").write_text("")
    (d / "frames.log").write_text("")  # what `immhil run` leaves when no drive answers
    res = build_report(d, machine=MACHINE)
    assert res["cycles"] == 0 and res["metrics"] is None
    assert res["outcome"] == "no cycle"
    assert res["verdict"].startswith("NO CYCLE") and "frame log is empty" in res["verdict"]
    md = (d / "report.md").read_text()
    assert f"**Verdict: {res['verdict']}**" in md
    assert "packing" not in md.split("## Metrics")[1]  # no metrics of phases that never ran
    assert (d / "report.png").stat().st_size > 0


def test_header_only_record_with_metrics_says_why_it_stopped(tmp_path):
    d = _run_dir(tmp_path, "r", 0)
    _metrics_json(
        d, cycles=0, completed=False, stop_reason="tpdo_loss",
        safety={"stop_reason": "tpdo_loss", "stop_cycle": 0, "stop_detail": "no valid TPDOs"},
    )  # fmt: skip
    res = build_report(d, machine=MACHINE)
    assert res["outcome"] == "no cycle"
    assert "(tpdo_loss: no valid TPDOs)" in res["verdict"]


def test_cut_run_is_partial_and_reports_the_cycles_it_holds(tmp_path):
    d = _run_dir(tmp_path, "cut", 100)
    text = (d / "cycles.csv").read_text()
    (d / "cycles.csv").write_text(text[: len(text) * 2 // 3])  # crash mid-line, no metrics.json
    res = build_report(d, machine=MACHINE)
    assert 60 < res["cycles"] < 100 and res["partial"]
    v = res["verdict"]
    assert v.startswith("PARTIAL: cycles.csv ends in the middle of a line")
    assert "no metrics.json" in v and f"after {res['cycles']} cycles" in v
    md = (d / "report.md").read_text()
    assert "**partial** record" in md and "| packing | duration |" in md
    assert (d / "report.png").stat().st_size > 0


def test_record_shorter_than_its_metrics_is_partial(tmp_path):
    d = _run_dir(tmp_path, "short", 80)
    _metrics_json(d, cycles=120)
    res = build_report(d, machine=MACHINE)
    assert res["partial"] and "holds 80 of the run's 120 cycles" in res["verdict"]
    assert not res["verdict"].startswith("COMPLETE")


def test_run_that_never_reached_packing_shows_no_packing_metrics(tmp_path):
    d = _run_dir(tmp_path, "stop", 50, pack_from=None, held=(44, 45, 46))
    _metrics_json(
        d, cycles=50, completed=False, stop_reason="tpdo_loss",
        safety={"stop_reason": "tpdo_loss", "stop_cycle": 48, "held_cycles": 3,
                "stop_detail": "11 cycles without TPDOs", "rejected": {"missing": 3}},
    )  # fmt: skip
    (d / "events.csv").write_text(
        "cycle,kind,detail\r\n44,missing,no 0x181\r\n45,missing,no 0x181\r\n"
        "48,trip:tpdo_loss,11 cycles without TPDOs\r\n"
    )
    res = build_report(d, machine=MACHINE)
    assert res["outcome"] == "safe stop" and "pack" not in res["metrics"]
    assert res["verdict"] == (
        "SAFE STOP in cycle 48 (filling): tpdo_loss, 11 cycles without TPDOs; "
        "packing never reached: no packing metrics"
    )
    md = (d / "report.md").read_text()
    assert "| packing | never reached | no packing metrics |" in md
    assert "mean abs(p_h - p_h^d)" not in md and "0.000 bar" not in md
    assert "| trip:tpdo_loss | 1 | 48 | 48 |" in md and "| missing | 2 | 44 | 45 |" in md
    assert "| held cycles | 3 (600.0 per 10^4 cycles) |" in md
    assert "| rejected frames | missing 3 |" in md
    lines = console_lines(res)
    assert "  packing  never reached: no packing metrics" in lines
    assert not any(line.lstrip().startswith("packing  0.000") for line in lines)


def test_report_shows_mode_misses_held_cycles_and_latency(tmp_path):
    d = _run_dir(tmp_path, "rt", 200, slack_us=300.0, held=(10, 11))
    _metrics_json(
        d, cycles=200, mode="real-time", deadline_misses=4, safety={"held_cycles": 2}
    )  # fmt: skip
    res = build_report(d, machine=MACHINE)
    q = res["quality"]
    assert q["mode"] == "real-time HIL" and q["deadline_misses_per_1e4"] == pytest.approx(200.0)
    p99 = np.percentile(100.0 + np.arange(200), 99)  # rx_latency_us of the record
    assert q["rx_latency_p99_us"] == pytest.approx(p99)
    md = (d / "report.md").read_text()
    assert "| mode | real-time HIL |" in md
    assert "| deadline misses | 4 (200.0 per 10^4 cycles) |" in md
    assert "| held cycles | 2 (100.0 per 10^4 cycles) |" in md
    assert f"p99 {p99:.0f} us" in md and "setpoints_sha256" in md
    assert res["verdict"].startswith("COMPLETE") and res["outcome"] == "complete"
    assert res["title"] == "form-injection / plate, MPC, real-time HIL"
    assert (
        f"  real-time HIL: deadline misses 4 (200.0 per 10^4 cycles), held cycles 2 "
        f"(100.0 per 10^4 cycles), receive latency p99 {p99:.0f} us" in console_lines(res)
    )


def test_the_console_names_a_lockstep_run_lockstep(tmp_path):
    """``real time: deadline misses 0 ..., receive latency p99 15704 us`` for a lockstep run:
    the mode as it ran, and no receive latency (lockstep waits for every frame)."""
    d = _run_dir(tmp_path, "ls", 100)
    _metrics_json(d, cycles=100, mode="lockstep", mold=None, safety={"held_cycles": 0})
    res = build_report(d, machine=MACHINE)
    assert res["title"].startswith("form-injection (mold: the plant's, not known to the gateway)")
    lines = console_lines(res)
    quality = [ln for ln in lines if "deadline misses" in ln]
    assert quality == ["  lockstep HIL: deadline misses 0 (0.0 per 10^4 cycles), held cycles 0 "
                       "(0.0 per 10^4 cycles)"]  # fmt: skip


def test_without_metrics_the_record_gives_mode_and_held_cycles(tmp_path):
    d = _run_dir(tmp_path, "bare", 100, slack_us=-5.0, held=(3,))
    res = build_report(d, machine=MACHINE)
    q = res["quality"]
    assert q["mode"] == "real-time HIL"
    assert q["held_cycles"] == 1 and q["deadline_misses"] == 101  # slack < 0 every cycle + held


def test_cli_report_on_an_empty_run_prints_the_verdict_last(tmp_path):
    d = tmp_path / "run"
    d.mkdir()
    (d / "cycles.csv").write_text("")
    (d / "frames.log").write_text("")
    p = subprocess.run(
        [sys.executable, "-m", "immhil.cli", "report", str(d)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "Traceback" not in p.stderr
    assert p.stdout.strip().splitlines()[-1].startswith("verdict: NO CYCLE")


def test_not_a_run_and_an_empty_frame_log_are_errors(tmp_path):
    with pytest.raises(ConfigError, match="not a run directory"):
        build_report(tmp_path, machine=MACHINE)
    log = tmp_path / "bus.log"
    log.write_text("")
    with pytest.raises(ConfigError, match="no complete cycle"):
        build_report(log, machine=MACHINE)


def _plant_csv(path, cols: dict, offset_mm: float = 0.0) -> None:
    head = "cycle,k,t_s,sync_counter,statusword,x_s_mm,v_s_mm_s,p_ac_bar,p_h_bar,n_p_rpm,"
    head += "q_no_cm3_s,tau_el_Nm,n_active_rpm,latched,n_latched_rpm,setpoint_counter"
    rows = [head, "0,0,0.0,0,4663,0,0,0,0,0,0,0,0,0,,"]  # a fault-reaction row: skipped
    for k in range(cols["t"].size):
        x = cols["x_s"][k] / MM + offset_mm
        rows.append(f"0,{k + 1},{(k + 1) * T_S},{k + 1},4663,{x},{-k},1,{k},2,{0.5 * k},0,0,0,,")
    path.write_text("\n".join(rows) + "\n")


def test_plant_truth_of_the_fake_inverter_is_aligned_to_the_cycles(tmp_path):
    cols = _record(30)
    _plant_csv(tmp_path / "plant.csv", cols)
    out = with_plant_truth(cols, tmp_path / "plant.csv")
    np.testing.assert_allclose(out["v_s_true"], -np.arange(30) * MM)  # row k+1 -> cycle k
    np.testing.assert_allclose(out["p_h_true"], np.arange(30) * BAR)
    np.testing.assert_allclose(out["x_s_true"], cols["x_s"])
    assert run_mode(out) == "lockstep HIL"  # still the gateway's record
    _plant_csv(tmp_path / "other.csv", cols, offset_mm=3.0)  # another run's record
    assert "v_s_true" not in with_plant_truth(cols, tmp_path / "other.csv")


def test_report_of_a_demo_directory_uses_plant_csv(tmp_path):
    d = _run_dir(tmp_path, "demo", 40)
    _metrics_json(d, cycles=40)
    _plant_csv(d / "plant.csv", _record(40))
    res = build_report(d, machine=MACHINE)
    assert res["outcome"] == "complete" and (d / "report.png").stat().st_size > 0
    assert res["plant_truth"] == "plant.csv"
    (d / "plant.csv").unlink()
    assert build_report(d, machine=MACHINE)["plant_truth"] is None


def test_titles_and_legends_name_what_ran():
    assert run_title("form-injection", "plate", "soa", "simulation") == (
        "form-injection / plate, SOA baseline, simulation"
    )
    assert run_title(None, None, None) == (
        "scenario not recorded (mold not recorded), controller not recorded"
    )
    # immhil run: the gateway never knows the plant's mold ("mold not recorded" every time)
    assert run_title("form-injection", None, "mpc", "lockstep HIL") == (
        "form-injection (mold: the plant's, not known to the gateway), MPC, lockstep HIL"
    )
    assert any("state of the art" in g for g in _glossary("SOA: molds", ["a / b"]))
    assert _glossary("form injection", ["x / plate"]) == []
    a, b = _record(80), _record(80, pack_from=70)
    assert _shared_references([("a", a), ("b", b)])
    c = dict(b, p_limit=b["p_limit"] - 5 * BAR)
    assert not _shared_references([("a", a), ("c", c)])


def test_compare_writes_metrics_json(tmp_path, capsys):
    from immhil.cli import main

    out = tmp_path / "cmp"
    status = main(
        ["--quiet", "compare", "--scenario", "melt-cushion-stiff", "--out", str(out), "--json"]
    )
    assert status == 0
    printed = json.loads(capsys.readouterr().out)
    m = json.loads((out / "metrics.json").read_text())
    assert m["controllers"] == ["mpc", "soa"] and m["scenario"] == "melt-cushion-stiff"
    for c, row in zip(("mpc", "soa"), printed["runs"], strict=True):
        assert m["runs"][c]["pack"]["mean_abs_p_error_bar"] == row["pack.mean_abs_p_error_bar"]
    assert {p.name for p in out.iterdir()} == {
        ".immhil-run", "compare.png", "cycles-mpc.csv", "cycles-soa.csv", "metrics.json",
    }  # fmt: skip
    assert str(out / "metrics.json") in printed["files"]
    with pytest.raises(ConfigError, match="the output of immhil compare"):
        build_report(out, machine=MACHINE)


def test_held_cycles_are_no_velocity_spikes_in_the_plots(tmp_path):
    """A held position (the last valid one repeated) and the jump after it, differenced,
    drew spikes (down to about -105 mm/s in real-time runs) that looked real: the plots
    interpolate over held cycles as the metrics do, and mark them."""
    from immhil.record.metrics import screw_velocity
    from immhil.record.plots import _received_velocity, plot_run

    cols = _record(80, held=(30, 31, 32, 33))
    cols["x_s"][30:34] = cols["x_s"][29]  # what the gateway holds
    raw = screw_velocity(cols["x_s"], T_S)
    assert raw.min() < -80e-3  # the spike: the 50 mm/s screw seen at 100 mm/s
    v = _received_velocity(cols, T_S)
    assert v[2:-2] == pytest.approx(-50e-3)  # 5e-5 m per cycle, held cycles included
    out = plot_run(cols, MACHINE, "held", tmp_path / "held.png")
    assert out.stat().st_size > 0
