"""DigitalTwin: one MuJoCo world of the UR3 cell that can be stepped, commanded, sensed and rendered.

DT1 (operator side) steps physics so its pen can touch things and push back; DT2 (remote side) mirrors
the measured robot with `sync_joints()`. Both add, move and remove objects (`objects`) and known tools
(`tools`, twin/tool_slots.py) while running.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import mujoco
import numpy as np
from numba import njit, types

from dualtwin.errors import ConfigError
from dualtwin.small_vectors import MAT, OUT, VEC, all_finite, dot, dot3
from dualtwin.spatial import Pose, matrix_to_quat, quat_normalize
from dualtwin.twin.gripper import GRIPPER_COMMAND_MAX
from dualtwin.twin.objects import ObjectHandle, ObjectSlots
from dualtwin.twin.render import RenderedFrame, SceneRenderer
from dualtwin.twin.scene import WorldVariant, build_scene
from dualtwin.twin.scene_config import ObjectSlotsConfig, SceneConfig
from dualtwin.twin.tool_slots import ToolSlots
from dualtwin.twin.ur3 import JOINT_NAMES

N_ARM_JOINTS = 6


@dataclass(frozen=True)
class TipContact:
    """The contact at the pen tip: total force on the pen (world frame, N) and the surface normal."""

    force_vector_n: np.ndarray
    normal: np.ndarray  # unit vector from the touched surface towards the pen; zero when free
    in_contact: bool

    @property
    def force_n(self) -> float:
        """Magnitude of the contact force on the pen tip, in newtons."""
        return float(np.linalg.norm(self.force_vector_n))

    @property
    def normal_force_n(self) -> float:
        """Component of the force along the normal (the push of the surface), in newtons."""
        return float(self.force_vector_n @ self.normal)


def _check_joints(q, what: str) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.ndim != 1:
        q = q.reshape(-1)
    if q.shape != (N_ARM_JOINTS,) or not all_finite(q):
        raise ConfigError(
            f"{what} must be {N_ARM_JOINTS} finite numbers in the order {JOINT_NAMES}, got {q!r}"
        )
    return q


@njit(types.void(VEC, MAT, VEC, VEC, types.boolean, OUT), cache=True, nogil=True)
def _servo_setpoints(q, jnt_range, kv_over_kp, qd, with_velocity, ctrl):  # pragma: no cover - numba
    """ctrl[:6] = clip(q, range) (+ kv/kp·q̇): np.clip's rule (max by `>`, min by `<`), one call a tick."""
    for j in range(len(q)):
        low, high = jnt_range[j, 0], jnt_range[j, 1]
        value = q[j] if q[j] > low else low
        value = value if value < high else high
        if with_velocity:
            value = value + kv_over_kp[j] * qd[j]
        ctrl[j] = value


@njit(types.boolean(VEC, VEC, types.boolean, MAT, VEC, OUT), cache=True, nogil=True)
def _checked_setpoints(q, qd, with_velocity, jnt_range, kv_over_kp, ctrl):  # pragma: no cover - numba
    """_servo_setpoints for 6 finite joints (and velocities) and return True; else False, writing nothing
    (command_joints then checks them and says what is wrong)."""
    if len(q) != N_ARM_JOINTS or len(qd) != N_ARM_JOINTS or not all_finite(q):
        return False
    if with_velocity and not all_finite(qd):
        return False
    _servo_setpoints(q, jnt_range, kv_over_kp, qd, with_velocity, ctrl)
    return True


@njit(types.void(VEC, VEC, types.float64, OUT, OUT), cache=True, nogil=True)
def _add_contact(frame, force, sign, total, normal):  # pragma: no cover - numba
    """One pen contact into the sums: total += sign·(Fᵀ f), normal += sign·F₀·max(f₀, 0), F the (3×3, rows:
    normal, tangent 1, tangent 2) contact frame; Fᵀ f in numpy's order (small_vectors.dot3)."""
    f0, f1, f2 = force[0], force[1], force[2]
    pressed = 0.0 if force[0] < 0.0 else force[0]  # max(f₀, 0.0), its rule
    for j in range(3):
        total[j] += sign * dot3(frame[j], frame[3 + j], frame[6 + j], f0, f1, f2)
        normal[j] += sign * frame[j] * pressed


_IDS = types.Array(types.int32, 1, "A", readonly=True)
_ID_PAIRS = types.Array(types.int32, 2, "A", readonly=True)
_ELLIPTIC = int(mujoco.mjtCone.mjCONE_ELLIPTIC)  # an int: comparing MuJoCo's enum costs a microsecond


_NO_VELOCITY = np.zeros(N_ARM_JOINTS)  # sync_joints without velocities: the twin at rest
_NO_VELOCITY.flags.writeable = False


@njit(types.void(VEC, VEC, OUT, OUT, OUT), cache=True, nogil=True)
def _mirror(q, qd, qpos, ctrl, qvel):  # pragma: no cover - numba
    """qpos = ctrl = q, qvel = qd: sync_joints's three assignments of the arm's rows, in one call."""
    for j in range(len(q)):
        qpos[j] = q[j]
        ctrl[j] = q[j]
        qvel[j] = qd[j]


_FREE, _PRESSED, _TOUCHED = 0, 1, 2  # _pen_contacts's answers


@njit(types.int64(_ID_PAIRS, _IDS, _IDS, MAT, VEC, types.int64, OUT, OUT, OUT), cache=True, nogil=True)
def _pen_contacts(geoms, efc_address, dim, frames, efc_force, tip, force, total, normal):  # pragma: no cover
    """Sum every contact of geom `tip` (`geoms`: the contacts' geom pairs) into total and normal, in the
    list's order, for an elliptic cone; then normalise normal in place. Returns _TOUCHED (a normal, now a
    unit vector), _PRESSED (no normal, but a force) or _FREE.

    A contact's force is mj_contactForce's (its efc_force entries, zero beyond its dim, all zero when it
    has none), written into `force` (6,), then added by _add_contact: MuJoCo's normal points from geom1 to
    geom2 and the force acts on geom2 along it, so the sign flips it when the pen is geom1. The norm is
    tool_tip_contact's: sqrt(dot(normal, normal)), a direction from 1e-12 on.
    """
    for i in range(len(geoms)):
        if geoms[i, 0] != tip and geoms[i, 1] != tip:
            continue
        sign = -1.0 if geoms[i, 0] == tip else 1.0
        for k in range(6):
            force[k] = 0.0
        address = efc_address[i]
        if address >= 0:
            for k in range(dim[i]):
                force[k] = efc_force[address + k]
        _add_contact(frames[i], force, sign, total, normal)
    n = math.sqrt(dot(normal, normal))
    if n < 1e-12:
        return _PRESSED if dot(total, total) > 0 else _FREE
    for k in range(3):
        normal[k] = normal[k] / n
    return _TOUCHED


@njit(types.void(MAT, MAT, types.int64, types.float64, OUT), cache=True, nogil=True)
def _rest_tip(site_xmat, site_xpos, site, spring_m, out):  # pragma: no cover - numba
    """out = the site's z axis · spring_m + its position (the numpy version's multiply, then add)."""
    for k in range(3):
        out[k] = site_xmat[site, 2 + 3 * k] * spring_m + site_xpos[site, k]


def _as_slice(indices) -> slice | np.ndarray:
    """Return consecutive indices as a slice (a view, set without building an index array per tick)."""
    array = np.asarray(indices, dtype=int)
    if len(array) and np.array_equal(array, np.arange(array[0], array[0] + len(array))):
        return slice(int(array[0]), int(array[0]) + len(array))
    return array


class DigitalTwin:
    """A UR3 cell in MuJoCo: physics at the scene's timestep, position-servoed joints, a pen-tip sensor."""

    def __init__(
        self, config: SceneConfig | None = None, *, variant: WorldVariant | None = None, name: str = "twin"
    ):
        self.config = config or SceneConfig()
        self.name = name
        self._variant = variant or WorldVariant()
        self.model = build_scene(self.config, self._variant)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._arm_qpos = _as_slice([m.jnt_qposadr[m.joint(n).id] for n in JOINT_NAMES])
        self._arm_dof = _as_slice([m.jnt_dofadr[m.joint(n).id] for n in JOINT_NAMES])
        self._jnt_range = m.jnt_range[[m.joint(n).id for n in JOINT_NAMES]].copy()
        jaws = [m.jnt_qposadr[m.joint(f"{side}_finger_closure").id] for side in ("left", "right")]
        self._jaw_qpos = _as_slice(jaws)
        # Views of the arm's rows of qpos, ctrl and qvel (MjData's arrays keep their memory), for sync_joints;
        # None where the arm's coordinates are not consecutive.
        self._arm_views = (
            (self.data.qpos[self._arm_qpos], self.data.ctrl[:N_ARM_JOINTS], self.data.qvel[self._arm_dof])
            if isinstance(self._arm_qpos, slice) and isinstance(self._arm_dof, slice)
            else None
        )
        self._jaw_max = m.jnt_range[m.joint("left_finger_closure").id, 1]
        arm_actuators = [m.actuator(f"{n}_servo").id for n in JOINT_NAMES]
        # Position servo: gain kp, bias [0, −kp, −kv].
        self._kv_over_kp = -m.actuator_biasprm[arm_actuators, 2] / m.actuator_gainprm[arm_actuators, 0]
        self._gripper_act = m.actuator("gripper").id
        self._gripper_gear = m.actuator_gear[self._gripper_act, 0]
        self._tip_site = m.site("pen_tip").id
        self._tip_geom = m.geom("pen_tip_geom").id
        self._pen_body = m.body("pen").id
        self._pen_spring_qpos = m.jnt_qposadr[m.joint("pen_spring").id]
        self._contact_force = np.zeros(6)
        self._opt = m.opt  # the model's options (a view): tool_tip_contact reads the cone from it
        self._ctrl = self.data.ctrl  # a view (MjData's arrays keep their memory), for command_joints
        self.objects = ObjectSlots(m, self.data)
        self.tools = ToolSlots(m, self.data)
        """The known tools placed in this twin (catalogue kinds, twin/tools.py), e.g. from ObjectUpdates."""
        self._obstacle_spheres: list[ObjectHandle] = []
        self._renderers: dict[tuple[int, int], SceneRenderer] = {}
        self.render_option = mujoco.MjvOption()  # what renders show; sitegroup[4] = RMPflow's spheres
        robot_root = m.body("base_link").id
        self.robot_geom_ids = np.array(
            [g for g in range(m.ngeom) if self._is_descendant(m.geom_bodyid[g], robot_root)], dtype=int
        )
        self.reset()

    def _is_descendant(self, body: int, root: int) -> bool:
        while body > 0:
            if body == root:
                return True
            body = self.model.body_parentid[body]
        return False

    # --- state and commands ---------------------------------------------------------------------------

    @property
    def time_s(self) -> float:
        """Simulated time since the last reset."""
        return float(self.data.time)

    @property
    def timestep_s(self) -> float:
        """Physics step."""
        return float(self.model.opt.timestep)

    @property
    def joint_limits_rad(self) -> np.ndarray:
        """6×2 lower/upper joint limits."""
        return self._jnt_range.copy()

    def reset(self, q: np.ndarray | None = None) -> None:
        """Return to the home keyframe (or to joints q), at rest, time zero; placed tools stay put."""
        tool_poses = self.tools.poses()
        mujoco.mj_resetDataKeyframe(self.model, self.data, 0)
        self.tools.restore_poses(tool_poses)  # the keyframe would send their mocap bodies back home
        if q is not None:
            q = _check_joints(q, "reset joints")
            self.data.qpos[self._arm_qpos] = q
            self.data.ctrl[:N_ARM_JOINTS] = q
        mujoco.mj_forward(self.model, self.data)

    def step(self, n: int = 1) -> None:
        """Advance physics by n timesteps."""
        for _ in range(n):
            mujoco.mj_step(self.model, self.data)

    def command_joints(self, q_target_rad: np.ndarray, qd_target_rad_s: np.ndarray | None = None) -> None:
        """Set the joint servo targets (radians, clipped to the joint limits), with an optional velocity.

        The servos are PD (force = kp·(ctrl − q) − kv·q̇): without the velocity they lag a moving target by
        kv/kp (≈ 25 ms on the shoulder). With it, the setpoint is offset by kv/kp·q̇_target so the damping
        acts on the velocity error and the twin follows at once.
        """
        with_velocity = qd_target_rad_s is not None
        try:  # the tick's case, checked and set in one kernel: finite float 6-vectors (else False)
            if _checked_setpoints(
                q_target_rad, qd_target_rad_s if with_velocity else q_target_rad, with_velocity,
                self._jnt_range, self._kv_over_kp, self._ctrl,
            ):  # fmt: skip
                return
        except TypeError:  # not float 1-D arrays (lists, other dtypes, other shapes): checked below
            pass
        q = _check_joints(q_target_rad, "joint targets")
        if qd_target_rad_s is None:
            _servo_setpoints(q, self._jnt_range, self._kv_over_kp, q, False, self.data.ctrl)
        else:
            qd = _check_joints(qd_target_rad_s, "joint velocity targets")
            _servo_setpoints(q, self._jnt_range, self._kv_over_kp, qd, True, self.data.ctrl)

    def command_gripper(self, value: float) -> None:
        """Command the gripper like the Robotiq register: 0 open … 255 closed."""
        if not math.isfinite(value) or not 0 <= value <= GRIPPER_COMMAND_MAX:
            raise ConfigError(f"gripper command must be in 0…{GRIPPER_COMMAND_MAX}, got {value!r}")
        self.data.ctrl[self._gripper_act] = value

    def joint_positions(self) -> np.ndarray:
        """The six arm joint angles, radians."""
        return self.data.qpos[self._arm_qpos].copy()

    def joint_velocities(self) -> np.ndarray:
        """The six arm joint velocities, rad/s."""
        return self.data.qvel[self._arm_dof].copy()

    def robot_model(self) -> mujoco.MjModel:
        """Compile this twin's cell without its object and tool slots: the same robot on the same mount
        (calibration and variant included), for what needs the robot's kinematics alone (RMPflow).

        A slot is a mocap body that each kinematics pass moves: the 96 of a default scene make a pass
        (`mj_kinematics`, `mj_comPos`) some three times dearer than the robot's 13 bodies. The robot's
        chain is computed from its own bodies alone, so its poses and Jacobians here are this model's, to
        the bit (tests/twin/test_twin.py).
        """
        no_slots = ObjectSlotsConfig(spheres=0, boxes=0, cylinders=0, capsules=0, tools_per_kind=0)
        return build_scene(dataclasses.replace(self.config, objects=(), object_slots=no_slots), self._variant)

    def gripper_position(self) -> float:
        """The jaw position on the command scale, 0 open … 255 closed."""
        return float(self.data.qpos[self._jaw_qpos][0] * self._gripper_gear)

    def sync_joints(
        self, q_rad: np.ndarray, qd_rad_s: np.ndarray | None = None, gripper: float | None = None
    ) -> None:
        """Mirror a measured robot: set joints (and velocities, jaws) directly and recompute the world."""
        q = _check_joints(q_rad, "synced joints")
        data = self.data
        qd = _NO_VELOCITY if qd_rad_s is None else _check_joints(qd_rad_s, "synced velocities")
        if self._arm_views is not None:  # the tick's case: one kernel writes the three rows
            _mirror(q, qd, *self._arm_views)
        else:
            data.qpos[self._arm_qpos] = q
            data.ctrl[:N_ARM_JOINTS] = q
            data.qvel[self._arm_dof] = qd
        if gripper is not None:
            self.command_gripper(gripper)
            jaw = min(gripper / self._gripper_gear, self._jaw_max)
            data.qpos[self._jaw_qpos] = jaw
        mujoco.mj_forward(self.model, data)

    # --- sensing --------------------------------------------------------------------------------------

    def tool_tip_pose(self) -> Pose:
        """Pose of the pen tip in the world (table) frame; its z axis points out of the pen."""
        # Pose()'s own steps without its checks (MuJoCo's pose is finite): the quaternion normalised once
        # more, as Pose.__post_init__ does, so the bits are Pose()'s.
        return Pose.trusted(
            self.data.site_xpos[self._tip_site].copy(),
            quat_normalize(matrix_to_quat(self.data.site_xmat[self._tip_site].reshape(3, 3))),
        )

    def tool_tip_rest_position(self, out: np.ndarray | None = None) -> np.ndarray:
        """Return where the pen tip would be with the held pen at rest (uncompressed), in the world frame.

        The tool's nominal TCP: what kinematics computes from the joints alone, as for a real robot whose
        pen compliance no sensor reports. Written into `out` (3,) when given, allocating nothing.
        """
        out = np.empty(3) if out is None else out
        # The pen slides back along its own axis (the tip site's z) by the spring's coordinate.
        data = self.data
        _rest_tip(data.site_xmat, data.site_xpos, self._tip_site, data.qpos[self._pen_spring_qpos], out)
        return out

    def tool_tip_contact(self) -> TipContact:
        """Sum the contacts on the pen tip from the last step: force on the pen and the mean normal."""
        total = np.zeros(3)
        data = self.data
        if not data.ncon:
            return TipContact(total, np.zeros(3), False)
        normal = np.zeros(3)
        contacts, tip = data.contact, self._tip_geom
        if self._opt.cone == _ELLIPTIC:
            # One kernel over the contact list's columns: mj_contactForce's copy of the elliptic cone's
            # forces, then _add_contact, per pen contact in MuJoCo's order (a tracing robot's world holds
            # some ten contacts, one or two of them the pen's); then the normal's norm and direction.
            touched = _pen_contacts(
                contacts.geom, contacts.efc_address, contacts.dim, contacts.frame, data.efc_force, tip,
                self._contact_force, total, normal,
            )  # fmt: skip
            return TipContact(total, normal if touched == _TOUCHED else np.zeros(3), touched != _FREE)
        # The pen's contacts in MuJoCo's order, found by one comparison of the columns.
        geom1, frames, force = contacts.geom1, contacts.frame, self._contact_force
        for i in np.flatnonzero((geom1 == tip) | (contacts.geom2 == tip)).tolist():
            # MuJoCo's normal points from geom1 to geom2: the pen is geom1, or else geom2.
            sign = -1.0 if geom1[i] == tip else 1.0
            mujoco.mj_contactForce(self.model, data, i, force)
            # The contact force acts on geom2 along +normal: flip it when the pen is geom1.
            _add_contact(frames[i], force, sign, total, normal)
        n = math.sqrt(dot(normal, normal))  # np.linalg.norm's sum, without its per-call overhead
        if n < 1e-12:
            return TipContact(total, np.zeros(3), bool(dot(total, total) > 0))
        return TipContact(total, normal / n, True)

    # --- objects --------------------------------------------------------------------------------------

    def add_object(
        self, shape: str, size_m, pos_m, quat=None, rgba=None, collide: bool = True
    ) -> ObjectHandle:
        """Place a box, sphere, cylinder or capsule (full dimensions, see geom_size_from_dimensions)."""
        handle = self.objects.add(shape, size_m, pos_m, quat, rgba, collide)
        mujoco.mj_forward(self.model, self.data)
        return handle

    def move_object(self, handle: ObjectHandle, pos_m, quat=None) -> None:
        """Move a placed object."""
        self.objects.move(handle, pos_m, quat)
        mujoco.mj_forward(self.model, self.data)

    def remove_object(self, handle: ObjectHandle) -> None:
        """Remove a placed object."""
        self.objects.remove(handle)
        if handle in self._obstacle_spheres:
            self._obstacle_spheres.remove(handle)
        mujoco.mj_forward(self.model, self.data)

    def set_obstacle_spheres(
        self, centres_m: np.ndarray, radii_m: np.ndarray, rgba=(0.85, 0.35, 0.2, 0.8)
    ) -> list[ObjectHandle]:
        """Replace the obstacle spheres (e.g. from a point cloud) with these; returns their handles."""
        centres = np.asarray(centres_m, dtype=float).reshape(-1, 3)
        radii = np.broadcast_to(np.asarray(radii_m, dtype=float), (len(centres),))
        for handle in self._obstacle_spheres:
            self.objects.remove(handle)
        self._obstacle_spheres = [
            self.objects.add("sphere", [2 * r], c, rgba=rgba) for c, r in zip(centres, radii, strict=True)
        ]
        mujoco.mj_forward(self.model, self.data)
        return list(self._obstacle_spheres)

    # --- rendering ------------------------------------------------------------------------------------

    def render(
        self,
        camera: str = "d415",
        *,
        width: int | None = None,
        height: int | None = None,
        rgb: bool = True,
        depth: bool = True,
        segmentation: bool = False,
        segmentation_scale: int = 1,
    ) -> RenderedFrame:
        """Render a camera of this world (size from the scene's camera config unless given).

        `segmentation_scale` > 1 renders the segmentation smaller (see `SceneRenderer.render`).
        """
        cam = next((c for c in self.config.cameras if c.name == camera), None)
        width = width or (cam.width_px if cam else 640)
        height = height or (cam.height_px if cam else 480)
        key = (width, height)
        if key not in self._renderers:
            self._renderers[key] = SceneRenderer(self.model, width, height)
        return self._renderers[key].render(
            self.data,
            camera,
            rgb=rgb,
            depth=depth,
            segmentation=segmentation,
            segmentation_scale=segmentation_scale,
            option=self.render_option,
        )

    def render_segmentation_window(
        self, camera: str, window_px: tuple[int, int, int, int], width: int, height: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return (segmentation, depth) of a pixel window (x0, y0, x1, y1) of the width×height view,
        from one pass over the window alone (see `SceneRenderer.render_segmentation_window`)."""
        key = (width, height)
        if key not in self._renderers:
            self._renderers[key] = SceneRenderer(self.model, width, height)
        return self._renderers[key].render_segmentation_window(
            self.data, camera, window_px, option=self.render_option
        )

    def close(self) -> None:
        """Free the renderers."""
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()

    def __enter__(self) -> DigitalTwin:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
