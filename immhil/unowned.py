"""Arrays without a reference count, for the views numba kernels carve out of flat buffers.

Every array in numba carries a *meminfo*, the reference-counted owner of its memory, and a
view made by slicing or ``reshape`` shares its parent's. Numba increments and decrements that
count whenever a view is bound, passed or goes out of scope: a call into the runtime with an
atomic add each time (``NRT_incref``, ``NRT_decref``). The MPC's kernel
(:func:`immhil.control.mpc.mpc_core`) makes some 40 views of its two buffers and passes them
through the whole iteration; its machine code was full of such calls, and they were a large
part of the step, as were the counts in the plant's cycle
(:func:`immhil.plant.drive.advance_cycle`, 8 arrays, the rows of its RK4 scratch). The count of
calls, the step times before and after (``tools/ab_mpc.py``, the same iterates bit for bit) and
the plant cycle's: docs/mpc.md, item 7 of "Two iteration schemes" and the table of the views
without reference counts in "Step time".

:func:`unowned` returns the same array (data, shape, strides) with no meminfo and no parent.
Its views then have none either, and numba's runtime skips the count of an array without one
(``NRT_incref`` and ``NRT_decref`` return on a null meminfo). The kernel's arguments stay owned
by the caller, which holds them for the call, so memory the kernel reads cannot go away
under it. An unowned array must not outlive the call that made it: a kernel that uses it
returns scalars, or writes into arrays it was given, never the unowned array or a view of it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, TypeVar

from numba import types
from numba.core import cgutils
from numba.extending import intrinsic
from numba.np.arrayobj import make_array, populate_array

if TYPE_CHECKING:
    import numpy as np

    _A = TypeVar("_A", bound=np.ndarray)

    # What a kernel sees: the intrinsic's typing context is numba's, not an argument of the
    # call; numba's own annotation of ``@intrinsic`` makes it one (``_Intrinsic.__call__``).
    def unowned(a: _A) -> _A:
        """``a`` without its meminfo (the intrinsic below)."""
        ...

else:

    @intrinsic
    def unowned(typingctx, a):
        """``a`` (a C-contiguous array) without its meminfo, inside a numba kernel only.

        Typing fails for any other layout: the kernels carve views out of flat buffers by offsets,
        which a strided array would make wrong.
        """
        if not (isinstance(a, types.Array) and a.layout == "C"):
            return None

        def codegen(context, builder, signature, args):
            src = make_array(a)(context, builder, value=args[0])
            dst = make_array(a)(context, builder)
            populate_array(
                dst,
                data=src.data,
                shape=src.shape,
                strides=src.strides,
                itemsize=src.itemsize,
                meminfo=None,
                parent=cgutils.get_null_value(dst.parent.type),
            )
            return dst._getvalue()

        return a(a), codegen


__all__ = ["unowned"]
