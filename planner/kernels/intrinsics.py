"""LLVM instructions numba does not expose, for the search kernels: a memory fence and a
cache prefetch."""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

_I8P = ir.IntType(8).as_pointer()
#: The prefetch intrinsic's name is mangled by its pointer type (typed ``i8*`` in older LLVM,
#: opaque ``ptr`` in newer).
_PREFETCH = "llvm.prefetch.p0" if getattr(_I8P, "is_opaque", False) else "llvm.prefetch.p0i8"


@intrinsic
def fence(typingctx):
    """A sequentially consistent memory fence (also a compiler barrier)."""
    sig = types.void()

    def codegen(context, builder, signature, args):
        builder.fence("seq_cst")
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def prefetch(typingctx, arr, index):
    """Ask the CPU to bring the cache line of ``arr[index]`` (the first element of row
    ``index`` of a C-contiguous 2-D array) into cache for reading.  A hint only: nothing is
    read or faulted, and there is no bounds check, so callers keep ``index`` inside the
    array."""
    if not isinstance(arr, types.Array) or not isinstance(index, types.Integer):
        return None
    sig = types.void(arr, index)

    def codegen(context, builder, signature, args):
        aty = signature.args[0]
        ary = context.make_array(aty)(context, builder, args[0])
        zero = context.get_constant(types.intp, 0)
        idx = context.cast(builder, args[1], signature.args[1], types.intp)
        ptr = cgutils.get_item_pointer(context, builder, aty, ary, [idx] + [zero] * (aty.ndim - 1),
                                       wraparound=False, boundscheck=False)
        i32 = ir.IntType(32)
        fnty = ir.FunctionType(ir.VoidType(), [_I8P, i32, i32, i32])
        fn = cgutils.get_or_insert_function(builder.module, fnty, _PREFETCH)
        # read, keep in all cache levels, data cache
        builder.call(fn, [builder.bitcast(ptr, _I8P), ir.Constant(i32, 0), ir.Constant(i32, 3),
                          ir.Constant(i32, 1)])
        return context.get_dummy_value()

    return sig, codegen
