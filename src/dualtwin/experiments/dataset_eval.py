"""`dualtwin eval dataset`: a known-tool detector on a `dualtwin dataset` folder's split, by box size.

The images are those training validates on (the held-out split, by default), read from the folder, with
their YOLO labels as the truth, and the detector is the run-time one (onnxruntime, `perception/known.py`'s
decoding and NMS at `conf_threshold` 0.001, as ultralytics validates): no torch is needed, so a model is
scored where it runs. Scored (experiments/detection_map.py):

- mAP50, mAP50-95 and AP50 per class, over the whole split;
- `map50_class_agnostic`: every box and truth of one class, so that a box put on the right tool with the
  wrong name counts; what it gains over `map50` is what confusion between the tools costs;
- `by_size`: mAP50 of the truths whose box side (√(w·h), in the image's pixels) lies in each of
  `SIZE_BUCKETS_PX`, the others ignored as COCO ignores its crowd boxes: a detection whose best match
  (same class, IoU ≥ 0.5) is an ignored truth is neither a true nor a false positive.

The figures depend on the images, the labels and the weights only: the same folder and model give the
same numbers on any machine (onnxruntime on the CPU, one thread).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from dualtwin.errors import ConfigError
from dualtwin.experiments.detection_map import ScoredBox, TruthBox, mean_average_precision
from dualtwin.perception.known import KnownToolDetector
from dualtwin.perception.yolo import box_iou, decode_yolov8

SIZE_BUCKETS_PX: tuple[tuple[float, float], ...] = ((0.0, 16.0), (16.0, 32.0), (32.0, math.inf))
MAP_CONF_THRESHOLD = 0.001  # what ultralytics validates at: the whole precision-recall curve
IGNORE_IOU = 0.5
_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")


@dataclass(frozen=True)
class DatasetEvalReport:
    """What `dualtwin eval dataset --json` writes (`to_json`)."""

    images: int
    truth_boxes: int
    map50: float
    map50_95: float
    ap50_per_class: dict[str, float]
    map50_class_agnostic: float
    by_size: dict[str, dict[str, float | int | None]]  # bucket label → truth_boxes, map50

    def to_json(self) -> dict:
        """Return the figures (NaN, where a bucket or class has no truth, as null)."""
        return {
            "images": self.images,
            "truth_boxes": self.truth_boxes,
            "map50": _number(self.map50),
            "map50_95": _number(self.map50_95),
            "ap50_per_class": {name: _number(ap) for name, ap in self.ap50_per_class.items()},
            "map50_class_agnostic": _number(self.map50_class_agnostic),
            "by_size": self.by_size,
        }


def _number(x: float) -> float | None:
    return None if math.isnan(x) else round(float(x), 4)


def bucket_label(low: float, high: float) -> str:
    """Return a size bucket's key: "<16", "16-32", ">=32" (box side in pixels)."""
    if low == 0:
        return f"<{high:g}"
    if math.isinf(high):
        return f">={low:g}"
    return f"{low:g}-{high:g}"


def dataset_class_names(data_dir: Path) -> tuple[str, ...]:
    """Return a `dualtwin dataset` folder's class names, in class-id order, from its dataset.json."""
    if not data_dir.is_dir():
        raise ConfigError(
            f"dataset folder {data_dir} does not exist: write one with `dualtwin dataset --images N --seed S "
            f"--out {data_dir}`"
        )
    manifest = data_dir / "dataset.json"
    try:
        names = json.loads(manifest.read_text()).get("class_names")
    except OSError as exc:
        raise ConfigError(
            f"{manifest} cannot be read ({exc}): give a folder that `dualtwin dataset` wrote"
        ) from None
    except ValueError as exc:
        raise ConfigError(f"{manifest} is not valid JSON: {exc}") from None
    if not (isinstance(names, list) and names and all(isinstance(n, str) for n in names)):
        raise ConfigError(f"{manifest} has no class_names list: it was not written by `dualtwin dataset`")
    return tuple(names)


def read_split_truths(data_dir: Path, split: str) -> list[tuple[Path, np.ndarray]]:
    """Return each image of the split with its labels: rows of (class id, cx, cy, w, h), YOLO's form,
    normalised to the image (`pixel_boxes` makes them pixels); an image without a label file is a
    background image (no row). A label line that is not five numbers is a ConfigError naming it.
    """
    images_dir, labels_dir = data_dir / "images" / split, data_dir / "labels" / split
    if not images_dir.is_dir():
        raise ConfigError(f"{images_dir} does not exist: {data_dir} has no {split!r} split")
    images = sorted(p for p in images_dir.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES)
    if not images:
        raise ConfigError(f"{images_dir} holds no image")
    out = []
    for path in images:
        label = labels_dir / f"{path.stem}.txt"
        rows = []
        if label.is_file():
            for number, line in enumerate(label.read_text().splitlines(), start=1):
                if not line.strip():
                    continue
                values = line.split()
                try:
                    rows.append([float(v) for v in values])
                except ValueError:
                    values = []
                if len(values) != 5:
                    raise ConfigError(f"{label}:{number}: {line!r} is not a YOLO label (class cx cy w h)")
        out.append((path, np.array(rows, float).reshape(-1, 5)))
    return out


def pixel_boxes(labels: np.ndarray, width: int, height: int) -> np.ndarray:
    """Return YOLO label rows (class, cx, cy, w, h, normalised) as x1 y1 x2 y2 boxes in pixels."""
    cx, cy, w, h = labels[:, 1] * width, labels[:, 2] * height, labels[:, 3] * width, labels[:, 4] * height
    return np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)


def _read_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ConfigError(f"{path} cannot be read as an image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _map50_of_bucket(
    detections: Sequence[ScoredBox],
    truths: Sequence[TruthBox],
    sides: np.ndarray,
    low: float,
    high: float,
    nc: int,
) -> tuple[int, float]:
    inside = (sides >= low) & (sides < high)
    kept = [t for t, keep in zip(truths, inside, strict=True) if keep]
    boxes: dict[tuple[int, int, bool], list[np.ndarray]] = {}
    for truth, keep in zip(truths, inside, strict=True):
        boxes.setdefault((truth.image_id, truth.class_id, bool(keep)), []).append(truth.box_xyxy)
    scored = []
    for det in detections:
        ignored = boxes.get((det.image_id, det.class_id, False))
        if ignored:
            best_ignored = float(box_iou(det.box_xyxy, np.array(ignored)).max())
            own = boxes.get((det.image_id, det.class_id, True))
            best_kept = float(box_iou(det.box_xyxy, np.array(own)).max()) if own else 0.0
            if best_ignored >= IGNORE_IOU and best_ignored > best_kept:
                continue
        scored.append(det)
    return len(kept), mean_average_precision(scored, kept, nc).map50


def run_dataset_eval(
    data_dir: Path | str,
    detector: KnownToolDetector,
    *,
    split: str = "val",
    progress: Callable[[str], None] | None = None,
) -> DatasetEvalReport:
    """Score the detector on the split's images against their labels (module doc)."""
    data_dir = Path(data_dir)
    names = dataset_class_names(data_dir)
    missing = [name for name in names if name not in detector.class_names]
    if missing:
        raise ConfigError(
            f"the detector ({detector.source or 'the model'}) has no class {missing[0]!r} of {data_dir}'s "
            f"{list(names)}: give its --classes, or a model trained on these classes"
        )
    to_dataset_id = {i: names.index(name) for i, name in enumerate(detector.class_names) if name in names}
    split_truths = read_split_truths(data_dir, split)
    detections, truths = [], []
    for image_id, (path, labels) in enumerate(split_truths):
        rgb = _read_rgb(path)
        boxes = pixel_boxes(labels, rgb.shape[1], rgb.shape[0])
        for class_id, box in zip(labels[:, 0].astype(int), boxes, strict=True):
            if not 0 <= class_id < len(names):
                raise ConfigError(
                    f"{path.name}'s label has class {class_id}, {data_dir} has {len(names)} classes"
                )
            truths.append(TruthBox(image_id, int(class_id), box))
        output, fit = detector.run_model(rgb)
        boxes_out = decode_yolov8(  # every box of the curve, as `eval known` and ultralytics score
            output,
            conf_threshold=MAP_CONF_THRESHOLD,
            iou_threshold=detector.config.iou_threshold,
            letterbox=fit,
            agnostic=detector.config.agnostic_nms,
        )
        for det in boxes_out:
            if det.class_id in to_dataset_id:
                detections.append(
                    ScoredBox(image_id, to_dataset_id[det.class_id], float(det.confidence), det.box_xyxy_px)
                )
        if progress is not None and (image_id + 1) % 100 == 0:
            progress(f"{image_id + 1}/{len(split_truths)} images")
    nc = len(names)
    whole = mean_average_precision(detections, truths, nc)
    agnostic = mean_average_precision(
        [replace(d, class_id=0) for d in detections], [replace(t, class_id=0) for t in truths], 1
    )
    sides = np.array(
        [math.sqrt(max(0.0, (b[2] - b[0]) * (b[3] - b[1]))) for b in (t.box_xyxy for t in truths)]
    )
    by_size = {}
    for low, high in SIZE_BUCKETS_PX:
        count, map50 = _map50_of_bucket(detections, truths, sides, low, high, nc)
        by_size[bucket_label(low, high)] = {"truth_boxes": count, "map50": _number(map50)}
    return DatasetEvalReport(
        images=len(split_truths),
        truth_boxes=len(truths),
        map50=whole.map50,
        map50_95=whole.map50_95,
        ap50_per_class={names[c]: ap for c, ap in whole.ap50_per_class.items()},
        map50_class_agnostic=agnostic.map50,
        by_size=by_size,
    )
