"""Flat buffers of the numba kernels: one table per buffer, the offsets, sizes and views derived.

The MPC's kernel (:func:`immhil.control.mpc.mpc_core`) takes two flat ``float64`` buffers and
carves its arrays out of them (docs/mpc.md: one buffer argument instead of eight arrays keeps
the call into numba short). The layout of such a buffer is written once, as a
:class:`FlatLayout`: a table of ``(name, shape)`` entries in buffer order. From it come

* :meth:`FlatLayout.size_function`: the buffer's length for given size arguments (``N``, ...);
* :meth:`FlatLayout.views_function`: a numba function ``(buffer, *size arguments)`` that returns
  the views in table order, each a slice of the buffer (``reshape`` for more than one
  dimension), the offsets summed from the entries before it;
* :meth:`FlatLayout.concatenate`: the buffer from its parts (checked against the table).

Both functions are generated as Python source from the table and compiled once, when the
layout's module is imported: the views function is the code one would write by hand (slices
at running offsets), so numba compiles it to the same machine code, inlined into the kernel
(``inline="always"``); there is nothing to look up per call. Its source carries the file name
of the module that defines the table, so that numba's cache of it is invalidated with that
file (the table is in it).

A dimension is an int or an expression of the size arguments (``"N + 1"``). An entry's shape
may also be another :class:`FlatLayout` (a 1-D sub-buffer of its length, carved again with its
own views function) or :data:`REST` (the remainder of the buffer, last entry only: the length
is the caller's, e.g. the references of variable size).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from immhil.jit import kernel

__all__ = ["REST", "FlatLayout"]

REST = "rest"
"""The shape of a last entry that takes the rest of the buffer."""

Dim = int | str
Shape = tuple[Dim, ...]


@dataclass(frozen=True)
class FlatLayout:
    """The layout of one flat buffer: ``(name, shape)`` entries in buffer order.

    Attributes
    ----------
    name
        The name of the generated views function (``"work_views"``).
    args
        The size arguments the dimensions are expressions of (``("N",)``), in the order the
        generated functions take them.
    entries
        ``(name, shape)`` per view: a shape is a tuple of dimensions (int or expression of
        ``args``), a nested :class:`FlatLayout` (whose ``args`` are among these) or
        :data:`REST`.
    """

    name: str
    args: tuple[str, ...]
    entries: tuple[tuple[str, Shape | FlatLayout | str], ...]

    def __post_init__(self) -> None:
        names = [n for n, _ in self.entries]
        if len(set(names)) != len(names):
            raise ValueError(f"{self.name}: duplicate entries in {names}")
        for k, (name, shape) in enumerate(self.entries):
            if shape == REST:
                if k != len(self.entries) - 1:
                    raise ValueError(f"{self.name}: only the last entry may be REST, not {name}")
            elif isinstance(shape, FlatLayout):
                if not set(shape.args) <= set(self.args):
                    raise ValueError(f"{self.name}.{name}: {shape.args} not among {self.args}")
            else:
                for dim in shape:
                    self._check_dim(name, dim)

    def _check_dim(self, name: str, dim: Dim) -> None:
        if isinstance(dim, bool) or not isinstance(dim, int | str):
            raise ValueError(f"{self.name}.{name}: dimension {dim!r} is no int or expression")
        if isinstance(dim, str):
            unknown = set(compile(dim, "<dim>", "eval").co_names) - set(self.args)
            if unknown:
                raise ValueError(f"{self.name}.{name}: {dim!r} uses {sorted(unknown)}")

    @property
    def names(self) -> tuple[str, ...]:
        """The entries' names, in the order the views function returns them."""
        return tuple(n for n, _ in self.entries)

    @property
    def has_rest(self) -> bool:
        """True if the last entry takes the rest of the buffer (no fixed length)."""
        return bool(self.entries) and self.entries[-1][1] == REST

    def _length(self, shape: Shape | FlatLayout | str) -> str:
        """The length of an entry as an expression of the size arguments."""
        if isinstance(shape, FlatLayout):
            return f"({shape.size_expression()})"
        return " * ".join(f"({d})" if isinstance(d, str) else str(d) for d in shape) or "1"

    def size_expression(self) -> str:
        """The buffer's length as an expression of :attr:`args` (without a :data:`REST`)."""
        terms = [self._length(shape) for _, shape in self.entries if shape != REST]
        return " + ".join(terms) or "0"

    def size_source(self, name: str) -> str:
        """Python source of the size function ``name(*args)``."""
        return f"def {name}({', '.join(self.args)}):\n    return {self.size_expression()}\n"

    def views_source(self) -> str:
        """Python source of the views function (see the module docstring)."""
        lines = [f"def {self.name}(B, {', '.join(self.args)}):" if self.args else
                 f"def {self.name}(B):"]  # fmt: skip
        lines.append("    o0 = 0")
        views = []
        for k, (_, shape) in enumerate(self.entries):
            start = f"o{k}"
            if shape == REST:
                views.append(f"B[{start}:]")
                continue
            lines.append(f"    o{k + 1} = {start} + {self._length(shape)}")
            view = f"B[{start}:o{k + 1}]"
            if not isinstance(shape, FlatLayout) and len(shape) > 1:
                dims = ", ".join(f"({d})" if isinstance(d, str) else str(d) for d in shape)
                view += f".reshape(({dims}))"
            views.append(view)
        lines.append(f"    return ({', '.join(views)},)")
        return "\n".join(lines) + "\n"

    def _compiled(self, source: str, name: str, module: str, doc: str) -> Callable[..., Any]:
        """``name`` defined by ``source`` as a function of ``module`` (whose file it names)."""
        namespace: dict[str, Any] = {"__name__": module}
        filename = sys.modules[module].__file__ or module
        exec(compile(source, filename, "exec"), namespace)  # the table's own code
        fn = namespace[name]
        fn.__doc__ = doc
        return fn

    def size_function(self, name: str, module: str, doc: str) -> Callable[..., int]:
        """The plain Python function ``name(*args)``: the buffer's length.

        Parameters
        ----------
        name
            Function name (``"work_size"``).
        module
            The defining module's ``__name__`` (it is imported while this runs).
        doc
            Its docstring.
        """
        if self.has_rest:
            raise ValueError(f"{self.name} ends in REST: its length is the caller's")
        return self._compiled(self.size_source(name), name, module, doc)

    def views_function(self, module: str, doc: str) -> Any:
        """The numba function :attr:`name` ``(B, *args)``: the views of ``B`` in table order.

        A kernel (:func:`immhil.jit.kernel`, ``inline="always"``: inlined into the kernels that
        call it, as hand-written views functions were); its ``py_func`` is the same function in
        Python (numpy views), for the Python side, which so compiles nothing.

        Parameters
        ----------
        module
            The defining module's ``__name__``: the function's source names that module's
            file, on which numba keys its cache.
        doc
            What the buffer is; the docstring names the views before it.
        """
        doc = f"``({', '.join(self.names)})``: the views of {doc}."
        fn = self._compiled(self.views_source(), self.name, module, doc)
        return kernel(fn, inline="always")

    def concatenate(self, parts: Sequence[np.ndarray]) -> np.ndarray:
        """The buffer from one array per entry (in table order), flattened.

        Raises
        ------
        ValueError
            For another number of parts, or a part of another size than its entry's (entries
            of fixed size only: without size arguments).
        """
        if len(parts) != len(self.entries):
            raise ValueError(f"{self.name}: {len(parts)} parts for {len(self.entries)} entries")
        for (name, shape), part in zip(self.entries, parts, strict=True):
            if (
                shape == REST
                or isinstance(shape, FlatLayout)
                or any(isinstance(d, str) for d in shape)
            ):
                continue
            size = math.prod(int(d) for d in shape)  # every dimension a number here
            if np.size(part) != size:
                raise ValueError(f"{self.name}.{name}: {np.size(part)} values, not {shape}")
        return np.concatenate([np.ravel(p) for p in parts])
