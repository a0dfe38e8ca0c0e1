"""Progress bars of the long-running commands (tqdm on stderr), one helper for all.

:func:`progress_bar` counts items (runs of a study); :func:`cycles_bar` adapts the
``progress(k, k_max)`` callback of the simulation and the gateway loop. ``enabled=False``
(``immhil -q``) gives a bar that prints nothing, so callers never branch.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, NoReturn, TextIO

if TYPE_CHECKING:
    from tqdm import tqdm

    ProgressBar = tqdm[NoReturn]
    """The bar of :func:`progress_bar` (a tqdm over no iterable: ``update(n)`` counts)."""


def progress_bar(
    total: int | None,
    desc: str,
    unit: str = "run",
    *,
    enabled: bool = True,
    file: TextIO | None = None,
) -> ProgressBar:
    """A tqdm bar on stderr (or ``file``); a context manager, ``update(n)`` advances it."""
    from tqdm import tqdm

    return tqdm(
        total=total,
        desc=desc,
        unit=unit,
        file=file or sys.stderr,
        disable=not enabled,
        dynamic_ncols=True,
        delay=0.5,  # a command that ends sooner shows no bar
    )


@contextlib.contextmanager
def cycles_bar(
    desc: str, *, enabled: bool = True, file: TextIO | None = None
) -> Iterator[Callable[[int, int], None]]:
    """A bar over control cycles; yields the ``progress(k, k_max)`` callback.

    ``k_max`` is the cycle bound (the filling timeout included): a cycle that ends earlier
    closes the bar at the cycles it ran.
    """
    bar = progress_bar(None, desc, "cycle", enabled=enabled, file=file)

    def update(k: int, k_max: int) -> None:
        if bar.total != k_max:
            bar.total = k_max
        if k > bar.n:
            bar.update(k - bar.n)

    try:
        yield update
    except BaseException:
        bar.leave = False  # an error message follows: no half bar above it
        bar.close()
        raise
    bar.total = bar.n  # done: the bound was not reached
    bar.refresh()
    bar.close()


def bar_factory(
    enabled: bool, file: TextIO | None = None
) -> Callable[[str], contextlib.AbstractContextManager[Callable[[int, int], None]]]:
    """``desc -> cycles_bar(desc)`` with ``enabled`` and ``file`` bound (for callees that
    run several cycles, e.g. the demo)."""

    def make(desc: str) -> contextlib.AbstractContextManager[Callable[[int, int], None]]:
        return cycles_bar(desc, enabled=enabled, file=file)

    return make
