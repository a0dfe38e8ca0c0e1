"""Derived machine quantities and linearisations for ``immhil params check`` (off the hot path)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from immhil.plant import model as M
from immhil.plant.params import MachineLike, MoldLike
from immhil.units import BAR, CM3, MM, RPM


@dataclass(frozen=True)
class OperatingPoint:
    """A linearisation point and the eigenvalues of both models there."""

    name: str
    X: tuple[float, ...]
    """``[x_s, v_s, p_ac, p_h, n_p]`` of the complete model (SI)."""
    tau_el: float
    """Motor torque that holds the point [Nm]."""
    complete: tuple[complex, ...]
    """Eigenvalues of the complete model (1)-(6) [1/s], sorted by real part."""
    reduced: tuple[complex, ...]
    """Eigenvalues of the reduced model (11) [1/s], sorted by real part."""


def derived_quantities(machine: MachineLike) -> dict[str, float]:
    """Derived quantities a commissioning engineer checks first (edge units in the keys)."""
    s, h, p, d = machine.screw, machine.hydraulics, machine.pump, machine.drive
    two_Aci = 2.0 * s.A_ci
    q_max = p.V_th * d.n_max  # m^3/s at n_max, no leakage
    eta_max = 1.0 - p.c_vol * h.p_h_max
    p_ac_max = h.p_0 + two_Aci * (h.p_h_max - h.p_0) / s.A_ac
    tau_pmax = p.V_th * (h.p_h_max - h.p_0) / (2.0 * math.pi * p.eta_hm)
    return {
        "A_ac_cm2": s.A_ac / 1e-4,
        "A_ci_cm2": s.A_ci / 1e-4,
        "intensification_2Aci_over_Aac": two_Aci / s.A_ac,
        "v_s_max_mm_s": q_max / two_Aci / MM,
        "q_pump_max_l_min": q_max * 60.0 / 1e-3,
        "q_pump_max_cm3_s": q_max / CM3,
        "p_ac_at_p_h_max_bar": p_ac_max / BAR,
        "tau_pump_at_p_h_max_Nm": tau_pmax,
        "tau_max_Nm": d.tau_max,
        "p_h_reachable_at_tau_max_bar": (h.p_0 + d.tau_max * 2 * math.pi * p.eta_hm / p.V_th)
        / BAR,
        "eta_vol_at_p_h_max": eta_max,
        "time_to_n_max_ms": d.n_max / -d.dn_min / 1e-3,
        "n_max_rpm": d.n_max / RPM,
    }


def operating_points(
    machine: MachineLike,
    mold: MoldLike | None = None,
    *,
    x_fill: float = 50 * MM,
    v_fill: float = -48 * MM,
    p_fill: float = 45 * BAR,
    x_pack: float = 20 * MM,
    p_pack: float = 30 * BAR,
) -> list[OperatingPoint]:
    """Linearise both models at a filling and at a packing point.

    Filling: the screw at ``x_fill`` moving at ``v_fill``; without a mold at the pressure
    ``p_fill`` (the conductance follows from (3)), with a mold at the pressure the mold needs.
    Packing: the screw at rest at ``x_pack`` holding ``p_pack`` against a closed nozzle.
    At rest the smoothed Coulomb friction acts as a very stiff damper (the screw sticks), so
    the complete model's fast pair turns into two real poles there; that is the friction
    model, not an error.
    """
    P = M.pack_machine(machine)
    pts = []
    if mold is None:
        X, tau, c_no = M.steady_state(P, x_fill, v_fill, p_h=p_fill)
        arrays = M.open_mold_arrays(c_no, P)
        name = (
            f"filling (x_s={x_fill / MM:.0f} mm, v_s={v_fill / MM:.0f} mm/s, "
            f"p_h={p_fill / BAR:.0f} bar)"
        )
    else:
        arrays = M.pack_mold(mold)
        X, tau, _ = M.steady_state(P, x_fill, v_fill, mold_arrays=arrays)
        name = f"filling into {mold.name} (x_s={x_fill / MM:.0f} mm, v_s={v_fill / MM:.0f} mm/s)"
    ec, er, _ = M.eigenvalues_at(P, X, tau, arrays)
    pts.append(OperatingPoint(name, tuple(X), tau, tuple(ec), tuple(er)))
    X, tau, _ = M.steady_state(P, x_pack, 0.0, p_h=p_pack)
    closed = M.open_mold_arrays(0.0, P)
    ec, er, _ = M.eigenvalues_at(P, X, tau, closed)
    name = f"packing, closed nozzle (x_s={x_pack / MM:.0f} mm, p_h={p_pack / BAR:.0f} bar)"
    pts.append(OperatingPoint(name, tuple(X), tau, tuple(ec), tuple(er)))
    return pts


def _num(x: float, e: complex) -> str:
    """A real part with 4 significant digits; one that is round-off of a zero eigenvalue
    (below 1e-9 of the largest magnitude around) prints as 0, not as 2.396e-15."""
    return "0" if abs(x) < 1e-9 * max(1.0, abs(e)) else f"{x:.4g}"


def format_eigenvalues(ev: tuple[complex, ...] | np.ndarray) -> str:
    """``{-35.5 +- 696i, -25.0, -7.49}`` in the paper's notation."""
    out = []
    seen = set()
    for i, e in enumerate(ev):
        if i in seen:
            continue
        if abs(e.imag) > 1e-9:
            for j in range(i + 1, len(ev)):
                if j not in seen and abs(ev[j] - np.conj(e)) < 1e-6 * max(1.0, abs(e)):
                    seen.add(j)
                    break
            out.append(f"{_num(e.real, e)} +- {abs(e.imag):.4g}i")
        else:
            out.append(_num(e.real, e))
    return "{" + ", ".join(out) + "}"
