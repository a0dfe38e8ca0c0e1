"""immhil.unowned: an array without a meminfo, the same memory."""

from __future__ import annotations

import numpy as np
import pytest
from numba import njit
from numba.core.errors import TypingError

from immhil.unowned import unowned


@njit(cache=False)
def _write_through_views(buf: np.ndarray, n: int) -> float:
    u = unowned(buf)
    m = u[2 : 2 + 2 * n].reshape((n, 2))
    for i in range(n):
        m[i, 0] = i + 1.0
        m[i, 1] = -(i + 1.0)
    return u[2:].sum() + u.shape[0]


def test_an_unowned_buffer_and_its_views_are_the_buffers_memory() -> None:
    buf = np.zeros(10)
    total = _write_through_views(buf, 3)
    assert buf.tolist() == [0.0, 0.0, 1.0, -1.0, 2.0, -2.0, 3.0, -3.0, 0.0, 0.0]
    assert total == 10.0  # the sum of the pairs is 0, the length the buffer's


@njit(cache=False)
def _first(a: np.ndarray) -> float:
    u = unowned(a)
    return u.ravel()[0] + u.ndim


def test_a_strided_array_is_refused_at_compile_time() -> None:
    a = np.arange(12.0)
    assert _first(a[3:]) == 3.0 + 1
    assert _first(a[3:].reshape((3, 3))) == 3.0 + 2  # C-contiguous, any rank
    with pytest.raises(TypingError):
        _first(a[::2])  # strided: views carved by offsets would step wrongly
    with pytest.raises(TypingError):
        _first(a.reshape((3, 4)).T)  # Fortran order
