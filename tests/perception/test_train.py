"""Training the known-tool detector: argument checks, the missing extra, and one tiny real training run."""

import importlib.util
import json
import os
import signal
import sys

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from dualtwin.cli import app
from dualtwin.errors import ConfigError, DeviceError
from dualtwin.perception.train import (
    MODEL_CARD_KEYS,
    TrainConfig,
    _StopRequests,
    _write_data_yaml,
    read_dataset,
    read_datasets,
    train_command,
    train_detector,
)

CLASSES = ("scalpel", "forceps", "scissors", "needle_driver", "retractor", "suction_tip")
runner = CliRunner()


def write_tiny_dataset(root, *, train=6, val=3, seed=0):
    """A `dualtwin dataset`-shaped folder: grey 320×240 images with one bright box per class drawn."""
    rng = np.random.default_rng(seed)
    for split, count in (("train", train), ("val", val)):
        (root / "images" / split).mkdir(parents=True)
        (root / "labels" / split).mkdir(parents=True)
        for index in range(count):
            image = np.full((240, 320, 3), 90, np.uint8)
            lines = []
            for class_id in range(len(CLASSES)):
                w, h = 20 + 8 * class_id, 12 + 3 * class_id
                x0, y0 = int(rng.integers(0, 320 - w)), int(rng.integers(0, 240 - h))
                image[y0 : y0 + h, x0 : x0 + w] = 200
                cx, cy = (x0 + w / 2) / 320, (y0 + h / 2) / 240
                lines.append(f"{class_id} {cx:.6f} {cy:.6f} {w / 320:.6f} {h / 240:.6f}")
            Image.fromarray(image).save(root / "images" / split / f"{index:06d}.jpg")
            (root / "labels" / split / f"{index:06d}.txt").write_text("\n".join(lines) + "\n")
    names = "".join(f"  {i}: {name}\n" for i, name in enumerate(CLASSES))
    (root / "data.yaml").write_text(f"path: {root}\ntrain: images/train\nval: images/val\nnames:\n{names}")
    (root / "dataset.json").write_text(json.dumps({"seed": seed, "command": "dualtwin dataset --images 9"}))
    return root


@pytest.mark.parametrize(
    "field, value",
    [
        ("epochs", 0),
        ("epochs", 1.5),
        ("imgsz", 300),
        ("imgsz", 32),
        ("batch", 0),
        ("workers", -1),
        ("stop_after_s", 0.0),
        ("opset", 9),
        ("learning_rate", 0.0),
        ("learning_rate", 0.5),
        ("learning_rate", 1),
    ],
)
def test_train_config_refuses_bad_values_naming_the_field(field, value):
    kwargs = {"epochs": 1, field: value}
    with pytest.raises(ConfigError, match=field):
        TrainConfig(**kwargs)


def test_read_dataset_counts_images_and_reads_the_seed(tmp_path):
    info = read_dataset(write_tiny_dataset(tmp_path / "data", train=4, val=2, seed=7))
    assert (info.images_train, info.images_val, info.seed) == (4, 2, 7)
    assert info.command == "dualtwin dataset --images 9"


def test_read_dataset_says_what_is_missing(tmp_path):
    with pytest.raises(ConfigError, match="dualtwin dataset --images"):
        read_dataset(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="data.yaml"):
        read_dataset(tmp_path / "empty")
    data = write_tiny_dataset(tmp_path / "data")
    for image in (data / "images" / "val").iterdir():
        image.unlink()
    with pytest.raises(ConfigError, match="holds no image"):
        read_dataset(data)


def test_several_datasets_train_together_with_the_same_classes_once_each(tmp_path):
    import yaml

    first = write_tiny_dataset(tmp_path / "a", train=4, val=2, seed=1)
    second = write_tiny_dataset(tmp_path / "b", train=3, val=1, seed=2)
    infos = read_datasets([first, second])
    assert [(info.seed, info.images_train, info.images_val) for info in infos] == [(1, 4, 2), (2, 3, 1)]
    assert read_datasets(first) == infos[:1]
    data_yaml, classes = _write_data_yaml(infos, tmp_path)
    data = yaml.safe_load(data_yaml.read_text())
    assert classes == CLASSES and data["names"] == dict(enumerate(CLASSES))
    assert data["train"] == [str(first.resolve() / "images/train"), str(second.resolve() / "images/train")]
    assert data["val"] == [str(first.resolve() / "images/val"), str(second.resolve() / "images/val")]
    one = yaml.safe_load(_write_data_yaml(infos[:1], tmp_path)[0].read_text())
    assert (one["path"], one["train"], one["val"]) == (str(first.resolve()), "images/train", "images/val")

    with pytest.raises(ConfigError, match="given twice"):
        read_datasets([first, tmp_path / "a" / ".." / "a"])
    with pytest.raises(ConfigError, match="no dataset given"):
        read_datasets([])
    names = (second / "data.yaml").read_text().replace("0: scalpel", "0: lancet")
    (second / "data.yaml").write_text(names)
    with pytest.raises(ConfigError, match="must have the same classes"):
        _write_data_yaml(read_datasets([first, second]), tmp_path)
    command = train_command([first, second], "o", TrainConfig(epochs=2))
    assert command.startswith(f"dualtwin train-detector --data {first} --data {second} --out o ")


def test_an_existing_run_is_not_overwritten_without_resume(tmp_path):
    data = write_tiny_dataset(tmp_path / "data")
    last = tmp_path / "out" / "run" / "weights" / "last.pt"
    last.parent.mkdir(parents=True)
    last.write_bytes(b"a checkpoint")
    with pytest.raises(ConfigError, match="--resume"):
        train_detector(data, tmp_path / "out", epochs=1, resume=False)


def test_init_weights_that_are_not_a_file_are_refused_before_training(tmp_path):
    data = write_tiny_dataset(tmp_path / "data")
    with pytest.raises(ConfigError, match="--init-weights .*nowhere.onnx is not a file"):
        train_detector(data, tmp_path / "out", epochs=1, init_weights=tmp_path / "nowhere.onnx")
    assert not (tmp_path / "out").exists()


def test_without_ultralytics_the_error_names_the_train_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ultralytics", None)  # import ultralytics now raises ImportError
    data = write_tiny_dataset(tmp_path / "data")
    with pytest.raises(DeviceError, match=r"pip install 'dualtwin\[train\]'"):
        train_detector(data, tmp_path / "out", epochs=1)
    result = runner.invoke(
        app, ["train-detector", "--data", str(data), "--out", str(tmp_path / "out"), "--epochs", "1"]
    )
    assert result.exit_code == 2
    assert "pip install 'dualtwin[train]'" in result.output


def test_cli_help_and_bad_epochs(tmp_path):
    result = runner.invoke(app, ["train-detector", "--help"])
    assert result.exit_code == 0
    for flag in ("--data", "--out", "--epochs", "--resume", "--imgsz", "--batch", "--stop-after-min"):
        assert flag in result.output
    assert "repeat it" in result.output  # several datasets together
    data = write_tiny_dataset(tmp_path / "data")
    result = runner.invoke(
        app, ["train-detector", "--data", str(data), "--out", str(tmp_path), "--epochs", "0"]
    )
    assert result.exit_code == 2
    assert "epochs must be" in result.output


def test_the_recorded_command_trains_the_same_run():
    command = train_command("/d", "out dir", TrainConfig(epochs=30, batch=8))
    assert command == (
        "dualtwin train-detector --data /d --out 'out dir' --epochs 30 --imgsz 320 --batch 8 --seed 0 "
        "--workers 2"
    )


def test_the_recorded_command_keeps_a_chosen_learning_rate():
    command = train_command("/d", "o", TrainConfig(epochs=6, learning_rate=0.00015), init_weights="m.onnx")
    assert command.endswith("--workers 2 --init-weights m.onnx --lr0 0.00015")


def test_sigterm_becomes_a_stop_request_and_the_handler_is_restored():
    before = signal.getsignal(signal.SIGTERM)
    with _StopRequests() as stops:
        assert not stops.requested
        os.kill(os.getpid(), signal.SIGTERM)
        assert stops.requested
    assert signal.getsignal(signal.SIGTERM) is before


@pytest.mark.slow
@pytest.mark.skipif(
    importlib.util.find_spec("ultralytics") is None,
    reason="ultralytics is not installed (the `train` extra: pip install 'dualtwin[train]')",
)
def test_tiny_training_stops_on_its_budget_resumes_and_exports_onnx(tmp_path, monkeypatch):
    # ultralytics keeps the settings folder it was first imported with: not in the run that moves below
    monkeypatch.setenv("YOLO_CONFIG_DIR", str(tmp_path / "ultralytics-settings"))
    data = write_tiny_dataset(tmp_path / "data")
    out = tmp_path / "out"
    kwargs = {"epochs": 2, "imgsz": 64, "batch": 3, "workers": 0}
    first = train_detector(data, out, stop_after_s=1e-3, **kwargs)  # any epoch outlasts the budget
    assert (first.stopped_by, first.card.epochs, first.epochs_this_session) == ("time budget", 1, 1)

    moved = tmp_path / "moved"  # a later session may find the run elsewhere
    out.rename(moved)
    out = moved
    second = train_detector(data, out, resume=True, **kwargs)
    assert (second.stopped_by, second.card.epochs, second.epochs_this_session) == ("epochs", 2, 1)
    assert not (tmp_path / "out").exists()
    assert len((out / "run" / "results.csv").read_text().splitlines()) == 1 + 2  # header, two epochs
    card = json.loads(second.card_path.read_text())
    assert set(MODEL_CARD_KEYS) <= set(card)
    assert card["classes"] == list(CLASSES)
    assert (card["imgsz"], card["data_seed"], card["images_train"], card["images_val"]) == (64, 0, 6, 3)
    assert card["command"].startswith("dualtwin train-detector --data ")
    assert card["resume_command"] == card["command"] + " --resume"
    assert 0.0 <= card["map50_95"] <= card["map50"] <= 1.0
    assert set(card["ap50_per_class"]) == set(CLASSES)

    import onnxruntime

    session = onnxruntime.InferenceSession(str(second.onnx_path), providers=["CPUExecutionProvider"])
    output = session.run(None, {session.get_inputs()[0].name: np.zeros((1, 3, 64, 64), np.float32)})[0]
    # 4 box values + 6 class scores for each of 8² + 4² + 2² anchors (strides 8, 16, 32)
    assert output.shape == (1, 10, 84) == tuple(card["onnx_output_shape"])

    again = train_detector(data, out, resume=True, **kwargs)  # as many epochs as planned: export only
    assert (again.stopped_by, again.card.epochs, again.epochs_this_session) == ("nothing to train", 2, 0)

    more = train_detector(data, out, resume=True, **{**kwargs, "epochs": 3})  # a later session plans more
    assert (more.stopped_by, more.card.epochs) == ("epochs", 3)

    # a new run from the exported model (its checkpoint gone): the same network, then trained on
    from dualtwin.perception.train_init import checkpoint_from_onnx

    images = sorted((data / "images" / "train").glob("*.jpg"))
    rebuilt = checkpoint_from_onnx(
        more.onnx_path, out / "yolov8n.yaml", CLASSES, images, tmp_path / "rebuilt.pt", imgsz=64
    )
    assert rebuilt.classes == 6 and rebuilt.tensors > 100
    assert rebuilt.max_score_difference <= 1e-3 and rebuilt.max_box_difference_px <= 0.05
    with pytest.raises(ConfigError, match="detects 6 classes and the training data has 2"):
        checkpoint_from_onnx(
            more.onnx_path, out / "yolov8n.yaml", CLASSES[:2], images, tmp_path / "x.pt", imgsz=64
        )
    with pytest.raises(ConfigError, match="is not an ONNX model"):
        checkpoint_from_onnx(images[0], out / "yolov8n.yaml", CLASSES, images, tmp_path / "x.pt", imgsz=64)
    started = train_detector(data, tmp_path / "from-onnx", init_weights=more.onnx_path, **kwargs)
    assert (started.stopped_by, started.card.epochs, started.card.init_epochs) == ("epochs", 2, 3)
    assert started.card.init_weights == str(more.onnx_path)
    assert started.card.command.endswith(f"--init-weights {more.onnx_path}")
    # a chain of runs keeps its whole history: 3 epochs, then 2 from that model, then from this one,
    # which trains on a second dataset beside the first
    more_data = write_tiny_dataset(tmp_path / "more-data", train=4, val=2, seed=5)
    chained = train_detector(
        [data, more_data], tmp_path / "chained", init_weights=started.onnx_path, **kwargs
    )
    assert (chained.card.epochs, chained.card.init_epochs) == (2, 5)
    assert (chained.card.images_train, chained.card.images_val, chained.card.data_seed) == (10, 5, 0)
    card = json.loads(chained.card_path.read_text())
    assert [(one["dir"], one["seed"], one["images_train"]) for one in card["datasets"]] == [
        (str(data.resolve()), 0, 6),
        (str(more_data.resolve()), 5, 4),
    ]
    assert f"--data {data} --data {more_data} " in card["command"]


def test_the_shipped_model_matches_its_card_and_the_catalogue():
    from dualtwin.perception.known import DEFAULT_CLASSES_PATH, DEFAULT_MODEL_PATH, KnownToolDetector
    from dualtwin.twin.tools import CLASS_NAMES

    card = json.loads(DEFAULT_CLASSES_PATH.read_text())
    assert set(MODEL_CARD_KEYS) <= set(card)
    assert tuple(card["classes"]) == CLASS_NAMES
    assert card["imgsz"] == 320 and card["onnx_output_shape"] == [1, 4 + len(CLASS_NAMES), 2100]
    detector = KnownToolDetector.from_files(DEFAULT_MODEL_PATH, DEFAULT_CLASSES_PATH)
    assert detector.class_names == CLASS_NAMES
