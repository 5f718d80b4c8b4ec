"""`--detector FILE.onnx --classes FILE`, `--detector-rate-hz` and `--no-detector` on `remote` and `demo`: a
bad file or rate is one clear error naming it before any robot starts; a good one runs beside perception
and its figures reach the summary's JSON."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from dualtwin.camera.simulated import SimulatedD415
from dualtwin.cli import app
from dualtwin.sim.world import PhysicalWorld
from dualtwin.twin.scene_file import load_scene_file
from dualtwin.twin.tools import CLASS_NAMES
from fakes.tool_detections import detector_seeing
from fakes.yolo_onnx import write_wrong_output_onnx, write_yolo_onnx, yolo_output

runner = CliRunner()
SCENE_TOML = """
[[object]]
known = true
kind = "retractor"
pos_m = [0.20, -0.17, 0.019]
euler_deg = [0, 0, 10]
"""


def test_the_detector_flags_are_explained():
    for command in ("demo", "remote"):
        result = runner.invoke(app, [command, "--help"])
        assert (
            "--detector" in result.output
            and "--classes" in result.output
            and "--no-detector" in result.output
            and "--detector-rate-hz" in result.output
        )


def test_a_detector_rate_out_of_range_is_one_clear_error_before_the_robot_starts():
    for command in (["remote", "--insecure", "--camera", "sim"], ["demo", "--perception"]):
        result = runner.invoke(app, [*command, "--detector-rate-hz", "0.2"])
        assert result.exit_code == 2 and "--detector-rate-hz" in result.output and "0.2" in result.output
        assert "listening" not in result.output


def test_a_bad_model_or_class_list_stops_the_remote_before_the_robot_starts(tmp_path):
    result = runner.invoke(
        app, ["remote", "--insecure", "--camera", "sim", "--detector", str(tmp_path / "no.onnx")]
    )
    assert result.exit_code == 2 and "no.onnx" in result.output and "does not exist" in result.output
    assert "listening" not in result.output
    wrong = write_wrong_output_onnx(tmp_path / "transposed.onnx")
    result = runner.invoke(app, ["remote", "--insecure", "--camera", "sim", "--detector", str(wrong)])
    assert result.exit_code == 2 and "transposed.onnx" in result.output and "listening" not in result.output
    good = write_yolo_onnx(tmp_path / "six.onnx", yolo_output([], [], [], num_classes=len(CLASS_NAMES)))
    three = tmp_path / "three.txt"
    three.write_text("scalpel\nforceps\nscissors\n")
    result = runner.invoke(app, ["demo", "--detector", str(good), "--classes", str(three), "--perception"])
    assert result.exit_code == 2 and ("three.txt" in result.output or "six.onnx" in result.output)


def test_the_detector_needs_perception_and_no_detector_takes_no_model(tmp_path):
    good = write_yolo_onnx(tmp_path / "six.onnx", yolo_output([], [], [], num_classes=len(CLASS_NAMES)))
    result = runner.invoke(app, ["remote", "--insecure", "--camera", "none", "--detector", str(good)])
    assert result.exit_code == 2 and "perception" in result.output
    result = runner.invoke(app, ["demo", "--no-detector", "--detector", str(good)])
    assert result.exit_code == 2 and "--no-detector" in result.output


def test_a_lockstep_demo_with_a_detector_writes_the_known_tool_figures(tmp_path):
    scene = tmp_path / "tools.toml"
    scene.write_text(SCENE_TOML)
    scene_config = load_scene_file(scene)
    with SimulatedD415(PhysicalWorld(scene_config)) as camera:
        frame = camera.read()
    known = detector_seeing(tmp_path, frame, scene_config.objects)
    out = tmp_path / "summary.json"
    args = ["demo", "--lockstep", "--headless", "--duration", "3", "--scene", str(scene), "--json", str(out)]
    result = runner.invoke(
        app, [*args, "--detector", str(known.model_path), "--classes", str(known.classes_path)]
    )
    assert result.exit_code == 0, result.output
    assert "known-tool detector tools.onnx" in result.output and "known tools in view" in result.output
    summary = json.loads(out.read_text())
    assert summary["known_objects_seen"] == 1 and summary["foreign_objects_seen"] == 0
    assert summary["object_updates_sent"] >= 2 and summary["detector_fps"] > 0
