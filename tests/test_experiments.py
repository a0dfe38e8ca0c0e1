"""Closed-loop experiments of the paper's Sec. IV in simulation: MPC against the SOA baseline."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from immhil.config import available_configs, load_scenario
from immhil.experiments import compare, format_table, metrics_rows, run_one
from immhil.units import BAR

FORM = sorted(s for s in available_configs("scenarios") if s.startswith("form-injection"))
MOLDS = sorted(m for m in available_configs("molds") if m != "melt-cushion")


@functools.cache
def run(scenario: str, controller: str, mold: str | None = None):
    return run_one("default", scenario, controller, mold=mold, seed=0)


def test_there_are_scenarios_and_molds_to_test():
    assert len(FORM) >= 4 and len(MOLDS) >= 3


@pytest.mark.parametrize("mold", MOLDS)
@pytest.mark.parametrize("scenario", FORM)
def test_mpc_respects_the_pressure_limit_within_5_bar(scenario, mold):
    r = run(scenario, "mpc", mold)
    m = r.result.metrics
    assert m["completed"]
    assert m["fill"]["max_p_overshoot_bar"] < 5.0
    assert m["truth"]["fill"]["max_p_overshoot_bar"] < 5.0  # also in the true plant pressure


def test_mpc_beats_the_baseline_on_the_constraints():
    """Pressure and velocity limits over all form-injection runs: the MPC violates less."""
    pairs = [
        (run(s, "mpc", m).result.metrics["fill"], run(s, "soa", m).result.metrics["fill"])
        for s in FORM
        for m in MOLDS
    ]
    p_mpc = np.array([a["max_p_overshoot_bar"] for a, _ in pairs])
    p_soa = np.array([b["max_p_overshoot_bar"] for _, b in pairs])
    v_mpc = np.array([a["max_v_violation_mm_s"] for a, _ in pairs])
    v_soa = np.array([b["max_v_violation_mm_s"] for _, b in pairs])
    assert p_mpc.max() < p_soa.max()  # worst pressure overshoot
    assert np.mean(p_mpc < p_soa) >= 0.75  # and in most runs
    assert np.all(p_mpc <= p_soa + 0.5)  # never clearly worse
    assert v_mpc.max() < v_soa.max()
    assert np.all(v_mpc <= v_soa + 0.5)
    # mean velocity error: within 20 % of the SOA's, which buys its speed with the pressure
    # overshoot above (see the closing note of issue 4)
    e_mpc = np.array([a["mean_abs_v_error_mm_s"] for a, _ in pairs])
    e_soa = np.array([b["mean_abs_v_error_mm_s"] for _, b in pairs])
    assert np.all(e_mpc < 1.2 * e_soa)


@pytest.mark.parametrize("scenario", ["melt-cushion-stiff", "melt-cushion-soft"])
def test_melt_cushion_mpc_holds_packing_better_than_the_baseline(scenario):
    mpc = run(scenario, "mpc").result
    soa = run(scenario, "soa").result
    assert (
        mpc.metrics["pack"]["mean_abs_p_error_bar"] < soa.metrics["pack"]["mean_abs_p_error_bar"]
    )
    # no steady-state error: at the end of each step of the profile
    c = mpc.columns
    pack = c["phase"] == 1
    sc = load_scenario(scenario)
    ends = [
        t_next for t, t_next in zip(sc.pack_t[:-1], sc.pack_t[1:], strict=True) if t_next - t > 0.1
    ]  # the ends of the plateaus of the step-like profile
    assert len(ends) == 3
    for t_end in ends:
        # before the MPC's preview of the next step (N_td T_s + N T_p = 63 ms) begins
        w = pack & (c["t_pack"] > t_end - 0.2) & (c["t_pack"] <= t_end - 0.07)
        assert np.abs(c["p_h"][w] - c["p_d"][w]).mean() < 0.2 * BAR, t_end


def test_compare_table_lists_both_controllers():
    runs = compare("default", "melt-cushion-stiff")
    text = format_table(runs)
    assert "mpc" in text and "soa" in text
    rows = metrics_rows(runs)
    assert [r["controller"] for r in rows] == ["mpc", "soa"]
    assert rows[0]["pack.mean_abs_p_error_bar"] != rows[1]["pack.mean_abs_p_error_bar"]
