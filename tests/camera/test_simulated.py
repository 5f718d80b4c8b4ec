"""SimulatedD415 on a PhysicalWorld: the D415 noise model, repeatable, registered to the twin."""

import dataclasses

import numpy as np
import pytest

from dualtwin.camera import RgbdSource, SimulatedD415, SimulatedD415Config
from dualtwin.camera.simulated import edge_mask
from dualtwin.camera.source import project_points
from dualtwin.errors import ConfigError, DeviceError
from dualtwin.sim.world import PhysicalWorld
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.scene_objects import SceneObject
from dualtwin.twin.twin import DigitalTwin

NOISE_FRAMES = 10


@pytest.fixture(scope="module")
def world():
    return PhysicalWorld()


@pytest.fixture(scope="module")
def camera(world):
    with SimulatedD415(world) as camera:
        yield camera


@pytest.fixture(scope="module")
def twin_view():
    with DigitalTwin() as twin:
        yield twin.render("d415")


@pytest.fixture(scope="module")
def frames(camera):
    return [camera.read() for _ in range(NOISE_FRAMES)]


@pytest.fixture(scope="module")
def truth(camera, frames):
    return camera.ground_truth_view()


def _robot_geoms(model):
    root = model.body("base_link").id
    geoms = []
    for g in range(model.ngeom):
        body = model.geom_bodyid[g]
        while body > 0 and body != root:
            body = model.body_parentid[body]
        if body == root:
            geoms.append(g)
    return np.array(geoms)


def _table_mask(world, truth):
    return truth.segmentation == world.model.geom("table_top").id


def test_frame_has_d415_shapes_and_dtypes(frames):
    frame = frames[0]
    assert frame.rgb.shape == (480, 640, 3) and frame.rgb.dtype == np.uint8
    assert frame.depth_m.shape == (480, 640) and frame.depth_m.dtype == np.float32
    assert [f.frame_id for f in frames] == list(range(NOISE_FRAMES))
    assert frame.timestamp_s == 0.0
    assert 0.9 < frame.valid.mean() < 1.0


def test_simulated_camera_is_an_rgbd_source(camera):
    assert isinstance(camera, RgbdSource)


def test_intrinsics_equal_the_twin_camera(camera, frames, twin_view):
    assert camera.intrinsics == twin_view.intrinsics
    assert frames[0].intrinsics == twin_view.intrinsics


def test_camera_pose_is_the_optical_frame_of_the_scene_camera(camera, world):
    pose = camera.camera_pose
    np.testing.assert_allclose(pose.position, (0.50, 0.28, 0.58))
    look_at = np.array((-0.04, 0.0, 0.0))
    forward = (look_at - pose.position) / np.linalg.norm(look_at - pose.position)
    np.testing.assert_allclose(pose.rotation[:, 2], forward, atol=1e-9)  # optical z looks at the target
    assert pose.rotation[2, 1] < 0  # optical y points down in the image, so roughly down in the world


def test_depth_noise_matches_the_stereo_model(world, camera, frames, truth):
    # Per-pixel spread over frames of the same still world (each frame has its own noise seed).
    depth = np.stack([f.depth_m for f in frames]).astype(np.float64)
    table = _table_mask(world, truth) & np.all(depth > 0, axis=0)
    z = truth.depth_m[table].astype(np.float64)
    measured_var = depth[:, table].var(axis=0, ddof=1)
    config = camera.config
    model_var = config.depth_noise_rms_m(z, camera.intrinsics.fx) ** 2 + config.depth_unit_m**2 / 12
    # Check the Z² law at a near and a far band of the table, not just on average.
    for low, high in ((0.55, 0.75), (0.95, 1.3)):
        band = (z >= low) & (z < high)
        assert band.sum() > 5000
        ratio = np.sqrt(measured_var[band].mean() / model_var[band].mean())
        assert 0.7 < ratio < 1.3, (low, high, ratio)
    near = config.depth_noise_rms_m(0.8, camera.intrinsics.fx)
    assert 1.2e-3 < near < 1.6e-3  # ≈ 1.4 mm at 0.8 m with fx ≈ 659 px


def test_depth_has_no_bias_on_the_table(world, frames, truth):
    table = _table_mask(world, truth) & frames[0].valid
    error = frames[0].depth_m[table].astype(np.float64) - truth.depth_m[table]
    assert abs(error.mean()) < 1e-4


def test_pixels_at_depth_jumps_are_invalid(world, frames, truth):
    jumps = edge_mask(truth.depth_m, 0.05, 1)  # both sides of every step larger than 5 cm
    silhouette = jumps & np.isin(truth.segmentation, _robot_geoms(world.model))
    assert silhouette.sum() > 300  # the arm stands in front of the table and floor
    for frame in frames[:3]:
        assert not frame.valid[jumps].any()
    # Away from the edges the table keeps its depth.
    table = _table_mask(world, truth) & ~edge_mask(truth.depth_m, 0.02, 3)
    assert frames[0].valid[table].mean() > 0.999


def test_edge_band_widens_the_invalid_region(world):
    with (
        SimulatedD415(world, SimulatedD415Config(edge_band_px=1)) as thin,
        SimulatedD415(world, SimulatedD415Config(edge_band_px=3)) as wide,
    ):
        invalid_thin = (~thin.read().valid).sum()
        invalid_wide = (~wide.read().valid).sum()
    assert invalid_wide > 2 * invalid_thin


def test_depth_beyond_range_is_invalid(world, truth):
    config = SimulatedD415Config(min_range_m=0.8, max_range_m=1.2, edge_band_px=0)
    with SimulatedD415(world, config) as camera:
        frame = camera.read()
    measured = frame.depth_m[frame.valid]
    assert measured.min() >= 0.8 and measured.max() <= 1.2
    # Well outside the range (many σ) the camera reports nothing.
    assert not frame.valid[(truth.depth_m < 0.78) | (truth.depth_m > 1.25)].any()
    assert frame.valid[(truth.depth_m > 0.85) & (truth.depth_m < 1.15)].mean() > 0.999


def test_same_seed_repeats_and_another_seed_differs(world, frames):
    with SimulatedD415(world) as same, SimulatedD415(world, SimulatedD415Config(seed=7)) as other:
        repeated = [same.read() for _ in range(2)]
        different = other.read()
    for a, b in zip(frames[:2], repeated, strict=True):
        np.testing.assert_array_equal(a.depth_m, b.depth_m)
        np.testing.assert_array_equal(a.rgb, b.rgb)
    assert not np.array_equal(frames[0].depth_m, frames[1].depth_m)  # a new noise draw per frame
    assert not np.array_equal(frames[0].depth_m, different.depth_m)


def test_colour_differs_slightly_from_the_twin_render(frames, truth, twin_view):
    np.testing.assert_array_equal(truth.rgb, twin_view.rgb)  # same world appearance before the camera model
    difference = np.abs(frames[0].rgb.astype(int) - twin_view.rgb.astype(int))
    assert 2.0 < difference.mean() < 12.0
    assert np.percentile(difference, 99) < 30


def test_deprojected_table_pixel_lands_on_the_table_plane(world, frames, truth):
    frame = frames[0]
    table = _table_mask(world, truth) & frame.valid
    v, u = np.argwhere(table)[len(np.argwhere(table)) // 2]
    point = frame.deproject(u, v)
    sigma = 1.4e-3 * (frame.depth_m[v, u] / 0.8) ** 2
    # 4σ of depth noise plus the half-pixel principal-point offset of MuJoCo's intrinsics (≤ 0.7 mm).
    assert abs(point[2]) < 4 * sigma + 0.7e-3
    vs, us = np.nonzero(table)
    points = frame.deproject(us, vs)
    assert abs(np.mean(points[:, 2])) < 1e-3
    assert np.all((np.abs(points[:, 0]) < 0.46) & (np.abs(points[:, 1]) < 0.36))  # inside the table top
    assert frame.point_cloud().shape == (frame.valid.sum(), 3)


def test_camera_sees_the_objects_of_the_physical_world(truth):
    box = SceneObject(shape="box", size_m=(0.06,) * 3, pos_m=(0.15, -0.15, 0.03), rgba=(0.9, 0.1, 0.1, 1))
    world = PhysicalWorld(SceneConfig(objects=(box,)))
    with SimulatedD415(world) as camera:
        view = camera.ground_truth_view()
        frame = camera.read()
    seen = view.segmentation == world.objects[0].geom_id
    assert seen.sum() > 500
    assert np.median(frame.depth_m[seen & frame.valid]) < np.median(truth.depth_m[seen])  # the bare table's


def test_ground_truth_view_is_noise_free_with_segmentation(world, camera, truth):
    assert truth.segmentation.shape == (480, 640) and truth.segmentation.dtype == np.int32
    assert (truth.depth_m > 0).all()  # the floor is everywhere behind the table
    table = _table_mask(world, truth)
    vs, us = np.nonzero(table)
    z = truth.camera_pose.apply(
        np.stack(
            [
                (us - 319.5) * truth.depth_m[vs, us] / camera.intrinsics.fx,
                (vs - 239.5) * truth.depth_m[vs, us] / camera.intrinsics.fy,
                truth.depth_m[vs, us],
            ],
            -1,
        )
    )[:, 2]
    assert np.abs(z).max() < 1e-5  # exact to float precision at MuJoCo's pixel centres


def test_an_unconnected_camera_says_to_connect(world):
    with pytest.raises(DeviceError, match="not connected"):
        _ = SimulatedD415(world).intrinsics
    with pytest.raises(DeviceError, match="not connected"):
        SimulatedD415(world).read()


def test_unknown_camera_name_is_refused(world):
    with pytest.raises(ConfigError, match="'nope' is not in the physical world"):
        SimulatedD415(world, SimulatedD415Config(camera="nope")).connect()


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("seed", -1),
        ("subpixel_px", -0.1),
        ("baseline_m", 0.0),
        ("max_range_m", 0.1),
        ("depth_unit_m", 0.5),
        ("edge_band_px", 1.5),
        ("colour_gain", (1.0, 1.0)),
        ("colour_gamma", float("nan")),
    ],
)
def test_config_rejects_invalid_values(field, value):
    with pytest.raises(ConfigError, match=field):
        dataclasses.replace(SimulatedD415Config(), **{field: value})


def test_the_d415_sees_the_central_40_by_30_cm_of_the_table_top(camera):
    # The scene-file contract: objects anywhere in the middle 40 × 30 cm of the table are in view.
    k = camera.intrinsics
    world_to_optical = np.linalg.inv(camera.camera_pose.matrix())
    xs, ys = np.meshgrid(np.linspace(-0.20, 0.20, 9), np.linspace(-0.15, 0.15, 7))
    table = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size), np.ones(xs.size)], axis=1)
    optical = (table @ world_to_optical.T)[:, :3]
    assert np.all(optical[:, 2] > 0.16)  # in front of the camera, beyond the D415's minimum range
    u, v = project_points(k, optical).T
    assert np.all((u >= 0) & (u <= k.width - 1) & (v >= 0) & (v <= k.height - 1)), (
        u.min(),
        u.max(),
        v.min(),
        v.max(),
    )
