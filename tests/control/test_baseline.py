"""Tests of the industrial baseline (SOA) controller and its config, in closed loop.

Every closed-loop test runs the complete plant with the drive (immhil.plant.drive.InjectionUnit) in
the SYNC order of docs/design.md section 2: advance, sample, controller step, latch. Velocities are
the true plant velocities, desired values are evaluated at the true screw position. The figures
in the comments are what these runs measured (default machine, no sensor noise unless stated).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

import immhil
from immhil.config import (
    MPCParams,
    SOAParams,
    load_controller,
    load_machine,
    load_mold,
    load_scenario,
)
from immhil.control.baseline import ActiveLoop, SOAController
from immhil.control.controller import Measurement
from immhil.control.references import Phase
from immhil.errors import ConfigError
from immhil.plant.drive import InjectionUnit
from immhil.units import BAR, MM, RPM

SOA_YAML = Path(immhil.__file__).resolve().parent.parent / "configs" / "controllers" / "soa.yaml"
LOOPS = list(ActiveLoop)


@dataclasses.dataclass(frozen=True)
class Run:
    """Signals of one closed-loop run, one row per cycle (SI)."""

    k: np.ndarray
    x_s: np.ndarray
    v_s: np.ndarray  # true screw velocity
    v_d: np.ndarray  # v_s^d at the true position
    p_h: np.ndarray
    n_sp: np.ndarray  # setpoint returned by the controller
    phase: np.ndarray  # 0 fill, 1 pack, 2 done
    loop: np.ndarray  # index into LOOPS
    p_d: np.ndarray  # p_h^max in filling, p_h^d(t) in packing
    n_max: float
    p_limit: float
    T_s: float
    k_switch: int

    @property
    def fill(self) -> np.ndarray:
        return self.phase == 0

    @property
    def pack(self) -> np.ndarray:
        return self.phase == 1


def closed_loop(
    scenario: str,
    *,
    scenario_overrides: dict[str, Any] | None = None,
    seed: int | None = None,
    extra_cycles: int = 0,
    t_max: float = 12.0,
) -> Run:
    """Run one injection cycle of ``scenario`` (its default mold) with the SOA controller.

    Stops ``extra_cycles`` after the phase logic reports DONE (or after ``t_max``).
    """
    machine = load_machine("default")
    scen = load_scenario(scenario, overrides=scenario_overrides)
    unit = InjectionUnit(machine, load_mold(scen.mold), scen.x_start, seed=seed)
    ctrl = SOAController(machine, scen, load_controller("soa"))
    rows = []
    after_done = -1
    for k in range(int(round(t_max / machine.drive.T_s))):
        unit.advance()
        s = unit.sample()
        x_s, p_h = unit.noisy(s)
        n = ctrl.step(Measurement(k, x_s, p_h, s.n_p, s.tau_el))
        unit.latch(n)
        info = ctrl.last
        phase = ("fill", "pack", "done").index(info.phase.value)
        rows.append(
            (k, s.x_s, unit.v_s, ctrl.refs.v_d(s.x_s), s.p_h, n, phase, LOOPS.index(info.loop),
             info.p_d)
        )  # fmt: skip
        if info.phase is Phase.DONE:
            after_done += 1
            if after_done >= extra_cycles:
                break
    a = np.array(rows)
    sw = ctrl.switchover
    return Run(
        *(a[:, i] for i in range(9)),
        n_max=machine.drive.n_max,
        p_limit=scen.p_limit,
        T_s=machine.drive.T_s,
        k_switch=-1 if sw is None else sw.k,
    )


@functools.cache
def run_of(scenario: str, limit_bar: float | None = None, seed: int | None = None) -> Run:
    """Cached closed-loop runs (each one is used by several tests)."""
    ov = None if limit_bar is None else {"pressure_limit_bar": limit_bar}
    return closed_loop(scenario, scenario_overrides=ov, seed=seed, extra_cycles=50)


ALL_RUNS = [
    ("form-injection", None),
    ("form-injection", 150.0),
    ("form-injection-p40", None),
    ("melt-cushion-stiff", None),
    ("melt-cushion-soft", None),
]


# --------------------------------------------------------------------------------------------
# Closed loop
# --------------------------------------------------------------------------------------------


def test_form_injection_plate() -> None:
    r = run_of("form-injection")
    assert r.k_switch > 0 and r.phase[-1] == 2  # switch-over, then packing ran to its end
    fill, pack = r.fill, r.pack
    # mean |v_s - v_s^d| over the whole fill, including the planned acceleration at the start
    # (80 % of the drive's slew rate) and the pressure-limited end: 4.6 mm/s measured
    v_err = np.abs(r.v_s - r.v_d) / MM
    assert v_err[fill].mean() < 8.0
    # where the velocity loop is in charge, after the first 100 ms: 0.54 mm/s measured
    tracking = fill & (r.loop == LOOPS.index(ActiveLoop.VELOCITY)) & (r.k * r.T_s > 0.1)
    assert tracking.sum() > 300
    assert v_err[tracking].mean() < 1.5
    # the pressure overshoots the 55 bar limit when the limiter takes over: 4.7 bar measured
    assert (r.p_h[fill] - r.p_limit).max() / BAR < 8.0
    # packing holds 30 bar without steady-state error (0.0006 bar over the last 0.5 s)
    last = pack & (r.k > r.k[pack].max() - 0.5 / r.T_s)
    assert np.abs(r.p_h - r.p_d)[last].mean() / BAR < 0.3
    assert abs(r.p_h[pack][-1] - r.p_d[pack][-1]) / BAR < 0.02


def test_velocity_tracking_without_pressure_limit() -> None:
    # Pressure limit 150 bar: the velocity loop runs the whole fill (the limiter never acts).
    r = run_of("form-injection", 150.0)
    fill = r.fill
    assert not (r.loop[fill] == LOOPS.index(ActiveLoop.PRESSURE_LIMIT)).any()
    # mean |v_s - v_s^d| over the fill, start-up acceleration included: 3.6 mm/s measured
    assert np.abs(r.v_s - r.v_d)[fill].mean() / MM < 6.0
    # screw faster than v_s^d after the start: 4.0 mm/s at most measured
    after_start = fill & (r.k * r.T_s > 0.1)
    assert (r.v_d - r.v_s)[after_start].max() / MM < 8.0


def test_pressure_limiter_takes_over() -> None:
    r = run_of("form-injection-p40")
    fill = r.fill
    limiting = fill & (r.loop == LOOPS.index(ActiveLoop.PRESSURE_LIMIT))
    assert limiting.any()
    # The limiter acts only once p_h reaches the limit, and the drive slows the pump down at
    # dn_max only: 5.1 bar over the 40 bar limit measured (the paper's SOA: almost 10 bar).
    over = (r.p_h[fill] - r.p_limit).max() / BAR
    assert 0.5 < over < 10.0
    # ... then it holds the limit: over the last second of the fill (cavity filling up, flow
    # resistance rising) mean 0.32 bar, max 1.4 bar off the limit measured
    late = fill & (r.k > r.k_switch - 1.0 / r.T_s)
    dev = np.abs(r.p_h[late] - r.p_limit) / BAR
    assert dev.mean() < 0.6 and dev.max() < 3.0
    assert limiting[late].all()


def _settling(r: Run, t0: float, t1: float, band_bar: float) -> float:
    """Time after ``t0`` (since switch-over) from which |p_h - p_d| stays within the band."""
    t = (r.k - r.k_switch) * r.T_s
    seg = r.pack & (t >= t0) & (t < t1)
    outside = np.flatnonzero(np.abs(r.p_h[seg] - r.p_d[seg]) > band_bar * BAR)
    return 0.0 if outside.size == 0 else (outside[-1] + 1) * r.T_s


@pytest.mark.parametrize(
    "scenario",
    [
        # settling into +-1 bar measured for the steps to 30, 30 -> 60 and 60 -> 40 bar:
        "melt-cushion-stiff",  # 0.06, 0.23, 0.12 s
        "melt-cushion-soft",  # 0.04, 0.20, 0.10 s
    ],
)
def test_melt_cushion_steps_settle(scenario: str) -> None:
    r = run_of(scenario)
    assert r.k_switch > 0 and r.phase[-1] == 2
    t = (r.k - r.k_switch) * r.T_s
    for t0, t1 in [(0.0, 0.8), (0.81, 1.6), (1.61, 2.4)]:
        assert _settling(r, t0, t1, 1.0) < 0.4
        # no steady-state error: the last 50 ms of every step within 0.05 bar (< 0.001 bar
        # measured)
        end = r.pack & (t >= t1 - 0.05) & (t < t1)
        assert np.abs(r.p_h - r.p_d)[end].max() / BAR < 0.05
    # overshoot over the 60 bar step: 0.0 (stiff), 0.26 bar (soft) measured
    assert r.p_h[r.pack].max() / BAR < 61.0


@pytest.mark.parametrize(("scenario", "limit"), ALL_RUNS)
def test_setpoint_limits_and_done(scenario: str, limit: float | None) -> None:
    r = run_of(scenario, limit)
    assert np.all(np.abs(r.n_sp) <= r.n_max)
    done = r.phase == 2
    assert done.sum() >= 50
    assert np.all(r.n_sp[done] == 0.0)
    assert np.all(r.loop[done] == LOOPS.index(ActiveLoop.DONE))


@pytest.mark.parametrize(("scenario", "limit"), ALL_RUNS)
def test_bumpless_transfers(scenario: str, limit: float | None) -> None:
    r = run_of(scenario, limit)
    dn = np.abs(np.diff(r.n_sp)) / RPM
    ks = r.k_switch
    # switch-over: no jump from the filling setpoint (23-73 rpm per cycle measured in the five
    # cycles around it, against setpoints of 400-1300 rpm that a PI started from zero would
    # have to build up)
    assert dn[ks - 2 : ks + 3].max() < 150.0
    # limiter takeover and hand-back (max of two continuous signals): <= 38 rpm per cycle
    fill = r.fill
    for i in np.flatnonzero(np.diff(r.loop[fill]) != 0):
        assert dn[i - 1 : i + 2].max() < 100.0
    # nowhere in filling a step: 57 rpm per cycle at most (start of injection)
    assert dn[: ks - 1].max() < 100.0


def test_stable_with_sensor_noise() -> None:
    # seeded sensor noise (2 um position, 0.05 bar pressure): same performance, quiet setpoint
    r = run_of("form-injection", seed=7)
    ref = run_of("form-injection")
    assert (r.p_h[r.fill] - r.p_limit).max() / BAR < 8.0  # 4.7 bar measured
    last = r.pack & (r.k > r.k[r.pack].max() - 0.5 / r.T_s)
    assert np.abs(r.p_h - r.p_d)[last].mean() / BAR < 0.3  # 0.009 bar measured
    # setpoint noise in steady packing: std of the cycle-to-cycle change 1.7 rpm measured
    assert np.std(np.diff(r.n_sp[last])) / RPM < 5.0
    assert abs(r.k_switch - ref.k_switch) < 0.05 / r.T_s  # 1 cycle apart measured


def test_stale_frames_do_not_upset_the_velocity_estimate() -> None:
    machine = load_machine("default")
    scen = load_scenario("form-injection")
    ctrl = SOAController(machine, scen, load_controller("soa"))
    v = -0.05  # 50 mm/s, constant
    x0 = scen.x_start
    out = []
    for k in range(200):
        fresh = k % 7 != 3
        x = x0 + v * k * machine.drive.T_s
        out.append(ctrl.step(Measurement(k, x if fresh else x0, 2.0 * BAR, 0.0, 0.0, fresh)))
        if k > 100:
            assert ctrl.last.v_hat == pytest.approx(v, rel=1e-6)
    assert np.all(np.isfinite(out))


def test_controller_interface() -> None:
    machine = load_machine("default")
    scen = load_scenario("melt-cushion-stiff")
    ctrl = SOAController(machine, scen, load_controller("soa"))
    assert ctrl.name == "soa" and ctrl.phase is Phase.FILL and ctrl.last is None
    n = ctrl.step(Measurement(0, scen.x_start, 1.0 * BAR, 0.0))
    assert n < 0.0  # injects
    assert ctrl.last.loop is ActiveLoop.VELOCITY and ctrl.last.n_p_d == n
    with pytest.raises(TypeError, match="SOAParams"):
        SOAController(machine, scen, load_controller("mpc"))  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------


def _soa_raw() -> dict[str, Any]:
    return yaml.safe_load(SOA_YAML.read_text(encoding="utf-8"))


def _load_variant(tmp_path: Path, dotted: str, value: object) -> SOAParams:
    """Load soa.yaml with ``dotted`` set to ``value`` (``...`` deletes the key)."""
    data = copy.deepcopy(_soa_raw())
    *parents, last = dotted.split(".")
    node = data
    for key in parents:
        node = node[key]
    if value is ...:
        del node[last]
    else:
        node[last] = value
    path = tmp_path / "soa-variant.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return load_controller(path)  # type: ignore[return-value]


def test_soa_config_loads() -> None:
    c = load_controller("soa")
    assert isinstance(c, SOAParams) and c.type == "soa" and c.name == "soa"
    assert c.source.endswith("soa.yaml")
    assert c.velocity.kp == pytest.approx(11.0 * RPM / MM)
    assert c.velocity.ki == pytest.approx(1900.0 * RPM / MM)
    assert c.packing.kp == pytest.approx(90.0 * RPM / BAR)
    assert c.packing.ff_gain == pytest.approx(26.0 * BAR)
    assert c.measurement.T_v == pytest.approx(2.0e-3)
    assert c.planner.T_delay == pytest.approx(3.0e-3)
    assert isinstance(load_controller("mpc"), MPCParams)
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.velocity.kp = 1.0  # type: ignore[misc]


def test_soa_config_overrides() -> None:
    c = load_controller("soa", overrides={"packing": {"kp_rpm_per_bar": 60.0}})
    assert c.packing.kp == pytest.approx(60.0 * RPM / BAR)
    assert c.packing.ki == pytest.approx(1200.0 * RPM / BAR)  # merged, not replaced


@pytest.mark.parametrize(
    ("dotted", "value", "key", "text"),
    [
        ("velocity.kp_rpm_per_mm", 11.0, "velocity.kp_rpm_per_mm", "unknown key"),
        ("packing.kp_rpm_per_bar", ..., "packing.kp_rpm_per_bar", "missing required key"),
        ("pressure_limit.ki_rpm_per_bar_s", "fast", "pressure_limit.ki_rpm_per_bar_s", "number"),
        ("velocity.kp_rpm_per_mm_s", -11.0, "velocity.kp_rpm_per_mm_s", "> 0"),
        ("packing.ki_rpm_per_bar_s", -1200.0, "packing.ki_rpm_per_bar_s", ">= 0"),
        ("velocity.kd_rpm_per_mm_s2", -0.01, "velocity.kd_rpm_per_mm_s2", ">= 0"),
        ("measurement.pressure_filter_ms", -2.0, "measurement.pressure_filter_ms", ">= 0"),
        ("planner.accel_fraction", 1.2, "planner.accel_fraction", "(0, 1]"),
        ("packing.ff_gain_bar_per_rev", True, "packing.ff_gain_bar_per_rev", "boolean"),
        ("planner", [1, 2], "planner", "mapping"),
    ],
)
def test_soa_config_errors(
    tmp_path: Path, dotted: str, value: object, key: str, text: str
) -> None:
    with pytest.raises(ConfigError) as info:
        _load_variant(tmp_path, dotted, value)
    err = info.value
    assert err.key == key
    assert err.file is not None and "soa-variant.yaml" in err.file
    assert text in str(err)
    if value is not ...:
        assert err.value == value and repr(value) in str(err)


def test_controller_type_dispatch(tmp_path: Path) -> None:
    # a wrong type value in the file names the key and the value
    with pytest.raises(ConfigError) as info:
        _load_variant(tmp_path, "type", "sao")
    assert info.value.key == "type" and "'sao'" in str(info.value)
    assert "did you mean 'soa'" in str(info.value)
    # the type belongs to the file: an override cannot switch an SOA file to the MPC
    with pytest.raises(ConfigError) as info:
        load_controller("soa", overrides={"type": "mpc"})
    assert info.value.key == "type" and info.value.value == "mpc"
    # a file without type is an MPC file (older files); an SOA file needs its type
    with pytest.raises(ConfigError):
        _load_variant(tmp_path, "type", ...)
