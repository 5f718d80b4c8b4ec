"""The kernels' small-vector arithmetic done exactly in Python, whatever BLAS the machine's numpy uses.

small_vectors.dot is a chain of fused multiply-adds from zero, s = fma(xᵢ, yᵢ, s). numpy's `x @ y` is
that chain on OpenBLAS's Haswell kernel (the machine the kernels were written on) but rounds differently
on others (AMD EPYC here: the last bit of one dot in a few), so tests that hold a kernel to "the numpy code
it replaces" compute that code's reductions with these instead. `fma` rounds a·b + c once: the exact
rational result, converted to the nearest float (CPython's int division is correctly rounded).
"""

from fractions import Fraction

import numpy as np


def fma(a: float, b: float, c: float) -> float:
    """a·b + c rounded once (finite inputs)."""
    return float(Fraction(float(a)) * Fraction(float(b)) + Fraction(float(c)))


def fma_dot(x, y) -> float:
    """The dot product as small_vectors.dot sums it: s = fma(xᵢ, yᵢ, s) from s = 0."""
    s = 0.0
    for a, b in zip(x, y, strict=True):
        s = fma(a, b, s)
    return s


def fma_vec_mat(v, m) -> np.ndarray:
    """v @ m (a vector times a matrix), each column by fma_dot."""
    m = np.asarray(m, dtype=float)
    return np.array([fma_dot(v, m[:, j]) for j in range(m.shape[1])])
