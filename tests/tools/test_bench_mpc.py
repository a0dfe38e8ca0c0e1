"""tools/bench_mpc.py: JSON report, reference optimum, and that it is the controller's OCP."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from immhil.config import IterationScheme, load_controller, load_machine, load_mold, load_scenario
from immhil.control import mpc
from tools import bench_mpc as bench


@pytest.fixture(scope="module")
def setup() -> tuple[object, object, object, object]:
    sc = load_scenario("form-injection")
    return load_machine("default"), sc, load_mold(sc.mold or "plate"), load_controller("mpc")


def _replay(ocp: object, T_warm: np.ndarray) -> np.ndarray:
    """The controller's solver (mpc.ocp_solve) run again on the snapshot ``ocp``."""
    T = T_warm.copy()
    N = T.size
    views = mpc.work_views(np.zeros(mpc.work_size(N)), N)
    S, _, _, Phi, Gam, Om, g, b, R, d, C, ds, dtau, Pm, pv, K, kv, tmp, aux = views
    mpc.ocp_solve(
        ocp.x0, ocp.z0, T, ocp.c_no, ocp.phase, ocp.XD, ocp.PD, ocp.P, ocp.W, ocp.vx, ocp.vv,
        S, Phi, Gam, Om, g, b, R, d, C, ds, dtau, Pm, pv, K, kv, tmp, aux, np.zeros(mpc.N_INFO),
    )  # fmt: skip
    return T


def test_json_report_keys_and_ranges(capsys: pytest.CaptureFixture) -> None:
    assert bench.main(["--steps", "12", "--json", "--horizon", "12"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert set(s) >= {"step_us", "iterations", "gap", "N"}
    assert set(s["step_us"]) == {"median", "p99", "max"}
    assert set(s["iterations"]) == {"mean", "max"}
    assert set(s["gap"]) >= {"frac_cost_1e-3", "frac_cost_1e-2", "tau0_nm_p99", "tau0_nm_max"}
    assert s["N"] == 12 and s["steps"] == 12 and s["gap"]["samples"] == 12
    g = s["gap"]
    assert 0.0 <= g["frac_cost_1e-3"] <= g["frac_cost_1e-2"] <= 1.0
    assert 0.0 <= g["tau0_nm_p99"] <= g["tau0_nm_max"]
    assert g["reference_unconverged"] == 0 and g["reference_worse"] == 0
    assert s["riccati_us_median"] > 0.0
    assert 1 <= s["iterations"]["max"] <= load_controller("mpc").mpc.N_it


def test_bad_horizon_is_one_line_error(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit):
        bench.main(["--horizon", "2", "--steps", "1"])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "Gamma_vs_stages" in err and "N = 2" in err


def test_reference_is_a_converged_optimum(setup: tuple) -> None:
    """From its own optimum the reference stays put (gap 0), and never beats it the MPC."""
    rows = []

    def check(ctrl: mpc.MPCController, k: int) -> None:
        ocp = bench.controller_ocp(ctrl)
        ref = bench.reference_solve(ocp, [ctrl.T.copy()])
        assert ref.converged and ref.dtau_max <= bench.REF_TOL
        again = bench.reference_solve(ocp, [ref.T])
        assert again.converged and again.iterations == 0
        dJ, J_opt, dtau0 = bench.gap(ocp, ref.T, again)
        assert abs(dJ) <= 1e-12 * max(abs(J_opt), 1.0) and dtau0 == 0.0
        rows.append(bench.gap(ocp, ctrl.T, ref))

    bench.closed_loop(*setup, seed=1, on_step=check, max_steps=15)
    g = np.asarray(rows)
    assert len(g) == 15
    assert np.all(g[:, 0] >= -1e-12 * np.maximum(np.abs(g[:, 1]), 1.0))
    # the start-up step from the machine at rest converges too (issue 16; App. B as printed
    # stopped at N_it with a cost of 4.02 against 0.057 here)
    assert g[0, 0] <= 1e-3 * abs(g[0, 1])


def test_reference_solves_the_controllers_clipped_ocp(setup: tuple) -> None:
    """On steps with c_no_hat < 0 the snapshot carries c_no = 0, as the controller used: the
    controller's own solver replayed on the snapshot reproduces its solution bit for bit,
    with the unclipped estimate it does not."""
    prev: list[tuple[np.ndarray, ...]] = []
    checked = []

    def check(ctrl: mpc.MPCController, k: int) -> None:
        c_hat = ctrl.estimator.c_no_hat
        if prev and c_hat < 0.0 and ctrl.info[mpc.F_STATUS] == 0:
            ocp = bench.controller_ocp(ctrl)
            assert ocp.c_no == 0.0
            T, S, K, Phi, Gam, info = prev[-1]
            warm = T.copy()  # the warm start of this step, as the controller made it
            mpc.warm_start(warm, ocp.x0, ocp.z0, ocp.phase, ocp.W, S, K, Phi, Gam, info)
            np.testing.assert_array_equal(_replay(ocp, warm), ctrl.T)
            unclipped = dataclasses.replace(ocp, c_no=c_hat)
            assert not np.array_equal(_replay(unclipped, warm), ctrl.T)
            assert bench.cost(unclipped, ctrl.T) != bench.cost(ocp, ctrl.T)
            checked.append(k)
        prev.append(
            tuple(v.copy() for v in (ctrl.T, ctrl.S, ctrl.K, ctrl.Phi, ctrl.Gam, ctrl.info))
        )

    bench.closed_loop(*setup, seed=1, on_step=check, max_steps=12)
    assert checked, "no step with c_no_hat < 0 in the first 12 steps"


def test_production_mpc_converges_on_every_step_of_the_cycle(
    capsys: pytest.CaptureFixture,
) -> None:
    """Issue 16: on the whole form-injection cycle (start-up at k = 0, the pressure limit,
    switch-over, packing) the production controller's cost is within 1e-3 of the optimum of
    the same OCP on >= 99.9 % of the steps, and no first-stage torque is 0.1 Nm off."""
    assert load_controller("mpc").mpc.iteration is IterationScheme.LINE_SEARCH
    assert bench.main(["--json"]) == 0
    g = json.loads(capsys.readouterr().out)["gap"]
    assert g["samples"] > 2500
    assert g["reference_unconverged"] == 0 and g["reference_worse"] == 0
    assert g["frac_cost_1e-3"] >= 0.999
    assert g["tau0_nm_max"] <= 0.1


def test_papers_iteration_stays_selectable_and_misses_the_optimum(
    capsys: pytest.CaptureFixture,
) -> None:
    """App. B as printed (``--iteration paper --jacobians frozen``) is kept for comparison: its
    fixed point is not the OCP's optimum, so some steps end with a first-stage torque more
    than 1 Nm off however tight dtau_max is (4.8 Nm on this cycle)."""
    assert bench.main(["--json", "--iteration", "paper", "--jacobians", "frozen",
                       "--gap-every", "4"]) == 0  # fmt: skip
    g = json.loads(capsys.readouterr().out)["gap"]
    assert g["frac_cost_1e-3"] < 0.999
    assert g["tau0_nm_max"] > 1.0


def test_the_switch_over_starts_from_the_cheapest_start_and_converges_at_n_48(
    setup: tuple,
) -> None:
    """mpc.phase_start: at the switch-over the warm start is the cheapest of the shifted
    filling solution, its first input held, and the torques that hold x_0's pressure and the
    first stage's p_h^d. At N = 48 the line search stopped at N_it from the shifted solution,
    10.8 Nm off the optimum in tau_0; from the cheapest start the step converges."""
    machine, sc, mold, params = setup
    params = dataclasses.replace(params, mpc=dataclasses.replace(params.mpc, N=48))
    seen: list[tuple] = []
    last: dict[str, np.ndarray] = {}

    def check(ctrl: mpc.MPCController, k: int) -> None:
        if ctrl.phase.name == "PACK" and "T" in last and not seen:
            ocp = bench.controller_ocp(ctrl)
            a = 1.0 / int(ocp.W[mpc.W_NP])
            p = last["T"]
            shifted = np.concatenate([p[:-1] + a * (p[1:] - p[:-1]), p[-1:]])
            k_tau = ocp.P[mpc.I_V_TH] / (2 * np.pi * ocp.P[mpc.I_ETA_HM]) / ocp.W[mpc.W_TAUREF]
            p_ref = ocp.W[mpc.W_PREF]
            holds = [shifted[0], k_tau * (ocp.x0[1] * p_ref - ocp.P[mpc.I_P_0]),
                     k_tau * (ocp.PD[1] * p_ref - ocp.P[mpc.I_P_0])]  # fmt: skip
            starts = [shifted] + [np.full(48, np.clip(h, -1.0, 1.0)) for h in holds]
            costs = [bench.cost(ocp, s) for s in starts]
            T = shifted.copy()
            views = mpc.work_views(np.zeros(mpc.work_size(48)), 48)
            S, _, _, _, _, Om, g, b, R, d, _, _, dtau, _, _, _, _, tmp, _ = views
            tmp[3] = ocp.x0
            taken = mpc.phase_start(ocp.x0, ocp.z0, T, ocp.c_no, ocp.phase, ocp.XD, ocp.PD,
                                    ocp.P, ocp.W, ocp.vx, ocp.vv, S, g, Om, b, R, d, tmp,
                                    dtau)  # fmt: skip
            ref = bench.reference_solve(ocp, [ctrl.T.copy(), shifted])
            seen.append((taken, costs, T, ref, bench.gap(ocp, ctrl.T, ref), ctrl.info.copy()))
        last["T"] = ctrl.T.copy()

    bench.closed_loop(machine, sc, mold, params, seed=1, on_step=check, max_steps=1300)
    assert len(seen) == 1, "no switch-over in the first 1300 steps"
    taken, costs, T, ref, (dJ, J_opt, dtau0), info = seen[0]
    assert taken == int(np.argmin(costs)) and taken != 0  # here the shift is not the cheapest
    assert costs[taken] < 0.6 * costs[0]  # measured: 32.2 against 61.4
    np.testing.assert_allclose(T, np.full(48, T[0]))
    assert ref.converged
    assert info[mpc.F_CONVERGED] == 1.0 and info[mpc.F_ITER] < params.mpc.N_it
    assert dJ <= 1e-3 * abs(J_opt) and dtau0 <= 0.1
