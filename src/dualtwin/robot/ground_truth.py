"""Ground truth of the simulated physical world, for evaluation only: the true tool tip and the pen marks."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dualtwin.spatial import Pose, matrix_to_quat


@dataclass(frozen=True)
class PenMarks:
    """Where the pen touched the sheet: time_s (N,), world position_m (N, 3), normal_force_n (N,)."""

    time_s: np.ndarray
    position_m: np.ndarray
    normal_force_n: np.ndarray


class GroundTruth:
    """EVALUATION ONLY: the truth of the physical world, which no operator- or remote-side code may read.

    A real robot has no such object; metrics and tests use it to score what the system achieved (tracking
    error of the true tool tip, the drawn line against the printed spiral).
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, link_mass_kg: np.ndarray) -> None:
        self._model, self._data = model, data
        self._tip_site = model.site("pen_tip").id
        self._base_body = model.body("base_link").id
        self.link_mass_kg = link_mass_kg
        """The true link masses (kg), in UR joint order."""
        self._marks = np.empty((1024, 5))  # t, x, y, z, normal force; grows by doubling
        self._mark_count = 0

    def tool_tip_pose(self) -> Pose:
        """Return the true pose of the pen tip (site `pen_tip`, z out of the tip) in the world frame."""
        mujoco.mj_kinematics(self._model, self._data)  # after mj_step the stored poses lag qpos by one step
        rotation = self._data.site_xmat[self._tip_site].reshape(3, 3)
        return Pose(self._data.site_xpos[self._tip_site].copy(), matrix_to_quat(rotation))

    def base_pose(self) -> Pose:
        """Return the true pose of the robot base in the world frame (the nominal one with the offset)."""
        mujoco.mj_kinematics(self._model, self._data)
        return Pose(self._data.xpos[self._base_body].copy(), self._data.xquat[self._base_body].copy())

    def marks(self) -> PenMarks:
        """Return a copy of every pen mark recorded since the start or the last clear_marks()."""
        m = self._marks[: self._mark_count].copy()
        return PenMarks(time_s=m[:, 0], position_m=m[:, 1:4], normal_force_n=m[:, 4])

    def clear_marks(self) -> None:
        """Forget the recorded pen marks."""
        self._mark_count = 0

    def _record_mark(self, time_s: float, position_m: np.ndarray, normal_force_n: float) -> None:
        if self._mark_count == len(self._marks):
            self._marks = np.concatenate([self._marks, np.empty_like(self._marks)])
        row = self._marks[self._mark_count]
        row[0] = time_s
        row[1:4] = position_m
        row[4] = normal_force_n
        self._mark_count += 1
