"""The randomised physical world the known-tool training images are rendered from (perception/dataset.py).

One `PhysicalWorld` is built once and re-dressed for every image from a generator seeded with
(seed, image index), so an image depends on nothing but those two numbers. What varies (domain
randomisation, so that a detector trained here is not fitted to one look of the cell):

- **tools**: none in about 6 % of the images, else 1–8, of kinds drawn uniformly (up to
  `TOOLS_PER_KIND` of a kind), lying flat at a uniform yaw, at points drawn over the image *widened by
  8 % on every side* and cast onto the table top, so that tools cut by the border are common; two
  tools' reference points stay `MIN_TOOL_GAP_M` apart (they may still overlap a little, as on a tray);
- **distractors**: 0–6 foreign objects in the object slots (boxes, cylinders, capsules, spheres of
  1–8 cm, any colour, greys and thin sticks among them as hard negatives), and the paper's spiral sheet
  at a random place and yaw on the table (absent in about 10 % of the images);
- **lighting**: each light's intensity, tint and direction, the headlight's ambient and diffuse;
- **colours**: the table top (wood, greys, surgical drape blues and greens, anything), the sheet's tint,
  the floor;
- **the robot**: random joint configurations about a spread of poses over the table, rejected while
  the arm touches the table or anything on it, so that it is often in view and occluding tools;
- **the camera**: its mount jittered by up to 1.5 cm and its aim by about 1.5°, around the scene's D415.

Colour jitter (brightness, contrast, saturation, hue, an occasional blur) is applied to the camera's
frame afterwards (`jitter_colour`), on top of the D415's own noise model.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import mujoco
import numpy as np

from dualtwin.camera.simulated import SimulatedD415
from dualtwin.errors import ConfigError
from dualtwin.sim.world import PhysicalWorld
from dualtwin.spatial import quat_from_axis_angle, quat_from_euler_xyz
from dualtwin.twin.objects import ObjectSlots
from dualtwin.twin.scene import camera_quat
from dualtwin.twin.scene_config import ObjectSlotsConfig, SceneConfig
from dualtwin.twin.tool_slots import ToolHandle
from dualtwin.twin.tools import CLASS_NAMES, tool_kind

TOOLS_PER_KIND = 3
MAX_TOOLS = 8
NO_TOOL_FRACTION = 0.06
MAX_DISTRACTORS = 6
BORDER_WIDENING = 0.08  # tool points are drawn over the image widened by this fraction on every side
MIN_TOOL_GAP_M = 0.035
TABLE_MARGIN_M = 0.03  # a tool's reference point stays this far inside the table's edge
ROBOT_BASE_CLEARANCE_M = 0.13  # nothing is placed this close to the robot base (it stands there)
ROBOT_TRIES = 12
# Joint offsets from the home pose, rad (pan, shoulder, elbow, wrist 1, 2, 3): wide enough that the arm
# crosses much of the camera's view, narrow enough that most draws clear the table.
ROBOT_SPREAD_RAD = np.array([1.1, 0.5, 0.7, 0.9, 0.9, np.pi])


@dataclass(frozen=True)
class PlacedTool:
    """A tool of one image: its handle in the world's tool slots and its class id."""

    handle: ToolHandle
    class_id: int


def dataset_scene(base: SceneConfig | None = None) -> SceneConfig:
    """Return the scene the dataset is rendered in: base (the default cell) with room for its tools."""
    base = base or SceneConfig()
    slots = ObjectSlotsConfig(
        spheres=MAX_DISTRACTORS,
        boxes=MAX_DISTRACTORS,
        cylinders=MAX_DISTRACTORS,
        capsules=MAX_DISTRACTORS,
        tools_per_kind=TOOLS_PER_KIND,
    )
    return SceneConfig(
        timestep_s=base.timestep_s,
        table=base.table,
        sheet=base.sheet,
        robot=base.robot,
        cameras=base.cameras,
        object_slots=slots,
        home_joints_rad=base.home_joints_rad,
    )


class RandomisedCell:
    """The physical world and its D415, re-dressed at random for each image (module doc)."""

    def __init__(self, world: PhysicalWorld, camera: SimulatedD415) -> None:
        self.world, self.camera = world, camera
        m = world.model
        self._objects = ObjectSlots(m, world.data)
        if not any(self._objects.capacity(shape) for shape in ("sphere", "box", "cylinder", "capsule")):
            raise ConfigError(
                "the dataset's world has no object slots for its distractors: build it with "
                "PhysicalWorld(dataset_scene(), keep_object_slots=True)"
            )
        self._table = m.geom("table_top").id
        self._sheet = m.geom("sheet").id
        self._sheet_mat = int(m.geom_matid[self._sheet])
        self._floor_mat = int(m.mat("floor").id)
        self._lights = [m.light(name).id for name in ("key_light", "fill_light")]
        self._cam = m.camera(camera.config.camera).id
        scene_cam = next(c for c in world.scene.cameras if c.name == camera.config.camera)
        self._cam_pos = np.array(scene_cam.pos_m, float)
        self._cam_look = np.array(scene_cam.look_at_m, float)
        # What is randomised starts from the model's own values, kept to draw around them.
        self._light_diffuse = m.light_diffuse[self._lights].copy()
        self._light_dir = m.light_dir[self._lights].copy()
        self._sheet_pos = m.geom_pos[self._sheet].copy()
        self._home = np.array(world.scene.home_joints_rad, float)
        self._qpos0 = world.data.qpos.copy()
        table = world.scene.table
        self._table_half = np.array(table.size_m) / 2 - TABLE_MARGIN_M
        self._base_xy = np.array(world.scene.robot.base_pos_m[:2], float)
        robot_root = m.body("base_link").id
        self._robot_geoms = {
            g for g in range(m.ngeom) if m.body_rootid[m.geom_bodyid[g]] == m.body_rootid[robot_root]
        }

    # --- one image -------------------------------------------------------------------------------
    def dress(self, rng: np.random.Generator) -> list[PlacedTool]:
        """Re-dress the world for one image (module doc); return the tools placed."""
        self.world.tools.clear()
        self._objects.clear()
        self._dress_look(rng)
        self._aim_camera(rng)
        mujoco.mj_camlight(self.world.model, self.world.data)
        self._place_sheet(rng)
        tools = self._place_tools(rng)
        self._place_distractors(rng)
        self._pose_robot(rng)
        return tools

    def _dress_look(self, rng: np.random.Generator) -> None:
        m = self.world.model
        for k, light in enumerate(self._lights):
            tint = 1.0 + rng.uniform(-0.12, 0.12, 3)
            m.light_diffuse[light] = np.clip(self._light_diffuse[k] * rng.uniform(0.45, 1.6) * tint, 0, 1)
            direction = self._light_dir[k] + rng.normal(0.0, 0.35, 3)
            direction[2] = -abs(direction[2]) - 0.3  # from above
            m.light_dir[light] = direction / np.linalg.norm(direction)
        m.vis.headlight.ambient[:] = rng.uniform(0.08, 0.45) * (1.0 + rng.uniform(-0.08, 0.08, 3))
        m.vis.headlight.diffuse[:] = rng.uniform(0.1, 0.55)
        m.geom_rgba[self._table, :3] = _random_surface_colour(rng)
        m.mat_rgba[self._sheet_mat, :3] = 1.0 - rng.uniform(0.0, 0.22) * rng.uniform(0.3, 1.0, 3)
        m.mat_rgba[self._floor_mat, :3] = rng.uniform(0.5, 1.4, 3).clip(0, 1)

    def _aim_camera(self, rng: np.random.Generator) -> None:
        m = self.world.model
        pos = self._cam_pos + rng.uniform(-0.015, 0.015, 3)
        distance = np.linalg.norm(self._cam_look - self._cam_pos)
        look = self._cam_look + rng.normal(0.0, np.radians(1.5) * distance, 3)
        m.cam_pos[self._cam] = pos
        m.cam_quat[self._cam] = camera_quat(pos, look)

    def _place_sheet(self, rng: np.random.Generator) -> None:
        m = self.world.model
        if rng.random() < 0.1:
            m.geom_pos[self._sheet] = (0.0, 0.0, -1.0)  # under the table: out of view
            return
        x, y = rng.uniform(-0.12, 0.25), rng.uniform(-0.15, 0.15)
        m.geom_pos[self._sheet] = (x, y, self._sheet_pos[2])
        m.geom_quat[self._sheet] = quat_from_axis_angle([0, 0, 1], rng.uniform(-np.pi, np.pi))

    def _table_point(self, rng: np.random.Generator) -> np.ndarray | None:
        """A point of the table top seen at a pixel drawn over the widened image, or None (off the table)."""
        k = self.camera.intrinsics
        u = rng.uniform(-BORDER_WIDENING, 1 + BORDER_WIDENING) * k.width
        v = rng.uniform(-BORDER_WIDENING, 1 + BORDER_WIDENING) * k.height
        pose = self.camera.camera_pose
        direction = pose.rotation @ np.array([(u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0])
        if direction[2] >= -1e-6:
            return None
        point = pose.position - direction * (pose.position[2] / direction[2])
        if np.any(np.abs(point[:2]) > self._table_half):
            return None
        if np.linalg.norm(point[:2] - self._base_xy) < ROBOT_BASE_CLEARANCE_M:
            return None
        return point

    def _place_tools(self, rng: np.random.Generator) -> list[PlacedTool]:
        if rng.random() < NO_TOOL_FRACTION:
            return []
        count = int(rng.integers(1, MAX_TOOLS + 1))
        placed: list[PlacedTool] = []
        points: list[np.ndarray] = []
        for _ in range(count * 6):  # draws off the table or too close to another tool are retried
            if len(placed) == count:
                break
            class_id = int(rng.integers(0, len(CLASS_NAMES)))
            kind = tool_kind(class_id)
            if sum(1 for p in placed if p.class_id == class_id) == TOOLS_PER_KIND:
                continue
            point = self._table_point(rng)
            if point is None or any(np.linalg.norm(point[:2] - p[:2]) < MIN_TOOL_GAP_M for p in points):
                continue
            point[2] = kind.dimensions_m[2] / 2
            quat = quat_from_euler_xyz((0.0, 0.0, rng.uniform(-np.pi, np.pi)))
            placed.append(PlacedTool(self.world.tools.add(kind.name, point, quat), class_id))
            points.append(point)
        return placed

    def _place_distractors(self, rng: np.random.Generator) -> None:
        for _ in range(int(rng.integers(0, MAX_DISTRACTORS + 1))):
            point = self._table_point(rng)
            if point is None:
                continue
            shape = str(rng.choice(["box", "cylinder", "capsule", "sphere"]))
            grey = rng.random() < 0.3
            rgba = (*(np.full(3, rng.uniform(0.3, 0.85)) if grey else rng.uniform(0.05, 0.95, 3)), 1.0)
            yaw = rng.uniform(-np.pi, np.pi)
            if shape == "box":
                size = rng.uniform(0.01, 0.08, 3)
                size[2] = min(size[2], 0.05)
                quat, height = quat_from_euler_xyz((0.0, 0.0, yaw)), size[2]
            elif shape == "sphere":
                size = rng.uniform(0.01, 0.06, 1)
                quat, height = None, size[0]
            else:  # a cylinder standing, or a stick lying (a pen, a swab: the hard negatives)
                diameter, length = rng.uniform(0.006, 0.05), rng.uniform(0.02, 0.14)
                size = np.array([diameter, length])
                lying = shape == "capsule" or rng.random() < 0.5
                if lying:
                    quat, height = quat_from_euler_xyz((0.0, np.pi / 2, yaw)), diameter
                else:
                    quat, height = None, length + (diameter if shape == "capsule" else 0.0)
            point[2] = height / 2
            self._objects.add(shape, size, point, quat, rgba)

    def _pose_robot(self, rng: np.random.Generator) -> None:
        m, d = self.world.model, self.world.data
        for _ in range(ROBOT_TRIES):
            d.qpos[:] = self._qpos0
            d.qpos[:6] = self._home + rng.uniform(-1.0, 1.0, 6) * ROBOT_SPREAD_RAD
            mujoco.mj_forward(m, d)
            if not self._robot_touches_anything():
                return
        d.qpos[:] = self._qpos0  # home clears the table by construction
        mujoco.mj_forward(m, d)

    def _robot_touches_anything(self) -> bool:
        d = self.world.data
        robot = self._robot_geoms
        for i in range(d.ncon):
            contact = d.contact[i]
            if (contact.geom1 in robot) != (contact.geom2 in robot):
                return True
        # The arm's own slot-free geoms below the table top would not collide with it (no contype).
        return bool(np.any(d.geom_xpos[list(robot), 2] < 0.0))


def _random_surface_colour(rng: np.random.Generator) -> np.ndarray:
    """A table-top colour: wood, grey, a surgical drape's blue or green, or anything."""
    choice = rng.random()
    if choice < 0.3:
        hue, sat, val = rng.uniform(15, 35), rng.uniform(0.3, 0.7), rng.uniform(0.35, 0.75)  # wood
    elif choice < 0.5:
        hue, sat, val = 0.0, 0.0, rng.uniform(0.15, 0.85)  # grey, steel trolley, black mat
    elif choice < 0.75:
        hue, sat, val = rng.uniform(160, 210), rng.uniform(0.3, 0.8), rng.uniform(0.3, 0.8)  # drape
    else:
        hue, sat, val = rng.uniform(0, 360), rng.uniform(0, 0.8), rng.uniform(0.2, 0.9)
    hsv = np.array([[[hue / 2, sat * 255, val * 255]]], np.float32).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(float) / 255.0


def jitter_colour(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Return rgb (H×W×3 uint8) with random brightness, contrast, saturation, hue and, sometimes, blur."""
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 0] = (hsv[..., 0] + rng.uniform(-4, 4)) % 180  # OpenCV's hue is degrees / 2
    hsv[..., 1] *= rng.uniform(0.7, 1.3)
    image = cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB).astype(np.float32)
    mean = image.mean()
    image = (image - mean) * rng.uniform(0.8, 1.2) + mean * rng.uniform(0.75, 1.25)
    out = np.clip(np.rint(image), 0, 255).astype(np.uint8)
    if rng.random() < 0.2:
        out = cv2.GaussianBlur(out, (0, 0), rng.uniform(0.4, 1.0))
    return out
