"""SimulatedD415: the D415 of the simulated physical world, rendered from that world and made D415-like.

It renders the PhysicalWorld it is attached to (sim/world.py, which holds the scene's objects and any
placed there), the same world the simulated robot moves in, with its own SceneRenderer, then applies a
seeded noise model:

- Depth noise in disparity, as in a stereo camera: d = fx·B/Z, d' = d + N(0, subpixel²), Z' = fx·B/d'
  (computed as Z' = Z / (1 + Z·subpixel·n/(fx·B)), n ~ N(0, 1): the same value, no division of a
  disparity image). To first order σ_Z = Z²·subpixel/(fx·B) (librealsense #3904; about 1.4 mm at 0.8 m
  at VGA). Then the depth is quantised to the Z16 depth unit (1 mm by default), as the device reports it.
- Invalid (0) depth: pixels whose true depth jumps by more than `edge_jump_m` to a 4-neighbour (both
  sides of the jump, widened to `edge_band_px`), pixels nearer than `min_range_m` or farther than
  `max_range_m`, and pixels that see nothing. Stereo cameras lose depth at silhouettes where the left and
  right views disagree; the band stands for that (the one-sided occlusion shadow is not modelled).
- Colour: a slight photometric mismatch with the twin's renderer (per-channel gain and offset after a
  gamma, one 256-entry lookup table per channel) and Gaussian noise, so that detectors are not tested on
  pixels identical to the twin's.

Cheap enough for live perception (~3 ms of noise a VGA frame beside the render): the Gaussian draws come
from a pool of NOISE_POOL_SIZE standard normal draws made once per seed (`noise_pool`, exactly mean 0 and
RMS 1), and a frame takes a contiguous window of it from an offset of its own; colour and depth each
have one. Per pixel and per frame the noise is N(0, σ²) as before and independent of its neighbours';
what the pool changes is that values recur: two frames whose offsets lie within a frame's size of each
other carry the same draws, shifted by the offsets' difference (never at the same pixel unless the
offsets are equal, a chance of 1 in NOISE_POOL_SIZE). Nothing here compares frames at a shift.
The clean render (and its edge mask) is kept while the world renders the same (`render_inputs`): a still
world is rendered once, and each frame only draws new noise.

The offsets of frame n come from a generator seeded with (seed, n), so a run is repeatable frame by
frame. The frames keep the twin camera's intrinsics (same scene camera, same renderer maths).
`ground_truth_view()` returns the noise-free depth and geom segmentation: for evaluation only.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from types import TracebackType
from typing import Self

import cv2
import mujoco
import numpy as np

from dualtwin.camera.source import RgbdFrame, believed_camera_pose, optical_pose_from_mujoco_camera
from dualtwin.errors import ConfigError, DeviceError
from dualtwin.sim.world import PhysicalWorld
from dualtwin.spatial import Pose
from dualtwin.twin.render import CameraIntrinsics, SceneRenderer, camera_intrinsics, render_inputs

NOISE_POOL_SIZE = 1 << 22  # standard normal draws a seed's cameras share (16 MiB as float32)
_POOL_SPAWN_KEY = 0xD415  # the pool's stream of a seed, apart from the frames' (seed, n) streams
_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))  # a pixel and its 4-neighbours


def _invalid(name: str, allowed: str, value: object) -> ConfigError:
    return ConfigError(f"SimulatedD415Config.{name} must be {allowed}, got {value!r}")


def _check_range(name: str, value: float, low: float, high: float, unit: str = "") -> None:
    if not (np.isfinite(value) and low <= value <= high):
        raise _invalid(name, f"in [{low:g}, {high:g}]{unit}", value)


def _check_three(name: str, value: tuple[float, float, float], low: float, high: float) -> None:
    if len(value) != 3 or not all(np.isfinite(v) and low <= v <= high for v in value):
        raise _invalid(name, f"3 numbers (R, G, B) in [{low:g}, {high:g}]", value)


@dataclass(frozen=True, kw_only=True)
class SimulatedD415Config:
    """The simulated D415's noise model (see the module doc) and which scene camera it is."""

    camera: str = "d415"
    seed: int = 0
    subpixel_px: float = 0.08  # disparity noise RMS (D415 datasheet-level figure, librealsense #3904)
    baseline_m: float = 0.055
    min_range_m: float = 0.16
    max_range_m: float = 10.0
    depth_unit_m: float = 0.001  # Z16 quantisation step; 0 keeps float depth
    edge_jump_m: float = 0.02  # a true-depth step larger than this to a 4-neighbour invalidates both sides
    edge_band_px: int = 1  # 1: the pixels either side of a jump (2 px); n: the band widened to 2n px; 0: off
    colour_noise_sigma: float = 2.0  # Gaussian noise RMS, in 8-bit levels
    colour_gain: tuple[float, float, float] = (1.03, 1.0, 0.96)
    colour_offset: tuple[float, float, float] = (0.01, 0.0, -0.005)  # fraction of full scale
    colour_gamma: float = 1.05  # out = gain · in^gamma + offset, in and out in [0, 1]

    def __post_init__(self) -> None:
        if not isinstance(self.camera, str) or not self.camera:
            raise _invalid("camera", "a camera name of the scene", self.camera)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise _invalid("seed", "a non-negative integer", self.seed)
        _check_range("subpixel_px", self.subpixel_px, 0.0, 1.0, " px")
        _check_range("baseline_m", self.baseline_m, 0.01, 0.5, " m")
        _check_range("min_range_m", self.min_range_m, 0.0, 5.0, " m")
        _check_range("max_range_m", self.max_range_m, 0.1, 100.0, " m")
        if not self.min_range_m < self.max_range_m:
            raise _invalid("max_range_m", f"greater than min_range_m {self.min_range_m}", self.max_range_m)
        _check_range("depth_unit_m", self.depth_unit_m, 0.0, 0.01, " m")
        _check_range("edge_jump_m", self.edge_jump_m, 1e-4, 10.0, " m")
        if isinstance(self.edge_band_px, bool) or not isinstance(self.edge_band_px, int):
            raise _invalid("edge_band_px", "an integer in [0, 5]", self.edge_band_px)
        _check_range("edge_band_px", self.edge_band_px, 0, 5, " px")
        _check_range("colour_noise_sigma", self.colour_noise_sigma, 0.0, 50.0, " levels")
        _check_three("colour_gain", self.colour_gain, 0.5, 2.0)
        _check_three("colour_offset", self.colour_offset, -0.2, 0.2)
        _check_range("colour_gamma", self.colour_gamma, 0.5, 2.0)

    def depth_noise_rms_m(self, depth_m: np.ndarray | float, fx_px: float) -> np.ndarray | float:
        """Return the model's depth noise RMS in metres at z-depth depth_m: Z²·subpixel/(fx·baseline)."""
        return np.square(depth_m) * self.subpixel_px / (fx_px * self.baseline_m)


@dataclass(frozen=True)
class GroundTruthView:
    """EVALUATION ONLY: the noise-free view of the simulated camera (what the D415 would see if perfect).

    `depth_m` H×W float32 (0 where nothing is hit, no range or edge invalidation), `segmentation` H×W int32
    geom ids of the physical world's model (−1 for background), `rgb` the world's own render before the
    colour mismatch and noise, at `timestamp_s` (compare with RgbdFrame.timestamp_s).
    """

    rgb: np.ndarray
    depth_m: np.ndarray
    segmentation: np.ndarray
    intrinsics: CameraIntrinsics
    camera_pose: Pose
    timestamp_s: float


def edge_mask(depth_m: np.ndarray, jump_m: float, band_px: int) -> np.ndarray:
    """Return the H×W mask of pixels within band_px of a depth jump larger than jump_m (0 counts as far)."""
    if band_px == 0:
        return np.zeros(depth_m.shape, bool)
    z = np.where(depth_m > 0, depth_m, np.inf).astype(np.float32)
    # A jump to some 4-neighbour, either way, is the neighbourhood's max above the pixel or its min below
    # (cv2's borders add nothing to a max or a min).
    with np.errstate(invalid="ignore"):  # inf − inf between two empty pixels: nan, which is no jump
        mask = (cv2.dilate(z, _CROSS) - z) > jump_m
        mask |= (z - cv2.erode(z, _CROSS)) > jump_m
    if band_px > 1:
        size = 2 * band_px - 1
        mask = cv2.dilate(mask.view(np.uint8), np.ones((size, size), np.uint8)).view(bool)
    return mask


@functools.lru_cache(maxsize=2)
def noise_pool(seed: int, tail: int) -> np.ndarray:
    """Return seed's NOISE_POOL_SIZE standard normal draws (float32, read-only), its first `tail` repeated
    after them, so that a window of up to `tail` draws from any offset below NOISE_POOL_SIZE is one slice.

    The draws are shifted and scaled to a mean of exactly 0 and an RMS of exactly 1 over the pool.
    """
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(_POOL_SPAWN_KEY,)))
    draws = rng.standard_normal(NOISE_POOL_SIZE)
    draws -= draws.mean()
    draws /= draws.std()
    pool = np.concatenate((draws, draws[:tail])).astype(np.float32)
    pool.flags.writeable = False
    return pool


@dataclass(frozen=True)
class _CleanView:
    """The noise-free render of one world state and what the noise model derives from it alone."""

    inputs: np.ndarray  # render_inputs of the world it shows
    rgb: np.ndarray
    depth_m: np.ndarray
    scaled_depth: np.ndarray  # Z·subpixel/(fx·B), float32: Z' = Z / (1 + scaled_depth·n)
    always_invalid: np.ndarray  # nothing hit, or at a depth jump


class SimulatedD415:
    """The simulated physical world's D415: renders the world it is attached to, with D415-like noise.

    An RgbdSource. It sees the world as it is at each `read()` (lock-step, like the robot that moves in
    the same world). One GL context per camera: create it once and reuse it.
    """

    def __init__(self, world: PhysicalWorld, config: SimulatedD415Config | None = None) -> None:
        self.world = world
        self.config = config or SimulatedD415Config()
        self._renderer: SceneRenderer | None = None
        self._intrinsics: CameraIntrinsics | None = None
        self._cam_id = -1
        self._extrinsics: Pose | None = None
        self._frame_count = 0
        self._clean: _CleanView | None = None
        self._clean_colour: tuple[np.ndarray, np.ndarray] | None = (
            None  # (render inputs, rgb) of a colour read
        )
        self._pool: np.ndarray | None = None
        self._colour_lut = _colour_lut(self.config)

    # --- lifecycle -------------------------------------------------------------------------------
    def connect(self) -> None:
        """Create the renderer for the world's scene camera."""
        if self._renderer is not None:
            return
        model = self.world.model
        name = self.config.camera
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if cam_id < 0:
            names = [model.camera(i).name for i in range(model.ncam)]
            raise ConfigError(
                f"SimulatedD415Config.camera {name!r} is not in the physical world; it has {names}"
            )
        scene_cam = next((cam for cam in self.world.scene.cameras if cam.name == name), None)
        width, height = (scene_cam.width_px, scene_cam.height_px) if scene_cam else (640, 480)
        self._renderer = SceneRenderer(model, width, height)
        self._intrinsics = camera_intrinsics(model, cam_id, width, height)
        self._cam_id = cam_id
        self._frame_count = 0
        self._clean = None
        self._clean_colour = None
        self._pool = noise_pool(self.config.seed, 3 * width * height)
        # A camera knows its extrinsics only as calibrated: the scene's pose (and calibration), not where the
        # world's camera really is when [physical.cameras] sets a pose error.
        self._extrinsics = believed_camera_pose(self.world.scene, name)

    def close(self) -> None:
        """Free the renderer; safe to call twice."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
            self._clean = None
            self._clean_colour = None

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self.close()

    def _require_connected(self) -> SceneRenderer:
        if self._renderer is None:
            raise DeviceError(
                "SimulatedD415 is not connected: call connect() first, or use it in a `with` block."
            )
        return self._renderer

    # --- RgbdSource ------------------------------------------------------------------------------
    @property
    def intrinsics(self) -> CameraIntrinsics:
        """The pinhole intrinsics of the frames, the same as the twin's render of the same scene camera."""
        self._require_connected()
        assert self._intrinsics is not None
        return self._intrinsics

    @property
    def camera_pose(self) -> Pose:
        """The optical frame's pose in the world as the scene believes it (x right, y down, z forward; see
        camera.source): its extrinsic calibration, which [physical.cameras] pose errors make wrong."""
        self._require_connected()
        return self._extrinsics if self._extrinsics is not None else self._true_pose()

    def _true_pose(self) -> Pose:
        data = self.world.data
        return optical_pose_from_mujoco_camera(
            data.cam_xpos[self._cam_id].copy(), data.cam_xmat[self._cam_id].reshape(3, 3)
        )

    def read(self) -> RgbdFrame:
        """Render the world as it is now and return it with D415-like noise (frame n uses seed (seed, n))."""
        clean = self._clean_view()
        frame_id = self._frame_count
        self._frame_count += 1
        rng = np.random.default_rng((self.config.seed, frame_id))
        colour_offset, depth_offset = (int(o) for o in rng.integers(0, NOISE_POOL_SIZE, 2))
        return RgbdFrame(
            rgb=self._noisy_colour(clean.rgb, colour_offset),
            depth_m=self._noisy_depth(clean, depth_offset),
            intrinsics=self.intrinsics,
            camera_pose=self.camera_pose,
            timestamp_s=self.world.time_s,
            frame_id=frame_id,
        )

    def read_colour(self) -> np.ndarray:
        """Render the world as it is now and return only the frame's noisy colour image (H×W×3 uint8).

        The same image, bit for bit, as `read().rgb` would be for this frame (it counts as one: frame n
        uses seed (seed, n) either way), without the depth pass, its edge mask and its noise: a video
        stream's frame, which carries no depth, costs about two thirds of a full read.
        """
        rgb = self._clean_rgb()
        frame_id = self._frame_count
        self._frame_count += 1
        rng = np.random.default_rng((self.config.seed, frame_id))
        colour_offset, _ = (int(o) for o in rng.integers(0, NOISE_POOL_SIZE, 2))
        return self._noisy_colour(rgb, colour_offset)

    def ground_truth_view(self) -> GroundTruthView:
        """EVALUATION ONLY: the noise-free depth, geom segmentation and colour of the current view.

        Call it right after read(), before the world advances, to get the truth of that frame (then only
        the segmentation is rendered). Operator- and remote-side code must not use it: a real camera has
        no such thing.
        """
        renderer = self._require_connected()
        clean = self._clean_view()
        view = renderer.render(self.world.data, self._cam_id, rgb=False, depth=False, segmentation=True)
        assert view.segmentation is not None
        return GroundTruthView(
            rgb=clean.rgb.copy(),
            depth_m=clean.depth_m.copy(),
            segmentation=view.segmentation,
            intrinsics=self.intrinsics,
            camera_pose=self._true_pose(),
            timestamp_s=self.world.time_s,
        )

    # --- noise model -----------------------------------------------------------------------------
    def _clean_view(self) -> _CleanView:
        """The noise-free render of the world as it is now: the last one while the world renders the same."""
        renderer = self._require_connected()
        data = self.world.data
        inputs = render_inputs(self.world.model, data)
        if self._clean is not None and np.array_equal(inputs, self._clean.inputs):
            return self._clean
        view = renderer.render(data, self._cam_id, rgb=True, depth=True)
        assert view.rgb is not None and view.depth is not None
        c = self.config
        always_invalid = edge_mask(view.depth, c.edge_jump_m, c.edge_band_px)
        always_invalid |= view.depth <= 0
        per_m = np.float32(c.subpixel_px / (self.intrinsics.fx * c.baseline_m))  # σ_Z = Z² · per_m
        self._clean = _CleanView(inputs, view.rgb, view.depth, view.depth * per_m, always_invalid)
        return self._clean

    def _clean_rgb(self) -> np.ndarray:
        """The noise-free colour of the world as it is now: a full clean view's, or a colour-only render's
        (kept while the world renders the same, as `_clean_view` keeps its own)."""
        renderer = self._require_connected()
        data = self.world.data
        inputs = render_inputs(self.world.model, data)
        if self._clean is not None and np.array_equal(inputs, self._clean.inputs):
            return self._clean.rgb
        if self._clean_colour is not None and np.array_equal(inputs, self._clean_colour[0]):
            return self._clean_colour[1]
        view = renderer.render(data, self._cam_id, rgb=True, depth=False)
        assert view.rgb is not None
        self._clean_colour = (inputs, view.rgb)
        return view.rgb

    def _pool_window(self, offset: int, shape: tuple[int, ...]) -> np.ndarray:
        assert self._pool is not None
        return self._pool[offset : offset + int(np.prod(shape))].reshape(shape)

    def _noisy_depth(self, clean: _CleanView, offset: int) -> np.ndarray:
        c = self.config
        true_depth = clean.depth_m
        if c.subpixel_px > 0:
            # Z' = fx·B / (fx·B/Z + subpixel·n) = Z / (1 + (Z·subpixel/(fx·B))·n); a denominator ≤ 0 is a
            # disparity the noise pushed through zero (a far pixel): no depth.
            denominator = cv2.multiply(clean.scaled_depth, self._pool_window(offset, true_depth.shape))
            denominator += np.float32(1.0)
            depth = cv2.divide(true_depth, denominator)
            invalid = denominator <= 0
        else:
            depth = true_depth.copy()
            invalid = np.zeros(true_depth.shape, bool)
        if c.depth_unit_m > 0:
            depth *= np.float32(1.0 / c.depth_unit_m)
            np.rint(depth, out=depth)
            depth *= np.float32(c.depth_unit_m)
        invalid |= clean.always_invalid
        invalid |= depth < np.float32(c.min_range_m)
        invalid |= depth > np.float32(c.max_range_m)
        np.copyto(depth, np.float32(0.0), where=invalid)
        return depth

    def _noisy_colour(self, rgb: np.ndarray, offset: int) -> np.ndarray:
        c = self.config
        x = cv2.LUT(rgb, self._colour_lut)  # float32 levels: gain · in^gamma + offset
        if c.colour_noise_sigma > 0:
            x = cv2.scaleAdd(self._pool_window(offset, rgb.shape), c.colour_noise_sigma, x)
        # Rounded to the nearest level and saturated at 255 (below 0 clipped first: no absolute value).
        return cv2.convertScaleAbs(cv2.max(x, 0.0))


def _colour_lut(config: SimulatedD415Config) -> np.ndarray:
    """Return the 1×256×3 float32 table of out = (gain · (in/255)^gamma + offset) · 255, per channel."""
    levels = np.arange(256, dtype=np.float64)[:, None] / 255.0
    out = np.asarray(config.colour_gain) * np.power(levels, config.colour_gamma) + np.asarray(
        config.colour_offset
    )
    return (255.0 * out).astype(np.float32)[None]
