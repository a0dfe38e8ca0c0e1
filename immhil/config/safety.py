"""Safety files (``configs/safety/*.yaml``): what the gateway supervises every cycle."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from immhil.config.files import resolve_config
from immhil.config.schema import (
    _AT_LEAST_1,
    _FRACTION,
    _META,
    _MS,
    _NONEMPTY,
    _NONNEG,
    _POSITIVE,
    _int,
    _load,
    _num,
    _Rule,
    _Spec,
    _str,
    _validate,
    _yaml_value,
)
from immhil.errors import ConfigError
from immhil.units import BAR, MM, RPM

__all__ = [
    "SafetyParams",
    "load_safety",
]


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
    max_foreign_frames : int
        Safe stop after this many frames that only a master sends (SYNC, the drive's RPDO,
        NMT, SDO requests to the gateway's nodes) or TPDOs of a second producer, none of them
        sent by this gateway (``another_master`` / ``second_producer``). One can be a
        tool's stray frame; three in one run are another master.
    stamp_slack : float
        A TPDO counts for cycle ``k`` only if the bus stamped it after the gateway sent SYNC
        ``k`` and before the cycle's receive deadline, each widened by this [s] (YAML
        ``stamp_slack_ms``). 0 on one host: the socket transport and SocketCAN stamp in the
        clock the gateway reads when it sends, and an answer enters the bus after its SYNC.
        An adapter whose hardware stamps drift from the host's clock needs its drift here.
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
    max_foreign_frames: int = _int("max_foreign_frames", _AT_LEAST_1, default=3)
    stamp_slack: float = _num(
        "stamp_slack_ms", _MS,
        rule=_Rule("must be in 0..100 ms", lambda v: 0.0 <= v <= 0.1), default=0.0,
    )  # fmt: skip
    source: str = ""

    def __post_init__(self) -> None:
        _validate(self)
        if not self.p_sensor_max > self.p_sensor_min:
            raise ConfigError(
                "must be above p_sensor_min_bar",
                key="p_sensor_max_bar",
                value=_yaml_value(self.p_sensor_max, BAR),
            )


def load_safety(
    name_or_path: str | Path = "default", overrides: Mapping[str, Any] | None = None
) -> SafetyParams:
    """Load a safety supervision file (``configs/safety/<name>.yaml``)."""
    return _load(SafetyParams, resolve_config("safety", name_or_path), overrides)
