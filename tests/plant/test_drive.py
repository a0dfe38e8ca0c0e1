"""Tests of the drive (delay line, reference ramp, speed PI) and the injection unit object."""

from __future__ import annotations

import numpy as np
import pytest

from immhil.config import load_machine, load_mold
from immhil.plant.drive import (
    N_DRIVE_STATE,
    S_ENABLED,
    S_INT,
    S_NACT,
    S_NREF,
    InjectionUnit,
    drive_pi,
    pack_drive,
)
from immhil.units import BAR, MM, RPM


@pytest.fixture(scope="module")
def machine():
    return load_machine("default")


def unit(machine, mold="plate", x_start=120 * MM, **kw) -> InjectionUnit:
    return InjectionUnit(machine, load_mold(mold), x_start, **kw)


def run(u: InjectionUnit, setpoints) -> np.ndarray:
    """SYNC order: advance, sample, latch. Rows: x_s, p_h, n_p, tau_el, n_ref, active."""
    rows = []
    for sp in setpoints:
        u.advance()
        s = u.sample()
        u.latch(sp)
        rows.append((s.x_s, s.p_h, s.n_p, s.tau_el, s.n_demand, u.active_setpoint))
    return np.array(rows)


@pytest.mark.parametrize("D", [0, 1, 2, 5])
def test_setpoint_latched_at_k_is_active_at_k_plus_D(machine, D):
    u = unit(machine, delay_cycles=D)
    seq = [-(i + 1) * 0.1 for i in range(20)]
    active = run(u, seq)[:, 5]
    for k in range(20):
        expected = seq[k - D] if k >= D else 0.0
        assert active[k] == pytest.approx(expected)


def test_reference_ramp_respects_asymmetric_slew_limits(machine):
    d = machine.drive
    u = unit(machine, delay_cycles=0)
    out = run(u, [-d.n_max] * 100 + [0.0] * 100)
    n_ref = out[:, 4]
    rate = np.diff(n_ref) / d.T_s
    assert rate.min() >= d.dn_min * (1 + 1e-9)
    assert rate.max() <= d.dn_max * (1 + 1e-9)
    # both limits are actually reached (so the test sees them bind)
    assert rate.min() == pytest.approx(d.dn_min, rel=1e-6)
    assert rate.max() == pytest.approx(d.dn_max, rel=1e-6)
    assert d.dn_max != -d.dn_min  # the default machine's limits are asymmetric


def test_the_speed_loop_catches_up_its_ramp_faster_than_the_ramp(machine):
    """dn_min..dn_max bound the ramped reference; the speed follows through the PI, lags at
    the start of a ramp and then accelerates beyond the ramp's rate to catch up (6760 rpm/s
    beyond it in the form-injection cycle, docs/mpc.md): the metrics report that as the
    speed loop's, not as a drive limit broken (issue 28)."""
    from immhil.record.metrics import compute_metrics, limit_line

    d = machine.drive
    u = unit(machine, mold="melt-cushion", delay_cycles=0)  # closed nozzle: the screw stays
    out = run(u, [-1000 * RPM] * 60)
    n_p, n_ref = out[:, 2], out[:, 4]
    assert (np.diff(n_ref) / d.T_s).min() >= d.dn_min * (1 + 1e-9)  # the ramp keeps its limit
    beyond = (d.dn_min - (np.diff(n_p) / d.T_s).min()) / RPM
    assert beyond > 100.0  # the speed goes beyond it while it catches up
    n = n_p.size
    m = compute_metrics(
        T_s=d.T_s, phase=np.zeros(n, int), x_s=out[:, 0], p_h=out[:, 1], v_d=np.zeros(n),
        p_d=np.zeros(n), p_limit=1e9, n_p=n_p, tau_el=out[:, 3], machine=machine,
    )  # fmt: skip
    assert m["extra"]["dn_p_beyond_ramp_rpm_s"] == pytest.approx(beyond)
    line = limit_line(m["extra"])
    assert line.startswith("drive limits: measured speed and torque within them; the speed loop")
    assert "outside its limits" not in line


def test_speed_reference_clamped_to_n_max(machine):
    u = unit(machine, delay_cycles=0)
    out = run(u, [-3.0 * machine.drive.n_max] * 300)
    assert np.abs(out[:, 4]).max() == pytest.approx(machine.drive.n_max)


def test_pi_tracks_a_constant_setpoint_without_steady_state_error(machine):
    u = unit(machine, delay_cycles=2)
    n_d = -1200 * RPM
    out = run(u, [n_d] * 400)
    assert out[-1, 2] == pytest.approx(n_d, abs=0.01 * RPM * 100)  # within 1 rpm
    assert out[-1, 1] > 10 * BAR  # against a real load (plate mold)


def test_torque_limit_binds_against_a_closed_nozzle(machine):
    """Against a closed nozzle the pressure rises until the torque limit holds the pump."""
    u = unit(machine, mold="melt-cushion", x_start=90 * MM, delay_cycles=0)
    tau_max = machine.drive.tau_max
    out = run(u, [-1000 * RPM] * 2500)
    assert np.abs(out[:, 3]).max() <= tau_max + 1e-9
    assert out[-1, 3] == pytest.approx(-tau_max)  # the limit binds
    # and holds the pressure the motor torque can hold, eq. (6) in steady state
    p = machine.pump
    p_hold = machine.hydraulics.p_0 + tau_max * 2 * np.pi * p.eta_hm / p.V_th
    assert out[-1, 1] == pytest.approx(p_hold, rel=0.02)


def test_set_limits_changes_the_limits_the_drive_applies(machine):
    """A lower speed limit set at run time clamps the reference like the machine's own."""
    u = unit(machine, delay_cycles=0)
    u.set_limits(n_max=0.5 * machine.drive.n_max)
    out = run(u, [-3.0 * machine.drive.n_max] * 300)
    assert np.abs(out[:, 4]).max() == pytest.approx(0.5 * machine.drive.n_max)


@pytest.mark.parametrize(
    "bad", [{"n_max": -1.0}, {"dn_min": 1.0}, {"T_s": float("nan")}, {"delay_cycles": -1}]
)
def test_set_limits_rejects_a_bad_value_and_changes_nothing(machine, bad):
    from immhil.errors import ConfigError

    u = unit(machine)
    before = (u.DP.copy(), u.T_s, u.delay_cycles)
    with pytest.raises(ConfigError):
        u.set_limits(tau_max=1.0, **bad)  # the valid tau_max is not applied either
    assert np.array_equal(u.DP, before[0]) and (u.T_s, u.delay_cycles) == before[1:]


def test_anti_windup_stops_integrating_in_saturation(machine):
    """Locked rotor, large speed error: the torque saturates and the integrator stays put."""
    DP = pack_drive(machine)
    DS = np.zeros(N_DRIVE_STATE)
    DS[S_ENABLED] = 1.0
    n_d = -1000 * RPM
    DS[S_NACT] = n_d
    DS[S_NREF] = n_d  # reference already at the target
    h = machine.drive.T_s / machine.drive.substeps
    taus = [drive_pi(DS, 0.0, h, DP) for _ in range(4000)]  # 1 s at the limit
    assert taus[-1] == pytest.approx(-machine.drive.tau_max)
    assert abs(DS[S_INT]) < 0.05 * machine.drive.tau_max
    # a target the proportional part alone can meet: the torque leaves saturation at once
    DS[S_NACT] = DS[S_NREF] = -5 * RPM
    assert abs(drive_pi(DS, 0.0, h, DP)) < machine.drive.tau_max


def test_unit_rejects_non_finite_setpoint(machine):
    u = unit(machine)
    with pytest.raises(ValueError, match="finite"):
        u.latch(float("nan"))


def test_noise_is_seeded_and_reproducible(machine):
    a = unit(machine, seed=7)
    b = unit(machine, seed=7)
    c = unit(machine, seed=8)
    for u in (a, b, c):
        u.advance()
    sa, sb, sc = (u.noisy(u.sample()) for u in (a, b, c))
    assert sa == sb
    assert sa != sc
    assert abs(sa[0] - a.sample().x_s) < 10 * machine.sensors.x_noise


def test_ramp_state_starts_at_rest(machine):
    u = unit(machine)
    assert u.DS[S_NREF] == 0.0 and u.sample().p_h == pytest.approx(machine.hydraulics.p_0)


def test_torque_off_coasts_and_enabling_again_is_bumpless(machine):
    u = unit(machine, delay_cycles=0)
    run(u, [-1000 * RPM] * 300)
    u.set_enabled(False)
    assert not u.enabled
    out = run(u, [-1000 * RPM] * 200)  # setpoints are ignored while disabled
    assert np.all(out[:, 3] == 0.0)  # no torque
    assert abs(out[-1, 2]) < abs(out[0, 2])  # the pump coasts down against the pressure
    u.set_enabled(True)
    out = run(u, [out[-1, 2]] * 3)  # re-enable at the current speed
    assert abs(out[0, 3]) < 0.2 * machine.drive.tau_max  # no torque jump


def test_quick_stop_ramps_to_zero_and_discards_the_delay_line(machine):
    d = machine.drive
    u = unit(machine, delay_cycles=2)
    run(u, [-1500 * RPM] * 300)
    u.latch(-2000 * RPM)  # still in the delay line
    u.quick_stop()
    out = run(u, [0.0] * 200)
    n_ref = out[:, 4]
    assert np.all(np.diff(n_ref) / d.T_s <= d.dn_max * (1 + 1e-9))  # ramped, not stepped
    assert n_ref.min() > -1500 * RPM - 1e-9  # the -2000 rpm setpoint never became active
    assert abs(out[-1, 2]) < 10 * RPM
