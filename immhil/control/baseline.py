"""The industrial state-of-the-art (SOA) baseline controller (the paper's Sec. IV-B).

The paper compares its MPC with "the industrial state-of-the-art (SOA) controller (PID-based
control strategy with trajectory planning that takes into account the limits of the injection
molding machine, and a heuristic method to meet the pressure limits during the injection
process)" and publishes nothing more about it. :class:`SOAController` is what a commissioning
engineer builds on a servo-pump machine for the control task of Sec. III-A; the gaps the paper
leaves are closed as written below.

Structure (all loops output the pump speed setpoint ``n_p^d`` [rev/s]; ``n_p < 0`` injects,
``v_s < 0`` injects, ``dp_h/dn_p < 0``):

Signal conditioning
    The screw velocity is not measured. ``v_hat`` is the backward difference of the measured
    position, ``(x_s[k] - x_s[k-1]) / T_s``, through a first-order low-pass
    ``y += a (u - y)``, ``a = T_s / (T_v + T_s)`` (``T_v`` = ``velocity_filter_ms``; the 2 um
    position noise of the default machine gives ~2.8 mm/s on the raw difference and ~1 mm/s
    after a 2 ms filter, at the price of ~2 ms extra phase lag). The D-term acts on the
    acceleration ``a_hat``, the backward difference of ``v_hat`` through a second low-pass
    ``T_a``; the pressure rate ``dp_hat`` likewise from ``p_hat``. The pressure loops see
    ``p_hat``, ``p_h`` through a low-pass ``T_p``: without it the lightly damped mechanical
    resonance (see Tuning) leaves the pressure limiter less than 1 dB of gain margin.
    A frame marked stale (``fresh=False``) does not update the estimates; the next fresh one is
    differenced over the true time elapsed.

Filling, velocity loop (Sec. III-A (i))
    Trajectory planner: the reference ``v_ref`` follows the operator's ``v_s^d(x_s)``
    (evaluated at the measured position) through a rate limiter whose limits are the screw
    accelerations the drive allows, ``dv/dt = g dn/dt`` with ``g = V_th eta_vol / (2 A_ci)``:
    ``accel_fraction`` of ``dn_min`` towards faster injection and of ``dn_max`` towards slower;
    its magnitude is limited to ``speed_fraction g n_max``. The fractions leave the PID
    headroom: a reference planned at 100 % of the drive's ramp would make every correction run
    into the drive's own ramp limiter. The planner is causal in time: it does not look ahead
    along the profile, so where ``v_s^d`` falls faster (per unit time) than the planned
    deceleration, the screw is faster than ``v_s^d`` for a while. That, and the PID acting on
    errors only once it sees them (3 ms late), are the structural sources of the velocity
    violations the paper reports for the SOA; the MPC predicts through the profile and the
    delay.

    PID: ``n_v = n_ff + K_p e + I + D`` with feedforward ``n_ff = v_ref / g =
    2 A_ci v_ref / (V_th eta_vol(p_hat))`` (the stationary flow balance of pump and
    cylinders), ``I += K_i T_s e`` and ``D = -K_d a_hat`` (on the measurement, so a reference
    change does not kick the output). The error ``e = v_sym - v_hat`` compares the estimate
    with ``v_sym``, the planned reference through a model of the feedforward path (dead time
    ``feedback_delay_ms``, first-order lag ``feedback_lag_ms``: the 3 ms delay, the drive's
    speed loop and the velocity filter). This setpoint symmetrisation, standard in servo
    drives with feedforward, keeps the PID from integrating the feedforward's own lag during
    the acceleration ramp (without it: 29 mm/s velocity overshoot at the end of the ramp).

Filling, pressure limiter (the "heuristic method to meet the pressure limits")
    An override PI on ``e_l = p_h^max - p_hat``: ``n_l = I_l - K_pl e_l``. The applied
    setpoint is whichever of ``n_v``, ``n_l`` asks for less injection speed: the larger one
    (``n < 0`` injects), ``max(n_v, n_l)``. The inactive controller tracks the applied setpoint
    by external reset: its integrator is set so that without its P (and D) part it would output
    the applied setpoint (``I_l = n``, ``I_v = n - n_ff``); its P-part is then the selection
    margin. So the limiter takes over when ``p_hat`` reaches the limit (a little earlier if
    the velocity loop is just asking for more injection), and hands back once the pressure has
    fallen so far below the limit that the limiter would ask for more injection than the
    velocity loop. Both transitions are continuous in ``n`` (``max`` of two continuous
    signals): bumpless. Because the limiter acts only when the limit is reached, 3 ms late,
    and the drive can slow the pump only at ``dn_max``, the pressure overshoots the limit by an
    amount that grows with the pressure rise rate: the structural weakness of the paper's
    Fig. 9.

Packing (Sec. III-A (ii))
    PI on the pressure with a feedforward: ``n_k = n_ff - K_p e - I``, ``I += K_i T_s e``,
    ``e = p_sym - p_hat``. Trajectory planning again: ``p_h^d(t)`` (steps with 10 ms ramps on
    the melt-cushion profiles) goes through a rate- and acceleration-limited planner
    (:class:`_PressurePlanner`) whose bounds are the drive's speed and slew limits translated
    with the commissioned gain ``ff_gain ~ |dp_h/dt| / |n_p|`` (and, for rising pressure, by
    the velocity limit below). The feedforward is the planned rate through that gain,
    ``n_ff = -w / ff_gain``; ``p_sym`` is the planned pressure through the same reference model
    as in filling. ``ff_gain`` is one commissioned value; the true ``|Phi_p|`` of eq. (13a)
    ranges ~12-42 bar/rev over stroke and pressure and the SOA does not schedule it (neither
    gains nor feedforward), which is why it loses to the MPC on the soft melt cushion (Fig. 13).

    Switch-over is bumpless: on the first packing cycle the planner starts at ``p_hat`` with
    the rate the last filling setpoint produces through ``ff_gain``, and the integrator is set
    so that the PI outputs the last filling setpoint. The velocity limit ``v_s >= v_s^d(x_s)``
    holds in packing as well, as a lower clamp of the setpoint at ``v_s^d(x_s) / g`` (the
    setpoint of that velocity at stationary flow); at switch-over the clamp starts from the
    last filling setpoint and moves to that value at the planned slew rate, so that it does not
    cut the setpoint in one step (the filling loop needed more than ``v_s^d / g`` while the oil
    was being compressed).

Output and anti-windup
    The setpoint is always clamped to ``+-n_max``. The active integrator uses conditional
    integration: it is frozen while the output is clamped (by ``n_max`` or, in packing, by the
    velocity limit) and the error pushes further into the clamp. After DONE the setpoint is 0.

Tuning (``configs/controllers/soa.yaml``), for the default machine
    Loop shaping as a commissioning engineer would do it from a plant model: the complete
    plant (eqs. (1)-(6)) with the drive's speed PI, linearised at stationary operating points,
    discretised with zero-order hold at ``T_s = 1 ms``, with the total delay of 3 cycles (the
    drive's 2-cycle delay line plus one cycle of computation: a measurement of SYNC k acts on
    the plant from t_{k+2} on), filters and estimators included. Operating points: the
    form-injection profiles on the molds plate, thin-wall and late-rise (filling at 10-110 mm/s,
    up to the nearly full cavity) and both melt cushions at 30 and 60 bar. Worst margins over
    those points:

    * velocity PID, ``K_p = 11 rpm per mm/s`` (0.6 of the inverse plant gain
      ``2 A_ci / V_th = 19.1 rpm per mm/s``), ``K_i = 1900 rpm per mm`` (``T_n = 5.8 ms``),
      ``K_d = 0.01 rpm per mm/s^2``, ``T_v = T_a = 2 ms``: the plant ``n_p -> v_s`` is nearly
      static (the drive's speed loop and the oil compression add ~5 ms of lag), so the loop is
      integral-dominated; crossover 83-111 rad/s, phase margin >= 62 deg, gain margin >= 9.4 dB
      (58 deg, 9.2 dB without the D-term). The D-term stays small: the lightly damped
      mechanical resonance of screw mass against oil and melt (~650-700 rad/s, damping ~0.05)
      is right there, and ``K_d = 0.04`` already lifts it through 0 dB;
    * pressure limiter, ``K_p = 100 rpm/bar``, ``K_i = 2000 rpm/(bar s)`` (``T_n = 50 ms``,
      near the pressure pole of the filling mold, 25-35 rad/s), ``T_p = 2 ms``: phase margin
      >= 84 deg while the mold fills (crossover 22-52 rad/s), 43 deg at the end of the fill
      where the cavity is full and the plant turns into an underdamped integrator; gain margin
      >= 8.3 dB, set by the mechanical resonance (0.9 dB without the 2 ms pressure filter);
    * packing PI, ``K_p = 90 rpm/bar``, ``K_i = 1200 rpm/(bar s)`` (``T_n = 75 ms``),
      ``T_p = 2 ms``: the plant is close to the integrator ``Phi_p / s`` (``dp_h/dn_p`` from
      ``estimator_phi``: ~-2.6e6 Pa/rev at a filling point, -3.6e6 to -4.2e6 Pa/rev on the stiff
      and -2.1e6 to -2.5e6 Pa/rev on the soft melt cushion, but the mechanical resonance lifts
      the soft cushion's gain near crossover); crossover 61-89 rad/s, phase margin >= 58 deg,
      gain margin >= 9 dB. ``K_p`` is bounded by the 3 ms delay plus the drive's ~5 ms lag:
      ``K_p = 200 rpm/bar`` leaves 19 deg and 2.3 dB.

    The gains are fixed over the stroke (no scheduling on ``Phi_p``), as on the machine. The
    controller is plain Python (a few dozen float operations per cycle, ~20 us): nothing to
    gain from numba here.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass

from immhil.config import MachineParams, ScenarioParams, SOAParams
from immhil.control.controller import Measurement
from immhil.control.references import Phase, PhaseLogic, References, Switchover

__all__ = ["ActiveLoop", "SOAController", "SOAStepInfo"]


class ActiveLoop(enum.Enum):
    """Which loop produced the setpoint of a cycle."""

    VELOCITY = "velocity"
    """Filling: the velocity PID (the pressure is below its limit)."""
    PRESSURE_LIMIT = "pressure-limit"
    """Filling: the override pressure limiter asks for less injection speed."""
    PACKING = "packing"
    """Packing: the pressure PI (possibly clamped by the velocity limit, see ``clamp``)."""
    DONE = "done"
    """After packing: setpoint 0."""


@dataclass(frozen=True, slots=True)
class SOAStepInfo:
    """What one :meth:`SOAController.step` reports (SI; NaN where a field does not apply).

    Attributes
    ----------
    k
        Cycle index of the measurement.
    phase
        Phase after the phase logic ran on this measurement.
    loop
        The loop that produced the setpoint.
    clamp
        ``""``, ``"n_max"`` (speed limit) or ``"v_limit"`` (packing velocity limit): the clamp
        that bound the setpoint, if any.
    n_p_d
        Setpoint returned [rev/s].
    v_d, v_ref, v_hat
        Desired velocity ``v_s^d(x_s)``, planned reference and estimate [m/s].
    p_d, p_ref, p_hat
        Desired pressure (``p_h^max`` in filling, ``p_h^d(t)`` in packing), the planned
        reference of the active pressure loop and the filtered measurement [Pa].
    n_ff
        Feedforward of the active phase's main loop [rev/s].
    n_velocity, n_pressure
        Filling: outputs of the velocity PID and of the pressure limiter before selection;
        packing: NaN and the pressure PI's output before clamping [rev/s].
    n_v_limit
        Packing: the lower setpoint clamp that enforces ``v_s >= v_s^d(x_s)`` [rev/s].
    """

    k: int
    phase: Phase
    loop: ActiveLoop
    clamp: str
    n_p_d: float
    v_d: float
    v_ref: float
    v_hat: float
    p_d: float
    p_ref: float
    p_hat: float
    n_ff: float
    n_velocity: float
    n_pressure: float
    n_v_limit: float


_NAN = math.nan


def _alpha(T_filter: float, T_s: float) -> float:
    """Coefficient ``a`` of the first-order low-pass ``y += a (u - y)`` (1 = no filter)."""
    return T_s / (T_filter + T_s)


def _clip(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else (hi if v > hi else v)


def _integrate(I: float, dI: float, u: float, lo: float, hi: float) -> float:
    """Conditional integration: ``I + dI`` unless the output ``u`` (computed with ``I + dI``)
    is beyond a clamp and ``dI`` pushes it further out."""
    if (u > hi and dI > 0.0) or (u < lo and dI < 0.0):
        return I
    return I + dI


class _ReferenceModel:
    """Dead time of ``n`` cycles followed by a first-order lag (setpoint symmetrisation).

    Models the path feedforward -> drive -> plant -> filtered measurement, so that a loop
    compares its measurement with what the feedforward alone would have produced by now.
    """

    def __init__(self, n_delay: int, alpha: float, y0: float = 0.0) -> None:
        self._line: deque[float] = deque([y0] * n_delay)
        self._alpha = alpha
        self.y = y0

    def __call__(self, u: float) -> float:
        if self._line:
            self._line.append(u)
            u = self._line.popleft()
        self.y += self._alpha * (u - self.y)
        return self.y


class _PressurePlanner:
    """Rate- and acceleration-limited pressure reference for packing.

    The pressure rate is ``dp_h/dt = Phi_p n_p`` (closed nozzle), so with the commissioned
    gain ``|Phi_p| ~ ff_gain`` the drive's speed limit bounds the rate ``w`` and its slew
    limits bound ``dw/dt``. The planner moves ``r`` towards the target with ``|w|`` and
    ``dw/dt`` inside those bounds and brakes in time ("square-root law": the largest rate from
    which it can still stop at the target, ``sqrt(2 a |e|)``, linear ``e / T_lin`` within the
    last ~0.5 bar so that it settles without chattering). A rising pressure needs ``n_p`` more
    negative (``dn_min`` builds the rate up, ``dn_max`` takes it back), a falling one the
    opposite.
    """

    def __init__(self, T_s: float, T_lin: float) -> None:
        self.T_s = T_s
        self.k_lin = 1.0 / T_lin
        self.r = 0.0
        self.w = 0.0

    def start(self, r: float, w: float) -> None:
        self.r, self.w = r, w

    def update(self, target: float, w_up: float, w_down: float, a_up: float, a_down: float):
        """One cycle; ``w_up``/``w_down`` > 0 bound the rising/falling rate [Pa/s],
        ``a_up``/``a_down`` > 0 the rate's increase/decrease [Pa/s^2]. Returns ``(r, w)``."""
        e = target - self.r
        if e >= 0.0:  # rising: brake by decreasing w
            w_des = min(math.sqrt(2.0 * a_down * e), self.k_lin * e)
        else:  # falling: brake by increasing w
            w_des = -min(math.sqrt(-2.0 * a_up * e), -self.k_lin * e)
        w_des = _clip(w_des, -w_down, w_up)
        self.w = _clip(w_des, self.w - a_down * self.T_s, self.w + a_up * self.T_s)
        self.r += self.w * self.T_s
        return self.r, self.w


class SOAController:
    """The industrial baseline: PID velocity control, override pressure limiter, PI packing.

    See the module docstring for the structure and the tuning.

    Parameters
    ----------
    machine
        :class:`immhil.config.MachineParams` (uses ``drive.T_s``, ``n_max``, ``dn_min``,
        ``dn_max``, ``screw.A_ci``, ``pump.V_th``, ``pump.c_vol``).
    scenario
        :class:`immhil.config.ScenarioParams`.
    params
        :class:`immhil.config.SOAParams`.

    Attributes
    ----------
    refs : References
        The scenario's references (``v_s^d(x_s)``, ``p_h^d(t)``).
    logic : PhaseLogic
        The phase machine (switch-over, ``t_pack``), as on the MPC.
    last : SOAStepInfo or None
        Report of the latest :meth:`step` (None before the first).
    """

    name = "soa"

    def __init__(
        self, machine: MachineParams, scenario: ScenarioParams, params: SOAParams
    ) -> None:
        if not isinstance(params, SOAParams):
            raise TypeError(f"params must be SOAParams, got {type(params).__name__}")
        self.machine = machine
        self.scenario = scenario
        self.params = params
        d = machine.drive
        self.T_s = float(d.T_s)
        self.n_max = float(d.n_max)
        self.dn_min = float(d.dn_min)
        self.dn_max = float(d.dn_max)
        self._two_A_ci = 2.0 * float(machine.screw.A_ci)
        self._V_th = float(machine.pump.V_th)
        self._c_vol = float(machine.pump.c_vol)
        self.p_limit = float(scenario.p_limit)
        meas, plan = params.measurement, params.planner
        self._a_v = _alpha(meas.T_v, self.T_s)
        self._a_a = _alpha(meas.T_a, self.T_s)
        self._a_p = _alpha(meas.T_p, self.T_s)
        self._n_delay = int(round(plan.T_delay / self.T_s))
        self._a_sym = _alpha(plan.T_lag, self.T_s)
        # planned limits in pump-speed terms (the fractions leave the loops headroom)
        self._dn_fast = plan.accel_fraction * -self.dn_min  # towards more injection [rev/s^2]
        self._dn_slow = plan.accel_fraction * self.dn_max  # towards less injection [rev/s^2]
        self._n_plan = plan.speed_fraction * self.n_max  # [rev/s]
        self.refs = References(scenario, self.T_s)
        self.reset()

    # -- state ---------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget everything: a new injection cycle starts (screw at rest)."""
        self.logic = PhaseLogic(self.scenario, self.T_s)
        self._k_last: int | None = None  # cycle of the last fresh measurement
        self._k = 0  # cycle of the last step
        self._x_last = 0.0
        self._v_hat = 0.0  # screw velocity estimate [m/s]
        self._a_hat = 0.0  # screw acceleration estimate [m/s^2]
        self._p_hat = 0.0  # filtered pressure [Pa]
        self._dp_hat = 0.0  # pressure rate estimate [Pa/s]
        self._v_ref = 0.0  # planned velocity [m/s]
        self._v_model = _ReferenceModel(self._n_delay, self._a_sym)
        self._p_model = _ReferenceModel(0, 1.0)  # replaced at switch-over
        self._p_plan = _PressurePlanner(self.T_s, 5.0 * self.T_s)
        self._I_v = 0.0  # velocity PID integrator [rev/s]
        self._I_l = 0.0  # pressure limiter integrator [rev/s]
        self._I_k = 0.0  # packing PI integrator [rev/s]
        self._lo = -self.n_max  # packing: lower setpoint clamp (velocity limit) [rev/s]
        self._packing = False
        self._u = 0.0  # last setpoint [rev/s]
        self.last: SOAStepInfo | None = None

    @property
    def phase(self) -> Phase:
        """The phase of the injection cycle."""
        return self.logic.phase

    @property
    def switchover(self) -> Switchover | None:
        """:class:`immhil.control.references.Switchover` once it happened, else None."""
        return self.logic.switchover

    def warm_up(self) -> None:
        """Nothing to compile: the baseline is plain Python."""

    # -- helpers -------------------------------------------------------------------------------
    def _estimate(self, m: Measurement) -> None:
        """Update ``v_hat``, ``a_hat``, ``p_hat``, ``dp_hat`` from a fresh measurement."""
        if self._k_last is None:  # first sample: the screw is at rest
            self._x_last = m.x_s
            self._p_hat = m.p_h
            self._k_last = m.k
            return
        if not m.fresh or m.k <= self._k_last:
            return
        dt = (m.k - self._k_last) * self.T_s
        v_old, p_old = self._v_hat, self._p_hat
        self._v_hat += self._a_v * ((m.x_s - self._x_last) / dt - self._v_hat)
        self._a_hat += self._a_a * ((self._v_hat - v_old) / dt - self._a_hat)
        self._p_hat += self._a_p * (m.p_h - self._p_hat)
        self._dp_hat += self._a_a * ((self._p_hat - p_old) / dt - self._dp_hat)
        self._x_last = m.x_s
        self._k_last = m.k

    def _gain(self) -> float:
        """``g = V_th eta_vol(p_hat) / (2 A_ci)``: screw velocity per pump speed [m/rev]."""
        eta = max(1.0 - self._c_vol * self._p_hat, 0.5)
        return self._V_th * eta / self._two_A_ci

    # -- the cycle -----------------------------------------------------------------------------
    def predicted_p_h(self) -> float:
        """The filtered pressure extrapolated with its rate estimate from the last fresh
        measurement to the last step [Pa] (``p_hat + dp_hat (k - k_last) T_s``): the
        baseline's only pressure model (it holds ``p_hat`` while frames are missing)."""
        if self._k_last is None:
            return math.nan
        return self._p_hat + self._dp_hat * (self._k - self._k_last) * self.T_s

    def step(self, m: Measurement) -> float:
        """One cycle: return the pump speed setpoint ``n_p^d`` [rev/s]."""
        self._k = m.k
        self._estimate(m)
        phase = self.logic.update(m.k, m.x_s, m.p_h)
        if phase is Phase.FILL:
            u = self._fill(m)
        elif phase is Phase.PACK:
            u = self._pack(m)
        else:
            u = 0.0
            self.last = SOAStepInfo(
                k=m.k,
                phase=phase,
                loop=ActiveLoop.DONE,
                clamp="",
                n_p_d=0.0,
                v_d=_NAN,
                v_ref=_NAN,
                v_hat=self._v_hat,
                p_d=_NAN,
                p_ref=_NAN,
                p_hat=self._p_hat,
                n_ff=0.0,
                n_velocity=_NAN,
                n_pressure=_NAN,
                n_v_limit=_NAN,
            )
        self._u = u
        return u

    def _fill(self, m: Measurement) -> float:
        T_s, n_max = self.T_s, self.n_max
        p = self.params
        g = self._gain()
        v_d = self.refs.v_d(m.x_s)
        # trajectory planner: v_s^d(x_s) through the drive's (fractional) limits
        v_max = self._n_plan * g
        dv = _clip(v_d - self._v_ref, -self._dn_fast * g * T_s, self._dn_slow * g * T_s)
        self._v_ref = v_ref = _clip(self._v_ref + dv, -v_max, v_max)
        # velocity PID on the symmetrised reference, D on the measurement
        vt = p.velocity
        e_v = self._v_model(v_ref) - self._v_hat
        n_ff = v_ref / g
        dI_v = vt.ki * T_s * e_v
        u_v = n_ff + vt.kp * e_v + self._I_v + dI_v - vt.kd * self._a_hat
        # override pressure limiter (n_l rises, i.e. injects less, as p_h nears the limit)
        lt = p.pressure_limit
        e_l = self.p_limit - self._p_hat
        dI_l = -lt.ki * T_s * e_l
        u_l = self._I_l + dI_l - lt.kp * e_l
        # min-selection in injection speed: the larger setpoint (n < 0 injects)
        if u_l > u_v:
            loop, u = ActiveLoop.PRESSURE_LIMIT, u_l
            self._I_l = _integrate(self._I_l, dI_l, u, -n_max, n_max)
        else:
            loop, u = ActiveLoop.VELOCITY, u_v
            self._I_v = _integrate(self._I_v, dI_v, u, -n_max, n_max)
        n = _clip(u, -n_max, n_max)
        # external reset of the inactive loop: bumpless takeover and hand-back
        if loop is ActiveLoop.PRESSURE_LIMIT:
            self._I_v = n - n_ff
        else:
            self._I_l = n
        self.last = SOAStepInfo(
            k=m.k,
            phase=Phase.FILL,
            loop=loop,
            clamp="n_max" if n != u else "",
            n_p_d=n,
            v_d=v_d,
            v_ref=v_ref,
            v_hat=self._v_hat,
            p_d=self.p_limit,
            p_ref=self.p_limit,
            p_hat=self._p_hat,
            n_ff=n_ff,
            n_velocity=u_v,
            n_pressure=u_l,
            n_v_limit=_NAN,
        )
        return n

    def _pack(self, m: Measurement) -> float:
        T_s, n_max = self.T_s, self.n_max
        kt = self.params.packing
        g = self._gain()
        v_d = self.refs.v_d(m.x_s)
        n_vlim = max(v_d / g, -n_max)  # v_s = v_s^d(x_s) at stationary flow (<= 0)
        first = not self._packing
        if first:  # switch-over: planner, reference model and clamp start where filling ended
            self._packing = True
            w0 = _clip(-self._u, -self._n_plan, self._n_plan) * kt.ff_gain
            self._p_plan.start(self._p_hat, w0)
            self._p_model = _ReferenceModel(self._n_delay, self._a_sym, self._p_hat)
            self._lo = min(self._u, n_vlim)
        # velocity limit, engaged from the last filling setpoint at the planned slew rate
        self._lo = max(min(n_vlim, self._lo + self._dn_slow * T_s), -n_max)
        lo = self._lo
        # pressure planner: rate bounded by the drive's speed (and, rising, by the velocity
        # limit), its change by the drive's slew limits, all through ff_gain ~ |Phi_p|
        t = self.logic.t_pack(m.k)
        p_d = self.refs.p_d(t)
        G = kt.ff_gain
        p_ref, w = self._p_plan.update(
            p_d,
            w_up=G * min(self._n_plan, -lo * self.params.planner.speed_fraction),
            w_down=G * self._n_plan,
            a_up=G * self._dn_fast,
            a_down=G * self._dn_slow,
        )
        n_ff = -w / G
        e = self._p_model(p_ref) - self._p_hat
        if first:  # bumpless: the PI starts from the last filling setpoint
            self._I_k = n_ff - kt.kp * e - self._u
            u = self._u
        else:
            dI = kt.ki * T_s * e
            u = n_ff - kt.kp * e - (self._I_k + dI)
            # the integrator enters the output with a minus sign
            self._I_k = -_integrate(-self._I_k, -dI, u, lo, n_max)
        n = _clip(u, lo, n_max)
        clamp = "" if n == u else ("n_max" if n == n_max or n == -n_max else "v_limit")
        self.last = SOAStepInfo(
            k=m.k,
            phase=Phase.PACK,
            loop=ActiveLoop.PACKING,
            clamp=clamp,
            n_p_d=n,
            v_d=v_d,
            v_ref=_NAN,
            v_hat=self._v_hat,
            p_d=p_d,
            p_ref=p_ref,
            p_hat=self._p_hat,
            n_ff=n_ff,
            n_velocity=_NAN,
            n_pressure=u,
            n_v_limit=lo,
        )
        return n
