"""Mean average precision of box detections, computed the standard way (PASCAL VOC 2010+ / COCO).

Per class and IoU threshold t: the class's detections over all images, sorted by confidence (highest
first; ties keep their given order), are matched one by one to the still unmatched ground-truth box of
the same class in the same image with the highest IoU, if that IoU is ≥ t (COCO's rule): a true
positive; otherwise a false positive (a second detection of a matched box included). Precision and
recall after each detection give the curve; AP is the area under its monotone envelope (precision made
non-increasing from the right), summed over every recall step: VOC's all-point interpolation.

mAP50 is the mean AP at t = 0.5 over the classes that have ground truth; mAP50-95 the mean over
t = 0.50, 0.55, …, 0.95 of those means (COCO's primary metric, with all-point rather than 101-point
interpolation). A class without ground truth has no AP (NaN) and is left out of the means; a class with
ground truth but no detection has AP 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dualtwin.perception.yolo import box_iou

IOU_THRESHOLDS_50_95 = tuple(round(0.5 + 0.05 * k, 2) for k in range(10))


@dataclass(frozen=True)
class ScoredBox:
    """A detection: which image, its class, its confidence and its box (x1, y1, x2, y2)."""

    image_id: int
    class_id: int
    confidence: float
    box_xyxy: np.ndarray


@dataclass(frozen=True)
class TruthBox:
    """A ground-truth box: which image, its class and its box (x1, y1, x2, y2)."""

    image_id: int
    class_id: int
    box_xyxy: np.ndarray


def average_precision(recall: np.ndarray, precision: np.ndarray) -> float:
    """Return the area under the precision-recall curve's monotone envelope (all-point interpolation)."""
    mrec = np.concatenate([[0.0], np.asarray(recall, float), [1.0]])
    mpre = np.concatenate([[0.0], np.asarray(precision, float), [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    steps = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[steps + 1] - mrec[steps]) * mpre[steps + 1]))


def class_average_precision(
    detections: Sequence[ScoredBox], truths: Sequence[TruthBox], class_id: int, iou_threshold: float
) -> float:
    """Return one class's AP at one IoU threshold (module doc); NaN when the class has no ground truth."""
    by_image: dict[int, np.ndarray] = {}
    for image_id in {t.image_id for t in truths if t.class_id == class_id}:
        by_image[image_id] = np.array(
            [t.box_xyxy for t in truths if t.class_id == class_id and t.image_id == image_id], float
        )
    total = sum(len(b) for b in by_image.values())
    if total == 0:
        return math.nan
    mine = [d for d in detections if d.class_id == class_id]
    order = np.argsort([-d.confidence for d in mine], kind="stable")
    used = {image_id: np.zeros(len(boxes), bool) for image_id, boxes in by_image.items()}
    hits = np.zeros(len(mine), bool)
    for rank, index in enumerate(order):
        detection = mine[index]
        boxes = by_image.get(detection.image_id)
        if boxes is None:
            continue
        ious = box_iou(np.asarray(detection.box_xyxy, float), boxes)
        ious[used[detection.image_id]] = -1.0
        best = int(np.argmax(ious))
        if ious[best] >= iou_threshold:
            used[detection.image_id][best] = True
            hits[rank] = True
    true_positives = np.cumsum(hits)
    false_positives = np.cumsum(~hits)
    recall = true_positives / total
    precision = true_positives / np.maximum(true_positives + false_positives, 1)
    return average_precision(recall, precision)


@dataclass(frozen=True)
class MeanAveragePrecision:
    """mAP50, mAP50-95 and AP50 per class id (NaN for a class without ground truth)."""

    map50: float
    map50_95: float
    ap50_per_class: dict[int, float]


def mean_average_precision(
    detections: Sequence[ScoredBox], truths: Sequence[TruthBox], num_classes: int
) -> MeanAveragePrecision:
    """Return mAP50, mAP50-95 and the AP50 of each class (module doc)."""
    table = np.array(
        [
            [class_average_precision(detections, truths, c, t) for c in range(num_classes)]
            for t in IOU_THRESHOLDS_50_95
        ]
    )
    present = ~np.isnan(table[0])
    if not present.any():
        return MeanAveragePrecision(math.nan, math.nan, {c: math.nan for c in range(num_classes)})
    return MeanAveragePrecision(
        map50=float(table[0, present].mean()),
        map50_95=float(table[:, present].mean()),
        ap50_per_class={c: float(table[0, c]) for c in range(num_classes)},
    )
