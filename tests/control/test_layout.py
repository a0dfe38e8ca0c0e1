"""Tests of the flat-buffer tables (immhil.control.layout) and the MPC buffers built on them."""

from __future__ import annotations

import numpy as np
import pytest

from immhil.control import mpc
from immhil.control.layout import REST, FlatLayout

INNER = FlatLayout("inner_views", ("N",), (("a", ("N",)), ("b", (2, "N + 1"))))
OUTER = FlatLayout("outer_views", ("N", "M"), (("x", (3,)), ("y", ("M", 2)), ("z", INNER)))


def _offsets(views: tuple[np.ndarray, ...], base: np.ndarray) -> list[tuple[int, int]]:
    start = base.__array_interface__["data"][0]
    item = base.itemsize
    return [((v.__array_interface__["data"][0] - start) // item, v.size) for v in views]


def _tile(views: tuple[np.ndarray, ...], base: np.ndarray) -> None:
    """The views lie one after the other, from the buffer's start to its end."""
    at = 0
    for offset, size in _offsets(views, base):
        assert offset == at
        at += size
    assert at == base.size


def test_the_views_tile_the_buffer_in_table_order() -> None:
    size = OUTER.size_function("outer_size", __name__, "")
    views = OUTER.views_function(__name__, "a test buffer")
    for N, M in ((1, 1), (4, 3), (9, 0)):
        B = np.zeros(size(N, M))
        assert B.size == 3 + 2 * M + N + 2 * (N + 1)
        x, y, z = views(B, N, M)
        assert (x.shape, y.shape, z.shape) == ((3,), (M, 2), (N + 2 * (N + 1),))
        _tile((x, y, z), B)
        a, b = INNER.views_function(__name__, "the inner buffer")(z, N)
        assert (a.shape, b.shape) == ((N,), (2, N + 1))
        _tile((a, b), z)
        b[1, N] = 5.0  # views, no copies
        assert B[-1] == 5.0


def test_a_rest_entry_takes_the_remainder_and_has_no_size() -> None:
    layout = FlatLayout("rest_views", (), (("p", (2,)), ("r", REST)))
    p, r = layout.views_function(__name__, "a buffer with a rest")(np.arange(7.0))
    assert p.tolist() == [0.0, 1.0] and r.tolist() == [2.0, 3.0, 4.0, 5.0, 6.0]
    with pytest.raises(ValueError, match="REST"):
        layout.size_function("rest_size", __name__, "")
    assert layout.concatenate((np.ones(2), np.zeros(3))).tolist() == [1, 1, 0, 0, 0]
    with pytest.raises(ValueError, match="rest_views.p"):
        layout.concatenate((np.ones(3), np.zeros(3)))


@pytest.mark.parametrize(
    "entries",
    [
        (("a", ("N",)), ("a", (2,))),  # duplicate name
        (("a", REST), ("b", (2,))),  # REST not last
        (("a", ("K",)),),  # unknown size argument
        (("a", (2.5,)),),  # no int
        (("a", FlatLayout("sub", ("K",), (("c", ("K",)),))),),  # nested with other arguments
    ],
)
def test_a_wrong_table_is_refused(entries) -> None:
    with pytest.raises(ValueError):
        FlatLayout("bad_views", ("N",), entries)


def test_the_mpc_buffers_are_their_tables() -> None:
    """The controller's buffers have the tables' lengths and its views are the tables' views."""
    N, Np, Ntd = 6, 4, 2
    MB = np.zeros(mpc.memory_size(N, Np, Ntd))
    ES, info, SB, WB = views = mpc.memory_views(MB, N, Np, Ntd)
    _tile(views, MB)
    assert (ES.size, info.size) == (mpc.N_EST_STATE, mpc.N_INFO)
    assert SB.size == N + Np + Ntd and WB.size == mpc.work_size(N)
    work = mpc.work_views(WB, N)
    _tile(work, WB)
    assert dict(zip(mpc.WORK.names, (w.shape for w in work), strict=True))["Phi"] == (N, 7, 7)
    aux = work[mpc.WORK.names.index("aux")]
    assert aux.size == mpc.aux_size(N)
    _tile(mpc.aux_views(aux, N), aux)
    T, ZH, NPH = mpc.state_views(SB, N, Np, Ntd)
    assert (T.size, ZH.size, NPH.size) == (N, Np, Ntd)
    P, W, EG = np.ones(mpc.N_PARAMS), np.full(mpc.N_W, 2.0), np.full(mpc.N_EST_GAINS, 3.0)
    CB = mpc.const_buffer(P, W, EG, np.arange(5.0))
    views = mpc.const_views(CB)
    _tile(views, CB)
    assert views[3].tolist() == list(range(5))
    with pytest.raises(ValueError):
        mpc.const_buffer(P[:-1], W, EG, np.arange(5.0))
