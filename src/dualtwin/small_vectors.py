"""Numba helpers for the real-time ticks' 3-, 4- and 6-vectors: fma-chain dot products, finiteness.

A tick's arithmetic on small vectors costs far more in numpy's per-call overhead than in flops, so the hot
paths run it in numba kernels. Their reductions are chains of fused multiply-adds from zero,
s = fma(xᵢ, yᵢ, s) (LLVM's fma), the same on every machine. That is the order numpy's `x @ y` (and a
vector times a matrix, `v @ R`) has on OpenBLAS's Haswell kernel, where the kernels were written, so
there they left every trajectory exactly as the numpy code had it; on other CPUs (AMD EPYC) numpy's
BLAS may round a dot's last bit differently. tests/test_small_vectors.py checks `dot` against an exact
fma chain in Python, and against numpy within rounding. A matrix times a vector (`R @ v`, C order) sums in
another order: keep that one in numpy.
"""

from __future__ import annotations

import math

from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

# Kernel signatures: explicit, so a kernel loads (from numba's cache) when its module is imported rather
# than compiling on a real-time loop's first tick for whichever array flags it meets there.
VEC = types.Array(types.float64, 1, "A", readonly=True)
"""A float vector a kernel only reads: any layout, writable or not (a frozen record's arrays too)."""
MAT = types.Array(types.float64, 2, "A", readonly=True)
"""A float matrix a kernel only reads."""
OUT = types.Array(types.float64, 1, "C")
"""A contiguous float buffer a kernel writes."""
OUT2 = types.Array(types.float64, 2, "C")
"""A contiguous float matrix a kernel writes."""


@intrinsic
def fma(typingctx, a, b, c):  # pragma: no cover - numba
    """a·b + c rounded once (LLVM's llvm.fma.f64), inside numba kernels."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        double = ir.DoubleType()
        fn = builder.module.declare_intrinsic("llvm.fma", [double], ir.FunctionType(double, [double] * 3))
        return builder.call(fn, args)

    return sig, codegen


@njit(types.float64(VEC, VEC), cache=True, nogil=True)
def dot(x, y):  # pragma: no cover - numba
    """numpy's `x @ y` for two small 1-D float vectors, in its summation order."""
    s = 0.0
    for i in range(len(x)):
        s = fma(x[i], y[i], s)
    return s


@njit(types.float64(*[types.float64] * 6), cache=True, nogil=True)
def dot3(x0, x1, x2, y0, y1, y2):  # pragma: no cover - numba
    """`dot` of two 3-vectors given as scalars."""
    return fma(x2, y2, fma(x1, y1, fma(x0, y0, 0.0)))


@njit(types.boolean(VEC, VEC, VEC), cache=True, nogil=True)
def within(x, low, high):  # pragma: no cover - numba
    """`not ((x < low).any() or (x > high).any())` for 1-D float arrays of one length."""
    for i in range(len(x)):  # noqa: SIM110 - see all_finite
        if x[i] < low[i] or x[i] > high[i]:
            return False
    return True


@njit(types.boolean(VEC), cache=True, nogil=True)
def all_finite(x):  # pragma: no cover - numba
    """`np.isfinite(x).all()` for a 1-D float array, without its two temporaries."""
    for i in range(len(x)):  # noqa: SIM110 - numba compiles a loop, not all() over a generator
        if not math.isfinite(x[i]):
            return False
    return True
