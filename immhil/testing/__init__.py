"""HIL tests for users: the pytest plugin and what its fixtures hand back (docs/testing.md).

Installing immhil registers the plugin :mod:`immhil.testing.plugin` (entry point group
``pytest11``), so a test directory needs no conftest and imports nothing else of immhil:

* ``fake_inverter(...)`` starts a fake-inverter process on a private channel of its own and
  returns a :class:`~immhil.testing.hil.FakeInverterHandle` (``channel``, ``bus``, ``stop()``);
* ``hil_run(scenario=..., ...)`` runs the gateway against its own fake inverter as ``immhil
  run`` does and returns a :class:`~immhil.testing.hil.HilResult` (exit status, metrics,
  events, the run record, the run directory).
"""

from __future__ import annotations

from immhil.lazy import lazy_getattr

_LAZY = {
    "FakeInverterHandle": "immhil.testing.hil",
    "HilResult": "immhil.testing.hil",
    "start_fake_inverter": "immhil.testing.hil",
    "run_gateway": "immhil.testing.hil",
}

__all__ = sorted(_LAZY)

__getattr__ = lazy_getattr(__name__, _LAZY)
