"""KnownToolDetector.from_files: every bad input is a ConfigError naming the file; good ones really run."""

import json

import numpy as np
import pytest

from dualtwin.errors import ConfigError
from dualtwin.perception.known import (
    DEFAULT_MODEL_PATH,
    FOREIGN_CLASS_ID_BASE,
    KnownDetectorConfig,
    KnownToolDetector,
    load_class_names,
)
from fakes.box_tools import BAR, frame_and_box, placed
from fakes.yolo_onnx import write_wrong_output_onnx, write_yolo_onnx, yolo_output

NAMES = ("scalpel", "forceps", "scissors", "needle_driver", "retractor", "suction_tip")


@pytest.fixture
def model(tmp_path):
    output = yolo_output([(100, 120, 40, 20), (250, 200, 60, 30)], [2, 4], [0.95, 0.6], num_classes=6)
    return write_yolo_onnx(tmp_path / "tools.onnx", output)


@pytest.fixture
def card(tmp_path):
    path = tmp_path / "card.json"
    path.write_text(json.dumps({"classes": list(NAMES), "imgsz": 320}))
    return path


def test_a_model_and_its_card_detect_through_onnxruntime(model, card):
    detector = KnownToolDetector.from_files(model, card)
    assert detector.class_names == NAMES and detector.input_size_px == 320
    found = detector.detect(np.zeros((480, 640, 3), np.uint8))
    assert [(d.class_id, round(d.confidence, 2)) for d in found] == [(2, 0.95), (4, 0.6)]
    assert found[0].box_xyxy_px.tolist() == [160.0, 140.0, 240.0, 180.0]
    strict = KnownToolDetector.from_files(model, card, config=KnownDetectorConfig(conf_threshold=0.9))
    assert [d.class_id for d in strict.detect(np.zeros((480, 640, 3), np.uint8))] == [2]


def test_the_class_list_may_be_a_txt_the_card_beside_the_model_or_the_model_metadata(tmp_path, model):
    txt = tmp_path / "names.txt"
    txt.write_text("\n".join(NAMES) + "\n\n")
    assert KnownToolDetector.from_files(model, txt).class_names == NAMES
    model.with_suffix(".json").write_text(json.dumps({"classes": list(NAMES)}))
    assert KnownToolDetector.from_files(model).class_names == NAMES
    output = yolo_output([], [], [], num_classes=2)
    own = write_yolo_onnx(tmp_path / "own.onnx", output, names=["clamp", "probe"])
    assert KnownToolDetector.from_files(own).class_names == ("clamp", "probe")


def test_a_missing_model_names_the_file(tmp_path, card):
    with pytest.raises(ConfigError, match=r"nothing\.onnx: the detector model does not exist"):
        KnownToolDetector.from_files(tmp_path / "nothing.onnx", card)


def test_the_shipped_model_missing_says_how_to_get_one(card):
    if DEFAULT_MODEL_PATH.is_file():
        pytest.skip("the shipped model is installed")
    with pytest.raises(ConfigError, match="train-detector"):
        KnownToolDetector.from_files()


def test_a_file_that_is_not_onnx_is_refused(tmp_path, card):
    bad = tmp_path / "model.onnx"
    bad.write_bytes(b"this is not a protobuf \x00\x01\x02" * 10)
    with pytest.raises(ConfigError, match=r"model\.onnx: is not an ONNX model onnxruntime can load"):
        KnownToolDetector.from_files(bad, card)
    truncated = tmp_path / "truncated.onnx"
    truncated.write_bytes(
        write_yolo_onnx(tmp_path / "whole.onnx", np.zeros((1, 10, 2100))).read_bytes()[:200]
    )
    with pytest.raises(ConfigError, match=r"truncated\.onnx: is not an ONNX model"):
        KnownToolDetector.from_files(truncated, card)


def test_a_transposed_output_is_refused(tmp_path, card):
    model = write_wrong_output_onnx(tmp_path / "transposed.onnx")
    with pytest.raises(ConfigError, match=r"transposed\.onnx: .*looks transposed"):
        KnownToolDetector.from_files(model, card)


@pytest.mark.parametrize(
    ("shape", "message"),
    [
        ((1, 10), r"not \(1, 4 \+ classes, N\)"),
        ((1, 4, 2100), "4 rows"),
        ((1, 300, 6), "class rows"),
    ],
)
def test_an_output_that_is_not_a_yolov8_head_is_refused(tmp_path, card, shape, message):
    model = write_yolo_onnx(tmp_path / "odd.onnx", np.zeros(shape))
    with pytest.raises(ConfigError, match=r"odd\.onnx: .*" + message):
        KnownToolDetector.from_files(model, card)


@pytest.mark.parametrize(
    ("input_shape", "message"),
    [
        ((1, 3, 320, 256), "not square"),
        ((1, 1, 320, 320), r"not \(1, 3, S, S\)"),
        ((1, 3, 300, 300), "stride 32"),
    ],
)
def test_an_input_that_is_not_one_square_rgb_image_is_refused(tmp_path, card, input_shape, message):
    model = write_yolo_onnx(tmp_path / "odd.onnx", np.zeros((1, 10, 2100)), input_shape=input_shape)
    with pytest.raises(ConfigError, match=r"odd\.onnx: .*" + message):
        KnownToolDetector.from_files(model, card)


def test_a_class_list_that_does_not_match_the_outputs_names_both_files(tmp_path, model):
    five = tmp_path / "five.txt"
    five.write_text("\n".join(NAMES[:5]))
    with pytest.raises(ConfigError, match=r"tools\.onnx: .*6 class rows.*five\.txt lists 5 classes"):
        KnownToolDetector.from_files(model, five)


@pytest.mark.parametrize(
    ("name", "text", "message"),
    [
        ("empty.txt", "\n\n", "the class list is empty"),
        ("twice.txt", "scalpel\nforceps\nscalpel\n", r"the class list names \[.scalpel.\] more than once"),
        ("broken.json", '{"classes": ["a",', "is not valid JSON"),
        ("nolist.json", '{"names": ["a"]}', 'has no "classes" list'),
        ("data.yaml", "names: [a, b]", r"is neither a \.json model card nor a \.txt"),
        ("empty.json", '{"classes": []}', "the class list is empty"),
    ],
)
def test_a_bad_class_list_is_a_clear_error(tmp_path, model, name, text, message):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(ConfigError, match=name.replace(".", r"\.") + ": " + message):
        load_class_names(path)
    with pytest.raises(ConfigError, match=message):
        KnownToolDetector.from_files(model, path)


def test_a_missing_class_list_and_no_metadata_says_pass_classes(tmp_path, model):
    with pytest.raises(ConfigError, match=r"--classes FILE"):
        KnownToolDetector.from_files(model)
    with pytest.raises(ConfigError, match=r"nope\.txt: the class list does not exist"):
        KnownToolDetector.from_files(model, tmp_path / "nope.txt")


def test_observe_turns_a_box_into_the_tools_world_pose(tmp_path):
    reference = (0.10, 0.07, 0.003)
    frame, box = frame_and_box(placed(BAR, reference, 30.0))
    x1, y1, x2, y2 = box / 2 + [0, 40, 0, 40]  # the image box in the 320 px input
    cut = (x2 - 2, (y1 + y2) / 2, 4, y2 - y1)  # a second box: the same tool's right edge only
    output = yolo_output(
        [((x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1), cut], [0, 0], [0.97, 0.5], num_classes=1
    )
    classes = tmp_path / "bar.txt"
    classes.write_text("test_bar\n")
    model = write_yolo_onnx(tmp_path / "bar.onnx", output)
    detector = KnownToolDetector.from_files(model, classes, kinds={"test_bar": BAR})
    observations = detector.observe(frame)
    best = observations[0]
    assert (best.class_id, best.kind, best.at_border) == (FOREIGN_CLASS_ID_BASE, "test_bar", False)
    assert best.confidence == pytest.approx(0.97)
    assert best.box_xyxy_px.tolist() == pytest.approx(box.tolist())
    assert np.linalg.norm(best.position_m - reference) < 0.003
    assert best.size_m == BAR.dimensions_m and best.yaw_symmetry_deg == 180.0


def test_a_box_touching_the_image_edge_is_at_border(tmp_path):
    frame, box = frame_and_box(placed(BAR, (0.10, 0.07, 0.003), 30.0))
    x1, y1, x2, y2 = box / 2 + [0, 40, 0, 40]
    widened = (x2 / 2, (y1 + y2) / 2, x2, y2 - y1)  # stretched to the image's left edge (x = 0)
    output = yolo_output([widened], [0], [0.97], num_classes=1)
    classes = tmp_path / "bar.txt"
    classes.write_text("test_bar\n")
    detector = KnownToolDetector.from_files(
        write_yolo_onnx(tmp_path / "b.onnx", output), classes, kinds={"test_bar": BAR}
    )
    (seen,) = detector.observe(frame)
    assert seen.at_border and seen.box_xyxy_px[0] == 0.0


def test_observations_carry_the_catalogues_class_ids_whatever_the_models_order(tmp_path):
    reordered = tmp_path / "reordered.txt"
    reordered.write_text("\n".join([*reversed(NAMES), "probe"]))
    model = write_yolo_onnx(tmp_path / "seven.onnx", yolo_output([], [], [], num_classes=7))
    detector = KnownToolDetector.from_files(model, reordered)
    assert detector.link_class_ids == (5, 4, 3, 2, 1, 0, FOREIGN_CLASS_ID_BASE + 6)


def test_a_directory_given_for_a_file_says_so(tmp_path, model):
    with pytest.raises(ConfigError, match="is a directory, not an ONNX model"):
        KnownToolDetector.from_files(tmp_path, tmp_path / "x.txt")
    with pytest.raises(ConfigError, match="is a directory, not a class list"):
        KnownToolDetector.from_files(model, tmp_path)
