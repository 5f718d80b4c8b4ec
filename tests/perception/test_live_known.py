"""The live perception pipeline learns about known tools from the camera only: a real ONNX detector with
a fixed output (tests/fakes/yolo_onnx.py) reports one of the scene's two tools; DT2's copy places that
one (so it is masked) and never the scene file's other known tool, which is then a foreign object. The
blind spots of the tracker's `could_see` come from DT2's view of the frame."""

from __future__ import annotations

import concurrent.futures
import threading

import numpy as np
import pytest

from dualtwin.camera.simulated import SimulatedD415
from dualtwin.errors import ConfigError
from dualtwin.perception.live_known import KnownToolOptions, ToolVisibility, known_tool_options
from dualtwin.perception.live_loop import FramePipeline, PerceptionOptions
from dualtwin.robot.simulated import SimulatedUR3
from dualtwin.sim.world import PhysicalWorld
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.scene_objects import SceneObject
from dualtwin.twin.tools import CLASS_NAMES, tool_kind
from fakes.tool_detections import box_in_image, detector_seeing
from fakes.yolo_onnx import write_wrong_output_onnx, write_yolo_onnx, yolo_output

# Two tools standing out of the table enough for the discrepancy path to see either (38 mm and 12 mm).
RETRACTOR = SceneObject(known=True, kind="retractor", pos_m=(0.20, -0.17, 0.019), euler_deg=(0, 0, 10))
SUCTION = SceneObject(known=True, kind="suction_tip", pos_m=(0.00, 0.22, 0.006), euler_deg=(0, 0, 5))
SCENE = SceneConfig(objects=(RETRACTOR, SUCTION))


@pytest.fixture(scope="module")
def world_frame():
    world = PhysicalWorld(SCENE)
    with SimulatedUR3(world=world) as robot, SimulatedD415(world) as camera:
        yield camera.read(), robot.read_joints()


def on_tool(obj, tool: SceneObject) -> bool:
    """Whether a foreign object's centroid lies on a scene tool (within its half length, 2 cm more): a
    long tool seen as foreign may break into pieces."""
    reach = max(tool_kind(tool.kind).dimensions_m) / 2 + 0.02
    return bool(np.linalg.norm(obj.centroid_m[:2] - np.array(tool.pos_m[:2])) < reach)


def run_frames(pipeline, frame, joints, n=3):
    results = [pipeline.process(frame, joints.position_rad, joints.gripper, 0.1 * k) for k in range(n)]
    return results[-1][0]


def test_dt2_places_only_what_the_detector_reports_never_the_scene_files_known_tools(tmp_path, world_frame):
    frame, joints = world_frame
    options = PerceptionOptions(known=detector_seeing(tmp_path, frame, [RETRACTOR]))
    pipeline = FramePipeline(options, SCENE)
    try:
        found = run_frames(pipeline, frame, joints)
        placed = pipeline.twin.tools.placed
        assert [h.kind for h in placed] == ["retractor"]  # the suction tip is in the scene file, not seen
        (tool,) = pipeline.tools.tools.values()
        assert np.linalg.norm(tool.position_m[:2] - RETRACTOR.pos_m[:2]) < 0.02
        updates = pipeline.take_object_updates()
        assert [u.class_id for u in updates] == [tool_kind("retractor").class_id]
        assert pipeline.known_objects == 1 and np.isfinite(pipeline.detector_s)
        # The retractor is masked (DT2 shows it); the suction tip, which no detection placed, is foreign.
        assert not any(on_tool(obj, RETRACTOR) for obj in found)
        assert any(on_tool(obj, SUCTION) for obj in found)
    finally:
        pipeline.close()


def counting_detections(pipeline, gate: threading.Event | None = None, error: Exception | None = None):
    """Record each frame the pipeline's detector looks at (its now_s order); with `gate`, the first
    detection waits for it (bounded); with `error`, every detection raises it."""
    calls = []
    observe = pipeline.known.detector.observe

    def observed(frame, camera_pose=None):
        calls.append(frame)
        if error is not None:
            raise error
        if gate is not None and len(calls) == 1:
            assert gate.wait(timeout=30), "the test never released the detection"
        return observe(frame, camera_pose)

    pipeline.known.detector.observe = observed
    return calls


def test_the_detector_runs_at_its_rate_on_the_frames_it_is_due(tmp_path, world_frame):
    frame, joints = world_frame
    options = PerceptionOptions(known=detector_seeing(tmp_path, frame, [RETRACTOR], rate_hz=5.0))
    pipeline = FramePipeline(options, SCENE)
    try:
        calls = counting_detections(pipeline)
        ran = []
        for k in range(17):  # 16 Hz frames (exact in binary), the detector at 5 Hz
            pipeline.process(frame, joints.position_rad, joints.gripper, k * 0.0625)
            if np.isfinite(pipeline.detector_s):
                ran.append(k)
        # Due at 0, 0.2, 0.4, ...: the first frame at or after each (a late run does not delay the next).
        assert ran == [0, 4, 7, 10, 13, 16] and len(calls) == 6
        assert [h.kind for h in pipeline.twin.tools.placed] == ["retractor"]
    finally:
        pipeline.close()


def test_in_a_thread_the_frames_do_not_wait_for_the_detector_and_its_tools_come_after(tmp_path, world_frame):
    frame, joints = world_frame
    options = PerceptionOptions(known=detector_seeing(tmp_path, frame, [RETRACTOR]))  # every frame
    pipeline = FramePipeline(options, SCENE, known_in_thread=True)
    gate = threading.Event()
    try:
        calls = counting_detections(pipeline, gate)
        # The first detection is held: the frames go on without it, the retractor foreign meanwhile.
        for k in range(3):
            found, _ = pipeline.process(frame, joints.position_rad, joints.gripper, 0.1 * k)
            assert any(on_tool(obj, RETRACTOR) for obj in found), k
            assert pipeline.twin.tools.placed == [] and not np.isfinite(pipeline.detector_s)
        assert len(calls) == 1  # one detection at a time: the busy thread took no other frame
        gate.set()
        concurrent.futures.wait([pipeline._known_job.result], timeout=30)
        # The next frame places what it found (masked at once) and hands the thread this frame.
        found, _ = pipeline.process(frame, joints.position_rad, joints.gripper, 0.3)
        assert [h.kind for h in pipeline.twin.tools.placed] == ["retractor"]
        assert not any(on_tool(obj, RETRACTOR) for obj in found)
        assert [u.class_id for u in pipeline.take_object_updates()] == [tool_kind("retractor").class_id]
        assert np.isfinite(pipeline.detector_s) and len(calls) == 2
    finally:
        gate.set()
        pipeline.close()


def test_a_detector_that_fails_in_its_thread_fails_the_next_frame(tmp_path, world_frame):
    frame, joints = world_frame
    options = PerceptionOptions(known=detector_seeing(tmp_path, frame, [RETRACTOR]))
    pipeline = FramePipeline(options, SCENE, known_in_thread=True)
    try:
        counting_detections(pipeline, error=RuntimeError("the detector's model broke"))
        pipeline.process(frame, joints.position_rad, joints.gripper, 0.0)
        concurrent.futures.wait([pipeline._known_job.result], timeout=30)
        with pytest.raises(RuntimeError, match="model broke"):
            pipeline.process(frame, joints.position_rad, joints.gripper, 0.1)
    finally:
        pipeline.close()


def test_without_a_detector_the_known_tools_are_foreign_objects(world_frame):
    frame, joints = world_frame
    pipeline = FramePipeline(PerceptionOptions(), SCENE)
    try:
        found = run_frames(pipeline, frame, joints, n=1)
        assert pipeline.twin.tools.placed == [] and pipeline.take_object_updates() == []
        for tool in (RETRACTOR, SUCTION):
            assert any(on_tool(obj, tool) for obj in found), tool.kind
    finally:
        pipeline.close()


def test_the_blind_spots_are_the_border_the_near_range_and_the_robot_in_dt2s_view(tmp_path, world_frame):
    frame, _ = world_frame
    options = KnownToolOptions(model_path=tmp_path / "unused.onnx")
    k = frame.intrinsics
    size = tool_kind("forceps").dimensions_m
    in_view = np.array(RETRACTOR.pos_m)
    # Table under it, no robot: seen.
    table_only = np.full((k.height // 4, k.width // 4), 5, dtype=np.int32)
    robot_ids = np.array([100, 101])
    assert ToolVisibility(options, frame, table_only, robot_ids).sees_box(in_view, 0.0, size)
    # The robot over the tool's box in DT2's view: hidden.
    robot_over = table_only.copy()
    u0, v0, u1, v1 = (box_in_image(frame, RETRACTOR) / 4).astype(int)
    robot_over[v0 : v1 + 1, u0 : u1 + 1] = 100
    assert not ToolVisibility(options, frame, robot_over, robot_ids).sees_box(in_view, 0.0, size)
    # At the border: a point projecting 3 px from the image's left edge.
    camera = frame.camera_pose
    edge_ray = np.array([(3 - k.cx) / k.fx, 0.0, 1.0]) * 0.5
    at_edge = camera.apply(edge_ray[None])[0]
    assert not ToolVisibility(options, frame, table_only, robot_ids).sees_box(at_edge, 0.0, (0.004,) * 3)
    # Too close to the camera: 0.2 m along its axis.
    near = camera.apply(np.array([[0.0, 0.0, 0.2]]))[0]
    assert not ToolVisibility(options, frame, table_only, robot_ids).sees_box(near, 0.0, (0.004,) * 3)


def test_a_bad_model_or_class_list_is_a_clear_error_naming_the_file(tmp_path):
    missing = tmp_path / "nope.onnx"
    with pytest.raises(ConfigError, match="nope.onnx"):
        known_tool_options(missing, None)
    wrong = write_wrong_output_onnx(tmp_path / "transposed.onnx")
    classes = tmp_path / "classes.txt"
    classes.write_text("\n".join(CLASS_NAMES) + "\n")
    with pytest.raises(ConfigError, match="transposed.onnx"):
        known_tool_options(wrong, classes)
    three = tmp_path / "three.txt"
    three.write_text("scalpel\nforceps\nscissors\n")
    good = write_yolo_onnx(tmp_path / "six.onnx", yolo_output([], [], [], num_classes=6))
    with pytest.raises(ConfigError, match="three.txt|six.onnx"):
        known_tool_options(good, three)
    with pytest.raises(ConfigError, match="--no-detector"):
        known_tool_options(good, None, enabled=False)
    assert known_tool_options(None, None, enabled=False) == (None, None)
    options, line = known_tool_options(good, classes)
    assert line is None and options.model_path == good


def test_without_the_shipped_model_detection_is_off_and_the_run_says_so(monkeypatch, tmp_path):
    import dualtwin.perception.known as known

    monkeypatch.setattr(known, "DEFAULT_MODEL_PATH", tmp_path / "known_tools.onnx")
    options, line = known_tool_options(None, None)
    assert options is None and "known-tool detection off" in line and "known_tools.onnx" in line
