"""A cache hint for kernels whose reads are scattered short runs: ``prefetch(f, i, j, k)`` asks
the CPU to start loading the cache line of f[i, j, k] (LLVM's ``llvm.prefetch``: a read, kept in
all cache levels) and returns at once. It changes no value and no result, only when the data
arrive: a kernel that knows which lines it reads next can have many of them in flight while it
computes, instead of waiting for each in turn (``ibm.integrals.internal_integrals``:
docs/performance_ibm.md)."""

from __future__ import annotations

from typing import Any

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic


@intrinsic
def prefetch(typingctx: Any, f: types.Array, i: types.Integer, j: types.Integer,
             k: types.Integer) -> tuple[Any, Any]:
    """Hint: load the cache line of f[i, j, k] (a 3D array, indices inside it, not checked)."""
    signature = types.void(f, i, j, k)

    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        array_type = sig.args[0]
        array = context.make_array(array_type)(context, builder, args[0])
        pointer = cgutils.get_item_pointer(context, builder, array_type, array, args[1:],
                                           wraparound=False)
        i8p = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        hint = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]),
            "llvm.prefetch.p0i8")
        # read (0), keep in every level (3), data cache (1)
        builder.call(hint, [builder.bitcast(pointer, i8p), ir.Constant(i32, 0),
                            ir.Constant(i32, 3), ir.Constant(i32, 1)])
        return context.get_dummy_value()

    return signature, codegen
