"""tools/stats.py: the one summary of a benchmark's samples and its one-line format."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tools.stats import NO_SAMPLES, summarize


def test_only_the_finite_samples_count() -> None:
    s = summarize([3.0, np.nan, 1.0, np.inf, 2.0, -np.inf])
    assert (s.n, s.median, s.max) == (3, 2.0, 3.0)
    assert 2.0 < s.p99 < s.p999 < 3.0


def test_the_figures_are_numpys_median_percentiles_and_max() -> None:
    a = np.random.default_rng(0).exponential(size=(40, 25))  # any shape: all samples count
    s = summarize(a)
    assert s.n == a.size
    assert s.median == np.median(a) and s.max == a.max()
    assert (s.p99, s.p999) == (np.percentile(a, 99), np.percentile(a, 99.9))


def test_no_finite_sample_gives_none_and_says_so() -> None:
    s = summarize([np.nan])
    assert s.n == 0 and math.isnan(s.median)
    assert s.as_dict(("median", "p99", "max", "n")) == {
        "median": None, "p99": None, "max": None, "n": 0,
    }  # fmt: skip
    assert s.line() == NO_SAMPLES
    assert summarize([]).n == 0


def test_the_default_keys_and_the_line() -> None:
    s = summarize([1.0, 2.0, 4.0])
    assert list(s.as_dict()) == ["median", "p99", "max"]
    assert s.line("MB") == "median    2.00 MB   p99    3.96 MB   max     4.00 MB   (n=3)"


@pytest.mark.parametrize("digits", [1, 2, 3])
def test_the_line_has_the_decimals_asked_for(digits: int) -> None:
    fields = summarize([0.5, 1.25]).line(digits=digits).split()
    assert [len(f.split(".")[1]) for f in fields[1::3]] == [digits] * 3
