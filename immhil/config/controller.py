"""Controller files (``configs/controllers/*.yaml``): Tab. III and IV of the paper, SOA baseline.

A file's ``type`` (``mpc`` or ``soa``) selects its schema (:func:`load_controller`).
"""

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
    _AT_LEAST_1,
    _MS,
    _NONEMPTY,
    _NONNEG,
    _UNIT,
    _enum,
    _fail,
    _int,
    _load,
    _num,
    _read_yaml,
    _Rule,
    _section,
    _str,
    _suggest,
    _validate,
)
from immhil.errors import ConfigError
from immhil.units import BAR, MM, RPM

__all__ = [
    "CONTROLLER_HELP",
    "EstimatorTuning",
    "IterationScheme",
    "JacobianMode",
    "MPCParams",
    "MPCTuning",
    "SOAMeasurementTuning",
    "SOAPackingTuning",
    "SOAParams",
    "SOAPlannerTuning",
    "SOAPressureTuning",
    "SOAVelocityTuning",
    "VelocityBoundPoint",
    "check_controller",
    "load_controller",
    "max_horizon",
]


class JacobianMode(enum.Enum):
    """How the MPC linearises the prediction model."""

    FROZEN = "frozen"
    """Derivatives at the start of the horizon, first iteration only (the paper, Sec. IV)."""
    EXACT = "exact"
    """Derivatives along the predicted trajectory in every iteration."""


class IterationScheme(enum.Enum):
    """How the MPC iterates towards the OCP's optimum in one sample."""

    PAPER = "paper"
    """App. B as printed: full Riccati steps of the QP (36), ``r`` in the backward pass only,
    the frozen (or exact) linearisation for the gradient too. No globalisation; with frozen
    Jacobians or ``r < 1`` its fixed point is not the OCP's optimum (docs/mpc.md)."""
    LINE_SEARCH = "line_search"
    """immhil's globalised scheme (issue 16): the exact gradient (adjoint along the
    trajectory), the model of ``jacobians`` and ``r`` for the step, and an Armijo line search
    on the cost; converges to a stationary point of the OCP in either Jacobian mode."""


class VelocityBoundPoint(enum.Enum):
    """Where the MPC evaluates the velocity profile ``v_s^d`` in the penalty (26).

    ``v_s,j = (x_s,j - x_s,j-1) / T_p`` is, with the explicit Euler step (22), the model's
    velocity at the start of stage j, ``x_s,j-1``. (26) as printed compares it with
    ``v_s^d(x_s,j)``, the profile one stage further on. Where the profile falls with
    position, that bound is stricter than the profile by ``|dv_s^d/dx_s| |v_s| T_p``, and the
    screw runs that much below ``v_s^d`` (in the 110 -> 60 mm/s ramp of ``form-injection``:
    slope 5 1/s, 80 mm/s, T_p = 10 ms). The lag measured with each choice: docs/mpc.md,
    "Where (26) evaluates the velocity profile"
    (``tests/control/test_mpc.py::test_velocity_bound_at_the_stage_start_removes_the_ramp_lag``).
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
    iteration : IterationScheme
        The iteration per sample; default ``paper``, App. B as printed.
    vs_gain_T_s : float
        Time constant of the velocity gain kappa_v of (26) [s] (YAML ``vs_gain_T_ms``); 0
        (default, the paper): no gain, kappa_v = 1. immhil's addition, docs/mpc.md "The
        velocity gain": the ratio of the measured screw velocity to the model's (9) at the
        measured state, which scales the predicted velocity in (26) only.
    vs_gain_max : float
        Upper bound of kappa_v (>= 1; default 1.5). kappa_v is never below 1: the gain makes
        the velocity bound stricter, never looser.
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
    iteration: IterationScheme = _enum("iteration", IterationScheme, default=IterationScheme.PAPER)
    vs_gain_T_s: float = _num("vs_gain_T_ms", _MS, rule=_NONNEG, default=0.0)
    vs_gain_max: float = _num("vs_gain_max", rule=_AT_LEAST_1, default=1.5)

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


CONTROLLER_HELP = (  # the --controller option of the CLI
    "controller file in configs/controllers or a YAML path: mpc (immhil's tuning of the "
    "paper's MPC), mpc-paper (Tab. III/IV as printed), soa (industrial baseline)"
)


MPC_STEP_PER_STAGE_S = 5.0e-6
"""What one prediction stage adds to the p99 of an MPC step [s], rounded up from the slowest
measured sitting (docs/mpc.md, "Horizon": p99 232.9 us at N = 48, 4.85 us per stage; the
fastest sitting 2.8 us)."""

MPC_CYCLE_SHARE = 0.5
"""The share of the cycle T_s the MPC step may take at its p99: the loop's control budget is
at most 0.6 T_s (docs/realtime.md), and the loop's own work around the step (frames, the
estimator, the record) takes about 0.1 ms of it at its p99."""


def max_horizon(T_s: float) -> int:
    """The longest horizon N the cycle time ``T_s`` [s] allows: the N whose measured step p99
    (:data:`MPC_STEP_PER_STAGE_S` per stage) stays within :data:`MPC_CYCLE_SHARE` of T_s;
    100 at T_s = 1 ms (the controller files use 6). A longer horizon misses every deadline:
    N = 10000 tripped the drive's SYNC watchdog in cycle 1."""
    return max(1, math.floor(MPC_CYCLE_SHARE * T_s / MPC_STEP_PER_STAGE_S + 1e-9))


def check_controller(params: MPCParams | SOAParams, machine: MachineParams) -> None:
    """Check a controller file against the machine it runs on: an MPC's horizon ``mpc.N`` at
    most :func:`max_horizon` of the machine's cycle time ``drive.T_s_ms``. The SOA baseline
    has no horizon.

    Raises
    ------
    ConfigError
        Naming the controller's file, ``mpc.N`` and its value.
    """
    if not isinstance(params, MPCParams):
        return
    n_max = max_horizon(machine.drive.T_s)
    if params.mpc.N > n_max:
        raise ConfigError(
            f"the horizon is longer than the cycle time T_s = {machine.drive.T_s / _MS:.6g} ms "
            f"of machine '{machine.name}' allows: N <= {n_max} (an MPC step grows by about "
            f"{MPC_STEP_PER_STAGE_S * 1e6:.0f} us per stage at its p99 and may take "
            f"{MPC_CYCLE_SHARE:.0%} of the cycle; docs/mpc.md, Horizon)",
            file=params.source or None,
            key="mpc.N",
            value=params.mpc.N,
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
    return _load(cls, path, overrides, raw=raw)
