"""The base fit's rendered surface (perception/calibration_base.py `_surface`), computed only around the
robot's mask: the same points, normals and good pixels as over the whole image."""

import numpy as np
import pytest

from dualtwin.camera.source import CameraIntrinsics
from dualtwin.perception.calibration_base import _surface
from dualtwin.spatial import Pose, quat_from_euler_xyz

INTRINSICS = CameraIntrinsics(width=64, height=48, fx=300.0, fy=305.0, cx=31.5, cy=23.5)
CAMERA = Pose(np.array([0.4, -0.3, 0.6]), quat_from_euler_xyz(np.radians([-150.0, 5.0, 30.0])))


def _depth(rng) -> np.ndarray:
    """A smooth surface 0.5–0.7 m away with a step (an edge the good mask must leave out)."""
    v, u = np.mgrid[0:48, 0:64]
    depth = 0.6 + 0.05 * np.sin(u / 9.0) * np.cos(v / 7.0) + 1e-4 * rng.standard_normal((48, 64))
    depth[:, 40:] += 0.08
    return depth


def _mask(kind: str) -> np.ndarray:
    mask = np.zeros((48, 64), bool)
    if kind == "middle":
        mask[10:30, 20:50] = True
        mask[15, 25] = False  # a hole: its neighbours are not good
    elif kind == "at the corner":
        mask[:12, 50:] = True  # touches the image's top and right edges
    elif kind == "one pixel":
        mask[20, 20] = True
    elif kind == "whole image":
        mask[:] = True
    return mask


@pytest.mark.parametrize("kind", ["middle", "at the corner", "one pixel", "whole image", "empty"])
def test_the_surface_around_the_mask_is_the_whole_images_at_every_good_pixel(kind):
    depth, mask = _depth(np.random.default_rng(1)), _mask(kind)
    points, normals, good = _surface(depth, mask, INTRINSICS, CAMERA)
    every_points, every_normals, every_good = _surface(depth, np.ones_like(mask), INTRINSICS, CAMERA)
    # Good: good over the whole image, and the pixel and its four neighbours in the mask.
    expected = np.zeros_like(mask)
    expected[1:-1, 1:-1] = (
        mask[1:-1, 1:-1] & mask[1:-1, 2:] & mask[1:-1, :-2] & mask[2:, 1:-1] & mask[:-2, 1:-1]
    )
    expected &= every_good
    np.testing.assert_array_equal(good, expected)
    assert kind in ("one pixel", "empty") or good.sum() > 20
    assert not good[:, 39:41].any()  # the step is an edge
    np.testing.assert_array_equal(points[good], every_points[good])
    np.testing.assert_array_equal(normals[good], every_normals[good])
    # Unit normals that face the camera.
    np.testing.assert_allclose(np.linalg.norm(normals[good], axis=1), 1.0)
    assert np.all(np.einsum("ij,ij->i", normals[good], CAMERA.position - points[good]) > 0)
