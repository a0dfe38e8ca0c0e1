"""What every controller shares: the measurement it gets and the interface it offers.

A controller is a plain object with ``step(measurement) -> n_p^d`` called once per cycle
``T_s`` by the offline simulation and by the gateway alike. It holds all of its state
explicitly (no wall clock inside): the cycle index ``k`` of the measurement is its time.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from immhil.control.references import Phase


@dataclass(frozen=True, slots=True)
class Measurement:
    """The signals of SYNC ``k`` as the controller receives them (SI, decoded).

    Attributes
    ----------
    k
        Cycle index since the start of the injection cycle (``t = k T_s``).
    x_s
        Screw position [m].
    p_h
        Hydraulic pressure [Pa], absolute.
    n_p
        Pump speed [rev/s].
    tau_el
        Motor torque [Nm] (for logging; the paper's controllers do not use it).
    fresh
        False when the frame of this cycle was missing and the values are held ones.
    """

    k: int
    x_s: float
    p_h: float
    n_p: float
    tau_el: float = 0.0
    fresh: bool = True


class PhaseClock(Protocol):
    """The packing clock of a controller's phase logic (:class:`~immhil.control.references.
    PhaseLogic`): what the run record needs of it."""

    def t_pack(self, k: int) -> float:
        """Time since the switch-over [s] at cycle ``k`` (0 while filling)."""
        ...


class Controller(Protocol):
    """What the gateway loop, the offline simulation and the run record use of a
    controller: the MPC, the industrial baseline, the identification's scripts.

    Attributes
    ----------
    name
        ``"mpc"``, ``"soa"``, ``"identify"``: the metrics' ``controller``.
    logic
        The phase logic whose packing clock the record carries (None: a controller without
        phases).
    last
        What the last :meth:`step` computed (``p_h_hat``, ``q_no_hat``, ``c_no_hat``,
        ``iterations``, ``solve_us``; a missing one is recorded as NaN), None before the first
        step.
    """

    name: str

    # read-only members (properties), so a controller may narrow them: PhaseLogic for the
    # MPC's logic, MPCStepInfo for its last step, None for a script without phases
    @property
    def logic(self) -> PhaseClock | None: ...

    @property
    def last(self) -> object | None: ...

    @property
    def phase(self) -> Phase:
        """The phase of the injection cycle the controller is in."""
        ...

    def warm_up(self) -> None:
        """Compile or load what :meth:`step` runs (numba), before the drive is enabled and
        before timed cycles; cheap when done."""
        ...

    def step(self, m: Measurement) -> float:
        """One cycle: return the pump speed setpoint ``n_p^d`` [rev/s] for the drive."""
        ...

    def predicted_p_h(self) -> float:
        """The hydraulic pressure the controller's model predicts after the last
        :meth:`step` [Pa]; NaN for a controller without a pressure model. The gateway
        supervises it in the cycles that hold a measurement (blind is not safe:
        :meth:`~immhil.gateway.safety.SafetyMonitor.held_prediction`)."""
        ...
