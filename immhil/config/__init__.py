"""Configuration files (YAML) -> frozen, validated dataclasses in SI units.

Four kinds of files live under ``configs/``: machines (the plant and its drive), molds (the
load, eq. (3)), scenarios (set-point profiles of one shot) and controllers (the paper's Tab. III
and IV). Each is loaded into a tree of frozen dataclasses whose fields are SI (m, m/s, Pa, m^3,
m^3/s, s, rev/s, rev/s^2, N, Nm, kg); YAML keys carry their unit when it is not SI
(``V_th_cm3``, ``p_ref_bar``) and are converted with the constants of :mod:`immhil.units`.

One generic mechanism does all the work: every dataclass field that comes from YAML carries a
:class:`_Spec` in its metadata (YAML key, kind, scale factor to SI, value rule). The loader
(:func:`_build`) walks those specs to convert and check a mapping, and every dataclass checks
the same rules again in ``__post_init__``, so an object built directly (or with
:func:`dataclasses.replace`) is validated as well. Checks that involve several fields are
written once, in the ``__post_init__`` of the class that holds all of them.

Every bad input raises :class:`immhil.errors.ConfigError` naming the file, the dotted key path
(``"pump.V_th_cm3"``, ``"conductance[2][0]"``) and the offending value as written in the file.
"""

from __future__ import annotations

import dataclasses
import decimal
import difflib
import enum
import math
import numbers
import re
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml

import immhil
from immhil.errors import ConfigError
from immhil.units import BAR, CM3, MM, RPM, UM

__all__ = [
    "CONTROLLER_HELP",
    "KINDS",
    "DriveParams",
    "EstimatorTuning",
    "FaultFrames",
    "FaultKind",
    "FaultPlan",
    "FaultSignal",
    "FaultSpec",
    "HydraulicParams",
    "JacobianMode",
    "MPCParams",
    "MPCTuning",
    "MachineParams",
    "MoldParams",
    "PolymerParams",
    "PumpParams",
    "ReferenceValues",
    "SOAMeasurementTuning",
    "SOAPackingTuning",
    "SOAParams",
    "SOAPlannerTuning",
    "SOAPressureTuning",
    "SOAVelocityTuning",
    "SafetyParams",
    "ScenarioParams",
    "ScrewParams",
    "SensorParams",
    "Switchover",
    "SwitchoverKind",
    "VelocityBoundPoint",
    "available_configs",
    "load_controller",
    "load_machine",
    "load_faults",
    "load_mold",
    "load_safety",
    "load_scenario",
    "resolve_config",
]

KINDS: tuple[str, ...] = (
    "machines",
    "molds",
    "scenarios",
    "controllers",
    "bus",
    "safety",
    "faults",
)
"""The kinds of configuration files, one directory each under ``configs/``."""

_MS = 1.0e-3
"""s per ms (immhil.units has no time constant; this is the only place a time unit changes)."""

_T = TypeVar("_T")

# PyYAML (YAML 1.1) reads "0.8e9" and "1e5" (exponent without sign, or no dot) as strings.
_FLOAT_STR = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)[eE][+-]?\d+$")

_META = "immhil.config"


# --------------------------------------------------------------------------------------------
# Field specifications
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Rule:
    """A value rule: ``ok(si_value)`` must hold, else ``"<key> <text>"`` is the message."""

    text: str
    ok: Callable[[Any], bool]


_POSITIVE = _Rule("must be > 0", lambda v: v > 0)
_NONNEG = _Rule("must be >= 0", lambda v: v >= 0)
_NEGATIVE = _Rule("must be < 0", lambda v: v < 0)
_NONPOS = _Rule("must be <= 0 (negative = injecting)", lambda v: v <= 0)
_UNIT = _Rule("must be in (0, 1]", lambda v: 0 < v <= 1)
_AT_LEAST_1 = _Rule("must be >= 1", lambda v: v >= 1)
_NONEMPTY = _Rule("must not be empty", lambda v: v != "")


@dataclasses.dataclass(frozen=True)
class _Spec:
    """How one dataclass field is read from YAML.

    Attributes
    ----------
    key
        The YAML key (with unit suffix).
    kind
        ``"float"``, ``"int"``, ``"str"``, ``"enum"``, ``"section"`` (nested dataclass),
        ``"column"`` (one column of a table of rows) or ``"switchover"``.
    scale
        SI per YAML unit (``BAR`` for ``_bar`` keys); the field holds ``yaml_value * scale``.
    rule
        Value rule checked on the SI value, or None.
    optional
        If True the key may be absent; the dataclass default applies.
    target
        The Enum class (``"enum"``) or the dataclass (``"section"``).
    column
        Column index (``"column"``); the columns sharing ``key`` form one table.
    increasing
        Column 0 only: True if the first column must be strictly increasing as written; False if
        it may be strictly monotone in either direction (rows are then stored ascending).
    label
        Column 0 only: the row layout for messages, e.g. ``"[position_mm, k]"``.
    """

    key: str
    kind: str
    scale: float = 1.0
    rule: _Rule | None = None
    optional: bool = False
    target: Any = None
    column: int = 0
    increasing: bool = False
    label: str = ""


def _field(spec: _Spec, **kwargs: Any) -> Any:
    return dataclasses.field(metadata={_META: spec}, **kwargs)


def _num(key: str, scale: float = 1.0, rule: _Rule | None = _POSITIVE, **kw: Any) -> Any:
    """A float field read from ``key`` (YAML unit) and stored as ``value * scale`` (SI)."""
    return _field(_Spec(key, "float", scale, rule, optional="default" in kw), **kw)


def _int(key: str, rule: _Rule | None = _NONNEG, **kw: Any) -> Any:
    """An int field (bools and floats rejected)."""
    return _field(_Spec(key, "int", 1.0, rule, optional="default" in kw), **kw)


def _str(key: str, rule: _Rule | None = None, **kw: Any) -> Any:
    """A str field."""
    return _field(_Spec(key, "str", 1.0, rule, optional="default" in kw), **kw)


def _enum(key: str, target: type[enum.Enum], **kw: Any) -> Any:
    """An Enum field, written in YAML as the member's value."""
    return _field(_Spec(key, "enum", target=target, optional="default" in kw), **kw)


def _section(key: str, target: type) -> Any:
    """A nested section (YAML mapping) read into the dataclass ``target``."""
    return _field(_Spec(key, "section", target=target))


def _col(key: str, column: int, scale: float = 1.0, rule: _Rule | None = None, **kw: Any) -> Any:
    """Column ``column`` of the table ``key`` (a list of rows), stored as a tuple (SI)."""
    return _field(_Spec(key, "column", scale, rule, column=column, **kw))


def _specs(cls: type) -> list[tuple[str, _Spec]]:
    return [(f.name, f.metadata[_META]) for f in dataclasses.fields(cls) if _META in f.metadata]


def _spec_of(obj: object, name: str) -> _Spec:
    for f in dataclasses.fields(obj):  # type: ignore[arg-type]
        if f.name == name:
            return f.metadata[_META]
    raise AttributeError(name)  # pragma: no cover - programming error


def _yaml_value(si: Any, scale: float) -> Any:
    """An SI value back in YAML units, rounded so that ``-5e-05 / 1e-06`` reads ``-50.0``."""
    if isinstance(si, float) and scale != 1.0:
        return float(f"{si / scale:.12g}")
    return si


def _fail(obj: object, attr_path: str, message: str) -> ConfigError:
    """A ConfigError about the field ``attr_path`` ("hydraulics.V_ci0") of ``obj``.

    The key is translated into YAML keys ("hydraulics.V_ci0_cm3") and the value into YAML units.
    """
    keys = []
    value: Any = obj
    scale = 1.0
    for name in attr_path.split("."):
        spec = _spec_of(value, name)
        keys.append(spec.key)
        scale = spec.scale
        value = getattr(value, name)
    return ConfigError(message, key=".".join(keys), value=_yaml_value(value, scale))


def _is_real(v: object) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _is_int(v: object) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _validate(obj: object) -> None:
    """Check every spec'd field of a dataclass instance (types, finiteness and rules).

    Raises
    ------
    ConfigError
        With the YAML key relative to ``obj`` and the value in YAML units.
    """
    tables: dict[str, list[tuple[str, _Spec]]] = {}
    nullable = {f.name for f in dataclasses.fields(obj) if f.default is None}  # type: ignore[arg-type]
    for name, spec in _specs(type(obj)):
        value = getattr(obj, name)
        if value is None and name in nullable:
            continue  # an optional field whose default None means "derive it"
        if spec.kind == "column":
            tables.setdefault(spec.key, []).append((name, spec))
            continue
        msg = _type_problem(spec, value)
        if msg is None and spec.rule is not None and not spec.rule.ok(value):
            msg = spec.rule.text
        if msg is not None:
            raise ConfigError(msg, key=spec.key, value=_yaml_value(value, spec.scale))
    for key, cols in tables.items():
        cols.sort(key=lambda c: c[1].column)
        columns = [getattr(obj, name) for name, _ in cols]
        if not all(isinstance(c, tuple) for c in columns):
            raise ConfigError("table columns must be tuples of floats", key=key)
        n = len(columns[0])
        if n < 2 or any(len(c) != n for c in columns):
            raise ConfigError("table columns must have equal length >= 2", key=key)
        for j, ((_, spec), column) in enumerate(zip(cols, columns, strict=True)):
            for i, v in enumerate(column):
                if not (_is_real(v) and math.isfinite(v)):
                    raise ConfigError("must be a finite number", key=f"{key}[{i}][{j}]", value=v)
                if spec.rule is not None and not spec.rule.ok(v):
                    raise ConfigError(
                        spec.rule.text, key=f"{key}[{i}][{j}]", value=_yaml_value(v, spec.scale)
                    )
        first = columns[0]
        for i in range(1, n):
            if not first[i] > first[i - 1]:
                raise ConfigError(
                    "first column must be stored strictly ascending",
                    key=f"{key}[{i}][0]",
                    value=_yaml_value(first[i], cols[0][1].scale),
                )


def _type_problem(spec: _Spec, value: object) -> str | None:
    if spec.kind == "float":
        if not _is_real(value):
            return f"must be a number, got {_type_name(value)}"
        if not math.isfinite(value):  # type: ignore[arg-type]
            return "must be a finite number"
    elif spec.kind == "int" and not _is_int(value):
        return f"must be an integer, got {_type_name(value)}"
    elif spec.kind == "str" and not isinstance(value, str):
        return f"must be a string, got {_type_name(value)}"
    elif spec.kind in ("enum", "section") and not isinstance(value, spec.target):
        return f"must be a {spec.target.__name__}, got {_type_name(value)}"
    elif spec.kind == "switchover" and not isinstance(value, Switchover):
        return f"must be a Switchover, got {_type_name(value)}"
    return None


def _type_name(value: object) -> str:
    if value is None:
        return "null (empty value)"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list | tuple):
        return "a list"
    if isinstance(value, Mapping):
        return "a mapping"
    return type(value).__name__


# --------------------------------------------------------------------------------------------
# Machine
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ScrewParams:
    """Screw, pistons and antechamber, eqs. (1), (2).

    Attributes
    ----------
    D_s : float
        Screw diameter [m].
    area_ratio : float
        Intensification ratio 2 A_ci / A_ac [-].
    m_s : float
        Mass of screw, pistons and rods [kg].
    d_s : float
        Viscous part of the friction force F_fr [N s/m].
    F_c : float
        Coulomb part of F_fr [N].
    v_eps : float
        Smoothing velocity of sign(v_s) in F_fr [m/s].
    x_0 : float
        Dead-volume length; x_0 A_ac is the polymer volume left at x_s = 0 [m].
    x_max : float
        Stroke end, screw fully retracted [m].
    r_s : float
        Screw stiffness term of eq. (2) [m/Pa].
    """

    D_s: float = _num("D_s_mm", MM)
    area_ratio: float = _num("intensification_ratio")
    m_s: float = _num("m_s_kg")
    d_s: float = _num("d_s_Ns_m", rule=_NONNEG)
    F_c: float = _num("F_c_N", rule=_NONNEG)
    v_eps: float = _num("v_eps_mm_s", MM)
    x_0: float = _num("x_0_mm", MM)
    x_max: float = _num("x_max_mm", MM)
    r_s: float = _num("r_s_mm_per_bar", MM / BAR)

    def __post_init__(self) -> None:
        _validate(self)

    @property
    def A_ac(self) -> float:
        """Antechamber area D_s^2 pi / 4 [m^2]."""
        return self.D_s**2 * math.pi / 4.0

    @property
    def A_ci(self) -> float:
        """Effective area of ONE injection cylinder, area_ratio A_ac / 2 [m^2] (two cylinders)."""
        return self.area_ratio * self.A_ac / 2.0


@dataclasses.dataclass(frozen=True)
class HydraulicParams:
    """Oil volumes and properties, eq. (4).

    Attributes
    ----------
    V_p : float
        Volume of piping and hoses [m^3].
    V_ci0 : float
        Volume of one cylinder at x_s = 0 (screw at the front); it shrinks by A_ci x_s [m^3].
    beta_p, beta_ci : float
        Effective bulk moduli of the oil in the supply line and in the cylinders [Pa].
    rho_0 : float
        Oil density at zero gauge pressure [kg/m^3].
    rho_K : float
        Pressure scale of the density: rho_h = rho_0 (1 + p_h / rho_K) [Pa].
    p_0 : float
        Ambient pressure [Pa].
    p_h_max : float
        Maximum hydraulic pressure of the machine [Pa].
    """

    V_p: float = _num("V_p_cm3", CM3)
    V_ci0: float = _num("V_ci0_cm3", CM3)
    beta_p: float = _num("beta_p_bar", BAR)
    beta_ci: float = _num("beta_ci_bar", BAR)
    rho_0: float = _num("rho_0_kg_m3")
    rho_K: float = _num("rho_K_bar", BAR)
    p_0: float = _num("p_0_bar", BAR)
    p_h_max: float = _num("p_h_max_bar", BAR)

    def __post_init__(self) -> None:
        _validate(self)
        if not self.p_h_max > self.p_0:
            raise _fail(self, "p_h_max", "must be above the ambient pressure p_0_bar")


@dataclasses.dataclass(frozen=True)
class PumpParams:
    """Servo pump, eqs. (5), (6).

    Attributes
    ----------
    V_th : float
        Displacement per revolution [m^3/rev].
    J_p : float
        Inertia of motor and pump [kg m^2].
    c_vol : float
        Leakage coefficient, eta_vol = 1 - c_vol p_h [1/Pa].
    eta_hm : float
        Hydro-mechanical efficiency, in (0, 1] [-].
    tau_c : float
        Coulomb friction torque [Nm].
    b_p : float
        Viscous friction [Nm s/rad].
    n_eps : float
        Smoothing speed of sign(n_p) in the friction torque [rev/s].
    """

    V_th: float = _num("V_th_cm3", CM3)
    J_p: float = _num("J_p_kg_m2")
    c_vol: float = _num("c_vol_per_bar", 1.0 / BAR, rule=_NONNEG)
    eta_hm: float = _num("eta_hm", rule=_UNIT)
    tau_c: float = _num("tau_c_Nm", rule=_NONNEG)
    b_p: float = _num("b_p_Nms_rad", rule=_NONNEG)
    n_eps: float = _num("n_eps_rpm", RPM)

    def __post_init__(self) -> None:
        _validate(self)


@dataclasses.dataclass(frozen=True)
class PolymerParams:
    """Polymer melt: bulk modulus beta_ac = beta_0 + beta_1 p + beta_2 p^2 (eq. (2)), index n.

    Attributes
    ----------
    beta_0 : float
        [Pa].
    beta_1 : float
        [-].
    beta_2 : float
        [1/Pa], any sign.
    n : float
        Power-law flow index of eq. (3), in (0, 1] [-].
    """

    beta_0: float = _num("beta_0_bar", BAR)
    beta_1: float = _num("beta_1")
    beta_2: float = _num("beta_2_per_bar", 1.0 / BAR, rule=None)
    n: float = _num("n", rule=_UNIT)

    def __post_init__(self) -> None:
        _validate(self)

    def beta_ac(self, p_ac: float) -> float:
        """Bulk modulus of the melt at the antechamber pressure ``p_ac`` [Pa] -> [Pa]."""
        return self.beta_0 + self.beta_1 * p_ac + self.beta_2 * p_ac**2


@dataclasses.dataclass(frozen=True)
class DriveParams:
    """Servo drive (inverter) limits and its inner speed loop (Remark 1).

    Attributes
    ----------
    tau_max : float
        Torque limit |tau_el| <= tau_max [Nm].
    n_max : float
        Speed limit |n_p| <= n_max [rev/s].
    dn_min, dn_max : float
        Slew-rate limits dn_min <= dn_p/dt <= dn_max, dn_min < 0 < dn_max [rev/s^2].
    kp : float
        Speed PI gain [Nm per rad/s].
    T_n : float
        PI integral action time [s].
    T_s : float
        Cycle / interpolation period [s].
    delay_cycles : int
        Set-point delay of the drive in cycles (>= 0).
    substeps : int
        RK4 substeps per T_s in the plant simulation (>= 1).
    """

    tau_max: float = _num("tau_max_Nm")
    n_max: float = _num("n_max_rpm", RPM)
    dn_min: float = _num("dn_min_rpm_s", RPM, rule=_NEGATIVE)
    dn_max: float = _num("dn_max_rpm_s", RPM)
    kp: float = _num("kp_Nm_s_rad")
    T_n: float = _num("tn_ms", _MS)
    T_s: float = _num("T_s_ms", _MS)
    delay_cycles: int = _int("delay_cycles")
    substeps: int = _int("substeps", rule=_AT_LEAST_1)

    def __post_init__(self) -> None:
        _validate(self)


@dataclasses.dataclass(frozen=True)
class SensorParams:
    """Measurement noise (standard deviations, may be 0).

    Attributes
    ----------
    x_noise : float
        Screw position noise [m].
    p_noise : float
        Hydraulic pressure noise [Pa].
    """

    x_noise: float = _num("x_noise_um", UM, rule=_NONNEG)
    p_noise: float = _num("p_noise_bar", BAR, rule=_NONNEG)

    def __post_init__(self) -> None:
        _validate(self)


@dataclasses.dataclass(frozen=True)
class ReferenceValues:
    """Typical values of the machine that normalise the paper's Tab. III and IV.

    Attributes
    ----------
    p_ref : float
        [Pa].
    n_ref : float
        [rev/s].
    x_ref : float
        [m].
    v_ref : float
        [m/s].
    dn_ref : float
        [rev/s^2].
    """

    p_ref: float = _num("p_ref_bar", BAR)
    n_ref: float = _num("n_ref_rpm", RPM)
    x_ref: float = _num("x_ref_mm", MM)
    v_ref: float = _num("v_ref_mm_s", MM)
    dn_ref: float = _num("dn_ref_rpm_s", RPM)

    def __post_init__(self) -> None:
        _validate(self)


@dataclasses.dataclass(frozen=True)
class MachineParams:
    """One injection unit: plant parameters of eqs. (1)-(6), drive, sensors, reference values.

    Attributes
    ----------
    name : str
        Machine name.
    screw, hydraulics, pump, polymer, drive, sensors, reference
        The sections of the machine file.
    source : str
        The file the parameters came from ("" if built in code).
    """

    name: str = _str("name", _NONEMPTY)
    screw: ScrewParams = _section("screw", ScrewParams)
    hydraulics: HydraulicParams = _section("hydraulics", HydraulicParams)
    pump: PumpParams = _section("pump", PumpParams)
    polymer: PolymerParams = _section("polymer", PolymerParams)
    drive: DriveParams = _section("drive", DriveParams)
    sensors: SensorParams = _section("sensors", SensorParams)
    reference: ReferenceValues = _section("reference", ReferenceValues)
    source: str = ""

    def __post_init__(self) -> None:
        _validate(self)
        s, h, pol = self.screw, self.hydraulics, self.polymer
        swept = s.A_ci * s.x_max
        if not h.V_ci0 - swept > 0:
            raise _fail(
                self,
                "hydraulics.V_ci0",
                f"cylinder volume V_ci0 - A_ci x_s must stay > 0 over the whole stroke (eq. (4)): "
                f"V_ci0 is one cylinder's volume with the screw at the front (x_s = 0) and one "
                f"cylinder sweeps A_ci x_max = {swept / CM3:.6g} cm^3 up to x_max = "
                f"{s.x_max / MM:.6g} mm; make V_ci0_cm3 larger than that or reduce "
                f"screw.x_max_mm",
            )
        if not self.pump.c_vol * h.p_h_max < 1.0:
            raise _fail(
                self,
                "pump.c_vol",
                f"eta_vol = 1 - c_vol p_h must stay > 0 up to p_h_max = {h.p_h_max / BAR:.6g} bar",
            )
        p_ac_max = s.area_ratio * h.p_h_max  # eq. (10) without p_0: 2 A_ci / A_ac p_h_max
        candidates = [0.0, p_ac_max]
        if pol.beta_2 != 0.0 and 0.0 < -pol.beta_1 / (2.0 * pol.beta_2) < p_ac_max:
            candidates.append(-pol.beta_1 / (2.0 * pol.beta_2))
        p_worst = min(candidates, key=pol.beta_ac)
        if not pol.beta_ac(p_worst) > 0:
            raise _fail(
                self,
                "polymer.beta_0",
                f"bulk modulus beta_ac = beta_0 + beta_1 p + beta_2 p^2 must be > 0 for "
                f"0 <= p <= p_ac at p_h_max = {p_ac_max / BAR:.6g} bar, but it is "
                f"{pol.beta_ac(p_worst) / BAR:.6g} bar at p = {p_worst / BAR:.6g} bar",
            )


# --------------------------------------------------------------------------------------------
# Mold
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class MoldParams:
    """Mold load: q_no = q_ref k(x_s) ((p_ac - p_0) / p_ref)^(1/n), eq. (3).

    k is interpolated linearly in the screw position between the table rows.

    Attributes
    ----------
    name : str
        Mold name.
    p_ref : float
        Melt pressure drop at which q_ref flows through the open mold [Pa].
    q_ref : float
        Volume flow at p_ref and k = 1 [m^3/s].
    x_tab : tuple of float, shape (m,)
        Screw positions, strictly ascending [m].
    k_tab : tuple of float, shape (m,)
        Relative conductance at x_tab, >= 0 [-].
    source : str
        The file the parameters came from.
    """

    name: str = _str("name", _NONEMPTY)
    p_ref: float = _num("p_ref_bar", BAR)
    q_ref: float = _num("q_ref_cm3_s", CM3)
    x_tab: tuple[float, ...] = _col("conductance", 0, MM, label="[position_mm, k]")
    k_tab: tuple[float, ...] = _col("conductance", 1, rule=_NONNEG)
    source: str = ""

    def __post_init__(self) -> None:
        _validate(self)

    @property
    def closed(self) -> bool:
        """True if the nozzle is closed (k == 0 everywhere): melt-cushion experiments."""
        return all(k == 0.0 for k in self.k_tab)


# --------------------------------------------------------------------------------------------
# Scenario
# --------------------------------------------------------------------------------------------


class SwitchoverKind(enum.Enum):
    """What triggers the switch-over from filling (velocity) to packing (pressure) control."""

    POSITION = "position"
    TIME = "time"
    PRESSURE = "pressure"


@dataclasses.dataclass(frozen=True)
class Switchover:
    """Switch-over condition.

    Attributes
    ----------
    kind : SwitchoverKind
        POSITION (x_s falls to value [m]), TIME (value [s] after start), PRESSURE (p_h reaches
        value [Pa]).
    value : float
        Threshold, SI, > 0.
    """

    kind: SwitchoverKind
    value: float

    # YAML key -> (kind, scale to SI); the mapping must hold exactly one of them.
    CHOICES = {  # class-level constant, not a field (no annotation)
        "position_mm": (SwitchoverKind.POSITION, MM),
        "time_s": (SwitchoverKind.TIME, 1.0),
        "pressure_bar": (SwitchoverKind.PRESSURE, BAR),
    }

    def __post_init__(self) -> None:
        if not isinstance(self.kind, SwitchoverKind):
            raise ConfigError("kind must be a SwitchoverKind", key="switchover", value=self.kind)
        if not (_is_real(self.value) and math.isfinite(self.value) and self.value > 0):
            raise ConfigError("must be a finite number > 0", key="switchover", value=self.value)

    @property
    def yaml_key(self) -> str:
        """The YAML key of this kind (``"position_mm"``, ...)."""
        return next(k for k, (kind, _) in self.CHOICES.items() if kind is self.kind)

    @property
    def yaml_value(self) -> float:
        """The threshold in the unit of :attr:`yaml_key`."""
        return _yaml_value(self.value, self.CHOICES[self.yaml_key][1])


@dataclasses.dataclass(frozen=True)
class ScenarioParams:
    """One shot: desired velocity over position (filling), switch-over, pressure over time.

    Attributes
    ----------
    name : str
        Scenario name.
    x_start : float
        Screw position at the start of injection, > 0 [m].
    v_x : tuple of float, shape (m,)
        Positions of the velocity profile, strictly ascending [m].
    v_v : tuple of float, shape (m,)
        Desired screw velocity v_s^d at v_x, <= 0 (negative = injecting) [m/s].
    p_limit : float
        Hydraulic pressure limit p_h^max during filling [Pa].
    switchover : Switchover
        Switch-over condition.
    pack_t : tuple of float, shape (k,)
        Times after switch-over, strictly increasing from 0 [s].
    pack_p : tuple of float, shape (k,)
        Desired hydraulic pressure p_h^d at pack_t, > 0 [Pa].
    pack_duration : float or None
        Length of the packing phase [s]; None (built in code) means pack_t[-1].
    mold : str
        Default mold name of this scenario ("" = none).
    description : str
        Free text.
    source : str
        The file the parameters came from.
    """

    name: str = _str("name", _NONEMPTY)
    x_start: float = _num("x_start_mm", MM)
    v_x: tuple[float, ...] = _col("velocity_profile", 0, MM, label="[x_mm, v_mm_s]")
    v_v: tuple[float, ...] = _col("velocity_profile", 1, MM, rule=_NONPOS)
    p_limit: float = _num("pressure_limit_bar", BAR)
    switchover: Switchover = _field(_Spec("switchover", "switchover"))
    pack_t: tuple[float, ...] = _col(
        "packing_profile", 0, rule=_NONNEG, increasing=True, label="[t_s, p_bar]"
    )
    pack_p: tuple[float, ...] = _col("packing_profile", 1, BAR, rule=_POSITIVE)
    pack_duration: float | None = _num("packing_duration_s", default=None)
    mold: str = _str("mold", default="")
    description: str = _str("description", default="")
    source: str = ""

    def __post_init__(self) -> None:
        if self.pack_duration is None and isinstance(self.pack_t, tuple) and self.pack_t:
            object.__setattr__(self, "pack_duration", self.pack_t[-1])
        _validate(self)
        if self.pack_t[0] != 0.0:
            raise ConfigError(
                "packing profile must start at t = 0 (the switch-over)",
                key="packing_profile[0][0]",
                value=self.pack_t[0],
            )
        if self.pack_duration < self.pack_t[-1]:  # type: ignore[operator]
            raise _fail(
                self,
                "pack_duration",
                f"must be >= the last time of packing_profile ({self.pack_t[-1]:.6g} s)",
            )
        sw = self.switchover
        if sw.kind is SwitchoverKind.POSITION and not sw.value < self.x_start:
            raise ConfigError(
                f"position switch-over must lie below x_start_mm = {self.x_start / MM:.6g} "
                f"(x_s falls while injecting)",
                key="switchover.position_mm",
                value=sw.yaml_value,
            )
        if sw.kind is SwitchoverKind.PRESSURE and not sw.value < self.p_limit:
            raise ConfigError(
                f"pressure switch-over must lie below pressure_limit_bar = "
                f"{self.p_limit / BAR:.6g} (the controller keeps p_h below the limit while "
                f"filling, so a higher threshold is never reached)",
                key="switchover.pressure_bar",
                value=sw.yaml_value,
            )


# --------------------------------------------------------------------------------------------
# Controller
# --------------------------------------------------------------------------------------------


class JacobianMode(enum.Enum):
    """How the MPC linearises the prediction model."""

    FROZEN = "frozen"
    """Derivatives at the start of the horizon, first iteration only (the paper, Sec. IV)."""
    EXACT = "exact"
    """Derivatives along the predicted trajectory in every iteration."""


class VelocityBoundPoint(enum.Enum):
    """Where the MPC evaluates the velocity profile ``v_s^d`` in the penalty (26).

    ``v_s,j = (x_s,j - x_s,j-1) / T_p`` is, with the explicit Euler step (22), the model's
    velocity at the start of stage j, ``x_s,j-1``. (26) as printed compares it with
    ``v_s^d(x_s,j)``, the profile one stage further on. Where the profile falls with
    position, that bound is stricter than the profile by ``|dv_s^d/dx_s| |v_s| T_p``, and the
    screw runs that much below ``v_s^d``: 4 mm/s in the 110 -> 60 mm/s ramp of
    ``form-injection`` (slope 5 1/s, 80 mm/s, T_p = 10 ms), measured in
    ``tests/test_mpc.py::test_velocity_bound_at_the_stage_start_removes_the_ramp_lag``.
    """

    STAGE_START = "stage_start"
    """``v_s^d(x_s,j-1)``: where the Euler step evaluates the velocity (immhil's choice)."""
    STAGE_END = "stage_end"
    """``v_s^d(x_s,j)``: (26) as printed."""


@dataclasses.dataclass(frozen=True)
class EstimatorTuning:
    """Load estimator tuning, Tab. III (normalised as in the paper).

    Attributes
    ----------
    lambda_p : float
        [1/s].
    lambda_q_norm : float
        lambda_q / (q_ref / p_ref)^2 [-].
    v_sq1_norm : float
        v_s,q1 / v_ref [-].
    f_min : float
        [-].
    """

    lambda_p: float = _num("lambda_p")
    lambda_q_norm: float = _num("lambda_q_norm")
    v_sq1_norm: float = _num("v_sq1_norm")
    f_min: float = _num("f_min")

    def __post_init__(self) -> None:
        _validate(self)


@dataclasses.dataclass(frozen=True)
class MPCTuning:
    """MPC tuning, Tab. IV (normalised as in the paper; all dimensionless).

    Attributes
    ----------
    N_p : int
        Model steps per prediction step, T_p = N_p T_s (>= 1).
    N : int
        Prediction steps; horizon N T_p (>= 1).
    N_td : int
        Total delay in cycles, T_td = N_td T_s (>= 0).
    Q_xs_norm, Q_ph_norm, Q_ph_N_norm, R_tau_norm : float
        Q_xs x_ref^2, Q_ph,j p_ref^2 (j < N), Q_ph,N p_ref^2 / N, R_tau tau_max^2.
    Gamma_ph_norm, Gamma_np_norm, Gamma_tau_norm, Gamma_dnp_norm, Gamma_vs_norm : float
        Penalty weights Gamma_ph p_ref^2, Gamma_np n_ref^2, Gamma_tau tau_max^2,
        Gamma_dnp dn_ref^2, Gamma_vs,j v_ref^2.
    Gamma_vs_stages : int
        Gamma_vs,j applies for j <= Gamma_vs_stages and is 0 after (0 <= . <= N).
    r : float
        In (0, 1].
    e_s_max_norm : float
        e_s^max / D_s.
    N_it : int
        Maximum iterations (>= 1).
    dtau_max_norm : float
        delta tau_max / tau_max (0.004 = 0.4 %).
    jacobians : JacobianMode
        Linearisation mode.
    vs_bound_at : VelocityBoundPoint
        Where (26) evaluates ``v_s^d``; default ``stage_end``, the paper as printed.
    """

    N_p: int = _int("N_p", _AT_LEAST_1)
    N: int = _int("N", _AT_LEAST_1)
    N_td: int = _int("N_td")
    Q_xs_norm: float = _num("Q_xs_norm")
    Q_ph_norm: float = _num("Q_ph_norm")
    Q_ph_N_norm: float = _num("Q_ph_N_norm")
    R_tau_norm: float = _num("R_tau_norm")
    Gamma_ph_norm: float = _num("Gamma_ph_norm")
    Gamma_np_norm: float = _num("Gamma_np_norm")
    Gamma_tau_norm: float = _num("Gamma_tau_norm")
    Gamma_dnp_norm: float = _num("Gamma_dnp_norm")
    Gamma_vs_norm: float = _num("Gamma_vs_norm")
    Gamma_vs_stages: int = _int("Gamma_vs_stages")
    r: float = _num("r", rule=_UNIT)
    e_s_max_norm: float = _num("e_s_max_norm")
    N_it: int = _int("N_it", _AT_LEAST_1)
    dtau_max_norm: float = _num("dtau_max_norm")
    jacobians: JacobianMode = _enum("jacobians", JacobianMode)
    vs_bound_at: VelocityBoundPoint = _enum(
        "vs_bound_at", VelocityBoundPoint, default=VelocityBoundPoint.STAGE_END
    )

    def __post_init__(self) -> None:
        _validate(self)
        if self.Gamma_vs_stages > self.N:
            raise _fail(self, "Gamma_vs_stages", f"must be <= N = {self.N}")


_CONTROLLER_TYPES = ("mpc", "soa")
"""The values of the key ``type`` of a controller file (:func:`load_controller` dispatches)."""


@dataclasses.dataclass(frozen=True)
class MPCParams:
    """The MPC controller file: estimator (Tab. III) and MPC (Tab. IV) tuning.

    Attributes
    ----------
    name : str
        Controller name.
    estimator : EstimatorTuning
    mpc : MPCTuning
    type : str
        Always ``"mpc"``.
    source : str
        The file the parameters came from.
    """

    name: str = _str("name", _NONEMPTY)
    estimator: EstimatorTuning = _section("estimator", EstimatorTuning)
    mpc: MPCTuning = _section("mpc", MPCTuning)
    type: str = _str("type", _Rule("must be 'mpc'", lambda v: v == "mpc"), default="mpc")
    source: str = ""

    def __post_init__(self) -> None:
        _validate(self)


@dataclasses.dataclass(frozen=True)
class SOAMeasurementTuning:
    """Signal conditioning of the industrial baseline (first-order low-pass time constants).

    A time constant of 0 disables the filter.

    Attributes
    ----------
    T_v : float
        Low-pass on the backward difference of ``x_s`` (the velocity estimate) [s].
    T_a : float
        Low-pass on the backward difference of the velocity estimate (the D-term) [s].
    T_p : float
        Low-pass on ``p_h`` for the pressure loops [s].
    """

    T_v: float = _num("velocity_filter_ms", _MS, rule=_NONNEG)
    T_a: float = _num("acceleration_filter_ms", _MS, rule=_NONNEG)
    T_p: float = _num("pressure_filter_ms", _MS, rule=_NONNEG)

    def __post_init__(self) -> None:
        _validate(self)


@dataclasses.dataclass(frozen=True)
class SOAPlannerTuning:
    """Trajectory planner of the velocity reference: fractions of the drive's limits.

    Attributes
    ----------
    accel_fraction : float
        Planned screw acceleration / the one the drive's slew limits allow, in (0, 1] [-].
    speed_fraction : float
        Planned screw speed / the one ``n_max`` allows, in (0, 1] [-].
    T_delay : float
        Dead time of the reference model that the feedback compares the velocity estimate
        with (setpoint symmetrisation) [s]; rounded to whole cycles.
    T_lag : float
        First-order lag of that reference model [s].
    """

    accel_fraction: float = _num("accel_fraction", rule=_UNIT)
    speed_fraction: float = _num("speed_fraction", rule=_UNIT)
    T_delay: float = _num("feedback_delay_ms", _MS, rule=_NONNEG)
    T_lag: float = _num("feedback_lag_ms", _MS, rule=_NONNEG)

    def __post_init__(self) -> None:
        _validate(self)


@dataclasses.dataclass(frozen=True)
class SOAVelocityTuning:
    """PID of the screw velocity during filling (output: pump speed).

    Attributes
    ----------
    kp : float
        Proportional gain [rev/s per m/s] (YAML rpm per mm/s), > 0.
    ki : float
        Integral gain [rev/s^2 per m/s] (YAML rpm/s per mm/s = rpm per mm), >= 0.
    kd : float
        Derivative gain on the measured acceleration [rev/s per m/s^2] (YAML rpm per mm/s^2),
        >= 0.
    """

    kp: float = _num("kp_rpm_per_mm_s", RPM / MM)
    ki: float = _num("ki_rpm_per_mm", RPM / MM, rule=_NONNEG)
    kd: float = _num("kd_rpm_per_mm_s2", RPM / MM, rule=_NONNEG)

    def __post_init__(self) -> None:
        _validate(self)


@dataclasses.dataclass(frozen=True)
class SOAPressureTuning:
    """PI of the hydraulic pressure (output: pump speed); the override pressure limiter.

    Attributes
    ----------
    kp : float
        Proportional gain [rev/s per Pa] (YAML rpm per bar), > 0.
    ki : float
        Integral gain [rev/s^2 per Pa] (YAML rpm/s per bar), >= 0.
    """

    kp: float = _num("kp_rpm_per_bar", RPM / BAR)
    ki: float = _num("ki_rpm_per_bar_s", RPM / BAR, rule=_NONNEG)

    def __post_init__(self) -> None:
        _validate(self)


@dataclasses.dataclass(frozen=True)
class SOAPackingTuning:
    """PI of the packing pressure with a pressure-rate feedforward.

    Attributes
    ----------
    kp : float
        Proportional gain [rev/s per Pa] (YAML rpm per bar), > 0.
    ki : float
        Integral gain [rev/s^2 per Pa] (YAML rpm/s per bar), >= 0.
    ff_gain : float
        Commissioned pressure gain ``|dp_h/dt| / |n_p|`` of the feedforward
        ``n_ff = -(dp_h^d/dt) / ff_gain`` [Pa/rev] (YAML bar/s per rev/s = bar per rev), > 0.
    """

    kp: float = _num("kp_rpm_per_bar", RPM / BAR)
    ki: float = _num("ki_rpm_per_bar_s", RPM / BAR, rule=_NONNEG)
    ff_gain: float = _num("ff_gain_bar_per_rev", BAR)

    def __post_init__(self) -> None:
        _validate(self)


@dataclasses.dataclass(frozen=True)
class SOAParams:
    """The industrial state-of-the-art (SOA) baseline controller file (the paper's Sec. IV-B).

    Attributes
    ----------
    name : str
        Controller name.
    measurement : SOAMeasurementTuning
    planner : SOAPlannerTuning
    velocity : SOAVelocityTuning
    pressure_limit : SOAPressureTuning
    packing : SOAPackingTuning
    type : str
        Always ``"soa"``.
    source : str
        The file the parameters came from.
    """

    name: str = _str("name", _NONEMPTY)
    measurement: SOAMeasurementTuning = _section("measurement", SOAMeasurementTuning)
    planner: SOAPlannerTuning = _section("planner", SOAPlannerTuning)
    velocity: SOAVelocityTuning = _section("velocity", SOAVelocityTuning)
    pressure_limit: SOAPressureTuning = _section("pressure_limit", SOAPressureTuning)
    packing: SOAPackingTuning = _section("packing", SOAPackingTuning)
    type: str = _str("type", _Rule("must be 'soa'", lambda v: v == "soa"))
    source: str = ""

    def __post_init__(self) -> None:
        _validate(self)


_CONTROLLER_CLASSES: dict[str, type] = {"mpc": MPCParams, "soa": SOAParams}


# --------------------------------------------------------------------------------------------
# Gateway safety supervision (configs/safety/) and fault injection plans (configs/faults/)
# --------------------------------------------------------------------------------------------

_FRACTION = _Rule("must be in [0, 1]", lambda v: 0 <= v <= 1)


@dataclasses.dataclass(frozen=True)
class SafetyParams:
    """What the gateway supervises every cycle and when it stops the machine.

    The defaults are the safe choice for the default machine; every threshold can be set per
    machine in a ``configs/safety/<name>.yaml`` file (``immhil run --safety``). Detection
    times below are in cycles of ``T_s``.

    Attributes
    ----------
    name : str
    max_missing : int
        Safe stop after more than this many consecutive cycles without a valid set of TPDOs
        (missing, stale, malformed or an error status); the cycles in between hold the last
        measurement and the controller predicts. 10 cycles at the fastest injection speed
        (0.2 m/s) are 2 mm of screw travel without feedback.
    missing_window : int
        Window of the rate check [cycles], at most 10^6 (1000 s at 1 ms).
    max_missing_rate : float
        Safe stop when more than this fraction of the last ``missing_window`` cycles had no
        valid measurement (a bus that loses every other frame never trips ``max_missing``).
    p_trip : float or None
        Hard trip limit of the hydraulic pressure [Pa] (YAML ``p_trip_bar``); None: the
        machine's ``p_h_max``. Independent of the controller and its pressure limit.
    stroke_margin : float
        A position more than this outside ``0..x_max`` of the machine is a trip [m].
    p_sensor_min, p_sensor_max : float
        Measuring range of the pressure transducer [Pa]; a value outside is a defective
        reading (rejected, counted, never given to the controller), not a trip.
    x_sensor_margin : float
        The position encoder measures ``-margin .. x_max + margin`` [m]; outside is defective.
    max_dx : float
        Largest plausible change of the position between two cycles [m]; more is a defective
        reading (1 mm per ms is five times the fastest injection speed).
    max_dp : float
        Largest plausible change of the pressure between two cycles [Pa].
    stuck_cycles : int
        A position or pressure reading that keeps the same raw value for this many cycles
        while the pump turns faster than ``stuck_speed`` is stuck: safe stop. 0: off.
    stuck_speed : float
        [rev/s] (YAML rpm).
    max_overruns : int
        Safe stop after this many consecutive controller steps that miss the cycle deadline
        (real time only).
    max_invalid_setpoints : int
        Safe stop after this many consecutive non-finite or out-of-range setpoints; each one is
        replaced by the safe setpoint (the last valid one, ramped toward 0) before it is sent.
    heartbeat_timeout : float
        A node whose heartbeat is older than this is lost [s]: safe stop.
    stop_cycles : int
        Cycles the safe stop keeps SYNC running so the drive can finish its quick stop.
    """

    name: str = _str("name", _NONEMPTY, default="default")
    max_missing: int = _int("max_missing", _AT_LEAST_1, default=10)
    missing_window: int = _int(
        "missing_window",
        _Rule("must be in 1..1000000 (the window is kept in memory)", lambda v: 1 <= v <= 10**6),
        default=100,
    )
    max_missing_rate: float = _num("max_missing_rate", rule=_FRACTION, default=0.3)
    p_trip: float | None = dataclasses.field(
        default=None, metadata={_META: _Spec("p_trip_bar", "float", BAR, _POSITIVE, True)}
    )
    stroke_margin: float = _num("stroke_margin_mm", MM, rule=_NONNEG, default=1.0e-3)
    p_sensor_min: float = _num("p_sensor_min_bar", BAR, rule=None, default=0.0)
    p_sensor_max: float = _num("p_sensor_max_bar", BAR, default=400.0 * BAR)
    x_sensor_margin: float = _num("x_sensor_margin_mm", MM, rule=_NONNEG, default=5.0e-3)
    max_dx: float = _num("max_dx_mm", MM, default=1.0e-3)
    max_dp: float = _num("max_dp_bar", BAR, default=50.0 * BAR)
    stuck_cycles: int = _int("stuck_cycles", default=50)
    stuck_speed: float = _num("stuck_speed_rpm", RPM, default=300.0 * RPM)
    max_overruns: int = _int("max_overruns", _AT_LEAST_1, default=20)
    max_invalid_setpoints: int = _int("max_invalid_setpoints", _AT_LEAST_1, default=3)
    heartbeat_timeout: float = _num("heartbeat_timeout_ms", _MS, default=0.35)
    stop_cycles: int = _int("stop_cycles", _AT_LEAST_1, default=200)
    source: str = ""

    def __post_init__(self) -> None:
        _validate(self)
        if not self.p_sensor_max > self.p_sensor_min:
            raise ConfigError(
                "must be above p_sensor_min_bar",
                key="p_sensor_max_bar",
                value=_yaml_value(self.p_sensor_max, BAR),
            )


class FaultKind(enum.Enum):
    """The faults the fake inverter can inject (``configs/faults/*.yaml``)."""

    TPDO_LOSS = "tpdo_loss"  # frames not sent
    TPDO_LATE = "tpdo_late"  # frames sent late_cycles SYNCs later (then stale)
    DUPLICATE = "duplicate"  # frames sent twice
    STALE = "stale"  # the previous cycle's frame instead of this one
    CORRUPT = "corrupt"  # payload bytes XORed with random non-zero bytes
    WRONG_DLC = "wrong_dlc"  # payload cut (or padded) to dlc bytes
    SENSOR_STUCK = "sensor_stuck"  # the signal keeps the value it had at start_s
    SENSOR_OUT_OF_RANGE = "sensor_out_of_range"  # the signal reports a value outside its range
    SENSOR_ERROR = "sensor_error"  # the sensor status byte reports an error
    INVERTER_FAULT = "inverter_fault"  # the drive faults (EMCY) at start_s
    DIE = "die"  # the fake-inverter process SIGKILLs itself at start_s
    HEARTBEAT_LOSS = "heartbeat_loss"  # both nodes stop their heartbeat at start_s


class FaultFrames(enum.Enum):
    """Which cyclic frames a frame fault hits."""

    ALL = "all"
    SENSOR = "sensor"
    DRIVE1 = "drive1"
    DRIVE2 = "drive2"


class FaultSignal(enum.Enum):
    """The sensor signal of a sensor fault."""

    POSITION = "position"
    PRESSURE = "pressure"


@dataclasses.dataclass(frozen=True)
class FaultSpec:
    """One fault of a plan. Times are cycle time (since the 0x2200 start of the cycle).

    Attributes
    ----------
    kind : FaultKind
    start_s, end_s : float
        Active from ``start_s`` until ``end_s`` [s]; one-shot faults happen at ``start_s``.
    rate : float
        Probability per cycle that a frame fault starts (seeded), 1 = every cycle.
    burst : int
        Cycles a frame fault lasts once started.
    frames : FaultFrames
    late_cycles : int
        ``tpdo_late``: SYNCs the frames are held back.
    dlc : int
        ``wrong_dlc``: the length sent.
    signal : FaultSignal
        Sensor faults: position or pressure.
    value : float or None
        ``sensor_out_of_range``: the reported value (YAML in mm or bar, depending on
        ``signal``); default 600 bar or x_max + 50 mm.
    emcy_code : int
        ``inverter_fault``: the EMCY error code (default 0x2310, continuous over-current).
    """

    kind: FaultKind = _enum("kind", FaultKind)
    start_s: float = _num("start_s", rule=_NONNEG, default=0.0)
    end_s: float = _num("end_s", rule=_NONNEG, default=1.0e9)
    rate: float = _num("rate", rule=_FRACTION, default=1.0)
    burst: int = _int("burst", _AT_LEAST_1, default=1)
    frames: FaultFrames = _enum("frames", FaultFrames, default=FaultFrames.ALL)
    late_cycles: int = _int("late_cycles", _AT_LEAST_1, default=1)
    dlc: int = _int("dlc", _Rule("must be in 0..8", lambda v: 0 <= v <= 8), default=4)
    signal: FaultSignal = _enum("signal", FaultSignal, default=FaultSignal.POSITION)
    value: float | None = dataclasses.field(
        default=None, metadata={_META: _Spec("value", "float", 1.0, None, True)}
    )
    emcy_code: int = _int(
        "emcy_code",
        _Rule("must be in 0x1000..0xFFFF", lambda v: 0x1000 <= v <= 0xFFFF),
        default=0x2310,
    )

    def __post_init__(self) -> None:
        _validate(self)
        if not self.end_s >= self.start_s:
            raise ConfigError("must be >= start_s", key="end_s", value=self.end_s)


@dataclasses.dataclass(frozen=True)
class FaultPlan:
    """A seeded list of faults (``immhil fake-inverter --faults F``).

    Attributes
    ----------
    name : str
    seed : int
        Seed of the random decisions (cycle ``i`` of injection cycle ``c`` draws from
        ``(seed, c, i)``), so a plan replays exactly.
    faults : tuple of FaultSpec
    """

    name: str
    seed: int
    faults: tuple[FaultSpec, ...]
    source: str = ""


# --------------------------------------------------------------------------------------------
# Loader
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Ctx:
    """Where we are: the file and the dotted key path."""

    file: str
    path: str = ""

    def at(self, key: object) -> _Ctx:
        if isinstance(key, int):
            return _Ctx(self.file, f"{self.path}[{key}]")
        return _Ctx(self.file, f"{self.path}.{key}" if self.path else str(key))

    def error(self, message: str, value: object = None) -> ConfigError:
        return ConfigError(message, file=self.file, key=self.path or None, value=value)


def _number(raw: object, ctx: _Ctx) -> float:
    """A YAML scalar -> finite float (bools rejected; '0.8e9'-style strings accepted)."""
    if _is_real(raw):
        try:
            value = float(raw)  # type: ignore[arg-type]
        except OverflowError as err:
            raise ctx.error("number too large", raw) from err
    elif isinstance(raw, str) and _FLOAT_STR.match(raw):
        value = float(raw)
    else:
        raise ctx.error(f"must be a number, got {_type_name(raw)}", raw)
    if not math.isfinite(value):
        raise ctx.error("must be a finite number", raw)
    return value


def _to_si(value: float, scale: float) -> float:
    """``value * scale`` computed exactly on the shortest decimal forms, then rounded once.

    So ``50 cm^3`` becomes exactly the float ``50e-6`` (a plain float product gives
    ``4.9999999999999996e-05``) and SI values compare equal to their decimal literals.
    """
    if scale == 1.0:
        return value
    return float(decimal.Decimal(repr(value)) * decimal.Decimal(repr(scale)))


def _check_rule(rule: _Rule | None, si: object, raw: object, ctx: _Ctx) -> None:
    if rule is not None and not rule.ok(si):
        raise ctx.error(rule.text, raw)


def _suggest(key: object, allowed: Iterable[str]) -> str:
    close = difflib.get_close_matches(str(key), list(allowed), n=1)
    return f"; did you mean '{close[0]}'?" if close else ""


def _convert(spec: _Spec, raw: object, ctx: _Ctx) -> Any:
    """One YAML value -> the field value (SI), with type and rule checks."""
    if spec.kind == "float":
        value: Any = _to_si(_number(raw, ctx), spec.scale)
    elif spec.kind == "int":
        if not _is_int(raw):
            raise ctx.error(f"must be an integer, got {_type_name(raw)}", raw)
        value = int(raw)  # type: ignore[call-overload]
    elif spec.kind == "str":
        if not isinstance(raw, str):
            raise ctx.error(f"must be a string, got {_type_name(raw)}", raw)
        value = raw
    elif spec.kind == "enum":
        allowed = [m.value for m in spec.target]
        if raw not in allowed:
            raise ctx.error(
                f"must be one of {', '.join(map(str, allowed))}{_suggest(raw, allowed)}", raw
            )
        value = spec.target(raw)
    elif spec.kind == "section":
        return _build(spec.target, raw, ctx)
    elif spec.kind == "switchover":
        return _switchover(raw, ctx)
    else:  # pragma: no cover - programming error
        raise TypeError(f"unknown field kind {spec.kind!r}")
    _check_rule(spec.rule, value, raw, ctx)
    return value


def _switchover(raw: object, ctx: _Ctx) -> Switchover:
    """``{position_mm: 25}`` (or time_s, pressure_bar; exactly one) -> :class:`Switchover`."""
    choices = Switchover.CHOICES
    allowed = ", ".join(choices)
    if not isinstance(raw, Mapping):
        raise ctx.error(f"must be a mapping with exactly one of {allowed}", raw)
    for key in raw:
        if key not in choices:
            raise ctx.at(str(key)).error(
                f"unknown key '{key}'{_suggest(key, choices)}; allowed keys: {allowed}",
                raw[key],
            )
    if len(raw) != 1:
        raise ctx.error(
            f"must hold exactly one of {allowed}, got {len(raw)}: {', '.join(raw) or 'none'}",
            dict(raw),
        )
    ((key, value),) = raw.items()
    kind, scale = choices[key]
    si = _to_si(_number(value, ctx.at(key)), scale)
    _check_rule(_POSITIVE, si, value, ctx.at(key))
    return Switchover(kind, si)


def _table(raw: object, cols: list[_Spec], ctx: _Ctx) -> list[tuple[float, ...]]:
    """A list of rows -> one tuple per column (SI), rows stored ascending by column 0."""
    ncols = len(cols)
    label = cols[0].label
    if not isinstance(raw, list) or len(raw) < 2:
        raise ctx.error(f"must be a list of at least 2 rows {label}", raw)
    rows: list[tuple[float, ...]] = []
    for i, row in enumerate(raw):
        rctx = ctx.at(i)
        if not isinstance(row, list) or len(row) != ncols:
            raise rctx.error(f"each row must be a list of exactly {ncols} numbers {label}", row)
        values = []
        for j, (spec, item) in enumerate(zip(cols, row, strict=True)):
            si = _to_si(_number(item, rctx.at(j)), spec.scale)
            _check_rule(spec.rule, si, item, rctx.at(j))
            values.append(si)
        rows.append(tuple(values))
    first = [r[0] for r in rows]
    descending = not cols[0].increasing and first[1] < first[0]
    for i in range(1, len(rows)):
        ok = first[i] < first[i - 1] if descending else first[i] > first[i - 1]
        if not ok:
            how = "increasing" if cols[0].increasing else "monotone (all rows rising or falling)"
            raise ctx.at(i).at(0).error(f"first column must be strictly {how}", raw[i][0])
    if descending:
        rows.reverse()
    return [tuple(r[j] for r in rows) for j in range(ncols)]


def _build(cls: type[_T], raw: object, ctx: _Ctx, **extra: Any) -> _T:
    """Convert and check a YAML mapping into the dataclass ``cls`` using its field specs."""
    specs = _specs(cls)
    allowed = list(dict.fromkeys(s.key for _, s in specs))
    if not isinstance(raw, Mapping):
        raise ctx.error(
            f"must be a mapping with the keys {', '.join(allowed)}, got {_type_name(raw)}", raw
        )
    for key in raw:
        if key not in allowed:
            raise ctx.at(str(key)).error(
                f"unknown key '{key}'{_suggest(key, allowed)}; allowed keys: {', '.join(allowed)}",
                raw[key],
            )
    kwargs: dict[str, Any] = {}
    for name, spec in specs:
        if spec.key not in raw:
            if spec.optional:
                continue
            raise ctx.at(spec.key).error("missing required key")
        if spec.kind == "column":
            if spec.column == 0:
                cols = sorted(
                    ((n, s) for n, s in specs if s.key == spec.key), key=lambda c: c[1].column
                )
                columns = _table(raw[spec.key], [s for _, s in cols], ctx.at(spec.key))
                kwargs.update(zip([n for n, _ in cols], columns, strict=True))
            continue
        kwargs[name] = _convert(spec, raw[spec.key], ctx.at(spec.key))
    try:
        return cls(**kwargs, **extra)
    except ConfigError as err:
        if err.file is not None:
            raise
        key = err.key if not ctx.path else f"{ctx.path}.{err.key}" if err.key else ctx.path
        raise ConfigError(err.message, file=ctx.file, key=key, value=err.value) from err
    except ArithmeticError as err:  # a cross-field check of absurd values: D_s_mm: 1e300
        raise ctx.error(
            f"the values are outside any usable range: a quantity derived from them "
            f"cannot be computed ({type(err).__name__}: {err})"
        ) from err


class _StrictLoader(yaml.SafeLoader):
    """yaml.SafeLoader that refuses duplicate keys (PyYAML silently keeps the last one)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=deep)
            try:
                duplicate = key in seen
                seen.add(key)
            except TypeError:  # unhashable key: let SafeLoader report it
                continue
            if duplicate:
                raise yaml.constructor.ConstructorError(
                    "while constructing a mapping",
                    node.start_mark,
                    f"found duplicate key {key!r}",
                    key_node.start_mark,
                )
        return super().construct_mapping(node, deep=deep)


def yaml_problem(err: yaml.YAMLError) -> str:
    """A PyYAML error as one line: what is wrong and where (PyYAML's own text spans lines)."""
    if isinstance(err, yaml.MarkedYAMLError):
        parts = [p for p in (err.context, err.problem) if p]
        mark = err.problem_mark or err.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        text = ": ".join(parts) or type(err).__name__
        return " ".join(f"{text}{where}".split())
    return " ".join(str(err).split()) or type(err).__name__


def _read_yaml(path: Path) -> dict[str, Any]:
    """Read a YAML file whose top level must be a mapping."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"cannot read the file: {err}", file=str(path)) from err
    try:
        data = yaml.load(text, Loader=_StrictLoader)  # a SafeLoader subclass
    except yaml.YAMLError as err:
        raise ConfigError(f"YAML syntax error: {yaml_problem(err)}", file=str(path)) from err
    except ValueError as err:  # PyYAML's timestamp constructor: "2020-13-45" is no date
        raise ConfigError(f"invalid YAML value: {err}", file=str(path)) from err
    if not isinstance(data, dict):
        raise ConfigError(
            f"the file must hold a mapping of keys to values, got {_type_name(data)}",
            file=str(path),
        )
    return data


def _merge(cls: type, base: Mapping[Any, Any], overrides: Mapping[Any, Any]) -> dict[Any, Any]:
    """Merge YAML-keyed ``overrides`` over ``base`` for the dataclass ``cls``.

    Nested sections (``pump``, ``mpc``, ...) merge key by key; any other value, including the
    ``switchover`` mapping and tables, is replaced as a whole (so ``{"switchover": {"time_s":
    0.5}}`` changes the kind instead of adding a second one).
    """
    specs = {spec.key: spec for _, spec in _specs(cls)}
    merged = dict(base)
    for key, value in overrides.items():
        spec, old = specs.get(key), merged.get(key)
        if (
            spec is not None
            and spec.kind == "section"
            and isinstance(value, Mapping)
            and isinstance(old, Mapping)
        ):
            merged[key] = _merge(spec.target, old, value)
        else:
            merged[key] = value
    return merged


def _load(
    cls: type[_T],
    kind: str,
    name_or_path: str | Path,
    overrides: Mapping[str, Any] | None,
    raw: dict[str, Any] | None = None,
    path: Path | None = None,
) -> _T:
    if path is None:
        path = resolve_config(kind, name_or_path)
    if raw is None:
        raw = _read_yaml(path)
    label = str(path)
    if overrides:
        if not isinstance(overrides, Mapping):
            raise ConfigError(
                f"overrides must be a mapping, got {_type_name(overrides)}", file=label
            )
        raw = _merge(cls, raw, overrides)
        label = f"{path} (with overrides)"
    return _build(cls, raw, _Ctx(label), source=str(path))


def load_machine(
    name_or_path: str | Path, overrides: Mapping[str, Any] | None = None
) -> MachineParams:
    """Load a machine file (``configs/machines/<name>.yaml``).

    Parameters
    ----------
    name_or_path
        A file path or a name resolved by :func:`resolve_config`.
    overrides
        YAML keys merged (nested) over the file before validation, e.g.
        ``{"polymer": {"beta_0_bar": 7000.0}}``.

    Returns
    -------
    MachineParams

    Raises
    ------
    ConfigError
        On any invalid or unknown input.
    """
    return _load(MachineParams, "machines", name_or_path, overrides)


def load_mold(name_or_path: str | Path, overrides: Mapping[str, Any] | None = None) -> MoldParams:
    """Load a mold file (``configs/molds/<name>.yaml``); see :func:`load_machine`."""
    return _load(MoldParams, "molds", name_or_path, overrides)


def load_scenario(
    name_or_path: str | Path, overrides: Mapping[str, Any] | None = None
) -> ScenarioParams:
    """Load a scenario file (``configs/scenarios/<name>.yaml``); see :func:`load_machine`."""
    return _load(ScenarioParams, "scenarios", name_or_path, overrides)


CONTROLLER_HELP = (  # the --controller option of the CLI
    "controller file in configs/controllers or a YAML path: mpc (immhil's tuning of the "
    "paper's MPC), mpc-paper (Tab. III/IV as printed), soa (industrial baseline)"
)


def load_controller(
    name_or_path: str | Path, overrides: Mapping[str, Any] | None = None
) -> MPCParams | SOAParams:
    """Load a controller file (``configs/controllers/<name>.yaml``), dispatching on ``type``.

    ``type: mpc`` (the default when the key is absent, as in older files) gives
    :class:`MPCParams`, ``type: soa`` gives :class:`SOAParams`; any other type is a
    ConfigError. The type belongs to the file: the sections of an MPC file mean nothing to
    the SOA controller, so an override of ``type`` that differs from the file's is rejected
    (load the other file instead) rather than reported as a heap of unknown keys.
    """
    path = resolve_config("controllers", name_or_path)
    raw = _read_yaml(path)
    ctype = raw.get("type", "mpc")
    if not isinstance(ctype, str) or ctype not in _CONTROLLER_TYPES:
        raise ConfigError(
            f"unknown controller type{_suggest(ctype, _CONTROLLER_TYPES)}; known types: "
            f"{', '.join(_CONTROLLER_TYPES)}",
            file=str(path),
            key="type",
            value=ctype,
        )
    if isinstance(overrides, Mapping) and "type" in overrides and overrides["type"] != ctype:
        wanted = overrides["type"]
        known = isinstance(wanted, str) and wanted in _CONTROLLER_TYPES
        why = (
            f" for this file: it holds the sections of type '{ctype}' and an override cannot "
            f"change the type (load a '{wanted}' file instead)"
            if known
            else _suggest(wanted, _CONTROLLER_TYPES)
        )
        raise ConfigError(
            f"unknown controller type{why}; known types: {', '.join(_CONTROLLER_TYPES)}",
            file=f"{path} (with overrides)",
            key="type",
            value=wanted,
        )
    cls = _CONTROLLER_CLASSES[ctype]
    return _load(cls, "controllers", name_or_path, overrides, raw=raw, path=path)


def load_safety(
    name_or_path: str | Path = "default", overrides: Mapping[str, Any] | None = None
) -> SafetyParams:
    """Load a safety supervision file (``configs/safety/<name>.yaml``)."""
    return _load(SafetyParams, "safety", name_or_path, overrides)


def load_faults(name_or_path: str | Path) -> FaultPlan:
    """Load a fault injection plan (``configs/faults/<name>.yaml``).

    The file holds ``name``, ``seed`` and ``faults``, a list of mappings with the keys of
    :class:`FaultSpec`.
    """
    path = resolve_config("faults", name_or_path)
    raw = _read_yaml(path)
    ctx = _Ctx(str(path))
    allowed = ("name", "seed", "faults")
    for key in raw:
        if key not in allowed:
            raise ctx.at(str(key)).error(
                f"unknown key '{key}'{_suggest(key, allowed)}; allowed keys: {', '.join(allowed)}",
                raw[key],
            )
    name = raw.get("name", path.stem)
    if not isinstance(name, str) or not name:
        raise ctx.at("name").error("must be a non-empty string", name)
    seed = raw.get("seed", 0)
    if not _is_int(seed) or seed < 0:
        raise ctx.at("seed").error("must be an integer >= 0", seed)
    items = raw.get("faults")
    if not isinstance(items, list) or not items:
        raise ctx.at("faults").error("must be a non-empty list of faults", items)
    faults = tuple(_build(FaultSpec, item, ctx.at("faults").at(i)) for i, item in enumerate(items))
    return FaultPlan(name=name, seed=int(seed), faults=faults, source=str(path))


# --------------------------------------------------------------------------------------------
# Name resolution
# --------------------------------------------------------------------------------------------


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ConfigError(
            f"unknown config kind{_suggest(kind, KINDS)}; known kinds: {', '.join(KINDS)}",
            value=kind,
        )


def _search_dirs(kind: str) -> list[Path]:
    """./configs/<kind>/ (current directory) first, then the repository's configs/<kind>/."""
    repo = Path(immhil.__file__).resolve().parent.parent / "configs" / kind
    local = Path.cwd() / "configs" / kind
    return [local] if local.resolve() == repo else [local, repo]


def available_configs(kind: str) -> list[str]:
    """Names (file stems) of the ``*.yaml`` files of ``kind`` in the search directories.

    Parameters
    ----------
    kind
        One of :data:`KINDS`.

    Returns
    -------
    list of str
        Sorted, without duplicates.
    """
    _check_kind(kind)
    names = {p.stem for d in _search_dirs(kind) if d.is_dir() for p in d.glob("*.yaml")}
    return sorted(names)


def resolve_config(kind: str, name_or_path: str | Path) -> Path:
    """Find a configuration file.

    An existing file path wins. Otherwise ``<name>.yaml`` is searched in ``./configs/<kind>/``
    (relative to the current directory) and then in the ``configs/<kind>/`` directory of the
    repository (next to the ``immhil`` package). A trailing ``.yaml`` on the name is ignored.

    Parameters
    ----------
    kind
        One of :data:`KINDS`.
    name_or_path
        A file path or a bare name such as ``"default"``.

    Returns
    -------
    Path

    Raises
    ------
    ConfigError
        If nothing is found; the message lists the searched places and the available names.
    """
    _check_kind(kind)
    if not isinstance(name_or_path, str | Path) or str(name_or_path) == "":
        raise ConfigError(
            f"a {kind} config must be given as a file path or a name", value=name_or_path
        )
    path = Path(name_or_path)
    if path.is_file():
        return path
    searched = [str(path)]
    if path.parent == Path(".") and path.name not in (".", ".."):
        name = path.stem if path.suffix in (".yaml", ".yml") else path.name
        for d in _search_dirs(kind):
            candidate = d / f"{name}.yaml"
            searched.append(str(candidate))
            if candidate.is_file():
                return candidate
    names = available_configs(kind)
    raise ConfigError(
        f"no {kind} config found; searched: {', '.join(searched)}; available {kind}: "
        f"{', '.join(names) if names else '(none)'}{_suggest(path.stem, names)}",
        value=str(name_or_path),
    )
