"""Closed-loop experiments of the paper's Sec. IV in simulation: MPC against the SOA baseline."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from immhil.config import available_configs, load_scenario
from immhil.experiments.families import (
    compare,
    format_table,
    metrics_rows,
    run_by_run,
    run_one,
    strict_win,
    verdict,
)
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
    # the velocity bound (26) is soft: the MPC rides it a little on the fast side, by up to
    # ~3 mm/s plus the ~2 mm/s of the velocity estimate's noise peaks, never beyond the
    # paper's nominal 8.4 mm/s (Tab. I); the SOA's planner/PID exceeds it by up to 10.7
    assert np.all(v_mpc <= 8.4)
    # mean velocity error: never more than 20 % above the SOA's in any run (the strict
    # comparison per run is test_mpc_beats_the_baseline_on_velocity_and_pressure below)
    e_mpc = np.array([a["mean_abs_v_error_mm_s"] for a, _ in pairs])
    e_soa = np.array([b["mean_abs_v_error_mm_s"] for _, b in pairs])
    assert np.all(e_mpc < 1.2 * e_soa)


# Runs in which the MPC does NOT beat the SOA by the strict per-metric test, measured (seed 0,
# default machine): (scenario, mold): (mean |v_s - v_s^d| MPC, SOA [mm/s], max p_h > p_h^max
# MPC, SOA [bar]). With immhil's tuning (configs/controllers/mpc.yaml) the MPC wins the other
# 11 runs. Here the SOA's limiter rides 1.6-2.3 bar above the 50 bar limit for 150 ms
# (0.37-0.53 s; its PI settles with T_n = 50 ms) and so fills faster in the pressure-limited
# part; the MPC holds that part at +0.5-1 bar. In a pressure-limited phase the velocity is set
# by the pressure the controller allows, so a controller that keeps the limit better is slower
# there; the MPC makes up for it everywhere else but here (it leads by 0.36 mm/s after the
# start-up, and the plate mold's limited phase is long at 50 bar). Every tuning that won
# this run (more Q_xs, less Gamma_ph) overshot the SOA's 1.53 / 2.54 bar at 45 bar, where
# the SOA happens to overshoot little: docs/results and the issue 4 note have the numbers.
# By the per-run verdict (issue 16) these runs are trade-offs: TRADE_OFFS below.
V_LOSS = {
    ("form-injection-p50", "plate"): (7.89, 7.70, 2.33, 3.17),
}
# and the runs in which its pressure overshoot is above the SOA's: none
P_LOSS: set[tuple[str, str]] = set()
# the runs in which neither controller dominates the other (issue 16): exactly the V_LOSS runs
TRADE_OFFS = set(V_LOSS) | P_LOSS


def _known(scenario, mold):
    marks = []
    if (scenario, mold) in V_LOSS or (scenario, mold) in P_LOSS:
        marks.append(
            pytest.mark.xfail(
                strict=True,
                reason="strictly a loss on velocity (issue 4), a trade-off by the non-dominated "
                "verdict (issue 16): see V_LOSS / P_LOSS",
            )
        )
    return pytest.param(scenario, mold, marks=marks)


@pytest.mark.parametrize(("scenario", "mold"), [_known(s, m) for s in FORM for m in MOLDS])
def test_mpc_beats_the_baseline_on_velocity_and_pressure(scenario, mold):
    """Issue 4, the strict per-metric test: in the same run, a strictly lower mean velocity
    error and no more pressure overshoot than the SOA. Known losses are strict xfails (an
    XPASS fails: update V_LOSS)."""
    a = run(scenario, "mpc", mold).result.metrics["fill"]
    b = run(scenario, "soa", mold).result.metrics["fill"]
    assert a["mean_abs_v_error_mm_s"] < b["mean_abs_v_error_mm_s"]
    assert a["max_p_overshoot_bar"] <= b["max_p_overshoot_bar"]
    assert strict_win(a, b)


def test_verdict_judges_domination_on_both_metrics():
    def f(e, p):
        return {"mean_abs_v_error_mm_s": e, "max_p_overshoot_bar": p}

    base = f(7.70, 3.17)
    assert verdict(f(7.0, 3.17), base) == "won"  # better on velocity, same overshoot
    assert verdict(f(7.70, 2.0), base) == "won"  # better on overshoot, same velocity
    assert verdict(f(7.0, 2.0), base) == "won"
    assert verdict(f(7.84, 2.37), base) == "trade-off"  # the p50/plate run
    assert verdict(f(7.0, 4.0), base) == "trade-off"
    assert verdict(f(7.84, 3.17), base) == "lost"
    assert verdict(f(7.84, 4.0), base) == "lost"
    assert verdict(f(7.70, 3.17), base) == "tie"
    assert verdict(base, f(7.84, 2.37)) == "trade-off"  # not dominated either way
    assert strict_win(f(7.0, 3.17), base) and not strict_win(f(7.70, 2.0), base)


@functools.cache
def verdicts():
    cases = [(s, m) for s in FORM for m in MOLDS]
    return run_by_run(cases, controllers=("mpc",), run=run)


@pytest.mark.parametrize(("scenario", "mold"), [(s, m) for s in FORM for m in MOLDS])
def test_mpc_is_not_dominated_by_the_baseline_in_any_run(scenario, mold):
    """Issue 16: the per-run verdict. The MPC dominates the SOA (better on one of velocity
    error and pressure overshoot, no worse on the other) in every run but the TRADE_OFFS,
    where each is better on one metric, so neither dominates the other."""
    v = verdicts()
    got = v.verdict((scenario, mold), "mpc")
    if (scenario, mold) in TRADE_OFFS:
        assert got == "trade-off"
        a, b = v.fill[(scenario, mold)]["mpc"], v.fill[(scenario, mold)]["soa"]
        assert a["max_p_overshoot_bar"] < b["max_p_overshoot_bar"]  # the MPC keeps the limit
        assert a["mean_abs_v_error_mm_s"] > b["mean_abs_v_error_mm_s"]  # the SOA fills faster
    else:
        assert got == "won"


def test_mpc_beats_the_baseline_on_both_metrics_summed_over_all_runs():
    v = verdicts()
    mpc, soa = v.summed("mpc"), v.summed("soa")
    assert mpc["mean_abs_v_error_mm_s"] < soa["mean_abs_v_error_mm_s"]
    assert mpc["max_p_overshoot_bar"] < soa["max_p_overshoot_bar"]
    k = v.counts("mpc")
    n = len(FORM) * len(MOLDS)
    assert k == {
        "won": n - len(TRADE_OFFS),
        "trade-off": len(TRADE_OFFS),
        "lost": 0,
        "tie": 0,
        "strict": n - len(V_LOSS) - len(P_LOSS),
    }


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
