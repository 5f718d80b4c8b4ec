"""Training the known-tool detector: ultralytics YOLOv8n from scratch, offline, resumable, exported to ONNX.

`train_detector(data_dir, out_dir, epochs=N)` trains on a `dualtwin dataset` folder (ultralytics' YOLO
layout: `images/{train,val}`, `labels/{train,val}`, `data.yaml`, `dataset.json`), or on several at once
(their training splits together, validated on their held-out splits together: more images without
rewriting a set that exists), and leaves in `out_dir`:

- `run/weights/last.pt`: ultralytics' checkpoint after the last completed epoch, with its optimizer, so
  that a later call with `resume=True` goes on from there (more epochs than one session allows);
- `run/results.csv`: the losses and validation mAP of every epoch;
- `known_tools.onnx`: the last completed epoch's weights (the EMA that ultralytics validates) as ONNX for
  onnxruntime, input `(1, 3, imgsz, imgsz)`, output `(1, 4 + nc, N)` (`perception/known.py` decodes it);
- `known_tools.json`: the model card (`ModelCard`): the classes, how it was made, validation mAP.

Training runs from scratch, since no pretrained weights can be fetched here, or from an ONNX model this
code exported (`init_weights`: the checkpoint that trained it may be gone; `perception/train_init.py`
rebuilds the network from the file), with settings the code sets
itself rather than leaving to the user: no network (`YOLO_OFFLINE=1`, no hub, no font download: a TTF
from matplotlib's own data is put where ultralytics looks for Arial), `pretrained=False`, `amp=False`
(CPU), plots off, an optimizer step every batch (ultralytics accumulates gradients to 64 images: on this
CPU an hour is about 20,000 images, some 300 accumulated steps), and AdamW at a fixed learning rate
(0.001, what ultralytics' `auto` gives six classes). The optimizer is fixed because ultralytics' `auto`
picks SGD or AdamW from the planned number of iterations, which changes when a resumed run asks for more
epochs, and a checkpoint's optimizer state only loads into the optimizer that wrote it.

Stopping and resuming: ultralytics ends a finished run by stripping the optimizer from its checkpoints,
after which it cannot resume. So every stop here (the planned epochs reached, the time budget
`stop_after_s` spent at the end of an epoch, or SIGINT/SIGTERM, taken at the next batch) leaves ultralytics'
loop from a callback before that happens: `last.pt` stays resumable, and a resumed run may ask for more
epochs than it first planned (its checkpoint's planned epoch count is raised; the learning-rate schedule,
linear over the planned epochs, stretches from there). The model exported is always the last completed
epoch's, validated again on the held-out split after training.

`ultralytics` (and with it torch) is the `train` extra only; the detector at run time needs onnxruntime
alone. Without the extra every entry point raises a `DeviceError` naming `pip install 'dualtwin[train]'`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import shutil
import signal
import subprocess
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dualtwin.errors import ConfigError, DeviceError
from dualtwin.runtime.clock import REAL_CLOCK, Clock

TRAIN_EXTRA_MISSING = (
    "training the detector needs ultralytics (and torch), which are not installed: "
    "pip install 'dualtwin[train]' (the detector at run time needs only onnxruntime)"
)
MODEL_NAME = "yolov8n"
ONNX_NAME = "known_tools.onnx"
CARD_NAME = "known_tools.json"
RUN_NAME = "run"
# The keys every model card has (the shipped one, a user's): perception/known.py reads `classes`.
MODEL_CARD_KEYS = (
    "classes",
    "imgsz",
    "data_seed",
    "images_train",
    "images_val",
    "epochs",
    "command",
    "map50",
    "map50_95",
    "commit",
)
_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
_LEARNING_RATE = 0.001  # what ultralytics' `auto` gives AdamW for six classes (0.002 · 5 / (4 + nc))
# From a trained model (--init-weights): about where the from-scratch schedule is at mid-run (linear from
# 0.001 to 1 % over the planned epochs: 0.00056 at epoch 22 of 50), and a one-epoch warm-up that ramps every
# learning rate from zero (ultralytics' default warm-up starts the biases at 0.1, which would undo them).
# Mosaic stays on but for the last third of the epochs (ultralytics closes it for the last 10: a short
# run would have none, and without it the shipped model lost 0.013 mAP50 in two epochs at this rate).
_FINE_TUNE_LEARNING_RATE = 0.0005
INIT_NAME = "init-from-onnx.pt"


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """How to train: planned epochs, image size, batch, seed, data-loader workers, a time budget."""

    epochs: int  # planned in all, over every session (the learning-rate schedule spans them)
    imgsz: int = 320
    batch: int = 16
    seed: int = 0
    workers: int = 2  # data-loader processes (decoding and mosaic); 0 = in the training process
    stop_after_s: float | None = None  # stop at the end of the epoch in which this much time has passed
    learning_rate: float | None = None  # AdamW's lr0; None: _LEARNING_RATE, or _FINE_TUNE_LEARNING_RATE
    opset: int = 17

    def __post_init__(self) -> None:
        if isinstance(self.epochs, bool) or not isinstance(self.epochs, int) or self.epochs < 1:
            raise ConfigError(f"epochs must be a whole number ≥ 1, got {self.epochs!r}")
        if not isinstance(self.imgsz, int) or self.imgsz < 64 or self.imgsz > 1280 or self.imgsz % 32:
            raise ConfigError(
                f"imgsz must be a multiple of 32 (the network's stride) from 64 to 1280, got {self.imgsz!r}"
            )
        if not isinstance(self.batch, int) or self.batch < 1:
            raise ConfigError(f"batch must be a whole number ≥ 1, got {self.batch!r}")
        if not isinstance(self.workers, int) or self.workers < 0:
            raise ConfigError(f"workers must be a whole number ≥ 0, got {self.workers!r}")
        if self.stop_after_s is not None and not self.stop_after_s > 0:
            raise ConfigError(f"stop_after_s must be > 0 (or None for no budget), got {self.stop_after_s!r}")
        if self.learning_rate is not None and not (
            isinstance(self.learning_rate, float) and 0.0 < self.learning_rate <= 0.1
        ):
            raise ConfigError(
                f"learning_rate (lr0) must be a number in (0, 0.1], got {self.learning_rate!r}: "
                f"the default is {_LEARNING_RATE:g} from scratch, {_FINE_TUNE_LEARNING_RATE:g} from a model"
            )
        if not isinstance(self.opset, int) or not 11 <= self.opset <= 21:
            raise ConfigError(f"opset must be an ONNX opset from 11 to 21, got {self.opset!r}")


@dataclass(frozen=True, kw_only=True)
class DatasetInfo:
    """What training needs to know of a `dualtwin dataset` folder, read without ultralytics."""

    data_dir: Path
    images_train: int
    images_val: int
    seed: int | None  # from dataset.json; None where it has none
    command: str | None  # the `dualtwin dataset` command that wrote it, from dataset.json


@dataclass(frozen=True, kw_only=True)
class ModelCard:
    """How a detector was made and how well it did: `known_tools.json` beside the ONNX file.

    The first keys (`MODEL_CARD_KEYS`) are the contract every card keeps; the rest say more.
    """

    classes: tuple[str, ...]  # class id → name, the model's output channels 4.. in this order
    imgsz: int
    data_seed: int | None  # the (first) dataset's
    images_train: int  # of every dataset
    images_val: int
    epochs: int  # completed, over all sessions
    command: str  # the training command (a resumed session continues this same training)
    map50: float  # on the held-out split, of the exported weights
    map50_95: float
    commit: str  # the git commit of the code that trained ("+dirty" when its tree had changes)
    ap50_per_class: dict[str, float]
    epochs_planned: int
    batch: int
    seed: int
    resume_command: str
    data_command: str | None  # the (first) dataset's
    s_per_epoch: float | None  # mean wall time of this session's epochs (validation included)
    init_weights: str | None = None  # the ONNX model training started from (None: from scratch)
    init_epochs: int | None = None  # every epoch that model had had, its own start's too (None: unknown)
    model: str = MODEL_NAME
    datasets: tuple[dict, ...] = ()  # each dataset trained on: dir, seed, images_train, images_val, command
    onnx_opset: int = 17
    onnx_output_shape: tuple[int, ...] = ()
    ultralytics_version: str = ""
    torch_version: str = ""

    def to_json(self) -> dict:
        """Return the card as `known_tools.json` holds it."""
        out = dataclasses.asdict(self)
        out["classes"] = list(self.classes)
        out["onnx_output_shape"] = list(self.onnx_output_shape)
        out["datasets"] = list(self.datasets)
        return out


@dataclass(frozen=True, kw_only=True)
class TrainResult:
    """What one call of `train_detector` did and left behind."""

    card: ModelCard
    onnx_path: Path
    card_path: Path
    checkpoint_path: Path  # last.pt: resume from here
    epochs_this_session: int
    stopped_by: str  # "epochs", "time budget", "signal" or "nothing to train"


def read_dataset(data_dir: Path | str) -> DatasetInfo:
    """Check that data_dir is a `dualtwin dataset` folder and count its images (else a ConfigError)."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise ConfigError(
            f"dataset folder {data_dir} does not exist: write one with `dualtwin dataset --images N --seed S "
            f"--out {data_dir}`"
        )
    if not (data_dir / "data.yaml").is_file():
        raise ConfigError(f"{data_dir} has no data.yaml: it is not a `dualtwin dataset` folder")
    counts = {}
    for split in ("train", "val"):
        images = data_dir / "images" / split
        labels = data_dir / "labels" / split
        if not images.is_dir() or not labels.is_dir():
            raise ConfigError(f"{data_dir} lacks images/{split} or labels/{split} (ultralytics' YOLO layout)")
        counts[split] = sum(1 for p in images.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES)
        if counts[split] == 0:
            raise ConfigError(f"{images} holds no image")
    seed = command = None
    manifest = data_dir / "dataset.json"
    if manifest.is_file():
        try:
            meta = json.loads(manifest.read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{manifest} is not valid JSON: {exc}") from exc
        seed = meta.get("seed") if isinstance(meta.get("seed"), int) else None
        command = meta.get("command") if isinstance(meta.get("command"), str) else None
    return DatasetInfo(
        data_dir=data_dir.resolve(),
        images_train=counts["train"],
        images_val=counts["val"],
        seed=seed,
        command=command,
    )


def _as_dirs(data_dirs: Path | str | Sequence[Path | str]) -> list[Path | str]:
    """One dataset folder or several, as a list."""
    return [data_dirs] if isinstance(data_dirs, (str, Path)) else list(data_dirs)


def read_datasets(data_dirs: Path | str | Sequence[Path | str]) -> tuple[DatasetInfo, ...]:
    """`read_dataset` of one folder or of each of several (none twice; at least one), in their order."""
    dirs = _as_dirs(data_dirs)
    if not dirs:
        raise ConfigError("no dataset given: name a `dualtwin dataset` folder (--data DIR, repeatable)")
    infos = tuple(read_dataset(data_dir) for data_dir in dirs)
    seen: set[Path] = set()
    for info in infos:
        if info.data_dir in seen:
            raise ConfigError(f"dataset {info.data_dir} is given twice: its images would count double")
        seen.add(info.data_dir)
    return infos


def load_ultralytics(config_dir: Path | None = None):
    """Import ultralytics with the offline settings; DeviceError naming the `train` extra when it is missing.

    config_dir: ultralytics' settings folder (`YOLO_CONFIG_DIR`) where the caller has not set one.
    """
    # ultralytics reads these once, when it is first imported.
    os.environ["YOLO_OFFLINE"] = "1"  # no hub, no update checks, no downloads
    if config_dir is not None:
        os.environ.setdefault("YOLO_CONFIG_DIR", str(config_dir))
    try:
        import ultralytics
        from ultralytics.utils import USER_CONFIG_DIR
    except ImportError as exc:
        raise DeviceError(f"{TRAIN_EXTRA_MISSING} ({exc})") from exc
    _place_font(Path(USER_CONFIG_DIR))
    return ultralytics


def _place_font(config_dir: Path) -> None:
    """Put a TTF where ultralytics looks for Arial.ttf, which it would otherwise try to download."""
    target = config_dir / "Arial.ttf"
    if target.is_file():
        return
    import matplotlib  # ultralytics' own dependency; it ships DejaVu fonts

    source = Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf"
    config_dir.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(source, target)


def code_commit() -> str:
    """Return the git commit of this package's source tree, "+dirty" if it has changes, or "unknown"."""
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10
        )
        if head.returncode != 0:
            return "unknown"
        dirty = subprocess.run(
            ["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def train_command(
    data_dir: Path | str | Sequence[Path | str],
    out_dir: Path | str,
    config: TrainConfig,
    *,
    init_weights: Path | str | None = None,
) -> str:
    """Return the `dualtwin train-detector` command line that runs this training (one --data a dataset)."""
    parts = ["dualtwin", "train-detector"]
    for one in _as_dirs(data_dir):
        parts += ["--data", str(one)]
    parts += [
        "--out",
        str(out_dir),
        "--epochs",
        str(config.epochs),
        "--imgsz",
        str(config.imgsz),
        "--batch",
        str(config.batch),
        "--seed",
        str(config.seed),
        "--workers",
        str(config.workers),
    ]
    if init_weights is not None:
        parts += ["--init-weights", str(init_weights)]
    if config.learning_rate is not None:
        parts += ["--lr0", repr(config.learning_rate)]
    return shlex.join(parts)


class _StopTraining(Exception):  # noqa: N818  (a control-flow signal, not an error)
    """Raised from an ultralytics callback to leave its loop before it strips the checkpoint's optimizer."""

    def __init__(self, why: str) -> None:
        super().__init__(why)
        self.why = why


class _StopRequests:
    """SIGINT and SIGTERM as a flag that the training loop reads at the next batch (never mid-save)."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> _StopRequests:
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, self._on_signal)
        return self

    def _on_signal(self, signum, frame) -> None:
        self.requested = True

    def __exit__(self, *exc) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)


def _close_loaders(trainer) -> None:
    """Shut down the data-loader workers of a trainer left by `_StopTraining` (ultralytics' own end does)."""
    for loader in (getattr(trainer, "train_loader", None), getattr(trainer, "test_loader", None)):
        if hasattr(loader, "close"):
            loader.close()


def _checkpoint_epochs(last_pt: Path) -> tuple[int, int, bool]:
    """Return (completed epochs, planned epochs, resumable) of an ultralytics checkpoint."""
    import torch

    ckpt = torch.load(last_pt, map_location="cpu", weights_only=False)
    planned = int(ckpt.get("train_args", {}).get("epochs", 0))
    epoch = int(ckpt.get("epoch", -1))
    resumable = epoch >= 0 and ckpt.get("optimizer") is not None
    completed = epoch + 1 if epoch >= 0 else planned
    return completed, planned, resumable


def _plan_more_epochs(last_pt: Path, epochs: int) -> None:
    """Raise the planned epoch count stored in a resumable checkpoint (ultralytics' resume keeps its own)."""
    import torch

    ckpt = torch.load(last_pt, map_location="cpu", weights_only=False)
    ckpt["train_args"]["epochs"] = epochs
    tmp = last_pt.with_suffix(".tmp")
    torch.save(ckpt, tmp)
    tmp.replace(last_pt)


def _dataset_classes(info: DatasetInfo) -> tuple[tuple[str, ...], dict]:
    """Return a dataset's class names (id order) and its data.yaml (ConfigError without `names`)."""
    import yaml  # ultralytics' dependency

    data = yaml.safe_load((info.data_dir / "data.yaml").read_text())
    if not isinstance(data, dict) or "names" not in data:
        raise ConfigError(f"{info.data_dir / 'data.yaml'} has no `names` (the class list)")
    names = data["names"]
    classes = tuple(names[i] for i in sorted(names)) if isinstance(names, dict) else tuple(names)
    return classes, data


def _write_data_yaml(infos: Sequence[DatasetInfo], out_dir: Path) -> tuple[Path, tuple[str, ...]]:
    """Write the data.yaml the run trains on (absolute paths); return it and the class names.

    One dataset: a copy of its data.yaml with an absolute `path`. Several: their splits as lists of
    absolute folders (ultralytics concatenates them), once every dataset has the first one's classes.
    """
    import yaml

    classes, first = _dataset_classes(infos[0])
    splits: dict[str, list[str]] = {"train": [], "val": []}
    for info in infos:
        names, data = _dataset_classes(info)
        if names != classes:
            raise ConfigError(
                f"{info.data_dir} has the classes {list(names)}, {infos[0].data_dir} has {list(classes)}: "
                "datasets trained together must have the same classes in the same order"
            )
        for split, folders in splits.items():
            folders.append(str(info.data_dir / data.get(split, f"images/{split}")))
    if len(infos) == 1:  # the dataset's own (relative) entries under its absolute `path`
        resolved_splits: dict = {split: first.get(split, f"images/{split}") for split in splits}
    else:
        resolved_splits = splits
    resolved = {
        "path": str(infos[0].data_dir),
        **resolved_splits,
        "names": dict(enumerate(classes)),
    }
    out = out_dir / "data.yaml"
    out.write_text(yaml.safe_dump(resolved, sort_keys=False))
    return out, classes


def _model_yaml(out_dir: Path, nc: int) -> Path:
    """Write ultralytics' YOLOv8 model file at the n scale for nc classes (its name picks the scale)."""
    import yaml
    from ultralytics.utils import ROOT

    spec = yaml.safe_load((Path(ROOT) / "cfg" / "models" / "v8" / "yolov8.yaml").read_text())
    spec["nc"] = nc
    spec["scale"] = "n"
    path = out_dir / "yolov8n.yaml"
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


def _start_from_onnx(
    init_weights: Path | str,
    model_yaml: Path,
    info: DatasetInfo,
    classes: tuple[str, ...],
    config: TrainConfig,
    out_dir: Path,
    say: Callable[[str], None],
) -> Path:
    """Write the checkpoint a run starts from when it starts from an ONNX model; return its path."""
    from dualtwin.perception.train_init import CALIBRATION_IMAGES, checkpoint_from_onnx

    images = sorted(
        path
        for path in (info.data_dir / "images" / "train").iterdir()
        if path.suffix.lower() in _IMAGE_SUFFIXES
    )
    step = max(1, len(images) // CALIBRATION_IMAGES)  # spread over the whole split, the same every time
    start = checkpoint_from_onnx(
        init_weights,
        model_yaml,
        classes,
        images[::step][:CALIBRATION_IMAGES],
        out_dir / INIT_NAME,
        imgsz=config.imgsz,
    )
    say(
        f"starting from {start.onnx_path} ({start.tensors} tensors; against onnxruntime its class "
        f"scores differ by {start.max_score_difference:.1g} at most, "
        f"its boxes by {start.max_box_difference_px:.1g} px)"
    )
    return start.path


def _card_epochs(onnx_path: Path) -> int | None:
    """Return every epoch the model beside an ONNX file had had, from its card (`X.json` for `X.onnx`).

    A model fine-tuned from another counts that one's too (`epochs + init_epochs`), so a chain of runs
    keeps its whole history; None without a card or with an unreadable count.
    """
    try:
        card = json.loads(onnx_path.with_suffix(".json").read_text())
        epochs, before = card.get("epochs"), card.get("init_epochs") or 0  # null: trained from scratch
    except (OSError, ValueError, AttributeError):
        return None
    if not all(isinstance(count, int) and not isinstance(count, bool) for count in (epochs, before)):
        return None
    return epochs + before


def validate_weights(
    weights: Path,
    data_yaml: Path,
    classes: tuple[str, ...],
    *,
    imgsz: int,
    batch: int,
    workers: int,
    out_dir: Path,
) -> tuple[float, float, dict[str, float]]:
    """Return (mAP50, mAP50-95, AP50 per class name) of weights on the dataset's held-out split."""
    from ultralytics import YOLO

    metrics = YOLO(str(weights)).val(
        data=str(data_yaml),
        split="val",
        imgsz=imgsz,
        batch=batch,
        workers=workers,
        device="cpu",
        plots=False,
        project=str(out_dir),
        name="val",
        exist_ok=True,
        verbose=False,
    )
    box = metrics.box
    per_class = {name: 0.0 for name in classes}  # a class with no instance in the split scores 0
    for index, ap50 in zip(box.ap_class_index, box.ap50, strict=True):
        per_class[classes[int(index)]] = round(float(ap50), 4)
    return round(float(box.map50), 4), round(float(box.map), 4), per_class


def export_onnx(weights: Path, out_path: Path, *, imgsz: int, opset: int, nc: int) -> tuple[int, ...]:
    """Export ultralytics weights to ONNX at out_path, check it on onnxruntime, return its output shape."""
    from ultralytics import YOLO

    exported = YOLO(str(weights)).export(
        format="onnx", imgsz=imgsz, opset=opset, simplify=True, dynamic=False, half=False, device="cpu"
    )
    shutil.copyfile(exported, out_path)
    import numpy as np
    import onnxruntime

    session = onnxruntime.InferenceSession(str(out_path), providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    output = session.run(None, {name: np.zeros((1, 3, imgsz, imgsz), np.float32)})[0]
    if output.ndim != 3 or output.shape[:2] != (1, 4 + nc):
        raise DeviceError(f"{out_path}: the exported model's output is {output.shape}, not (1, {4 + nc}, N)")
    return tuple(int(n) for n in output.shape)


def train_detector(
    data_dir: Path | str | Sequence[Path | str],
    out_dir: Path | str,
    *,
    epochs: int,
    imgsz: int = 320,
    batch: int = 16,
    resume: bool = True,
    seed: int = 0,
    workers: int = 2,
    stop_after_s: float | None = None,
    init_weights: Path | str | None = None,
    learning_rate: float | None = None,
    command: str | None = None,
    clock: Clock = REAL_CLOCK,
    progress: Callable[[str], None] | None = None,
) -> TrainResult:
    """Train (or resume) YOLOv8n on `dualtwin dataset` folders, export ONNX and write the model card.

    data_dir: one dataset folder or several (trained on together, validated on their held-out splits
    together; a resumed run must name the same ones).
    resume: go on from `out_dir/run/weights/last.pt` where it exists (False and a checkpoint there: a
    ConfigError, so that a run is never overwritten by mistake). `epochs` is the planned total over all
    sessions; a resumed run that reached it only validates and exports again. init_weights: an ONNX
    export of YOLOv8n with the data's classes (the shipped model, an earlier run's) to start from instead
    of random weights (perception/train_init.py; used only when the run is new, not when it resumes).
    learning_rate: AdamW's initial rate (default: 0.001 from scratch, 0.0005 from init_weights; a resumed
    run keeps its checkpoint's). command: what the card records as the training command (default: the
    `dualtwin train-detector` line for these arguments).
    """
    config = TrainConfig(
        epochs=epochs,
        imgsz=imgsz,
        batch=batch,
        seed=seed,
        workers=workers,
        stop_after_s=stop_after_s,
        learning_rate=learning_rate,
    )
    infos = read_datasets(data_dir)
    info = infos[0]  # its training images calibrate a start from ONNX; its seed is the card's data_seed
    if init_weights is not None and not Path(init_weights).is_file():
        raise ConfigError(
            f"--init-weights {init_weights} is not a file: give an exported YOLOv8n .onnx (the shipped "
            "src/dualtwin/assets/detector/known_tools.onnx, or an earlier run's known_tools.onnx)"
        )
    command = command or train_command(data_dir, out_dir, config, init_weights=init_weights)
    commit = code_commit()  # now: the tree may change while a long run trains
    out_dir = Path(out_dir).resolve()
    last_pt = out_dir / RUN_NAME / "weights" / "last.pt"
    if last_pt.exists() and not resume:
        raise ConfigError(
            f"{out_dir} already holds a training run ({last_pt}): resume it (--resume) or choose "
            "another --out"
        )
    say = progress or (lambda text: None)
    out_dir.mkdir(parents=True, exist_ok=True)
    ultralytics = load_ultralytics(out_dir / "ultralytics-settings")
    from ultralytics import YOLO

    data_yaml, classes = _write_data_yaml(infos, out_dir)
    epochs_before = 0
    stopped_by = "epochs"
    if last_pt.exists():
        epochs_before, planned, resumable = _checkpoint_epochs(last_pt)
        if epochs_before >= config.epochs:
            stopped_by = "nothing to train"
            say(f"{last_pt} has {epochs_before} epochs, as many as planned ({config.epochs}): exporting it")
        elif not resumable:
            raise ConfigError(
                f"{last_pt} holds a finished ultralytics run without its optimizer: it cannot be resumed; "
                f"train into another --out"
            )
        elif planned != config.epochs:
            _plan_more_epochs(last_pt, config.epochs)
    started_s = clock.now()
    epochs_done = epochs_before
    if stopped_by != "nothing to train":
        stops = _StopRequests()

        def on_batch_end(trainer) -> None:
            if stops.requested:
                raise _StopTraining("signal")

        def on_epoch_end(trainer) -> None:
            nonlocal epochs_done
            epochs_done = trainer.epoch + 1
            metrics = trainer.metrics or {}
            say(
                f"epoch {epochs_done}/{config.epochs}: mAP50 {metrics.get('metrics/mAP50(B)', 0.0):.3f}, "
                f"mAP50-95 {metrics.get('metrics/mAP50-95(B)', 0.0):.3f} "
                f"({clock.now() - started_s:.0f} s this session)"
            )
            if epochs_done >= config.epochs:
                raise _StopTraining("epochs")
            if stops.requested:
                raise _StopTraining("signal")
            if config.stop_after_s is not None and clock.now() - started_s >= config.stop_after_s:
                raise _StopTraining("time budget")

        if last_pt.exists():
            model = YOLO(str(last_pt))
            train_args: dict[str, Any] = {
                "resume": str(last_pt),
                "data": str(data_yaml),  # the dataset may have moved since
                "save_dir": str(out_dir / RUN_NAME),  # and the run too (its checkpoint holds the old path)
                "workers": config.workers,
                "plots": False,
            }
            say(f"resuming {last_pt} at epoch {epochs_before + 1} of {config.epochs}")
        else:
            model_yaml = _model_yaml(out_dir, len(classes))
            start_args: dict[str, Any] = {"pretrained": False, "lr0": config.learning_rate or _LEARNING_RATE}
            if init_weights is None:
                model = YOLO(str(model_yaml), task="detect")
            else:
                model = YOLO(
                    str(_start_from_onnx(init_weights, model_yaml, info, classes, config, out_dir, say))
                )
                # pretrained=True: ultralytics takes the weights of the checkpoint the model was loaded from
                start_args = {
                    "pretrained": True,
                    "lr0": config.learning_rate or _FINE_TUNE_LEARNING_RATE,
                    "warmup_epochs": 1.0,
                    "warmup_bias_lr": 0.0,
                    "close_mosaic": max(1, config.epochs // 3),  # mosaic but for the last third
                }
            train_args = {
                "data": str(data_yaml),
                "epochs": config.epochs,
                "imgsz": config.imgsz,
                "batch": config.batch,
                "seed": config.seed,
                "workers": config.workers,
                "device": "cpu",
                "amp": False,
                "optimizer": "AdamW",
                **start_args,
                "nbs": config.batch,  # an optimizer step every batch (module doc)
                "patience": 0,  # no early stop: the planned epochs are what the card reports
                "plots": False,
                "project": str(out_dir),
                "name": RUN_NAME,
                "exist_ok": True,
            }
        model.add_callback("on_train_batch_end", on_batch_end)
        model.add_callback("on_fit_epoch_end", on_epoch_end)
        with stops:
            try:
                model.train(**train_args)
            except _StopTraining as stop:
                stopped_by = stop.why
                _close_loaders(model.trainer)
        if not last_pt.exists():
            raise DeviceError(
                f"training stopped ({stopped_by}) before its first epoch ended: nothing to export"
            )
    train_s = clock.now() - started_s
    epochs_now = epochs_done - epochs_before
    epochs_done = _checkpoint_epochs(last_pt)[0]
    say(f"validating {last_pt} ({epochs_done} epochs) on the held-out split")
    map50, map50_95, per_class = validate_weights(
        last_pt,
        data_yaml,
        classes,
        imgsz=config.imgsz,
        batch=config.batch,
        workers=config.workers,
        out_dir=out_dir,
    )
    onnx_path = out_dir / ONNX_NAME
    output_shape = export_onnx(last_pt, onnx_path, imgsz=config.imgsz, opset=config.opset, nc=len(classes))
    import torch

    card = ModelCard(
        classes=classes,
        imgsz=config.imgsz,
        data_seed=info.seed,
        images_train=sum(one.images_train for one in infos),
        images_val=sum(one.images_val for one in infos),
        epochs=epochs_done,
        command=command,
        map50=map50,
        map50_95=map50_95,
        commit=commit,
        ap50_per_class=per_class,
        epochs_planned=config.epochs,
        batch=config.batch,
        seed=config.seed,
        resume_command=f"{command} --resume",
        data_command=info.command,
        s_per_epoch=round(train_s / epochs_now, 1) if epochs_now > 0 else None,
        init_weights=None if init_weights is None else str(init_weights),
        init_epochs=None if init_weights is None else _card_epochs(Path(init_weights)),
        datasets=tuple(
            {
                "dir": str(one.data_dir),
                "seed": one.seed,
                "images_train": one.images_train,
                "images_val": one.images_val,
                "command": one.command,
            }
            for one in infos
        ),
        onnx_opset=config.opset,
        onnx_output_shape=output_shape,
        ultralytics_version=ultralytics.__version__,
        torch_version=torch.__version__,
    )
    card_path = out_dir / CARD_NAME
    card_path.write_text(json.dumps(card.to_json(), indent=2) + "\n")
    say(f"wrote {onnx_path} and {card_path}: mAP50 {map50:.3f}, mAP50-95 {map50_95:.3f}")
    return TrainResult(
        card=card,
        onnx_path=onnx_path,
        card_path=card_path,
        checkpoint_path=last_pt,
        epochs_this_session=epochs_now,
        stopped_by=stopped_by,
    )
