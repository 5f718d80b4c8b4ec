"""The discrepancy detector's per-pixel steps (perception/foreign.py) as numba kernels: one pass each
over the frame, no full-frame temporaries.

Each was a chain of numpy operations, one full-frame pass and often one fresh array apiece (~0.1–0.3 ms
each at 640×480, most of it memory); a kernel reads each input pixel once. The arithmetic is the same
float32 arithmetic in the same order, so the results are bit for bit those of the numpy steps (tested
against them in tests/perception/test_pixel_kernels.py).
"""

from __future__ import annotations

import numpy as np
from numba import njit, types

_F = types.float32
_C_DEPTH = types.Array(types.float32, 2, "C", readonly=True)
_C_MAP = types.Array(types.float32, 2, "C", readonly=True)
_IDS = types.Array(types.int32, 2, "A", readonly=True)
_LOOKUP = types.Array(types.boolean, 1, "A", readonly=True)
_C_MASK_IN = types.Array(types.boolean, 2, "C", readonly=True)
_DEPTH_OUT = types.Array(types.float32, 2, "C")
_MASK_OUT = types.Array(types.boolean, 2, "C")
_BYTES_OUT = types.Array(types.uint8, 2, "C")


# Contiguous inputs (the caller makes them so): with "A" arrays the loop's indexing kept it from
# vectorising, 1.2 → 0.39 ms at 640×480, the same bits.
@njit(
    types.void(
        _C_DEPTH, _C_DEPTH, _F, _F, _F, _F, _F, _F, _DEPTH_OUT, _DEPTH_OUT, _MASK_OUT, _MASK_OUT, _MASK_OUT
    ),
    cache=True,
    nogil=True,
)
def depth_gap_masks(
    real_raw_m,
    synth_raw_m,
    max_depth_m,
    noise_per_m,
    seed_gap_m,
    seed_sigmas,
    grow_gap_m,
    grow_sigmas,
    real_out_m,
    synth_out_m,
    real_valid_out,
    seed_out,
    grow_out,
):
    """Fill invalid depth as `ssim.fill_invalid_depth` does and take the detector's depth-gap tests.

    Writes the filled real and synthetic depths, where the real depth is valid, the seed mask (nearer
    than the twin by max(seed gap, seed_sigmas·σ(z)), valid) and the growth mask (nearer by max(grow
    gap, grow_sigmas·σ(z)), or no real depth); σ(z) = noise_per_m·z².
    """
    height, width = real_raw_m.shape
    for row in range(height):
        for col in range(width):
            synth = synth_raw_m[row, col]
            if synth > max_depth_m:
                synth = max_depth_m
            if not synth > 0:  # 0 and NaN: nothing on the ray, far
                synth = max_depth_m
            real = real_raw_m[row, col]
            if real > max_depth_m:
                real = max_depth_m
            valid = real > 0  # False for 0 and NaN
            if not valid:
                real = synth
            real_out_m[row, col] = real
            synth_out_m[row, col] = synth
            real_valid_out[row, col] = valid
            gap = synth - real
            sigma = real * real
            sigma *= noise_per_m
            seed_out[row, col] = gap > seed_gap_m and gap > sigma * seed_sigmas and valid
            grow_out[row, col] = (gap > grow_gap_m and gap > sigma * grow_sigmas) or not valid


@njit(types.void(_IDS, _LOOKUP, _MASK_OUT), cache=True, nogil=True)
def ids_in_lookup(ids, lookup, out):
    """Write where `ids` (−1 and ids beyond the table: no) index a True entry of `lookup`."""
    height, width = ids.shape
    size = lookup.shape[0]
    for row in range(height):
        for col in range(width):
            value = ids[row, col]
            out[row, col] = 0 <= value < size and lookup[value]


# Contiguous inputs (the caller makes them so) and the candidate test without short-circuits: the loop
# vectorises, 0.66 → 0.14 ms at 640×480, the same bits.
@njit(
    types.void(_C_MAP, _C_MAP, _F, _F, _C_MASK_IN, types.boolean, _DEPTH_OUT, _BYTES_OUT),
    cache=True,
    nogil=True,
)
def fuse_and_threshold(
    rgb_ssim, depth_ssim, rgb_threshold, depth_threshold, seeds, use_seeds, fused_out, candidate_out
):
    """Write the pixel-wise minimum of the two SSIM maps (NaN if either is) and the candidates: either
    map below its threshold, or (with use_seeds) a seed pixel; candidates as 0/1 bytes for OpenCV."""
    height, width = rgb_ssim.shape
    for row in range(height):
        for col in range(width):
            rgb = rgb_ssim[row, col]
            depth = depth_ssim[row, col]
            fused_out[row, col] = rgb if (rgb <= depth or rgb != rgb) else depth
            candidate = (rgb < rgb_threshold) | (depth < depth_threshold) | (use_seeds & seeds[row, col])
            candidate_out[row, col] = np.uint8(candidate)
