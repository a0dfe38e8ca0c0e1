"""Tests of the offline simulation harness (the HIL cycle schedule through the codec)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from immhil.config import load_machine, load_mold, load_scenario
from immhil.control.factory import build_controller
from immhil.experiments.sim import simulate, write_run
from immhil.units import RPM, UM


class StepSetpoints:
    """A scripted controller: setpoint k * 1 rpm, so each latch is traceable."""

    name = "scripted"
    logic = None
    last = None

    def __init__(self, n: int) -> None:
        from immhil.control.references import Phase

        self._n = n
        self._k = -1
        self._phase = Phase.FILL
        self.seen = []

    @property
    def phase(self):
        from immhil.control.references import Phase

        return Phase.DONE if self._k >= self._n else self._phase

    def warm_up(self) -> None:
        pass

    def step(self, m):
        self._k = m.k
        self.seen.append(m)
        return -m.k * RPM


@pytest.fixture(scope="module")
def setup():
    machine = load_machine("default")
    sc = load_scenario("form-injection")
    return machine, load_mold("plate"), sc


def test_setpoint_of_cycle_k_is_latched_at_sync_k_plus_1(setup):
    machine, mold, sc = setup
    ctrl = StepSetpoints(50)
    res = simulate(machine, mold, sc, ctrl)
    # SYNC numbers start at 1 for cycle 0; the setpoint of cycle k is latched at SYNC k + 2
    assert res.latched_cycles[:5] == [2, 3, 4, 5, 6]
    assert res.columns["n_p_d"][10] == pytest.approx(-10 * RPM)


def test_drive_emulation_total_delay_is_one_plus_D(setup):
    """A setpoint computed from the samples of SYNC k governs the plant from t_{k+1+D}."""
    from immhil.bus.codec import FrameCodec
    from immhil.emulator.sync import DriveEmulation
    from immhil.gateway.decode import GatewayCodec

    machine, mold, sc = setup
    codec = FrameCodec.from_devices(rated_torque_Nm=machine.drive.tau_max)
    drive = DriveEmulation(machine, mold, codec, sc.x_start)
    gw = GatewayCodec(codec)
    D = machine.drive.delay_cycles
    active = []
    for k in range(12):
        drive.sync(k + 1)
        active.append(drive.unit.active_setpoint)  # governs [t_k, t_{k+1}] at the next SYNC
        drive.receive_setpoint(gw.setpoint(-(k + 1) * RPM, k + 1))
    # the setpoint of cycle k is active after SYNC k + 1 + D
    for k in range(12 - 1 - D):
        assert active[k + 1 + D] == pytest.approx(-(k + 1) * RPM)
    assert all(a == 0.0 for a in active[: 1 + D])


def test_measurements_pass_through_the_codec_quantisation(setup):
    machine, mold, sc = setup
    ctrl = StepSetpoints(200)
    simulate(machine, mold, sc, ctrl, seed=3)
    x = np.array([m.x_s for m in ctrl.seen])
    p = np.array([m.p_h for m in ctrl.seen])
    np.testing.assert_allclose(x / UM, np.round(x / UM), atol=1e-6)  # 1 um grid
    np.testing.assert_allclose(p / 1e3, np.round(p / 1e3), atol=1e-6)  # 0.01 bar grid


def test_same_seed_same_hash_other_seed_other_hash(setup):
    machine, mold, sc = setup
    runs = [
        simulate(machine, mold, sc, build_controller("mpc", machine, sc), seed=s)
        for s in (5, 5, 6)
    ]
    h = [r.metrics["setpoints_sha256"] for r in runs]
    assert h[0] == h[1] and h[0] != h[2]
    assert runs[0].metrics == runs[1].metrics | {"solver": runs[0].metrics["solver"]}


def test_write_run_files(setup, tmp_path):
    machine, mold, sc = setup
    res = simulate(machine, mold, sc, StepSetpoints(100))
    files = write_run(res, tmp_path, machine, "test")
    names = sorted(f.name for f in files)
    assert names == ["cycles.csv", "metrics.json", "run.png"]
    m = json.loads((tmp_path / "metrics.json").read_text())
    for key in (
        "controller",
        "scenario",
        "mold",
        "fill",
        "solver",
        "cycles",
        "deadline_misses",
        "setpoints_sha256",
    ):
        assert key in m
    assert "pack" not in m  # the scripted controller never packs: no packing metrics, not 0
    rows = (tmp_path / "cycles.csv").read_text().splitlines()
    assert len(rows) == res.metrics["cycles"] + 1
    assert rows[0].startswith("k,t_s,phase,x_s_mm,p_h_bar")


def test_progress_totals_are_the_nominal_cycles_until_a_run_takes_longer():
    """The progress bar's total is the scenario's nominal length (2761 cycles ran for an
    expected ~2760), not the bound with the filling timeout (11502)."""
    from immhil.control.references import expected_cycles, max_cycles

    sc = load_scenario("form-injection")
    k_max = max_cycles(sc, 1e-3, 10.0)
    expected = expected_cycles(sc, 1e-3, k_max)
    seen: list[tuple[int, int]] = []
    machine = load_machine("default")
    res = simulate(
        machine, load_mold("plate"), sc, build_controller("mpc", machine, sc), seed=0,
        progress=lambda k, total: seen.append((k, total)),
    )  # fmt: skip
    n = res.metrics["cycles"]
    assert abs(n - expected) < 0.05 * expected and expected < k_max / 2
    assert all(total == expected for k, total in seen if k < expected)
    assert all(k < total <= n + 1 for k, total in seen[:-1] if k >= expected)  # no jump
    assert seen[-1] == (n, n)  # the bar closes at the cycles that ran (it said 2700/2700)
