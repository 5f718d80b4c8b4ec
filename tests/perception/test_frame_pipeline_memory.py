"""Live perception keeps an obstacle the robot hides (issue 13 §1): FramePipeline, the path the perception
process and the lock-step demo run, sends a box's cloud, does not retract it while the arm stands between
the camera and the box, and retracts it only once the camera sees that place empty."""

from types import SimpleNamespace

import numpy as np

from dualtwin.camera.source import optical_pose_from_mujoco_camera
from dualtwin.perception.cloud_updates import CloudUpdateConfig
from dualtwin.perception.live_loop import FramePipeline, PerceptionOptions
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.twin import DigitalTwin

BOX_POS = np.array([-0.2, -0.1, 0.02])  # behind the gripper at home, as the D415 sees it
PERIOD_S = 0.0625


def _frame(real: DigitalTwin):
    """A noise-free frame of the real world's D415 (its optical pose, as a camera reports it)."""
    cam = real.model.camera("d415").id
    render = real.render("d415")
    pose = optical_pose_from_mujoco_camera(
        real.data.cam_xpos[cam].copy(), real.data.cam_xmat[cam].reshape(3, 3)
    )
    return SimpleNamespace(
        rgb=render.rgb, depth_m=render.depth, intrinsics=render.intrinsics, camera_pose=pose
    )


def test_a_box_the_arm_hides_stays_sent_until_the_camera_sees_its_place_empty():
    vanish = CloudUpdateConfig().vanish_frames
    pipeline = FramePipeline(PerceptionOptions(), SceneConfig())
    clock = iter(PERIOD_S * np.arange(100))
    with DigitalTwin(name="real") as real:
        box = real.add_object("box", (0.03, 0.03, 0.04), BOX_POS, rgba=[0.8, 0.2, 0.2, 1])
        home = real.joint_positions()
        aside = home.copy()
        aside[0] += 0.5

        def step(q):
            real.sync_joints(q)
            return pipeline.process(_frame(real), q, 0.0, next(clock))

        try:
            found, due = step(aside)
            assert len(found) == 1 and due is not None and len(due) == 1
            assert np.linalg.norm(due[0].mean(axis=0)[:2] - BOX_POS[:2]) < 0.03
            for _ in range(vanish + 2):  # the arm hides it wholly: the detector finds nothing
                found, due = step(home)
                assert found == [] and due is None  # still an obstacle: nothing retracted
            real.remove_object(box)
            for _ in range(vanish + 2):  # gone, but still hidden: perception cannot know
                found, due = step(home)
                assert found == [] and due is None
            sent = [step(aside)[1] for _ in range(vanish)]  # the camera sees the table there
            assert sent[:-1] == [None] * (vanish - 1) and sent[-1] == []  # retracted, once confirmed
        finally:
            pipeline.close()


def test_without_the_memory_the_hidden_box_would_be_retracted():
    """The test above can fail: with the memory emptied each frame, hiding the box retracts it."""
    vanish = CloudUpdateConfig().vanish_frames
    pipeline = FramePipeline(PerceptionOptions(), SceneConfig())
    clock = iter(PERIOD_S * np.arange(100))
    with DigitalTwin(name="real") as real:
        real.add_object("box", (0.03, 0.03, 0.04), BOX_POS, rgba=[0.8, 0.2, 0.2, 1])
        home = real.joint_positions()
        aside = home.copy()
        aside[0] += 0.5
        try:
            real.sync_joints(aside)
            assert len(pipeline.process(_frame(real), aside, 0.0, next(clock))[1]) == 1
            real.sync_joints(home)
            sent = []
            for _ in range(vanish):
                pipeline.memory = type(pipeline.memory)()  # forget every frame
                sent.append(pipeline.process(_frame(real), home, 0.0, next(clock))[1])
            assert sent[-1] == []
        finally:
            pipeline.close()
