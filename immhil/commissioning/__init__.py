"""Commissioning: bus and sensor checks, drive state, drive parameters, identification.

Submodules
----------
checks
    ``immhil bus check``, ``drive``, ``params``, ``sensors``: :func:`~.checks.bus_check`,
    :func:`~.checks.drive_command`, :func:`~.checks.params_command`,
    :func:`~.checks.sensor_check`.
identify
    Commissioning experiments with the nozzle closed and the fit of beta_p, beta_ci, beta_0,
    eta_vol, J_p.

The names of the former module ``immhil.commissioning`` (now :mod:`.checks`) are importable
from here as before; they are imported on first use (PEP 562).
"""

from __future__ import annotations

from immhil.lazy import lazy_getattr

_LAZY = dict.fromkeys(
    (
        "CheckItem",
        "SensorTolerances",
        "bus_check",
        "cyclic_bus_load",
        "drive_command",
        "frame_bits",
        "params_command",
        "sensor_check",
    ),
    "immhil.commissioning.checks",
)

__all__ = sorted(_LAZY)


__getattr__ = lazy_getattr(__name__, _LAZY)
