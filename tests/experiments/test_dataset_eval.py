"""`dualtwin eval dataset`: a model on a dataset folder's labels, exact figures from a model whose boxes
the test decides (tests/fakes/yolo_onnx.py), overall, class-agnostic and by box size."""

import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from dualtwin.cli import app
from dualtwin.errors import ConfigError
from dualtwin.experiments.dataset_eval import read_split_truths, run_dataset_eval
from dualtwin.perception.known import KnownToolDetector
from dualtwin.twin.tools import CLASS_NAMES
from fakes.yolo_onnx import write_yolo_onnx, yolo_output

runner = CliRunner()
# (class id, x1, y1, x2, y2) in the 320×240 image: a 40 px and a 12 px scalpel, a 24 px forceps, a 10 px
# scissors
TRUTHS = ((0, 20, 20, 60, 60), (1, 100, 100, 124, 124), (2, 200, 50, 210, 60), (0, 250, 150, 262, 162))
LETTERBOX_TOP_PX = 40  # 320×240 in the 320×320 input: 40 px of padding above


def _dataset(root, images=2):
    """A `dualtwin dataset`-shaped folder whose val images each hold TRUTHS."""
    (root / "images" / "val").mkdir(parents=True)
    (root / "labels" / "val").mkdir(parents=True)
    lines = [
        f"{c} {(x1 + x2) / 640:.6f} {(y1 + y2) / 480:.6f} {(x2 - x1) / 320:.6f} {(y2 - y1) / 240:.6f}"
        for c, x1, y1, x2, y2 in TRUTHS
    ]
    for index in range(images):
        cv2.imwrite(str(root / "images" / "val" / f"{index:06d}.jpg"), np.full((240, 320, 3), 90, np.uint8))
        (root / "labels" / "val" / f"{index:06d}.txt").write_text("\n".join(lines) + "\n")
    (root / "dataset.json").write_text(json.dumps({"class_names": list(CLASS_NAMES), "seed": 1}))
    return root


def _model(tmp_path):
    """Both scalpels found, the forceps' box called a needle driver, the small scissors missed."""
    boxes = [(40, 40 + LETTERBOX_TOP_PX, 40, 40), (112, 112 + LETTERBOX_TOP_PX, 24, 24)]
    boxes.append((256, 156 + LETTERBOX_TOP_PX, 12, 12))
    output = yolo_output(boxes, [0, 3, 0], [0.9, 0.8, 0.95], num_classes=len(CLASS_NAMES))
    model = write_yolo_onnx(tmp_path / "model.onnx", output)
    classes = tmp_path / "classes.txt"
    classes.write_text("\n".join(CLASS_NAMES) + "\n")
    return model, classes


def test_the_figures_count_the_miss_the_confusion_and_each_size_on_its_own(tmp_path):
    data = _dataset(tmp_path / "data")
    model, classes = _model(tmp_path)
    figures = run_dataset_eval(data, KnownToolDetector.from_files(model, classes)).to_json()
    assert (figures["images"], figures["truth_boxes"]) == (2, 8)
    # AP50: scalpel 1, forceps 0 (named wrongly), scissors 0 (missed); the others have no truth
    assert figures["ap50_per_class"] == {
        "scalpel": 1.0,
        "forceps": 0.0,
        "scissors": 0.0,
        "needle_driver": None,
        "retractor": None,
        "suction_tip": None,
    }
    assert figures["map50"] == pytest.approx(1 / 3, abs=1e-4)
    assert figures["map50_class_agnostic"] == pytest.approx(3 / 4, abs=1e-4)  # 6 of 8 boxes, no false one
    # per size, the truths of the other sizes ignored (a box on one is no false positive): the large
    # scalpels 1; the forceps 0; the small scalpels 1 and the scissors 0
    assert figures["by_size"] == {
        "<16": {"truth_boxes": 4, "map50": 0.5},
        "16-32": {"truth_boxes": 2, "map50": 0.0},
        ">=32": {"truth_boxes": 2, "map50": 1.0},
    }


def test_the_cli_writes_the_figures_and_refuses_what_it_cannot_score(tmp_path):
    data = _dataset(tmp_path / "data", images=1)
    model, classes = _model(tmp_path)
    out = tmp_path / "figures.json"
    args = ["eval", "dataset", "--data", str(data), "--detector", str(model), "--classes", str(classes)]
    result = runner.invoke(app, [*args, "--json", str(out)])
    assert result.exit_code == 0, result.output
    assert set(json.loads(out.read_text())) == {
        "images",
        "truth_boxes",
        "map50",
        "map50_95",
        "ap50_per_class",
        "map50_class_agnostic",
        "by_size",
    }
    result = runner.invoke(app, [*args, "--split", "test"])
    assert result.exit_code == 2 and "--split must be val or train" in result.output
    result = runner.invoke(app, [*args, "--split", "train"])
    assert result.exit_code == 2 and "has no 'train' split" in result.output

    (data / "labels" / "val" / "000000.txt").write_text("0 0.5 0.5 0.1\n")
    with pytest.raises(ConfigError, match=r"000000.txt:1: .* is not a YOLO label"):
        read_split_truths(data, "val")
    (data / "dataset.json").write_text(json.dumps({"class_names": ["scalpel", "lancet"]}))
    with pytest.raises(ConfigError, match="has no class 'lancet'"):
        run_dataset_eval(data, KnownToolDetector.from_files(model, classes))
    with pytest.raises(ConfigError, match="does not exist: write one with `dualtwin dataset"):
        run_dataset_eval(tmp_path / "nowhere", KnownToolDetector.from_files(model, classes))
    (data / "dataset.json").unlink()
    result = runner.invoke(app, args)
    assert result.exit_code == 2 and "that `dualtwin dataset` wrote" in result.output
