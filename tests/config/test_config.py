"""Tests of immhil.config: loading, SI conversion, validation and name resolution."""

from __future__ import annotations

import copy
import dataclasses
import math
from pathlib import Path
from typing import Any

import pytest
import yaml

import immhil
from immhil.config import (
    JacobianMode,
    MachineParams,
    MoldParams,
    MPCParams,
    ScenarioParams,
    SwitchoverKind,
    VelocityBoundPoint,
    available_configs,
    load_controller,
    load_machine,
    load_mold,
    load_scenario,
    resolve_config,
)
from immhil.errors import ConfigError

CONFIGS = Path(immhil.__file__).resolve().parent.parent / "configs"
LOADERS = {
    "machines": load_machine,
    "molds": load_mold,
    "scenarios": load_scenario,
    "controllers": load_controller,
}
_DELETE = object()


def _raw(kind: str, name: str) -> dict[str, Any]:
    return yaml.safe_load((CONFIGS / kind / f"{name}.yaml").read_text(encoding="utf-8"))


def _variant(raw: dict[str, Any], dotted: str, value: object) -> dict[str, Any]:
    """A deep copy of ``raw`` with ``dotted`` set to ``value`` (or deleted)."""
    data = copy.deepcopy(raw)
    *parents, last = dotted.split(".")
    node = data
    for key in parents:
        node = node[key]
    if value is _DELETE:
        del node[last]
    else:
        node[last] = value
    return data


def _write(tmp_path: Path, data: object, name: str = "bad.yaml") -> Path:
    path = tmp_path / name
    text = data if isinstance(data, str) else yaml.safe_dump(data, sort_keys=False)
    path.write_text(text, encoding="utf-8")
    return path


def _bad(tmp_path: Path, kind: str, name: str, dotted: str, value: object) -> ConfigError:
    """Load a shipped file with one key changed; return the ConfigError it must raise."""
    path = _write(tmp_path, _variant(_raw(kind, name), dotted, value))
    with pytest.raises(ConfigError) as info:
        LOADERS[kind](path)
    assert info.value.file == str(path)
    assert str(path) in str(info.value)
    return info.value


# --------------------------------------------------------------------------------------------
# Round trip of the shipped files
# --------------------------------------------------------------------------------------------

SHIPPED = sorted(p for kind in LOADERS for p in (CONFIGS / kind).glob("*.yaml"))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_shipped_config_loads(path: Path) -> None:
    params = LOADERS[path.parent.name](path)
    assert params.name == path.stem
    assert params.source == str(path)
    assert path.stem in available_configs(path.parent.name)
    assert LOADERS[path.parent.name](path.stem) == params  # by name as well


def test_expected_configs_are_shipped() -> None:
    assert {"default", "default-off30"} <= set(available_configs("machines"))
    assert {"plate", "late-rise", "thin-wall", "melt-cushion"} <= set(available_configs("molds"))
    assert {
        "form-injection",
        "form-injection-p50",
        "form-injection-p45",
        "form-injection-p40",
        "melt-cushion-stiff",
        "melt-cushion-soft",
    } <= set(available_configs("scenarios"))
    assert "mpc" in available_configs("controllers")


def test_default_machine_in_si() -> None:
    m = load_machine("default")
    assert isinstance(m, MachineParams)
    assert m.screw.D_s == pytest.approx(0.045)
    assert m.screw.A_ac == pytest.approx(1.5904e-3, rel=1e-3)
    assert m.screw.A_ci == pytest.approx(7.952e-3, rel=1e-3)
    assert m.screw.r_s == 5e-12
    assert m.screw.x_0 == 0.03
    assert m.screw.v_eps == 2e-3
    assert m.pump.V_th == 50e-6
    assert m.pump.c_vol == 1.5e-9
    assert m.polymer.beta_0 == 6.59e8
    assert m.polymer.beta_2 == -4.75e-9
    assert m.hydraulics.beta_p == 0.8e9
    assert m.hydraulics.V_ci0 == 1393e-6
    assert m.hydraulics.rho_K == 1.5e9
    assert m.drive.n_max == 50.0
    assert m.drive.dn_min == pytest.approx(-50000 / 60)
    assert m.drive.T_n == 0.02
    assert m.drive.T_s == 1e-3
    assert m.drive.delay_cycles == 2 and isinstance(m.drive.delay_cycles, int)
    assert m.sensors.x_noise == 2e-6
    assert m.reference.v_ref == 0.125


def test_off30_machine_is_off_by_30_percent() -> None:
    nominal, off = load_machine("default"), load_machine("default-off30")
    assert off.hydraulics.beta_p == pytest.approx(1.3 * nominal.hydraulics.beta_p)
    assert off.hydraulics.beta_ci == pytest.approx(0.7 * nominal.hydraulics.beta_ci)
    assert off.polymer.beta_0 == pytest.approx(1.3 * nominal.polymer.beta_0)
    assert off.pump.c_vol == pytest.approx(0.7 * nominal.pump.c_vol)
    assert off.pump.J_p == pytest.approx(1.3 * nominal.pump.J_p)
    same = dataclasses.replace(
        off,
        name=nominal.name,
        source=nominal.source,
        hydraulics=nominal.hydraulics,
        polymer=nominal.polymer,
        pump=nominal.pump,
    )
    assert same == nominal


def test_molds() -> None:
    plate = load_mold("plate")
    assert isinstance(plate, MoldParams)
    assert plate.p_ref == 450e5 and plate.q_ref == 76e-6
    assert plate.x_tab == (0.0, 0.024, 0.032, 0.08, 0.085, 0.15)  # stored ascending
    assert plate.k_tab == (0.05, 0.05, 1.4, 1.4, 2.0, 2.0)
    assert not plate.closed
    assert load_mold("melt-cushion").closed
    # 48 mm/s at p_ac - p0 = p_ref and k = 1 (reference doc's fit point)
    assert plate.q_ref / load_machine("default").screw.A_ac == pytest.approx(0.048, rel=5e-3)


def test_scenarios() -> None:
    s = load_scenario("form-injection")
    assert isinstance(s, ScenarioParams)
    assert s.x_start == 0.12
    assert s.v_x == (0.0, 0.065, 0.075, 0.12)
    assert s.v_v == (-0.06, -0.06, -0.11, -0.11)
    assert s.p_limit == 55e5
    assert s.switchover.kind is SwitchoverKind.POSITION and s.switchover.value == 0.025
    assert s.pack_t == (0.0, 1.5) and s.pack_p == (30e5, 30e5)
    assert s.pack_duration == 1.5  # default: last time of the profile
    assert s.mold == "plate"
    limits = [load_scenario(f"form-injection-p{p}").p_limit for p in (50, 45, 40)]
    assert limits == [50e5, 45e5, 40e5]
    stiff, soft = load_scenario("melt-cushion-stiff"), load_scenario("melt-cushion-soft")
    assert stiff.switchover.kind is SwitchoverKind.PRESSURE and stiff.switchover.value == 25e5
    assert stiff.x_start == pytest.approx(load_machine("default").screw.D_s / 2)
    assert soft.x_start == pytest.approx(2 * load_machine("default").screw.D_s)
    assert stiff.pack_p == (30e5, 30e5, 60e5, 60e5, 40e5, 40e5)
    assert stiff.mold == soft.mold == "melt-cushion"


def test_controller() -> None:
    c = load_controller("mpc-paper")  # Tab. III / Tab. IV as printed
    assert isinstance(c, MPCParams)
    assert c.type == "mpc" and c.name == "mpc-paper"
    assert c.estimator.lambda_p == 1000.0 and c.estimator.lambda_q_norm == 1400.0
    assert (c.mpc.N_p, c.mpc.N, c.mpc.N_td, c.mpc.N_it, c.mpc.Gamma_vs_stages) == (10, 6, 3, 10, 3)
    assert (c.mpc.Q_xs_norm, c.mpc.R_tau_norm, c.mpc.Gamma_ph_norm) == (0.1, 0.15, 20.0)
    assert c.mpc.e_s_max_norm == 0.3
    assert c.mpc.Gamma_tau_norm == 1e5 and c.mpc.dtau_max_norm == 0.004
    assert c.mpc.jacobians is JacobianMode.FROZEN
    assert c.mpc.vs_bound_at is VelocityBoundPoint.STAGE_END
    # immhil's default tuning: the same structure, its departures written in the file
    d = load_controller("mpc")
    assert d.name == "mpc" and d.estimator == c.estimator
    assert d.mpc.vs_bound_at is VelocityBoundPoint.STAGE_START
    assert (d.mpc.N_p, d.mpc.N, d.mpc.N_td) == (c.mpc.N_p, c.mpc.N, c.mpc.N_td)


def test_vs_bound_at_defaults_to_the_paper_and_rejects_unknown_points(tmp_path: Path) -> None:
    """A controller file without ``vs_bound_at`` (older files) means (26) as printed."""
    path = _write(tmp_path, _variant(_raw("controllers", "mpc"), "mpc.vs_bound_at", _DELETE))
    assert load_controller(path).mpc.vs_bound_at is VelocityBoundPoint.STAGE_END
    err = _bad(tmp_path, "controllers", "mpc", "mpc.vs_bound_at", "stage_middle")
    assert err.key == "mpc.vs_bound_at" and "'stage_middle'" in str(err)


# --------------------------------------------------------------------------------------------
# Bad input, one class per test
# --------------------------------------------------------------------------------------------


def test_unknown_key_suggests_nearest(tmp_path: Path) -> None:
    raw = _raw("machines", "default")
    raw["pump"]["V_th_cm"] = raw["pump"].pop("V_th_cm3")
    path = _write(tmp_path, raw)
    with pytest.raises(ConfigError) as info:
        load_machine(path)
    msg = str(info.value)
    assert info.value.key == "pump.V_th_cm"
    assert "pump.V_th_cm" in msg and "50.0" in msg
    assert "did you mean 'V_th_cm3'" in msg
    assert "allowed keys" in msg and "J_p_kg_m2" in msg


def test_unknown_top_level_key(tmp_path: Path) -> None:
    err = _bad(tmp_path, "scenarios", "form-injection", "pressure_limt_bar", 55.0)
    assert err.key == "pressure_limt_bar"
    assert "did you mean 'pressure_limit_bar'" in str(err)


def test_unknown_key_without_close_match(tmp_path: Path) -> None:
    err = _bad(tmp_path, "molds", "plate", "colour", "red")
    assert "did you mean" not in str(err)
    assert "allowed keys: name, p_ref_bar, q_ref_cm3_s, conductance" in str(err)


def test_missing_key(tmp_path: Path) -> None:
    err = _bad(tmp_path, "machines", "default", "pump.V_th_cm3", _DELETE)
    assert err.key == "pump.V_th_cm3"
    assert "pump.V_th_cm3" in str(err) and "missing" in str(err)


def test_missing_section(tmp_path: Path) -> None:
    err = _bad(tmp_path, "machines", "default", "drive", _DELETE)
    assert err.key == "drive" and "missing" in str(err)


@pytest.mark.parametrize("value", ["50", "abc", True, False, [50.0], None, {"a": 1}])
def test_wrong_type_for_number(tmp_path: Path, value: object) -> None:
    err = _bad(tmp_path, "machines", "default", "pump.V_th_cm3", value)
    assert err.key == "pump.V_th_cm3"
    assert "pump.V_th_cm3" in str(err)
    assert "must be a number" in str(err)
    if value is not None:
        assert repr(value) in str(err)


@pytest.mark.parametrize("value", [2.0, True, "2"])
def test_wrong_type_for_int(tmp_path: Path, value: object) -> None:
    err = _bad(tmp_path, "machines", "default", "drive.delay_cycles", value)
    assert "drive.delay_cycles" in str(err) and repr(value) in str(err)
    assert "integer" in str(err)


def test_wrong_type_for_str_and_enum(tmp_path: Path) -> None:
    err = _bad(tmp_path, "molds", "plate", "name", 42)
    assert err.key == "name" and "string" in str(err)
    err = _bad(tmp_path, "controllers", "mpc", "mpc.jacobians", "exakt")
    assert err.key == "mpc.jacobians" and "'exakt'" in str(err)
    assert "frozen, exact" in str(err) and "did you mean 'exact'" in str(err)


def test_section_must_be_mapping(tmp_path: Path) -> None:
    err = _bad(tmp_path, "machines", "default", "pump", [1, 2])
    assert err.key == "pump" and "mapping" in str(err)


@pytest.mark.parametrize(
    ("dotted", "value", "text"),
    [
        ("hydraulics.V_p_cm3", -2000.0, "> 0"),
        ("hydraulics.V_ci0_cm3", 0.0, "> 0"),
        ("screw.x_0_mm", 0.0, "> 0"),
        ("screw.d_s_Ns_m", -1.0, ">= 0"),
        ("polymer.n", 0.0, "(0, 1]"),
        ("polymer.n", 1.5, "(0, 1]"),
        ("pump.eta_hm", 1.2, "(0, 1]"),
        ("pump.c_vol_per_bar", -1e-4, ">= 0"),
        ("drive.dn_min_rpm_s", 100.0, "< 0"),
        ("drive.dn_max_rpm_s", -100.0, "> 0"),
        ("drive.delay_cycles", -1, ">= 0"),
        ("drive.substeps", 0, ">= 1"),
        ("sensors.x_noise_um", -1.0, ">= 0"),
        ("hydraulics.beta_p_bar", math.inf, "finite"),
        ("hydraulics.beta_p_bar", math.nan, "finite"),
    ],
)
def test_impossible_machine_value(tmp_path: Path, dotted: str, value: float, text: str) -> None:
    err = _bad(tmp_path, "machines", "default", dotted, value)
    assert err.key == dotted
    assert dotted in str(err) and text in str(err)
    if not math.isnan(value):
        assert repr(value) in str(err)


def test_zero_noise_and_negative_beta_2_allowed(tmp_path: Path) -> None:
    raw = _variant(_raw("machines", "default"), "sensors.x_noise_um", 0.0)
    raw = _variant(raw, "sensors.p_noise_bar", 0)
    raw = _variant(raw, "polymer.beta_2_per_bar", 1.0e-4)
    m = load_machine(_write(tmp_path, raw))
    assert m.sensors.x_noise == 0.0 and m.sensors.p_noise == 0.0
    assert m.polymer.beta_2 == 1e-9


def test_non_monotone_conductance(tmp_path: Path) -> None:
    table = [[150.0, 1.0], [45.0, 1.0], [50.0, 0.5], [0.0, 0.01]]
    err = _bad(tmp_path, "molds", "plate", "conductance", table)
    assert err.key == "conductance[2][0]"
    assert "conductance[2][0]" in str(err) and "50.0" in str(err) and "monotone" in str(err)


def test_repeated_conductance_position(tmp_path: Path) -> None:
    err = _bad(tmp_path, "molds", "plate", "conductance", [[150.0, 1.0], [150.0, 0.5]])
    assert err.key == "conductance[1][0]"


@pytest.mark.parametrize(
    ("table", "key", "text"),
    [
        ([[150.0, 1.0, 2.0], [0.0, 1.0]], "conductance[0]", "exactly 2"),
        ([[150.0, 1.0], [0.0, -0.1]], "conductance[1][1]", ">= 0"),
        ([[150.0, 1.0]], "conductance", "at least 2 rows"),
        ([[150.0, 1.0], [0.0, "x"]], "conductance[1][1]", "number"),
        ([[150.0, 1.0], 0.0], "conductance[1]", "exactly 2"),
        ("flat", "conductance", "list"),
    ],
)
def test_bad_conductance_table(tmp_path: Path, table: object, key: str, text: str) -> None:
    err = _bad(tmp_path, "molds", "plate", "conductance", table)
    assert err.key == key and key in str(err) and text in str(err)


def test_ascending_table_stored_as_is(tmp_path: Path) -> None:
    raw = _variant(_raw("molds", "plate"), "conductance", [[0.0, 0.0], [100.0, 1.0]])
    mold = load_mold(_write(tmp_path, raw))
    assert mold.x_tab == (0.0, 0.1) and mold.k_tab == (0.0, 1.0)


def test_non_monotone_velocity_profile(tmp_path: Path) -> None:
    profile = [[120.0, -110.0], [70.0, -110.0], [90.0, -60.0]]
    err = _bad(tmp_path, "scenarios", "form-injection", "velocity_profile", profile)
    assert err.key == "velocity_profile[2][0]" and "90.0" in str(err)


def test_positive_velocity_rejected(tmp_path: Path) -> None:
    profile = [[120.0, -110.0], [0.0, 60.0]]
    err = _bad(tmp_path, "scenarios", "form-injection", "velocity_profile", profile)
    assert err.key == "velocity_profile[1][1]" and "60.0" in str(err) and "<= 0" in str(err)


def test_two_switchover_kinds(tmp_path: Path) -> None:
    both = {"position_mm": 25.0, "time_s": 1.0}
    err = _bad(tmp_path, "scenarios", "form-injection", "switchover", both)
    assert err.key == "switchover" and "exactly one" in str(err)
    assert "position_mm" in str(err) and "time_s" in str(err)


def test_no_switchover_kind(tmp_path: Path) -> None:
    err = _bad(tmp_path, "scenarios", "form-injection", "switchover", {})
    assert err.key == "switchover" and "exactly one" in str(err) and "none" in str(err)


def test_unknown_switchover_kind(tmp_path: Path) -> None:
    err = _bad(tmp_path, "scenarios", "form-injection", "switchover", {"position_m": 0.025})
    assert err.key == "switchover.position_m" and "did you mean 'position_mm'" in str(err)


def test_switchover_time_and_bad_values(tmp_path: Path) -> None:
    raw = _variant(_raw("scenarios", "form-injection"), "switchover", {"time_s": 0.4})
    s = load_scenario(_write(tmp_path, raw))
    assert s.switchover.kind is SwitchoverKind.TIME and s.switchover.value == 0.4
    err = _bad(tmp_path, "scenarios", "form-injection", "switchover", {"time_s": -1.0})
    assert err.key == "switchover.time_s" and "-1.0" in str(err)
    err = _bad(tmp_path, "scenarios", "form-injection", "switchover", {"position_mm": 130.0})
    assert err.key == "switchover.position_mm" and "130.0" in str(err) and "x_start" in str(err)
    err = _bad(tmp_path, "scenarios", "melt-cushion-stiff", "switchover", {"pressure_bar": 90})
    assert err.key == "switchover.pressure_bar" and "pressure_limit_bar" in str(err)


@pytest.mark.parametrize(
    ("profile", "key"),
    [
        ([[0.1, 30.0], [1.5, 30.0]], "packing_profile[0][0]"),
        ([[0.0, 30.0], [1.5, 30.0], [1.0, 30.0]], "packing_profile[2][0]"),
        ([[1.5, 30.0], [0.0, 30.0]], "packing_profile[1][0]"),
        ([[0.0, 30.0], [1.5, 0.0]], "packing_profile[1][1]"),
    ],
)
def test_bad_packing_profile(tmp_path: Path, profile: list[list[float]], key: str) -> None:
    err = _bad(tmp_path, "scenarios", "form-injection", "packing_profile", profile)
    assert err.key == key and key in str(err)


def test_packing_duration(tmp_path: Path) -> None:
    raw = _variant(_raw("scenarios", "form-injection"), "packing_duration_s", 2.0)
    assert load_scenario(_write(tmp_path, raw)).pack_duration == 2.0
    err = _bad(tmp_path, "scenarios", "form-injection", "packing_duration_s", 1.0)
    assert err.key == "packing_duration_s" and "1.0" in str(err) and "1.5" in str(err)


def test_cross_field_cylinder_volume(tmp_path: Path) -> None:
    err = _bad(tmp_path, "machines", "default", "hydraulics.V_ci0_cm3", 1000.0)
    msg = str(err)
    assert err.key == "hydraulics.V_ci0_cm3" and err.value == 1000.0
    assert "hydraulics.V_ci0_cm3" in msg and "1000.0" in msg
    assert "x_max" in msg and "1192.8" in msg  # A_ci x_max in cm^3


def test_cross_field_bulk_modulus(tmp_path: Path) -> None:
    err = _bad(tmp_path, "machines", "default", "polymer.beta_2_per_bar", -1e-2)
    assert err.key == "polymer.beta_0_bar" and "beta_ac" in str(err)


def test_cross_field_leakage(tmp_path: Path) -> None:
    err = _bad(tmp_path, "machines", "default", "pump.c_vol_per_bar", 0.01)
    assert err.key == "pump.c_vol_per_bar" and "0.01" in str(err) and "eta_vol" in str(err)


def test_cross_field_gamma_vs_stages(tmp_path: Path) -> None:
    err = _bad(tmp_path, "controllers", "mpc", "mpc.Gamma_vs_stages", 7)
    assert err.key == "mpc.Gamma_vs_stages" and "7" in str(err) and "N = 6" in str(err)


def test_bad_controller_values(tmp_path: Path) -> None:
    err = _bad(tmp_path, "controllers", "mpc", "mpc.r", 1.5)
    assert err.key == "mpc.r"
    err = _bad(tmp_path, "controllers", "mpc", "mpc.N_p", 10.0)
    assert err.key == "mpc.N_p" and "integer" in str(err)
    err = _bad(tmp_path, "controllers", "mpc", "mpc.N", 0)
    assert err.key == "mpc.N" and ">= 1" in str(err)


def test_unknown_controller_type(tmp_path: Path) -> None:
    err = _bad(tmp_path, "controllers", "mpc", "type", "pid")
    assert err.key == "type" and "'pid'" in str(err) and "mpc" in str(err)


def test_yaml_syntax_error(tmp_path: Path) -> None:
    path = _write(tmp_path, "name: plate\nconductance: [[150, 1.0], [0, 1.0]\n")
    with pytest.raises(ConfigError) as info:
        load_mold(path)
    assert info.value.file == str(path) and "YAML syntax error" in str(info.value)
    assert "line" in str(info.value)


def test_duplicate_key(tmp_path: Path) -> None:
    text = (CONFIGS / "molds" / "plate.yaml").read_text() + "p_ref_bar: 300.0\n"
    with pytest.raises(ConfigError, match="duplicate key 'p_ref_bar'"):
        load_mold(_write(tmp_path, text))


@pytest.mark.parametrize("text", ["- a\n- b\n", "just a string\n", "", "42\n"])
def test_non_mapping_file(tmp_path: Path, text: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError, match="mapping") as info:
        load_machine(path)
    assert info.value.file == str(path)


def test_missing_file() -> None:
    with pytest.raises(ConfigError) as info:
        load_machine("no-such-machine")
    msg = str(info.value)
    assert "no-such-machine" in msg and "searched" in msg
    assert str(CONFIGS / "machines" / "no-such-machine.yaml") in msg
    assert "default" in msg and "default-off30" in msg


def test_missing_path(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="available molds: .*plate"):
        load_mold(tmp_path / "nothing.yaml")


# --------------------------------------------------------------------------------------------
# Numbers as strings, overrides, frozen dataclasses, direct construction
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "expected"), [("0.8e4", 8e8), ("8e3", 8e8), ("+.8E4", 8e8), ("80.e2", 8e8)]
)
def test_exponent_strings_accepted(tmp_path: Path, text: str, expected: float) -> None:
    source = (CONFIGS / "machines" / "default.yaml").read_text()
    source = source.replace("beta_p_bar: 8000.0", f"beta_p_bar: {text}")
    assert yaml.safe_load(source)["hydraulics"]["beta_p_bar"] == text  # PyYAML: a string
    assert load_machine(_write(tmp_path, source)).hydraulics.beta_p == pytest.approx(expected)


@pytest.mark.parametrize("text", ["abc", "8000", "1.0", "0x10", "1e", "nan", "inf", " 8e3"])
def test_other_strings_rejected(tmp_path: Path, text: str) -> None:
    err = _bad(tmp_path, "machines", "default", "hydraulics.beta_p_bar", text)
    assert err.key == "hydraulics.beta_p_bar" and repr(text) in str(err)


def test_overrides(tmp_path: Path) -> None:
    m = load_machine(
        "default",
        overrides={"polymer": {"beta_0_bar": 7000.0, "n": 0.4}, "hydraulics": {"V_p_cm3": 1e3}},
    )
    assert m.polymer.beta_0 == 7e8 and m.polymer.n == 0.4 and m.hydraulics.V_p == 1e-3
    assert m.polymer.beta_1 == 10.07  # untouched keys of an overridden section stay
    assert load_machine("default").polymer.beta_0 == 6.59e8  # file not changed
    assert load_machine("default", overrides={}) == load_machine("default")
    mold = load_mold("plate", overrides={"conductance": [[100.0, 1.0], [0.0, 0.5]]})
    assert mold.x_tab == (0.0, 0.1)
    s = load_scenario("form-injection", overrides={"switchover": {"time_s": 0.5}})
    assert s.switchover.kind is SwitchoverKind.TIME  # replaced, not merged with position_mm
    assert s.switchover.value == 0.5
    c = load_controller("mpc", overrides={"mpc": {"jacobians": "exact"}})
    assert c.mpc.jacobians is JacobianMode.EXACT


def test_overrides_replace_switchover() -> None:
    with pytest.raises(ConfigError, match="exactly one"):
        load_scenario(
            "form-injection", overrides={"switchover": {"time_s": 0.5, "pressure_bar": 20.0}}
        )


def test_overrides_are_validated() -> None:
    with pytest.raises(ConfigError) as info:
        load_machine("default", overrides={"polymer": {"n": 1.5}})
    assert info.value.key == "polymer.n" and "overrides" in str(info.value)
    with pytest.raises(ConfigError, match="did you mean 'beta_0_bar'"):
        load_machine("default", overrides={"polymer": {"beta0_bar": 7000.0}})
    with pytest.raises(ConfigError, match="hydraulics.V_ci0_cm3"):
        load_machine("default", overrides={"hydraulics": {"V_ci0_cm3": 500.0}})
    with pytest.raises(ConfigError, match="unknown controller type"):
        load_controller("mpc", overrides={"type": "soa"})


def test_numpy_values_in_overrides() -> None:
    np = pytest.importorskip("numpy")
    m = load_machine("default", overrides={"polymer": {"beta_0_bar": np.float64(7000.0)}})
    assert m.polymer.beta_0 == 7e8 and type(m.polymer.beta_0) is float
    m = load_machine("default", overrides={"drive": {"delay_cycles": np.int64(3)}})
    assert m.drive.delay_cycles == 3 and type(m.drive.delay_cycles) is int
    with pytest.raises(ConfigError):
        load_machine("default", overrides={"drive": {"delay_cycles": np.bool_(True)}})


def test_dataclasses_are_frozen() -> None:
    m = load_machine("default")
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.name = "other"  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.pump.V_th = 1.0  # type: ignore[misc]
    s = load_scenario("form-injection")
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.switchover.value = 1.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        load_mold("plate").k_tab = ()  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        load_controller("mpc").mpc.N = 3  # type: ignore[misc]


def test_direct_construction_is_validated() -> None:
    m = load_machine("default")
    with pytest.raises(ConfigError, match="n"):
        dataclasses.replace(m.polymer, n=1.5)
    with pytest.raises(ConfigError, match="V_ci0_cm3"):
        dataclasses.replace(m, hydraulics=dataclasses.replace(m.hydraulics, V_ci0=1e-4))
    mold = load_mold("plate")
    with pytest.raises(ConfigError, match="ascending"):
        dataclasses.replace(mold, x_tab=tuple(reversed(mold.x_tab)))
    with pytest.raises(ConfigError, match="integer"):
        dataclasses.replace(m.drive, substeps=2.0)
    s = load_scenario("form-injection")
    assert dataclasses.replace(s, pack_duration=None).pack_duration == 1.5


# --------------------------------------------------------------------------------------------
# Name resolution
# --------------------------------------------------------------------------------------------


def test_resolve_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    repo_plate = CONFIGS / "molds" / "plate.yaml"
    assert resolve_config("molds", "plate") == repo_plate
    assert resolve_config("molds", "plate.yaml") == repo_plate
    assert resolve_config("molds", repo_plate) == repo_plate
    # ./configs/<kind>/ in the current directory comes first
    local = tmp_path / "configs" / "molds"
    local.mkdir(parents=True)
    raw = _variant(_raw("molds", "plate"), "p_ref_bar", 300.0)
    _write(local, raw, "plate.yaml")
    _write(local, _variant(raw, "name", "local-only"), "local-only.yaml")
    monkeypatch.chdir(tmp_path)
    assert resolve_config("molds", "plate") == local / "plate.yaml"
    assert load_mold("plate").p_ref == 300e5
    assert {"local-only", "plate", "thin-wall"} <= set(available_configs("molds"))
    # an existing file path wins over a name
    _write(tmp_path, _variant(raw, "name", "thin-wall"), "thin-wall")
    assert resolve_config("molds", "thin-wall") == Path("thin-wall")


def test_resolve_config_errors() -> None:
    with pytest.raises(ConfigError, match="did you mean 'molds'"):
        resolve_config("mold", "plate")
    with pytest.raises(ConfigError, match="available scenarios: .*form-injection"):
        resolve_config("scenarios", "form-injektion")
    with pytest.raises(ConfigError):
        resolve_config("molds", "")
    with pytest.raises(ConfigError):
        available_configs("nothing")
    assert isinstance(available_configs("bus"), list)


def test_bus_files_go_through_the_one_lookup(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from immhil.bus.busconfig import load_bus

    local = tmp_path / "configs" / "bus"
    local.mkdir(parents=True)
    raw = _variant(_raw("bus", "local"), "name", "mine")
    _write(local, raw, "mine.yaml")
    _write(local, _variant(raw, "channel", "own0"), "local.yaml")
    monkeypatch.chdir(tmp_path)
    assert load_bus("mine").source == resolve_config("bus", "mine") == local / "mine.yaml"
    assert load_bus("local").channel == "own0"  # ./configs/bus/ first, as for every kind
    assert load_bus("vcan").source == CONFIGS / "bus" / "vcan.yaml"
    assert {"mine", "local", "vcan"} <= set(available_configs("bus"))
    with pytest.raises(ConfigError) as info:
        load_bus("mien")
    msg = str(info.value)
    assert info.value.value == "mien" and "searched" in msg and str(local / "mien.yaml") in msg
    assert "available bus: " in msg and "did you mean 'mine'?" in msg


# --------------------------------------------------------------------------------------------
# Bounded reading (issue 28): size, aliases, excerpts; the files against the machine
# --------------------------------------------------------------------------------------------


def _bomb(levels: int) -> str:
    """A YAML flow list whose last item expands to 9^``levels`` scalars (9 aliases a level)."""
    items = ["&a0 [x, x, x, x, x, x, x, x, x]"]
    items += [f"&a{i} [{', '.join([f'*a{i - 1}'] * 9)}]" for i in range(1, levels)]
    return "[" + ", ".join(items) + "]"


def _machine_text(m_s_kg: str) -> str:
    text = (CONFIGS / "machines" / "default.yaml").read_text(encoding="utf-8")
    assert "  m_s_kg: 194.0 " in text
    return text.replace("  m_s_kg: 194.0 ", f"  m_s_kg: {m_s_kg} ")


def test_an_alias_bomb_under_a_real_key_is_refused_before_it_expands(tmp_path: Path) -> None:
    """9 levels expand to 387 million nodes (2.3 GB and a MemoryError when the message printed
    the value); 30 levels to 4e28, which no expansion survives: the refusal counts the nodes
    of the composed graph, each distinct node once."""
    for levels in (9, 30):
        path = _write(tmp_path, _machine_text(_bomb(levels)), f"bomb{levels}.yaml")
        with pytest.raises(ConfigError) as info:
            load_machine(path)
        msg = str(info.value)
        assert info.value.file == str(path) and "\n" not in msg
        assert "expand to more than 100000" in msg and "aliases" in msg
        assert len(msg) < 300


def test_a_small_alias_bomb_loads_to_its_error_with_an_excerpt_of_the_value(
    tmp_path: Path,
) -> None:
    """5 levels (59049 scalars) stay under the node limit: the value is no number, and the
    message shows an excerpt of it, not its 300 kB repr."""
    path = _write(tmp_path, _machine_text(_bomb(5)))
    with pytest.raises(ConfigError) as info:
        load_machine(path)
    msg = str(info.value)
    assert info.value.key == "screw.m_s_kg" and "must be a number, got a list" in msg
    assert "value [" in msg and "..." in msg and len(msg) < 300


def test_an_alias_inside_its_own_anchor_is_refused(tmp_path: Path) -> None:
    path = _write(tmp_path, _machine_text("&r [1.0, *r]"))
    with pytest.raises(ConfigError, match="its own anchor.*recursive"):
        load_machine(path)


def test_a_file_over_the_size_limit_is_refused_unread(tmp_path: Path) -> None:
    """A 5 MB list (27 s, 590 MB and a 3.3 MB error line before): refused on its size."""
    from immhil.config import MAX_YAML_BYTES

    path = _write(tmp_path, _machine_text("[" + ", ".join(["1.0"] * 1_250_000) + "]"))
    assert path.stat().st_size > 5_000_000
    with pytest.raises(ConfigError) as info:
        load_machine(path)
    msg = str(info.value)
    assert info.value.file == str(path) and f"larger than {MAX_YAML_BYTES // 1024} KiB" in msg
    assert len(msg) < 300
    assert max(p.stat().st_size for p in CONFIGS.glob("*/*.yaml")) * 40 < MAX_YAML_BYTES


def test_a_list_under_the_size_limit_shows_an_excerpt(tmp_path: Path) -> None:
    path = _write(tmp_path, _machine_text("[" + ", ".join(["1.0"] * 40_000) + "]"))
    with pytest.raises(ConfigError) as info:
        load_machine(path)
    assert "value [1.0, 1.0" in str(info.value) and len(str(info.value)) < 300


def test_a_long_key_and_a_long_string_are_excerpted(tmp_path: Path) -> None:
    raw = _raw("molds", "plate")
    raw["k" * 5000] = 1.0
    with pytest.raises(ConfigError, match="unknown key") as info:
        load_mold(_write(tmp_path, raw))
    assert len(str(info.value)) < 1000
    with pytest.raises(ConfigError, match="must be one of") as info:
        load_controller(_write(tmp_path, _variant(_raw("controllers", "mpc"), "mpc.jacobians",
                                                  "e" * 100_000)))  # fmt: skip
    assert len(str(info.value)) < 1000


def test_bus_files_are_read_by_the_same_bounded_reader(tmp_path: Path) -> None:
    from immhil.bus.busconfig import load_bus

    with pytest.raises(ConfigError, match="expand to more than"):
        load_bus(_write(tmp_path, f"name: x\ninterface: y\nchannel: {_bomb(9)}\n"))


def test_x_start_outside_the_stroke_is_refused_for_the_machine(tmp_path: Path) -> None:
    """``x_start_mm: 400`` with a 150 mm stroke: accepted before, and ``immhil sim`` ran."""
    from immhil.config import check_scenario

    machine = load_machine("default")
    path = _write(tmp_path, _variant(_raw("scenarios", "form-injection"), "x_start_mm", 400.0))
    scenario = load_scenario(path)  # a scenario alone knows no stroke
    with pytest.raises(ConfigError) as info:
        check_scenario(scenario, machine)
    err = info.value
    assert (err.file, err.key, err.value) == (str(path), "x_start_mm", 400.0)
    assert "inside the stroke" in str(err) and "x_max_mm = 150" in str(err)
    check_scenario(dataclasses.replace(scenario, x_start=machine.screw.x_max), machine)


def test_the_horizon_is_bounded_by_the_cycle_time(tmp_path: Path) -> None:
    from immhil.config import check_controller, max_horizon

    machine = load_machine("default")
    assert max_horizon(machine.drive.T_s) == 100 and max_horizon(2e-3) == 200
    path = _write(tmp_path, _variant(_raw("controllers", "mpc"), "mpc.N", 10000))
    params = load_controller(path)
    with pytest.raises(ConfigError) as info:
        check_controller(params, machine)
    err = info.value
    assert (err.file, err.key, err.value) == (str(path), "mpc.N", 10000)
    assert "N <= 100" in str(err) and "docs/mpc.md" in str(err)
    at_bound = dataclasses.replace(params, mpc=dataclasses.replace(params.mpc, N=100))
    check_controller(at_bound, machine)
    for name in ("mpc", "mpc-paper", "soa"):
        check_controller(load_controller(name), machine)


def test_the_controller_factory_checks_the_files_against_the_machine(tmp_path: Path) -> None:
    from immhil.control.factory import build_controller

    machine = load_machine("default")
    far = load_scenario(_write(tmp_path, _variant(_raw("scenarios", "form-injection"),
                                                  "x_start_mm", 400.0)))  # fmt: skip
    with pytest.raises(ConfigError, match="x_start_mm"):
        build_controller("soa", machine, far)
    long = _write(tmp_path, _variant(_raw("controllers", "mpc"), "mpc.N", 10000), "n.yaml")
    with pytest.raises(ConfigError, match="mpc.N"):
        build_controller(str(long), machine, load_scenario("form-injection"))
