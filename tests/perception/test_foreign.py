"""DiscrepancyDetector finds what the real scene has and the twin lacks, and nothing else."""

import numpy as np
import pytest

from dualtwin.errors import ConfigError
from dualtwin.perception.foreign import (
    DiscrepancyConfig,
    DiscrepancyDetector,
    camera_to_world_matrix,
    deproject_pixels,
    voxel_downsample,
)

BOX_SIZE_M = 0.035
BOX_POS_M = (0.08, -0.06, BOX_SIZE_M / 2)  # on the sheet, in front of the robot
RGB_NOISE_LEVELS = 2.0
DEPTH_NOISE_M = 0.001


@pytest.fixture(scope="module")
def scene():
    """Noise-free renders of one twin: the robot off home (same pose in both), with and without a box."""
    from dualtwin.twin.twin import DigitalTwin

    with DigitalTwin() as twin:
        q = twin.joint_positions()
        q[0] += 0.15
        q[1] += 0.1
        twin.sync_joints(q)
        synth = twin.render("d415", segmentation=True)
        synth_half = twin.render("d415", width=320, height=240, segmentation=True, segmentation_scale=2)
        box = twin.add_object("box", [BOX_SIZE_M] * 3, BOX_POS_M, rgba=[0.8, 0.2, 0.2, 1])
        real = twin.render("d415", segmentation=True)
        q_lag = q.copy()
        q_lag[0] += np.radians(0.5)  # the real robot half a degree behind its twin
        twin.sync_joints(q_lag)
        real_lagging = twin.render("d415", segmentation=True)
        twin.remove_object(box)
        twin.sync_joints(q)
        cam = twin.model.camera("d415").id
        pose_mujoco = np.eye(4)
        pose_mujoco[:3, :3] = twin.data.cam_xmat[cam].reshape(3, 3)
        pose_mujoco[:3, 3] = twin.data.cam_xpos[cam]
        return {
            "synth": synth,
            "synth_half": synth_half,
            "real": real,
            "real_lagging": real_lagging,
            "box_geom": box.geom_id,
            "robot_geoms": twin.robot_geom_ids.copy(),
            "table_geoms": [twin.model.geom("table_top").id, twin.model.geom("sheet").id],
            "pose_mujoco": pose_mujoco,
        }


def _noisy(frame, seed=0):
    rng = np.random.default_rng(seed)
    rgb = np.clip(frame.rgb + rng.normal(0, RGB_NOISE_LEVELS, frame.rgb.shape), 0, 255).astype(np.uint8)
    depth = (frame.depth + rng.normal(0, DEPTH_NOISE_M, frame.depth.shape)).astype(np.float32)
    return rgb, depth


def _detect(scene, real_rgb, real_depth, config=None, **overrides):
    synth = scene["synth"]
    detector = DiscrepancyDetector(config or DiscrepancyConfig(camera_frame="mujoco"))
    kwargs = {
        "intrinsics": synth.intrinsics,
        "camera_pose": scene["pose_mujoco"],
        "ignore_geom_ids": scene["robot_geoms"],
    }
    kwargs.update(overrides)
    return detector.detect_with_debug(
        real_rgb, real_depth, synth.rgb, synth.depth, synth.segmentation, **kwargs
    )


def _visible_surface_centroid(scene):
    real = scene["real"]
    rows, cols = np.nonzero(real.segmentation == scene["box_geom"])
    world = camera_to_world_matrix(scene["pose_mujoco"], "mujoco")
    return deproject_pixels(cols, rows, real.depth[rows, cols], real.intrinsics, world).mean(axis=0)


@pytest.mark.parametrize("downsample", [2, 1])
def test_finds_the_one_foreign_box_with_its_mask_and_centroid(scene, downsample):
    config = DiscrepancyConfig(camera_frame="mujoco", ssim_downsample_factor=downsample)
    result = _detect(scene, *_noisy(scene["real"]), config=config)
    assert len(result.objects) == 1
    found = result.objects[0]
    truth = scene["real"].segmentation == scene["box_geom"]
    iou = (found.mask & truth).sum() / (found.mask | truth).sum()
    assert iou >= 0.8
    assert np.linalg.norm(found.centroid_m - _visible_surface_centroid(scene)) < 0.005
    # The cloud is in the world (table) frame and lies on the box.
    lo = np.array(BOX_POS_M) - BOX_SIZE_M / 2 - 0.006
    hi = np.array(BOX_POS_M) + BOX_SIZE_M / 2 + 0.006
    assert len(found.points_m) > 20
    assert np.all((found.points_m >= lo) & (found.points_m <= hi))
    assert found.pixel_count == found.mask.sum()
    x, y, w, h = found.bbox_px
    assert found.mask[y : y + h, x : x + w].sum() == found.pixel_count


def test_noise_alone_finds_nothing(scene):
    synth = scene["synth"]
    result = _detect(scene, *_noisy(synth, seed=1))
    assert result.objects == []
    assert not result.mask.any()


@pytest.mark.parametrize("gain", [1.05, 0.8])
def test_lighting_change_alone_finds_nothing(scene, gain):
    synth = scene["synth"]
    rgb, depth = _noisy(synth, seed=2)
    brighter = np.clip(rgb * gain, 0, 255).astype(np.uint8)
    assert _detect(scene, brighter, depth).objects == []


def test_depth_holes_alone_find_nothing(scene):
    rgb, depth = _noisy(scene["synth"], seed=3)
    holes = np.random.default_rng(3).random(depth.shape) < 0.05
    depth[holes] = 0.0
    depth[100:140, 200:260] = 0.0  # a larger dropout
    assert _detect(scene, rgb, depth).objects == []


def test_robot_is_never_reported(scene):
    robot = np.isin(scene["synth"].segmentation, scene["robot_geoms"])
    assert robot.sum() > 5000  # the robot is well in view
    for real in (scene["real"], scene["real_lagging"]):
        result = _detect(scene, *_noisy(real, seed=4))
        assert len(result.objects) == 1
        assert not (result.objects[0].mask & robot).any()


def test_unignored_robot_difference_is_reported(scene):
    # Without the robot in ignore_geom_ids the half-degree lag shows: the silhouette mask is what hides it.
    result = _detect(scene, *_noisy(scene["real_lagging"], seed=5), ignore_geom_ids=())
    assert len(result.objects) >= 2


def test_mujoco_and_optical_camera_frames_give_the_same_cloud(scene):
    rgb, depth = _noisy(scene["real"], seed=6)
    optical_pose = scene["pose_mujoco"] @ np.diag([1.0, -1.0, -1.0, 1.0])
    a = _detect(scene, rgb, depth).objects[0]
    b = _detect(scene, rgb, depth, config=DiscrepancyConfig(), camera_pose=optical_pose).objects[0]
    assert np.allclose(a.points_m, b.points_m) and np.allclose(a.centroid_m, b.centroid_m)


def test_deprojected_table_pixels_lie_on_the_table(scene):
    synth = scene["synth"]
    rows, cols = np.nonzero(np.isin(synth.segmentation, scene["table_geoms"]))
    world = camera_to_world_matrix(scene["pose_mujoco"], "mujoco")
    points = deproject_pixels(cols, rows, synth.depth[rows, cols], synth.intrinsics, world)
    assert np.abs(points[:, 2]).max() < 0.0015  # the sheet is 0.1 mm thick


def test_voxel_downsample_keeps_one_centroid_per_voxel():
    points = np.array([[0.001, 0.001, 0.001], [0.003, 0.003, 0.003], [0.011, 0.0, -0.004]])
    cloud = voxel_downsample(points, 0.005)
    assert len(cloud) == 2
    assert any(np.allclose(p, [0.002, 0.002, 0.002]) for p in cloud)
    assert voxel_downsample(np.empty((0, 3)), 0.005).shape == (0, 3)


@pytest.mark.parametrize(
    "field, value",
    [
        ("ssim_win_size_px", 4),
        ("rgb_ssim_threshold", 1.5),
        ("rgb_reduce", "max"),
        ("voxel_size_m", 0.0),
        ("quantisation_step_m", 0.01),
        ("grow_depth_gap_m", 0.02),
        ("ssim_downsample_factor", 3),
        ("camera_frame", "ros"),
        ("min_component_area_px", -1),
    ],
)
def test_config_rejects_bad_values(field, value):
    with pytest.raises(ConfigError, match=field):
        DiscrepancyConfig(**{field: value})


def test_a_flat_faced_box_of_the_tables_colour_is_found_whole_by_its_depth():
    # Colour SSIM is near 1 over the box's flat faces (same colour as the table, no texture) and depth
    # SSIM only marks its outline: the seed-sized depth gap is what makes its inside a candidate.
    from dualtwin.twin.twin import DigitalTwin

    with DigitalTwin() as twin:
        table_rgba = list(twin.model.geom_rgba[twin.model.geom("table_top").id])
        synth = twin.render("d415", segmentation=True, segmentation_scale=4)
        box = twin.add_object("box", [0.05, 0.05, 0.03], (-0.12, 0.16, 0.015), rgba=table_rgba)
        real = twin.render("d415", segmentation=True)
        cam = twin.model.camera("d415").id
        pose = np.eye(4)
        pose[:3, :3] = twin.data.cam_xmat[cam].reshape(3, 3)
        pose[:3, 3] = twin.data.cam_xpos[cam]
        ignore = twin.robot_geom_ids.copy()
    truth = real.segmentation == box.geom_id
    assert truth.sum() > 1500
    results = {}
    for with_depth_candidates in (True, False):
        detector = DiscrepancyDetector(
            DiscrepancyConfig(camera_frame="mujoco", seeds_are_candidates=with_depth_candidates)
        )
        found = detector.detect_with_debug(
            real.rgb,
            real.depth,
            synth.rgb,
            synth.depth,
            synth.segmentation,  # at 1/4 size: the detector scales the robot's mask up
            intrinsics=synth.intrinsics,
            camera_pose=pose,
            ignore_geom_ids=ignore,
        ).mask
        results[with_depth_candidates] = (found & truth).sum() / (found | truth).sum()
    assert results[True] >= 0.85, results
    assert results[False] < results[True] - 0.1, results  # SSIM alone leaves the faces' insides out


def test_a_twin_rendered_at_the_ssims_half_size_finds_the_same_box(scene):
    real_rgb, real_depth = _noisy(scene["real"])
    full = _detect(scene, real_rgb, real_depth).objects
    half = scene["synth_half"]
    detector = DiscrepancyDetector(DiscrepancyConfig(camera_frame="mujoco"))
    objects = detector.detect(
        real_rgb,
        real_depth,
        half.rgb,
        half.depth,
        half.segmentation,  # 160×120: a quarter of the camera's size
        intrinsics=scene["synth"].intrinsics,  # the camera's: the real depth is deprojected
        camera_pose=scene["pose_mujoco"],
        ignore_geom_ids=scene["robot_geoms"],
    )
    assert len(objects) == len(full) == 1
    truth = scene["real"].segmentation == scene["box_geom"]
    iou = (objects[0].mask & truth).sum() / (objects[0].mask | truth).sum()
    assert iou >= 0.8
    assert np.linalg.norm(objects[0].centroid_m - full[0].centroid_m) < 0.002
    with pytest.raises(ValueError, match="1/ssim_downsample_factor"):
        detector.detect(
            real_rgb,
            real_depth,
            half.rgb[:100],
            half.depth[:100],
            None,
            intrinsics=scene["synth"].intrinsics,
            camera_pose=scene["pose_mujoco"],
        )


def test_the_self_mask_widens_by_the_error_it_measures_and_no_more(scene):
    # Half a degree of lag in the base joint moves the wrist ~3 mm: the measure sees it and covers it.
    exact = _detect(scene, *_noisy(scene["real"], seed=8)).residual
    lagging = _detect(scene, *_noisy(scene["real_lagging"], seed=8)).residual
    assert exact.widening_px == 1 and exact.residual_px == 0.0
    assert 2 <= lagging.widening_px <= 8, lagging
    assert 0.001 <= lagging.residual_m <= 0.008, lagging


@pytest.mark.parametrize("path", ["half-size twin", "full-size twin, downsampled", "no downsampling"])
def test_the_colour_ssim_in_a_thread_of_its_own_gives_the_same_images_bit_for_bit(scene, path):
    real_rgb, real_depth = _noisy(scene["real_lagging"], seed=3)
    synth = scene["synth_half"] if path == "half-size twin" else scene["synth"]
    config = DiscrepancyConfig(
        camera_frame="mujoco", ssim_downsample_factor=1 if path == "no downsampling" else 2
    )
    kwargs = {
        "intrinsics": scene["synth"].intrinsics,
        "camera_pose": scene["pose_mujoco"],
        "ignore_geom_ids": scene["robot_geoms"],
    }
    if path == "half-size twin":
        kwargs["synth_full_depth_m"] = scene["synth"].depth
    results = []
    for parallel in (False, True):
        detector = DiscrepancyDetector(config, parallel=parallel)
        for _ in range(2):  # the second frame reuses the buffers (and the thread)
            result = detector.detect_with_debug(
                real_rgb, real_depth, synth.rgb, synth.depth, synth.segmentation, **kwargs
            )
        detector.close()
        detector.close()  # twice is safe
        results.append(result)
    alone, threaded = results
    for field in ("rgb_ssim", "depth_ssim", "fused_ssim", "candidate_mask", "ignored_mask", "mask"):
        np.testing.assert_array_equal(getattr(threaded, field), getattr(alone, field), err_msg=field)
    assert len(threaded.objects) == len(alone.objects) >= 1
    for a, b in zip(alone.objects, threaded.objects, strict=True):
        np.testing.assert_array_equal(a.points_m, b.points_m)
