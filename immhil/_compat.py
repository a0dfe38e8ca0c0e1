"""The import paths of immhil's flat layout, kept working after the move into subpackages.

Until version 0.1 the package was flat (``immhil.sim``, ``immhil.mpc``, ``immhil.gateway``,
...). Scripts that import those paths keep working: :data:`MOVED` maps every old module to the
module that holds its code now, and :class:`MovedModules` (a meta path finder that
:mod:`immhil` installs once, when it is imported) answers an import of an old path with the new
module itself, so ``immhil.sim.simulate is immhil.experiments.sim.simulate``. Each first import
of an old path warns with a :class:`DeprecationWarning` naming the new path.

Old modules whose name is now a subpackage (``immhil.gateway``, ``immhil.experiments``,
``immhil.commissioning``, ``immhil.config``, ``immhil.cli``) are not listed: the subpackage
re-exports the old module's public names itself.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
import warnings
from collections.abc import Callable, Mapping
from types import MappingProxyType, ModuleType
from typing import Any

MOVED = MappingProxyType(
    {
        "immhil.analysis": "immhil.plant.analysis",
        "immhil.model": "immhil.plant.model",
        "immhil.drive": "immhil.plant.drive",
        "immhil.controller": "immhil.control.controller",
        "immhil.references": "immhil.control.references",
        "immhil.estimator": "immhil.control.estimator",
        "immhil.riccati": "immhil.control.riccati",
        "immhil.baseline": "immhil.control.baseline",
        "immhil.mpc": "immhil.control.mpc",
        "immhil.cia402": "immhil.bus.cia402",
        "immhil.driveparams": "immhil.bus.driveparams",
        "immhil.emulation": "immhil.emulator.sync",
        "immhil.fake_inverter": "immhil.emulator.fake_inverter",
        "immhil.faults": "immhil.emulator.faults",
        "immhil.hil": "immhil.gateway.hil",
        "immhil.safety": "immhil.gateway.safety",
        "immhil.sim": "immhil.experiments.sim",
        "immhil.montecarlo": "immhil.experiments.montecarlo",
        "immhil.report": "immhil.experiments.report",
        "immhil.demo": "immhil.experiments.demo",
        "immhil.plots": "immhil.record.plots",
        "immhil.metrics": "immhil.record.metrics",
        "immhil.identify": "immhil.commissioning.identify",
    }
)
"""Old module path -> the module that holds its code now."""


class MovedModules(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Import an old module path as the module it moved to (see the module docstring)."""

    def find_spec(
        self,
        fullname: str,
        path: object = None,
        target: object = None,
    ) -> importlib.machinery.ModuleSpec | None:
        if fullname not in MOVED:
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        new = MOVED[spec.name]
        warnings.warn(
            f"{spec.name} has moved to {new}; import it from there",
            DeprecationWarning,
            stacklevel=2,
        )
        return importlib.import_module(new)

    def exec_module(self, module: ModuleType) -> None:
        """Nothing to execute: :meth:`create_module` returned the imported new module."""

    def get_code(self, fullname: str) -> object:
        """The new module's code, for ``python -m <old path>`` (runpy runs it as __main__)."""
        new = MOVED[fullname]
        print(f"note: {fullname} has moved to {new}", file=sys.stderr)
        return importlib.util.find_spec(new).loader.get_code(new)


def install() -> None:
    """Put one :class:`MovedModules` at the end of ``sys.meta_path`` (idempotent)."""
    if not any(isinstance(f, MovedModules) for f in sys.meta_path):
        sys.meta_path.append(MovedModules())


def lazy_getattr(package: str, names: Mapping[str, str]) -> Callable[[str], Any]:
    """A module ``__getattr__`` (PEP 562) that imports ``names`` (name -> module) on first use.

    The subpackages re-export the public names of their modules this way, so that importing
    one submodule (python-can loading the ``immhil_unix`` interface, say) does not import the
    whole subpackage.
    """

    def getattr_(name: str) -> Any:
        module = names.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(module), name)

    return getattr_
