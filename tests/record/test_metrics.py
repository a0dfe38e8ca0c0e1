"""Tests of the run metrics (Tab. I/II and the engineer's extras)."""

from __future__ import annotations

import numpy as np
import pytest

from immhil.record.metrics import compute_metrics, limit_line, phase_lines, screw_velocity
from immhil.units import BAR, MM

T_s = 1e-3


def test_screw_velocity_of_a_ramp_is_its_slope():
    x = 0.1 - 0.08 * np.arange(200) * T_s
    np.testing.assert_allclose(screw_velocity(x, T_s), -0.08, rtol=1e-9)


def test_screw_velocity_attenuates_position_noise():
    rng = np.random.default_rng(0)
    x = 0.1 + 2e-6 * rng.standard_normal(20000)
    v = screw_velocity(x, T_s)
    assert 0.4 * MM < v.std() < 1.0 * MM  # 2 um noise -> ~0.7 mm/s over +-2 ms
    raw = np.diff(x) / T_s
    assert v.std() < 0.3 * raw.std()


def test_metrics_of_synthetic_signals():
    n_fill, n_pack = 400, 300
    phase = np.r_[np.zeros(n_fill), np.ones(n_pack)].astype(int)
    t = np.arange(n_fill + n_pack) * T_s
    v = np.where(phase == 0, -0.095, 0.0)  # 5 mm/s faster than desired in filling
    x = 0.12 + np.cumsum(v) * T_s
    v_d = np.full(t.size, -0.09)
    p_h = np.where(phase == 0, 57 * BAR, 30.5 * BAR)  # 2 bar over 55 bar; 0.5 bar off 30
    p_h[n_fill + 10] = 28.8 * BAR  # one undershoot sample in packing
    p_d = np.where(phase == 1, 30 * BAR, 0.0)
    m = compute_metrics(
        T_s=T_s, phase=phase, x_s=x, p_h=p_h, v_d=v_d, p_d=p_d, p_limit=55 * BAR, v_s=v
    )
    assert m["fill"]["mean_abs_v_error_mm_s"] == pytest.approx(5.0)
    assert m["fill"]["max_v_violation_mm_s"] == pytest.approx(5.0)
    assert m["fill"]["max_p_overshoot_bar"] == pytest.approx(2.0)
    assert m["fill"]["duration_s"] == pytest.approx(0.4)
    assert m["pack"]["mean_abs_p_error_bar"] == pytest.approx((299 * 0.5 + 1.2) / 300)
    assert m["pack"]["max_v_violation_mm_s"] == pytest.approx(0.0)
    ex = m["extra"]
    assert ex["switchover_time_s"] == pytest.approx(0.4)
    assert ex["pack_p_overshoot_bar"] == pytest.approx(1.2)  # 57 -> below 30 by 1.2 bar
    assert ex["pack_settling_time_s"] == pytest.approx(0.011)


def _settling_of(p_h: np.ndarray, p_d: np.ndarray) -> float | None:
    n = p_h.size
    phase = np.r_[np.zeros(10), np.ones(n - 10)].astype(int)
    m = compute_metrics(
        T_s=T_s, phase=phase, x_s=np.zeros(n), p_h=p_h, v_d=np.zeros(n), p_d=p_d,
        p_limit=1e9, v_s=np.zeros(n),
    )  # fmt: skip
    return m["extra"]["pack_settling_time_s"]


def test_settling_tolerates_anticipating_the_next_step_but_not_leaving_the_band():
    """Packing at 30 bar (cycles 10-209), then 60 bar: settled after 20 cycles. Rising toward
    60 bar in the last 30 cycles before the step is anticipation (still settled at 0.020 s);
    falling away from it there, or rising while the profile's next value is lower, is not."""
    n = 400
    p_d = np.r_[np.zeros(10), np.full(200, 30.0), np.full(n - 210, 60.0)] * BAR
    base = np.where(np.arange(n) < 30, 35.0 * BAR, p_d)  # 5 bar off for the first 20 cycles
    base[:10] = 35.0 * BAR
    assert _settling_of(base, p_d) == pytest.approx(0.020)
    early = base.copy()
    early[180:210] = np.linspace(31.0, 45.0, 30) * BAR  # leaves the band upward, toward 60
    assert _settling_of(early, p_d) == pytest.approx(0.020)
    away = base.copy()
    away[180:210] = np.linspace(29.0, 20.0, 30) * BAR  # leaves it downward: not settled
    assert _settling_of(away, p_d) is None
    down = p_d.copy()
    down[210:] = 10.0 * BAR  # the next value is lower: the same rise is no anticipation
    assert _settling_of(early, down) is None


def test_no_violation_when_slower_than_desired():
    phase = np.zeros(100, dtype=int)
    v = np.full(100, -0.05)
    m = compute_metrics(
        T_s=T_s,
        phase=phase,
        x_s=np.cumsum(v) * T_s,
        p_h=np.full(100, 40e5),
        v_d=np.full(100, -0.06),
        p_d=np.zeros(100),
        p_limit=55e5,
        v_s=v,
    )
    assert m["fill"]["max_v_violation_mm_s"] == 0.0
    assert m["fill"]["mean_abs_v_error_mm_s"] == pytest.approx(10.0)
    assert m["fill"]["max_p_overshoot_bar"] == 0.0


def test_a_phase_that_never_ran_has_no_metrics_not_zeros():
    """A run stopped in filling has no ``pack`` block and no switch-over extras; its filling
    metrics are those of the same cycles in a run that went on into packing."""
    n = 300
    v = np.full(n, -0.1)
    x = 0.12 + np.cumsum(v) * T_s
    args = dict(T_s=T_s, x_s=x, p_h=np.full(n, 50 * BAR), v_d=np.full(n, -0.09),
                p_d=np.zeros(n), p_limit=55 * BAR, v_s=v)  # fmt: skip
    stopped = compute_metrics(phase=np.zeros(n, dtype=int), **args)
    assert "pack" not in stopped and "switchover_time_s" not in stopped["extra"]
    assert stopped["fill"]["mean_abs_v_error_mm_s"] == pytest.approx(10.0)
    assert stopped["fill"]["duration_s"] == pytest.approx(0.3)
    on = compute_metrics(phase=np.r_[np.zeros(200), np.ones(100)].astype(int), **args)
    assert on["pack"]["duration_s"] == pytest.approx(0.1)
    assert on["fill"]["mean_abs_v_error_mm_s"] == stopped["fill"]["mean_abs_v_error_mm_s"]
    lines = phase_lines(stopped)
    assert lines[1] == "packing  never reached: no packing metrics"
    assert lines[0].startswith("filling  0.300 s: mean |v_s - v_s^d| 10.00 mm/s")
    assert phase_lines(on)[1].startswith("packing  0.100 s: mean |p_h - p_h^d| ")
    assert phase_lines({}) == []  # no cycle ran


def test_limit_line_names_only_the_limits_that_were_exceeded():
    assert limit_line({}) is None
    ok = {"n_p_limit_violation_rpm": 0.0, "dn_p_beyond_ramp_rpm_s": 0.0}
    assert limit_line(ok) == "drive limits: measured speed and torque within them"
    # the speed loop catching up its ramp (every clean run): said as such, no limit broken
    ramp = dict(ok, dn_p_beyond_ramp_rpm_s=6760.0, tau_el_limit_violation_Nm=0.0)
    assert limit_line(ramp) == (
        "drive limits: measured speed and torque within them; the speed loop accelerated the "
        "pump up to 6760 rpm/s beyond the drive's ramp, catching up its reference"
    )
    bad = dict(ok, n_p_limit_violation_rpm=12.0)
    assert limit_line(bad) == "drive limits (measured): |n_p| over n_max by 12 rpm"
