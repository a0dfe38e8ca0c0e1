"""tools/packing_bound.py: the idealised plant's least packing error bounds real controllers."""

from __future__ import annotations

import json

import pytest

from tools import packing_bound


@pytest.mark.parametrize("scenario", ["melt-cushion-soft", "melt-cushion-stiff"])
@pytest.mark.parametrize("controller", ["mpc", "soa"])
def test_the_bound_is_below_the_controllers_error_in_every_window(
    scenario: str, controller: str, capsys: pytest.CaptureFixture
) -> None:
    """No controller beats the LP on the idealised plant (no delay, no lag, no noise) in any
    transient; the received pressure carries the sensor noise on top of the true one."""
    assert packing_bound.main(["--scenario", scenario, "--controller", controller, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    rows = list(out["windows"].values()) + [out["mean_abs_p_error_bar"]]
    assert len(rows) == 4  # the switch-over, two steps, the whole packing
    for r in rows:
        assert 0.0 < r["bound"] < r["true"] <= r["received"] + 0.01
    assert out["k_bar_per_mm"] > 0.0 and out["g_mm_s_per_rpm"] > 0.0
    a_lo, a_hi = out["a_mm_s2"]
    assert a_lo < 0.0 < a_hi


def test_a_margin_on_v_s_d_lowers_the_bound(capsys: pytest.CaptureFixture) -> None:
    assert packing_bound.main(["--json"]) == 0
    strict = json.loads(capsys.readouterr().out)
    assert packing_bound.main(["--json", "--v-margin", "6.5"]) == 0
    loose = json.loads(capsys.readouterr().out)
    assert loose["v_min_mm_s"] == strict["v_min_mm_s"] - 6.5
    steps = [k for k in strict["windows"] if k.startswith("step at 0.8")]
    assert steps, strict["windows"]
    # only the forward step rides v_s^d: it gets faster, the others stay
    assert loose["windows"][steps[0]]["bound"] < strict["windows"][steps[0]]["bound"] - 0.005
    assert loose["mean_abs_p_error_bar"]["bound"] < strict["mean_abs_p_error_bar"]["bound"]


def test_a_scenario_whose_mold_takes_melt_is_refused(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as e:
        packing_bound.main(["--scenario", "form-injection"])
    assert e.value.code == 2
    assert "closed nozzle only" in capsys.readouterr().err
