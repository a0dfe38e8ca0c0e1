"""The statistics of the benchmarks: one summary of a set of samples and its one-line format.

Every tool under tools/ that reports a distribution (step times, latencies, memory) reports it
through :func:`summarize`: the median, the 99th and 99.9th percentiles (``numpy.percentile``,
linear interpolation) and the maximum of the *finite* samples, and how many there were. NaN
and inf are left out (a timed-out cycle has no latency); with no finite sample the figures
are NaN, :meth:`Summary.as_dict` gives None for them and :meth:`Summary.line` says so.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

FIGURES = ("median", "p99", "max")
"""The figures a benchmark reports (the keys of :meth:`Summary.as_dict` by default)."""
NO_SAMPLES = "(no samples)"


@dataclasses.dataclass(frozen=True)
class Summary:
    """The figures of the finite samples of one measurement (in the samples' unit)."""

    n: int
    median: float = math.nan
    p99: float = math.nan
    p999: float = math.nan
    max: float = math.nan

    def as_dict(self, keys: Sequence[str] = FIGURES) -> dict[str, float | int | None]:
        """``keys`` (of ``n``, ``median``, ``p99``, ``p999``, ``max``) as a JSON-ready dict;
        the figures are None when there was no finite sample."""
        return {k: getattr(self, k) if self.n or k == "n" else None for k in keys}

    def line(self, unit: str = "us", digits: int = 2) -> str:
        """The one-line format: ``median ... us   p99 ... us   max ... us   (n=...)``, each
        figure with ``digits`` decimals; :data:`NO_SAMPLES` when there was no finite sample."""
        if not self.n:
            return NO_SAMPLES
        d = digits
        return (
            f"median {self.median:7.{d}f} {unit}   p99 {self.p99:7.{d}f} {unit}   "
            f"max {self.max:8.{d}f} {unit}   (n={self.n})"
        )


def summarize(samples: ArrayLike) -> Summary:
    """The :class:`Summary` of ``samples`` (any shape; the finite values count)."""
    a = np.asarray(samples, dtype=float).ravel()
    a = a[np.isfinite(a)]
    if a.size == 0:
        return Summary(0)
    p99, p999 = np.percentile(a, [99.0, 99.9])
    return Summary(int(a.size), float(np.median(a)), float(p99), float(p999), float(a.max()))
