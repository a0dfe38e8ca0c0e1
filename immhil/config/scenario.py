"""Scenario files (``configs/scenarios/*.yaml``): the set-point profiles of one shot."""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from immhil.config.files import resolve_config
from immhil.config.machine import MachineParams
from immhil.config.schema import (
    _NONEMPTY,
    _NONNEG,
    _NONPOS,
    _POSITIVE,
    _check_rule,
    _col,
    _Ctx,
    _fail,
    _field,
    _is_real,
    _load,
    _num,
    _number,
    _Spec,
    _str,
    _suggest,
    _to_si,
    _validate,
    _yaml_value,
)
from immhil.errors import ConfigError
from immhil.units import BAR, MM

__all__ = [
    "ScenarioParams",
    "Switchover",
    "SwitchoverKind",
    "check_scenario",
    "load_scenario",
]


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

    @classmethod
    def from_yaml(cls, raw: object, ctx: _Ctx) -> Switchover:
        """``{position_mm: 25}`` (or time_s, pressure_bar; exactly one) -> a Switchover."""
        choices = cls.CHOICES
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
        return cls(kind, si)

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
    switchover: Switchover = _field(_Spec("switchover", "custom", target=Switchover))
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


def check_scenario(scenario: ScenarioParams, machine: MachineParams) -> None:
    """Check a scenario against the machine it runs on: the shot starts inside the stroke,
    ``0 < x_start <= x_max`` (``screw.x_max_mm``; the fake inverter refuses a start above it
    by SDO, and the offline simulation would start the screw behind its stroke end).

    Raises
    ------
    ConfigError
        Naming the scenario's file, ``x_start_mm`` and its value.
    """
    x_max = machine.screw.x_max
    if not scenario.x_start <= x_max:
        raise ConfigError(
            f"the start position must lie inside the stroke of machine '{machine.name}': "
            f"0 < x_start_mm <= screw.x_max_mm = {x_max / MM:.6g}"
            + (f" ({machine.source})" if machine.source else ""),
            file=scenario.source or None,
            key="x_start_mm",
            value=scenario.x_start / MM,
        )


def load_scenario(
    name_or_path: str | Path, overrides: Mapping[str, Any] | None = None
) -> ScenarioParams:
    """Load a scenario file (``configs/scenarios/<name>.yaml``); see :func:`load_machine`."""
    return _load(ScenarioParams, resolve_config("scenarios", name_or_path), overrides)
