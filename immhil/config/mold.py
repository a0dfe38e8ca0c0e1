"""Mold files (``configs/molds/*.yaml``): the load of eq. (3)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from immhil.config.files import resolve_config
from immhil.config.schema import (
    _NONEMPTY,
    _NONNEG,
    _col,
    _load,
    _num,
    _str,
    _validate,
)
from immhil.units import BAR, CM3, MM

__all__ = [
    "MoldParams",
    "load_mold",
]


@dataclasses.dataclass(frozen=True)
class MoldParams:
    """Mold load: q_no = q_ref k(x_s) ((p_ac - p_0) / p_ref)^(1/n), eq. (3).

    k is interpolated linearly in the screw position between the table rows.

    Attributes
    ----------
    name : str
        Mold name.
    p_ref : float
        Melt pressure drop at which q_ref flows through the open mold [Pa].
    q_ref : float
        Volume flow at p_ref and k = 1 [m^3/s].
    x_tab : tuple of float, shape (m,)
        Screw positions, strictly ascending [m].
    k_tab : tuple of float, shape (m,)
        Relative conductance at x_tab, >= 0 [-].
    source : str
        The file the parameters came from.
    """

    name: str = _str("name", _NONEMPTY)
    p_ref: float = _num("p_ref_bar", BAR)
    q_ref: float = _num("q_ref_cm3_s", CM3)
    x_tab: tuple[float, ...] = _col("conductance", 0, MM, label="[position_mm, k]")
    k_tab: tuple[float, ...] = _col("conductance", 1, rule=_NONNEG)
    source: str = ""

    def __post_init__(self) -> None:
        _validate(self)

    @property
    def closed(self) -> bool:
        """True if the nozzle is closed (k == 0 everywhere): melt-cushion experiments."""
        return all(k == 0.0 for k in self.k_tab)


def load_mold(name_or_path: str | Path, overrides: Mapping[str, Any] | None = None) -> MoldParams:
    """Load a mold file (``configs/molds/<name>.yaml``); see :func:`load_machine`."""
    return _load(MoldParams, resolve_config("molds", name_or_path), overrides)
