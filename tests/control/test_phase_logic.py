"""PhaseLogic: FILL -> PACK on the scenario's switch-over condition, PACK -> DONE after packing."""

from __future__ import annotations

import dataclasses

import pytest

from immhil.config import load_scenario
from immhil.config.scenario import Switchover, SwitchoverKind
from immhil.control.references import Phase, PhaseLogic

T_S = 1e-3


@pytest.mark.parametrize(
    ("kind", "value", "signal"),
    [
        # the screw moves forward 0.2 mm per cycle from 120 mm: at 40 mm at k = 400
        (SwitchoverKind.POSITION, 0.040, lambda k: (0.120 - 2e-4 * k, 1e5)),
        (SwitchoverKind.TIME, 0.400, lambda k: (0.120, 1e5)),
        # the pressure rises 0.1 bar per cycle: 40 bar at k = 400
        (SwitchoverKind.PRESSURE, 40e5, lambda k: (0.120, 0.1e5 * k)),
    ],
)
def test_each_kind_of_switchover_fires_once_at_its_threshold(kind, value, signal) -> None:
    sc = dataclasses.replace(load_scenario("form-injection"), switchover=Switchover(kind, value))
    logic = PhaseLogic(sc, T_S)
    phases = []
    for k in range(5000):
        x_s, p_h = signal(k)
        phases.append(logic.update(k, x_s, p_h))
        if phases[-1] is Phase.DONE:
            break
    assert phases[399] is Phase.FILL and phases[400] is Phase.PACK
    assert logic.switchover is not None and logic.switchover.k == 400
    assert logic.t_pack(410) == pytest.approx(10 * T_S)
    # packing lasts the scenario's 1.5 s, and the signal past its threshold never switches back
    assert phases.count(Phase.PACK) == round(sc.pack_duration / T_S)
    assert phases[-1] is Phase.DONE and Phase.FILL not in phases[400:]


def test_the_condition_is_not_met_a_cycle_early() -> None:
    sc = dataclasses.replace(
        load_scenario("form-injection"), switchover=Switchover(SwitchoverKind.PRESSURE, 40e5)
    )
    logic = PhaseLogic(sc, T_S)
    assert logic.update(0, 0.1, 40e5 - 1.0) is Phase.FILL
    assert logic.update(1, 0.1, 40e5) is Phase.PACK
