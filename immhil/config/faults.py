"""Fault injection plans (``configs/faults/*.yaml``) of the fake inverter."""

from __future__ import annotations

import dataclasses
import enum
from pathlib import Path

from immhil.config.files import resolve_config
from immhil.config.schema import (
    _AT_LEAST_1,
    _FRACTION,
    _META,
    _NONNEG,
    _build,
    _Ctx,
    _enum,
    _int,
    _is_int,
    _num,
    _read_yaml,
    _Rule,
    _Spec,
    _suggest,
    _validate,
)
from immhil.errors import ConfigError

__all__ = [
    "FaultFrames",
    "FaultKind",
    "FaultPlan",
    "FaultSignal",
    "FaultSpec",
    "load_faults",
]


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
