"""Foreign-object perception live in its own process: it finds an unknown box from the published robot
state and hands its cloud to the remote side; in the demo the cloud reaches the operator while the servo
loop runs; a failing process says why. Behaviour only: no frame rate is asserted."""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest

from dualtwin.camera.simulated import SimulatedD415
from dualtwin.errors import ConfigError, DeviceError
from dualtwin.experiments.demo import DemoConfig, run_demo
from dualtwin.perception.live_process import PerceptionOptions, PerceptionProcess
from dualtwin.robot.simulated import SimulatedUR3
from dualtwin.robot.state_record import RobotStateRecord
from dualtwin.sides.operator import OperatorConfig
from dualtwin.sides.remote import RemoteConfig
from dualtwin.sim import PhysicalVariant, PhysicalWorld
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.scene_objects import SceneObject

BOX_CENTRE = np.array([0.09, -0.10, 0.02])  # on the table, in the D415's view, clear of the spiral
BOX_HALF_M = 0.02
SCENE = SceneConfig(
    objects=(
        SceneObject(
            shape="box", size_m=(0.04, 0.04, 0.04), pos_m=tuple(BOX_CENTRE), rgba=(0.75, 0.2, 0.15, 1.0)
        ),
    )
)
FIND_TIMEOUT_S = 30.0  # an upper bound for a loaded machine; a frame takes ~0.15 s here
# The stop waits for the frame in hand at nice 10, then the exit: the default 10 s failed at load 12-30.
STOP_TIMEOUT_S = 60.0


def visible_surface_centroid(world: PhysicalWorld) -> np.ndarray:
    """EVALUATION ONLY: the mean world point of the box's surface the D415 sees (noise-free depth)."""
    with SimulatedD415(world) as camera:
        frame = camera.read()
        truth = camera.ground_truth_view()
    box = truth.segmentation == world.objects[0].geom_id
    v, u = np.nonzero(box & (truth.depth_m > 0))
    return frame.deproject(u, v, truth.depth_m[v, u]).mean(axis=0)


def _behind_box(camera_m: np.ndarray, points_m: np.ndarray, margin_m: float = 0.005) -> np.ndarray:
    """Return, per point, whether the segment from the camera to it passes through the box (grown)."""
    low, high = BOX_CENTRE - BOX_HALF_M - margin_m, BOX_CENTRE + BOX_HALF_M + margin_m
    direction = points_m - camera_m
    with np.errstate(divide="ignore", invalid="ignore"):
        t_low, t_high = (low - camera_m) / direction, (high - camera_m) / direction
    enter = np.nanmax(np.minimum(t_low, t_high), axis=1)
    leave = np.nanmin(np.maximum(t_low, t_high), axis=1)
    return (enter <= leave) & (enter <= 1.0) & (leave >= 0.0)


@pytest.mark.parametrize("beside", [False, True])  # the camera read, then DT2's render; or side by side
def test_the_perception_process_finds_an_unknown_box_and_hands_its_cloud_over(beside):
    world = PhysicalWorld(SCENE)
    options = PerceptionOptions(stop_timeout_s=STOP_TIMEOUT_S, read_beside_render=beside)
    with SimulatedUR3(world=world) as robot, RobotStateRecord.create(world.model.nq) as record:
        with PerceptionProcess(options, SCENE, world.variant, record.name) as perception:
            record.publish(robot.read_joints(), world.data.qpos, world.time_s)
            perception.wait_ready()
            clouds, deadline = None, time.monotonic() + FIND_TIMEOUT_S
            while clouds is None and time.monotonic() < deadline:
                robot.advance(0.01)  # the world's clock goes on; the arm holds still
                record.publish(robot.read_joints(), world.data.qpos, world.time_s)
                clouds = perception.poll()
                time.sleep(0.01)
            report = perception.stop()
        assert not perception.is_alive()
        surface = visible_surface_centroid(world)
    assert clouds is not None, "no cloud within the timeout"
    assert len(clouds) == 1, [len(c) for c in clouds]
    points = clouds[0]
    assert len(points) > 20
    # The obstacle: the box's seen surface (within the depth noise and a voxel) and the unseen volume
    # behind it, each point on a ray from the camera that passes through the box, never under the table.
    outside = np.linalg.norm(np.maximum(np.abs(points - BOX_CENTRE) - BOX_HALF_M, 0.0), axis=1)
    on_box = outside < 0.005
    camera = np.asarray(next(c for c in SCENE.cameras if c.name == "d415").pos_m)
    assert np.mean(on_box | _behind_box(camera, points)) > 0.95
    assert points[:, 2].min() >= -0.002
    assert np.linalg.norm(points[on_box].mean(axis=0) - surface) < 0.02
    assert report.frames >= 1 and report.clouds_applied == 1 and report.objects_last_seen == 1
    assert report.results_dropped == 0


def test_a_process_that_outlasts_its_stop_bound_is_killed_and_the_error_names_the_bound():
    # Stopped at once, it is still spawning and building its worlds (seconds), which no stop interrupts.
    world = PhysicalWorld(SCENE)
    options = PerceptionOptions(stop_timeout_s=0.05)
    with RobotStateRecord.create(world.model.nq) as record:
        perception = PerceptionProcess(options, SCENE, world.variant, record.name)
        perception.start()
        with pytest.raises(DeviceError, match="did not stop within 0.05 s and was killed"):
            perception.stop()
        assert not perception.is_alive()


@pytest.mark.parametrize("bound_s", [0.0, -1.0, float("nan"), float("inf")])
def test_a_stop_bound_that_is_not_a_positive_duration_is_refused(bound_s):
    with pytest.raises(ConfigError, match="stop_timeout_s must be positive"):
        PerceptionOptions(stop_timeout_s=bound_s)


def test_a_perception_process_that_fails_says_why_and_does_not_linger(caplog):
    perception = PerceptionProcess(PerceptionOptions(), SCENE, PhysicalVariant(), "dualtwin-no-such-record")
    with (
        caplog.at_level(logging.ERROR, logger="dualtwin"),
        pytest.raises(DeviceError, match="perception process failed: DeviceError: no robot-state record"),
        perception,
    ):
        perception.wait_ready()
    assert not perception.is_alive()
    # The child's traceback is in the remote side's log, not lost on the child's stderr.
    (record,) = caplog.records
    assert record.name == "dualtwin.perception.live_process" and record.levelno == logging.ERROR
    assert "Traceback (most recent call last)" in record.getMessage() and "attach" in record.getMessage()


@pytest.mark.slow
def test_in_the_demo_the_unknown_box_reaches_the_operator_while_the_servo_loop_runs():
    config = DemoConfig(
        operator=OperatorConfig(scene=SCENE),
        remote=RemoteConfig(scene=SCENE),
        duration_s=7.0,
        # At nice 0, beside the sides: lowered (nice 10, its default; tests/perception/test_lower_priority.py)
        # a loaded machine starves it to 0.03 frames a second, and the remote, its camera stale, never
        # applies a pose (by design): 0 of 135 at load 15-30.
        perception=PerceptionOptions(niceness=0, stop_timeout_s=STOP_TIMEOUT_S),
    )
    summary, _ = run_demo(config)
    assert summary.pose_frames_applied > 0 and summary.servo_rate_hz > 0  # the servo loop ran
    assert summary.perception and summary.perception_frames >= 1
    assert summary.foreign_objects_seen == 1, summary
    assert summary.clouds_sent >= 1 and summary.clouds_received >= 1
    surface = visible_surface_centroid(PhysicalWorld(SCENE, config.physical))  # at home: clear of the box
    (centroid,) = summary.foreign_object_centroids_m
    assert np.linalg.norm(np.array(centroid) - surface) < 0.02, (centroid, surface)
