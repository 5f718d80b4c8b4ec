"""KnownToolTracker: which observations become ObjectUpdates, and when (0.9, 2 mm, 5°, 1 Hz, removal).

Time is the caller's (a simulated clock's seconds, here plain numbers), so every assertion is exact.
"""

import math

import numpy as np
import pytest

from dualtwin.camera.source import RgbdFrame, default_d415_pose
from dualtwin.link.messages import ObjectUpdate, decode, encode
from dualtwin.perception.known import ToolObservation
from dualtwin.perception.known_tracker import KnownToolTracker, KnownTrackerConfig, camera_could_see
from dualtwin.spatial import quat_from_euler_xyz
from dualtwin.twin.render import CameraIntrinsics

SEES = {"could_see": lambda track: True}
BLIND = {"could_see": lambda track: False}


def seen(x_m=0.05, y_m=-0.1, yaw_deg=30.0, *, class_id=1, confidence=0.95, at_border=False, symmetry=360.0):
    return ToolObservation(
        class_id=class_id,
        kind=["scalpel", "forceps", "scissors"][class_id],
        confidence=confidence,
        position_m=np.array([x_m, y_m, 0.004]),
        yaw_rad=math.radians(yaw_deg),
        box_xyxy_px=np.array([100.0, 100.0, 200.0, 150.0]),
        at_border=at_border,
        size_m=(0.12, 0.02, 0.008),
        yaw_symmetry_deg=symmetry,
    )


def test_a_confident_tool_is_sent_at_first_sight_with_its_pose():
    tracker = KnownToolTracker()
    (update,) = tracker.update([seen()], 10.0, **SEES)
    assert isinstance(update, ObjectUpdate)
    assert (update.object_id, update.class_id, update.visible, update.removed) == (1, 1, True, False)
    assert update.position_m == pytest.approx((0.05, -0.1, 0.004))
    assert update.orientation == pytest.approx(tuple(quat_from_euler_xyz((0.0, 0.0, math.radians(30.0)))))
    assert update.size_m == pytest.approx((0.12, 0.02, 0.008))
    assert update.confidence == pytest.approx(0.95)
    assert decode(encode(update)).object_id == 1  # it goes on the wire as it is


def test_below_0_9_nothing_is_sent_or_tracked():
    tracker = KnownToolTracker()
    assert tracker.update([seen(confidence=0.89)], 0.0, **SEES) == []
    assert tracker.tracks == []
    assert len(tracker.update([seen(confidence=0.9)], 0.1, **SEES)) == 1


def test_small_changes_wait_for_the_keepalive_and_large_ones_are_sent():
    tracker = KnownToolTracker()
    tracker.update([seen()], 0.0, **SEES)
    assert tracker.update([seen(x_m=0.0515)], 0.125, **SEES) == []  # 1.5 mm: no
    assert tracker.update([seen(yaw_deg=34.0)], 0.25, **SEES) == []  # 4°: no
    (moved,) = tracker.update([seen(x_m=0.0525)], 0.375, **SEES)  # 2.5 mm from what was sent
    assert moved.position_m[0] == pytest.approx(0.0525)
    (turned,) = tracker.update([seen(x_m=0.0525, yaw_deg=36.0)], 0.5, **SEES)  # 6°
    assert turned.orientation == pytest.approx(tuple(quat_from_euler_xyz((0.0, 0.0, math.radians(36.0)))))
    assert tracker.update([seen(x_m=0.0525, yaw_deg=36.0)], 1.4375, **SEES) == []
    (keepalive,) = tracker.update([seen(x_m=0.0525, yaw_deg=36.0)], 1.5, **SEES)  # 1 s after the last send
    assert keepalive.object_id == 1 and keepalive.visible


def test_a_turn_is_measured_modulo_the_kinds_symmetry():
    tracker = KnownToolTracker()
    tracker.update([seen(yaw_deg=89.0, symmetry=180.0)], 0.0, **SEES)
    assert tracker.update([seen(yaw_deg=-89.0, symmetry=180.0)], 0.1, **SEES) == []  # 2° apart
    other = KnownToolTracker()
    other.update([seen(yaw_deg=89.0)], 0.0, **SEES)
    assert len(other.update([seen(yaw_deg=-89.0)], 0.1, **SEES)) == 1  # 178° apart


def test_observations_match_tracks_by_class_and_distance():
    tracker = KnownToolTracker()
    first = tracker.update([seen(0.0, 0.0), seen(0.1, 0.0), seen(0.0, 0.0, class_id=2)], 0.0, **SEES)
    assert [(u.object_id, u.class_id) for u in first] == [(1, 1), (2, 1), (3, 2)]
    moved = tracker.update([seen(0.105, 0.0), seen(0.003, 0.0), seen(0.0, 0.0, class_id=2)], 0.1, **SEES)
    assert [(u.object_id, round(u.position_m[0], 3)) for u in moved] == [(1, 0.003), (2, 0.105)]
    observed = [seen(0.003, 0.0), seen(0.105, 0.0), seen(0.0, 0.0, class_id=2), seen(0.3, 0.0, class_id=2)]
    (new,) = tracker.update(observed, 0.2, **SEES)
    assert (new.object_id, new.class_id) == (4, 2)  # 30 cm from tool 3: another scissors


def test_a_tool_gone_where_the_camera_could_see_it_is_removed_after_a_second():
    tracker = KnownToolTracker()
    tracker.update([seen()], 0.0, **SEES)
    assert tracker.update([], 0.5, **SEES) == []  # missing since 0.5 s
    assert tracker.update([], 0.99, **SEES) == []
    (removed,) = tracker.update([], 1.5, **SEES)  # the removal, not the keepalive due since 1.0 s
    assert (removed.object_id, removed.removed) == (1, True)
    assert tracker.tracks == [] and tracker.update([], 3.0, **SEES) == []


def test_a_tool_in_a_blind_spot_stays_stale_and_comes_back():
    tracker = KnownToolTracker()
    tracker.update([seen()], 0.0, **SEES)
    (stale,) = tracker.update([], 0.125, **BLIND)
    assert (stale.visible, stale.removed) == (False, False)
    assert stale.position_m == pytest.approx((0.05, -0.1, 0.004))  # its last pose
    assert tracker.update([], 0.25, **BLIND) == []
    assert tracker.update([], 1.0625, **BLIND) == []
    (keepalive,) = tracker.update([], 1.125, **BLIND)
    assert not keepalive.visible
    assert tracker.update([], 30.0, **BLIND)[0].visible is False  # never removed while it cannot be seen
    (back,) = tracker.update([seen(x_m=0.0505)], 30.1, **SEES)  # 0.5 mm: sent anyway, it was stale
    assert back.visible and back.object_id == 1


def test_a_cut_box_on_a_track_marks_it_stale_and_starts_nothing():
    tracker = KnownToolTracker()
    tracker.update([seen()], 0.0, **SEES)
    (stale,) = tracker.update([seen(x_m=0.12, at_border=True)], 0.1, **SEES)  # 7 cm off: a cut pose
    assert (stale.object_id, stale.visible, stale.position_m[0]) == (1, False, pytest.approx(0.05))
    assert tracker.update([seen(x_m=0.4, at_border=True)], 0.2, **SEES) == []
    assert len(tracker.tracks) == 1


def test_object_ids_count_up_and_skip_those_in_use():
    tracker = KnownToolTracker(KnownTrackerConfig(remove_after_s=0.5))
    tracker.update([seen(0.0), seen(0.2)], 0.0, **SEES)
    tracker.update([seen(0.2)], 0.1, **SEES)
    tracker.update([seen(0.2)], 0.6, **SEES)  # tool 1 removed
    (third,) = tracker.update([seen(0.2), seen(0.0)], 0.7, **SEES)
    assert third.object_id == 3


def test_camera_could_see_a_point_in_view_and_not_one_hidden_or_out_of_frame():
    intrinsics = CameraIntrinsics(width=640, height=480, fx=659.0, fy=659.0, cx=320.0, cy=240.0)
    pose = default_d415_pose()
    tool = np.array([0.0, 0.0, 0.004])
    optical = pose.inverse().apply(tool)
    depth = np.full((480, 640), optical[2] + 0.004, np.float32)  # the table just behind it
    frame = RgbdFrame(np.zeros((480, 640, 3), np.uint8), depth, intrinsics, pose, 0.0, 0)

    class Track:
        position_m = tool
        size_m = (0.12, 0.02, 0.008)

    assert camera_could_see(frame)(Track)
    near = depth.copy()
    near[:] = optical[2] - 0.1  # something 10 cm in front of it: the robot's arm
    assert not camera_could_see(RgbdFrame(frame.rgb, near, intrinsics, pose, 0.0, 1))(Track)

    class Far:
        position_m = np.array([2.0, -2.0, 0.0])
        size_m = (0.12, 0.02, 0.008)

    assert not camera_could_see(frame)(Far)


def test_on_rendered_frames_a_tool_taken_away_is_removed_and_the_other_kept_alive(tmp_path):
    """The whole loop on the simulated D415: true boxes → locate → tracker, with camera_could_see."""
    from dualtwin.camera.simulated import SimulatedD415
    from dualtwin.experiments.known_eval import true_tool_boxes
    from dualtwin.perception.known import KnownToolDetector
    from dualtwin.perception.yolo import Detection
    from dualtwin.sim.world import PhysicalWorld
    from dualtwin.twin.scene_config import SceneConfig
    from dualtwin.twin.tools import CLASS_NAMES
    from fakes.yolo_onnx import write_yolo_onnx, yolo_output

    model = write_yolo_onnx(tmp_path / "m.onnx", yolo_output([], [], [], num_classes=6), names=CLASS_NAMES)
    detector = KnownToolDetector.from_files(model)
    ids = {name: k for k, name in enumerate(CLASS_NAMES)}
    world = PhysicalWorld(SceneConfig())
    forceps = world.tools.add("forceps", (0.12, -0.10, 0.003), quat_from_euler_xyz((0.0, 0.0, 0.5)))
    world.tools.add("scissors", (0.05, 0.12, 0.002), quat_from_euler_xyz((0.0, 0.0, -0.3)))
    tracker = KnownToolTracker()
    sent = []
    with SimulatedD415(world) as camera:

        def step(now_s):
            frame = camera.read()
            found = true_tool_boxes(camera.ground_truth_view().segmentation, world, ids, 40)
            observations = detector.locate(frame, [Detection(c, 1.0, box) for _, c, box in found])
            updates = tracker.update(observations, now_s, could_see=camera_could_see(frame))
            sent.extend((now_s, u) for u in updates)
            return updates

        assert [u.class_id for u in step(0.0)] == [1, 2]
        assert step(0.5) == []  # still: nothing to say
        world.tools.remove(forceps)
        assert step(0.75) == []  # missing since 0.75 s, where the camera sees the bare table
        assert [(u.object_id, u.visible) for u in step(1.0)] == [(1, True), (2, True)]  # keepalives
        (removed,) = step(1.75)  # 1 s missing where it could be seen
        (keepalive,) = step(2.0)
    assert (removed.object_id, removed.removed) == (1, True)
    assert (keepalive.object_id, keepalive.removed, keepalive.visible) == (2, False, True)
    assert [t.kind for t in tracker.tracks] == ["scissors"]
