"""FramePipeline with a second D415: each camera against DT2's render from its own pose, the clouds fused
one per object, so an object the gripper hides from one camera is still there; one camera unchanged."""

from pathlib import Path

import numpy as np
import pytest

from dualtwin.camera.scene_cameras import simulated_d415_configs
from dualtwin.camera.simulated import SimulatedD415
from dualtwin.errors import ConfigError
from dualtwin.perception.live_loop import FramePipeline, PerceptionOptions
from dualtwin.robot.simulated import SimulatedUR3
from dualtwin.sim.world import PhysicalWorld
from dualtwin.twin.scene_file import load_scene_file

SCENE = load_scene_file(Path(__file__).parents[2] / "examples" / "scenes" / "two_cameras.toml")
BEHIND_THE_GRIPPER = 0  # the scene's first object: hidden from the first D415 by the gripper


@pytest.fixture(scope="module")
def camera_frames():
    """One frame of each D415, the robot at home; and its joints."""
    world = PhysicalWorld(SCENE)
    configs = simulated_d415_configs(SCENE)
    with SimulatedUR3(world=world) as robot:
        cameras = [SimulatedD415(world, c) for c in configs]
        try:
            for camera in cameras:
                camera.connect()
            yield {c.config.camera: c.read() for c in cameras}, robot.read_joints()
        finally:
            for camera in cameras:
                camera.close()


def _near(objects, centre_m, within_m=0.03):
    return [o for o in objects if np.linalg.norm(np.asarray(o.centroid_m)[:2] - centre_m[:2]) < within_m]


def test_two_cameras_give_one_cloud_per_object_and_what_one_misses_the_other_sees(camera_frames):
    frames, joints = camera_frames
    first, side = simulated_d415_configs(SCENE)
    two = FramePipeline(PerceptionOptions(camera=first, extra_cameras=(side,)), SCENE)
    one = FramePipeline(PerceptionOptions(camera=first), SCENE)
    try:
        fused, due = two.process_frames(frames, joints.position_rad, joints.gripper, 0.0)
        alone, _ = one.process_frames({"d415": frames["d415"]}, joints.position_rad, joints.gripper, 0.0)
    finally:
        two.close()
        one.close()
    objects = [np.asarray(o.pos_m) for o in SCENE.objects]
    # Every object once: three clouds, each near one object, the one behind the gripper included.
    assert len(fused) == 3 and [len(_near(fused, centre)) for centre in objects] == [1, 1, 1]
    assert [o.object_id for o in fused] == [0, 1, 2]
    assert due is not None and len(due) == 3  # the first frame's clouds go on
    (hidden,) = _near(fused, objects[BEHIND_THE_GRIPPER])
    assert "d415_side" in hidden.cameras
    # The first camera alone misses it (or keeps only a sliver beside the gripper).
    seen_alone = _near(alone, objects[BEHIND_THE_GRIPPER])
    assert not seen_alone or len(seen_alone[0].points_m) < 0.5 * len(hidden.points_m)
    assert set(two.camera_pipeline_s) == {"d415", "d415_side"}
    assert two.camera_objects["d415_side"] >= 2


def test_one_camera_through_process_frames_is_process(camera_frames):
    frames, joints = camera_frames
    a = FramePipeline(PerceptionOptions(), SCENE)
    b = FramePipeline(PerceptionOptions(), SCENE)
    try:
        via_frames, _ = a.process_frames({"d415": frames["d415"]}, joints.position_rad, joints.gripper, 0.0)
        direct, _ = b.process(frames["d415"], joints.position_rad, joints.gripper, 0.0)
    finally:
        a.close()
        b.close()
    assert len(via_frames) == len(direct)
    for x, y in zip(via_frames, direct, strict=True):
        np.testing.assert_array_equal(x.points_m, y.points_m)


def test_the_same_camera_twice_is_refused():
    first, _ = simulated_d415_configs(SCENE)
    with pytest.raises(ConfigError, match="distinct scene cameras"):
        PerceptionOptions(camera=first, extra_cameras=(first,))


def test_warmed_up_the_first_frame_makes_no_renderer_and_finds_what_a_cold_pipeline_does(
    camera_frames, monkeypatch
):
    import dualtwin.twin.render as render

    frames, joints = camera_frames
    first, side = simulated_d415_configs(SCENE)
    options = PerceptionOptions(camera=first, extra_cameras=(side,))
    warm, cold = FramePipeline(options, SCENE), FramePipeline(options, SCENE)
    made = []
    original = render.SceneRenderer.__init__

    def counted(self, *args, **kwargs):
        made.append(args[1:3])  # (width, height)
        original(self, *args, **kwargs)

    monkeypatch.setattr(render.SceneRenderer, "__init__", counted)
    try:
        warm.warm_up({name: frame.intrinsics for name, frame in frames.items()})
        # Each camera's DT2 view (half size, the SSIM's) and its whole-size segmentation window.
        assert sorted(made) == [(320, 240), (320, 240), (640, 480), (640, 480)]
        del made[:]
        found, _ = warm.process_frames(frames, joints.position_rad, joints.gripper, 0.0)
        assert made == [] and warm.views_rendered == 2  # the frame's own renders, no new renderer
        expected, _ = cold.process_frames(frames, joints.position_rad, joints.gripper, 0.0)
        assert len(made) == 4  # the cold one makes them in its first frame
        assert [o.object_id for o in found] == [o.object_id for o in expected]
        for a, b in zip(found, expected, strict=True):
            np.testing.assert_array_equal(a.points_m, b.points_m)
    finally:
        warm.close()
        cold.close()
