"""perception/point_clouds.py: voxel downsampling and the near-clouds test against brute force."""

import numpy as np
import pytest

from dualtwin.perception.point_clouds import clouds_within, voxel_downsample


def _brute_force_within(a_m: np.ndarray, b_m: np.ndarray, distance_m: float) -> bool:
    squared = np.sum(np.square(a_m[:, None, :] - b_m[None, :, :]), axis=2)
    return bool(squared.min() <= distance_m * distance_m)


@pytest.mark.parametrize("seed", range(5))
def test_clouds_within_agrees_with_every_pairwise_distance(seed):
    rng = np.random.default_rng(seed)
    answers = []
    for _ in range(200):
        a = rng.normal(0.3, 0.02, (int(rng.integers(1, 300)), 3))
        b = rng.normal(0.3, 0.02, (int(rng.integers(1, 300)), 3)) + rng.normal(0.0, 0.04, 3)
        distance = float(rng.uniform(0.001, 0.03))
        expected = _brute_force_within(a, b, distance)
        assert clouds_within(a, b, distance) == expected
        answers.append(expected)
    assert 0 < sum(answers) < len(answers)  # both answers were checked


def test_clouds_within_on_large_clouds_answers_through_blocks():
    # Two interleaved 10 mm lattices of 1,728 points each, 8.66 mm apart (half a cell's diagonal): more
    # rows than one block, every point inside the other's box.
    grid = np.stack(np.meshgrid(*[np.arange(12) * 0.01] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    other = grid + 0.005
    assert clouds_within(grid, other, 0.0087)
    assert not clouds_within(grid, other, 0.0086)
    assert not _brute_force_within(grid, other, 0.0086)


def test_clouds_within_far_from_the_origin_at_a_tiny_distance():
    # A cell of d/√3 at 1 µm does not fit 21 bits at 10 km: the exact distances decide alone.
    a = np.array([[1.0e4, 0.0, 0.0]])
    assert clouds_within(a, a + np.array([[0.5e-6, 0.0, 0.0]]), 1e-6)
    assert not clouds_within(a, a + np.array([[2e-6, 0.0, 0.0]]), 1e-6)


def test_voxel_downsample_keeps_one_mean_point_per_voxel():
    points = np.array([[0.001, 0.001, 0.001], [0.003, 0.002, 0.004], [0.011, 0.0, 0.0]])
    out = voxel_downsample(points, 0.005)
    np.testing.assert_allclose(out, [[0.002, 0.0015, 0.0025], [0.011, 0.0, 0.0]])
    assert voxel_downsample(np.empty((0, 3)), 0.005).shape == (0, 3)


def test_the_shared_key_search_is_isin_any():
    from dualtwin.perception.point_clouds import _any_shared_key

    rng = np.random.default_rng(9)
    answers = []
    for _ in range(300):
        a = rng.integers(0, 400, int(rng.integers(0, 30))).astype(np.int64)
        b = np.sort(rng.integers(0, 400, int(rng.integers(0, 30))).astype(np.int64))
        answers.append(bool(np.isin(a, b).any()))
        assert _any_shared_key(a, b) == answers[-1]
    assert 0 < sum(answers) < len(answers)


def _unique_and_bincount_downsample(points_m: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """The numpy version the kernels replaced: np.unique's inverse, then one np.bincount an axis."""
    from dualtwin.perception.point_clouds import voxel_keys

    _, inverse, counts = np.unique(
        voxel_keys(points_m, voxel_size_m), return_inverse=True, return_counts=True
    )
    sums = np.stack([np.bincount(inverse, weights=points_m[:, k]) for k in range(3)], axis=1)
    return sums / counts[:, None]


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_voxel_downsample_equals_unique_and_bincount_to_the_bit(dtype):
    rng = np.random.default_rng(11)
    for trial in range(60):
        n = int(rng.integers(1, 4000))
        points = (rng.normal(0.0, [0.002, 0.05, 1.0][trial % 3], (n, 3)) + rng.normal(0.0, 1.0, 3)).astype(
            dtype
        )
        if trial % 4 == 0:
            points = np.repeat(points[: max(n // 50, 1)], 50, axis=0)  # many points on one spot
        voxel_m = float(rng.choice([0.001, 0.005, 0.02]))
        expected = _unique_and_bincount_downsample(points, voxel_m)
        got = voxel_downsample(points, voxel_m)
        assert got.dtype == np.float64 and got.shape == expected.shape
        assert np.array_equal(got, expected), trial
