"""The scene config and the spiral sheet."""

import numpy as np
import pytest

from dualtwin.config import from_dict
from dualtwin.errors import ConfigError
from dualtwin.twin.scene import build_scene
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.spiral import SpiralConfig, distance_to_spiral, printed_sheet_image, spiral_points


def test_spiral_points_lie_on_the_centre_line_and_are_evenly_spaced():
    spiral = SpiralConfig(turns=3, pitch_m=0.02, start_radius_m=0.005, path_width_m=0.006)
    pts = spiral_points(spiral, spacing_m=0.001)
    assert np.max(distance_to_spiral(spiral, pts)) < 2e-4
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert np.allclose(steps, 0.001, atol=1e-4)
    assert np.isclose(np.linalg.norm(pts[-1]), spiral.outer_radius_m, atol=1e-3)


def test_printed_path_has_the_configured_width():
    for width in (0.004, 0.01):
        spiral = SpiralConfig(turns=3, pitch_m=0.02, path_width_m=width)
        image = printed_sheet_image(spiral, (0.297, 0.21), pixels_per_m=4000)
        row = image[image.shape[0] // 2, :, 0].astype(float)  # through the centre, along x
        dark = row < 128
        # The outermost crossing on the +x side: a run of dark pixels as wide as the path.
        runs, count = [], 0
        for is_dark in dark:
            if is_dark:
                count += 1
            elif count:
                runs.append(count)
                count = 0
        assert runs, "no ink found"
        assert abs(np.median(runs) / 4000 - width) < 0.0006


def _every_pixel_sheet(spiral: SpiralConfig, size_m, pixels_per_m: float) -> np.ndarray:
    """The sheet with the ink of every pixel computed (printed_sheet_image computes only near the path)."""
    x = (np.arange(round(size_m[0] * pixels_per_m)) + 0.5) / pixels_per_m - size_m[0] / 2
    y = size_m[1] / 2 - (np.arange(round(size_m[1] * pixels_per_m)) + 0.5) / pixels_per_m
    xx, yy = np.meshgrid(x, y)
    d = distance_to_spiral(spiral, np.stack([xx, yy], axis=-1))
    ink = np.clip((spiral.path_width_m / 2 - d) * pixels_per_m + 0.5, 0.0, 1.0)[..., None]
    return (np.array([245, 244, 238.0]) * (1 - ink) + np.array([25, 30, 45.0]) * ink).astype(np.uint8)


@pytest.mark.parametrize(
    ("spiral", "size_m", "pixels_per_m"),
    [
        (SpiralConfig(), (0.297, 0.21), 3500.0),  # the default sheet
        (SpiralConfig(turns=3, pitch_m=0.02, path_width_m=0.01), (0.297, 0.21), 900.0),
        (SpiralConfig(turns=6, pitch_m=0.02, path_width_m=0.01), (0.2, 0.15), 700.0),  # larger than the sheet
        (SpiralConfig(turns=1, pitch_m=0.003, path_width_m=0.001), (0.0301, 0.0297), 2000.0),  # odd pixels
    ],
)
def test_the_sheet_is_the_same_as_with_every_pixel_computed(spiral, size_m, pixels_per_m):
    assert np.array_equal(
        printed_sheet_image(spiral, size_m, pixels_per_m), _every_pixel_sheet(spiral, size_m, pixels_per_m)
    )


def test_scene_config_from_dict_overrides_nested_fields_and_rejects_typos():
    config = from_dict(
        SceneConfig, {"sheet": {"spiral": {"path_width_m": 0.008}}, "table": {"height_m": 0.8}}
    )
    assert config.sheet.spiral.path_width_m == 0.008
    assert config.table.height_m == 0.8
    with pytest.raises(ConfigError, match="unknown key.*path_widht_m"):
        from_dict(SceneConfig, {"sheet": {"spiral": {"path_widht_m": 0.008}}})
    with pytest.raises(ConfigError, match="does not fit"):
        from_dict(SceneConfig, {"sheet": {"spiral": {"turns": 8, "pitch_m": 0.03}}})
    with pytest.raises(ConfigError, match="expected a number"):
        from_dict(SceneConfig, {"timestep_s": "fast"})


def test_scene_has_the_d415_at_vga_and_the_table_top_at_zero():
    model = build_scene()
    cam = model.camera("d415")
    assert np.isclose(model.cam_fovy[cam.id], 40.0)
    assert list(model.cam_resolution[cam.id]) == [640, 480]
    top = model.geom("table_top")
    assert np.isclose(model.geom_pos[top.id][2] + model.geom_size[top.id][2], 0.0)


def test_fixed_length_tuples_are_converted_element_by_element():
    config = from_dict(SceneConfig, {"table": {"size_m": [1, 0.8]}, "robot": {"base_pos_m": [-0.3, 0.1, 0]}})
    assert config.table.size_m == (1.0, 0.8) and config.robot.base_pos_m == (-0.3, 0.1, 0.0)
    with pytest.raises(ConfigError, match="expected 2 values"):
        from_dict(SceneConfig, {"table": {"size_m": [1, 0.8, 0.1]}})
