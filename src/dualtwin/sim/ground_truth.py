"""Ground truth of the simulated physical world, for evaluation only: the true tool tip (now, and as
recorded while the world stepped), the pen marks on the sheet, and where the scene's objects and the
placed known tools are."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from dualtwin.spatial import Pose, matrix_to_quat, quat_to_matrix
from dualtwin.twin.tool_slots import ToolSlots

INITIAL_ROWS = 1024


@dataclass(frozen=True)
class PenMarks:
    """Where the pen touched the sheet: time_s (N,), world position_m (N, 3), normal_force_n (N,)."""

    time_s: np.ndarray
    position_m: np.ndarray
    normal_force_n: np.ndarray


@dataclass(frozen=True)
class TipRecord:
    """The true pen tip as the world recorded it while stepping (see PhysicalWorld).

    `time_s` (N,) is the world's own (simulated) time; `wall_time_s` (N,) the wall clock the world was
    given, at which the world was in that state (comparable with the sides' logs); `position_m` (N, 3) the
    tip in the table frame.
    """

    time_s: np.ndarray
    wall_time_s: np.ndarray
    position_m: np.ndarray


@dataclass(frozen=True)
class ToolPose:
    """A placed known tool's true pose: its kind, reference point (world frame, m), orientation (w x y z)
    and yaw (rad, the tool's +x axis about world +z, in (−π, π])."""

    kind: str
    position_m: np.ndarray
    quat: np.ndarray
    yaw_rad: float


def yaw_of_quat(quat: np.ndarray) -> float:
    """Return the yaw (rad) of a frame's +x axis about world +z: atan2 of its x axis's y and x."""
    rotation = quat_to_matrix(quat)
    return float(np.arctan2(rotation[1, 0], rotation[0, 0]))


class _Rows:
    """A table of float rows that grows by doubling (rarely: reserve() sizes it up front)."""

    def __init__(self, width: int):
        self.rows = np.empty((INITIAL_ROWS, width))
        self.count = 0

    def next_row(self) -> np.ndarray:
        if self.count == len(self.rows):
            self.reserve(2 * len(self.rows))
        row = self.rows[self.count]
        self.count += 1
        return row

    def reserve(self, rows: int) -> None:
        if rows > len(self.rows):
            grown = np.empty((rows, self.rows.shape[1]))
            grown[: self.count] = self.rows[: self.count]
            self.rows = grown

    def copy(self) -> np.ndarray:
        return self.rows[: self.count].copy()


class GroundTruth:
    """EVALUATION ONLY: the truth of the physical world, which no operator- or remote-side logic may read.

    A real robot has no such object; metrics and tests use it to score what the system achieved (tracking
    error of the true tool tip, the drawn line against the printed spiral, perception against the true
    object poses). The world writes it as it steps (`_record_*`); readers get copies.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        link_mass_kg: np.ndarray,
        object_bodies: dict[str, int],
        tools: ToolSlots | None = None,
    ) -> None:
        self._model, self._data = model, data
        self._tools = tools
        self._tip_site = model.site("pen_tip").id
        self._base_body = model.body("base_link").id
        self._object_bodies = dict(object_bodies)
        self.link_mass_kg = link_mass_kg
        """The true link masses (kg), in UR joint order."""
        self._marks = _Rows(5)  # t, x, y, z, normal force
        self._tips = _Rows(5)  # t, wall t, x, y, z

    def tool_tip_pose(self) -> Pose:
        """Return the true pose of the pen tip (site `pen_tip`, z out of the tip) in the world frame."""
        mujoco.mj_kinematics(self._model, self._data)  # after mj_step the stored poses lag qpos by one step
        rotation = self._data.site_xmat[self._tip_site].reshape(3, 3)
        return Pose(self._data.site_xpos[self._tip_site].copy(), matrix_to_quat(rotation))

    def base_pose(self) -> Pose:
        """Return the true pose of the robot base in the world frame (the nominal one with the offset)."""
        mujoco.mj_kinematics(self._model, self._data)
        return Pose(self._data.xpos[self._base_body].copy(), self._data.xquat[self._base_body].copy())

    def object_poses(self) -> dict[str, Pose]:
        """Return the true pose of each of the scene's objects (by name) in the world frame."""
        mujoco.mj_kinematics(self._model, self._data)
        return {
            name: Pose(self._data.xpos[body].copy(), self._data.xquat[body].copy())
            for name, body in self._object_bodies.items()
        }

    def tool_poses(self) -> list[ToolPose]:
        """Return the true pose of every known tool placed in the world, in the order they were placed."""
        if self._tools is None:
            return []
        poses = []
        for handle in self._tools.placed:
            position, quat = self._tools.pose(handle)
            poses.append(
                ToolPose(kind=handle.kind, position_m=position, quat=quat, yaw_rad=yaw_of_quat(quat))
            )
        return poses

    def marks(self) -> PenMarks:
        """Return a copy of every pen mark recorded since the start or the last clear_marks()."""
        m = self._marks.copy()
        return PenMarks(time_s=m[:, 0], position_m=m[:, 1:4], normal_force_n=m[:, 4])

    def clear_marks(self) -> None:
        """Forget the recorded pen marks."""
        self._marks.count = 0

    def tip_record(self) -> TipRecord:
        """Return a copy of the true tip as recorded since the start or the last clear_tip_record()."""
        r = self._tips.copy()
        return TipRecord(time_s=r[:, 0], wall_time_s=r[:, 1], position_m=r[:, 2:5])

    def clear_tip_record(self) -> None:
        """Forget the recorded tip."""
        self._tips.count = 0

    # --- the world's side ------------------------------------------------------------------------

    def _reserve_tip_rows(self, rows: int) -> None:
        self._tips.reserve(rows)

    def _record_mark(self, time_s: float, position_m: np.ndarray, normal_force_n: float) -> None:
        row = self._marks.next_row()
        row[0] = time_s
        row[1:4] = position_m
        row[4] = normal_force_n

    def _record_tip(self, wall_time: Callable[[], float], behind_s: float) -> None:
        """Record the tip now; `behind_s`: how far the world still is behind the time it is stepping to."""
        mujoco.mj_kinematics(self._model, self._data)
        row = self._tips.next_row()
        row[0] = self._data.time
        row[1] = wall_time() - behind_s
        row[2:5] = self._data.site_xpos[self._tip_site]
