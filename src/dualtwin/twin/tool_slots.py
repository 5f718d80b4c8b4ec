"""Known tools placed in a running world (`twin.tools`, `world.tools`) without recompiling.

Every compiled model holds hidden tool slots (twin/scene.py): per catalogued kind, a few mocap bodies
that carry that kind's parts (twin/tools.py), waiting far below the floor in a geom group no view draws,
with collisions off. Placing a tool takes a free slot of its kind, moves its body to the tool's pose
(the tool frame's origin is the reference point), shows its geoms and turns their collisions on, so
DT1's pen contacts and the motion obstacles see it like any surface. `set_stale` recolours a placed
tool (DT1 shows a tool that the camera has lost at its last known pose in `STALE_TOOL_RGBA`).

After each change the model's positions are recomputed (`mj_kinematics`), so a render or a ground-truth
read right after `add`/`move` sees the tool where it was put. The geoms' sizes never change, so the
bounding volumes compiled with the model stay right.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dualtwin.errors import ConfigError
from dualtwin.twin.scene import (
    HIDDEN_GEOM_GROUP,
    HIDDEN_Z_M,
    VISIBLE_GEOM_GROUP,
    WORLD_CONAFFINITY,
    WORLD_CONTYPE,
    tool_slot_name,
)
from dualtwin.twin.tools import CLASS_NAMES, TOOL_RGBA, tool_kind

# A stale tool: amber and half transparent, so the operator sees it is a remembered pose, not a seen one.
STALE_TOOL_RGBA: tuple[float, float, float, float] = (0.95, 0.62, 0.15, 0.55)


@dataclass(frozen=True)
class ToolHandle:
    """A placed tool: its kind, the slot it occupies, its geom ids (for masks) and its mocap body."""

    kind: str
    slot: int
    geom_ids: tuple[int, ...]
    mocap_id: int
    body_id: int


def _check_position(pos_m) -> np.ndarray:
    pos = np.asarray(pos_m, dtype=float).reshape(-1)
    if pos.shape != (3,) or not np.all(np.isfinite(pos)):
        raise ConfigError(f"a tool's position must be 3 finite numbers in metres, got {pos_m!r}")
    return pos


def _check_quat(quat) -> np.ndarray:
    q = np.asarray(quat, dtype=float).reshape(-1)
    if q.shape != (4,) or not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9:
        raise ConfigError(f"a tool's orientation must be a quaternion (w, x, y, z), got {quat!r}")
    return q / np.linalg.norm(q)


class ToolSlots:
    """Hands out and returns the pre-allocated tool slots of one model/data pair (module doc)."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData):
        self._model, self._data = model, data
        self._free: dict[str, list[ToolHandle]] = {}
        self._used: dict[tuple[str, int], ToolHandle] = {}
        self.version = 0
        """Counts the changes (add, move, stale, remove, restore): a reader compares it, not the poses."""
        for kind in CLASS_NAMES:
            handles = []
            k = 0
            while (
                body_id := mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, tool_slot_name(kind, k))
            ) >= 0:
                geoms = tuple(int(g) for g in np.flatnonzero(model.geom_bodyid == body_id))
                handles.append(ToolHandle(kind, k, geoms, int(model.body_mocapid[body_id]), body_id))
                k += 1
            self._free[kind] = handles[::-1]  # pop() hands out slot 0 first

    def capacity(self, kind: str) -> int:
        """Return how many tools of this kind the model can hold."""
        name = tool_kind(kind).name
        return len(self._free[name]) + sum(1 for key in self._used if key[0] == name)

    @property
    def placed(self) -> list[ToolHandle]:
        """The tools currently in the world, in the order they were placed."""
        return list(self._used.values())

    def geom_ids(self) -> np.ndarray:
        """Return the geom ids of every placed tool (for segmentation masks)."""
        ids = [g for handle in self._used.values() for g in handle.geom_ids]
        return np.array(ids, dtype=int)

    def add(self, kind: str, pos_m, quat=None, collide: bool = True) -> ToolHandle:
        """Place a tool of this kind with its reference point at pos_m (orientation quat, w x y z; level
        and at yaw 0 when None); ConfigError when the kind is unknown or none of its slots is free."""
        name = tool_kind(kind).name
        pos = _check_position(pos_m)
        q = _check_quat(quat) if quat is not None else np.array([1.0, 0.0, 0.0, 0.0])
        if not self._free[name]:
            raise ConfigError(
                f"no free {name} slot (the scene has {self.capacity(name)}): remove one first, or raise "
                "SceneConfig.object_slots.tools_per_kind"
            )
        handle = self._free[name].pop()
        self._used[(name, handle.slot)] = handle
        m = self._model
        for g in handle.geom_ids:
            m.geom_rgba[g] = TOOL_RGBA
            m.geom_group[g] = VISIBLE_GEOM_GROUP
        self._set_collision(handle, collide)
        self._data.mocap_pos[handle.mocap_id] = pos
        self._data.mocap_quat[handle.mocap_id] = q
        mujoco.mj_kinematics(m, self._data)
        self.version += 1
        return handle

    def _require_placed(self, handle: ToolHandle) -> None:
        if self._used.get((handle.kind, handle.slot)) != handle:
            raise ConfigError(f"{handle} is not in the world (removed already?)")

    def _set_collision(self, handle: ToolHandle, collide: bool) -> None:
        # MuJoCo filters body pairs by the bodies' compiled contype/conaffinity before looking at geoms.
        m = self._model
        contype, conaffinity = (WORLD_CONTYPE, WORLD_CONAFFINITY) if collide else (0, 0)
        m.body_contype[handle.body_id], m.body_conaffinity[handle.body_id] = contype, conaffinity
        for g in handle.geom_ids:
            m.geom_contype[g], m.geom_conaffinity[g] = contype, conaffinity

    def move(self, handle: ToolHandle, pos_m, quat=None) -> None:
        """Move a placed tool's reference point to pos_m (and its orientation to quat, w x y z)."""
        self._require_placed(handle)
        self._data.mocap_pos[handle.mocap_id] = _check_position(pos_m)
        if quat is not None:
            self._data.mocap_quat[handle.mocap_id] = _check_quat(quat)
        mujoco.mj_kinematics(self._model, self._data)
        self.version += 1

    def set_stale(self, handle: ToolHandle, stale: bool) -> None:
        """Show a placed tool in STALE_TOOL_RGBA (a remembered pose) or back in the catalogue's steel."""
        self._require_placed(handle)
        rgba = STALE_TOOL_RGBA if stale else TOOL_RGBA
        for g in handle.geom_ids:
            self._model.geom_rgba[g] = rgba
        self.version += 1

    def is_stale(self, handle: ToolHandle) -> bool:
        """Whether a placed tool is shown as stale."""
        self._require_placed(handle)
        return bool(np.allclose(self._model.geom_rgba[handle.geom_ids[0]], STALE_TOOL_RGBA))

    def pose(self, handle: ToolHandle) -> tuple[np.ndarray, np.ndarray]:
        """Return a placed tool's reference point (3,) and orientation (4, w x y z), as set."""
        self._require_placed(handle)
        return self._data.mocap_pos[handle.mocap_id].copy(), self._data.mocap_quat[handle.mocap_id].copy()

    def remove(self, handle: ToolHandle) -> None:
        """Take a tool out of the world and free its slot."""
        self._require_placed(handle)
        del self._used[(handle.kind, handle.slot)]
        self._set_collision(handle, False)
        m = self._model
        for g in handle.geom_ids:
            m.geom_group[g] = HIDDEN_GEOM_GROUP
            m.geom_rgba[g] = TOOL_RGBA
        self._data.mocap_pos[handle.mocap_id] = (0.0, 0.0, HIDDEN_Z_M)
        self._data.mocap_quat[handle.mocap_id] = (1.0, 0.0, 0.0, 0.0)
        self._free[handle.kind].append(handle)
        mujoco.mj_kinematics(m, self._data)
        self.version += 1

    def clear(self, kind: str | None = None) -> None:
        """Remove every placed tool (of one kind, if given)."""
        for handle in self.placed:
            if kind is None or handle.kind == kind:
                self.remove(handle)
        for free in self._free.values():  # slot 0 first again, whatever the order of removal
            free.sort(key=lambda handle: -handle.slot)

    def restore_poses(self, poses: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]]) -> None:
        """Put placed tools back at poses taken with `pose()` (a data reset moves mocap bodies home)."""
        for (kind, slot), (pos, quat) in poses.items():
            handle = self._used.get((kind, slot))
            if handle is not None:
                self._data.mocap_pos[handle.mocap_id] = pos
                self._data.mocap_quat[handle.mocap_id] = quat
        mujoco.mj_kinematics(self._model, self._data)
        self.version += 1

    def poses(self) -> dict[tuple[str, int], tuple[np.ndarray, np.ndarray]]:
        """Return every placed tool's (reference point, orientation), by (kind, slot)."""
        return {key: self.pose(handle) for key, handle in self._used.items()}
