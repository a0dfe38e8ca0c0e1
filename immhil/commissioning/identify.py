"""``immhil identify``: commissioning experiments and a fit of the uncertain model parameters.

The paper names the parameters of its model that are known only roughly (Sec. IV-C): the bulk
moduli of the oil, ``beta_p`` (supply line) and ``beta_ci`` (cylinders) of eq. (4), the polymer
bulk modulus ``beta_0`` of eq. (2), the volumetric efficiency ``eta_vol`` of eq. (5) and the
inertia ``J_p`` of eq. (6). This module measures them on the machine.

Experiments
-----------
All experiments run with the **nozzle closed** (mold ``melt-cushion``, ``k = 0``): no melt
leaves the antechamber, so every pump revolution either moves the screw (compressing the
melt cushion) or compresses oil, and the pressures stay where the script puts them. Each is
an open-loop script of pump speed setpoints ``n_p^d`` whose segments end on time or on a
measured pressure threshold (all thresholds far below ``p_h^max``, the screw moves a few mm
at most), run through the gateway's own 1 ms loop (:meth:`immhil.gateway.bringup.Gateway.run`,
lockstep by default) as a scripted "controller":

* ``compression-rear`` (``x_s = 0.8 x_max``, a large cushion) and ``compression-front``
  (``x_s = x_0``-sized cushion): compress to 40 bar, hold, compress slowly to 70 bar, hold,
  decompress to 30 bar and to 5 bar. The screw position against the pressure gives the polymer
  compliance ``(x_0 + x_s) / beta_ac(p_ac)``; its pressure dependence (``beta_1``, ``beta_2``
  are taken as known from the Tait fit) separates it from the oil, which the model treats as
  linear. The pump volume minus the cylinder displacement gives the oil compliance
  ``V_p / beta_p + 2 (V_ci0 - A_ci x_s) / beta_ci`` of (4); the two positions separate
  ``beta_p`` (independent of ``x_s``) from ``beta_ci`` (oil volume falls with ``x_s``). The
  leakage ``1 - eta_vol = c_vol p_h`` scales the pump flow with ``p_h`` (only while the pump
  turns: in this model there is no leakage at standstill, so holding a pressure shows none);
  compressing at two speeds and decompressing at two levels gives it a signature of its own,
  but it stays correlated with the oil moduli, which act on the same volume balance. On the
  fake inverter (``default``, sensor noise seed 0) the correlations are
  ``beta_p``/``c_vol`` +0.95, ``beta_p``/``beta_ci`` -0.92, ``beta_ci``/``c_vol`` -0.79, all
  others below 0.11; the standard errors are 0.4 % for ``c_vol``, 0.03 % for ``beta_p`` and
  ``beta_ci``, 0.001 % for ``beta_0`` and ``J_p``. With one screw position only,
  ``beta_p`` and ``beta_ci`` are much less certain (tested).
* ``speed-step``: steps of ``n_p^d`` to -1500 rpm and back at low pressure. The motor torque
  while the drive accelerates the pump at its slew limit is dominated by
  ``2 pi J_p dn_p/dt`` of (6) (about 140 Nm at 50000 rpm/s, the pump torque is a few Nm).

The compression and speed-step records carry information on every parameter; the fit uses all
records together. A "slow free stroke" (open nozzle) would measure ``eta_vol`` at steady flow,
but it needs a second mold on the fake inverter (a process has one mold) and melt leaving the
nozzle on a real machine; with the nozzle closed the pressure-dependent leakage is still
identifiable, so this module does not run one.

Fit
---
The fit re-simulates each experiment with the package's one plant implementation, the
:class:`immhil.plant.drive.InjectionUnit` (complete model (1)-(6), drive ramp, speed PI and delay
line), driven by the *logged* setpoints ``n_p^d`` in the gateway's schedule (a setpoint sent in
cycle ``k`` is latched at SYNC ``k + 1``). The residuals are the differences of ``x_s``,
``p_h``, ``n_p`` and ``tau_el`` between simulation and measurement, each over its noise level
(sensor noise and codec resolution). :func:`scipy.optimize.least_squares` fits the five
factors ``theta_i = value_i / start_i`` from the machine file's values. Confidence: the
covariance ``s^2 (J^T J)^-1`` of the weighted problem at the optimum (``s^2`` the residual
variance), reported as standard errors, 95 % intervals and the correlation matrix. These
intervals assume white measurement noise and a correct model structure; against the fake
inverter both hold, on a real machine model errors dominate and the intervals are optimistic.
The replay starts each experiment at rest at ambient pressure, as the fake inverter does on
0x2200; a real machine must be depressurised before each experiment.

All other machine parameters (areas, volumes, masses, friction, ``eta_hm``, ``beta_1``,
``beta_2``) are taken from the machine file as known; an error in them biases the fit.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import math
import re
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from immhil.control.controller import Measurement
from immhil.control.references import Phase
from immhil.errors import ConfigError, ImmHilError, Interrupted
from immhil.plant.model import I_BETA_0, I_BETA_CI, I_BETA_P, I_C_VOL, I_J_P
from immhil.units import BAR, MM, RPM, UM

if TYPE_CHECKING:
    from immhil.config import MachineParams, MoldParams, ScenarioParams
    from immhil.gateway.session import Session

log = logging.getLogger(__name__)


class IdentifyError(ImmHilError):
    """Identification could not run or did not converge; the message says why."""


@dataclasses.dataclass(frozen=True)
class Parameter:
    """One identified parameter.

    Attributes
    ----------
    name : str
        Paper symbol.
    section, attr : str
        Where it lives in :class:`immhil.config.MachineParams`.
    key : str
        YAML key (with its unit).
    unit : float
        SI value of one YAML unit.
    index : int
        Index in the model's parameter vector (:mod:`immhil.plant.model`).
    label : str
        Unit as printed.
    equation : str
        Where the paper uses it.
    """

    name: str
    section: str
    attr: str
    key: str
    unit: float
    index: int
    label: str
    equation: str


PARAMETERS: tuple[Parameter, ...] = (
    Parameter("beta_p", "hydraulics", "beta_p", "beta_p_bar", BAR, I_BETA_P, "bar", "(4)"),
    Parameter("beta_ci", "hydraulics", "beta_ci", "beta_ci_bar", BAR, I_BETA_CI, "bar", "(4)"),
    Parameter("beta_0", "polymer", "beta_0", "beta_0_bar", BAR, I_BETA_0, "bar", "(2)"),
    Parameter("c_vol", "pump", "c_vol", "c_vol_per_bar", 1.0 / BAR, I_C_VOL, "1/bar", "(5)"),
    Parameter("J_p", "pump", "J_p", "J_p_kg_m2", 1.0, I_J_P, "kg m^2", "(6)"),
)
PARAMETER_NAMES: tuple[str, ...] = tuple(p.name for p in PARAMETERS)

# noise level of each residual channel: sensor noise (machine file) combined with the codec
# resolution (uniform quantisation: step / sqrt(12)); position 1 um, pressure 0.01 bar,
# speed 0.01 rpm, torque 0.1 % of the rated torque (docs/design.md section 3, immhil.bus.codec)
CHANNELS = ("x_s", "p_h", "n_p", "tau_el")


def channel_sigmas(machine: MachineParams) -> np.ndarray:
    """Noise level [SI] of ``x_s``, ``p_h``, ``n_p``, ``tau_el`` used to weight residuals."""
    q = 1.0 / math.sqrt(12.0)
    s = machine.sensors
    return np.array(
        [
            math.hypot(s.x_noise, UM * q),
            math.hypot(s.p_noise, 0.01 * BAR * q),
            0.01 * RPM * q,
            1e-3 * machine.drive.tau_max * q,
        ]
    )


# --------------------------------------------------------------------------------------------
# Experiments: open-loop scripts run by the gateway's loop
# --------------------------------------------------------------------------------------------


class ExperimentKind(enum.Enum):
    """What an experiment excites."""

    COMPRESSION = "compression"
    SPEED_STEP = "speed-step"


@dataclasses.dataclass(frozen=True)
class Segment:
    """One constant setpoint ``n_p`` [rev/s] until ``t_max`` [s] or a pressure threshold.

    ``p_above`` ends the segment when the measured ``p_h >= p_above`` [Pa], ``p_below`` when
    ``p_h <= p_below``.
    """

    n_p: float
    t_max: float
    p_above: float | None = None
    p_below: float | None = None


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A commissioning experiment: start position and setpoint script."""

    name: str
    kind: ExperimentKind
    x_start: float
    segments: tuple[Segment, ...]
    description: str

    @property
    def t_max(self) -> float:
        """Upper bound of its duration [s]."""
        return sum(s.t_max for s in self.segments)

    @property
    def p_max(self) -> float:
        """Highest pressure threshold of the script [Pa] (0 if none)."""
        return max([s.p_above or 0.0 for s in self.segments])


def default_experiments(machine: MachineParams) -> tuple[Experiment, ...]:
    """The three experiments of the module docstring for ``machine`` (closed nozzle)."""
    x_rear = 0.8 * machine.screw.x_max
    x_front = max(machine.screw.x_0, 0.2 * machine.screw.x_max)

    def compression(x: float) -> tuple[Segment, ...]:
        return (
            Segment(0.0, 0.05),
            Segment(-300 * RPM, 4.0, p_above=40 * BAR),
            Segment(0.0, 0.3),
            Segment(-120 * RPM, 4.0, p_above=70 * BAR),
            Segment(0.0, 0.3),
            Segment(300 * RPM, 2.0, p_below=30 * BAR),
            Segment(0.0, 0.2),
            Segment(150 * RPM, 2.0, p_below=8 * BAR),
            Segment(0.0, 0.15),
        )

    step = (
        Segment(0.0, 0.05),
        Segment(-1500 * RPM, 0.06, p_above=30 * BAR),
        Segment(0.0, 0.1),
        Segment(1000 * RPM, 0.1, p_below=10 * BAR),
        Segment(0.0, 0.1),
        Segment(-1500 * RPM, 0.04, p_above=30 * BAR),
        Segment(0.0, 0.1),
    )
    return (
        Experiment(
            "compression-rear",
            ExperimentKind.COMPRESSION,
            x_rear,
            compression(x_rear),
            f"closed nozzle, screw at {x_rear / MM:.0f} mm: compress to 40 and 70 bar, hold, "
            "decompress to 30 and 8 bar",
        ),
        Experiment(
            "compression-front",
            ExperimentKind.COMPRESSION,
            x_front,
            compression(x_front),
            f"closed nozzle, screw at {x_front / MM:.0f} mm: as compression-rear",
        ),
        Experiment(
            "speed-step",
            ExperimentKind.SPEED_STEP,
            x_rear,
            step,
            f"closed nozzle, screw at {x_rear / MM:.0f} mm: n_p^d steps 0 -> -1500 rpm -> 0 "
            "-> +1000 rpm -> 0 -> -1500 rpm -> 0 (p_h below 30 bar)",
        ),
    )


class ScriptedExperiment:
    """An experiment as a controller for the gateway loop: ``step(m) -> n_p^d``.

    Phase ``FILL`` while the script runs, ``DONE`` after its last segment (the gateway then
    ramps the pump down). State is explicit; the cycle index of the measurement is the time.
    """

    name = "identify"
    last = None
    logic = None

    def __init__(self, experiment: Experiment, T_s: float, x_travel_max: float = 20 * MM) -> None:
        self.experiment = experiment
        self.T_s = float(T_s)
        self.x_travel_max = float(x_travel_max)
        self.aborted: str | None = None
        """Why the script stopped early (``None``: it ran to its end)."""
        self._i = 0
        self._k0 = 0
        self._phase = Phase.FILL

    @property
    def phase(self) -> Phase:
        """``FILL`` while running, ``DONE`` when the script has ended."""
        return self._phase

    def warm_up(self) -> None:
        """Nothing to compile: the script is plain Python."""

    def predicted_p_h(self) -> float:
        """NaN: a script has no pressure model (the held value alone is supervised)."""
        return math.nan

    def step(self, m: Measurement) -> float:
        """Setpoint [rev/s] for cycle ``m.k`` from the script and the measured pressure."""
        segs = self.experiment.segments
        if self._phase is Phase.DONE:
            return 0.0
        if abs(m.x_s - self.experiment.x_start) > self.x_travel_max:
            # a closed nozzle lets the screw move a few mm; more means melt is leaving
            self.aborted = (
                f"the screw moved {abs(m.x_s - self.experiment.x_start) / MM:.1f} mm "
                f"(more than {self.x_travel_max / MM:g} mm): is the nozzle closed?"
            )
            self._phase = Phase.DONE
            return 0.0
        while self._i < len(segs):
            s = segs[self._i]
            t = (m.k - self._k0) * self.T_s
            done = (
                t >= s.t_max
                or (s.p_above is not None and m.p_h >= s.p_above)
                or (s.p_below is not None and m.p_h <= s.p_below)
            )
            if not done:
                return float(s.n_p)
            self._i += 1
            self._k0 = m.k
        self._phase = Phase.DONE
        return 0.0


def experiment_scenario(experiment: Experiment, machine: MachineParams) -> ScenarioParams:
    """The :class:`~immhil.config.ScenarioParams` the gateway loop needs for ``experiment``.

    Only ``x_start`` and the pressure limit matter (the references are logged, not used).
    """
    from immhil.config import load_scenario

    base = load_scenario("melt-cushion-soft")
    return dataclasses.replace(
        base,
        name=f"identify-{experiment.name}",
        x_start=experiment.x_start,
        p_limit=min(machine.hydraulics.p_h_max, experiment.p_max + 30 * BAR),
        description=experiment.description,
    )


@dataclasses.dataclass(frozen=True)
class Record:
    """The logged signals of one experiment (SI, per cycle)."""

    experiment: Experiment
    x_s: np.ndarray
    p_h: np.ndarray
    n_p: np.ndarray
    tau_el: np.ndarray
    n_p_d: np.ndarray

    @property
    def cycles(self) -> int:
        """Number of cycles."""
        return int(self.x_s.shape[0])

    @staticmethod
    def from_columns(experiment: Experiment, cols: dict[str, np.ndarray]) -> Record:
        """From the per-cycle columns of a run (:attr:`~immhil.gateway.loop.LoopResult.columns`
        of the gateway, or the simulation's)."""
        col = {c: np.asarray(cols[c], dtype=np.float64).copy() for c in (*CHANNELS, "n_p_d")}
        return Record(experiment, col["x_s"], col["p_h"], col["n_p"], col["tau_el"], col["n_p_d"])

    def measured(self) -> np.ndarray:
        """``(cycles, 4)`` array of ``x_s, p_h, n_p, tau_el``."""
        return np.column_stack([self.x_s, self.p_h, self.n_p, self.tau_el])


# --------------------------------------------------------------------------------------------
# Replay: the plant simulation driven by the logged setpoints
# --------------------------------------------------------------------------------------------


def replay(
    machine: MachineParams,
    mold: MoldParams,
    record: Record,
    values: dict[int, float] | None = None,
) -> np.ndarray:
    """Simulate ``record``'s experiment on ``machine`` with its logged setpoints.

    The plant is :class:`immhil.plant.drive.InjectionUnit` (no noise) at the experiment's start
    position; in cycle ``k`` it advances one SYNC, is sampled, then latches the setpoint the
    gateway sent in cycle ``k - 1`` (the schedule of :class:`immhil.emulator.sync.DriveEmulation`).

    Parameters
    ----------
    values
        Overrides of the model parameter vector ``{index: SI value}`` (the fit's trial values).

    Returns
    -------
    numpy.ndarray, shape (cycles, 4)
        ``x_s, p_h, n_p, tau_el`` at each SYNC.
    """
    from immhil.plant.drive import S_TAU, InjectionUnit
    from immhil.plant.model import X_NP, X_PH, X_XS

    unit = InjectionUnit(machine, mold, record.experiment.x_start)
    for i, v in (values or {}).items():
        unit.P[i] = v
    n = record.cycles
    out = np.empty((n, 4))
    X, DS, n_d = unit.X, unit.DS, record.n_p_d
    prev = 0.0
    for k in range(n):
        unit.advance()
        out[k, 0] = X[X_XS]
        out[k, 1] = X[X_PH]
        out[k, 2] = X[X_NP]
        out[k, 3] = DS[S_TAU]
        unit.latch(prev)
        prev = float(n_d[k])
    return out


# --------------------------------------------------------------------------------------------
# Fit
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Estimate:
    """Nominal (start) and identified value of one parameter with its confidence (SI)."""

    name: str
    start: float
    value: float
    std: float

    @property
    def ci95(self) -> tuple[float, float]:
        """95 % interval ``value +- 1.96 std``."""
        return (self.value - 1.96 * self.std, self.value + 1.96 * self.std)

    @property
    def rel_std(self) -> float:
        """Standard error relative to the value."""
        return self.std / abs(self.value) if self.value else math.inf


@dataclasses.dataclass(frozen=True)
class FitResult:
    """Result of :func:`fit_parameters`."""

    estimates: tuple[Estimate, ...]
    correlation: np.ndarray
    rms_start: dict[str, float]
    """Weighted RMS residual per channel with the start values (1 = at the noise level)."""
    rms_fit: dict[str, float]
    """Weighted RMS residual per channel after the fit."""
    nfev: int
    success: bool
    message: str
    residual_sigma: float
    """``s``: RMS of all weighted residuals at the optimum."""

    def estimate(self, name: str) -> Estimate:
        """The estimate of parameter ``name``."""
        for e in self.estimates:
            if e.name == name:
                return e
        raise KeyError(name)


def _start_values(machine: MachineParams, names: Sequence[str]) -> np.ndarray:
    by = {p.name: p for p in PARAMETERS}
    return np.array([getattr(getattr(machine, by[n].section), by[n].attr) for n in names])


def fit_parameters(
    machine: MachineParams,
    mold: MoldParams,
    records: Sequence[Record],
    *,
    names: Sequence[str] = PARAMETER_NAMES,
    progress: Callable[[int], object] | None = None,
) -> FitResult:
    """Fit ``names`` (default all of :data:`PARAMETERS`) to ``records``; see the module doc.

    The unknowns are the factors ``theta = value / start`` (start: ``machine``), bounded to
    ``[0.2, 5]``. Every other parameter is taken from ``machine``. ``progress(n)`` is called
    after the ``n``-th model evaluation (what it returns is ignored).
    """
    from scipy.optimize import least_squares

    by = {p.name: p for p in PARAMETERS}
    unknown = [n for n in names if n not in by]
    if unknown:
        raise ConfigError(f"unknown parameter(s) {unknown}; known: {list(PARAMETER_NAMES)}")
    params = [by[n] for n in names]
    start = _start_values(machine, names)
    sig = channel_sigmas(machine)
    meas = [r.measured() for r in records]
    counter = [0]

    def residuals(theta: np.ndarray) -> np.ndarray:
        vals = {p.index: float(s * t) for p, s, t in zip(params, start, theta, strict=True)}
        parts = [
            ((replay(machine, mold, r, vals) - m) / sig).ravel()
            for r, m in zip(records, meas, strict=True)
        ]
        counter[0] += 1
        if progress is not None:
            progress(counter[0])
        return np.concatenate(parts)

    def channel_rms(res: np.ndarray) -> dict[str, float]:
        r = res.reshape(-1, 4)
        return {c: float(np.sqrt(np.mean(r[:, i] ** 2))) for i, c in enumerate(CHANNELS)}

    theta0 = np.ones(len(params))
    r0 = residuals(theta0)
    if not np.all(np.isfinite(r0)):
        raise IdentifyError("the simulation with the start values is not finite")
    sol = least_squares(
        residuals,
        theta0,
        bounds=(0.2, 5.0),
        x_scale=np.ones(len(params)),
        diff_step=1e-6,
        xtol=1e-10,
        ftol=1e-10,
        gtol=1e-10,
        max_nfev=200,
        method="trf",
    )
    J = sol.jac
    m_res, n_par = J.shape
    s2 = float(2.0 * sol.cost / max(m_res - n_par, 1))
    try:
        cov = np.linalg.inv(J.T @ J) * s2
    except np.linalg.LinAlgError as err:
        raise IdentifyError(
            "the parameters are not identifiable from these records (singular J^T J)"
        ) from err
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    corr = cov / np.outer(std, std)
    ests = tuple(
        Estimate(p.name, float(s), float(s * t), float(s * e))
        for p, s, t, e in zip(params, start, sol.x, std, strict=True)
    )
    return FitResult(
        estimates=ests,
        correlation=corr,
        rms_start=channel_rms(r0),
        rms_fit=channel_rms(sol.fun),
        nfev=int(sol.nfev),
        success=bool(sol.success),
        message=str(sol.message),
        residual_sigma=math.sqrt(s2),
    )


def identified_machine(machine: MachineParams, fit: FitResult) -> MachineParams:
    """``machine`` with the identified values (``dataclasses.replace`` per section)."""
    by = {p.name: p for p in PARAMETERS}
    sections: dict[str, dict[str, float]] = {}
    for e in fit.estimates:
        p = by[e.name]
        sections.setdefault(p.section, {})[p.attr] = e.value
    changes = {
        sec: dataclasses.replace(getattr(machine, sec), **attrs) for sec, attrs in sections.items()
    }
    return dataclasses.replace(machine, **changes)


# --------------------------------------------------------------------------------------------
# Running the experiments over the bus
# --------------------------------------------------------------------------------------------


def run_experiments(
    session: Session,
    experiments: Sequence[Experiment],
    *,
    lockstep: bool = True,
    out_dir: Path | None = None,
    progress: bool = False,
) -> list[Record]:
    """In ``session``: bring the drive up, run each experiment through the gateway loop;
    the session shuts the drive down on every exit (:class:`~immhil.gateway.session.Session`).

    Each experiment starts a fresh emulated cycle at its ``x_start`` (0x2200, written by
    :meth:`~immhil.gateway.bringup.Gateway.run`); between two experiments the power stage is
    off (no SYNC runs then, and the drive's SYNC watchdog would fault it). Frames (enable,
    run, disable) and ``cycles.csv`` of each go to ``out_dir/<experiment>/``.

    Raises
    ------
    DriveFault
        A node does not answer or the drive faults.
    IdentifyError
        An experiment did not run to its end (pressure threshold not reached, screw moved).
    OutputError
        An experiment's logs could not be written (a full disk: its cycle ramped down).
    """
    from immhil.bus.cia402 import STATUSWORD_OPERATION_ENABLED, STATUSWORD_STATE_MASK
    from immhil.bus.sdo import sdo_read
    from immhil.gateway.loop import LoopOptions
    from immhil.gateway.runlog import RunLogger
    from immhil.gateway.session import open_frame_tap

    machine = session.machine
    if machine is None:
        raise ConfigError("the identification needs a machine", key="machine")
    records: list[Record] = []
    bar = _tqdm(len(experiments), progress, "experiments")
    try:
        with session:
            session.bring_up()
            for i, e in enumerate(experiments):
                bar.set_postfix_str(e.name)
                ctrl = ScriptedExperiment(e, machine.drive.T_s)
                logger = None
                if out_dir is not None:  # the experiment's frames (enable, run, disable)
                    logger = RunLogger(Path(out_dir) / e.name, tap=open_frame_tap(session.target))
                opts = LoopOptions(lockstep=lockstep, fill_timeout=min(e.t_max, 60.0))
                try:
                    state = sdo_read(session.drive, 0x6041) & STATUSWORD_STATE_MASK
                    if i > 0 or state != STATUSWORD_OPERATION_ENABLED:
                        session.enable()  # the power stage is off between experiments
                    res = session.run(experiment_scenario(e, machine), ctrl, opts, logger=logger)
                    trip = res.safety.get("stop_reason")
                    if trip:  # the session's exit secures the drive after the quick stop
                        raise IdentifyError(
                            f"experiment {e.name}: SAFE STOP in cycle "
                            f"{res.safety.get('stop_cycle')}: {trip} "
                            f"({res.safety.get('stop_detail')})"
                        )
                    session.disable()
                    if session.stop is not None and session.stop.is_set():
                        raise Interrupted(session.stop.signum, f"experiment {e.name}")
                finally:
                    if logger is not None:
                        logger.close()
                if logger is not None and logger.failure is not None:
                    raise logger.failure  # the cycle ramped down: a full disk, one line
                if ctrl.aborted:
                    raise IdentifyError(f"experiment {e.name} stopped: {ctrl.aborted}")
                if ctrl.phase is not Phase.DONE:
                    raise IdentifyError(
                        f"experiment {e.name} did not reach its pressure thresholds within "
                        f"{e.t_max:g} s: is the nozzle closed?"
                    )
                records.append(Record.from_columns(e, res.columns))
                bar.update(1)
    finally:
        bar.close()
    return records


def _tqdm(total: int | None, enabled: bool, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, file=sys.stderr, disable=not enabled, desc=desc, unit="exp")


def check_closed_nozzle(mold: MoldParams) -> None:
    """Raise :class:`~immhil.errors.ConfigError` unless the mold is a closed nozzle."""
    if any(k != 0.0 for k in mold.k_tab):
        raise ConfigError(
            "identification runs with the nozzle closed: give a mold with conductance 0 "
            "everywhere (e.g. --mold melt-cushion)",
            file=mold.source,
            key="conductance",
        )


# --------------------------------------------------------------------------------------------
# Outputs: machine YAML, JSON, report
# --------------------------------------------------------------------------------------------


def _fmt(v: float) -> str:
    return f"{v:.6g}"


def write_machine_yaml(machine: MachineParams, fit: FitResult, path: Path) -> Path:
    """The machine file of ``machine`` with the identified values, validated by loading it.

    The original text is kept (comments included); the value of each identified key is
    replaced and its comment says what it was; ``name`` gets the suffix ``-identified``.
    """
    from immhil.config import load_machine

    src = Path(machine.source)
    text = src.read_text()
    by = {p.name: p for p in PARAMETERS}
    for e in fit.estimates:
        p = by[e.name]
        lo, hi = e.ci95
        pat = re.compile(rf"^(\s*{re.escape(p.key)}:\s*)([^\s#]+)[^\n]*$", re.M)
        new = (
            f"{_fmt(e.value / p.unit)}  # identified: 95 % [{_fmt(lo / p.unit)}, "
            f"{_fmt(hi / p.unit)}]; {src.name} had {_fmt(e.start / p.unit)}"
        )

        def keep_key(mm: re.Match[str], new: str = new) -> str:
            return mm.group(1) + new

        text, n = pat.subn(keep_key, text, count=1)
        if n != 1:
            raise ConfigError(f"key '{p.key}' not found in the machine file", file=str(src))
    text, n = re.subn(
        r"^name:\s*(\S+)", lambda mm: f"name: {mm.group(1)}-identified", text, count=1, flags=re.M
    )
    header = (
        f"# Written by 'immhil identify' from {src.name} on "
        f"{time.strftime('%Y-%m-%d %H:%M:%S')}:\n# {', '.join(e.name for e in fit.estimates)} "
        "identified on the machine (closed-nozzle compressions and speed steps); see "
        "identify.md.\n"
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(header + text)
    back = load_machine(path)
    for e in fit.estimates:
        p = by[e.name]
        got = getattr(getattr(back, p.section), p.attr)
        if not math.isclose(got, e.value, rel_tol=1e-5):
            raise ConfigError(f"written value of {p.key} reads back as {got}", file=str(path))
    return path


def result_dict(
    machine: MachineParams,
    fit: FitResult,
    records: Sequence[Record],
    truth: MachineParams | None = None,
) -> dict[str, Any]:
    """The JSON result (edge units: bar, 1/bar, kg m^2)."""
    by = {p.name: p for p in PARAMETERS}
    params = {}
    for e in fit.estimates:
        p = by[e.name]
        lo, hi = e.ci95
        d = {
            "key": p.key,
            "unit": p.label,
            "equation": p.equation,
            "start": e.start / p.unit,
            "identified": e.value / p.unit,
            "std": e.std / p.unit,
            "ci95": [lo / p.unit, hi / p.unit],
            "rel_std": e.rel_std,
            "change": e.value / e.start - 1.0,
        }
        if truth is not None:
            tv = getattr(getattr(truth, p.section), p.attr)
            d["reference"] = tv / p.unit
            d["rel_error"] = e.value / tv - 1.0
        params[e.name] = d
    return {
        "machine": machine.name,
        "machine_file": machine.source,
        "experiments": [
            {
                "name": r.experiment.name,
                "kind": r.experiment.kind.value,
                "description": r.experiment.description,
                "x_start_mm": r.experiment.x_start / MM,
                "cycles": r.cycles,
                "p_h_max_bar": float(np.max(r.p_h)) / BAR,
                "x_travel_mm": float(np.ptp(r.x_s)) / MM,
            }
            for r in records
        ],
        "parameters": params,
        "correlation": {
            "names": [e.name for e in fit.estimates],
            "matrix": fit.correlation.tolist(),
        },
        "rms_start": fit.rms_start,
        "rms_fit": fit.rms_fit,
        "residual_sigma": fit.residual_sigma,
        "nfev": fit.nfev,
        "success": fit.success,
        "message": fit.message,
    }


def format_table(res: dict[str, Any]) -> str:
    """Nominal vs identified, as printed and in the report (Markdown table)."""
    lines = [
        "| parameter | unit | machine file | identified | 95 % interval | rel. std | change |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, d in res["parameters"].items():
        lo, hi = d["ci95"]
        lines.append(
            f"| {name} {d['equation']} | {d['unit']} | {_fmt(d['start'])} | "
            f"{_fmt(d['identified'])} | [{_fmt(lo)}, {_fmt(hi)}] | "
            f"{100 * d['rel_std']:.3f} % | {100 * d['change']:+.1f} % |"
        )
    return "\n".join(lines)


def plot_fit(
    records: Sequence[Record],
    sims_start: Sequence[np.ndarray],
    sims_fit: Sequence[np.ndarray],
    machine: MachineParams,
    path: Path,
) -> Path:
    """Measured vs model responses (machine file and identified) of every experiment."""
    from immhil.record.plots import _plt

    plt = _plt()
    n = len(records)
    fig, ax = plt.subplots(4, n, figsize=(4.5 * n, 10), sharex="col", squeeze=False)
    scale = (MM, BAR, RPM, 1.0)
    ylab = ("x_s [mm]", "p_h [bar]", "n_p [rpm]", "tau_el [Nm]")
    T_s = machine.drive.T_s
    for j, (r, s0, s1) in enumerate(zip(records, sims_start, sims_fit, strict=True)):
        t = np.arange(r.cycles) * T_s
        meas = r.measured()
        for i in range(4):
            a = ax[i, j]
            a.plot(t, meas[:, i] / scale[i], lw=1.6, label="measured")
            a.plot(t, s0[:, i] / scale[i], "--", lw=1.0, label="model, machine file")
            a.plot(t, s1[:, i] / scale[i], ":", lw=1.4, color="k", label="model, identified")
            if j == 0:
                a.set_ylabel(ylab[i])
            a.grid(alpha=0.3)
        ax[0, j].set_title(r.experiment.name)
        ax[3, j].set_xlabel("t [s]")
    ax[0, 0].legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def write_report(res: dict[str, Any], path: Path, plot_name: str | None) -> Path:
    """``identify.md``: experiments, nominal vs identified with confidence, fit quality."""
    names = res["correlation"]["names"]
    corr = np.array(res["correlation"]["matrix"])
    lines = [
        f"# Parameter identification of '{res['machine']}'",
        "",
        f"Machine file: `{res['machine_file']}`. Method: the logged setpoints replayed through "
        "the complete model (1)-(6) with the drive (immhil.plant.drive.InjectionUnit), weighted "
        "least squares on x_s, p_h, n_p, tau_el (scipy.optimize.least_squares); 95 % intervals "
        "from s^2 (J^T J)^-1 (white noise, correct model structure assumed: optimistic on a "
        "real machine).",
        "",
        "## Experiments (nozzle closed)",
        "",
        "| experiment | x_start | cycles | max p_h | screw travel | script |",
        "|---|---|---|---|---|---|",
    ]
    for e in res["experiments"]:
        lines.append(
            f"| {e['name']} | {e['x_start_mm']:.0f} mm | {e['cycles']} | "
            f"{e['p_h_max_bar']:.1f} bar | {e['x_travel_mm']:.2f} mm | {e['description']} |"
        )
    lines += ["", "## Nominal vs identified", "", format_table(res), ""]
    if any("reference" in d for d in res["parameters"].values()):
        lines += ["Against the reference values given to the report:", ""]
        for n, d in res["parameters"].items():
            if "reference" in d:
                lines.append(
                    f"- {n}: reference {_fmt(d['reference'])} {d['unit']}, error "
                    f"{100 * d['rel_error']:+.3f} %"
                )
        lines.append("")
    lines += [
        "## Correlation of the estimates",
        "",
        "| | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for i, n in enumerate(names):
        lines.append(f"| {n} | " + " | ".join(f"{c:+.2f}" for c in corr[i]) + " |")
    lines += [
        "",
        "## Fit quality (RMS residual over its noise level; 1 = at the noise)",
        "",
        "| channel | machine file | identified |",
        "|---|---|---|",
    ]
    for c in CHANNELS:
        lines.append(f"| {c} | {res['rms_start'][c]:.3g} | {res['rms_fit'][c]:.3g} |")
    lines += ["", f"{res['nfev']} model evaluations; {res['message']}", ""]
    if plot_name:
        lines += [f"![measured vs model]({plot_name})", ""]
    path = Path(path)
    path.write_text("\n".join(lines))
    return path


__all__ = [
    "PARAMETERS",
    "PARAMETER_NAMES",
    "Estimate",
    "Experiment",
    "ExperimentKind",
    "FitResult",
    "IdentifyError",
    "Parameter",
    "Record",
    "ScriptedExperiment",
    "Segment",
    "check_closed_nozzle",
    "default_experiments",
    "experiment_scenario",
    "fit_parameters",
    "identified_machine",
    "replay",
    "result_dict",
    "run_experiments",
    "write_machine_yaml",
    "write_report",
]
