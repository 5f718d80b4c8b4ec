"""Known tools at run time: a YOLOv8 ONNX model on onnxruntime (no torch), then each box's 3D pose.

`KnownToolDetector.from_files(model, classes)` loads any YOLOv8 detect model exported by ultralytics
(`format=onnx`, fixed or dynamic input size) with its class list, and checks them against each other
before anything runs: a bad file is a `ConfigError` naming it, what is wrong and what to do, so a
remote side refuses to start rather than start blind.

- `detect(rgb)`: letterbox, onnxruntime, decode and class-wise NMS (perception/yolo.py): boxes in the
  camera image's pixels.
- `observe(frame, camera_pose)`: `detect`, then per box of confidence ≥ `locate_min_confidence` (0.9,
  the tracker's threshold) the tool's reference point and yaw from the frame's depth
  (perception/tool_pose.py), as `ToolObservation`s in the world frame. A box with too few tool pixels
  in the depth (a far or mostly hidden tool) gives no observation. `locate(frame, detections)` does the
  3D part for any detections.

Class list: a `.json` model card with `"classes": [...]` (what `dualtwin train-detector` writes beside
the model), or a `.txt` with one name per line. Without one, the model card beside the model
(`<model>.json`), else the `names` ultralytics stores in the model's metadata. Class names that are
in the catalogue (twin/tools.py) get its geometry (height, symmetry, the parts' top view); others are
located without it (tool_pose.py's generic footprint) and reported with a zero size. Observations carry
the catalogue's class ids, so a model trained with its classes in another order still shows DT1 the
right tools.

The tracker that turns observations into the link's ObjectUpdates is `KnownToolTracker`
(perception/known_tracker.py, re-exported here).
"""

from __future__ import annotations

import ast
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dualtwin.camera.source import RgbdFrame
from dualtwin.errors import ConfigError
from dualtwin.perception.known_tracker import KnownToolTracker, KnownTrackerConfig, TrackedTool
from dualtwin.perception.tool_pose import (
    ToolFootprint,
    ToolKindLike,
    ToolPoseConfig,
    footprint_of,
    generic_footprint,
    locate_tool,
)
from dualtwin.perception.yolo import Detection, Letterbox, decode_yolov8, letterbox_image, nms
from dualtwin.spatial import Pose

DETECTOR_ASSETS = Path(__file__).resolve().parent.parent / "assets" / "detector"
DEFAULT_MODEL_PATH = DETECTOR_ASSETS / "known_tools.onnx"
DEFAULT_CLASSES_PATH = DETECTOR_ASSETS / "known_tools.json"
DEFAULT_INPUT_SIZE_PX = 320  # for a model exported with a dynamic input size and no imgsz in its card
FOREIGN_CLASS_ID_BASE = 256
"""A class outside the catalogue is sent as this + its index in the model's class list (catalogue ids
are 0..5), so no user class is ever taken for a catalogue tool."""

__all__ = [
    "DEFAULT_CLASSES_PATH",
    "DEFAULT_MODEL_PATH",
    "FOREIGN_CLASS_ID_BASE",
    "Detection",
    "KnownDetectorConfig",
    "KnownToolDetector",
    "KnownToolTracker",
    "KnownTrackerConfig",
    "Letterbox",
    "ToolObservation",
    "TrackedTool",
    "decode_yolov8",
    "load_class_names",
    "nms",
]


@dataclass(frozen=True, kw_only=True)
class KnownDetectorConfig:
    """Thresholds of the detector and onnxruntime's threads.

    `conf_threshold` is what leaves the decoder (the tracker then keeps ≥ 0.9 for DT1; lower ones are
    for the evaluation's precision-recall curve). One intra-op thread by default: the detector runs
    beside the servo loop on a small CPU, and a second thread buys little at 320 px (benchmarks/
    known_detector.py measures both).
    """

    conf_threshold: float = 0.25
    iou_threshold: float = 0.7  # ultralytics' predict default
    # observe() locates in 3D only boxes this confident: lower ones are the discrepancy path's business
    # (the tracker's threshold), and the 3D pose is the path's costliest part after the model.
    locate_min_confidence: float = 0.9
    agnostic_nms: bool = False
    threads: int = 1
    border_margin_px: float = 2.0  # a box this close to the image edge is `at_border`
    pose: ToolPoseConfig = field(default_factory=ToolPoseConfig)

    def __post_init__(self) -> None:
        if not 0.0 <= self.conf_threshold <= 1.0:
            raise ConfigError(
                f"KnownDetectorConfig.conf_threshold must be in [0, 1], got {self.conf_threshold}"
            )
        if not 0.0 <= self.locate_min_confidence <= 1.0:
            raise ConfigError(
                "KnownDetectorConfig.locate_min_confidence must be in [0, 1], "
                f"got {self.locate_min_confidence}"
            )
        if not 0.0 <= self.iou_threshold <= 1.0:
            raise ConfigError(
                f"KnownDetectorConfig.iou_threshold must be in [0, 1], got {self.iou_threshold}"
            )
        if not (isinstance(self.threads, int) and 0 <= self.threads <= 64):
            raise ConfigError(
                f"KnownDetectorConfig.threads must be 0 (onnxruntime's choice) to 64, got {self.threads}"
            )
        if self.border_margin_px < 0:
            raise ConfigError(
                f"KnownDetectorConfig.border_margin_px must be ≥ 0, got {self.border_margin_px}"
            )


@dataclass(frozen=True)
class ToolObservation:
    """One detected known tool in the world frame: its reference point (m) and yaw about +z (rad).

    `class_id` is the catalogue's (twin/tools.py: what DT1 renders by), whatever the model's own order
    of classes; a class outside the catalogue gets FOREIGN_CLASS_ID_BASE + its index in the model's list.
    `box_xyxy_px` is the detector's box in the camera image; `at_border`: the box touches the image
    border, so the tool may be cut and its pose is unreliable. `size_m` is the kind's bounding box
    (zeros for a class outside the catalogue).
    """

    class_id: int
    kind: str
    confidence: float
    position_m: np.ndarray
    yaw_rad: float
    box_xyxy_px: np.ndarray
    at_border: bool
    size_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_symmetry_deg: float = 360.0


def _problem(path: Path, what: str, todo: str) -> ConfigError:
    return ConfigError(f"{path}: {what}; {todo}")


def load_class_names(path: str | Path) -> tuple[str, ...]:
    """Return the class names of a `.json` model card (`"classes"`) or a `.txt` list (one a line)."""
    path = Path(path)
    todo = 'give a .json model card with "classes": [...] or a .txt with one class name per line'
    if not path.is_file():
        what = "is a directory, not a class list" if path.is_dir() else "the class list does not exist"
        raise _problem(path, what, todo)
    if path.suffix.lower() == ".json":
        try:
            card = json.loads(path.read_text(encoding="utf-8"))
        except OSError as error:
            raise _problem(path, f"cannot be read ({error.strerror})", todo) from None
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise _problem(path, f"is not valid JSON ({error})", todo) from None
        names = card.get("classes") if isinstance(card, dict) else None
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise _problem(path, 'has no "classes" list of strings', todo)
        names = [n.strip() for n in names]
    elif path.suffix.lower() == ".txt":
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as error:
            raise _problem(path, f"cannot be read ({error.strerror})", todo) from None
        except UnicodeDecodeError as error:
            raise _problem(path, f"is not UTF-8 text ({error})", todo) from None
        names = [line.strip() for line in text.splitlines() if line.strip()]
    else:
        raise _problem(
            path, f"is neither a .json model card nor a .txt class list ({path.suffix or 'no suffix'})", todo
        )
    return _checked_names(names, path)


def _checked_names(names: Sequence[str], source: Path) -> tuple[str, ...]:
    if not names:
        raise _problem(source, "the class list is empty", "list the model's classes in its output order")
    if any(not n for n in names):
        raise _problem(source, "the class list has an empty name", "give every class a name")
    duplicated = sorted({n for n in names if list(names).count(n) > 1})
    if duplicated:
        raise _problem(
            source,
            f"the class list names {duplicated} more than once",
            "each class must appear once, in order",
        )
    return tuple(names)


def _metadata_names(metadata: Mapping[str, str], model_path: Path) -> tuple[str, ...] | None:
    """Return the class names ultralytics stores in an ONNX model's metadata (`names`: "{0: 'a', ...}")."""
    text = metadata.get("names")
    if text is None:
        return None
    try:
        names = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        raise _problem(
            model_path,
            f"its 'names' metadata is not a class dictionary: {text[:80]!r}",
            "pass --classes FILE",
        ) from None
    if isinstance(names, dict) and sorted(names) == list(range(len(names))):
        return _checked_names([str(names[i]) for i in range(len(names))], model_path)
    if isinstance(names, list | tuple):
        return _checked_names([str(n) for n in names], model_path)
    raise _problem(
        model_path, f"its 'names' metadata is not a class dictionary: {text[:80]!r}", "pass --classes FILE"
    )


def _catalogue_kinds(names: Sequence[str]) -> dict[str, ToolKindLike]:
    """Return the catalogue's kind for each name it has (twin/tools.py)."""
    try:
        from dualtwin.twin.tools import TOOL_CATALOGUE
    except ImportError:  # a tree without the catalogue: every class gets the generic footprint
        return {}
    by_name = {kind.name: kind for kind in TOOL_CATALOGUE}
    return {name: by_name[name] for name in names if name in by_name}


class KnownToolDetector:
    """A YOLOv8 ONNX model with its class list: boxes from RGB, tool poses from RGB-D (module doc)."""

    def __init__(
        self,
        session,
        class_names: Sequence[str],
        *,
        input_size_px: int,
        config: KnownDetectorConfig | None = None,
        kinds: Mapping[str, ToolKindLike] | None = None,
        source: str = "",
    ) -> None:
        self.config = config or KnownDetectorConfig()
        self.class_names = tuple(class_names)
        self.input_size_px = int(input_size_px)
        self.source = source
        self._session = session
        self._input_name = session.get_inputs()[0].name
        kinds = _catalogue_kinds(self.class_names) if kinds is None else dict(kinds)
        pose_config = self.config.pose
        self._footprints: tuple[ToolFootprint, ...] = tuple(
            footprint_of(kinds[name], pose_config) if name in kinds else generic_footprint(name, pose_config)
            for name in self.class_names
        )
        # What the link carries: the catalogue's class id (DT1 renders by it), whatever the model's order.
        self.link_class_ids: tuple[int, ...] = tuple(
            int(kinds[name].class_id)
            if name in kinds and getattr(kinds[name], "class_id", None) is not None
            else FOREIGN_CLASS_ID_BASE + index
            for index, name in enumerate(self.class_names)
        )

    @classmethod
    def from_files(
        cls,
        model_path: str | Path | None = None,
        classes_path: str | Path | None = None,
        *,
        config: KnownDetectorConfig | None = None,
        kinds: Mapping[str, ToolKindLike] | None = None,
    ) -> KnownToolDetector:
        """Load and check a model and its class list (module doc); the shipped model when none is given.

        Raises ConfigError naming the file and what is wrong: missing, not an ONNX model, an input that
        is not one (1, 3, S, S) image, an output that is not a YOLOv8 head (1, 4 + nc, N), a class list
        whose length does not match nc, an empty or duplicated class list, an unreadable classes file.
        """
        config = config or KnownDetectorConfig()
        shipped = model_path is None
        model = Path(model_path) if model_path is not None else DEFAULT_MODEL_PATH
        if not model.is_file():
            todo = (
                "the shipped detector is missing from this install: reinstall dualtwin, or train one with "
                "`dualtwin train-detector` and pass --detector FILE.onnx --classes FILE"
                if shipped
                else "check the path, or train one with `dualtwin train-detector`"
            )
            what = (
                "is a directory, not an ONNX model" if model.is_dir() else "the detector model does not exist"
            )
            raise _problem(model, what, todo)
        try:
            import onnxruntime
        except ImportError as error:  # a dependency; missing only in a broken environment
            raise ConfigError(f"onnxruntime is not installed ({error}): pip install onnxruntime") from None
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = config.threads
        options.inter_op_num_threads = 1
        options.log_severity_level = 3  # its warnings about unused initialisers are not the user's business
        try:
            session = onnxruntime.InferenceSession(str(model), options, providers=["CPUExecutionProvider"])
        except (
            Exception
        ) as error:  # onnxruntime raises its own unexported classes (InvalidProtobuf, Fail, ...)
            first_line = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
            raise _problem(
                model,
                f"is not an ONNX model onnxruntime can load ({first_line[:200]})",
                "export the trained model with ultralytics' `model.export(format='onnx')`",
            ) from None
        metadata = dict(session.get_modelmeta().custom_metadata_map)
        input_size = _check_input(session, model, metadata)

        if classes_path is not None:
            classes = Path(classes_path)
            names = load_class_names(classes)
        elif shipped:
            classes = DEFAULT_CLASSES_PATH
            names = load_class_names(classes)
        elif model.with_suffix(".json").is_file():
            classes = model.with_suffix(".json")
            names = load_class_names(classes)
        else:
            classes = model
            found = _metadata_names(metadata, model)
            if found is None:
                raise _problem(
                    model,
                    "has no class list: no model card beside it and no 'names' in its metadata",
                    "pass --classes FILE (.json model card or .txt, one name per line)",
                )
            names = found
        _check_output(session, model, classes, len(names), metadata)
        return cls(session, names, input_size_px=input_size, config=config, kinds=kinds, source=str(model))

    # --- detection -------------------------------------------------------------------------------
    def run_model(self, rgb: np.ndarray) -> tuple[np.ndarray, Letterbox]:
        """Return the raw head output (1, 4 + nc, N) for an RGB image and how the image was letterboxed."""
        tensor, fit = letterbox_image(rgb, self.input_size_px)
        output = self._session.run(None, {self._input_name: tensor})[0]
        if output.ndim != 3 or output.shape[1] != 4 + len(self.class_names):
            raise ConfigError(
                f"{self.source}: the model returned {output.shape} for a {self.input_size_px} px image, not "
                f"(1, {4 + len(self.class_names)}, N): export it with a fixed YOLOv8 detect head"
            )
        return output, fit

    def detect(self, rgb: np.ndarray) -> list[Detection]:
        """Return the boxes in an H×W×3 uint8 RGB image, best first (image pixels, xyxy)."""
        output, fit = self.run_model(rgb)
        return decode_yolov8(
            output,
            conf_threshold=self.config.conf_threshold,
            iou_threshold=self.config.iou_threshold,
            letterbox=fit,
            agnostic=self.config.agnostic_nms,
        )

    def observe(self, frame: RgbdFrame, camera_pose: Pose | None = None) -> list[ToolObservation]:
        """Return the tools in an RGB-D frame with their world poses (camera_pose: else the frame's)."""
        confident = [d for d in self.detect(frame.rgb) if d.confidence >= self.config.locate_min_confidence]
        return self.locate(frame, confident, camera_pose)

    def locate(
        self, frame: RgbdFrame, detections: Sequence[Detection], camera_pose: Pose | None = None
    ) -> list[ToolObservation]:
        """Return the world poses of detections made on this frame (those with enough depth)."""
        pose = camera_pose if camera_pose is not None else frame.camera_pose
        height, width = frame.depth_m.shape
        margin = self.config.border_margin_px
        observations = []
        for detection in detections:
            footprint = self._footprints[detection.class_id]
            estimate = locate_tool(
                frame.depth_m, frame.intrinsics, pose, detection.box_xyxy_px, footprint, self.config.pose
            )
            if estimate is None:
                continue
            x1, y1, x2, y2 = detection.box_xyxy_px
            at_border = bool(x1 <= margin or y1 <= margin or x2 >= width - margin or y2 >= height - margin)
            observations.append(
                ToolObservation(
                    class_id=self.link_class_ids[detection.class_id],
                    kind=self.class_names[detection.class_id],
                    confidence=detection.confidence,
                    position_m=estimate.position_m,
                    yaw_rad=estimate.yaw_rad,
                    box_xyxy_px=detection.box_xyxy_px,
                    at_border=at_border,
                    size_m=footprint.size_m,
                    yaw_symmetry_deg=footprint.yaw_symmetry_deg,
                )
            )
        return observations


def _dims(shape) -> list:
    return [d if isinstance(d, int) else None for d in shape]


def _check_input(session, model: Path, metadata: Mapping[str, str]) -> int:
    inputs = session.get_inputs()
    todo = "export a YOLOv8 detect model with ultralytics (`format='onnx'`): one (1, 3, S, S) float input"
    if len(inputs) != 1:
        raise _problem(
            model, f"has {len(inputs)} inputs ({[i.name for i in inputs]}), a YOLOv8 model has one", todo
        )
    shape = _dims(inputs[0].shape)
    if inputs[0].type != "tensor(float)":
        raise _problem(model, f"its input {inputs[0].name!r} is {inputs[0].type}, not float32", todo)
    if len(shape) != 4 or shape[0] not in (1, None) or shape[1] not in (3, None):
        raise _problem(
            model, f"its input {inputs[0].name!r} has shape {inputs[0].shape}, not (1, 3, S, S)", todo
        )
    if shape[2] is not None and shape[3] is not None:
        if shape[2] != shape[3]:
            raise _problem(model, f"its input is {shape[3]}×{shape[2]} px, not square", todo)
        if shape[2] % 32:
            raise _problem(
                model, f"its input size {shape[2]} px is not a multiple of YOLOv8's stride 32", todo
            )
        return shape[2]
    try:
        size = ast.literal_eval(metadata.get("imgsz", "None"))
    except (ValueError, SyntaxError):
        size = None
    if isinstance(size, list | tuple) and len(size) == 2 and size[0] == size[1] and isinstance(size[0], int):
        return size[0]
    return DEFAULT_INPUT_SIZE_PX


def _check_output(session, model: Path, classes: Path, class_count: int, metadata: Mapping[str, str]) -> None:
    outputs = session.get_outputs()
    todo = "export a YOLOv8 detect model with ultralytics (`format='onnx'`, no NMS, not end2end)"
    if metadata.get("end2end") == "True":
        raise _problem(
            model, "is an NMS-free end-to-end model (YOLOv10/YOLO26 head), not a YOLOv8 head", todo
        )
    shape = _dims(outputs[0].shape)
    if len(shape) != 3 or shape[0] not in (1, None):
        raise _problem(
            model,
            f"its output {outputs[0].name!r} has shape {outputs[0].shape}, not (1, 4 + classes, N)",
            todo,
        )
    rows, anchors = shape[1], shape[2]
    if rows is not None and rows < 5:
        raise _problem(
            model, f"its output {outputs[0].shape} has {rows} rows: a YOLOv8 head has 4 + classes ≥ 5", todo
        )
    if rows is not None and anchors is not None and anchors == 4 + class_count and rows != anchors:
        raise _problem(
            model,
            f"its output {outputs[0].shape} looks transposed (1, N, 4 + classes); "
            "the YOLOv8 head is (1, 4 + classes, N)",
            todo,
        )
    if rows is not None and rows != 4 + class_count:
        source = "its own metadata" if classes == model else str(classes)
        raise ConfigError(
            f"{model}: its output {outputs[0].shape} has {rows - 4} class rows (4 + {rows - 4}), "
            f"but {source} lists {class_count} classes; "
            "give the class list the model was trained with (--classes FILE)"
        )
    if rows is None and class_count < 1:
        raise _problem(model, "its output has a dynamic row count and the class list is empty", todo)
