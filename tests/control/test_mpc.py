"""Tests of the MPC (Sec. III-C, III-D, App. B): OCP, solver, delay compensation, closed loop."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import minimize

from immhil.config import (
    IterationScheme,
    JacobianMode,
    load_controller,
    load_machine,
    load_mold,
    load_scenario,
)
from immhil.control import mpc
from immhil.control.controller import Measurement
from immhil.control.references import Phase
from immhil.experiments.sim import simulate
from immhil.plant import model as M
from immhil.units import BAR, MM, RPM


@pytest.fixture(scope="module")
def machine():
    return load_machine("default")


@pytest.fixture(scope="module")
def params():
    return load_controller("mpc")


def make_ctrl(machine, params, scenario="form-injection", **mpc_overrides):
    if mpc_overrides:
        params = dataclasses.replace(params, mpc=dataclasses.replace(params.mpc, **mpc_overrides))
    return mpc.MPCController(machine, load_scenario(scenario), params)


# --- an independent statement of the OCP (24)-(27), for the reference optimizer ---------------


def reference_cost(tau, x0, z0, c_no, phase, XD, PD, W, P, vx, vv):
    """Single-shooting cost of (24) written out from the paper, in normalised variables."""
    N = len(tau)
    Tp = W[mpc.W_TS] * W[mpc.W_NP]
    S = np.array([W[mpc.W_XREF], W[mpc.W_PREF], W[mpc.W_NREF]])
    xs = [np.asarray(x0, dtype=float)]
    for j in range(N):
        f = M.reduced_rhs_py(xs[j] * S, tau[j] * W[mpc.W_TAUREF], c_no, P)
        xs.append(xs[j] + Tp * f / S)  # (22)

    def pen(u, lo, hi, G):  # (23)
        return 0.5 * G * (max(u - hi, 0.0) ** 2 + min(u - lo, 0.0) ** 2)

    J = 0.5 * W[mpc.W_R] * (tau[0] - z0) ** 2 + pen(tau[0], -1, 1, W[mpc.W_GTAU])  # Remark 3
    for j in range(1, N + 1):
        x, xp = xs[j], xs[j - 1]
        if j < N:
            J += 0.5 * W[mpc.W_R] * (tau[j] - tau[j - 1]) ** 2 + pen(tau[j], -1, 1, W[mpc.W_GTAU])
        if phase == mpc.PHASE_FILL:  # (25)
            J += 0.5 * W[mpc.W_QXS] * (XD[j] - x[0]) ** 2
            J += pen(x[1], -np.inf, W[mpc.W_PHMAX], W[mpc.W_GPH])
        else:  # (27)
            Q = W[mpc.W_QPHN] if j == N else W[mpc.W_QPH]
            J += 0.5 * Q * (PD[j] - x[1]) ** 2
        J += pen(x[2], W[mpc.W_NPMIN], W[mpc.W_NPMAX], W[mpc.W_GNP])
        dn = (x[2] - xp[2]) * W[mpc.W_NREF] / Tp / W[mpc.W_DNREF]
        J += pen(dn, W[mpc.W_DNPMIN], W[mpc.W_DNPMAX], W[mpc.W_GDNP])
        if j <= W[mpc.W_VS_STAGES]:  # (26), one-sided, no factor 1/2
            v = (x[0] - xp[0]) * W[mpc.W_XREF] / Tp
            at = xp[0] if W[mpc.W_VS_START] > 0.5 else x[0]  # config.VelocityBoundPoint
            vd = np.interp(at * W[mpc.W_XREF], vx, vv)
            if v < vd:
                J += W[mpc.W_GVS] * ((v - vd) / W[mpc.W_VREF]) ** 2
    return J


def solve_ours(ctrl, x0, z0, tau0, c_no, phase, XD, PD, W):
    T = np.array(tau0, dtype=float)
    c = ctrl
    mpc.ocp_solve(
        np.asarray(x0, float),
        z0,
        T,
        c_no,
        phase,
        np.asarray(XD, float),
        np.asarray(PD, float),
        c.P,
        W,
        c.vx,
        c.vv,
        c.S,
        c.Phi,
        c.Gam,
        c.Om,
        c.g,
        c.b,
        c.R,
        c.d,
        c.C,
        c.ds,
        c.dtau,
        c.Pm,
        c.pv,
        c.K,
        c.kv,
        c.tmp,
        c.aux,
        c.info,
    )
    return T


CASES = {
    # name: (x0 SI, z0 tau~, c_no factor, phase, desired position offset / pressure SI)
    "fill-tracking": ([0.10, 40 * BAR, -1200 * RPM], -0.2, 1.0, mpc.PHASE_FILL, -6 * MM),
    "fill-pressure-limit": ([0.06, 54 * BAR, -1500 * RPM], -0.25, 0.6, mpc.PHASE_FILL, -15 * MM),
    "fill-start": ([0.12, 2 * BAR, 0.0], 0.0, 1.0, mpc.PHASE_FILL, -3 * MM),
    # in the 110 -> 60 mm/s ramp of v_s^d (75 -> 65 mm), faster than the profile: P_vs (26)
    # active on a sloped segment
    "fill-ramp": ([0.072, 45 * BAR, -2000 * RPM], -0.2, 1.0, mpc.PHASE_FILL, -8 * MM),
    "pack-step": ([0.03, 30 * BAR, -50 * RPM], -0.15, 0.05, mpc.PHASE_PACK, 45 * BAR),
    "pack-relief": ([0.03, 55 * BAR, -200 * RPM], -0.25, 0.05, mpc.PHASE_PACK, 30 * BAR),
}


def paper_W(ctrl) -> np.ndarray:
    """The controller's W with App. B as printed: frozen Jacobians, r = 0.95 (Tab. IV)."""
    W = ctrl.W.copy()
    W[mpc.W_SCHEME] = mpc.SCHEME_PAPER
    W[mpc.W_EXACT] = 0.0
    W[mpc.W_REIG] = 0.95
    return W


# scheme, exact Jacobians, r: the three iterations that must reach the OCP's optimum
CONVERGENT = {
    "paper-exact-r1": (mpc.SCHEME_PAPER, 1.0, 1.0),  # r < 1 would change the fixed point
    "line-search-exact": (mpc.SCHEME_LINE_SEARCH, 1.0, 0.95),  # r is not used
    "line-search-frozen": (mpc.SCHEME_LINE_SEARCH, 0.0, 0.95),
}


@pytest.mark.parametrize("scheme", sorted(CONVERGENT))
@pytest.mark.parametrize("vs_start", [1.0, 0.0], ids=["vs-at-stage-start", "vs-at-stage-end"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_iterations_reach_the_nlp_optimum(machine, params, case, vs_start, scheme):
    """Iterated to convergence, App. B with exact Jacobians and r = 1, and the line search
    with either Jacobian mode (and r = 0.95, unused by it), reach the optimum of an
    independent optimizer (scipy BFGS) of an independent statement of the OCP, with (26)
    evaluating v_s^d at either end of the stage (config.VelocityBoundPoint)."""
    x0_si, z0, cfac, phase, ref = CASES[case]
    ctrl = make_ctrl(machine, params)
    W = ctrl.W.copy()
    W[mpc.W_VS_START] = vs_start
    W[mpc.W_SCHEME], W[mpc.W_EXACT], W[mpc.W_REIG] = CONVERGENT[scheme]
    W[mpc.W_NIT] = 400
    W[mpc.W_DTAU] = 1e-13
    W[mpc.W_DECREASE] = 0.0  # end on the step alone
    S = np.array([W[mpc.W_XREF], W[mpc.W_PREF], W[mpc.W_NREF]])
    x0 = np.array(x0_si) / S
    P = ctrl.P
    _, _, c_fill = M.steady_state(P, 0.08, -0.08, p_h=45 * BAR)
    c_no = c_fill * cfac
    N = ctrl.N
    Tp = W[mpc.W_TS] * W[mpc.W_NP]
    t = np.arange(N + 1) * Tp
    if phase == mpc.PHASE_FILL:
        XD = (x0_si[0] + ref - 0.06 * t) / W[mpc.W_XREF]
        PD = np.zeros(N + 1)
    else:
        XD = np.zeros(N + 1)
        PD = np.full(N + 1, ref / W[mpc.W_PREF])
    tau0 = np.full(N, z0)
    T = solve_ours(ctrl, x0, z0, tau0, c_no, phase, XD, PD, W)
    assert ctrl.info[mpc.F_CONVERGED] == 1.0
    args = (x0, z0, c_no, phase, XD, PD, W, P, ctrl.vx, ctrl.vv)
    J_ours = reference_cost(T, *args)
    J_numba = mpc.ocp_cost(
        x0,
        z0,
        T,
        c_no,
        phase,
        XD,
        PD,
        P,
        W,
        ctrl.vx,
        ctrl.vv,
        np.zeros_like(ctrl.S),
        np.zeros_like(ctrl.g),
        np.zeros_like(ctrl.Om),
        np.zeros_like(ctrl.b),
        np.zeros((8, 3)),
    )
    assert J_numba == pytest.approx(J_ours, rel=1e-9)  # the same OCP, the same value
    best = None
    for start in (tau0, T, np.zeros(N), np.full(N, -0.5)):
        res = minimize(
            reference_cost,
            start,
            args=args,
            method="BFGS",
            options={"gtol": 1e-12, "maxiter": 5000},
        )
        if best is None or res.fun < best.fun:
            best = res
    assert J_ours == pytest.approx(best.fun, rel=1e-6)
    np.testing.assert_allclose(T, best.x, atol=1e-3)


def test_frozen_jacobians_are_near_but_not_at_the_optimum(machine, params):
    """The paper's scheme (frozen Phi, Gamma) lands close to the exact optimum."""
    x0_si, z0, cfac, phase, ref = CASES["fill-pressure-limit"]
    ctrl = make_ctrl(machine, params)
    W = paper_W(ctrl)
    W[mpc.W_NIT] = 200
    W[mpc.W_DTAU] = 1e-13
    S = np.array([W[mpc.W_XREF], W[mpc.W_PREF], W[mpc.W_NREF]])
    x0 = np.array(x0_si) / S
    _, _, c_fill = M.steady_state(ctrl.P, 0.08, -0.08, p_h=45 * BAR)
    c_no = c_fill * cfac
    t = np.arange(ctrl.N + 1) * W[mpc.W_TS] * W[mpc.W_NP]
    XD = (x0_si[0] + ref - 0.06 * t) / W[mpc.W_XREF]
    PD = np.zeros(ctrl.N + 1)
    tau0 = np.full(ctrl.N, z0)
    T_frozen = solve_ours(ctrl, x0, z0, tau0, c_no, phase, XD, PD, W)
    W[mpc.W_EXACT] = 1.0
    W[mpc.W_REIG] = 1.0
    T_exact = solve_ours(ctrl, x0, z0, tau0, c_no, phase, XD, PD, W)
    args = (x0, z0, c_no, phase, XD, PD, W, ctrl.P, ctrl.vx, ctrl.vv)
    J_f, J_e = reference_cost(T_frozen, *args), reference_cost(T_exact, *args)
    assert J_e <= J_f * (1 + 1e-12)
    assert J_f < 1.05 * J_e  # within 5 % of the optimal cost
    assert abs(T_frozen[0] - T_exact[0]) < 0.01  # the applied input: within 1 % of tau_max
    assert np.max(np.abs(T_frozen - T_exact)) < 0.1  # the tail of the horizon: within 10 %
    assert np.max(np.abs(T_frozen - T_exact)) > 1e-4  # but it is not the same solution


def test_first_iteration_is_consistent_and_termination_rule(machine, params):
    """After the forward integration the defects vanish; dtau_max stops the iterations."""
    ctrl = make_ctrl(machine, params)
    W = paper_W(ctrl)
    x0 = np.array([0.1 / W[mpc.W_XREF], 40 * BAR / W[mpc.W_PREF], -1200 * RPM / W[mpc.W_NREF]])
    XD = np.full(ctrl.N + 1, x0[0])
    W[mpc.W_NIT] = 1
    solve_ours(
        ctrl, x0, -0.2, np.full(ctrl.N, -0.2), 1e-26, mpc.PHASE_FILL, XD, np.zeros(ctrl.N + 1), W
    )
    np.testing.assert_allclose(ctrl.C[1:], 0.0, atol=1e-15)  # (31)-(33) with c = 0
    assert ctrl.info[mpc.F_ITER] == 1
    W[mpc.W_NIT] = 50
    W[mpc.W_DTAU] = 0.004
    solve_ours(
        ctrl, x0, -0.2, np.full(ctrl.N, -0.2), 1e-26, mpc.PHASE_FILL, XD, np.zeros(ctrl.N + 1), W
    )
    assert ctrl.info[mpc.F_CONVERGED] == 1.0
    assert ctrl.info[mpc.F_DTAU] <= 0.004
    assert 1 <= ctrl.info[mpc.F_ITER] < 50


def test_delay_compensation_is_explicit_euler_over_n_td(machine):
    """Eq. (21) by hand: three Euler steps of (11a), (11b) with the sent setpoints."""
    P = M.pack_machine(machine)
    NPH = np.array([-900.0, -1000.0, -1100.0]) * RPM
    _, _, c_no = M.steady_state(P, 0.08, -0.06, p_h=40 * BAR)
    out = np.empty(3)
    mpc.delay_compensation(0.08, 40 * BAR, c_no, NPH, P, 1e-3, out, np.empty(3), np.empty(3))
    x = np.array([0.08, 40 * BAR, 0.0])
    for n in NPH:
        x[2] = n
        f = M.reduced_rhs_py(x, 0.0, c_no, P)
        x[:2] += 1e-3 * f[:2]
    assert out[0] == pytest.approx(x[0], rel=1e-14)
    assert out[1] == pytest.approx(x[1], rel=1e-14)
    assert out[2] == NPH[-1]  # n_p of the prediction = n_p,k-1^d
    assert out[0] < 0.08  # it moved


def closed_loop(machine, scenario_name, mold_name=None, seed=1, ctrl_params=None):
    """The offline simulation (the HIL cycle schedule through the frame codec)."""
    sc = load_scenario(scenario_name)
    mold = load_mold(mold_name or sc.mold or "plate")
    ctrl = mpc.MPCController(machine, sc, ctrl_params or load_controller("mpc"))
    res = simulate(machine, mold, sc, ctrl, seed=seed)
    c = res.columns
    a = np.column_stack(
        [
            c["x_s_true"],
            c["v_s_true"],
            c["v_d"],
            c["p_h_true"],
            np.nan_to_num(c["p_d"]),
            c["phase"],
            c["n_p_d"],
            c["iterations"],
            c["t_pack"],
        ]
    )
    return sc, a


def test_closed_loop_form_injection_smoke(machine):
    """Filling tracks v_s^d where it can, respects p_h^max within 5 bar; packing holds p_h^d."""
    sc, a = closed_loop(machine, "form-injection")
    fill, pack = a[:, 5] == 0, a[:, 5] == 1
    assert fill.any() and pack.any() and a[-1, 5] == 2  # switched over and finished
    assert (a[fill, 3] - sc.p_limit).max() < 5 * BAR
    assert (a[fill, 2] - a[fill, 1]).max() < 5 * MM  # never much faster than desired
    assert np.abs(a[:, 6]).max() <= machine.drive.n_max * 1.02
    last = pack & (a[:, 8] > a[pack, 8].max() - 0.5)
    assert np.abs(a[last, 3] - a[last, 4]).mean() < 0.3 * BAR  # no steady-state error
    assert a[:, 7].max() <= 10


def test_closed_loop_melt_cushion_holds_packing_steps(machine):
    sc, a = closed_loop(machine, "melt-cushion-stiff")
    pack = a[:, 5] == 1
    assert pack.any()
    # the end of each step of the step-like profile is settled
    t = a[:, 8]
    # the MPC previews p_h^d over its horizon N T_p + N_td T_s = 63 ms and starts each step
    # early (as a preview controller should), so "settled" is judged before the preview
    preview = 0.063
    for t_end in (0.8, 1.6, 2.4):
        w = pack & (t > t_end - preview - 0.15) & (t <= t_end - preview)
        assert np.abs(a[w, 3] - a[w, 4]).mean() < 0.5 * BAR, t_end


def test_controller_is_deterministic_and_reports(machine, params):
    _, a = closed_loop(machine, "melt-cushion-stiff")
    _, b = closed_loop(machine, "melt-cushion-stiff")
    np.testing.assert_array_equal(a, b)
    ctrl = make_ctrl(machine, params)
    ctrl.step(Measurement(0, 0.12, 1e5, 0.0))
    info = ctrl.last
    assert info.iterations >= 1 and info.phase is Phase.FILL and np.isfinite(info.n_p_d)
    assert info.solve_us > 0.0


def test_line_search_closed_loop_runs_like_the_papers_scheme(machine, params):
    """The production iteration (line search, exact Jacobians) and App. B as printed (frozen,
    r = 0.95, dtau_max 0.4 %) drive the same cycle alike: they solve the same OCP, one to
    its optimum, one near it."""
    paper = dataclasses.replace(
        params,
        mpc=dataclasses.replace(
            params.mpc,
            iteration=IterationScheme.PAPER,
            jacobians=JacobianMode.FROZEN,
            dtau_max_norm=0.004,
        ),
    )
    sc, a = closed_loop(machine, "form-injection")
    _, b = closed_loop(machine, "form-injection", ctrl_params=paper)
    fill = a[:, 5] == 0
    assert (a[fill, 3] - sc.p_limit).max() < 5 * BAR
    n = min(len(a), len(b), 1500)
    a, b = a[:n], b[:n]
    # same behaviour to within a few mm/s of screw velocity
    assert np.abs(a[:, 1] - b[:, 1]).mean() < 3 * MM


def test_controller_step_allocates_no_arrays(tmp_path):
    """Per step, numba allocates nothing but the 2 meminfo wrappers of the array arguments."""
    import os
    import subprocess
    import sys

    script = tmp_path / "alloc.py"
    script.write_text(
        "from numba.core.runtime import rtsys\n"
        "from immhil.control import mpc\n"
        "from immhil.config import load_controller, load_machine, load_scenario\n"
        "from immhil.control.controller import Measurement\n"
        "m = load_machine('default'); sc = load_scenario('form-injection')\n"
        "c = mpc.MPCController(m, sc, load_controller('mpc'))\n"
        "for k in range(5): c.step(Measurement(k, 0.12, 5e5, -1.0))\n"
        "s0 = rtsys.get_allocation_stats()\n"
        "for k in range(5, 505): c.step(Measurement(k, 0.12 - k * 5e-5, 5e5 + k * 1e3, -10.0))\n"
        "s1 = rtsys.get_allocation_stats()\n"
        "print((s1.alloc - s0.alloc) / 500, (s1.free - s0.free) / 500)\n"
    )
    env = dict(os.environ, NUMBA_NRT_STATS="1")
    out = subprocess.run(
        [sys.executable, str(script)],
        env=env,
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    )
    alloc, free = map(float, out.stdout.split())
    assert alloc == 2.0  # one per array argument of mpc_core (CB, MB), nothing inside
    assert free == alloc  # and all released


def test_reports_cost_and_active_soft_constraints(machine, params):
    """Near the pressure limit the p_h penalty is active and reported; far from it, not."""
    ctrl = make_ctrl(machine, params, "form-injection-p40")
    W = ctrl.W
    S = np.array([W[mpc.W_XREF], W[mpc.W_PREF], W[mpc.W_NREF]])
    _, _, c_fill = M.steady_state(ctrl.P, 0.08, -0.08, p_h=45 * BAR)
    t = np.arange(ctrl.N + 1) * W[mpc.W_TS] * W[mpc.W_NP]
    reports = {}
    for name, p_h, n_p, v, cf in (
        ("at-limit", 41 * BAR, -1500 * RPM, 0.1, 0.5),
        ("far", 5 * BAR, -300 * RPM, 0.02, 1.0),
    ):
        x0 = np.array([0.08, p_h, n_p]) / S
        XD = (0.08 - 0.005 - v * t) / W[mpc.W_XREF]  # the reference asks for more speed
        solve_ours(
            ctrl,
            x0,
            -0.05,
            np.full(ctrl.N, -0.05),
            c_fill * cf,
            mpc.PHASE_FILL,
            XD,
            np.zeros(ctrl.N + 1),
            W,
        )
        reports[name] = (int(ctrl.info[mpc.F_ACTIVE]), ctrl.info[mpc.F_COST])
    assert reports["at-limit"][0] & mpc.ACTIVE_PH
    assert not reports["far"][0] & mpc.ACTIVE_PH
    assert reports["at-limit"][1] > 0.0 and reports["far"][1] > 0.0


class _Dropping:
    """Feeds the MPC the last measurement again in bursts of ``n`` cycles every ``every``
    cycles, marked held (``fresh=False``) or, for comparison, passed off as fresh."""

    def __init__(self, inner, every: int, n: int, mark: bool) -> None:
        self.inner, self.every, self.n, self.mark = inner, every, n, mark
        self.name = inner.name
        self.last = None
        self.logic = inner.logic

    def warm_up(self) -> None:
        self.inner.warm_up()

    @property
    def phase(self):
        return self.inner.phase

    def step(self, m):
        from immhil.control.controller import Measurement

        if self.last is not None and m.k % self.every >= self.every - self.n:
            h = self.last
            m = Measurement(m.k, h.x_s, h.p_h, h.n_p, h.tau_el, fresh=not self.mark)
        else:
            self.last = m
        return self.inner.step(m)


def test_held_measurements_are_predicted_over():
    """A held measurement (``fresh=False``) is replaced by the prediction: with 5 of every 25
    cycles held the MPC runs nearly as without losses, and much closer to that lossless run
    than if it took the held values for fresh ones."""
    from immhil.config import load_mold
    from immhil.control.factory import build_controller
    from immhil.experiments.sim import simulate

    machine = load_machine("default")
    sc = load_scenario("form-injection")
    mold = load_mold(sc.mold)

    def run(wrap):
        ctrl = build_controller("mpc", machine, sc)
        return simulate(machine, mold, sc, wrap(ctrl), seed=0)

    clean = run(lambda c: c)
    predicted = run(lambda c: _Dropping(c, 25, 5, mark=True))
    naive = run(lambda c: _Dropping(c, 25, 5, mark=False))

    def deviation(res):
        """RMS of the true screw velocity against the lossless run's, over the filling."""
        n = min(int((r.columns["phase"] == 0).sum()) for r in (res, clean))
        d = res.columns["v_s_true"][:n] - clean.columns["v_s_true"][:n]
        return float(np.sqrt(np.mean(d * d)))

    # measured (seed 0): RMS 0.14 mm/s predicted, 0.71 mm/s naive; mean |v_s - v_s^d| 4.54
    # clean, 4.55 predicted (the naive run's 4.45 is lower only because stale positions make
    # it push harder, with more pressure overshoot: 2.42 against 2.19 bar)
    assert deviation(predicted) < 0.4 * deviation(naive)
    e0, e1 = (r.metrics["truth"]["fill"]["mean_abs_v_error_mm_s"] for r in (clean, predicted))
    assert e1 < 1.05 * e0
    assert predicted.metrics["truth"]["fill"]["max_p_overshoot_bar"] < 5.0


@pytest.mark.parametrize("name", ["mpc-paper", "mpc"])
def test_velocity_bound_at_the_stage_start_removes_the_ramp_lag(machine, name):
    """(26) as printed bounds the Euler velocity of stage j (the velocity at x_s,j-1) by
    ``v_s^d(x_s,j)``, one stage further down a falling profile: the screw runs about
    ``|dv_s^d/dx_s| |v_s| T_p`` (5 1/s * 80 mm/s * 10 ms = 4 mm/s) slower than the profile on
    the 110 -> 60 mm/s ramp. Evaluated at the stage start, the lag is gone. The pressure limit
    is lifted to 100 bar so that only the velocity penalty shapes the ramp."""
    from immhil.config import VelocityBoundPoint

    sc = load_scenario("form-injection", overrides={"pressure_limit_bar": 100.0})
    mold = load_mold(sc.mold)
    lag = {}
    for point in VelocityBoundPoint:
        p = load_controller(name)
        p = dataclasses.replace(p, mpc=dataclasses.replace(p.mpc, vs_bound_at=point))
        c = simulate(machine, mold, sc, mpc.MPCController(machine, sc, p), seed=0).columns
        x = c["x_s_true"]
        ramp = (c["phase"] == 0) & (x > 66 * MM) & (x < 74 * MM)  # v_s^d falls 110 -> 60
        assert c["p_h_true"][ramp].max() < 90 * BAR  # the pressure limit plays no part
        lag[point] = (c["v_s_true"][ramp] - c["v_d"][ramp]).mean()  # > 0: slower than v_s^d
    # measured (seed 0): mpc-paper 4.79 -> 0.76 mm/s, mpc 4.30 -> 0.21 mm/s
    assert lag[VelocityBoundPoint.STAGE_END] > 3.0 * MM
    assert abs(lag[VelocityBoundPoint.STAGE_START]) < 1.5 * MM
    assert lag[VelocityBoundPoint.STAGE_END] - lag[VelocityBoundPoint.STAGE_START] > 2.5 * MM


def test_z0_is_the_latest_tau0_until_n_p_solves_exist(machine, params):
    """Remark 5: ``z_0|k = tau*_0|k-N_p``. In the first N_p samples of a cycle no such solution
    exists; the smoothness reference is then the latest one, ``tau*_0|k-1`` (Remark 3's
    "last MPC step"), not the torque at rest, so the torque can build up sample by sample."""
    ctrl = make_ctrl(machine, params)
    Np = params.mpc.N_p
    sc = ctrl.scenario
    tau0, z0 = [], []
    for k in range(3 * Np):
        x_s = sc.x_start - 1e-4 * k * k / 2  # the screw starts to move
        ctrl.step(Measurement(k, x_s, machine.hydraulics.p_0 + 1e4 * k, -5.0 * k / Np))
        tau0.append(ctrl.info[mpc.F_TAU0] / machine.drive.tau_max)
        z0.append(ctrl.info[mpc.F_Z0])
    assert z0[0] == pytest.approx(0.0, abs=0.02)  # at rest: the torque that holds p_0
    for k in range(1, Np):
        assert z0[k] == pytest.approx(tau0[k - 1], rel=1e-12)
    for k in range(Np, 3 * Np):
        assert z0[k] == pytest.approx(tau0[k - Np], rel=1e-12)
    assert len({round(t, 6) for t in tau0[:Np]}) == Np  # it did move every sample


def test_warm_up_loads_every_kernel_of_the_step_including_the_last_one():
    """The step after packing runs the estimator outside the MPC kernel; warm_up must load it
    too, or the run's last cycle pays the cache load (it showed as a 4-6 ms controller step)."""
    code = (
        "from immhil.config import load_machine, load_scenario\n"
        "from immhil.control.estimator import estimator_update\n"
        "from immhil.control.factory import build_controller\n"
        "m = load_machine('default'); sc = load_scenario('form-injection')\n"
        "c = build_controller('mpc', m, sc)\n"
        "assert not estimator_update.signatures\n"
        "c.warm_up()\n"
        "print(len(estimator_update.signatures))\n"
    )
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert int(r.stdout.strip()) >= 1


class _RecordingMPC(mpc.MPCController):
    """The controller, recording per step what its warm start was made from and the result."""

    def __init__(self, *args) -> None:
        super().__init__(*args)
        self.rows: list[tuple] = []

    def step(self, m: Measurement) -> float:
        last = tuple(v.copy() for v in (self.T, self.S, self.K, self.Phi, self.Gam, self.info))
        n_d = super().step(m)
        if self.phase is not Phase.DONE and self._k > 0:
            self.rows.append((last, self.T.copy(), self.tmp[3].copy(), self.info.copy()))
        return n_d


def _warm_starts(ctrl: _RecordingMPC) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per recorded step: the plain shift, the controller's warm start, the solution, and
    whether the step solved the same phase as the one before it."""
    plain, warm, sol, same = [], [], [], []
    a = 1.0 / ctrl.params.mpc.N_p
    for (T, S, K, Phi, Gam, info), T_sol, x0, info_now in ctrl.rows:
        plain.append(np.concatenate([T[:-1] + a * (T[1:] - T[:-1]), T[-1:]]))
        w = T.copy()
        phase = int(info_now[mpc.F_PHASE]) - 1
        mpc.warm_start(w, x0, info_now[mpc.F_Z0], phase, ctrl.W, S, K, Phi, Gam, info)
        warm.append(w)
        sol.append(T_sol)
        same.append(info[mpc.F_PHASE] == info_now[mpc.F_PHASE])
    return np.array(plain), np.array(warm), np.array(sol), np.array(same)


def test_the_predictor_starts_the_line_search_nearer_the_solution(machine, params):
    """The warm start's tangential predictor (mpc.warm_start): over the closed cycle the
    warm start is nearer the solution than the plain shift (the last QP's feedback on the
    change of x_0 and z_0); after switch-over, whose OCP is another, and with App. B as
    printed the warm start is the plain shift."""
    sc = load_scenario("form-injection")
    mold = load_mold(sc.mold or "plate")
    ctrl = _RecordingMPC(machine, sc, params)
    simulate(machine, mold, sc, ctrl, seed=1)
    plain, warm, sol, same = _warm_starts(ctrl)
    assert len(sol) > 2000 and same.sum() == len(same) - 1  # one phase change: switch-over
    d_plain = np.abs(plain - sol).max(axis=1)[same]
    d_warm = np.abs(warm - sol).max(axis=1)[same]
    assert np.median(d_warm) < 0.7 * np.median(d_plain)  # measured: 0.51
    assert (d_warm < d_plain).mean() > 0.65  # measured: 0.75
    np.testing.assert_array_equal(warm[~same], plain[~same])  # the first packing step
    paper = dataclasses.replace(
        params, mpc=dataclasses.replace(params.mpc, iteration=IterationScheme.PAPER)
    )
    ctrl = _RecordingMPC(machine, sc, paper)
    simulate(machine, mold, sc, ctrl, seed=1)
    plain, warm, _, _ = _warm_starts(ctrl)
    np.testing.assert_array_equal(warm, plain)


def test_the_velocity_gain_keeps_a_model_with_soft_oil_within_v_s_d():
    """The Monte-Carlo run that set Tab. II's worst case (seed 0, run 0: the model's beta_p,
    beta_ci 0.54, 0.52 of the plant's): the model's velocity (9) is 18 % low in the pressure
    steps, and with the bound alone the screw ran 11 mm/s beyond v_s^d. kappa_v scales the
    predicted velocity in (26) by measured / model (docs/mpc.md, "The velocity gain"); with
    the model right (nominal) it changes nothing that matters.
    Measured: 11.0 -> 5.5 mm/s; nominal 2.75 -> 2.75 mm/s and 0.468 -> 0.468 bar."""
    from immhil.experiments.montecarlo import draw_run, perturbed_machine

    plant = load_machine("default")
    sc = load_scenario("melt-cushion-soft")
    mold = load_mold(sc.mold)
    factors, noise = draw_run(0, 0, 0.5)
    tuned = load_controller("mpc")
    assert tuned.mpc.vs_gain_T_s > 0  # on in immhil's tuning
    out = {}
    for case, model in (("soft", perturbed_machine("default", factors)), ("nominal", plant)):
        for gain in (False, True):
            T = tuned.mpc.vs_gain_T_s if gain else 0.0
            p = dataclasses.replace(tuned, mpc=dataclasses.replace(tuned.mpc, vs_gain_T_s=T))
            m = simulate(model, mold, sc, mpc.MPCController(model, sc, p), plant=plant,
                         seed=noise).metrics  # fmt: skip
            v = max(m["fill"]["max_v_violation_mm_s"], m["pack"]["max_v_violation_mm_s"])
            out[case, gain] = (v, m["pack"]["mean_abs_p_error_bar"])
    assert out["soft", False][0] > 9.0  # the bound alone: the screw runs beyond v_s^d
    assert out["soft", True][0] < 7.1  # the paper's worst case
    assert out["nominal", True][0] <= out["nominal", False][0] + 0.25
    assert out["nominal", True][1] == pytest.approx(out["nominal", False][1], abs=0.005)


def test_the_velocity_gain_is_off_in_the_papers_tuning_and_checked_in_a_file(machine, tmp_path):
    from immhil.errors import ConfigError

    paper = load_controller("mpc-paper")
    assert paper.mpc.vs_gain_T_s == 0.0  # Tab. IV has none
    W = mpc.controller_vector(machine, paper, 80 * BAR)
    assert W[mpc.W_VSG] == 1.0 and W[mpc.W_VSG_T] == 0.0
    text = Path(load_controller("mpc").source).read_text()
    for old, new, key in (
        ("vs_gain_T_ms: 5.0", "vs_gain_T_ms: -1.0", "vs_gain_T_ms"),
        ("vs_gain_max: 1.5", "vs_gain_max: 0.9", "vs_gain_max"),
    ):
        assert old in text
        bad = tmp_path / f"{key}.yaml"
        bad.write_text(text.replace(old, new))
        with pytest.raises(ConfigError, match=key):
            load_controller(bad)
