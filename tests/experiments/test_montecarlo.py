"""Tests of the Monte-Carlo sensitivity study (paper Sec. IV-C, Tab. I/II)."""

from __future__ import annotations

import argparse
import io
import json
import math
import sys

import numpy as np
import pytest

from immhil.cli.montecarlo import add_subparser
from immhil.config import load_machine, load_mold, load_scenario
from immhil.control.factory import build_controller
from immhil.errors import ConfigError, ImmHilError
from immhil.experiments.montecarlo import (
    NOMINAL,
    PARAMETER_NAMES,
    MonteCarloResult,
    draw_run,
    format_table,
    perturbed_machine,
    run_montecarlo,
)
from immhil.experiments.sim import simulate

# the stiff melt cushion is the shortest full cycle (~0.4 s of wall time with the MPC)
SCENARIO = "melt-cushion-stiff"
RUNS = 4


@pytest.fixture(scope="module")
def study() -> MonteCarloResult:
    """Seed 0, 4 runs, 2 worker processes."""
    return run_montecarlo("default", SCENARIO, runs=RUNS, seed=0, workers=2, progress=False)


def _table_values(res: MonteCarloResult) -> list[list[float]]:
    return [[v for k, v in row.items() if k != "case"] for row in res.table()]


# --- draws -------------------------------------------------------------------------------------


def test_draws_depend_only_on_seed_and_index_and_scale_with_spread() -> None:
    f0, s0 = draw_run(7, 3, 0.5)
    f1, s1 = draw_run(7, 3, 0.5)
    assert f0 == f1 and s0 == s1
    assert draw_run(7, 4, 0.5) != (f0, s0)
    assert draw_run(8, 3, 0.5) != (f0, s0)
    # a smaller spread scales the same uniform numbers: paired studies
    f2, s2 = draw_run(7, 3, 0.25)
    assert s2 == s0
    for name in PARAMETER_NAMES:
        assert f2[name] - 1.0 == pytest.approx(0.5 * (f0[name] - 1.0), rel=1e-12)


def test_perturbed_machine_changes_exactly_the_four_parameters() -> None:
    base = load_machine("default")
    f = {"beta_0": 0.6, "n": 1.4, "beta_p": 0.7, "beta_ci": 1.3}
    m = perturbed_machine("default", f)
    assert m.polymer.beta_0 == pytest.approx(0.6 * base.polymer.beta_0, rel=1e-12)
    assert m.polymer.n == pytest.approx(1.4 * base.polymer.n, rel=1e-12)
    assert m.hydraulics.beta_p == pytest.approx(0.7 * base.hydraulics.beta_p, rel=1e-12)
    assert m.hydraulics.beta_ci == pytest.approx(1.3 * base.hydraulics.beta_ci, rel=1e-12)
    assert m.polymer.beta_1 == base.polymer.beta_1
    assert m.screw == base.screw and m.drive == base.drive and m.pump == base.pump
    assert perturbed_machine("default", dict.fromkeys(PARAMETER_NAMES, 1.0)) == base


def test_bad_arguments_are_config_errors() -> None:
    with pytest.raises(ConfigError, match="runs"):
        run_montecarlo("default", SCENARIO, runs=0, progress=False)
    with pytest.raises(ConfigError, match="spread"):
        run_montecarlo("default", SCENARIO, runs=1, spread=1.0, progress=False)
    with pytest.raises(ConfigError, match="seed"):
        run_montecarlo("default", SCENARIO, runs=1, seed=-1, progress=False)
    with pytest.raises(ConfigError):
        run_montecarlo("default", SCENARIO, runs=1, controller="pid", progress=False)


# --- reproducibility ---------------------------------------------------------------------------


def test_same_seed_same_table_other_seed_other_table_any_worker_count(
    study: MonteCarloResult,
) -> None:
    again = run_montecarlo("default", SCENARIO, runs=RUNS, seed=0, workers=2, progress=False)
    assert again.table() == study.table()
    assert again.worst == study.worst
    assert [r.metrics["setpoints_sha256"] for r in again.records] == [
        r.metrics["setpoints_sha256"] for r in study.records
    ]
    serial = run_montecarlo("default", SCENARIO, runs=RUNS, seed=0, workers=1, progress=False)
    assert serial.backend == "in-process" and study.backend == "processes"
    assert serial.table() == study.table()
    other = run_montecarlo("default", SCENARIO, runs=RUNS, seed=1, workers=1, progress=False)
    assert other.table() != study.table()
    assert [r.factors for r in other.records] != [r.factors for r in study.records]


# --- the study -----------------------------------------------------------------------------


def test_factors_in_range_and_all_four_parameters_varied(study: MonteCarloResult) -> None:
    assert len(study.records) == RUNS
    assert [r.index for r in study.records] == list(range(RUNS))
    F = np.array([[r.factors[n] for n in PARAMETER_NAMES] for r in study.records])
    assert F.shape == (RUNS, 4)
    assert (F >= 1.0 - study.spread).all() and (F <= 1.0 + study.spread).all()
    # every parameter takes a different value in every run, and none stays nominal
    for j in range(4):
        assert len(set(F[:, j])) == RUNS
    assert (F != 1.0).all()
    assert not study.failed


def test_nominal_is_the_unperturbed_model_and_equals_a_direct_simulation(
    study: MonteCarloResult,
) -> None:
    nom = study.nominal
    assert nom.index == NOMINAL
    assert nom.factors == dict.fromkeys(PARAMETER_NAMES, 1.0)
    assert nom.noise_seed == study.records[0].noise_seed  # the documented choice
    machine = load_machine("default")
    scenario = load_scenario(SCENARIO)
    mold = load_mold(scenario.mold)
    ctrl = build_controller("mpc", machine, scenario)
    direct = simulate(machine, mold, scenario, ctrl, seed=nom.noise_seed).metrics
    assert nom.metrics["setpoints_sha256"] == direct["setpoints_sha256"]
    for block in ("fill", "pack"):
        assert nom.metrics[block] == direct[block]
    assert study.table()[0] == {
        "case": "nominal",
        "mean_abs_p_error_bar": direct["pack"]["mean_abs_p_error_bar"],
        "max_v_violation_mm_s": max(
            direct["fill"]["max_v_violation_mm_s"], direct["pack"]["max_v_violation_mm_s"]
        ),
    }


def test_worst_case_is_the_per_column_maximum_and_at_least_nominal(
    study: MonteCarloResult,
) -> None:
    assert study.table_kind == "II"  # closed nozzle -> Tab. II
    nominal, worst = study.table()
    assert worst["case"] == "worst-case"
    for c in study.columns:
        assert worst[c.key] >= nominal[c.key]
        values = [study.values(r)[c.key] for r in (study.nominal, *study.records)]
        assert worst[c.key] == max(values)
        wc = study.worst[c.key]
        rec = study.nominal if wc["run"] == NOMINAL else study.records[wc["run"]]
        assert study.values(rec)[c.key] == wc["value"]
        assert wc["factors"] == rec.factors


def test_format_and_json(study: MonteCarloResult) -> None:
    text = format_table(study)
    assert "Tab. II" in text and "nominal" in text and "worst-case" in text
    assert "0.4" in text and "7.1" in text  # the paper's figures next to ours
    d = json.loads(study.to_json())
    assert d["table"] == study.table()
    assert len(d["records"]) == RUNS
    assert d["paper"][1]["mean_abs_p_error_bar"] == 1.5


# --- dask ------------------------------------------------------------------------------------


def test_dask_cluster_gives_the_same_table(study: MonteCarloResult) -> None:
    distributed = pytest.importorskip(
        "dask.distributed", reason="dask.distributed is not installed (pip install immhil[dask])"
    )
    with distributed.LocalCluster(
        n_workers=1,
        threads_per_worker=1,
        processes=False,
        protocol="tcp",
        host="127.0.0.1",
        dashboard_address=None,
    ) as cluster:
        res = run_montecarlo(
            "default",
            SCENARIO,
            runs=RUNS,
            seed=0,
            scheduler=cluster.scheduler_address,
            progress=False,
        )
    assert res.backend == "dask"
    assert res.table() == study.table()


def test_missing_dask_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "dask.distributed", None)
    with pytest.raises(ImmHilError, match=r"pip install 'immhil\[dask\]'"):
        run_montecarlo("default", SCENARIO, runs=1, scheduler="tcp://127.0.0.1:1", progress=False)


# --- CLI -------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="immhil")
    sub = parser.add_subparsers(dest="command")
    add_subparser(sub)
    return parser


def test_cli_prints_the_table_and_writes_files(tmp_path) -> None:
    from immhil.cli import Out

    args = _parser().parse_args(
        ["montecarlo", "--runs", "1", "--workers", "1", "--no-progress", "--out", str(tmp_path)]
    )
    assert args.scenario == "form-injection" and args.controller == "mpc"
    stdout = io.StringIO()
    assert args.func(args, Out(False, stdout=stdout, stderr=io.StringIO())) == 0
    text = stdout.getvalue()
    assert "Tab. I" in text and "nominal" in text and "worst-case" in text
    assert "mean |v_s - v_s^d|" in text and "max p_h > p_h^max" in text
    assert (tmp_path / "montecarlo.png").stat().st_size > 0
    saved = json.loads((tmp_path / "montecarlo.json").read_text())
    assert saved["table_kind"] == "I"


def test_cli_json_result_has_the_table() -> None:
    from immhil.cli import Out

    args = _parser().parse_args(
        ["montecarlo", "--scenario", SCENARIO, "--runs", "1", "--workers", "1", "--json",
         "--no-progress", "--seed", "3"]
    )  # fmt: skip
    stdout, stderr = io.StringIO(), io.StringIO()
    assert args.func(args, Out(True, stdout=stdout, stderr=stderr)) == 0
    d = json.loads(stdout.getvalue())
    assert [r["case"] for r in d["table"]] == ["nominal", "worst-case"]
    assert set(d["table"][0]) == {"case", "mean_abs_p_error_bar", "max_v_violation_mm_s"}
    assert d["seed"] == 3 and d["runs"] == 1
    assert all(math.isfinite(v) for r in d["table"] for k, v in r.items() if k != "case")
    assert "worst-case" in stderr.getvalue()
