"""Something nearer than the D415's minimum range is reported as a blind spot, not as an object."""

import numpy as np
import pytest

from dualtwin.errors import ConfigError
from dualtwin.perception.blind_spots import BlindSpotConfig, find_blind_spots


def _camera_ray_point(scene, distance_m: float) -> tuple[float, float, float]:
    cam = next(c for c in scene.cameras if c.name == "d415")
    origin, target = np.asarray(cam.pos_m), np.asarray(cam.look_at_m)
    direction = (target - origin) / np.linalg.norm(target - origin)
    return tuple(float(v) for v in origin + distance_m * direction)


@pytest.mark.parametrize("distance_m", [0.1, 0.5])
def test_a_box_too_near_the_camera_is_a_blind_spot_and_one_in_range_an_object(distance_m):
    from dualtwin.camera.simulated import SimulatedD415
    from dualtwin.perception.foreign import DiscrepancyConfig, DiscrepancyDetector
    from dualtwin.perception.twin_view import detect_against_twin
    from dualtwin.robot.simulated import SimulatedUR3
    from dualtwin.sim.world import PhysicalWorld
    from dualtwin.twin.scene_config import SceneConfig
    from dualtwin.twin.scene_objects import SceneObject
    from dualtwin.twin.twin import DigitalTwin

    scene = SceneConfig()
    near = SceneObject(shape="box", size_m=(0.03, 0.03, 0.03), pos_m=_camera_ray_point(scene, distance_m))
    scene = SceneConfig(objects=(near,))
    world = PhysicalWorld(scene)
    with SimulatedUR3(world=world) as robot, SimulatedD415(world) as camera, DigitalTwin(name="DT2") as dt2:
        frame = camera.read()
        joints = robot.read_joints()
        dt2.sync_joints(joints.position_rad, gripper=joints.gripper)
        detector = DiscrepancyDetector(DiscrepancyConfig())
        found = detect_against_twin(detector, frame, dt2, dt2.robot_geom_ids)
        truth = camera.ground_truth_view().segmentation == world.objects[0].geom_id
    if distance_m < camera.config.min_range_m:
        assert found == []  # no depth, no cloud
        (spot,) = detector.last_blind_spots
        assert spot.max_depth_m == pytest.approx(0.16)
        x, y, w, h = spot.bbox_px
        spot_mask = np.zeros_like(truth)
        spot_mask[y : y + h, x : x + w] = True
        assert (spot_mask & truth).sum() >= 0.8 * truth.sum()
    else:
        assert len(found) == 1 and detector.last_blind_spots == []


def test_holes_of_the_tables_colour_are_no_blind_spot():
    valid = np.ones((480, 640), bool)
    valid[100:200, 100:200] = False  # a dropout
    valid[300, :] = False  # a silhouette's thin band
    same_colour = np.ones((480, 640), np.float32)
    different = same_colour.copy()
    different[300:302, :] = 0.0
    config = BlindSpotConfig()
    depth = np.full((480, 640), 0.8, np.float32)
    none = np.zeros((480, 640), bool)
    assert find_blind_spots(valid, same_colour, depth, none, 0.6, config) == []
    assert find_blind_spots(valid, different, depth, none, 0.6, config) == []  # thin: opened away
    different[100:200, 100:200] = 0.0
    (spot,) = find_blind_spots(valid, different, depth, none, 0.6, config)
    assert spot.bbox_px == (100, 100, 100, 100) and spot.pixel_count == 10_000
    hidden = np.zeros((480, 640), bool)
    hidden[100:200, 100:200] = True  # behind the robot's self-mask it is not the camera's blind spot
    assert find_blind_spots(valid, different, depth, hidden, 0.6, config) == []


def test_config_rejects_bad_values():
    with pytest.raises(ConfigError, match="min_range_m"):
        BlindSpotConfig(min_range_m=-1.0)
    with pytest.raises(ConfigError, match="opening_px"):
        BlindSpotConfig(opening_px=4)


def _spots_over_the_whole_frame(real_valid, rgb_ssim, synth_depth_m, hidden_mask, threshold, c):
    """find_blind_spots as it was: the components labelled over the whole frame (the reference)."""
    import cv2

    suspect = ~real_valid & (synth_depth_m > c.min_range_m) & ~hidden_mask
    kernel = np.ones((c.opening_px, c.opening_px), np.uint8)
    opened = cv2.dilate(cv2.erode(suspect.view(np.uint8), kernel), kernel)
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(opened, connectivity=8, ltype=cv2.CV_32S)
    differing = np.bincount(labels[rgb_ssim < threshold], minlength=n)
    return sorted(
        (
            (tuple(int(v) for v in stats[i, :4]), int(stats[i, 4]), tuple(centroids[i]))
            for i in range(1, n)
            if stats[i, 4] >= c.min_area_px and differing[i] >= max(1.0, c.min_differing * stats[i, 4])
        ),
        key=lambda spot: -spot[1],
    )


def test_spots_labelled_in_their_bounding_box_are_those_of_the_whole_frame():
    rng = np.random.default_rng(3)
    c = BlindSpotConfig()
    found = 0
    for _ in range(40):
        h, w = 480, 640
        real_valid = np.ones((h, w), bool)
        for _ in range(int(rng.integers(0, 5))):  # holes of every size, some touching the border
            x, y = int(rng.integers(-20, w)), int(rng.integers(-20, h))
            real_valid[
                max(y, 0) : y + int(rng.integers(3, 90)), max(x, 0) : x + int(rng.integers(3, 120))
            ] = False
        real_valid &= rng.random((h, w)) > 0.002  # speckle
        rgb_ssim = rng.random((h, w)).astype(np.float32)
        synth_depth = np.where(rng.random((h, w)) > 0.01, 0.6, 0.1).astype(np.float32)
        hidden = np.zeros((h, w), bool)
        hidden[: int(rng.integers(0, 100)), : int(rng.integers(0, 200))] = True
        spots = find_blind_spots(real_valid, rgb_ssim, synth_depth, hidden, 0.3, c)
        expected = _spots_over_the_whole_frame(real_valid, rgb_ssim, synth_depth, hidden, 0.3, c)
        assert [(s.bbox_px, s.pixel_count) for s in spots] == [(b, n) for b, n, _ in expected]
        for spot, (_, _, centre) in zip(spots, expected, strict=True):
            assert spot.centre_px == pytest.approx(centre, abs=1e-9)
        found += len(spots)
    assert found >= 20
