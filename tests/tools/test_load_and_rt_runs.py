"""tools/load.py (the load beside a benchmark) and tools/rt_runs.py's comparison with lockstep."""

from __future__ import annotations

import math

import pytest

from tools import load, rt_runs


def test_the_load_runs_n_processes_and_kills_them_on_every_exit():
    with pytest.raises(RuntimeError, match="boom"), load.cpu_load(2) as procs:
        assert len(procs) == 2
        assert all(p.poll() is None for p in procs)  # they run
        raise RuntimeError("boom")
    assert all(p.returncode is not None for p in procs)  # killed and reaped
    with load.cpu_load(0) as none:
        assert none == []


def test_a_negative_load_is_refused():
    with pytest.raises(ValueError, match="0 or more"), load.cpu_load(-1):
        pass


def test_load_describes_itself_for_the_json():
    d = load.describe(2)
    assert d["processes"] == 2 and "SCHED_OTHER" in d["kind"]


REF = {"fill": {"mean_abs_v_error_mm_s": 5.0, "max_v_violation_mm_s": 0.0, "duration_s": 1.26},
       "pack": {"mean_abs_p_error_bar": 0.8}}  # fmt: skip


def test_deviations_are_shares_of_the_lockstep_value():
    run = {"fill": {"mean_abs_v_error_mm_s": 5.04, "max_v_violation_mm_s": 0.0,
                    "duration_s": 1.26}, "pack": {"mean_abs_p_error_bar": 0.82}}  # fmt: skip
    d = rt_runs.deviations(run, REF)
    assert d["fill.mean_abs_v_error_mm_s"] == pytest.approx(0.008)
    # 0.8 bar is below 1 bar (resolution 0.01 bar / 1 %): judged against 0.01 bar: 2 %
    assert d["pack.mean_abs_p_error_bar"] == pytest.approx(0.02)
    assert d["fill.max_v_violation_mm_s"] == 0.0


def test_a_metric_near_zero_is_compared_within_its_resolution():
    run = {"fill": {**REF["fill"], "max_v_violation_mm_s": 0.005}, "pack": REF["pack"]}
    assert rt_runs.deviations(run, REF)["fill.max_v_violation_mm_s"] <= rt_runs.REL_TOL
    run["fill"]["max_v_violation_mm_s"] = 0.02  # twice the resolution of 0.01 mm/s
    assert rt_runs.deviations(run, REF)["fill.max_v_violation_mm_s"] > rt_runs.REL_TOL


def test_a_phase_that_never_ran_is_an_infinite_deviation():
    d = rt_runs.deviations({"fill": REF["fill"]}, REF)
    assert d["pack.mean_abs_p_error_bar"] == math.inf
