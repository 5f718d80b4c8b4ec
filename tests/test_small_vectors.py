"""The tick kernels' small-vector helpers: dot products as fma chains (exactly, against a reference in
Python), within rounding of numpy's `@` on any BLAS, and `isfinite` as numpy's."""

import math

import numpy as np
import pytest

from dualtwin.small_vectors import all_finite, dot, dot3, within
from fakes.exact_fma import fma_dot, fma_vec_mat

EPS = np.finfo(float).eps


def assert_near_numpy(got: float, x, y) -> None:
    """Within a few roundings of numpy's x @ y, whatever order its BLAS sums in."""
    assert abs(got - float(x @ y)) <= 4 * len(x) * EPS * float(np.abs(x) @ np.abs(y))


@pytest.mark.parametrize("n", [3, 4, 6])
def test_dot_is_the_fma_chain_to_the_bit_and_numpys_matmul_to_rounding(n):
    rng = np.random.default_rng(n)
    for _ in range(500):
        x, y = rng.normal(size=n) * rng.uniform(1e-3, 1e3), rng.normal(size=n)
        assert dot(x, y) == fma_dot(x, y)
        assert dot(x, x) == fma_dot(x, x)
        assert_near_numpy(dot(x, y), x, y)


def test_dot3_and_a_vector_times_a_matrix_are_the_fma_chain():
    rng = np.random.default_rng(0)
    for _ in range(500):
        v, r = rng.normal(size=3), rng.normal(size=(3, 3))
        expected = fma_vec_mat(v, r)
        for j in range(3):
            got = dot3(v[0], v[1], v[2], r[0, j], r[1, j], r[2, j])
            assert got == expected[j]
            assert_near_numpy(got, v, r[:, j])


def test_the_reference_fma_rounds_once():
    from fakes.exact_fma import fma

    # (1 + 2⁻³⁰)² − 1 = 2⁻²⁹ + 2⁻⁶⁰: a product rounded first loses the 2⁻⁶⁰, fma keeps it
    a = 1.0 + 2.0**-30
    assert fma(a, a, -1.0) == 2.0**-29 + 2.0**-60
    assert a * a - 1.0 == 2.0**-29


def test_all_finite_is_isfinite_all():
    assert all_finite(np.zeros(6))
    assert all_finite(np.array([1e308, -1e308, 0.0]))
    for bad in (math.nan, math.inf, -math.inf):
        assert not all_finite(np.array([0.0, bad, 1.0]))


def test_within_is_the_two_comparisons():
    low, high = np.array([-1.0, 0.0, 2.0]), np.array([1.0, 0.5, 3.0])
    assert within(np.array([0.0, 0.5, 2.0]), low, high)
    assert not within(np.array([0.0, 0.6, 2.0]), low, high)
    assert not within(np.array([-1.5, 0.0, 2.0]), low, high)
    assert within(np.array([0.0, math.nan, 2.0]), low, high)  # NaN compares false, as in numpy
