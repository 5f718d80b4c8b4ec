"""PhysicalWorld: the simulated physical cell as one object, which the simulated robot and camera attach to.

One MuJoCo model and its state, built from the scene with a `PhysicalVariant` (link masses, joint
friction, drive lag, base calibration offset, encoder resolution): the "real" world that the twins do not
share. It holds the scene's objects (`[[object]]`), which the twins lack, and the ground truth. The
scene's catalogued known tools (`known = true, kind = "..."`) are placed at build in its tool slots,
`tools` (twin/tool_slots.py), where a dataset generator may also move them; its other objects are fixed
bodies (`objects`).

What belongs to the world, as it would to the physical cell:

- Physics: `advance(dt_s, drive)` steps whole physics steps up to the goal time (short calls add up, no
  drift). Before each step `drive()` gives the arm's drive setpoints (the robot's controller, in
  robot/simulated.py); the drives follow them through a first-order lag of `actuator_lag_s`, the drive
  electronics.
- Sensing: `encoder_positions_rad()` reads the joints at the encoders' resolution, as the robot reports them.
- Ground truth, EVALUATION ONLY (`ground_truth`): the true tool tip; the pen marks, recorded at every
  physics step where the pen presses on the sheet; and the true tip recorded as the world steps, every
  1/tip_record_hz of world time, stamped with the wall clock it is given (`wall_time`; the real clock's
  unless told), so that a side's log and the world's record share one time axis. A stamp is the wall time at
  which the world was in that state: when one `advance` covers several record periods (a servo loop
  catching up missed ticks), the earlier records are stamped that much earlier.
- A mirror (`follow_state`): a second instance, in another process, posed from the published state of the
  first (kinematics only, never stepped), for a camera there that must see what the real one would.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np
from numba import njit, types

from dualtwin.errors import ConfigError
from dualtwin.runtime.clock import REAL_CLOCK
from dualtwin.sim.ground_truth import GroundTruth
from dualtwin.sim.variant import ARM_JOINTS, PhysicalVariant
from dualtwin.small_vectors import OUT, VEC
from dualtwin.spatial import quat_from_euler_xyz
from dualtwin.twin.calibration_board import CalibrationBoardConfig
from dualtwin.twin.scene import build_scene
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.scene_objects import SceneObject
from dualtwin.twin.tool_slots import ToolSlots
from dualtwin.twin.ur3 import LINK_NAMES

DEFAULT_TIP_RECORD_HZ = 500.0  # the servo rate of an e-Series controller: one record per servo tick


@njit(types.void(VEC, OUT, types.float64, OUT), cache=True, nogil=True)
def _follow_through_lag(drive, setpoint, blend, ctrl):  # pragma: no cover - numba
    """The drives' first-order lag, one physics step: setpoint += blend·(drive − setpoint), into ctrl[:n].

    A kernel rather than four numpy calls on 6-vectors a step; the same operations in the same order.
    """
    for j in range(len(setpoint)):
        value = setpoint[j] + (drive[j] - setpoint[j]) * blend
        setpoint[j] = value
        ctrl[j] = value


@njit(types.void(VEC, types.float64, OUT), cache=True, nogil=True)
def _encoder_counts(q, resolution, out):  # pragma: no cover - numba
    """out = np.rint(q / resolution) · resolution, element by element (numpy's operations in its order)."""
    for j in range(len(q)):
        out[j] = np.rint(q[j] / resolution) * resolution


_IDS = types.Array(types.int32, 1, "A", readonly=True)


@njit(
    types.int64(_IDS, _IDS, types.int64, types.int64, types.Array(types.int64, 1, "C")),
    cache=True,
    nogil=True,
)
def _pair_contacts(geom1, geom2, a, b, out):  # pragma: no cover - numba
    """Write the indices of the contacts between geoms a and b (either way round), in order, into out
    (grown by the caller to the contact list's length); return how many."""
    count = 0
    for i in range(len(geom1)):
        if (geom1[i] == a and geom2[i] == b) or (geom1[i] == b and geom2[i] == a):
            out[count] = i
            count += 1
    return count


@dataclass(frozen=True)
class WorldObject:
    """One of the scene's extra objects as built in the physical world: its spec and its MuJoCo ids."""

    name: str
    spec: SceneObject
    body_id: int
    geom_id: int

    @property
    def known(self) -> bool:
        """Whether it is a known tool (the detector's business) rather than a foreign object."""
        return self.spec.known


class PhysicalWorld:
    """The simulated physical cell: model, state, variant, objects and ground truth (module doc).

    Built at once, holding still at the scene's home pose. `seed`, when given, replaces the variant's.
    A scene's `calibration` (what the twins believe after a registration) does not move anything here: the
    world is built from the scene as the file gives it, with the variant's offsets. `calibration_board`
    lays a ChArUco board on the table (twin/calibration_board.py), as a person does to register the cell.
    The model has the scene's tool slots but no object slots (nothing adds objects to a running cell);
    `keep_object_slots` keeps them, for code that adds objects itself (the dataset's distractors).
    """

    def __init__(
        self,
        scene: SceneConfig | None = None,
        variant: PhysicalVariant | None = None,
        seed: int | None = None,
        *,
        wall_time: Callable[[], float] | None = None,
        tip_record_hz: float = DEFAULT_TIP_RECORD_HZ,
        calibration_board: CalibrationBoardConfig | None = None,
        keep_object_slots: bool = False,
    ) -> None:
        self.scene = scene or SceneConfig()
        variant = variant or PhysicalVariant()
        if seed is not None:
            variant = dataclasses.replace(variant, seed=seed)
        self.variant = variant
        timestep_s = self.scene.timestep_s
        steps = 1.0 / (tip_record_hz * timestep_s) if tip_record_hz > 0 else 0.0
        if not (steps >= 1.0 - 1e-9 and abs(steps - round(steps)) < 1e-6):
            raise ConfigError(
                f"tip_record_hz must be positive and divide the physics rate {1 / timestep_s:g} Hz, "
                f"got {tip_record_hz!r}"
            )
        self._record_every = round(steps)
        self._wall_time = wall_time or REAL_CLOCK.wall_time

        # The scene the twins believe in, calibration and all, stays `self.scene` (a simulated camera reports
        # its extrinsics from it); the model is the cell as it really stands.
        # A running cell's objects are the scene's and its tools sit in their slots: it has no object slots
        # (ObjectSlotsConfig.keeping: they double each mj_step's cost) unless its code adds objects.
        slots = self.scene.object_slots if keep_object_slots else self.scene.object_slots.keeping()
        as_built = dataclasses.replace(self.scene, calibration=None, object_slots=slots)
        world_variant = variant.world_variant(as_built)
        if calibration_board is not None:
            world_variant = dataclasses.replace(world_variant, calibration_board=calibration_board)
        model = build_scene(as_built, world_variant)
        if not variant.gravcomp_uses_true_masses:
            # The controller compensates gravity with its nominal masses: m_nominal·g at each link's centre
            # of mass (uniform scaling keeps that centre), so a mass error shows as a small sag.
            for factor, name in zip(variant.link_mass_factors(), LINK_NAMES, strict=True):
                model.body_gravcomp[model.body(name).id] = 1.0 / factor
        data = mujoco.MjData(model)
        mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
        mujoco.mj_forward(model, data)
        self.model: mujoco.MjModel = model
        """The world's model: for the simulated devices attached to it, never for the sides' logic."""
        self.data: mujoco.MjData = data
        """The world's state: for the simulated devices attached to it, never for the sides' logic."""
        if [model.joint(i).qposadr[0] for i in range(ARM_JOINTS)] != list(range(ARM_JOINTS)):
            raise AssertionError("the arm joints must come first in qpos and qvel")
        self._jaw_qpos_adr = model.joint("left_finger_closure").qposadr[0]
        self._arm_qpos = data.qpos[:ARM_JOINTS]  # a view: MjData's arrays keep their memory
        self._pen_geom = model.geom("pen_tip_geom").id
        self._sheet_geom = model.geom("sheet").id
        self.objects: tuple[WorldObject, ...] = tuple(
            WorldObject(
                name=(name := obj.name or f"scene_object_{k}"),
                spec=obj,
                body_id=model.body(name).id,
                geom_id=model.geom(f"{name}_geom").id,
            )
            for k, obj in enumerate(self.scene.objects)
            if not obj.kind
        )
        """The scene's extra objects (`[[object]]`) but its catalogued tools, in the scene's order."""
        self.tools = ToolSlots(model, data)
        """The known tools in the world (SIMULATION: the scene's catalogued tools, placed at build)."""
        for obj in self.scene.objects:
            if obj.kind:
                self.tools.add(obj.kind, obj.pos_m, quat_from_euler_xyz(np.radians(obj.euler_deg)))
        self.ground_truth = GroundTruth(
            model, data, variant.link_mass_kg(), {o.name: o.body_id for o in self.objects}, self.tools
        )
        """EVALUATION ONLY: see GroundTruth."""
        lag_s = variant.actuator_lag_s
        self._drive_blend = 1.0 if lag_s == 0 else float(1.0 - np.exp(-timestep_s / lag_s))
        self._drive_setpoint = data.qpos[:ARM_JOINTS].copy()  # what the lagging drives hold now
        self._force6 = np.zeros(6)
        self._pair_index = np.zeros(16, dtype=np.int64)  # _record_pen_marks's, grown to the contact list
        self._step_count = 0
        self._goal_time_s = 0.0

    # --- time and sensing ------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        """The world's time in seconds (simulated; since it was built, or as last followed)."""
        return float(self.data.time)

    @property
    def timestep_s(self) -> float:
        """The physics step in seconds."""
        return float(self.model.opt.timestep)

    def encoder_positions_rad(self) -> np.ndarray:
        """Return the arm's joint angles (6,) as its encoders read them: rounded to their resolution."""
        resolution = self.variant.encoder_resolution_rad
        if resolution > 0:
            # np.rint is np.round's own operation at zero decimals; a kernel, without numpy's per-call cost.
            counts = np.empty(ARM_JOINTS)
            _encoder_counts(self._arm_qpos, resolution, counts)
            return counts
        return self._arm_qpos.copy()

    def joint_velocities_rad_s(self) -> np.ndarray:
        """Return the arm's joint velocities (6,)."""
        return self.data.qvel[:ARM_JOINTS].copy()

    def jaw_opening_m(self) -> float:
        """Return how far the gripper's jaw has travelled from open (m)."""
        return float(self.data.qpos[self._jaw_qpos_adr])

    # --- actuation -------------------------------------------------------------------------------
    def drive_gripper(self, command: float) -> None:
        """Set the gripper actuator's command (0 open … 255 closed); it acts from the next step."""
        self.data.ctrl[ARM_JOINTS] = command

    def reset_drives(self) -> None:
        """Set the arm's drive setpoints to where the joints are now: the arm holds there."""
        self._drive_setpoint[:] = self.data.qpos[:ARM_JOINTS]
        self.data.ctrl[:ARM_JOINTS] = self._drive_setpoint

    def advance(self, dt_s: float, drive: Callable[[], np.ndarray] | None = None) -> None:
        """Let dt_s pass in whole physics steps; before each, `drive()` returns the arm's setpoints (rad).

        With no drive, the setpoints stay as they are. Pen marks and the tip record are written as it goes.
        """
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise ConfigError(f"the world advances by a positive duration, got {dt_s!r} s")
        model, data, truth = self.model, self.data, self.ground_truth
        timestep_s = model.opt.timestep
        self._goal_time_s += dt_s
        goal_step_count = round(self._goal_time_s / timestep_s)
        setpoint, ctrl, blend = self._drive_setpoint, data.ctrl, self._drive_blend
        while self._step_count < goal_step_count:
            if drive is not None:
                _follow_through_lag(drive(), setpoint, blend, ctrl)
            else:
                ctrl[:ARM_JOINTS] = setpoint
            time_s = data.time
            mujoco.mj_step(model, data)
            self._step_count += 1
            if data.ncon:
                self._record_pen_marks(time_s)
            if self._step_count % self._record_every == 0:
                truth._record_tip(self._wall_time, (goal_step_count - self._step_count) * timestep_s)

    def reserve_tip_record(self, duration_s: float) -> None:
        """Size the tip record for duration_s of world time, so that recording never reallocates."""
        rows = int(duration_s / (self._record_every * self.timestep_s)) + 2
        self.ground_truth._reserve_tip_rows(rows)

    # --- a mirror in another process --------------------------------------------------------------
    def follow_state(self, qpos: np.ndarray, time_s: float) -> None:
        """SIMULATION ONLY: put this world in another instance's published state, kinematics only.

        For a mirror of the physical world in another process (the perception process's simulated
        camera): a world of the same scene and variant, posed from the original's `data.qpos` and time
        instead of running its own physics. Nothing here steps or records.
        """
        data = self.data
        data.qpos[:] = qpos
        data.time = time_s
        mujoco.mj_kinematics(self.model, data)
        mujoco.mj_camlight(self.model, data)

    # --- ground truth ----------------------------------------------------------------------------
    def _record_pen_marks(self, time_s: float) -> None:
        model, data = self.model, self.data
        pen, sheet = self._pen_geom, self._sheet_geom
        # The pen–sheet contacts in MuJoCo's order, found by one kernel pass over the contact list's geom
        # columns (a Python pass over each contact's struct cost more than the rest of the step's work).
        if len(self._pair_index) < data.ncon:
            self._pair_index = np.zeros(2 * data.ncon, dtype=np.int64)
        contacts = data.contact
        count = _pair_contacts(contacts.geom1, contacts.geom2, pen, sheet, self._pair_index)
        if not count:
            return
        positions = contacts.pos
        for i in self._pair_index[:count].tolist():
            mujoco.mj_contactForce(model, data, i, self._force6)
            if self._force6[0] > self.variant.mark_force_threshold_n:
                self.ground_truth._record_mark(time_s, positions[i], self._force6[0])
