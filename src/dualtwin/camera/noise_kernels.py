"""SimulatedD415's per-pixel steps (camera/simulated.py) as numba kernels: one pass each over the frame.

The colour (a 256-entry table per channel, the pool's noise, rounding and saturation), the depth (the
stereo noise through the disparity, the Z16 quantisation, the range and edge invalidation) and the edge
mask were chains of OpenCV and numpy calls, a full-frame pass and often a fresh array apiece (~4.5 ms of a
VGA frame's ~17 ms, the render the rest); a kernel reads each input pixel once. The arithmetic is the same
float32 arithmetic in the same order, so the images are bit for bit those of the chains (tested against
them in tests/camera/test_noise_kernels.py): OpenCV rounds to the nearest level, ties to even, as
`np.rint`; its multiply-add (`scaleAdd`) may fuse, so the kernel forms pool·σ + level exactly in float64
(a float32 product is exact there) and rounds once to float32, which is the fused value.
"""

from __future__ import annotations

import numpy as np
from numba import njit, types

_F = types.float32
_RGB = types.Array(types.uint8, 3, "C", readonly=True)
_LUT = types.Array(types.float32, 2, "C", readonly=True)  # 256 levels × 3 channels
_POOL = types.Array(types.float32, 1, "C", readonly=True)
_RGB_OUT = types.Array(types.uint8, 3, "C")
_DEPTH = types.Array(types.float32, 2, "C", readonly=True)
_MASK = types.Array(types.boolean, 2, "C", readonly=True)
_DEPTH_OUT = types.Array(types.float32, 2, "C")
_MASK_OUT = types.Array(types.boolean, 2, "C")


@njit(types.void(_RGB, _LUT, _POOL, types.int64, _F, _RGB_OUT), cache=True, nogil=True)
def noisy_colour(rgb, lut, pool, offset, sigma, out):
    """Write round(max(lut[level] + sigma·pool[offset + i], 0)) saturated at 255, ties to even."""
    height, width, channels = rgb.shape
    sigma64 = np.float64(sigma)
    i = offset
    for row in range(height):
        for col in range(width):
            for ch in range(channels):
                x = lut[rgb[row, col, ch], ch]
                if sigma != 0:
                    x = np.float32(np.float64(pool[i]) * sigma64 + np.float64(x))
                i += 1
                if not x > 0:  # below 0 clipped first (and −0 is 0)
                    x = np.float32(0.0)
                level = np.rint(np.float64(x))
                out[row, col, ch] = np.uint8(255) if level >= 255 else np.uint8(level)


@njit(
    types.void(_DEPTH, _DEPTH, _POOL, types.int64, types.boolean, _MASK, _F, _F, _F, _F, _DEPTH_OUT),
    cache=True,
    nogil=True,
)
def noisy_depth(
    true_depth, scaled_depth, pool, offset, noisy, always_invalid, per_unit, unit_m, min_m, max_m, out_m
):
    """Write the D415 model's depth: Z / (1 + scaled·n) (with `noisy`; else Z), quantised to the unit
    (per_unit = 1/unit, 0: no quantisation), 0 where the noise pushed the disparity through zero, where
    `always_invalid`, or beyond [min_m, max_m]."""
    height, width = true_depth.shape
    one = np.float32(1.0)
    i = offset
    for row in range(height):
        for col in range(width):
            z = true_depth[row, col]
            invalid = False
            if noisy:
                denominator = scaled_depth[row, col] * pool[i] + one
                i += 1
                z = z / denominator
                invalid = denominator <= 0
            if per_unit > 0:
                z = np.float32(np.rint(np.float64(z * per_unit))) * unit_m
            if invalid or always_invalid[row, col] or z < min_m or z > max_m:
                z = np.float32(0.0)
            out_m[row, col] = z


@njit(types.void(_DEPTH, _F, types.boolean, _MASK_OUT), cache=True, nogil=True)
def depth_jumps(depth_m, jump_m, holes_too, out):
    """Write where the depth steps by more than jump_m to a 4-neighbour in the image, either way, 0 (no
    depth) counting as infinitely far (between two such pixels: no step, ∞ − ∞ is no number; a pixel
    without depth on the image's border steps, as the dilate/erode chain it replaces had it); with
    `holes_too`, also every pixel without depth."""
    height, width = depth_m.shape
    inf = np.float32(np.inf)
    for row in range(height):
        for col in range(width):
            z = depth_m[row, col]
            if not z > 0:
                if holes_too:
                    out[row, col] = True
                    continue
                if row == 0 or col == 0 or row == height - 1 or col == width - 1:
                    # As OpenCV's erosion: beyond the border lies its largest float, which ∞ exceeds.
                    out[row, col] = True
                    continue
                z = inf
            jump = False
            for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                r, c = row + dr, col + dc
                if 0 <= r < height and 0 <= c < width:
                    n = depth_m[r, c]
                    if not n > 0:
                        n = inf
                    if n - z > jump_m or z - n > jump_m:
                        jump = True
                        break
            out[row, col] = jump
