"""Offscreen RGB-D and segmentation rendering of a MuJoCo world from any of its cameras.

The backend comes from MUJOCO_GL (egl by default, osmesa as fallback), chosen before mujoco creates a
context, with a DeviceError that says what to install when none loads. RGB and depth come from one
render pass; depth is metric (distance along the optical axis, metres).
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass

import mujoco
import numpy as np

from dualtwin.errors import ConfigError, DeviceError
from dualtwin.twin import gl_context_pool
from dualtwin.twin.render_kernels import metric_depth_flipped, segment_ids_flipped

_BUFFER_SIZE_LOCK = threading.Lock()  # renderers may be made in several threads over one model
SEGMENTATION_SCALES = (1, 2, 4)


def select_gl_backend() -> str:
    """Return the rendering backend in use, setting MUJOCO_GL to egl when the user has not chosen one."""
    return os.environ.setdefault("MUJOCO_GL", "egl")


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels for an image of width × height."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def matrix(self) -> np.ndarray:
        """Return the 3×3 camera matrix K."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])


def camera_intrinsics(model: mujoco.MjModel, camera: str | int, width: int, height: int) -> CameraIntrinsics:
    """Return the intrinsics MuJoCo renders with for a camera at width × height (square pixels).

    Pixel (u, v) integers are pixel centres, as in OpenCV and librealsense: the principal point of a
    centred pinhole is then ((W − 1)/2, (H − 1)/2).
    """
    cam_id = _camera_id(model, camera)
    sensor_w, sensor_h = (float(v) for v in model.cam_sensorsize[cam_id])
    if sensor_h > 0:  # set_camera_intrinsics' pinhole (a device's), scaled to this image size
        focal_x, focal_y, offset_x, offset_y = (float(v) for v in model.cam_intrinsic[cam_id])
        sx, sy = width / sensor_w, height / sensor_h  # pixels per sensor length unit
        return CameraIntrinsics(
            width,
            height,
            focal_x * sx,
            focal_y * sy,
            (width - 1) / 2.0 - offset_x * sx,
            (height - 1) / 2.0 - offset_y * sy,
        )
    fovy = np.radians(model.cam_fovy[cam_id])
    f = 0.5 * height / np.tan(fovy / 2)
    return CameraIntrinsics(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)


def set_camera_intrinsics(model: mujoco.MjModel, camera: str | int, intrinsics: CameraIntrinsics) -> None:
    """Make MuJoCo render `camera` with these pinhole intrinsics (a real camera's, e.g. a RealSense's).

    A render of intrinsics' size then projects a point where `intrinsics` does, fx ≠ fy and an off-centre
    principal point included; a render of another size scales them (as a smaller image of the same
    camera). The camera's fovy no longer applies. MuJoCo takes a sensor size and, in the same length
    units, the focal lengths and the principal point's offset from the sensor's centre; here one unit is
    one pixel of `intrinsics`. Its offset counts towards the image's left and top (measured, in
    tests/twin/test_render_intrinsics.py): the principal point's pixel is the centre minus the offset.
    MuJoCo keeps these in float32, so they read back to ~1e-4 px (a device's own are float32 already).
    """
    cam_id = _camera_id(model, camera)
    k = intrinsics
    model.cam_resolution[cam_id] = (k.width, k.height)
    model.cam_sensorsize[cam_id] = (k.width, k.height)
    model.cam_intrinsic[cam_id] = (k.fx, k.fy, (k.width - 1) / 2.0 - k.cx, (k.height - 1) / 2.0 - k.cy)


def _camera_id(model: mujoco.MjModel, camera: str | int) -> int:
    cam_id = (
        camera if isinstance(camera, int) else mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    )
    if not 0 <= cam_id < model.ncam:
        names = [model.camera(i).name for i in range(model.ncam)]
        raise ConfigError(f"unknown camera {camera!r}; this model has {names}")
    return cam_id


def render_inputs(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """Return, as one float64 vector, what a render reads from a world that changes while it runs.

    The geoms' poses, types, sizes, colours, materials and visibility groups, the materials' colours and
    shading, the lights' poses and colours, the headlight, and the cameras' poses: two equal vectors
    render the same images, so a caller may keep a render until its world's vector changes (the meshes
    and textures a model is built with do not change).
    """
    headlight = model.vis.headlight
    return np.concatenate(
        (
            data.geom_xpos.ravel(),
            data.geom_xmat.ravel(),
            data.cam_xpos.ravel(),
            data.cam_xmat.ravel(),
            data.light_xpos.ravel(),
            data.light_xdir.ravel(),
            model.geom_type,
            model.geom_dataid,
            model.geom_size.ravel(),
            model.geom_rgba.ravel(),
            model.geom_group,
            model.geom_matid,
            model.mat_rgba.ravel(),
            model.mat_emission,
            model.mat_specular,
            model.mat_shininess,
            model.mat_reflectance,
            model.light_active,
            model.light_ambient.ravel(),
            model.light_diffuse.ravel(),
            model.light_specular.ravel(),
            headlight.ambient,
            headlight.diffuse,
            headlight.specular,
            [headlight.active],
        )
    ).astype(np.float64, copy=False)


@dataclass
class RenderedFrame:
    """One render: rgb H×W×3 uint8, depth H×W float32 metres (0 where nothing), optional segmentation."""

    rgb: np.ndarray | None
    depth: np.ndarray | None
    segmentation: np.ndarray | None  # H×W int32 geom id, −1 for background
    intrinsics: CameraIntrinsics


class SceneRenderer:
    """Renders one model offscreen at a fixed size; reuse it across frames (creating it is slow)."""

    def __init__(self, model: mujoco.MjModel, width: int = 640, height: int = 480, max_geom: int = 2000):
        backend = select_gl_backend()
        with _BUFFER_SIZE_LOCK:  # another thread's renderer may have set the fields for its creation
            largest = model.vis.global_.offwidth, model.vis.global_.offheight
        if width > largest[0] or height > largest[1]:
            raise ConfigError(
                f"render size {width}×{height} exceeds the model's offscreen buffer {largest[0]}×{largest[1]}"
            )
        self.model = model
        self.width, self.height = width, height
        self._backend = backend
        try:
            self._gl = gl_context_pool.acquire(backend, width, height)
        except Exception as exc:  # the GL libraries raise many kinds of errors
            raise DeviceError(
                f"no OpenGL context for MUJOCO_GL={backend}: {str(exc).rstrip('.')}. Install Mesa's EGL "
                "(apt-get install libegl1 libgl1-mesa-dri) or OSMesa (apt-get install libosmesa6 and "
                "MUJOCO_GL=osmesa); `dualtwin doctor` checks both."
            ) from exc
        # The offscreen buffer at this renderer's size, not the model's largest (offwidth × offheight,
        # 1280×960 in a scene's model): the software rasteriser clears and resolves the whole buffer each
        # render, ~15 % of a 640×480 one's CPU; the pixels are the same (tested).
        with _BUFFER_SIZE_LOCK:  # the model's size fields, set for the context's creation alone
            visual = model.vis.global_
            saved = visual.offwidth, visual.offheight
            visual.offwidth, visual.offheight = width, height
            try:
                self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
            except BaseException:
                self.close()
                raise
            finally:
                visual.offwidth, visual.offheight = saved
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=max_geom)
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), np.uint8)
        self._depth = np.empty((height, width), np.float32)
        self._seg_buffers: dict[int, tuple[mujoco.MjrRect, np.ndarray]] = {}  # by segmentation_scale

    def _update(self, data: mujoco.MjData, camera: str | int, option: mujoco.MjvOption | None) -> None:
        cam_id = (
            camera
            if isinstance(camera, int)
            else mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        )
        if cam_id < 0 or cam_id >= self.model.ncam:
            names = [self.model.camera(i).name for i in range(self.model.ncam)]
            raise ConfigError(f"unknown camera {camera!r}; this model has {names}")
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = cam_id
        mujoco.mjv_updateScene(
            self.model,
            data,
            option or self._option,
            None,
            self._camera,
            mujoco.mjtCatBit.mjCAT_ALL,
            self._scene,
        )

    def _metric_depth(self, raw: np.ndarray) -> np.ndarray:
        """The depth buffer in metres, top row first (0: nothing hit, like a depth camera's invalid pixel)."""
        # Reverse-Z perspective projection (as mujoco.Renderer undoes it), in float64 for precision.
        extent = self.model.stat.extent
        near = np.float32(self.model.vis.map.znear * extent)
        far = np.float32(self.model.vis.map.zfar * extent)
        c = -(far + near) / (far - near)
        d = -(np.float32(2) * far * near) / (far - near)
        c = np.float32(-0.5) * c - np.float32(0.5)
        d = np.float32(-0.5) * d
        depth = np.empty(raw.shape, np.float32)
        metric_depth_flipped(raw, float(c), float(d), depth)
        return depth

    def render(
        self,
        data: mujoco.MjData,
        camera: str | int,
        *,
        rgb: bool = True,
        depth: bool = True,
        segmentation: bool = False,
        segmentation_scale: int = 1,
        option: mujoco.MjvOption | None = None,
    ) -> RenderedFrame:
        """Return the view of `camera` for the state in `data` (new arrays, safe to keep).

        `option` picks what is drawn (e.g. `option.sitegroup[4] = 1` shows RMPflow's collision spheres).
        `segmentation_scale` 2 or 4 renders the segmentation at 1/2 or 1/4 of the size (each id pixel
        covers 2×2 or 4×4 image pixels): for masks that are dilated anyway, it saves most of that pass.
        Depth and a full-size segmentation without RGB come from one pass.
        """
        if (
            segmentation_scale not in SEGMENTATION_SCALES
            or self.width % segmentation_scale
            or (self.height % segmentation_scale)
        ):
            raise ConfigError(
                f"segmentation_scale must be one of {SEGMENTATION_SCALES} and divide the "
                f"{self.width}×{self.height} image, got {segmentation_scale!r}"
            )
        self._gl.make_current()
        self._update(data, camera, option)
        rgb_out = depth_out = seg_out = None
        if segmentation and depth and not rgb and segmentation_scale == 1:
            # Depth needs no colour: the segmentation pass's own depth buffer is the same, one pass fewer.
            seg_out = self._segmentation(1, depth=True)
            depth_out = self._metric_depth(self._depth)
            segmentation = depth = False
        if rgb or depth:
            mujoco.mjr_render(self._rect, self._scene, self._context)
            mujoco.mjr_readPixels(
                self._rgb if rgb else None, self._depth if depth else None, self._rect, self._context
            )
            if rgb:
                rgb_out = np.flipud(self._rgb).copy()
            if depth:
                depth_out = self._metric_depth(self._depth)
        if segmentation:
            seg_out = self._segmentation(segmentation_scale)
        return RenderedFrame(
            rgb_out,
            depth_out,
            seg_out,
            camera_intrinsics(self.model, self._camera.fixedcamid, self.width, self.height),
        )

    def render_segmentation_window(
        self,
        data: mujoco.MjData,
        camera: str | int,
        window_px: tuple[int, int, int, int],
        option: mujoco.MjvOption | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return (segmentation, metric depth) of the pixels x0 ≤ u < x1, y0 ≤ v < y1 of the full view.

        `window_px` = (x0, y0, x1, y1). One segmentation pass over the window alone: the camera's frustum
        is narrowed to it (MuJoCo sets left and right from the viewport's aspect and the frustum's
        centre), so each pixel is the full view's pixel there.
        """
        x0, y0, x1, y1 = (int(v) for v in window_px)
        if not (0 <= x0 < x1 <= self.width and 0 <= y0 < y1 <= self.height):
            raise ConfigError(f"window_px must lie in the {self.width}×{self.height} view, got {window_px!r}")
        self._gl.make_current()
        self._update(data, camera, option)
        w, h = x1 - x0, y1 - y0
        for k in range(2):  # both eyes of the scene's (mono) stereo pair
            cam = self._scene.camera[k]
            pixel_y = (cam.frustum_top - cam.frustum_bottom) / self.height
            # A device's pinhole (set_camera_intrinsics) gives the frustum its own half-width (fx ≠ fy;
            # MuJoCo's frustum_width is half the near plane's width, as tests/twin/test_render_intrinsics.py
            # shows); a fovy camera has none, and MuJoCo takes the viewport's aspect: square pixels.
            pixel_x = 2.0 * cam.frustum_width / self.width if cam.frustum_width > 0 else pixel_y
            left = cam.frustum_center - 0.5 * self.width * pixel_x
            top = cam.frustum_top
            cam.frustum_top = top - y0 * pixel_y
            cam.frustum_bottom = top - y1 * pixel_y
            cam.frustum_center = left + 0.5 * (x0 + x1) * pixel_x
            if cam.frustum_width > 0:
                cam.frustum_width = 0.5 * w * pixel_x
        rect = mujoco.MjrRect(0, 0, w, h)
        seg_rgb = np.empty((h, w, 3), np.uint8)
        depth = np.empty((h, w), np.float32)
        ids = self._segmentation_pass(rect, seg_rgb, depth)
        return ids, self._metric_depth(depth)

    def _segmentation(self, scale: int, depth: bool = False) -> np.ndarray:
        if scale not in self._seg_buffers:
            w, h = self.width // scale, self.height // scale
            self._seg_buffers[scale] = (mujoco.MjrRect(0, 0, w, h), np.empty((h, w, 3), np.uint8))
        rect, seg_rgb = self._seg_buffers[scale]
        return self._segmentation_pass(rect, seg_rgb, self._depth if depth else None)

    def _segmentation_pass(
        self, rect: mujoco.MjrRect, seg_rgb: np.ndarray, depth: np.ndarray | None
    ) -> np.ndarray:
        flags = self._scene.flags
        saved = flags.copy()
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        try:
            mujoco.mjr_render(rect, self._scene, self._context)
            mujoco.mjr_readPixels(seg_rgb, depth, rect, self._context)
        finally:
            np.copyto(flags, saved)
        lookup = np.full(self._scene.ngeom + 1, -1, np.int32)
        for i in range(self._scene.ngeom):
            g = self._scene.geoms[i]
            if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lookup[g.segid + 1] = g.objid
        ids = np.empty(seg_rgb.shape[:2], np.int32)
        segment_ids_flipped(seg_rgb, lookup, ids)  # the colour-coded segment ids, top row first
        return ids

    def close(self) -> None:
        """Free this renderer's GL objects and give its GL context back for the next renderer."""
        gl = getattr(self, "_gl", None)
        if gl is not None:
            self._gl = None
            context = getattr(self, "_context", None)
            gl_context_pool.release(
                gl, self._backend, self.width, self.height, context.free if context else lambda: None
            )

    def __enter__(self) -> SceneRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
