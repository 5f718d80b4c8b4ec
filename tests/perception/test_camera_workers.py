"""Each camera's DT2 render and detector in a thread of its own (perception/camera_workers.py), and DT2's
first render ahead of a frame (FramePipeline.prerender): the same images and results, bit for bit, as
DT2's own renderers one camera after the other."""

import threading
from pathlib import Path

import numpy as np
import pytest

from dualtwin.camera.scene_cameras import simulated_d415_configs
from dualtwin.camera.simulated import SimulatedD415
from dualtwin.errors import ConfigError, DeviceError
from dualtwin.perception.camera_workers import CameraWorkers
from dualtwin.perception.foreign import DiscrepancyDetector
from dualtwin.perception.live_loop import FramePipeline, PerceptionOptions
from dualtwin.perception.twin_view import TwinViewRenderers, render_twin_view
from dualtwin.robot.simulated import SimulatedUR3
from dualtwin.sim.world import PhysicalWorld
from dualtwin.twin.render import camera_intrinsics
from dualtwin.twin.scene_file import load_scene_file
from dualtwin.twin.twin import DigitalTwin

SCENE = load_scene_file(Path(__file__).parents[2] / "examples" / "scenes" / "two_cameras.toml")
FRAMES = 4


@pytest.fixture(scope="module")
def moving_frames():
    """FRAMES frames of both D415s with the robot moving between them, and the joints at each."""
    world = PhysicalWorld(SCENE)
    with SimulatedUR3(world=world) as robot:
        home = robot.read_joints().position_rad.copy()
        cameras = [SimulatedD415(world, c) for c in simulated_d415_configs(SCENE)]
        try:
            for camera in cameras:
                camera.connect()
            out = []
            for k in range(FRAMES):
                robot.servo(home + 0.1 * np.sin(k) * np.eye(6)[0] + 0.05 * k * np.eye(6)[1], 1 / 30)
                out.append(({c.config.camera: c.read() for c in cameras}, robot.read_joints()))
            yield out
        finally:
            for camera in cameras:
                camera.close()


def _views_equal(a, b):
    for field in ("rgb", "depth", "segmentation", "full_depth"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)


def test_renderers_in_a_thread_of_their_own_render_dt2s_images_bit_for_bit(moving_frames):
    detector = DiscrepancyDetector()
    with DigitalTwin(SCENE, name="DT2") as dt2:
        workers = CameraWorkers(dt2, ["d415", "d415_side"])
        try:
            for frames, joints in moving_frames:
                dt2.sync_joints(joints.position_rad, gripper=joints.gripper)
                futures = {
                    name: workers.submit(name, render_twin_view, detector, frame, dt2, name)
                    for name, frame in frames.items()
                }
                threaded = {name: future.result() for name, future in futures.items()}
                for name, frame in frames.items():
                    _views_equal(threaded[name], render_twin_view(detector, frame, dt2, name))
        finally:
            workers.close()
            workers.close()  # twice is safe


def test_renderers_refuse_a_second_thread_and_an_unsynced_state():
    with DigitalTwin(SCENE, name="DT2") as dt2:
        renderers = TwinViewRenderers(dt2)
        with pytest.raises(DeviceError, match="sync"):
            renderers.render("d415", width=64, height=48)
        renderers.sync()
        renderers.render("d415", width=64, height=48)
        errors = []

        def other_thread():
            try:
                renderers.render("d415", width=64, height=48)
            except DeviceError as exc:
                errors.append(exc)

        thread = threading.Thread(target=other_thread)
        thread.start()
        thread.join()
        assert errors and "second thread" in str(errors[0])
        renderers.close()
        with pytest.raises(ConfigError, match="distinct"):
            CameraWorkers(dt2, ["d415", "d415"])


def _fused_equal(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert (x.object_id, x.cameras, x.segments) == (y.object_id, y.cameras, y.segments)
        np.testing.assert_array_equal(x.points_m, y.points_m)
        np.testing.assert_array_equal(x.centroid_m, y.centroid_m)
        np.testing.assert_array_equal(x.obstacle_m, y.obstacle_m)


def test_two_cameras_side_by_side_give_the_sequential_results_frame_by_frame(moving_frames):
    first, side = simulated_d415_configs(SCENE)
    options = PerceptionOptions(camera=first, extra_cameras=(side,))
    parallel = FramePipeline(options, SCENE)
    sequential = FramePipeline(options, SCENE, parallel=False)
    try:
        for k, (frames, joints) in enumerate(moving_frames):
            results = [
                p.process_frames(frames, joints.position_rad, joints.gripper, 0.1 * k)
                for p in (parallel, sequential)
            ]
            (fused_a, due_a), (fused_b, due_b) = results
            _fused_equal(fused_a, fused_b)
            assert (due_a is None) == (due_b is None)
            for x, y in zip(due_a or [], due_b or [], strict=True):
                np.testing.assert_array_equal(x, y)
            assert parallel.camera_objects == sequential.camera_objects
            assert set(parallel.camera_pipeline_s) == {"d415", "d415_side"}
            for name in frames:  # what each camera saw and hid: its self-mask, its residual
                seen_a, seen_b = parallel._detectors[name].last_seen, sequential._detectors[name].last_seen
                np.testing.assert_array_equal(seen_a.hidden_mask, seen_b.hidden_mask)
                assert parallel._detectors[name].last_residual == sequential._detectors[name].last_residual
        assert parallel.views_rendered == sequential.views_rendered == 2 * FRAMES
    finally:
        parallel.close()
        sequential.close()


def test_a_view_rendered_ahead_of_its_frame_is_the_one_used_and_changes_nothing(moving_frames):
    ahead = FramePipeline(PerceptionOptions(), SCENE)
    plain = FramePipeline(PerceptionOptions(), SCENE)
    try:
        for k, (frames, joints) in enumerate(moving_frames):
            frame = {"d415": frames["d415"]}
            ahead.prerender(frames["d415"].intrinsics, joints.position_rad, joints.gripper)
            found_a, due_a = ahead.process_frames(frame, joints.position_rad, joints.gripper, 0.1 * k)
            found_b, due_b = plain.process_frames(frame, joints.position_rad, joints.gripper, 0.1 * k)
            assert len(found_a) == len(found_b)
            for x, y in zip(found_a, found_b, strict=True):
                np.testing.assert_array_equal(x.mask, y.mask)
                np.testing.assert_array_equal(x.points_m, y.points_m)
            assert (due_a is None) == (due_b is None)
            assert ahead.camera_pipeline_s["d415"] > 0
        assert ahead.views_rendered == plain.views_rendered == FRAMES  # the ahead render, not a second
        # A frame of another size than the one rendered ahead: rendered anew for it.
        frames, joints = moving_frames[-1]
        smaller = camera_intrinsics(ahead.twin.model, "d415", 320, 240)
        ahead.prerender(smaller, joints.position_rad, joints.gripper)
        ahead.process_frames({"d415": frames["d415"]}, joints.position_rad, joints.gripper, 1.0)
        assert ahead.views_rendered == FRAMES + 2
    finally:
        ahead.close()
        plain.close()
