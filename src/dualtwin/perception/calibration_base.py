"""The robot base's pose from depth: DT2's render of the robot against the cameras' depth (ICP).

The robot's geometry and joints are known (the twin's model, the measured joints), so where its base
stands is the one rigid transform that lays the twin's rendered robot onto what each camera measures, in
every frame at once. Each iteration renders the twin (with the current base estimate, from each
camera's registered pose) at the measured joints of each frame, pairs each camera pixel on the robot with
the rendered surface at the same pixel (projective association, as KinectFusion does: the poses differ by
millimetres), and solves the point-to-plane least squares for a small turn and shift of the base. Points
are weighted by the D415's depth noise (∝ Z², so a far camera counts less) and gated: a pixel whose
measurement is farther than the gate from the rendered surface (an edge, the gripper's own motion, a
foreign object) is left out. The rendered silhouette is eroded first, since a pixel at an edge meets the
surface at a grazing angle.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import mujoco
import numpy as np

from dualtwin.camera.source import RgbdFrame, deproject_pixels
from dualtwin.errors import ConfigError
from dualtwin.spatial import Pose, matrix_to_quat
from dualtwin.twin.twin import DigitalTwin


@dataclass(frozen=True, kw_only=True)
class BaseIcpConfig:
    """How the base is fitted: iterations, the association gates and the silhouette erosion."""

    iterations: int = 12
    first_gate_m: float = 0.02  # the first iteration's: the base may start centimetres off at the tool
    gate_m: float = 0.006  # from the second iteration on
    erode_px: int = 2
    table_clearance_m: float = 0.004  # points this close to the table top are the table, not the robot
    converged_m: float = 1e-5  # stop when an update moves the base less than this (and turns it < 1e-5 rad)

    def __post_init__(self) -> None:
        if (
            isinstance(self.iterations, bool)
            or not isinstance(self.iterations, int)
            or not 1 <= self.iterations <= 100
        ):
            raise ConfigError(
                f"BaseIcpConfig.iterations must be an integer in [1, 100], got {self.iterations!r}"
            )
        if not 0.001 <= self.gate_m <= self.first_gate_m <= 0.2:
            raise ConfigError(
                "BaseIcpConfig gates must satisfy 0.001 ≤ gate_m ≤ first_gate_m ≤ 0.2 m, got "
                f"{self.gate_m} and {self.first_gate_m}"
            )
        if not 0 <= self.erode_px <= 10:
            raise ConfigError(f"BaseIcpConfig.erode_px must be in [0, 10], got {self.erode_px}")
        if not 0.0 <= self.table_clearance_m <= 0.05:
            raise ConfigError(
                f"BaseIcpConfig.table_clearance_m must be in [0, 0.05] m, got {self.table_clearance_m}"
            )
        if not 0.0 < self.converged_m <= 0.001:
            raise ConfigError(f"BaseIcpConfig.converged_m must be in (0, 0.001] m, got {self.converged_m}")


@dataclass(frozen=True)
class RobotView:
    """One camera frame of the robot, the camera's registered pose, and the joints measured with it."""

    camera: str
    frame: RgbdFrame
    camera_pose: Pose  # the optical frame in the table frame, as registered (not the frame's own belief)
    joints_rad: np.ndarray
    gripper: float


@dataclass(frozen=True)
class BaseFit:
    """The fitted base pose (table frame), the points the last iteration used and their RMS residual."""

    base_pose: Pose
    points: int
    residual_rms_m: float
    iterations: int


def _rotation_of(omega: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(omega))
    if angle < 1e-15:
        return np.eye(3)
    rotation, _ = cv2.Rodrigues(omega.reshape(3, 1))
    return rotation


def _surface(depth_m: np.ndarray, mask: np.ndarray, intrinsics, camera_pose: Pose):
    """Return the table-frame points (H×W×3) of a rendered depth and their camera-facing unit normals,
    with the mask of pixels whose four neighbours are on the same surface.

    Computed only over the mask's bounding box: a good pixel and its four neighbours are all in the mask,
    so in the box. Elsewhere the points and normals are zero.
    """
    height, width = depth_m.shape
    points = np.zeros((height, width, 3))
    normals = np.zeros_like(points)
    good = np.zeros(mask.shape, bool)
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if not len(rows):
        return points, normals, good
    top, bottom, left, right = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    window = (slice(top, bottom), slice(left, right))
    v, u = np.mgrid[top:bottom, left:right]
    crop = points[window]  # views into the full arrays: what is written here is what is returned
    crop[:] = camera_pose.apply(deproject_pixels(intrinsics, u, v, depth_m[window]).reshape(-1, 3)).reshape(
        crop.shape
    )
    du = crop[1:-1, 2:] - crop[1:-1, :-2]
    dv = crop[2:, 1:-1] - crop[:-2, 1:-1]
    crop_normals = normals[window]
    crop_normals[1:-1, 1:-1] = np.cross(du, dv)
    length = np.linalg.norm(crop_normals, axis=2)
    m = mask[window]
    crop_good = good[window]
    crop_good[1:-1, 1:-1] = m[1:-1, 1:-1] & m[1:-1, 2:] & m[1:-1, :-2] & m[2:, 1:-1] & m[:-2, 1:-1]
    # A neighbour farther than a few pixels' worth of surface is across an edge, not on this surface.
    step = np.maximum(np.linalg.norm(du, axis=2), np.linalg.norm(dv, axis=2))
    crop_good[1:-1, 1:-1] &= step < 0.02
    crop_good &= length > 0
    crop_normals[crop_good] /= length[crop_good][:, None]
    towards_camera = camera_pose.position - crop
    flip = np.einsum("ijk,ijk->ij", crop_normals, towards_camera) < 0
    crop_normals[flip] *= -1
    return points, normals, good


def fit_base_pose(
    twin: DigitalTwin,
    views: list[RobotView],
    initial_base: Pose,
    config: BaseIcpConfig | None = None,
) -> BaseFit:
    """Return the base pose (table frame) that lays the twin's robot onto the views' depth (module doc).

    `twin` is built with the registered cameras (its scene's calibration) and is moved here: its robot
    mount is set to each iterate. `initial_base` is where to start, usually the nominal base.
    """
    config = config or BaseIcpConfig()
    if not views:
        raise ConfigError("fitting the base needs at least one camera frame of the robot")
    model = twin.model
    mount = model.body("robot_mount").id
    robot_ids = np.asarray(twin.robot_geom_ids, int)
    kernel = np.ones((2 * config.erode_px + 1,) * 2, np.uint8) if config.erode_px else None
    base = initial_base
    points_used, residual_rms, done = 0, float("nan"), 0
    for iteration in range(config.iterations):
        model.body_pos[mount] = base.position
        model.body_quat[mount] = base.quaternion
        gate = config.first_gate_m if iteration == 0 else config.gate_m
        rows, rhs, weights = [], [], []
        for view in views:
            twin.sync_joints(view.joints_rad, gripper=view.gripper)
            k = view.frame.intrinsics
            rendered = twin.render(view.camera, width=k.width, height=k.height, rgb=False, segmentation=True)
            robot = np.isin(rendered.segmentation, robot_ids) & (rendered.depth > 0)
            if kernel is not None:
                robot = cv2.erode(robot.astype(np.uint8), kernel).astype(bool)
            model_points, normals, good = _surface(rendered.depth, robot, k, view.camera_pose)
            measured = view.frame.depth_m
            use = good & (measured > 0)
            v, u = np.nonzero(use)
            observed = view.camera_pose.apply(deproject_pixels(k, u, v, measured[v, u]))
            q, n = model_points[v, u], normals[v, u]
            close = (np.linalg.norm(observed - q, axis=1) < gate) & (
                observed[:, 2] > config.table_clearance_m
            )
            observed, q, n, z = observed[close], q[close], n[close], measured[v, u][close]
            rows.append(np.hstack([np.cross(q - base.position, n), n]))
            rhs.append(np.einsum("ij,ij->i", n, observed - q))
            weights.append(1.0 / np.square(z.astype(float)) ** 2)  # 1/σ², σ ∝ Z²
        a = np.concatenate(rows)
        b = np.concatenate(rhs)
        w = np.concatenate(weights)
        if len(b) < 100:
            raise ConfigError(
                f"fitting the base: only {len(b)} camera pixels lie on the rendered robot; the cameras must "
                "see the arm (check the scene's cameras and that the base offset is within centimetres)"
            )
        sw = np.sqrt(w / w.mean())
        delta, *_ = np.linalg.lstsq(a * sw[:, None], b * sw, rcond=None)
        points_used = len(b)
        residual_rms = float(np.sqrt(np.mean(np.square(b - a @ delta))))
        omega, shift = delta[:3], delta[3:]
        turn = _rotation_of(omega)
        # The update turns the robot about its current base origin, then shifts it.
        base = Pose(base.position + shift, matrix_to_quat(turn @ base.rotation))
        done = iteration + 1
        if np.linalg.norm(shift) < config.converged_m and np.linalg.norm(omega) < 1e-5:
            break
    mujoco.mj_forward(model, twin.data)
    return BaseFit(base_pose=base, points=points_used, residual_rms_m=residual_rms, iterations=done)
