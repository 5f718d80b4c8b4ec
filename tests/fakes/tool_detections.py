"""A real YOLOv8-interface ONNX model (fakes/yolo_onnx.py) that reports given scene tools where a camera
frame shows them: what a perfect detector would output for that frame, every frame.

- ``box_in_image(frame, obj)`` -> ``(u0, v0, u1, v1)``: a scene tool's bounding box, projected.
- ``detector_seeing(directory, frame, objects, score=0.97, rate_hz=None)`` -> ``KnownToolOptions`` of a
  model (and a ``.txt`` class list, the catalogue's) that reports these tools at those boxes, run on
  every perception frame (or at most rate_hz times a second).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dualtwin.camera.source import project_points
from dualtwin.perception.live_known import KnownToolOptions
from dualtwin.spatial import quat_from_euler_xyz, quat_to_matrix
from dualtwin.twin.tools import CLASS_NAMES, tool_kind
from fakes.yolo_onnx import write_yolo_onnx, yolo_output

INPUT_PX = 320
_SIGNS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)


def box_in_image(frame, obj) -> np.ndarray:
    """The (u0, v0, u1, v1) pixel box of a scene tool's bounding box as the frame's camera sees it."""
    kind = tool_kind(obj.kind)
    rotation = quat_to_matrix(quat_from_euler_xyz(np.radians(obj.euler_deg)))
    corners = np.array(obj.pos_m) + (_SIGNS * np.array(kind.dimensions_m) / 2) @ rotation.T
    pixels = project_points(frame.intrinsics, frame.camera_pose.inverse().apply(corners))
    return np.concatenate([pixels.min(axis=0), pixels.max(axis=0)])


def detector_seeing(
    directory: Path, frame, objects, score: float = 0.97, rate_hz: float | None = None
) -> KnownToolOptions:
    """Write a model reporting these scene tools where the frame shows them; return its options (run on
    every perception frame unless rate_hz is given)."""
    scale = INPUT_PX / frame.intrinsics.width  # 640×480 letterboxed into 320: ×0.5, 40 px above and below
    pad_y = (INPUT_PX - frame.intrinsics.height * scale) / 2
    boxes = []
    for obj in objects:
        u0, v0, u1, v1 = box_in_image(frame, obj)
        boxes.append(
            [(u0 + u1) / 2 * scale, (v0 + v1) / 2 * scale + pad_y, (u1 - u0) * scale, (v1 - v0) * scale]
        )
    class_ids = [tool_kind(obj.kind).class_id for obj in objects]
    output = yolo_output(boxes, class_ids, [score] * len(boxes), num_classes=len(CLASS_NAMES))
    model = write_yolo_onnx(Path(directory) / "tools.onnx", output, names=CLASS_NAMES)
    classes = Path(directory) / "tools.txt"
    classes.write_text("\n".join(CLASS_NAMES) + "\n")
    return KnownToolOptions(model_path=model, classes_path=classes, rate_hz=rate_hz)
