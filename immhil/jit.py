"""The numba kernels' decorator, their cache key and what a compile says while it runs.

Every compiled function of the package is declared with :func:`kernel` (not ``numba.njit``):

* **The cache key covers every source a kernel is built from.** numba's own cache
  (``cache=True``) checks only the file that defines a kernel. A kernel's machine code also holds
  what it calls in other modules (an ``inline="always"`` helper, a callee linked in, a constant
  index read from another module), so with an editable install an edit to ``riccati.py``,
  ``plant/model.py`` or ``estimator.py`` left ``mpc.py``'s old kernels running, silently. Here
  the source stamp of a kernel's cache entry also holds :func:`sources_digest` of its module:
  a hash over the module's file and every ``immhil`` module it imports, transitively (read from
  the source, not from what happens to be imported). Any edit there recompiles the kernel once.
* **Where the cache lives** is numba's choice, unchanged: ``NUMBA_CACHE_DIR`` if set, else the
  package's ``__pycache__``, else the user's cache directory.
* :func:`compile_report` says which kernel is compiled while it is (numba's event API), so the
  first run after an install shows its progress instead of one line for a minute.

The cache classes are numba's own (``numba.core.caching``); only the source stamp is extended,
through a mixin on each of numba's locators, so every other rule of its cache (index per
function, signature and CPU, the bytecode hash) stays as numba has it.
"""

from __future__ import annotations

import ast
import contextlib
import hashlib
import logging
import time
from collections.abc import Callable, Iterator
from functools import cache
from pathlib import Path
from typing import Any, Literal, TypeVar, cast

from numba import njit
from numba.core import event
from numba.core.caching import CompileResultCacheImpl, FunctionCache

__all__ = ["compile_report", "kernel", "sources_digest", "sources_of"]

F = TypeVar("F", bound=Callable[..., Any])

log = logging.getLogger(__name__)
"""Where :func:`compile_report` says what it compiles (INFO; the CLI shows it unless ``-q``)."""

_PACKAGE = Path(__file__).resolve().parent


def _imported_files(path: Path) -> tuple[Path, ...]:
    """The files of the ``immhil`` modules ``path`` imports (anywhere in it), by its source."""
    st = path.stat()
    return _parsed_imports(path, st.st_mtime_ns, st.st_size)


@cache
def _parsed_imports(path: Path, mtime_ns: int, size: int) -> tuple[Path, ...]:
    # memoised on the file's (mtime, size): a module with 20 kernels is parsed once, not 20
    # times (numba asks for the stamp as each kernel is declared, at import)
    tree = ast.parse(path.read_bytes(), str(path))
    out: list[Path] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        for name in names:
            parts = name.split(".")
            if parts[0] != "immhil" or len(parts) < 2:
                continue
            base = _PACKAGE.joinpath(*parts[1:])
            for candidate in (base.with_suffix(".py"), base / "__init__.py"):
                if candidate.is_file():
                    out.append(candidate)
    return tuple(out)


def sources_of(path: str | Path) -> tuple[Path, ...]:
    """``path`` and the files of every ``immhil`` module it imports, transitively, sorted.

    A file outside the package (a kernel of a benchmark under ``tools/``) is its own only
    source plus the package modules it imports.
    """
    start = Path(path).resolve()
    seen: set[Path] = set()
    todo = [start]
    while todo:
        p = todo.pop()
        if p in seen or not p.is_file():
            continue
        seen.add(p)
        todo.extend(_imported_files(p))
    return tuple(sorted(seen))


@cache
def _digest(files: tuple[Path, ...], stamps: tuple[tuple[int, int], ...]) -> str:
    # memoised on the files' (mtime, size), so an edit while a process runs is hashed anew
    h = hashlib.sha256()
    for p in files:
        h.update(str(p.relative_to(_PACKAGE.parent) if p.is_relative_to(_PACKAGE.parent) else p)
                 .encode())  # fmt: skip
        h.update(b"\0")
        h.update(p.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def sources_digest(path: str | Path) -> str:
    """SHA-256 over the sources of :func:`sources_of` (names and contents): the part of a
    kernel's cache stamp that numba's own (the defining file only) leaves out."""
    files = sources_of(path)
    stamps = tuple((p.stat().st_mtime_ns, p.stat().st_size) for p in files)
    return _digest(files, stamps)


class _SourcesStamp:
    """Mixin on a numba cache locator: the source stamp also holds :func:`sources_digest`."""

    _immhil_file: str

    @classmethod
    def from_function(cls, py_func: Any, py_file: str) -> Any:
        self = super().from_function(py_func, py_file)  # type: ignore[misc]
        if self is not None:
            self._immhil_file = py_file
        return self

    def get_source_stamp(self) -> Any:
        own = super().get_source_stamp()  # type: ignore[misc]
        if not Path(self._immhil_file).is_file():  # no file behind it (an interactive cell)
            return own
        return (own, sources_digest(self._immhil_file))


def _stamped(locator: type) -> type:
    return type(f"Sources{locator.__name__.lstrip('_')}", (_SourcesStamp, locator), {})


class _KernelCacheImpl(CompileResultCacheImpl):
    _locator_classes = [_stamped(c) for c in CompileResultCacheImpl._locator_classes]  # type: ignore[misc]


class KernelCache(FunctionCache):
    """numba's function cache with the stamp of :class:`_SourcesStamp`."""

    _impl_class = _KernelCacheImpl


def kernel(
    fn: F | None = None,
    /,
    *,
    inline: Literal["never", "always"] = "never",
    error_model: Literal["numpy", "python"] = "numpy",
    llvm_inline: bool = False,
) -> Any:
    """``numba.njit`` with the cache of this module (see the module docstring).

    ``inline="always"`` inlines the function at numba-IR level into every kernel that calls
    it: for a few lines only (a helper of a loop body, a views function). A large function
    inlined into several callers multiplies numba's type inference and IR passes (docs/mpc.md,
    "Compile time"); a called kernel is compiled once and LLVM still inlines it where that
    pays. ``llvm_inline=True`` (numba's ``forceinline``) marks the compiled function
    ``alwaysinline`` for LLVM instead: numba compiles it once, as a kernel of its own, and LLVM
    inlines its machine code into each caller, so a hot call costs no call (the ~70 ns of
    passing some 15 arrays field by field; docs/mpc.md, "Compile time").
    ``error_model="numpy"`` (division by zero gives inf/nan, no exception) unless ``"python"``
    is asked for.
    """

    def wrap(f: F) -> F:
        disp = njit(
            f, cache=False, inline=inline, error_model=error_model, forceinline=llvm_inline
        )
        # what njit(cache=True) sets (Dispatcher.enable_caching), with the sources stamp
        disp._cache = KernelCache(disp.py_func)  # type: ignore[attr-defined]
        return cast(F, disp)  # a Dispatcher: called as the function, typed as it

    return wrap if fn is None else wrap(fn)


@contextlib.contextmanager
def compile_report(
    what: str, say: Callable[[str], None] = log.info
) -> Iterator[list[tuple[str, float]]]:
    """Say each of immhil's kernels numba compiles inside the block, a line as each one is
    done (with its seconds, callees included, and the time so far), and the total at the
    end; silent when everything comes from the cache. numba's own helpers it compiles on the
    way are counted in their callers, not said. Yields the list of ``(kernel, seconds)``."""
    done: list[tuple[str, float]] = []
    starts: list[float] = []
    t0 = time.perf_counter()

    class _Listener(event.Listener):
        def on_start(self, ev: event.Event) -> None:
            if not starts and not done:
                say(f"compiling {what}: a first run after an install or an edit ...")
            starts.append(time.perf_counter())

        def on_end(self, ev: event.Event) -> None:
            dt = time.perf_counter() - starts.pop()
            fn = ev.data["dispatcher"].py_func
            if not fn.__module__.startswith("immhil."):
                return
            name = f"{fn.__module__.rsplit('.', 1)[-1]}.{fn.__qualname__}"
            done.append((name, dt))
            say(f"  {name} {dt:.1f} s ({time.perf_counter() - t0:.0f} s so far)")

    with event.install_listener("numba:compile", _Listener()):
        yield done
    if done:
        say(f"compiled {what}: {len(done)} kernels in {time.perf_counter() - t0:.1f} s")
