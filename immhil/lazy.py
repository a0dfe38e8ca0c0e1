"""Lazy re-exports of a subpackage's names (PEP 562), so that ``import immhil`` stays light.

A subpackage ``__init__`` that re-exports names of its modules sets
``__getattr__ = lazy_getattr(__name__, {name: module})``: the module is imported when one of
its names is first used, not when the subpackage is. Loading one submodule (python-can
loading the ``immhil_unix`` interface, say) then does not import the whole subpackage.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["lazy_getattr"]


def lazy_getattr(package: str, names: Mapping[str, str]) -> Callable[[str], Any]:
    """A module ``__getattr__`` that imports ``names`` (name -> module) on first use.

    Raises
    ------
    AttributeError
        From the returned function, for a name that is not in ``names``.
    """

    def getattr_(name: str) -> Any:
        module = names.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(module), name)

    return getattr_
