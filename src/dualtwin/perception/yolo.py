"""The numpy half of a YOLOv8 detector: letterboxing a frame, decoding the exported head, NMS.

What ultralytics' exporter writes (`ultralytics/nn/modules/head.py`, `Detect._inference`, read there, not
guessed): one output `(1, 4 + nc, N)`, the concatenation along dim 1 of the decoded boxes and
`scores.sigmoid()`. Rows 0..3 are `dist2bbox(..., xywh=True) * strides`: box centre x, y, width and
height in the letterboxed input's pixels; rows 4.. are per-class probabilities already in [0, 1] (no
objectness row, unlike YOLOv5). N is the anchor count (2100 at 320 px: strides 8, 16, 32). NMS is not in
the graph (NMS-free "end2end" heads, YOLOv10 and YOLO26, output `(1, 300, 6)` instead: not this).

Letterboxing follows ultralytics' `LetterBox` (center=True, no `auto` stride padding): scale
r = min(S/h, S/w), resize to (round(w·r), round(h·r)), pad with grey 114 split evenly, the top and left
pads `round(d/2 − 0.1)`. The D415's 640×480 becomes 320×240 at r = 0.5 with 40 px above and below. The
resize is INTER_AREA when shrinking: the training set (`perception/dataset.py`) is the D415 frame
resized with INTER_AREA, so the detector sees at run time what it was trained on.

Boxes come back in the camera image's own pixels, (x1, y1, x2, y2) with x along columns, clipped to
the image, as ultralytics' `scale_boxes` does.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dualtwin.errors import ConfigError

LETTERBOX_FILL = 114  # ultralytics' grey padding value
MAX_DETECTIONS = 300  # ultralytics' max_det: at most this many boxes a frame survive NMS
# Class-wise NMS in one pass: each class's boxes are moved this far apart (ultralytics' max_wh trick), so
# boxes of different classes never overlap. Far beyond any image size.
_CLASS_OFFSET_PX = 7680.0


@dataclass(frozen=True)
class Detection:
    """One detected box: the class id (the model's output row − 4), its score, (x1, y1, x2, y2) in px."""

    class_id: int
    confidence: float
    box_xyxy_px: np.ndarray


@dataclass(frozen=True, kw_only=True)
class Letterbox:
    """How an image was fitted into the square model input: x_input = x_image · scale + pad_x_px."""

    scale: float
    pad_x_px: int
    pad_y_px: int
    input_size_px: int
    image_width_px: int
    image_height_px: int

    @classmethod
    def fit(cls, image_width_px: int, image_height_px: int, input_size_px: int) -> Letterbox:
        """Return the letterbox of an image of this size into an input_size_px square (ultralytics' rule)."""
        if min(image_width_px, image_height_px, input_size_px) < 1:
            raise ConfigError(
                f"letterbox sizes must be positive, got image {image_width_px}×{image_height_px}, "
                f"input {input_size_px}"
            )
        scale = min(input_size_px / image_height_px, input_size_px / image_width_px)
        new_w, new_h = round(image_width_px * scale), round(image_height_px * scale)
        pad_x = round((input_size_px - new_w) / 2 - 0.1)
        pad_y = round((input_size_px - new_h) / 2 - 0.1)
        return cls(
            scale=scale,
            pad_x_px=pad_x,
            pad_y_px=pad_y,
            input_size_px=input_size_px,
            image_width_px=image_width_px,
            image_height_px=image_height_px,
        )

    @property
    def resized_size_px(self) -> tuple[int, int]:
        """The (width, height) the image is resized to before padding."""
        return round(self.image_width_px * self.scale), round(self.image_height_px * self.scale)

    def to_image(self, boxes_xyxy_input_px: np.ndarray) -> np.ndarray:
        """Return boxes (…×4, xyxy, input px) in the original image's px, clipped to the image."""
        boxes = np.asarray(boxes_xyxy_input_px, np.float64).copy()
        boxes[..., [0, 2]] = (boxes[..., [0, 2]] - self.pad_x_px) / self.scale
        boxes[..., [1, 3]] = (boxes[..., [1, 3]] - self.pad_y_px) / self.scale
        boxes[..., [0, 2]] = boxes[..., [0, 2]].clip(0.0, self.image_width_px)
        boxes[..., [1, 3]] = boxes[..., [1, 3]].clip(0.0, self.image_height_px)
        return boxes


def letterbox_image(rgb: np.ndarray, input_size_px: int) -> tuple[np.ndarray, Letterbox]:
    """Return the model input (1, 3, S, S) float32 in [0, 1], RGB, from an H×W×3 uint8 image, and its fit."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ConfigError(f"the detector needs an H×W×3 uint8 RGB image, got {rgb.shape} {rgb.dtype}")
    fit = Letterbox.fit(rgb.shape[1], rgb.shape[0], input_size_px)
    new_w, new_h = fit.resized_size_px
    if (new_w, new_h) != (rgb.shape[1], rgb.shape[0]):
        shrinking = new_w < rgb.shape[1]
        rgb = cv2.resize(rgb, (new_w, new_h), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)
    padded = np.full((input_size_px, input_size_px, 3), LETTERBOX_FILL, np.uint8)
    padded[fit.pad_y_px : fit.pad_y_px + new_h, fit.pad_x_px : fit.pad_x_px + new_w] = rgb
    tensor = padded.transpose(2, 0, 1)[np.newaxis].astype(np.float32)
    tensor /= np.float32(255.0)  # a division, as ultralytics' predictor does: the same float32 values
    return tensor, fit


def box_iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Return the IoU of one xyxy box with each of boxes (N×4); 0 where a union is empty."""
    x1 = np.maximum(box[0], boxes[:, 0])
    y1 = np.maximum(box[1], boxes[:, 1])
    x2 = np.minimum(box[2], boxes[:, 2])
    y2 = np.minimum(box[3], boxes[:, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    area = max(box[2] - box[0], 0) * max(box[3] - box[1], 0)
    areas = np.clip(boxes[:, 2] - boxes[:, 0], 0, None) * np.clip(boxes[:, 3] - boxes[:, 1], 0, None)
    union = area + areas - inter
    return np.divide(inter, union, out=np.zeros_like(inter, dtype=np.float64), where=union > 0)


def nms(boxes_xyxy: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Return the indices of the boxes greedy NMS keeps, best score first.

    A box is dropped when its IoU with a kept, higher-scoring box is above iou_threshold. Equal scores
    keep the lower index first (a stable sort), so the result is deterministic.
    """
    boxes = np.asarray(boxes_xyxy, np.float64).reshape(-1, 4)
    scores = np.asarray(scores, np.float64).reshape(-1)
    if len(boxes) != len(scores):
        raise ConfigError(f"nms: {len(boxes)} boxes but {len(scores)} scores")
    if not 0.0 <= iou_threshold <= 1.0:
        raise ConfigError(f"nms: iou_threshold must be in [0, 1], got {iou_threshold}")
    order = np.argsort(-scores, kind="stable")
    keep: list[int] = []
    while len(order):
        best = int(order[0])
        keep.append(best)
        rest = order[1:]
        order = rest[box_iou(boxes[best], boxes[rest]) <= iou_threshold]
    return np.array(keep, dtype=np.int64)


def decode_yolov8(
    output: np.ndarray,
    *,
    conf_threshold: float,
    iou_threshold: float,
    letterbox: Letterbox,
    agnostic: bool = False,
    max_detections: int = MAX_DETECTIONS,
) -> list[Detection]:
    """Return the detections of one YOLOv8 head output (1, 4 + nc, N), best first, in image px.

    Each anchor takes its best class (ultralytics' single-label mode); anchors scoring at least
    conf_threshold go through NMS, class-wise unless agnostic, and at most max_detections remain.
    """
    out = np.asarray(output)
    if out.ndim == 3 and out.shape[0] == 1:
        out = out[0]
    if out.ndim != 2 or out.shape[0] < 5:
        raise ConfigError(
            "a YOLOv8 head output is (1, 4 + classes, anchors) with at least one class, "
            f"got {np.shape(output)}"
        )
    scores_all = out[4:]
    class_ids = np.argmax(scores_all, axis=0)
    scores = scores_all[class_ids, np.arange(out.shape[1])]
    candidates = np.nonzero(scores >= conf_threshold)[0]
    if len(candidates) == 0:
        return []
    cx, cy, w, h = (out[row, candidates].astype(np.float64) for row in range(4))
    boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)
    scores, class_ids = scores[candidates].astype(np.float64), class_ids[candidates]
    offsets = 0.0 if agnostic else class_ids[:, None] * _CLASS_OFFSET_PX
    keep = nms(boxes + offsets, scores, iou_threshold)[:max_detections]
    image_boxes = letterbox.to_image(boxes[keep])
    return [
        Detection(class_id=int(class_ids[k]), confidence=float(scores[k]), box_xyxy_px=image_boxes[i])
        for i, k in enumerate(keep)
    ]
