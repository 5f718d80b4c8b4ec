"""Real ONNX files with the interface of ultralytics' exported YOLOv8 detect head, whose output is given.

The detector under test (`dualtwin.perception.known`) loads these with onnxruntime exactly as it loads a
trained model: input ``images`` float32 ``(1, 3, S, S)``, one output ``(1, 4 + nc, N)`` (rows 0..3 cx, cy,
w, h in input pixels, rows 4.. per-class scores in [0, 1]). The graph computes
``output = constant + 0 * ReduceSum(images)``, so onnxruntime really runs it on the letterboxed frame
(a NaN in the input would show up in the output) while the test decides what comes out.

API (stable: other tests copy this file):

- ``yolo_output(boxes_cxcywh_px, class_ids, scores, *, num_classes, num_anchors=2100)`` -> the
  ``(1, 4 + num_classes, num_anchors)`` float32 array with one anchor column per given box (columns 0..k-1,
  the rest all zero: box 0, score 0).
- ``write_yolo_onnx(path, output, *, imgsz=320, input_shape=None, names=None)`` -> ``path``: a model whose
  output is ``output`` (any shape: that is how a wrong-shaped model is made). ``input_shape`` overrides
  the ``(1, 3, imgsz, imgsz)`` input; ``names`` (class names by id) is stored as the ``names`` metadata
  entry the way ultralytics' exporter stores it (``str`` of a ``{id: name}`` dict), with ``imgsz``,
  ``stride`` and ``task`` beside it.
- ``write_wrong_output_onnx(path, *, num_classes=6, imgsz=320)`` -> ``path``: the transposed head
  ``(1, N, 4 + nc)`` that some other exporters write, all zeros: a model the detector must refuse.

N = 2100 is what ultralytics' YOLOv8 gives at 320 px (strides 8, 16, 32: 40² + 20² + 10² anchors).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

ANCHORS_AT_320 = 40 * 40 + 20 * 20 + 10 * 10
_OPSET = 17
# IR 8 is what opset 17 came with: onnxruntime releases from 1.13 on load it.
_IR_VERSION = 8


def yolo_output(
    boxes_cxcywh_px: Sequence[Sequence[float]],
    class_ids: Sequence[int],
    scores: Sequence[float],
    *,
    num_classes: int,
    num_anchors: int = ANCHORS_AT_320,
) -> np.ndarray:
    """The (1, 4 + num_classes, num_anchors) head output holding these boxes in its first columns."""
    if not len(boxes_cxcywh_px) == len(class_ids) == len(scores):
        raise ValueError("boxes, class ids and scores must have the same length")
    if len(boxes_cxcywh_px) > num_anchors:
        raise ValueError(f"{len(boxes_cxcywh_px)} boxes do not fit in {num_anchors} anchors")
    output = np.zeros((1, 4 + num_classes, num_anchors), dtype=np.float32)
    for column, (box, class_id, score) in enumerate(zip(boxes_cxcywh_px, class_ids, scores, strict=True)):
        output[0, 0:4, column] = box
        output[0, 4 + class_id, column] = score
    return output


def write_yolo_onnx(
    path: str | Path,
    output: np.ndarray,
    *,
    imgsz: int = 320,
    input_shape: Sequence[int] | None = None,
    names: Sequence[str] | None = None,
) -> Path:
    """Write an ONNX model that maps any ``images`` input to ``output`` (float32) and return its path."""
    path = Path(path)
    output = np.asarray(output, dtype=np.float32)
    shape = list(input_shape) if input_shape is not None else [1, 3, imgsz, imgsz]
    images = helper.make_tensor_value_info("images", TensorProto.FLOAT, shape)
    output0 = helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(output.shape))
    nodes = [
        helper.make_node("ReduceSum", ["images"], ["total"], keepdims=0),
        helper.make_node("Mul", ["total", "zero"], ["nothing"]),
        helper.make_node("Add", ["constant", "nothing"], ["output0"]),
    ]
    initializers = [
        numpy_helper.from_array(np.zeros((), dtype=np.float32), "zero"),
        numpy_helper.from_array(output, "constant"),
    ]
    graph = helper.make_graph(nodes, "fake_yolov8_detect", [images], [output0], initializers)
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", _OPSET)], producer_name="dualtwin-tests"
    )
    model.ir_version = _IR_VERSION
    if names is not None:
        metadata = {
            "names": str(dict(enumerate(names))),
            "imgsz": str([shape[2], shape[3]] if len(shape) == 4 else shape),
            "stride": "32",
            "task": "detect",
        }
        for key, value in metadata.items():
            entry = model.metadata_props.add()
            entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(path))
    return path


def write_wrong_output_onnx(path: str | Path, *, num_classes: int = 6, imgsz: int = 320) -> Path:
    """Write a model whose output is the transposed head (1, N, 4 + nc): one the detector must refuse."""
    n = ANCHORS_AT_320 if imgsz == 320 else sum((imgsz // s) ** 2 for s in (8, 16, 32))
    return write_yolo_onnx(path, np.zeros((1, n, 4 + num_classes), dtype=np.float32), imgsz=imgsz)
