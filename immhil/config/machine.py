"""Machine files (``configs/machines/*.yaml``): the plant of eqs. (1)-(6), drive, sensors.

One :class:`MachineParams` per injection unit, its sections in SI (docs/design.md section 4).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from immhil.config.files import resolve_config
from immhil.config.schema import (
    _AT_LEAST_1,
    _MS,
    _NEGATIVE,
    _NONEMPTY,
    _NONNEG,
    _UNIT,
    _fail,
    _int,
    _load,
    _num,
    _section,
    _str,
    _validate,
)
from immhil.units import BAR, CM3, MM, RPM, UM

__all__ = [
    "DriveParams",
    "HydraulicParams",
    "MachineParams",
    "PolymerParams",
    "PumpParams",
    "ReferenceValues",
    "ScrewParams",
    "SensorParams",
    "load_machine",
]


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
    return _load(MachineParams, resolve_config("machines", name_or_path), overrides)
