"""DT2's side of a discrepancy check: its known objects placed, its view rendered, a camera frame compared.

One place for what the evaluation (`experiments/foreign_eval.py`) and the live perception process
(`perception/live_loop.py`) both do each frame, so that what is evaluated is what runs:

- the twin renders the camera's colour and depth at the detector's SSIM size (1/`ssim_downsample_factor`),
  which is all SSIM needs, and its segmentation at the camera's full size in a pass of its own that
  also gives its full-size depth: the self-mask is exact at the silhouette, and the depth gap is compared
  pixel by pixel where the robot is not (perception/self_mask.py, perception/foreign.py). That pass
  covers only the window where DT2's own geoms (robot, placed tools and objects) can show, their
  bounding boxes' corners projected and grown by `WINDOW_MARGIN_PX`; outside it DT2 shows only the table and
  the static cell, whose depth is smooth, and the small render's depth, interpolated up, stands there;
- the twin's camera renders with the frame's pinhole intrinsics (a real camera's own, read from the
  device), its pose being the scene's calibrated pose of that camera, which the frame carries too;
- known objects (`known = true` in a scene file) are placed in the twin as the known-object detector
  would report them, and masked out with the robot: catalogued tools (`kind = ...`) through the twin's
  tool slots (`twin.tools`), other known objects as primitive objects;
- with several cameras, each camera's render can run in a thread of its own beside the others'
  (`TwinViewRenderers`: its own GL contexts and its own copy of DT2's state). MuJoCo's renderer releases
  the GIL while it draws and reads back, so two cameras' renders and detectors overlap on two cores; the
  images are those of DT2's own renderers, bit for bit (tested);
- for the same reason, the full-size window pass of DT2's own renderers can run in a thread of its own
  (perception/camera_workers.py `WindowPassThread`) while the small colour render runs in the caller's:
  the two passes, one after the other ~10 ms of each frame on the 2-core VM, overlap to ~7 ms; the images
  are the same, bit for bit.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import mujoco
import numpy as np

from dualtwin.camera.source import RgbdFrame
from dualtwin.errors import ConfigError, DeviceError
from dualtwin.perception.foreign import DiscrepancyDetector, ForeignObject
from dualtwin.spatial import quat_from_euler_xyz
from dualtwin.twin.render import (
    CameraIntrinsics,
    RenderedFrame,
    SceneRenderer,
    camera_intrinsics,
    set_camera_intrinsics,
)
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.twin import DigitalTwin

if TYPE_CHECKING:
    from dualtwin.perception.camera_workers import WindowPassThread

# The full-size pass reaches this far beyond DT2's own geoms: the self-mask's search band (16 px) and the
# interpolated depth's blur at a silhouette, with room to spare.
WINDOW_MARGIN_PX = 24
_BOX_CORNER_SIGNS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)


@dataclass(frozen=True)
class TwinView:
    """DT2's render of one camera: colour and depth at the detector's SSIM size, segmentation and depth
    (`full_depth`, None when `depth` is already full size) at the camera's. The segmentation shows DT2's
    own geoms (robot, placed tools and objects) exactly; beyond the window it was rendered in it is −1."""

    rgb: np.ndarray
    depth: np.ndarray
    segmentation: np.ndarray
    full_depth: np.ndarray | None


def place_known_objects(twin: DigitalTwin, scene: SceneConfig) -> np.ndarray:
    """Place the scene's known objects in the twin; return the geom ids a detector ignores (robot + them)."""
    for obj in scene.objects:
        if obj.known:
            rotation = quat_from_euler_xyz(np.radians(obj.euler_deg))
            if obj.kind:
                twin.tools.add(obj.kind, obj.pos_m, rotation)
            else:
                twin.add_object(obj.shape, obj.size_m, obj.pos_m, rotation, obj.rgba)
    return masked_geom_ids(twin)


class TwinViewRenderers:
    """DT2's renders of its cameras from renderers of their own: GL contexts of their own and a copy of
    DT2's state (`data`, taken by `sync`), so that one camera's render runs in a thread beside another's.

    A GL context is current in one thread at a time: use an instance from one thread only, the one that
    first renders with it (its contexts are made there), and `close` it from that thread. DT2's model is
    shared (read only while rendering); `sync` copies DT2's state, so DT2 may be synced for the next frame
    only after the renders of this one. Its renders are those of `DigitalTwin.render`, bit for bit.
    """

    def __init__(self, twin: DigitalTwin):
        self.twin = twin
        self.model = twin.model
        self.data = mujoco.MjData(twin.model)
        self.synced = False
        self._renderers: dict[tuple[int, int], SceneRenderer] = {}
        self._thread: int | None = None

    def sync(self) -> None:
        """Copy DT2's state as it is now (its joints synced) for the next renders."""
        mujoco.mj_copyData(self.data, self.model, self.twin.data)
        self.synced = True

    def _renderer(self, width: int, height: int) -> SceneRenderer:
        thread = threading.get_ident()
        if self._thread is None:
            self._thread = thread
        elif thread != self._thread:
            raise DeviceError(
                "TwinViewRenderers used from a second thread: its GL contexts are current in the first"
            )
        if not self.synced:
            raise DeviceError("TwinViewRenderers.sync() DT2's state before rendering with them")
        key = (width, height)
        if key not in self._renderers:
            self._renderers[key] = SceneRenderer(self.model, width, height)
        return self._renderers[key]

    def render(self, camera: str, *, width: int, height: int, segmentation: bool = False) -> RenderedFrame:
        """RGB and depth (and the segmentation) of `camera` at width×height, as `DigitalTwin.render`."""
        return self._renderer(width, height).render(
            self.data, camera, segmentation=segmentation, option=self.twin.render_option
        )

    def render_segmentation_window(
        self, camera: str, window_px: tuple[int, int, int, int], width: int, height: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """A window's segmentation and depth, as `DigitalTwin.render_segmentation_window`."""
        return self._renderer(width, height).render_segmentation_window(
            self.data, camera, window_px, option=self.twin.render_option
        )

    def close(self) -> None:
        """Free the GL contexts (from the thread that rendered with them)."""
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()


def match_frame_intrinsics(twin: DigitalTwin, camera: str, k: CameraIntrinsics) -> None:
    """Give the twin's `camera` the frame's pinhole intrinsics `k` when they differ from its own."""
    own = camera_intrinsics(twin.model, camera, k.width, k.height)
    # MuJoCo keeps them in float32: equal to well under a thousandth of a pixel is the same pinhole.
    if not np.allclose((own.fx, own.fy, own.cx, own.cy), (k.fx, k.fy, k.cx, k.cy), rtol=0.0, atol=1e-3):
        set_camera_intrinsics(twin.model, camera, k)


def render_twin_view(
    detector: DiscrepancyDetector,
    frame: RgbdFrame,
    twin: DigitalTwin,
    camera: str = "d415",
    renderers: TwinViewRenderers | None = None,
    window_thread: WindowPassThread | None = None,
):
    """Render the twin's `camera` as it is now (sync it first) for the detector: a `TwinView`.

    The twin's camera takes the frame's intrinsics first when they differ from its own (a RealSense
    reports its unit's own; a simulated D415's are the twin's already), so both images share one pinhole.
    With `renderers` (synced to the twin), the render is theirs (a thread of their own; the same images),
    else the twin's own; call `match_frame_intrinsics` before renders run side by side. With
    `window_thread` (the twin's own renders only), the full-size window pass runs there, beside the small
    render (the same images).
    """
    if window_thread is not None and (renderers is not None or window_thread.twin is not twin):
        raise ConfigError("render_twin_view: a window_thread is for the twin's own renders (no renderers)")
    k = frame.intrinsics
    match_frame_intrinsics(twin, camera, k)
    source = renderers if renderers is not None else twin
    factor = detector.config.ssim_downsample_factor
    if k.width % factor or k.height % factor:
        factor = 1  # an odd size: render at full size, the detector downsamples itself
    if factor == 1:
        full = source.render(camera, width=k.width, height=k.height, segmentation=True)
        return TwinView(full.rgb, full.depth, full.segmentation, None)
    window = own_geoms_window(twin, camera, k.width, k.height, data=source.data)
    pending = (
        window_thread.submit(camera, window, k.width, k.height)
        if window is not None and window_thread is not None
        else None
    )
    small = source.render(camera, width=k.width // factor, height=k.height // factor)
    segmentation = np.full((k.height, k.width), -1, np.int32)
    small_depth = np.where(small.depth > 0, small.depth, np.float32(detector.config.max_depth_m))
    depth = cv2.resize(small_depth, (k.width, k.height), interpolation=cv2.INTER_LINEAR)
    if window is not None:
        x0, y0, x1, y1 = window
        if pending is not None:
            seg, exact = pending.result()
        else:
            seg, exact = source.render_segmentation_window(camera, window, k.width, k.height)
        segmentation[y0:y1, x0:x1] = seg
        depth[y0:y1, x0:x1] = exact
    return TwinView(small.rgb, small.depth, segmentation, depth)


def own_geoms_window(
    twin: DigitalTwin, camera: str, width: int, height: int, data: mujoco.MjData | None = None
) -> tuple[int, int, int, int] | None:
    """Return the pixel window (x0, y0, x1, y1) where DT2's own geoms can show, None if nowhere.

    Each geom's bounding box (MuJoCo's `geom_aabb`, in the geom's frame) is convex, so the projections of
    its 8 corners bound its image; bounding spheres would bound a long link by a disk as wide as the link
    is long (a window ~35 % larger for the UR3, each pixel of which the full-size pass draws). `data`: a
    copy of the twin's state to read the poses from (`TwinViewRenderers.data`), else the twin's own.
    """
    ids = masked_geom_ids(twin)
    model, data = twin.model, (twin.data if data is None else data)
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    k = camera_intrinsics(model, cam, width, height)
    aabb = model.geom_aabb[ids]  # centre (3), half-size (3), in the geom's frame
    corners_local = aabb[:, None, :3] + aabb[:, None, 3:] * _BOX_CORNER_SIGNS[None, :, :]
    rotation = data.geom_xmat[ids].reshape(-1, 3, 3)
    corners = np.einsum("gij,gcj->gci", rotation, corners_local) + data.geom_xpos[ids][:, None, :]
    # MuJoCo's camera frame: x right, y up, looking along −z.
    local = (corners.reshape(-1, 3) - data.cam_xpos[cam]) @ data.cam_xmat[cam].reshape(3, 3)
    ahead = -local[:, 2]
    if np.any(ahead < 0.01):  # a geom reaches behind the camera: the whole view
        return 0, 0, width, height
    u = k.cx + k.fx * local[:, 0] / ahead
    v = k.cy - k.fy * local[:, 1] / ahead
    x0 = int(max(np.floor(u.min() - WINDOW_MARGIN_PX), 0))
    y0 = int(max(np.floor(v.min() - WINDOW_MARGIN_PX), 0))
    x1 = int(min(np.ceil(u.max() + WINDOW_MARGIN_PX) + 1, width))
    y1 = int(min(np.ceil(v.max() + WINDOW_MARGIN_PX) + 1, height))
    return (x0, y0, x1, y1) if x0 < x1 and y0 < y1 else None


def masked_geom_ids(twin: DigitalTwin) -> np.ndarray:
    """Return DT2's own geoms that a detector masks: the robot, its placed tools and placed objects."""
    placed = [handle.geom_id for handle in twin.objects.placed]
    return np.concatenate([twin.robot_geom_ids, placed, twin.tools.geom_ids()]).astype(int)


def detect_in_view(
    detector: DiscrepancyDetector, frame: RgbdFrame, synth, ignore_geom_ids: np.ndarray
) -> list[ForeignObject]:
    """Return the frame's foreign objects against a render of the twin (`render_twin_view`)."""
    return detector.detect(
        frame.rgb,
        frame.depth_m,
        synth.rgb,
        synth.depth,
        synth.segmentation,
        intrinsics=frame.intrinsics,
        camera_pose=frame.camera_pose,
        ignore_geom_ids=ignore_geom_ids,
        synth_full_depth_m=synth.full_depth,
    )


def detect_against_twin(
    detector: DiscrepancyDetector,
    frame: RgbdFrame,
    twin: DigitalTwin,
    ignore_geom_ids: np.ndarray,
    camera: str = "d415",
) -> list[ForeignObject]:
    """Render the twin's `camera` as it is now (sync it first) and return the frame's foreign objects."""
    return detect_in_view(detector, frame, render_twin_view(detector, frame, twin, camera), ignore_geom_ids)
