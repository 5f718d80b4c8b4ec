"""Small operations on world-frame point clouds (N×3, metres) that the detector, the fusion and the
obstacle memory share: voxel downsampling, and whether two clouds come within a distance.

Both run every frame on clouds of a few thousand points (an obstacle with its unseen volume behind it),
so neither builds an N×M distance matrix when it can avoid it: `clouds_within` answers most pairs from a
voxel grid (two points in one cube of side d/√3 are within d) and computes exact distances only between
the points that lie inside the other cloud's box, a block of rows at a time.
"""

from __future__ import annotations

import numpy as np
from numba import njit, types

# Voxel keys are packed into one int64 (21 bits an axis) so np.unique works on a flat array; 2^20 voxels
# either side of the origin is 5 km at 5 mm voxels.
_KEY_BITS = 21
_KEY_OFFSET = 1 << (_KEY_BITS - 1)
_SQRT3 = float(np.sqrt(3.0))
# Rows of the smaller cloud compared with the whole other cloud at once: bounded memory (~8 MB at 1,000
# points), and an early answer when a block already holds a near pair.
_BLOCK_ROWS = 1024
_KEYS = types.Array(types.int64, 1, "C", readonly=True)


def voxel_keys(points_m: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """Return each point's voxel as one int64 (the voxel's integer x, y, z packed 21 bits each)."""
    keys = np.floor(points_m / voxel_size_m).astype(np.int64) + _KEY_OFFSET
    return (keys[:, 0] << (2 * _KEY_BITS)) | (keys[:, 1] << _KEY_BITS) | keys[:, 2]


def voxel_downsample(points_m: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """Return the centroid of the points in each occupied voxel (M×3, in voxel-key order)."""
    if len(points_m) == 0:
        return np.empty((0, 3))
    points = np.asarray(points_m)
    if points.dtype == np.float64:
        keys = _voxel_keys_f64(points, float(voxel_size_m))
    else:  # float32 divides in float32 (NumPy's scalar rule), which the kernel would not
        keys = voxel_keys(points, voxel_size_m)
        points = points.astype(np.float64)
    # A stable sort keeps each voxel's points in their order: the sums are np.bincount's, to the bit.
    return _voxel_means(keys, np.argsort(keys, kind="stable"), points)


@njit(cache=True, nogil=True)
def _voxel_keys_f64(points, voxel_size_m):
    """`voxel_keys` of float64 points in one pass (the same floor of the same quotient)."""
    keys = np.empty(points.shape[0], np.int64)
    for i in range(points.shape[0]):
        x = np.int64(np.floor(points[i, 0] / voxel_size_m)) + _KEY_OFFSET
        y = np.int64(np.floor(points[i, 1] / voxel_size_m)) + _KEY_OFFSET
        z = np.int64(np.floor(points[i, 2] / voxel_size_m)) + _KEY_OFFSET
        keys[i] = (x << (2 * _KEY_BITS)) | (y << _KEY_BITS) | z
    return keys


@njit(cache=True, nogil=True)
def _voxel_means(keys, order, points):
    """The mean point of each run of equal keys along `order` (keys sorted by it), run by run."""
    n = keys.shape[0]
    runs = 1
    for i in range(1, n):
        runs += keys[order[i]] != keys[order[i - 1]]
    means = np.empty((runs, 3))
    run, count, sx, sy, sz = 0, 0, 0.0, 0.0, 0.0
    for i in range(n):
        j = order[i]
        if i > 0 and keys[j] != keys[order[i - 1]]:
            means[run, 0], means[run, 1], means[run, 2] = sx / count, sy / count, sz / count
            run, count, sx, sy, sz = run + 1, 0, 0.0, 0.0, 0.0
        sx += points[j, 0]
        sy += points[j, 1]
        sz += points[j, 2]
        count += 1
    means[run, 0], means[run, 1], means[run, 2] = sx / count, sy / count, sz / count
    return means


@njit(types.boolean(_KEYS, _KEYS), cache=True, nogil=True)
def _any_shared_key(keys, sorted_keys):
    """Return whether some key of `keys` is in `sorted_keys` (ascending): `np.isin(...).any()`, answered
    at the first key found (usually among the first few: two clouds that touch share many cells)."""
    n = sorted_keys.shape[0]
    for key in keys:
        k = np.searchsorted(sorted_keys, key)
        if k < n and sorted_keys[k] == key:
            return True
    return False


def _inside(points_m: np.ndarray, low_m: np.ndarray, high_m: np.ndarray) -> np.ndarray:
    return np.all((points_m >= low_m) & (points_m <= high_m), axis=1)


def clouds_within(a_m: np.ndarray, b_m: np.ndarray, distance_m: float) -> bool:
    """Return whether some point of cloud a lies within distance_m of some point of cloud b."""
    if len(a_m) == 0 or len(b_m) == 0:
        return False
    a_low, a_high = a_m.min(axis=0), a_m.max(axis=0)
    b_low, b_high = b_m.min(axis=0), b_m.max(axis=0)
    if np.any(np.maximum(a_low, b_low) - np.minimum(a_high, b_high) > distance_m):
        return False  # the boxes are farther apart than that on some axis
    # Only the points inside the other's box (grown by the distance) can be that near.
    near_a = a_m[_inside(a_m, b_low - distance_m, b_high + distance_m)]
    near_b = b_m[_inside(b_m, a_low - distance_m, a_high + distance_m)]
    if len(near_a) == 0 or len(near_b) == 0:
        return False
    # A cube of side d/√3 has a diagonal of d: two points in one such cube are within d (shrunk by a
    # part in 10⁹ so that rounding never lets a pair just beyond d through).
    cell_m = distance_m / _SQRT3 * (1.0 - 1e-9)
    reach_m = max(float(np.abs(near_a).max()), float(np.abs(near_b).max()))
    if (
        reach_m < (_KEY_OFFSET - 1) * cell_m  # the keys fit their 21 bits
        and _any_shared_key(voxel_keys(near_a, cell_m), np.sort(voxel_keys(near_b, cell_m)))
    ):
        return True
    if len(near_a) > len(near_b):
        near_a, near_b = near_b, near_a
    # |a − b|² = |a|² + |b|² − 2 a·b as one matrix product (an N×M×3 difference is ~20× slower), about
    # a common origin so that the cancellation costs no precision at millimetres.
    origin = near_b[0]
    near_a, near_b = near_a - origin, near_b - origin
    b_squared = np.sum(near_b * near_b, axis=1)
    limit = distance_m * distance_m
    for start in range(0, len(near_a), _BLOCK_ROWS):
        block = near_a[start : start + _BLOCK_ROWS]
        squared = np.sum(block * block, axis=1)[:, None] + b_squared[None, :]
        squared -= 2.0 * (block @ near_b.T)
        if squared.min() <= limit:
            return True
    return False
