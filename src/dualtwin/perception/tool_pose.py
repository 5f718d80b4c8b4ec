"""A known tool's pose on the table from the depth inside its detected box.

The camera sees the top and the near sides of a tool lying on the table. Inside the detector's box,
grown by 2 px (a detector's box may cut a tool's end):

1. The depth is smoothed (a 3×3 mean over valid pixels: the D415's σ_Z of ~1.5 mm at 0.85 m falls to
   ~0.5 mm) only to decide which pixels are the tool; the points themselves keep the raw depth.
2. The support under the tool: the median height of the box's pixels near the table plane (its lower
   part, so the tool's own pixels do not lift it), the table plane where too few are left.
3. The tool's pixels: higher than the support by more than the kind's threshold (0.4 of the height
   most of its top view has, 1–4 mm), lower than the support plus twice its height (the robot's arm
   over it is not the tool); grouped after a 5×5 closing (the stereo edge band cuts a retractor's blade
   facing the camera off its band), the largest group and those at least a quarter of its size (a
   neighbour cut by the box is usually smaller).
4. Their raw depth, deprojected with the intrinsics and the camera's extrinsics, gives world points,
   each weighted by depth² (the table area one pixel covers grows with Z²).
5. In the table plane: the points' principal axes, and the centre of their extents along them (the 2nd
   and 98th weighted percentiles, robust to stray pixels). The same is computed once per kind from its
   catalogue parts (`ToolFootprint`: the top view of the parts tall enough to pass step 3), so the
   reference point is found even when part of the tool is too thin to rise out of the depth noise:
   the rotation is the one taking the kind's principal axes onto the measured ones, the translation
   the one taking the kind's extents centre onto the measured one.
6. Yaw ambiguity: principal axes have no sign. For a kind with no symmetry (360°), three signed cues
   about the extents' centre say which end is which: where the bulk lies (height-weighted mean: a
   scalpel's handle, a retractor's tall blade), where the area lies (scissors' rings), and towards
   which end it widens (forceps' open tips). The sign is the one whose measured cues agree with the
   kind's (their projection on the kind's is at least 0.3 of its length², either way); where they
   barely agree either way, the pose whose projected outline fits the detected box better. A kind
   symmetric under a half turn (180°) needs no sign: its yaw is reported in [−90°, 90°).
6b. The box check: the kind's outline (the convex hull of its top view, at its parts' heights) is
   projected at the depth's pose, both ways round and moved along the tool's axis by up to a quarter of
   its length; a pose that fits the detected box better by more than 0.15 IoU replaces the depth's.
   The box sees what the depth can miss (a thin blade, the end facing the camera); the depth places
   the rest finer. With true boxes, about 2 % of the tools still come out turned half a turn.
7. Height: the reference point is half the kind's height above the support (the contract's point: the
   bounding-box centre of a tool lying flat); for a kind outside the catalogue, half the 95th percentile
   of the points' height.

Frames: the camera pose is the optical frame in the world (camera/source.py); the table plane is world
z = `table_z_m` (the table frame's origin is the table-top centre, so 0).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np

from dualtwin.errors import ConfigError
from dualtwin.perception.yolo import box_iou
from dualtwin.spatial import Pose, quat_from_euler_xyz, quat_to_matrix

_FOOTPRINT_CELL_M = 0.001  # the top view of a kind is rasterised on this grid


class ToolPartLike(Protocol):
    """One primitive of a kind in its tool frame (twin/tools.py's ToolPart)."""

    shape: str
    size_m: tuple[float, ...]
    pos_m: tuple[float, float, float]
    euler_deg: tuple[float, float, float]


class ToolKindLike(Protocol):
    """What this module needs of a catalogue kind (twin/tools.py's ToolKind)."""

    name: str
    parts: Sequence[ToolPartLike]
    dimensions_m: tuple[float, float, float]
    yaw_symmetry_deg: float


@dataclass(frozen=True, kw_only=True)
class ToolPoseConfig:
    """Tuning of the pose from depth; defaults fit a D415 at 0.4–1 m over the table (module doc)."""

    table_z_m: float = 0.0
    support_band_m: float = 0.01  # pixels within this of the table plane may be the support
    smoothing_px: int = 3
    min_threshold_m: float = 0.001  # the tool's pixels rise above the support by 0.4·height, clipped to these
    max_threshold_m: float = 0.004
    threshold_fraction: float = 0.4
    min_points: int = 30  # fewer tool pixels than this: no pose (the box is reported without one)
    extent_percentile: float = 2.0
    # Regions of the tool's pixels kept: those at least this fraction of the largest, after a closing of
    # this size joins parts the stereo edge band cuts apart (a retractor's blade facing the camera).
    component_fraction: float = 0.25
    closing_px: int = 5
    min_cue_m: float = 0.002  # a kind whose direction cues (below) reach this decides the sign by them
    # ... when the measured cues project onto the kind's by at least this fraction of their length²
    min_cue_agreement: float = 0.3
    # Where the depth's cues do not tell the ends apart: the pose whose outline fits the box better by
    # more than this (IoU).
    box_overlap_margin: float = 0.02
    # The box check: the depth's pose, both ways round, moved along its axis by up to this fraction of
    # the kind's length in this many steps each way; taken when it fits the box better by this (IoU).
    box_fit_shift_fraction: float = 0.25
    box_fit_steps: int = 20
    box_fit_gain: float = 0.15
    box_margin_px: float = 2.0

    def __post_init__(self) -> None:
        if not (isinstance(self.smoothing_px, int) and self.smoothing_px >= 1 and self.smoothing_px % 2):
            raise ConfigError(
                f"ToolPoseConfig.smoothing_px must be an odd integer ≥ 1, got {self.smoothing_px}"
            )
        if not 0 < self.min_threshold_m <= self.max_threshold_m:
            raise ConfigError(
                "ToolPoseConfig: need 0 < min_threshold_m ≤ max_threshold_m, got "
                f"{self.min_threshold_m}, {self.max_threshold_m}"
            )
        if not 0 <= self.extent_percentile < 50:
            raise ConfigError(
                f"ToolPoseConfig.extent_percentile must be in [0, 50), got {self.extent_percentile}"
            )
        if self.min_points < 3:
            raise ConfigError(f"ToolPoseConfig.min_points must be ≥ 3, got {self.min_points}")


@dataclass(frozen=True, kw_only=True)
class ToolFootprint:
    """What depth sees of one kind lying flat, in its tool frame (x along the tool, z up; module doc).

    `centre_m`: the centre of the visible top view's extents along its principal axes; `axis_angle_rad`:
    the major principal axis's angle from the tool's +x; `cues_m`: the direction cues (bulk, area,
    widening; module doc, step 6) in that frame; `outline_m`: points of the whole kind's outline (tool
    frame) for the box check. `height_m` is None for a kind outside the catalogue.
    """

    name: str
    height_m: float | None
    size_m: tuple[float, float, float]
    yaw_symmetry_deg: float
    threshold_m: float
    centre_m: np.ndarray
    axis_angle_rad: float
    cues_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    outline_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def directional(self) -> bool:
        """Whether the yaw's sign is worth deciding: a kind with no symmetry and an outline to check."""
        return self.yaw_symmetry_deg >= 360.0 and len(self.outline_m) > 0


def _part_volume_points(shape: str, size_m: Sequence[float]) -> np.ndarray:
    """Return points filling a primitive (part frame, metres) on a ≤1 mm lattice (odd counts: centre kept)."""
    size = np.asarray(size_m, float)
    if shape == "box":
        half = size / 2
    elif shape == "sphere":
        half = np.full(3, size[0] / 2)
    elif shape == "cylinder":
        half = np.array([size[0] / 2, size[0] / 2, size[1] / 2])
    elif shape == "capsule":
        half = np.array([size[0] / 2, size[0] / 2, size[1] / 2 + size[0] / 2])
    else:
        raise ConfigError(f"unknown tool part shape {shape!r}; use box, cylinder, capsule or sphere")
    axes = []
    for h in half:
        n = int(math.ceil(2 * h / _FOOTPRINT_CELL_M / 2)) * 2 + 1
        axes.append(np.linspace(-h, h, max(n, 3)))
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    if shape == "sphere":
        grid = grid[np.linalg.norm(grid, axis=1) <= half[0] + 1e-12]
    elif shape == "cylinder":
        grid = grid[np.hypot(grid[:, 0], grid[:, 1]) <= half[0] + 1e-12]
    elif shape == "capsule":
        along = np.clip(grid[:, 2], -size[1] / 2, size[1] / 2)
        grid = grid[np.hypot(np.hypot(grid[:, 0], grid[:, 1]), grid[:, 2] - along) <= half[0] + 1e-12]
    return grid


def _weighted_midrange(values: np.ndarray, weights: np.ndarray, percent: float) -> float:
    """Return the midpoint of the weighted percent-th and (100 − percent)-th percentiles of values."""
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order])
    ranks = np.searchsorted(
        cumulative, [percent / 100.0 * cumulative[-1], (1 - percent / 100.0) * cumulative[-1]]
    )
    low, high = values[order][np.minimum(ranks, len(values) - 1)]
    return float(low + high) / 2


def _principal_frame(
    xy: np.ndarray, weights: np.ndarray, percentile: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (weighted mean, 2×2 principal axes as columns [major, major⊥], extents centre in them)."""
    w = weights / weights.sum()
    mean = w @ xy
    d = xy - mean
    cov = (d * w[:, None]).T @ d
    _, vectors = np.linalg.eigh(cov)
    major = vectors[:, 1]
    axes = np.column_stack([major, [-major[1], major[0]]])
    coords = d @ axes
    centre = np.array([_weighted_midrange(coords[:, k], w, percentile) for k in range(2)])
    return mean, axes, centre


def _outline_hull(xy_m: np.ndarray, top_m: np.ndarray, bottom_m: np.ndarray, height_m: float) -> np.ndarray:
    """Return the outline's extreme points (tool frame): the top view's convex hull, each corner at the
    top and the bottom of the parts within 3 mm of it. Its projection's box is the tool's image box."""
    hull = cv2.convexHull(xy_m.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    points = []
    for corner in hull:
        near = np.linalg.norm(xy_m - corner, axis=1) <= 0.003
        for z in (float(top_m[near].max()), float(bottom_m[near].min())):
            points.append((corner[0], corner[1], z - height_m / 2))
    return np.array(points)


def _direction_cues(
    along_m: np.ndarray, across_m: np.ndarray, weights: np.ndarray, heights_m: np.ndarray, mid: np.ndarray
) -> np.ndarray:
    """Return three signed cues (m) of which end of the major axis is which, about the extents' centre.

    Where the bulk lies (the height-weighted mean), where the area lies (the mean), and towards which
    end the tool widens (the covariance of the along-axis position with the distance from the axis,
    over the along-axis spread). A half turn flips the sign of all three.
    """
    w = weights / weights.sum()
    mass = weights * heights_m
    bulk = float(mass @ along_m / mass.sum()) - mid[0] if mass.sum() > 0 else 0.0
    mean_along = float(w @ along_m)
    offset = along_m - mean_along
    spread = float(np.sqrt(w @ offset**2))
    width = np.abs(across_m - mid[1])
    widening = float(w @ (offset * (width - w @ width))) / spread if spread > 0 else 0.0
    return np.array([bulk, mean_along - mid[0], widening])


def kind_threshold_m(height_m: float, config: ToolPoseConfig) -> float:
    """Return how far above the support a pixel must be to count as the tool, for a kind this tall."""
    return float(
        np.clip(config.threshold_fraction * height_m, config.min_threshold_m, config.max_threshold_m)
    )


def footprint_of(kind: ToolKindLike, config: ToolPoseConfig | None = None) -> ToolFootprint:
    """Return what depth sees of a catalogue kind lying flat (module doc, step 5)."""
    config = config or ToolPoseConfig()
    height = float(kind.dimensions_m[2])
    points = []
    for part in kind.parts:
        local = _part_volume_points(part.shape, part.size_m)
        rotation = quat_to_matrix(quat_from_euler_xyz(np.radians(part.euler_deg)))
        points.append(local @ rotation.T + np.asarray(part.pos_m, float))
    cloud = np.concatenate(points)
    above_table = cloud[:, 2] + height / 2
    cells = np.floor(cloud[:, :2] / _FOOTPRINT_CELL_M).astype(np.int64)
    keys, inverse = np.unique(cells, axis=0, return_inverse=True)
    top = np.full(len(keys), -np.inf)
    np.maximum.at(top, inverse.reshape(-1), above_table)
    # The threshold follows the height most of the top view has, not the tallest part: a retractor's
    # 38 mm blades must not hide its 2.5 mm band.
    threshold = kind_threshold_m(float(np.median(top)), config)
    bottom = np.full(len(keys), np.inf)
    np.minimum.at(bottom, inverse.reshape(-1), above_table)
    outline = _outline_hull((keys + 0.5) * _FOOTPRINT_CELL_M, top, bottom, height)
    seen = top >= threshold
    if seen.sum() < 3:
        seen[:] = True  # a kind too thin for depth everywhere: its whole outline, for what it is worth
    xy = (keys[seen] + 0.5) * _FOOTPRINT_CELL_M
    mean, axes, centre = _principal_frame(xy, np.ones(len(xy)), config.extent_percentile)
    if axes[0, 0] < 0:  # the eigenvector's sign is arbitrary: make the major axis point along +x
        axes, centre = -axes, -centre
    local = (xy - mean) @ axes
    cues = _direction_cues(local[:, 0], local[:, 1], np.ones(len(xy)), top[seen], centre)
    return ToolFootprint(
        name=kind.name,
        height_m=height,
        size_m=tuple(float(d) for d in kind.dimensions_m),
        yaw_symmetry_deg=float(kind.yaw_symmetry_deg),
        threshold_m=threshold,
        centre_m=mean + axes @ centre,
        axis_angle_rad=float(math.atan2(axes[1, 0], axes[0, 0])),
        cues_m=cues,
        outline_m=outline,
    )


def generic_footprint(name: str, config: ToolPoseConfig | None = None) -> ToolFootprint:
    """Return the footprint of a class outside the catalogue: no template, the smallest threshold."""
    config = config or ToolPoseConfig()
    return ToolFootprint(
        name=name,
        height_m=None,
        size_m=(0.0, 0.0, 0.0),
        yaw_symmetry_deg=360.0,
        threshold_m=config.min_threshold_m,
        centre_m=np.zeros(2),
        axis_angle_rad=0.0,
    )


def wrap_yaw(yaw_rad: float, symmetry_deg: float) -> float:
    """Return yaw wrapped into [−period/2, period/2) for a kind with this symmetry period."""
    period = math.radians(symmetry_deg)
    return float((yaw_rad + period / 2) % period - period / 2)


def yaw_error_rad(yaw_rad: float, true_yaw_rad: float, symmetry_deg: float) -> float:
    """Return |yaw − true| modulo the kind's symmetry period, in [0, period/2]."""
    period = math.radians(symmetry_deg)
    diff = (yaw_rad - true_yaw_rad) % period
    return float(min(diff, period - diff))


@dataclass(frozen=True)
class ToolPoseEstimate:
    """A tool's reference point (world, m), yaw (rad), and the world points it was measured from."""

    position_m: np.ndarray
    yaw_rad: float
    points_m: np.ndarray


def _pose_from_axes(
    mean: np.ndarray, axes: np.ndarray, centre: np.ndarray, footprint: ToolFootprint
) -> tuple[float, np.ndarray]:
    """Return (yaw, reference xy) taking the kind's principal frame and extents centre onto the measured."""
    yaw = math.atan2(axes[1, 0], axes[0, 0]) - footprint.axis_angle_rad
    c, s = math.cos(yaw), math.sin(yaw)
    return yaw, mean + axes @ centre - np.array([[c, -s], [s, c]]) @ footprint.centre_m


def _outline_boxes(
    footprint: ToolFootprint,
    references_xy: np.ndarray,
    reference_z: float,
    yaws: np.ndarray,
    intrinsics,
    camera_pose: Pose,
) -> np.ndarray:
    """Return the image boxes (K×4, xyxy px, clipped to the image) of the kind's outline at K poses."""
    c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    outline = footprint.outline_m
    world = np.stack(
        [
            references_xy[:, :1] + c * outline[:, 0] - s * outline[:, 1],
            references_xy[:, 1:] + s * outline[:, 0] + c * outline[:, 1],
            np.broadcast_to(reference_z + outline[:, 2], (len(yaws), len(outline))),
        ],
        axis=-1,
    )
    optical = (world - camera_pose.position) @ camera_pose.rotation  # world → optical frame
    z = np.maximum(optical[..., 2], 1e-6)
    u = intrinsics.fx * optical[..., 0] / z + intrinsics.cx
    v = intrinsics.fy * optical[..., 1] / z + intrinsics.cy
    return np.stack(
        [
            u.min(axis=1).clip(0, intrinsics.width),
            v.min(axis=1).clip(0, intrinsics.height),
            u.max(axis=1).clip(0, intrinsics.width),
            v.max(axis=1).clip(0, intrinsics.height),
        ],
        axis=1,
    )


def _fit_to_box(
    footprint: ToolFootprint,
    poses: list[tuple[float, np.ndarray]],
    reference_z: float,
    box: np.ndarray,
    view: tuple,
    config: ToolPoseConfig,
) -> tuple[float, np.ndarray]:
    """Return the pose the depth gave (poses[0]), unless one of the poses moved along its axis fits the
    detected box better by more than `box_fit_gain` (IoU): then that one. The box sees what the depth
    can miss (a scalpel's blade, whichever end faces the camera); the depth places the rest finer."""
    reach = config.box_fit_shift_fraction * footprint.size_m[0]
    shifts = np.linspace(-reach, reach, 2 * config.box_fit_steps + 1)
    yaws = np.repeat([p[0] for p in poses], len(shifts))
    along = np.tile(shifts, len(poses))
    starts = np.repeat(np.array([p[1] for p in poses]), len(shifts), axis=0)
    references = starts + along[:, None] * np.column_stack([np.cos(yaws), np.sin(yaws)])
    fits = box_iou(box, _outline_boxes(footprint, references, reference_z, yaws, *view))
    depth_pose = config.box_fit_steps  # poses[0], unshifted
    best = int(np.argmax(fits))
    if fits[best] - fits[depth_pose] > config.box_fit_gain:
        return float(yaws[best]), references[best]
    return poses[0]


def locate_tool(
    depth_m: np.ndarray,
    intrinsics,
    camera_pose: Pose,
    box_xyxy_px: np.ndarray,
    footprint: ToolFootprint,
    config: ToolPoseConfig | None = None,
) -> ToolPoseEstimate | None:
    """Return the tool's pose from the depth inside its box (module doc), or None with too few tool pixels."""
    config = config or ToolPoseConfig()
    height, width = depth_m.shape
    # The pixels looked at: the box grown by a margin, since a detector's box may cut a tool's end.
    x1, y1, x2, y2 = np.asarray(box_xyxy_px, float) + config.box_margin_px * np.array([-1, -1, 1, 1])
    u0, v0 = max(int(math.floor(x1)), 0), max(int(math.floor(y1)), 0)
    u1, v1 = min(int(math.ceil(x2)), width), min(int(math.ceil(y2)), height)
    if u1 - u0 < 3 or v1 - v0 < 3:
        return None
    depth = depth_m[v0:v1, u0:u1].astype(np.float32)
    valid = (depth > 0).astype(np.float32)
    k = (config.smoothing_px, config.smoothing_px)
    total = cv2.boxFilter(depth * valid, -1, k, normalize=False, borderType=cv2.BORDER_REPLICATE)
    count = cv2.boxFilter(valid, -1, k, normalize=False, borderType=cv2.BORDER_REPLICATE)
    enough = count >= max(1, config.smoothing_px**2 // 3)
    smooth = np.where(enough, total / np.maximum(count, 1), 0.0)
    u = np.arange(u0, u1, dtype=np.float64)
    v = np.arange(v0, v1, dtype=np.float64)
    xn = ((u - intrinsics.cx) / intrinsics.fx)[None, :]
    yn = ((v - intrinsics.cy) / intrinsics.fy)[:, None]
    rotation, origin = camera_pose.rotation, camera_pose.position
    # World height of a pixel at depth Z: origin_z + Z·(R[2]·ray), ray = (xn, yn, 1).
    rise = rotation[2, 0] * xn + rotation[2, 1] * yn + rotation[2, 2]
    z_smooth = np.where(smooth > 0, origin[2] + smooth * rise, np.nan)
    has = np.isfinite(z_smooth)

    # The support from every other pixel both ways: a quarter of the work, plenty of pixels still.
    sample = z_smooth[::2, ::2][has[::2, ::2]]
    near_table = sample[np.abs(sample - config.table_z_m) < config.support_band_m]
    support = config.table_z_m
    if len(near_table) >= 20:
        lower = np.percentile(near_table, 20)
        band = near_table[np.abs(near_table - lower) < max(footprint.threshold_m, 0.001)]
        if len(band) >= 10:
            support = float(np.median(band))

    tool_height = footprint.height_m if footprint.height_m is not None else 0.03
    with np.errstate(invalid="ignore"):
        mask = has & (z_smooth > support + footprint.threshold_m)
        mask &= z_smooth < support + 2 * tool_height + 0.01
    mask &= depth > 0
    if mask.sum() < config.min_points:
        return None
    closing = np.ones((config.closing_px, config.closing_px), np.uint8)
    grouped = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, closing)
    labels_count, labels, stats, _ = cv2.connectedComponentsWithStats(grouped, connectivity=8)
    if labels_count > 2:
        areas = stats[1:, cv2.CC_STAT_AREA]
        kept = np.zeros(labels_count, bool)
        kept[1:] = areas >= config.component_fraction * areas.max()
        mask &= kept[labels]
    rows, cols = np.nonzero(mask)
    if len(rows) < config.min_points:
        return None
    z = depth[rows, cols].astype(np.float64)
    optical = np.stack([xn[0, cols] * z, yn[rows, 0] * z, z], axis=1)
    points = optical @ rotation.T + origin
    weights = z * z

    mean, axes, centre = _principal_frame(points[:, :2], weights, config.extent_percentile)
    if footprint.height_m is not None:
        reference_z = support + footprint.height_m / 2
    else:
        reference_z = support + (float(np.percentile(points[:, 2], 95)) - support) / 2
    yaw, reference_xy = _pose_from_axes(mean, axes, centre, footprint)
    box = np.asarray(box_xyxy_px, float)
    view = (intrinsics, camera_pose)
    poses = [(yaw, reference_xy)]
    if footprint.directional:
        flipped = _pose_from_axes(mean, -axes, -centre, footprint)
        if float(np.linalg.norm(footprint.cues_m)) >= config.min_cue_m:
            local = (points[:, :2] - mean) @ axes
            heights = np.clip(points[:, 2] - support, 0.0, None)
            cues = _direction_cues(local[:, 0], local[:, 1], weights, heights, centre)
            agreement = float(cues @ footprint.cues_m) / float(footprint.cues_m @ footprint.cues_m)
        else:
            agreement = 0.0
        fits = box_iou(
            box,
            _outline_boxes(
                footprint,
                np.array([reference_xy, flipped[1]]),
                reference_z,
                np.array([yaw, flipped[0]]),
                *view,
            ),
        )
        if abs(agreement) >= config.min_cue_agreement:
            use_flipped = agreement < 0.0  # the kind's cues, measured the other way round
        elif abs(fits[1] - fits[0]) > config.box_overlap_margin:
            use_flipped = bool(fits[1] > fits[0])  # the depth cannot tell (seen from the side, or alike)
        else:
            use_flipped = agreement < 0.0
        poses = [flipped, poses[0]] if use_flipped else [poses[0], flipped]
    if len(footprint.outline_m) and footprint.height_m is not None:
        yaw, reference_xy = _fit_to_box(footprint, poses, reference_z, box, view, config)
    else:
        yaw, reference_xy = poses[0]
    return ToolPoseEstimate(
        position_m=np.array([reference_xy[0], reference_xy[1], reference_z]),
        yaw_rad=wrap_yaw(yaw, footprint.yaw_symmetry_deg),
        points_m=points,
    )
