"""`dualtwin eval known`: the known-tool detector on freshly rendered frames, scored against ground truth.

Per image: the physical world's tool slots (`world.tools`) are emptied and refilled with 1–4 catalogue
tools at random kinds, yaws and places on the table, each wholly in view and 0.4–0.8 m from the camera
(the range of the issue's position goal), not overlapping one another; the live `SimulatedD415` renders
the frame with its noise model; the detector runs on it as on the remote side. The draw is seeded by
`seed`, which the training set must not share (`dualtwin dataset --seed` for training, another here).

Scored:

- mAP50, mAP50-95 and AP50 per class (experiments/detection_map.py) of every box the model outputs
  above `map_conf_threshold` (0.001, as ultralytics validates), against the true boxes: the tool's
  pixels in the ground-truth segmentation (a tool with fewer than `min_visible_px` visible pixels, hidden
  under the robot, is left out of the truth).
- Position and yaw errors of each true tool's best match (same class, IoU ≥ 0.5) among the run-time
  path's observations with confidence ≥ 0.9 (what reaches DT1), not at the border: the reference point
  against the true one, the yaw modulo the kind's symmetry.
- `fps`: frames per second of the run-time path (the model, decoding at the run-time threshold, the 3D
  pose of each box), the median over the images; the rendering is not counted (a real camera does it).
- `update_bytes_per_s`: after the images, the last scene is held still for `static_s` at `camera_fps`,
  every frame rendered afresh (new noise) and fed through `KnownToolTracker` on that simulated time;
  the bytes are the ObjectUpdate datagrams as sent on the secure link (message + the link's overhead).

`perfect_boxes` replaces the model's boxes with the true ones (confidence 1): it scores the 3D pose
alone, as the foreign-object evaluation places known objects as a perfect detector would (the model
still runs, for `fps`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dualtwin.camera.simulated import SimulatedD415, SimulatedD415Config
from dualtwin.camera.source import project_points
from dualtwin.errors import ConfigError
from dualtwin.experiments.detection_map import ScoredBox, TruthBox, mean_average_precision
from dualtwin.link.messages import LINK_OVERHEAD_BYTES, encode
from dualtwin.perception.known import KnownToolDetector, ToolObservation
from dualtwin.perception.known_tracker import KnownToolTracker, camera_could_see
from dualtwin.perception.tool_pose import yaw_error_rad
from dualtwin.perception.yolo import Detection, box_iou, decode_yolov8
from dualtwin.runtime.clock import REAL_CLOCK
from dualtwin.sim.variant import PhysicalVariant
from dualtwin.sim.world import PhysicalWorld
from dualtwin.spatial import quat_from_euler_xyz
from dualtwin.twin.scene_config import SceneConfig

MATCH_IOU = 0.5


@dataclass(frozen=True, kw_only=True)
class KnownEvalConfig:
    """How many images, their seed, how the tools are placed, the static scene for the bandwidth."""

    images: int = 200
    seed: int = 7_001
    tools_per_image: tuple[int, int] = (1, 4)
    distance_range_m: tuple[float, float] = (0.4, 0.8)
    edge_margin_px: float = 12.0
    min_visible_px: int = 40
    map_conf_threshold: float = 0.001
    static_s: float = 5.0
    camera_fps: float = 30.0
    perfect_boxes: bool = False

    def __post_init__(self) -> None:
        if not 1 <= self.images <= 100_000:
            raise ConfigError(f"images must be in [1, 100000], got {self.images}")
        low, high = self.tools_per_image
        if not 1 <= low <= high <= 12:
            raise ConfigError(f"tools_per_image must be 1 ≤ low ≤ high ≤ 12, got {self.tools_per_image}")
        if not 0 < self.distance_range_m[0] < self.distance_range_m[1]:
            raise ConfigError(
                f"distance_range_m must be increasing and positive, got {self.distance_range_m}"
            )
        if not 0 <= self.static_s <= 600 or not 1 <= self.camera_fps <= 120:
            raise ConfigError(
                "static_s must be in [0, 600] and camera_fps in [1, 120], "
                f"got {self.static_s}, {self.camera_fps}"
            )


@dataclass(frozen=True)
class KnownEvalReport:
    """What `dualtwin eval known --json` writes: exactly the issue's keys (`to_json`)."""

    map50: float
    map50_95: float
    ap50_per_class: dict[str, float]
    position_error_mm_median: float
    position_error_mm_p95: float
    yaw_error_deg_median: float
    fps: float
    update_bytes_per_s: float
    images: int
    truth_boxes: int
    matched: int

    def to_json(self) -> dict:
        """Return the issue's keys (NaN, where nothing was matched, as null)."""

        def number(x: float, digits: int) -> float | None:
            return None if math.isnan(x) else round(float(x), digits)

        return {
            "map50": number(self.map50, 4),
            "map50_95": number(self.map50_95, 4),
            "ap50_per_class": {name: number(ap, 4) for name, ap in self.ap50_per_class.items()},
            "position_error_mm_median": number(self.position_error_mm_median, 2),
            "position_error_mm_p95": number(self.position_error_mm_p95, 2),
            "yaw_error_deg_median": number(self.yaw_error_deg_median, 2),
            "fps": number(self.fps, 1),
            "update_bytes_per_s": number(self.update_bytes_per_s, 1),
        }


def _rectangles_overlap(a: tuple, b: tuple) -> bool:
    """Whether two rotated rectangles (centre xy, yaw, length, width) overlap (separating axis test)."""

    def corners(rect):
        (x, y), yaw, length, width = rect
        c, s = math.cos(yaw), math.sin(yaw)
        half = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [length / 2, width / 2]
        return half @ np.array([[c, s], [-s, c]]) + [x, y]

    pa, pb = corners(a), corners(b)
    for rect in (a, b):
        yaw = rect[1]
        for axis in (np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])):
            ra, rb = pa @ axis, pb @ axis
            if ra.max() < rb.min() or rb.max() < ra.min():
                return False
    return True


def place_random_tools(
    world: PhysicalWorld, camera: SimulatedD415, kinds, rng, config: KnownEvalConfig
) -> None:
    """Fill the world's tool slots afresh: random kinds, yaws and places, in view, in range, apart."""
    world.tools.clear()
    table_x, table_y = world.scene.table.size_m
    pose, intrinsics = camera.camera_pose, camera.intrinsics
    inverse = pose.inverse()
    wanted = int(rng.integers(config.tools_per_image[0], config.tools_per_image[1] + 1))
    placed: list[tuple] = []
    used: dict[str, int] = {}
    for _ in range(wanted):
        for _attempt in range(200):
            kind = kinds[int(rng.integers(len(kinds)))]
            if used.get(kind.name, 0) >= world.tools.capacity(kind.name):
                continue
            length, width, height = kind.dimensions_m
            yaw = float(rng.uniform(-math.pi, math.pi))
            x = float(rng.uniform(-table_x / 2 + 0.05, table_x / 2 - 0.05))
            y = float(rng.uniform(-table_y / 2 + 0.05, table_y / 2 - 0.05))
            reference = np.array([x, y, height / 2])
            distance = float(np.linalg.norm(reference - pose.position))
            if not config.distance_range_m[0] <= distance <= config.distance_range_m[1]:
                continue
            c, s = math.cos(yaw), math.sin(yaw)
            corners = [
                reference + [c * dx - s * dy, s * dx + c * dy, dz]
                for dx in (-length / 2, length / 2)
                for dy in (-width / 2, width / 2)
                for dz in (-height / 2, height / 2)
            ]
            optical = inverse.apply(np.array(corners))
            if np.any(optical[:, 2] <= 0.1):
                continue
            uv = project_points(intrinsics, optical)
            m = config.edge_margin_px
            if not (
                np.all(uv[:, 0] >= m)
                and np.all(uv[:, 0] <= intrinsics.width - 1 - m)
                and np.all(uv[:, 1] >= m)
                and np.all(uv[:, 1] <= intrinsics.height - 1 - m)
            ):
                continue
            rect = ((x, y), yaw, length + 0.01, width + 0.01)
            if any(_rectangles_overlap(rect, other) for other in placed):
                continue
            world.tools.add(kind.name, reference, quat_from_euler_xyz(np.array([0.0, 0.0, yaw])))
            placed.append(rect)
            used[kind.name] = used.get(kind.name, 0) + 1
            break


def true_tool_boxes(segmentation: np.ndarray, world: PhysicalWorld, class_ids: dict[str, int], min_px: int):
    """Yield (index in world.tools.placed, class id, box) of each placed tool visible enough to count."""
    for index, handle in enumerate(world.tools.placed):
        v, u = np.nonzero(np.isin(segmentation, handle.geom_ids))
        if len(u) >= min_px and handle.kind in class_ids:
            yield index, class_ids[handle.kind], np.array([u.min(), v.min(), u.max() + 1, v.max() + 1], float)


def _truth(world: PhysicalWorld, camera: SimulatedD415, class_ids: dict[str, int], image_id: int, config):
    """Return this frame's true boxes and, for each, the tool's true pose (evaluation only)."""
    segmentation = camera.ground_truth_view().segmentation
    poses = world.ground_truth.tool_poses()
    found = list(true_tool_boxes(segmentation, world, class_ids, config.min_visible_px))
    return [TruthBox(image_id, c, box) for _, c, box in found], [poses[i] for i, _, _ in found]


def run_known_eval(
    scene: SceneConfig,
    detector: KnownToolDetector,
    config: KnownEvalConfig | None = None,
    *,
    physical: PhysicalVariant | None = None,
    progress=None,
) -> KnownEvalReport:
    """Render config.images frames of randomly placed tools, run the detector, score it (module doc)."""
    from dualtwin.twin.tools import TOOL_CATALOGUE

    config = config or KnownEvalConfig()
    class_ids = {name: k for k, name in enumerate(detector.class_names)}
    kinds = [kind for kind in TOOL_CATALOGUE if kind.name in class_ids]
    if not kinds:
        raise ConfigError(
            f"the detector's classes {list(detector.class_names)} include none of the catalogue's tools "
            f"({[k.name for k in TOOL_CATALOGUE]}): this evaluation places catalogue tools"
        )
    symmetry = {kind.name: kind.yaw_symmetry_deg for kind in TOOL_CATALOGUE}
    rng = np.random.default_rng(config.seed)
    world = PhysicalWorld(scene, physical, seed=config.seed)
    camera = SimulatedD415(world, SimulatedD415Config(seed=config.seed))
    camera.connect()
    runtime_conf = detector.config.conf_threshold
    min_confidence = detector.config.locate_min_confidence
    all_detections: list[ScoredBox] = []
    all_truths: list[TruthBox] = []
    position_errors, yaw_errors, path_s = [], [], []
    try:
        for image_id in range(config.images):
            place_random_tools(world, camera, kinds, rng, config)
            frame = camera.read()
            truth_boxes, truth_poses = _truth(world, camera, class_ids, image_id, config)
            all_truths += truth_boxes
            start = REAL_CLOCK.now()
            output, fit = detector.run_model(frame.rgb)
            if config.perfect_boxes:
                runtime = [Detection(t.class_id, 1.0, t.box_xyxy) for t in truth_boxes]
            else:
                runtime = decode_yolov8(
                    output,
                    conf_threshold=runtime_conf,
                    iou_threshold=detector.config.iou_threshold,
                    letterbox=fit,
                    agnostic=detector.config.agnostic_nms,
                )
            observations = detector.locate(frame, [d for d in runtime if d.confidence >= min_confidence])
            path_s.append(REAL_CLOCK.now() - start)
            scored = (
                runtime
                if config.perfect_boxes
                else decode_yolov8(
                    output,
                    conf_threshold=config.map_conf_threshold,
                    iou_threshold=detector.config.iou_threshold,
                    letterbox=fit,
                    agnostic=detector.config.agnostic_nms,
                )
            )
            all_detections += [ScoredBox(image_id, d.class_id, d.confidence, d.box_xyxy_px) for d in scored]
            for box, pose in zip(truth_boxes, truth_poses, strict=True):
                match = _best_match(box, pose.kind, observations)
                if match is None:
                    continue
                position_errors.append(1000 * float(np.linalg.norm(match.position_m - pose.position_m)))
                yaw_errors.append(
                    math.degrees(yaw_error_rad(match.yaw_rad, pose.yaw_rad, symmetry.get(pose.kind, 360.0)))
                )
            if progress is not None and (image_id + 1) % 20 == 0:
                progress(
                    f"image {image_id + 1}/{config.images}: {len(truth_boxes)} tool(s), "
                    f"{len(runtime)} box(es) ≥ {runtime_conf:g}, {1000 * path_s[-1]:.1f} ms"
                )
        bytes_per_s = _static_update_bytes(camera, detector, config)
    finally:
        camera.close()
    scores = mean_average_precision(all_detections, all_truths, len(detector.class_names))
    return KnownEvalReport(
        map50=scores.map50,
        map50_95=scores.map50_95,
        ap50_per_class={detector.class_names[c]: ap for c, ap in scores.ap50_per_class.items()},
        position_error_mm_median=float(np.median(position_errors)) if position_errors else math.nan,
        position_error_mm_p95=float(np.percentile(position_errors, 95)) if position_errors else math.nan,
        yaw_error_deg_median=float(np.median(yaw_errors)) if yaw_errors else math.nan,
        fps=1.0 / float(np.median(path_s)),
        update_bytes_per_s=bytes_per_s,
        images=config.images,
        truth_boxes=len(all_truths),
        matched=len(position_errors),
    )


def _best_match(truth: TruthBox, kind: str, observations: list[ToolObservation]) -> ToolObservation | None:
    """Return the observation of the truth's kind overlapping its box most (IoU ≥ 0.5), not at the border."""
    candidates = [o for o in observations if o.kind == kind and not o.at_border]
    if not candidates:
        return None
    ious = box_iou(truth.box_xyxy, np.array([o.box_xyxy_px for o in candidates]))
    best = int(np.argmax(ious))
    return candidates[best] if ious[best] >= MATCH_IOU else None


def _static_update_bytes(
    camera: SimulatedD415, detector: KnownToolDetector, config: KnownEvalConfig
) -> float:
    """Return the ObjectUpdate bytes a second the tracker sends while the last scene holds still."""
    frames = round(config.static_s * config.camera_fps)
    if frames == 0:
        return math.nan
    tracker = KnownToolTracker()
    class_ids = {name: k for k, name in enumerate(detector.class_names)}
    sent = 0
    for k in range(frames):
        frame = camera.read()
        if config.perfect_boxes:
            segmentation = camera.ground_truth_view().segmentation
            found = true_tool_boxes(segmentation, camera.world, class_ids, config.min_visible_px)
            detections = [Detection(c, 1.0, box) for _, c, box in found]
            observations = detector.locate(frame, detections)
        else:
            observations = detector.observe(frame)
        updates = tracker.update(observations, k / config.camera_fps, could_see=camera_could_see(frame))
        sent += sum(len(encode(update)) + LINK_OVERHEAD_BYTES for update in updates)
    return sent / (frames / config.camera_fps)
