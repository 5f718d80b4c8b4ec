"""SsimWorkspace.plane's element-wise arithmetic (perception/ssim.py) as numba kernels: the products
that go into the local means, and SSIM's formula from the means, one pass each.

Between the four separable filters (OpenCV's, which stay), a plane took ~19 element-wise OpenCV calls,
each a pass over the image (~0.5 ms a plane at 320×240); these are two. The same float32 arithmetic,
in an order of its own: the maps agree with the OpenCV chain to float32 rounding (tested with it and
with skimage in tests/perception/test_ssim.py).
"""

from __future__ import annotations

from numba import njit, types

_F = types.float32
_OUT = types.Array(types.float32, 2, "C")
_PLANE_SIGNATURES = [
    types.void(
        types.Array(dtype, 2, "A", readonly=True),
        types.Array(dtype, 2, "A", readonly=True),
        _F,
        _OUT,
        _OUT,
        _OUT,
        _OUT,
    )
    for dtype in (types.uint8, types.float32, types.float64)
]
_MEAN = types.Array(types.float32, 2, "C", readonly=True)


@njit(_PLANE_SIGNATURES, cache=True, nogil=True)
def offset_products(a, b, offset, x_out, y_out, squares_out, cross_out):
    """Write x = a − offset, y = b − offset (float32), x² + y² and x·y."""
    height, width = a.shape
    for row in range(height):
        for col in range(width):
            x = _F(a[row, col]) - offset
            y = _F(b[row, col]) - offset
            x_out[row, col] = x
            y_out[row, col] = y
            squares_out[row, col] = x * x + y * y
            cross_out[row, col] = x * y


# error_model="numpy": no Python zero-division check per pixel, which kept the loop from vectorising
# (0.35 → 0.085 ms at 320×240, the same bits); the denominator is never zero, C1 and C2 being positive.
@njit(
    types.void(_MEAN, _MEAN, _MEAN, _MEAN, _F, _F, _F, _F, _OUT), cache=True, nogil=True, error_model="numpy"
)
def ssim_from_means(mu_x, mu_y, mean_squares, mean_cross, offset, c1, c2, cov_norm, out):
    """Write SSIM from the local means of x, y, x² + y² and x·y, the planes shifted by `offset`.

    S = (2 μx μy + C1)(2 σxy + C2) / ((μx² + μy² + C1)(σx² + σy² + C2)), σ scaled by cov_norm; with the
    offset o the means are μ' + o, so 2 μx μy = 2 μx'μy' + 2o(μx' + μy') + 2o² and μx² + μy² =
    μx'² + μy'² + 2o(μx' + μy') + 2o² (the variances are those of the shifted planes).
    """
    height, width = mu_x.shape
    two = _F(2.0)
    shift = two * offset
    luminance = c1 + two * offset * offset
    for row in range(height):
        for col in range(width):
            mx = mu_x[row, col]
            my = mu_y[row, col]
            product = mx * my
            squares = mx * mx + my * my
            mean_sum = shift * (mx + my)
            numerator = (two * product + mean_sum + luminance) * (
                two * cov_norm * (mean_cross[row, col] - product) + c2
            )
            denominator = (squares + mean_sum + luminance) * (
                cov_norm * (mean_squares[row, col] - squares) + c2
            )
            out[row, col] = numerator / denominator
