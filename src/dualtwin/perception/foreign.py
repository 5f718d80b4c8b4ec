"""Foreign objects: what the real camera sees that the twin does not (RoboTwin, Algorithm 1).

Per frame, from a real RGB-D image and the twin's render of the same camera:

1. SSIM of the colour images (per-channel minimum) and of the depth images (invalid pixels filled, see
   `perception.ssim.fill_invalid_depth`);
2. fusion by pixel-wise minimum, thresholded: a pixel is a candidate where either SSIM is low;
3. erosion then dilation (an opening) to drop speckle from sensor noise;
4. the twin's own geoms that are known (the robot, recognised objects) are masked out at the camera's
   full resolution, dilated only by the error between the twin and the camera measured in this frame
   (perception/self_mask.py), so that a real robot a few pixels off its twin (latency, calibration) does
   not show as a difference while an object beside it keeps all of its visible part;
5. a geometric check: the real surface must be nearer than the twin's by more than the sensor's noise.
   SSIM reacts to any change of appearance, so this is what rejects lighting, shadows and exposure; an
   object on the table always occludes the twin's background (an object *missing* from the real scene,
   farther than the twin, is not a foreign object and is not reported). With hysteresis: components
   need seed pixels clearly nearer, then grow over pixels barely nearer or without real depth;
6. connected components with too few seed pixels dropped, each deprojected with the *real* depth into
   a world-frame point cloud, voxel-downsampled and quantised for the link; with it, the obstacle RMPflow
   is to avoid: that surface extended away from the camera over what it cannot see behind it
   (perception/unseen_volume.py). Components that both touch the self-mask and come within
   `join_across_mask_m` of each other in the world are one object the robot's silhouette cut in two
   (the grouping, splitting and trimming: perception/foreign_grouping.py).

Pixels with no real depth that look unlike the twin where the twin expects a surface beyond the camera's
minimum range are a blind spot (perception/blind_spots.py): something too near the camera to range.

SSIM runs on images area-averaged by `ssim_downsample_factor` (2 by default, for speed); everything
else is at full resolution. The twin can be rendered at that smaller size directly (its RGB then goes to
SSIM as it is); its depth for the depth gap is then either given at full size (`synth_full_depth_m`, the
depth of DT2's full-size segmentation pass: the gap is then pixel by pixel wherever the robot is not) or
interpolated up from the small render, which blurs it at every silhouette.

Camera conventions: `camera_pose` is the camera-to-world transform (4×4 or `Pose`) of the optical frame,
OpenCV / librealsense style (x right in the image, y down, z forward), as `camera.source` uses; set
`camera_frame="mujoco"` to pass MuJoCo's camera frame (x right, y up, looking along −z) as-is. Pixel
(u, v) = (column, row) has its centre at integer coordinates.
"""

from __future__ import annotations

from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np

from dualtwin.errors import ConfigError
from dualtwin.perception.blind_spots import BlindSpot, BlindSpotConfig, find_blind_spots
from dualtwin.perception.foreign_grouping import (
    groups_across_mask,
    seeded_components,
    split_at_holes,
    trim_holes_band,
)
from dualtwin.perception.pixel_kernels import depth_gap_masks, fuse_and_threshold, ids_in_lookup
from dualtwin.perception.point_clouds import voxel_downsample
from dualtwin.perception.self_mask import (
    SelfMask,
    SelfMaskConfig,
    SilhouetteResidual,
    measure_silhouette_residual,
)
from dualtwin.perception.ssim import SsimWorkspace, fill_invalid_depth
from dualtwin.perception.unseen_volume import unseen_volume_points
from dualtwin.spatial import Pose

CAMERA_FRAMES = ("optical", "mujoco")
RGB_REDUCTIONS = ("min", "mean")


class PinholeIntrinsics(Protocol):
    """Pinhole intrinsics in pixels: what `CameraIntrinsics` (twin.render) and a RealSense profile give."""

    fx: float
    fy: float
    cx: float
    cy: float


def _invalid(name: str, allowed: str, value) -> ConfigError:
    return ConfigError(f"DiscrepancyConfig.{name} must be {allowed}, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class DiscrepancyConfig:
    """Tuning of the discrepancy detector; defaults fit a D415 at 0.5–1.5 m over a table at 640×480."""

    # SSIM windows: skimage's defaults (7×7 uniform; or a Gaussian of σ 1.5 px when gaussian_sigma_px).
    ssim_win_size_px: int = 7
    gaussian_sigma_px: float | None = None
    rgb_reduce: str = "min"  # per-channel minimum keeps single-channel (hue) differences
    # SSIM on images area-averaged by this factor, its maps then resized back (everything after it, the
    # depth gap included, is at full resolution, so outlines stay sharp). 2 makes SSIM 4× cheaper (the
    # whole detector ~2.5×) and halves the noise it sees; a 7-px window then spans 14 px. 1: the paper's.
    ssim_downsample_factor: int = 2
    # A pixel is a candidate where its colour SSIM or its depth SSIM is below its threshold (with equal
    # thresholds this is the paper's min-fusion then threshold). Noise-only pixels of a D415 sit ≳ 0.8.
    rgb_ssim_threshold: float = 0.6
    depth_ssim_threshold: float = 0.6
    # Depth relief counted as structure by the depth SSIM (C2 = (0.03·L)²), see depth_ssim_map.
    depth_data_range_m: float = 0.25
    # Opening against speckle: one 3×3 erosion removes blobs ≤ 2 px wide, the dilation restores the rest.
    erode_kernel_px: int = 3
    erode_iterations: int = 1
    dilate_kernel_px: int = 3
    dilate_iterations: int = 1
    # Margin around known geoms (robot, recognised objects): None measures it each frame (self_mask);
    # a number fixes it (~1° of joint lag moves the UR3's wrist by ~7 mm, ~6 px at 0.8 m).
    ignore_dilation_px: int | None = None
    self_mask: SelfMaskConfig = field(default_factory=SelfMaskConfig)
    # The obstacle behind a seen surface: extended this far away from the camera along each pixel's ray,
    # never past DT2's own surface there (the table is known to be solid); 0: the surface alone.
    unseen_depth_m: float = 0.05
    blind_spots: BlindSpotConfig = field(default_factory=BlindSpotConfig)
    # Two components touching the self-mask whose clouds come this near are one object the robot cuts
    # (a pen is ~1 cm wide; 0: never joined).
    join_across_mask_m: float = 0.02
    # Depth gap (twin depth − real depth) with hysteresis: a component needs seed pixels, nearer than the
    # twin by max(seed_depth_gap_m, seed_gap_sigmas·σ(z)), and grows over candidate pixels nearer by
    # max(grow_depth_gap_m, grow_gap_sigmas·σ(z)) or without real depth (stereo holes at silhouettes),
    # so the foot of an object, within a few mm of the table, is not cut off. σ(z) = depth_noise_per_m·z²
    # is a stereo camera's RMS depth noise: 0.08 px subpixel / (fx 659 px · baseline 55 mm) for a D415 at
    # VGA, 1.4 mm at 0.8 m, 5 mm at 1.5 m. Seeds at ≥ 8 mm (≥ 5σ at 0.8 m) keep noise out while a 2 cm
    # object still has seeds; growth at 3 mm (2σ) joins only stray table pixels next to an object.
    depth_noise_per_m: float = 0.0022
    seed_depth_gap_m: float = 0.008
    seed_gap_sigmas: float = 4.0
    grow_depth_gap_m: float = 0.003
    grow_gap_sigmas: float = 2.0
    min_component_area_px: int = 60
    # Pixels with a seed-sized depth gap are candidates even where SSIM is high (flat faces).
    seeds_are_candidates: bool = True
    max_depth_m: float = 3.0  # beyond this the sensor is not trusted: depth clipped, all "far" equal
    voxel_size_m: float = 0.005
    quantisation_step_m: float = 0.001  # points are rounded to this for the wire (mm: int16 holds ±32 m)
    camera_frame: str = "optical"

    def __post_init__(self) -> None:
        for name in ("ssim_win_size_px", "erode_kernel_px", "dilate_kernel_px"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1 and value % 2 == 1 and value <= 31):
                raise _invalid(name, "an odd integer in [1, 31]", value)
        if self.ssim_win_size_px < 3:
            raise _invalid("ssim_win_size_px", "an odd integer in [3, 31]", self.ssim_win_size_px)
        if self.ssim_downsample_factor not in (1, 2, 4):
            raise _invalid("ssim_downsample_factor", "1, 2 or 4", self.ssim_downsample_factor)
        if self.gaussian_sigma_px is not None and not 0.3 <= self.gaussian_sigma_px <= 5.0:
            raise _invalid("gaussian_sigma_px", "None or in [0.3, 5] px", self.gaussian_sigma_px)
        if self.rgb_reduce not in RGB_REDUCTIONS:
            raise _invalid("rgb_reduce", f"one of {RGB_REDUCTIONS}", self.rgb_reduce)
        for name in ("rgb_ssim_threshold", "depth_ssim_threshold"):
            if not -1.0 < getattr(self, name) <= 1.0:
                raise _invalid(name, "in (−1, 1] (SSIM's range)", getattr(self, name))
        for name in ("erode_iterations", "dilate_iterations", "min_component_area_px"):
            value = getattr(self, name)
            if not (isinstance(value, int) and 0 <= value <= 100_000):
                raise _invalid(name, "an integer ≥ 0", value)
        fixed = self.ignore_dilation_px
        if fixed is not None and (
            isinstance(fixed, bool) or not isinstance(fixed, int) or not 0 <= fixed <= 64
        ):
            raise _invalid("ignore_dilation_px", "None (measured each frame) or an integer in [0, 64]", fixed)
        if not (np.isfinite(self.join_across_mask_m) and 0.0 <= self.join_across_mask_m <= 0.2):
            raise _invalid("join_across_mask_m", "in [0, 0.2] m", self.join_across_mask_m)
        if not (np.isfinite(self.unseen_depth_m) and 0.0 <= self.unseen_depth_m <= 1.0):
            raise _invalid("unseen_depth_m", "in [0, 1] m", self.unseen_depth_m)
        for name in ("depth_data_range_m", "max_depth_m", "voxel_size_m", "quantisation_step_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise _invalid(name, "a positive number of metres", value)
        for name in ("depth_noise_per_m", "seed_gap_sigmas", "grow_gap_sigmas", "grow_depth_gap_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise _invalid(name, "≥ 0", value)
        if not (np.isfinite(self.seed_depth_gap_m) and self.seed_depth_gap_m >= self.grow_depth_gap_m):
            raise _invalid(
                "seed_depth_gap_m", f"≥ grow_depth_gap_m ({self.grow_depth_gap_m} m)", self.seed_depth_gap_m
            )
        if self.seed_gap_sigmas < self.grow_gap_sigmas:
            raise _invalid(
                "seed_gap_sigmas", f"≥ grow_gap_sigmas ({self.grow_gap_sigmas})", self.seed_gap_sigmas
            )
        if self.quantisation_step_m > self.voxel_size_m:
            raise _invalid(
                "quantisation_step_m", f"≤ voxel_size_m ({self.voxel_size_m} m)", self.quantisation_step_m
            )
        if self.camera_frame not in CAMERA_FRAMES:
            raise _invalid("camera_frame", f"one of {CAMERA_FRAMES}", self.camera_frame)


@dataclass(frozen=True)
class ForeignObject:
    """One thing the real camera sees and the twin does not.

    `mask` is H×W bool; `points_m` the voxel-downsampled world-frame cloud (N×3, quantised);
    `centroid_m` the mean of the deprojected points of all its pixels with real depth (before
    downsampling); `pixel_count` counts the mask, holes in the real depth included;
    `bbox_px` is (x, y, width, height) of the mask in pixels; `obstacle_points_m` the cloud RMPflow is
    to avoid: `points_m` and the unseen volume behind them (DiscrepancyConfig.unseen_depth_m), quantised
    the same way (None: `points_m` itself).
    """

    mask: np.ndarray
    points_m: np.ndarray
    centroid_m: np.ndarray
    pixel_count: int
    bbox_px: tuple[int, int, int, int]
    obstacle_points_m: np.ndarray | None = None

    @property
    def obstacle_m(self) -> np.ndarray:
        """The cloud to avoid: the unseen volume's when there is one, else the surface's."""
        return self.points_m if self.obstacle_points_m is None else self.obstacle_points_m


@dataclass(frozen=True)
class DiscrepancyDebug:
    """The intermediate images of one detection, H×W each, for tuning and display."""

    rgb_ssim: np.ndarray  # float32
    depth_ssim: np.ndarray  # float32
    fused_ssim: np.ndarray  # float32, pixel-wise minimum of the two
    candidate_mask: np.ndarray  # bool: thresholded and opened
    ignored_mask: np.ndarray  # bool: known geoms, dilated (the self-mask)
    seed_mask: np.ndarray  # bool: real depth nearer than the twin's by the seed gap
    grow_mask: np.ndarray  # bool: nearer by the growth gap, or no real depth
    mask: np.ndarray  # bool: the union of the objects' masks
    objects: list[ForeignObject] = field(default_factory=list)
    residual: SilhouetteResidual | None = None  # the self-mask's measure (None: a fixed dilation)
    blind_spots: list[BlindSpot] = field(default_factory=list)
    real_valid: np.ndarray | None = None  # bool: the real depth is valid (in range, no hole)


def camera_to_world_matrix(camera_pose: np.ndarray | Pose, camera_frame: str = "optical") -> np.ndarray:
    """Return the 4×4 optical-frame-to-world transform of a pose given in `camera_frame`."""
    if isinstance(camera_pose, Pose):
        t = camera_pose.matrix()
    else:
        t = np.asarray(camera_pose, dtype=float)
        if t.shape != (4, 4) or not np.all(np.isfinite(t)):
            raise ConfigError(f"camera_pose must be a Pose or a finite 4×4 matrix, got shape {t.shape}")
    if camera_frame == "mujoco":
        t = t.copy()
        t[:3, 1:3] *= -1.0  # a half turn about x: MuJoCo (y up, looking along −z) → optical
    elif camera_frame != "optical":
        raise ConfigError(f"camera_frame must be one of {CAMERA_FRAMES}, got {camera_frame!r}")
    return t


def deproject_pixels(
    u_px: np.ndarray,
    v_px: np.ndarray,
    depth_m: np.ndarray,
    intrinsics: PinholeIntrinsics,
    camera_to_world: np.ndarray,
) -> np.ndarray:
    """Return the N×3 world points of pixels (u column, v row) at depths along the optical axis."""
    z = np.asarray(depth_m, dtype=np.float64)
    x = (np.asarray(u_px, dtype=np.float64) - intrinsics.cx) * (z / intrinsics.fx)
    y = (np.asarray(v_px, dtype=np.float64) - intrinsics.cy) * (z / intrinsics.fy)
    points_cam = np.stack((x, y, z), axis=1)
    return points_cam @ camera_to_world[:3, :3].T + camera_to_world[:3, 3]


@dataclass(frozen=True)
class SeenView:
    """What one camera frame showed, for deciding later whether a remembered obstacle was seen there.

    `depth_m` the camera's depth (0 invalid), `hidden_mask` where the view was hidden by DT2's own geoms
    (the self-mask), `camera_to_world` the optical frame's 4×4 pose; `noise_per_m` σ(z)/z² of the depth.
    """

    depth_m: np.ndarray
    hidden_mask: np.ndarray
    intrinsics: PinholeIntrinsics
    camera_to_world: np.ndarray
    noise_per_m: float


class DiscrepancyDetector:
    """Finds foreign objects by comparing a real RGB-D frame with the twin's render (Algorithm 1).

    Keeps SSIM buffers for the last image size, so one detector per camera stream; not thread-safe.
    With `parallel`, the colour SSIM of each frame runs in a thread of its own while this one does the
    depth steps and the self-mask, which do not need it (OpenCV's filters and the numba kernels release
    the GIL; docs/architecture.md, "The frame's cost"); the same results, bit for bit (tested). `close`
    ends the thread.
    """

    def __init__(self, config: DiscrepancyConfig | None = None, *, parallel: bool = False):
        self.config = config or DiscrepancyConfig()
        c = self.config
        self._colour_thread = ThreadPoolExecutor(1, "dualtwin-ssim") if parallel else None
        self._workspace: SsimWorkspace | None = None
        self._depth_workspace: SsimWorkspace | None = None
        self._erode_kernel = np.ones((c.erode_kernel_px, c.erode_kernel_px), np.uint8)
        self._dilate_kernel = np.ones((c.dilate_kernel_px, c.dilate_kernel_px), np.uint8)
        self._self_mask = SelfMask(c.self_mask)
        self.last_seen: SeenView | None = None  # the last frame's view, for hidden-obstacle memory
        self.last_residual: SilhouetteResidual | None = None  # the last frame's self-mask measure
        self.last_blind_spots: list[BlindSpot] = []  # the last frame's

    def close(self) -> None:
        """End the colour SSIM's thread (with `parallel`); safe to call twice."""
        if self._colour_thread is not None:
            self._colour_thread.shutdown()
            self._colour_thread = None

    def _workspaces_for(self, height: int, width: int) -> tuple[SsimWorkspace, SsimWorkspace]:
        if self._workspace is None or self._workspace.shape != (height, width):
            c = self.config
            win = {"win_size": c.ssim_win_size_px, "gaussian_sigma_px": c.gaussian_sigma_px}
            self._workspace = SsimWorkspace(height, width, **win)
            self._depth_workspace = SsimWorkspace(height, width, **win)  # float32, with an offset
        return self._workspace, self._depth_workspace

    def detect(
        self,
        real_rgb: np.ndarray,
        real_depth_m: np.ndarray,
        synth_rgb: np.ndarray,
        synth_depth_m: np.ndarray,
        synth_segmentation: np.ndarray | None,
        *,
        intrinsics: PinholeIntrinsics,
        camera_pose: np.ndarray | Pose,
        ignore_geom_ids: Iterable[int] = (),
        synth_full_depth_m: np.ndarray | None = None,
    ) -> list[ForeignObject]:
        """Return the foreign objects, largest first (see the module docstring for the steps).

        rgb H×W×3 uint8, depth H×W metres along the optical axis (0 = invalid), segmentation H×W geom
        ids of the twin's render, or H/2×W/2 or H/4×W/4 from a smaller segmentation render (−1
        background; None: nothing is ignored); `ignore_geom_ids` are the twin's geoms that are not
        foreign (the robot, recognised objects); `synth_full_depth_m` the twin's depth at H×W when its
        colour render is smaller (None: its small depth interpolated up).
        """
        return self.detect_with_debug(
            real_rgb,
            real_depth_m,
            synth_rgb,
            synth_depth_m,
            synth_segmentation,
            intrinsics=intrinsics,
            camera_pose=camera_pose,
            ignore_geom_ids=ignore_geom_ids,
            synth_full_depth_m=synth_full_depth_m,
        ).objects

    def detect_with_debug(
        self,
        real_rgb: np.ndarray,
        real_depth_m: np.ndarray,
        synth_rgb: np.ndarray,
        synth_depth_m: np.ndarray,
        synth_segmentation: np.ndarray | None,
        *,
        intrinsics: PinholeIntrinsics,
        camera_pose: np.ndarray | Pose,
        ignore_geom_ids: Iterable[int] = (),
        synth_full_depth_m: np.ndarray | None = None,
    ) -> DiscrepancyDebug:
        """Return the objects with every intermediate image of `detect`."""
        c = self.config
        h, w = real_depth_m.shape[:2]
        factor = c.ssim_downsample_factor
        # The twin may be rendered at the SSIM's size already (1/factor): see the module docstring.
        small_synth = (
            factor > 1
            and synth_depth_m.shape == (h // factor, w // factor)
            and (h % factor == 0 and w % factor == 0)
        )
        sh, sw = (h // factor, w // factor) if small_synth else (h, w)
        for name, image, shape in (
            ("real_rgb", real_rgb, (h, w, 3)),
            ("real_depth_m", real_depth_m, (h, w)),
            ("synth_rgb", synth_rgb, (sh, sw, 3)),
            ("synth_depth_m", synth_depth_m, (sh, sw)),
        ):
            if image.shape != shape:
                raise ConfigError(
                    f"{name} must have shape {shape} (the synthetic images may also be 1/"
                    f"ssim_downsample_factor of the real ones), got {image.shape}"
                )
        if synth_segmentation is not None and synth_segmentation.shape not in {
            (h // f, w // f) for f in (1, 2, 4) if h % f == 0 and w % f == 0
        }:
            raise ConfigError(
                f"synth_segmentation must have shape {(h, w)} (or 1/2, 1/4 of it), got "
                f"{synth_segmentation.shape}"
            )
        if synth_full_depth_m is not None and synth_full_depth_m.shape != (h, w):
            raise ConfigError(f"synth_full_depth_m must have shape {(h, w)}, got {synth_full_depth_m.shape}")
        camera_to_world = camera_to_world_matrix(camera_pose, c.camera_frame)
        # 1. The colour SSIM needs the colour images alone: in its own thread (with `parallel`) while this
        # one does the depth steps and the self-mask.
        ssim_w, ssim_h = (sw, sh) if small_synth else _ssim_size(h, w, factor, c.ssim_win_size_px)
        ws, depth_ws = self._workspaces_for(ssim_h, ssim_w)
        colour_args = (real_rgb, synth_rgb, small_synth, factor, (h, w), ws)
        colour = None
        if self._colour_thread is not None:
            colour = self._colour_thread.submit(self._colour_ssim, *colour_args)
        if small_synth:
            # "Nothing on the ray" becomes far before interpolating; interpolated, the twin's depth is
            # blurred at every silhouette: hence synth_full_depth_m.
            synth_small_depth = fill_invalid_depth(synth_depth_m, synth_depth_m, max_depth_m=c.max_depth_m)[1]
            synth_full_depth = (
                synth_full_depth_m
                if synth_full_depth_m is not None
                else cv2.resize(synth_small_depth, (w, h), interpolation=cv2.INTER_LINEAR)
            )
        else:
            synth_full_depth = synth_depth_m if synth_full_depth_m is None else synth_full_depth_m
        # Invalid depth filled (ssim.fill_invalid_depth's rules) and, in the same pass, step 5's real
        # geometric difference: the real surface nearer than the twin's beyond the noise, gap >
        # max(floor, n·σ(z)); seeds need real depth, growth also crosses pixels without it
        # (perception/pixel_kernels.py: as numpy steps these were ~2.5 ms of full-frame passes).
        real_depth = np.empty((h, w), np.float32)
        synth_depth = np.empty((h, w), np.float32)
        real_valid, seed_mask, grow_mask = (np.empty((h, w), bool) for _ in range(3))
        depth_gap_masks(
            np.ascontiguousarray(real_depth_m, np.float32),
            np.ascontiguousarray(synth_full_depth, np.float32),
            np.float32(c.max_depth_m),
            np.float32(c.depth_noise_per_m),
            np.float32(c.seed_depth_gap_m),
            np.float32(c.seed_gap_sigmas),
            np.float32(c.grow_depth_gap_m),
            np.float32(c.grow_gap_sigmas),
            real_depth,
            synth_depth,
            real_valid,
            seed_mask,
            grow_mask,
        )

        # 1. The depth SSIM.
        if small_synth:
            depth_ssim = self._depth_ssim(
                depth_ws, cv2.resize(real_depth, (sw, sh), interpolation=cv2.INTER_AREA), synth_small_depth
            )
        elif factor > 1:
            depth_ssim = self._depth_ssim(
                depth_ws,
                cv2.resize(real_depth, (ssim_w, ssim_h), interpolation=cv2.INTER_AREA),
                cv2.resize(synth_depth, (ssim_w, ssim_h), interpolation=cv2.INTER_AREA),
            )
        else:
            depth_ssim = self._depth_ssim(depth_ws, real_depth, synth_depth)
        if factor > 1:
            depth_ssim = cv2.resize(depth_ssim, (w, h), interpolation=cv2.INTER_LINEAR)

        # 4. Known geoms (robot, recognised objects) of the twin, widened by the error measured now; ahead
        # of the candidates, since it does not need the colour SSIM (which may still be running).
        known_mask = _geom_mask(synth_segmentation, ignore_geom_ids, (h, w))
        if known_mask.shape != (h, w):  # a smaller segmentation render: each id pixel covers f×f
            known_mask = cv2.resize(known_mask.view(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).view(
                bool
            )
        residual = None
        if c.ignore_dilation_px is None:
            residual = measure_silhouette_residual(
                known_mask, synth_full_depth, real_depth_m, seed_mask, intrinsics.fx, c.self_mask
            )
            widening_px = residual.widening_px
        else:
            widening_px = c.ignore_dilation_px
        ignored_mask = self._self_mask.widen(known_mask, widening_px)

        # 2. Candidates: low colour or depth SSIM, or (with seeds_are_candidates) a seed-sized depth gap:
        # SSIM compares local structure, so the flat inside of a face whose colour is close to the
        # table's in one channel keeps a high SSIM, while its depth is plainly nearer. The fused map
        # (the pixel-wise minimum) comes from the same pass.
        rgb_ssim = colour.result() if colour is not None else self._colour_ssim(*colour_args)
        fused_ssim = np.empty((h, w), np.float32)
        candidate = np.empty((h, w), np.uint8)
        fuse_and_threshold(
            np.ascontiguousarray(rgb_ssim, np.float32),
            np.ascontiguousarray(depth_ssim, np.float32),
            np.float32(c.rgb_ssim_threshold),
            np.float32(c.depth_ssim_threshold),
            seed_mask,
            c.seeds_are_candidates,
            fused_ssim,
            candidate,
        )

        # 3. Opening against speckle.
        if c.erode_iterations:
            candidate = cv2.erode(candidate, self._erode_kernel, iterations=c.erode_iterations)
        if c.dilate_iterations:
            candidate = cv2.dilate(candidate, self._dilate_kernel, iterations=c.dilate_iterations)
        candidate_mask = candidate.view(bool)

        allowed = candidate_mask & ~ignored_mask
        objects = self._components(
            allowed & grow_mask,
            allowed & seed_mask,
            real_valid,
            real_depth,
            synth_depth,
            intrinsics,
            camera_to_world,
        )
        objects = self._join_across_self_mask(objects, ignored_mask, real_valid)
        mask = np.zeros((h, w), bool)
        for obj in objects:
            mask |= obj.mask
        blind_spots = find_blind_spots(
            real_valid, rgb_ssim, synth_full_depth, ignored_mask, c.rgb_ssim_threshold, c.blind_spots
        )
        self.last_residual, self.last_blind_spots = residual, blind_spots
        self.last_seen = SeenView(
            depth_m=real_depth_m,
            hidden_mask=ignored_mask,
            intrinsics=intrinsics,
            camera_to_world=camera_to_world,
            noise_per_m=c.depth_noise_per_m,
        )
        return DiscrepancyDebug(
            rgb_ssim=rgb_ssim,
            depth_ssim=depth_ssim,
            fused_ssim=fused_ssim,
            candidate_mask=candidate_mask,
            ignored_mask=ignored_mask,
            seed_mask=seed_mask,
            grow_mask=grow_mask,
            mask=mask,
            objects=objects,
            residual=residual,
            blind_spots=blind_spots,
            real_valid=real_valid,
        )

    def _colour_ssim(self, real_rgb, synth_rgb, small_synth: bool, factor: int, shape, ws) -> np.ndarray:
        """Step 1's colour SSIM (the channels reduced by `rgb_reduce`) at the camera's size (h, w)."""
        c = self.config
        h, w = shape
        if small_synth:
            real_rgb = cv2.resize(real_rgb, (w // factor, h // factor), interpolation=cv2.INTER_AREA)
        elif factor > 1:
            small = _ssim_size(h, w, factor, c.ssim_win_size_px)
            real_rgb = cv2.resize(real_rgb, small, interpolation=cv2.INTER_AREA)
            synth_rgb = cv2.resize(synth_rgb, small, interpolation=cv2.INTER_AREA)
        rgb_ssim = ws.plane(real_rgb[..., 0], synth_rgb[..., 0], data_range=255.0)
        channel = np.empty_like(rgb_ssim)
        for k in (1, 2):
            ws.plane(real_rgb[..., k], synth_rgb[..., k], data_range=255.0, out=channel)
            if c.rgb_reduce == "min":
                np.minimum(rgb_ssim, channel, out=rgb_ssim)
            else:
                rgb_ssim += channel
        if c.rgb_reduce == "mean":
            rgb_ssim /= np.float32(3)
        if factor > 1:
            rgb_ssim = cv2.resize(rgb_ssim, (w, h), interpolation=cv2.INTER_LINEAR)
        return rgb_ssim

    def _depth_ssim(
        self, depth_ws: SsimWorkspace, real_depth: np.ndarray, synth_depth: np.ndarray
    ) -> np.ndarray:
        """Step 1's depth SSIM, at the size of the depth images given."""
        # float32 with the twin's mean depth as offset: 2× faster than float64, equal within 1e-4.
        offset = float(synth_depth.mean(dtype=np.float64))
        return depth_ws.plane(
            real_depth, synth_depth, data_range=self.config.depth_data_range_m, offset=offset
        )

    def _components(
        self,
        region: np.ndarray,
        seeds: np.ndarray,
        real_valid: np.ndarray,
        real_depth: np.ndarray,
        synth_depth: np.ndarray,
        intrinsics: PinholeIntrinsics,
        camera_to_world: np.ndarray,
    ) -> list[ForeignObject]:
        c = self.config
        objects = []
        for (x, y), component in seeded_components(region, seeds, c.min_component_area_px):
            box = (slice(y, y + component.shape[0]), slice(x, x + component.shape[1]))
            for part in split_at_holes(component, real_valid[box], seeds[box], c.min_component_area_px):
                objects.append(
                    self._object(
                        part, real_valid[box], (x, y), real_depth, synth_depth, intrinsics, camera_to_world
                    )
                )
        objects.sort(key=lambda obj: -obj.pixel_count)
        return objects

    def _join_across_self_mask(
        self, objects: list[ForeignObject], ignored_mask: np.ndarray, real_valid: np.ndarray
    ) -> list[ForeignObject]:
        """Join the pieces of one object that the robot's silhouette cut apart (see the module doc).

        Two components that both touch the self-mask and whose clouds come within `join_across_mask_m`
        are one object seen on both sides of an arm or a pen in front of it.
        """
        groups = groups_across_mask(
            [obj.mask for obj in objects],
            [obj.points_m for obj in objects],
            ignored_mask,
            self.config.join_across_mask_m,
        )
        if len(groups) == len(objects):
            return objects
        joined = [
            objects[g[0]] if len(g) == 1 else self._merge([objects[k] for k in g], real_valid) for g in groups
        ]
        return sorted(joined, key=lambda obj: -obj.pixel_count)

    def _merge(self, parts: list[ForeignObject], real_valid: np.ndarray) -> ForeignObject:
        c = self.config
        step = c.quantisation_step_m
        mask = np.logical_or.reduce([part.mask for part in parts])
        weights = np.array([np.count_nonzero(part.mask & real_valid) for part in parts], float)
        centroid = (np.stack([part.centroid_m for part in parts]) * weights[:, None]).sum(
            axis=0
        ) / weights.sum()
        points = (
            np.round(voxel_downsample(np.vstack([p.points_m for p in parts]), c.voxel_size_m) / step) * step
        )
        obstacle = None
        if any(part.obstacle_points_m is not None for part in parts):
            merged = voxel_downsample(np.vstack([part.obstacle_m for part in parts]), c.voxel_size_m)
            obstacle = np.round(merged / step) * step
        ys, xs = np.nonzero(mask)
        return ForeignObject(
            mask=mask,
            points_m=points,
            centroid_m=centroid,
            pixel_count=int(len(ys)),
            bbox_px=(int(xs.min()), int(ys.min()), int(np.ptp(xs)) + 1, int(np.ptp(ys)) + 1),
            obstacle_points_m=obstacle,
        )

    def _object(
        self,
        part: np.ndarray,
        valid: np.ndarray,
        origin_px: tuple[int, int],
        real_depth: np.ndarray,
        synth_depth: np.ndarray,
        intrinsics: PinholeIntrinsics,
        camera_to_world: np.ndarray,
    ) -> ForeignObject:
        """One object from its pixels (`part`, in the box at origin_px) and the real depth."""
        c = self.config
        x, y = origin_px
        valid_inside = part & valid
        inside = trim_holes_band(part, valid_inside)
        rows, cols = np.nonzero(valid_inside)
        rows += y
        cols += x
        points = deproject_pixels(cols, rows, real_depth[rows, cols], intrinsics, camera_to_world)
        step = c.quantisation_step_m
        cloud = np.round(voxel_downsample(points, c.voxel_size_m) / step) * step
        obstacle = None
        if c.unseen_depth_m > 0 and len(rows):
            volume = unseen_volume_points(
                cols,
                rows,
                real_depth[rows, cols],
                synth_depth[rows, cols],
                intrinsics,
                camera_to_world,
                depth_m=c.unseen_depth_m,
                step_m=c.voxel_size_m,
            )
            obstacle = np.round(voxel_downsample(np.vstack((cloud, volume)), c.voxel_size_m) / step) * step
        h, w = real_depth.shape
        object_mask = np.zeros((h, w), bool)
        bh, bw = inside.shape
        object_mask[y : y + bh, x : x + bw] = inside
        ys, xs = np.nonzero(inside)
        return ForeignObject(
            mask=object_mask,
            points_m=cloud,
            centroid_m=points.mean(axis=0),
            pixel_count=int(len(ys)),
            bbox_px=(x + int(xs.min()), y + int(ys.min()), int(np.ptp(xs)) + 1, int(np.ptp(ys)) + 1),
            obstacle_points_m=obstacle,
        )


def _ssim_size(h: int, w: int, factor: int, win_size_px: int) -> tuple[int, int]:
    """The (width, height) SSIM runs at for h×w images: 1/factor, never below the window."""
    return (max(w // factor, win_size_px), max(h // factor, win_size_px)) if factor > 1 else (w, h)


_MAX_LOOKUP_ID = 1 << 20  # geom ids beyond: np.isin (a MuJoCo model has far fewer geoms)


def _geom_mask(
    segmentation: np.ndarray | None, geom_ids: Iterable[int], shape: tuple[int, int]
) -> np.ndarray:
    """Return where the segmentation shows one of `geom_ids`."""
    ids = np.asarray(list(geom_ids) if not isinstance(geom_ids, np.ndarray) else geom_ids, dtype=np.int64)
    if segmentation is None or ids.size == 0:
        return np.zeros(shape, bool)
    if (
        segmentation.dtype != np.int32
        or segmentation.ndim != 2
        or ids.min() < 0
        or ids.max() > _MAX_LOOKUP_ID
    ):
        return np.isin(segmentation, ids)
    # A table indexed by id, one pass (pixel_kernels.ids_in_lookup): np.isin's own table costs ~0.7 ms.
    lookup = np.zeros(int(ids.max()) + 1, bool)
    lookup[ids] = True
    out = np.empty(segmentation.shape, bool)
    ids_in_lookup(segmentation, lookup, out)
    return out
