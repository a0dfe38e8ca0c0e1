"""``immhil identify``: the fit on synthetic records and the command against the fake inverter.

Tolerances stated (and asserted) for the end-to-end run from ``default-off30`` (every fitted
parameter 30 % off) against the fake inverter running ``default``: ``beta_p``, ``beta_ci``,
``beta_0`` and ``J_p`` within 2 %, the leakage ``c_vol`` (``eta_vol``, the weakest) within 5 %.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from immhil.commissioning import identify as idf
from immhil.config import load_machine, load_mold
from immhil.control.controller import Measurement
from immhil.control.references import Phase
from immhil.errors import ConfigError
from immhil.experiments.sim import simulate
from immhil.units import BAR, MM

TOL = {"beta_p": 0.02, "beta_ci": 0.02, "beta_0": 0.02, "J_p": 0.02, "c_vol": 0.05}


def _value(machine, name: str) -> float:
    p = {q.name: q for q in idf.PARAMETERS}[name]
    return getattr(getattr(machine, p.section), p.attr)


@pytest.fixture(scope="module")
def machines():
    return load_machine("default"), load_machine("default-off30"), load_mold("melt-cushion")


def _record(truth, start, mold, exp, seed):
    ctrl = idf.ScriptedExperiment(exp, truth.drive.T_s)
    res = simulate(start, mold, idf.experiment_scenario(exp, start), ctrl, plant=truth, seed=seed)
    assert ctrl.phase is Phase.DONE and ctrl.aborted is None
    return idf.Record.from_columns(exp, res.columns), res


@pytest.fixture(scope="module")
def synthetic(machines):
    """The three default experiments simulated on the true plant (sensor noise seed 0)."""
    truth, start, mold = machines
    return [_record(truth, start, mold, e, 0)[0] for e in idf.default_experiments(start)]


# --- unit tests ------------------------------------------------------------------------------


def test_script_segments_end_on_pressure_and_time_and_abort_on_travel():
    exp = idf.Experiment(
        "t",
        idf.ExperimentKind.COMPRESSION,
        0.1,
        (idf.Segment(-5.0, 1.0, p_above=40 * BAR), idf.Segment(0.0, 0.003)),
        "",
    )
    c = idf.ScriptedExperiment(exp, 1e-3)
    assert c.step(Measurement(0, 0.1, 10 * BAR, 0.0)) == -5.0
    assert c.step(Measurement(1, 0.1, 39.9 * BAR, 0.0)) == -5.0
    assert c.step(Measurement(2, 0.1, 40.0 * BAR, 0.0)) == 0.0  # pressure ends segment 1
    assert c.phase is Phase.FILL
    assert c.step(Measurement(4, 0.1, 40 * BAR, 0.0)) == 0.0
    assert c.step(Measurement(5, 0.1, 40 * BAR, 0.0)) == 0.0  # 3 ms after k = 2: done
    assert c.phase is Phase.DONE and c.aborted is None
    c2 = idf.ScriptedExperiment(exp, 1e-3)
    assert c2.step(Measurement(0, 0.1 - 25 * MM, 1 * BAR, 0.0)) == 0.0
    assert c2.phase is Phase.DONE and "nozzle closed" in c2.aborted


def test_replay_reproduces_the_plant_of_the_simulation_exactly(machines):
    """The replay's schedule (latch of cycle k-1's setpoint at SYNC k) is the gateway's."""
    truth, start, mold = machines
    exp = idf.default_experiments(start)[2]
    rec, res = _record(truth, start, mold, exp, None)
    sim = idf.replay(truth, mold, rec)
    c = res.columns
    np.testing.assert_allclose(sim[:, 0], c["x_s_true"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(sim[:, 1], c["p_h_true"], rtol=1e-12, atol=1e-6)
    np.testing.assert_allclose(sim[:, 2], c["n_p_true"], rtol=0, atol=1e-9)
    # and the start machine does not reproduce it: the fit has something to do
    off = idf.replay(start, mold, rec)
    assert np.max(np.abs(off[:, 1] - c["p_h_true"])) > 3 * BAR


def test_experiments_are_safe(synthetic, machines):
    truth = machines[0]
    for r in synthetic:
        assert np.max(r.p_h) < 0.4 * truth.hydraulics.p_h_max
        rise = int(np.argmax(r.p_h > 10 * BAR))
        assert rise > 0 and np.min(r.p_h[rise:]) > 3 * BAR  # never near cavitation
        assert np.ptp(r.x_s) < 15 * MM
        assert 0 < np.min(r.x_s) and np.max(r.x_s) < truth.screw.x_max


def test_fit_recovers_the_plant_from_30_percent_off_with_honest_intervals(synthetic, machines):
    truth, start, mold = machines
    fit = idf.fit_parameters(start, mold, synthetic)
    assert fit.success
    for e in fit.estimates:
        true = _value(truth, e.name)
        assert abs(e.start / true - 1) > 0.29  # the start really was off
        assert abs(e.value / true - 1) < TOL[e.name] / 4, e
        # the truth lies inside the stated confidence (4 sigma: no flaky 5 % misses)
        assert abs(e.value - true) < 4 * e.std, e
        assert e.rel_std < 0.01
    # after the fit every channel is at its noise level, before it was far off
    assert all(0.7 < v < 1.3 for v in fit.rms_fit.values()), fit.rms_fit
    assert fit.rms_start["p_h"] > 20


def test_oil_moduli_need_both_positions(synthetic, machines):
    """beta_p and beta_ci are told apart by the x_s dependence of the cylinder oil volume:
    from one screw position they are far less certain than from two."""
    truth, _, mold = machines
    names = ("beta_p", "beta_ci", "beta_0")
    # started at the truth the fit converges at once: this compares the confidence only
    one = idf.fit_parameters(truth, mold, [synthetic[0]], names=names)
    two = idf.fit_parameters(truth, mold, synthetic[:2], names=names)
    for n in ("beta_p", "beta_ci"):
        assert one.estimate(n).rel_std > 3 * two.estimate(n).rel_std, n
    assert abs(one.correlation[0, 1]) > abs(two.correlation[0, 1])


def test_written_machine_yaml_keeps_the_file_and_loads_with_the_new_values(
    synthetic, machines, tmp_path
):
    _, start, mold = machines
    fit = idf.fit_parameters(start, mold, synthetic[2:], names=("J_p",))
    path = idf.write_machine_yaml(start, fit, tmp_path / "m.yaml")
    back = load_machine(path)
    assert back.name == "default-off30-identified"
    assert math.isclose(back.pump.J_p, fit.estimate("J_p").value, rel_tol=1e-5)
    assert back.hydraulics.beta_p == start.hydraulics.beta_p  # not fitted: unchanged
    text = path.read_text()
    assert "# identified: 95 %" in text and "DELIBERATELY WRONG" in text
    assert idf.identified_machine(start, fit).pump.J_p == fit.estimate("J_p").value


def test_open_nozzle_is_refused():
    with pytest.raises(ConfigError, match="nozzle closed"):
        idf.check_closed_nozzle(load_mold("plate"))


# --- end to end as a user: CLI subprocess against the fake inverter process -------------------


def _cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "immhil.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_identify_against_the_fake_inverter_recovers_the_plant(fake_inverter, tmp_path_factory):
    out = tmp_path_factory.mktemp("identify")
    truth = load_machine("default")
    t0 = time.monotonic()
    channel = fake_inverter(mold="melt-cushion", seed=0, sync_timeout_ms=120000).channel
    p = _cli(
        "identify", "--bus", "local", "--channel", channel, "--machine", "default-off30",
        "--reference", "default", "--out", str(out), "--json", "--no-progress",
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    assert [e["name"] for e in res["experiments"]] == [
        "compression-rear",
        "compression-front",
        "speed-step",
    ]
    # what each experiment's run said about itself (held cycles, rejected frames, the bus), so
    # that a failure below can be told apart from a run that went differently
    runs = {
        e: (
            (out / e / "cycles.csv").read_text().count("\n") - 1,
            (out / e / "events.csv").read_text().splitlines()[1:][:20],
        )
        for e in ("compression-rear", "compression-front", "speed-step")
    }
    for name, d in res["parameters"].items():
        true = _value(truth, name) / {q.name: q for q in idf.PARAMETERS}[name].unit
        assert abs(d["start"] / true - 1) > 0.29, name
        assert abs(d["identified"] / true - 1) < TOL[name], (name, d, res["experiments"], runs)
        assert d["ci95"][0] < d["identified"] < d["ci95"][1]
        # honest confidence
        assert abs(d["identified"] - true) < 4 * d["std"], (name, d, res["experiments"], runs)
        assert abs(d["rel_error"]) < TOL[name]
    assert all(e["p_h_max_bar"] < 80 for e in res["experiments"])
    back = load_machine(out / "machine-identified.yaml")
    for name, d in res["parameters"].items():
        p = {q.name: q for q in idf.PARAMETERS}[name]
        assert math.isclose(_value(back, name) / p.unit, d["identified"], rel_tol=1e-5)
    for f in ("identify.json", "identify.md", "identify.png", "speed-step/cycles.csv"):
        assert (out / f).stat().st_size > 0, f
    assert "Nominal vs identified" in (out / "identify.md").read_text()
    assert json.loads((out / "identify.json").read_text())["parameters"].keys() == set(TOL)
    print(f"identify end to end: {time.monotonic() - t0:.1f} s")


def test_identify_without_a_drive_is_a_one_line_error(tmp_path_factory):
    channel = str(tmp_path_factory.mktemp("can"))
    p = _cli(
        "identify", "--bus", "local", "--channel", channel, "--machine", "default-off30",
        "--node-timeout", "1", "--out", str(tmp_path_factory.mktemp("o")), "--no-progress",
    )  # fmt: skip
    assert p.returncode == 4  # node not reachable
    lines = p.stderr.strip().splitlines()
    assert lines[-1].startswith("immhil: error:") and "does not answer" in lines[-1]
    assert "Traceback" not in p.stderr


def test_identify_refuses_an_open_nozzle_mold(tmp_path):
    p = _cli("identify", "--mold", "plate", "--out", str(tmp_path), "--node-timeout", "1")
    assert p.returncode == 2
    assert "nozzle closed" in p.stderr and "Traceback" not in p.stderr


def test_identify_help_lists_the_experiments():
    p = _cli("identify", "--help")
    assert p.returncode == 0
    assert "beta_ci" in p.stdout and "--machine" in p.stdout and "--reference" in p.stdout


def test_report_files_are_written_from_synthetic_records(synthetic, machines, tmp_path):
    truth, start, mold = machines
    fit = idf.fit_parameters(start, mold, synthetic[2:], names=("J_p",))
    res = idf.result_dict(start, fit, synthetic[2:], truth)
    assert abs(res["parameters"]["J_p"]["rel_error"]) < 0.01
    md = idf.write_report(res, tmp_path / "r.md", None)
    assert "| J_p (6) | kg m^2 | 0.0338 |" in md.read_text()
    assert Path(md).exists()
