"""Named unit conversions between the edges (YAML, frames, printed output) and SI.

Inside the package every quantity is SI: m, m/s, Pa, m^3, m^3/s, s, rev/s, rev/s^2, N, Nm.
At the edges engineers read bar, mm, mm/s, rpm, cm^3. Convert only through these helpers so
that a reader can grep for every place a unit changes.
"""

from __future__ import annotations

BAR = 1.0e5
"""Pa per bar."""
MM = 1.0e-3
"""m per mm."""
UM = 1.0e-6
"""m per micrometre."""
CM3 = 1.0e-6
"""m^3 per cm^3."""
RPM = 1.0 / 60.0
"""rev/s per rpm."""


def bar_to_pa(p_bar: float) -> float:
    """Pressure in bar -> Pa."""
    return p_bar * BAR


def pa_to_bar(p_pa: float) -> float:
    """Pressure in Pa -> bar."""
    return p_pa / BAR


def mm_to_m(x_mm: float) -> float:
    """Length in mm -> m (also mm/s -> m/s)."""
    return x_mm * MM


def m_to_mm(x_m: float) -> float:
    """Length in m -> mm (also m/s -> mm/s)."""
    return x_m / MM


def rpm_to_rps(n_rpm: float) -> float:
    """Speed in rpm -> rev/s (also rpm/s -> rev/s^2)."""
    return n_rpm * RPM


def rps_to_rpm(n_rps: float) -> float:
    """Speed in rev/s -> rpm (also rev/s^2 -> rpm/s)."""
    return n_rps / RPM


def cm3_to_m3(v_cm3: float) -> float:
    """Volume in cm^3 -> m^3 (also cm^3/s -> m^3/s, cm^3/rev -> m^3/rev)."""
    return v_cm3 * CM3


def m3_to_cm3(v_m3: float) -> float:
    """Volume in m^3 -> cm^3 (also m^3/s -> cm^3/s)."""
    return v_m3 / CM3
