"""Known tools live: the YOLOv8 detector and its tracker beside the discrepancy path, on its frames.

On each frame the detector is due (at most `KnownToolOptions.rate_hz` a second) the perception process
(perception/live_loop.py `FramePipeline`) renders its copy of DT2, then, before the discrepancy check,
`LiveKnownTools.update` (`detect`, then `apply`; with a second core, `detect` runs in a thread of its
own and a later frame applies it):

1. `KnownToolDetector.observe` finds the catalogue's tools in the camera frame, with their 3D poses
   (perception/known.py);
2. `KnownToolTracker.update` turns them into `ObjectUpdate`s (confidence ≥ 0.9, on a change beyond
   2 mm or 5°, a 1 Hz keepalive; a tool not seen where the camera could see it is removed, one in a
   blind spot is kept at its last pose, stale), asking `ToolVisibility` whether the camera could see a
   tool it did not find;
3. the updates are applied to the DT2 copy (perception/tool_placement.py `ToolPlacement`), so that it
   renders the tools and the discrepancy path masks them: a known tool is never a foreign object. When
   they changed its geometry, the pipeline renders DT2 again before comparing, so a tool found in this
   frame is masked in this very frame.

The same updates go to the remote side, which places them in its DT2 and sends them to the operator.
This is the live path's only source of tools: it never reads the scene file's `known` objects (those
are the physical world's, which the camera sees, and the evaluations').

Blind spots (`ToolVisibility`, the tracker's `could_see`), from the tool's last pose in DT2, its
catalogue bounding box projected into the camera: the camera could not see it when a corner of the box
is nearer than `min_depth_m` (the D415 measures no depth there), when the box comes within `border_px`
of the image border or beyond it (the tool would be cut), or when DT2's segmentation of this frame
(synced to the measured robot) shows the robot over more than `occluded_fraction` of the box. The
segmentation is DT2's render of this frame, the one the discrepancy path uses: nothing is rendered for
it, and the robot mask is computed only when the tracker asks.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dualtwin.camera.source import RgbdFrame, project_points
from dualtwin.errors import ConfigError
from dualtwin.link.messages import ObjectUpdate
from dualtwin.perception.tool_placement import ToolPlacement
from dualtwin.twin.tools import CLASS_NAMES

logger = logging.getLogger(__name__)

# The box of a tool whose size the tracker does not know (a 2 cm cube about its reference point).
_UNKNOWN_KIND_DIMENSIONS_M = np.array([0.02, 0.02, 0.02])
# The detector's default rate in the live loop: a third of perception's default 15 fps. One detection
# costs ~30 ms of a core (the shipped model, 320 px); on every frame it halved the live frame rate.
DEFAULT_DETECTOR_RATE_HZ = 5.0
_CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)


@dataclass(frozen=True, kw_only=True)
class KnownToolOptions:
    """The known-tool detector of the live remote side: its model, its class list, its blind spots."""

    model_path: Path  # a YOLOv8 ONNX export (the shipped one, or any user-trained model)
    classes_path: Path | None = None  # its class list (.json model card or .txt); None: beside the model
    border_px: float = 8.0  # a tool's box this near the image border (or beyond) may be cut: not seen
    min_depth_m: float = 0.3  # nearer than this the D415 measures no depth (its minimum range, 640×480)
    occluded_fraction: float = 0.1  # the robot over more than this share of a tool's box hides it
    # At most this many detections a second (None: every perception frame). The tracker's rules are in
    # seconds (a 1 s keepalive, removal after 1 s unseen), so they hold at any rate from 1 Hz; between
    # detections the discrepancy path, at the full frame rate, covers what is new or has moved.
    rate_hz: float | None = DEFAULT_DETECTOR_RATE_HZ

    def __post_init__(self) -> None:
        object.__setattr__(self, "model_path", Path(self.model_path))
        if self.classes_path is not None:
            object.__setattr__(self, "classes_path", Path(self.classes_path))
        if not (np.isfinite(self.border_px) and 0 <= self.border_px <= 100):
            raise ConfigError(f"border_px must be in [0, 100] px, got {self.border_px!r}")
        if not (np.isfinite(self.min_depth_m) and 0 <= self.min_depth_m <= 2):
            raise ConfigError(f"min_depth_m must be in [0, 2] m, got {self.min_depth_m!r}")
        if not (np.isfinite(self.occluded_fraction) and 0 < self.occluded_fraction <= 1):
            raise ConfigError(f"occluded_fraction must be in (0, 1], got {self.occluded_fraction!r}")
        if self.rate_hz is not None and not (np.isfinite(self.rate_hz) and 1 <= self.rate_hz <= 60):
            raise ConfigError(
                f"the detector's rate must be in [1, 60] Hz (--detector-rate-hz), got {self.rate_hz!r}"
            )

    def load_detector(self):
        """Load the detector (onnxruntime); ConfigError naming the file and what is wrong with it."""
        from dualtwin.perception.known import KnownToolDetector

        return KnownToolDetector.from_files(self.model_path, self.classes_path)


def shipped_detector_options() -> KnownToolOptions | None:
    """The options of the shipped detector (src/dualtwin/assets/detector/), or None where it is absent."""
    from dualtwin.perception.known import DEFAULT_CLASSES_PATH, DEFAULT_MODEL_PATH

    if not Path(DEFAULT_MODEL_PATH).is_file():
        return None
    classes = Path(DEFAULT_CLASSES_PATH)
    return KnownToolOptions(
        model_path=Path(DEFAULT_MODEL_PATH), classes_path=classes if classes.is_file() else None
    )


class ToolVisibility:
    """Whether the camera could have seen a tool at a pose, in one frame (the module doc's blind spots).

    `segmentation`: DT2's geom-id render of this frame (any size: the image's pixels are scaled to it);
    `robot_geom_ids`: the robot's geoms in it.
    """

    def __init__(
        self,
        options: KnownToolOptions,
        frame: RgbdFrame,
        segmentation: np.ndarray | None,
        robot_geom_ids: np.ndarray,
    ):
        self.options = options
        self._intrinsics = frame.intrinsics
        self._world_to_camera = frame.camera_pose.inverse()
        self._segmentation = segmentation
        self._robot_geom_ids = robot_geom_ids
        self._robot_mask: np.ndarray | None = None  # computed at the first question

    def could_see(self, track) -> bool:
        """Whether a tracked tool (perception/known_tracker.py `TrackedTool`: its reference point, yaw and
        bounding box) was in plain view in this frame; the tracker's `could_see`."""
        return self.sees_box(track.position_m, track.yaw_rad, track.size_m)

    def sees_box(self, position_m, yaw_rad: float, size_m) -> bool:
        """Whether a tool's box (size_m, zeros: a 2 cm cube) at position_m, turned by yaw_rad about +z, was
        in plain view: nearer than min_depth_m, near the border or hidden by the robot, it was not."""
        dimensions = np.asarray(size_m, dtype=float)
        if not np.all(dimensions > 0):
            dimensions = _UNKNOWN_KIND_DIMENSIONS_M
        c, s = np.cos(yaw_rad), np.sin(yaw_rad)
        rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        corners = np.asarray(position_m, dtype=float) + (_CORNER_SIGNS * dimensions / 2) @ rotation.T
        in_camera = self._world_to_camera.apply(corners)
        if np.any(in_camera[:, 2] < max(self.options.min_depth_m, 1e-3)):
            return False  # too close to the camera (or behind it)
        k, border = self._intrinsics, self.options.border_px
        pixels = project_points(k, in_camera)
        u0, v0 = pixels.min(axis=0)
        u1, v1 = pixels.max(axis=0)
        if u0 < border or v0 < border or u1 > k.width - 1 - border or v1 > k.height - 1 - border:
            return False  # at the image border: the tool may be cut
        return self._robot_share(u0, v0, u1, v1) <= self.options.occluded_fraction

    def _robot_share(self, u0: float, v0: float, u1: float, v1: float) -> float:
        """The share of the pixel box (u0, v0)–(u1, v1) that DT2's segmentation shows as the robot."""
        if self._segmentation is None:
            return 0.0
        if self._robot_mask is None:
            self._robot_mask = np.isin(self._segmentation, self._robot_geom_ids)
        mask = self._robot_mask
        sx, sy = mask.shape[1] / self._intrinsics.width, mask.shape[0] / self._intrinsics.height
        c0, r0 = int(np.floor(u0 * sx)), int(np.floor(v0 * sy))
        c1, r1 = int(np.ceil(u1 * sx)) + 1, int(np.ceil(v1 * sy)) + 1
        window = mask[max(r0, 0) : min(r1, mask.shape[0]), max(c0, 0) : min(c1, mask.shape[1])]
        return float(window.mean()) if window.size else 0.0


class LiveKnownTools:
    """The detector, its tracker and the DT2 copy's placement, frame by frame (see the module doc).

    The tracker's class ids are the model's; the updates carry the catalogue's (twin/tools.py), which
    both twins place by: a user-trained model may list its classes in another order. A class the
    catalogue does not have cannot be placed in a twin: its updates are dropped (counted in
    `unplaceable_updates`), and the discrepancy path reports the tool as a foreign object.
    """

    def __init__(self, options: KnownToolOptions, placement: ToolPlacement):
        from dualtwin.perception.known import KnownToolTracker

        self.options = options
        self.detector = options.load_detector()
        self.tracker = KnownToolTracker()
        self.placement = placement
        self._catalogue_id = [
            CLASS_NAMES.index(n) if n in CLASS_NAMES else -1 for n in self.detector.class_names
        ]
        self.unplaceable_updates = 0
        outside = [n for n in self.detector.class_names if n not in CLASS_NAMES]
        if outside:
            logger.warning(
                "the detector's classes %s are not in the tool catalogue (%s): those tools cannot be shown "
                "in the twins and stay foreign objects",
                outside,
                ", ".join(CLASS_NAMES),
            )

    def update(
        self, frame: RgbdFrame, segmentation: np.ndarray | None, robot_geom_ids: np.ndarray, now_s: float
    ) -> tuple[list[ObjectUpdate], bool]:
        """Detect, track and place this frame's tools; return (the updates, whether DT2's geometry changed).

        segmentation: DT2's render of this frame, synced to the robot that was measured with it.
        """
        return self.apply(self.detect(frame), frame, segmentation, robot_geom_ids, now_s)

    def detect(self, frame: RgbdFrame) -> list:
        """The detector's tools in a frame, with their world poses (`ToolObservation`s); touches nothing
        else, so it may run in a thread of its own while DT2 renders and compares."""
        return self.detector.observe(frame, frame.camera_pose)

    def apply(
        self,
        observations: list,
        frame: RgbdFrame,
        segmentation: np.ndarray | None,
        robot_geom_ids: np.ndarray,
        now_s: float,
    ) -> tuple[list[ObjectUpdate], bool]:
        """Track and place the tools `detect` found in `frame` (taken at now_s); return (the updates,
        whether DT2's geometry changed). segmentation: DT2's render of that frame (`update`'s)."""
        visibility = ToolVisibility(self.options, frame, segmentation, robot_geom_ids)
        updates = []
        changed = False
        for update in self.tracker.update(observations, now_s, could_see=visibility.could_see):
            class_id = self._catalogue_id[update.class_id]
            if class_id < 0:
                self.unplaceable_updates += 1
                continue
            if class_id != update.class_id:
                update = dataclasses.replace(update, class_id=class_id)
            changed |= self.placement.apply(update)
            updates.append(update)
        return updates, changed

    @property
    def tools_in_view(self) -> int:
        """The tools DT2 holds that the camera saw lately (placed and not stale)."""
        return sum(not tool.stale for tool in self.placement.tools.values())


def known_tool_options(
    model_path: Path | None,
    classes_path: Path | None,
    enabled: bool = True,
    rate_hz: float | None = DEFAULT_DETECTOR_RATE_HZ,
) -> tuple[KnownToolOptions | None, str | None]:
    """Resolve the CLI's `--detector FILE.onnx --classes FILE --detector-rate-hz R` / `--no-detector` into
    options, and the line to tell the user, if any; the detector is loaded once here, so a bad file is a
    ConfigError naming it before any robot starts.

    No model given: the shipped one (src/dualtwin/assets/detector/), or, where it is absent, None and a
    line saying known-tool detection is off. `classes_path` alone goes with the shipped model.
    """
    if not enabled:
        if model_path is not None or classes_path is not None:
            raise ConfigError("--no-detector turns known-tool detection off: drop --detector and --classes")
        return None, None
    if model_path is None:
        options = shipped_detector_options()
        if options is None:
            from dualtwin.perception.known import DEFAULT_MODEL_PATH

            return None, (
                f"known-tool detection off: the shipped model {DEFAULT_MODEL_PATH} is absent "
                "(give --detector FILE.onnx --classes FILE)"
            )
        if classes_path is not None:
            options = KnownToolOptions(model_path=options.model_path, classes_path=classes_path)
    else:
        options = KnownToolOptions(model_path=model_path, classes_path=classes_path)
    options = dataclasses.replace(options, rate_hz=rate_hz)
    options.load_detector()
    return options, None
