"""`dualtwin eval known`: the figures on freshly rendered frames, with true boxes and with a blind model."""

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from dualtwin.camera.simulated import SimulatedD415
from dualtwin.cli import app
from dualtwin.experiments.known_eval import KnownEvalConfig, place_random_tools, run_known_eval
from dualtwin.perception.known import KnownToolDetector
from dualtwin.sim.world import PhysicalWorld
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.tools import CLASS_NAMES, TOOL_CATALOGUE
from fakes.yolo_onnx import write_yolo_onnx, yolo_output

KEYS = [
    "map50",
    "map50_95",
    "ap50_per_class",
    "position_error_mm_median",
    "position_error_mm_p95",
    "yaw_error_deg_median",
    "fps",
    "update_bytes_per_s",
]


@pytest.fixture
def blind_model(tmp_path):
    """A real ONNX model with the catalogue's classes that never sees anything."""
    output = yolo_output([], [], [], num_classes=len(CLASS_NAMES))
    return write_yolo_onnx(tmp_path / "blind.onnx", output, names=CLASS_NAMES)


def test_random_tools_are_in_view_in_range_and_apart():
    world = PhysicalWorld(SceneConfig(), seed=1)
    config = KnownEvalConfig(images=1, tools_per_image=(4, 4))
    rng = np.random.default_rng(1)
    with SimulatedD415(world) as camera:
        for _ in range(5):
            place_random_tools(world, camera, list(TOOL_CATALOGUE), rng, config)
            poses = world.ground_truth.tool_poses()
            assert 1 <= len(poses) <= 4
            for pose in poses:
                distance = np.linalg.norm(pose.position_m - camera.camera_pose.position)
                assert 0.4 <= distance <= 0.8
                kind = next(k for k in TOOL_CATALOGUE if k.name == pose.kind)
                assert pose.position_m[2] == pytest.approx(kind.dimensions_m[2] / 2)
            flat = [p.position_m[:2] for p in poses]
            assert all(np.linalg.norm(a - b) > 0.005 for i, a in enumerate(flat) for b in flat[i + 1 :])


def test_true_boxes_score_one_and_the_3d_pose_meets_the_goal(blind_model):
    detector = KnownToolDetector.from_files(blind_model)
    config = KnownEvalConfig(images=6, seed=3, perfect_boxes=True, static_s=0.5)
    report = run_known_eval(SceneConfig(), detector, config)
    figures = report.to_json()
    assert list(figures) == KEYS
    assert figures["map50"] == 1.0 and figures["map50_95"] == 1.0
    assert report.matched == report.truth_boxes > 0
    assert figures["position_error_mm_median"] <= 5.0
    assert figures["yaw_error_deg_median"] <= 5.0
    assert figures["fps"] > 0
    assert figures["update_bytes_per_s"] > 0  # the still scene's tools were sent, then kept alive
    json.dumps(figures)


def test_a_blind_model_scores_zero_and_sends_nothing(blind_model):
    detector = KnownToolDetector.from_files(blind_model)
    report = run_known_eval(SceneConfig(), detector, KnownEvalConfig(images=2, seed=4, static_s=0.2))
    figures = report.to_json()
    assert list(figures) == KEYS
    assert figures["map50"] == 0.0 and figures["map50_95"] == 0.0
    assert figures["position_error_mm_median"] is None and math.isnan(report.position_error_mm_median)
    assert figures["update_bytes_per_s"] == 0.0


def test_the_command_refuses_a_bad_detector_before_rendering(tmp_path, blind_model):
    runner = CliRunner()
    result = runner.invoke(app, ["eval", "known", "--images", "1", "--detector", str(tmp_path / "none.onnx")])
    assert result.exit_code == 2 and "none.onnx: the detector model does not exist" in result.output
    five = tmp_path / "five.txt"
    five.write_text("\n".join(CLASS_NAMES[:5]))
    result = runner.invoke(app, ["eval", "known", "--detector", str(blind_model), "--classes", str(five)])
    assert result.exit_code == 2 and "five.txt lists 5 classes" in result.output


def test_the_command_writes_exactly_the_issues_keys(tmp_path, blind_model):
    out = tmp_path / "known.json"
    result = CliRunner().invoke(
        app,
        ["eval", "known", "--images", "1", "--seed", "9", "--json", str(out), "--detector", str(blind_model)],
    )
    assert result.exit_code == 0, result.output
    assert list(json.loads(out.read_text())) == KEYS
