"""Objects added to a running world (known tools, obstacle spheres from point clouds) without recompiling.

The scene pre-allocates mocap bodies per shape ("slots", hidden far below the floor, in a geom group
no view draws); adding an object takes a free slot, sets its geom's size, pose and colour, makes it
visible and turns its collisions on. Changing a
primitive's size at run time is safe as long as its bounding sphere and box are updated too.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dualtwin.errors import ConfigError
from dualtwin.twin.scene import (
    HIDDEN_GEOM_GROUP,
    HIDDEN_Z_M,
    SLOT_SHAPES,
    VISIBLE_GEOM_GROUP,
    WORLD_CONAFFINITY,
    WORLD_CONTYPE,
)
from dualtwin.twin.shapes import geom_size_from_dimensions


@dataclass(frozen=True)
class ObjectHandle:
    """A placed object: its shape, the slot it occupies and its geom id (for segmentation masks)."""

    shape: str
    slot: int
    geom_id: int
    mocap_id: int
    body_id: int


def _bounds(shape: str, s: np.ndarray) -> tuple[float, np.ndarray]:
    if shape == "sphere":
        return s[0], np.array([s[0], s[0], s[0]])
    if shape == "box":
        return float(np.linalg.norm(s)), s.copy()
    if shape == "cylinder":
        return float(np.hypot(s[0], s[1])), np.array([s[0], s[0], s[1]])
    return s[0] + s[1], np.array([s[0], s[0], s[0] + s[1]])


class ObjectSlots:
    """Hands out and returns the pre-allocated object slots of one model/data pair."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData):
        self._model, self._data = model, data
        self._free: dict[str, list[ObjectHandle]] = {}
        self._used: dict[tuple[str, int], ObjectHandle] = {}
        for shape in SLOT_SHAPES:
            handles = []
            k = 0
            while (body_id := mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"slot_{shape}_{k}")) >= 0:
                geom_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"slot_{shape}_{k}_geom")
                handles.append(ObjectHandle(shape, k, geom_id, int(model.body_mocapid[body_id]), body_id))
                k += 1
            self._free[shape] = handles[::-1]  # pop() hands out slot 0 first

    def capacity(self, shape: str) -> int:
        """Return how many objects of this shape the model can hold."""
        return len(self._free[shape]) + sum(1 for key in self._used if key[0] == shape)

    @property
    def placed(self) -> list[ObjectHandle]:
        """The objects currently in the world."""
        return list(self._used.values())

    def add(self, shape: str, size_m, pos_m, quat=None, rgba=None, collide: bool = True) -> ObjectHandle:
        """Place an object and return its handle; raises ValueError when no slot of this shape is free."""
        size = geom_size_from_dimensions(shape, size_m)
        if not self._free.get(shape):
            raise ConfigError(
                f"no free {shape} slot (the scene has {self.capacity(shape)}): remove one first, or raise "
                f"SceneConfig.object_slots"
            )
        handle = self._free[shape].pop()
        self._used[(shape, handle.slot)] = handle
        m, g = self._model, handle.geom_id
        m.geom_size[g] = size
        rbound, half = _bounds(shape, size)
        m.geom_rbound[g] = rbound
        m.geom_aabb[g] = np.concatenate([np.zeros(3), half])
        m.geom_rgba[g] = rgba if rgba is not None else (0.55, 0.55, 0.58, 1.0)
        m.geom_group[g] = VISIBLE_GEOM_GROUP
        if m.body_bvhnum[handle.body_id] > 0:  # the body's bounding-volume tree holds the one geom
            m.bvh_aabb[m.body_bvhadr[handle.body_id]] = m.geom_aabb[g]
        self._set_collision(handle, collide)
        self.move(handle, pos_m, quat)
        return handle

    def _set_collision(self, handle: ObjectHandle, collide: bool) -> None:
        # MuJoCo filters body pairs by the bodies' compiled contype/conaffinity before looking at geoms.
        m = self._model
        contype, conaffinity = (WORLD_CONTYPE, WORLD_CONAFFINITY) if collide else (0, 0)
        m.geom_contype[handle.geom_id] = m.body_contype[handle.body_id] = contype
        m.geom_conaffinity[handle.geom_id] = m.body_conaffinity[handle.body_id] = conaffinity

    def move(self, handle: ObjectHandle, pos_m, quat=None) -> None:
        """Move a placed object to pos_m (and orientation quat, w x y z)."""
        if self._used.get((handle.shape, handle.slot)) != handle:
            raise ConfigError(f"{handle} is not in the world (removed already?)")
        pos = np.asarray(pos_m, dtype=float).reshape(-1)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)):
            raise ConfigError(f"object position must be 3 finite numbers in metres, got {pos_m!r}")
        self._data.mocap_pos[handle.mocap_id] = pos
        if quat is not None:
            q = np.asarray(quat, dtype=float).reshape(-1)
            if q.shape != (4,) or not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9:
                raise ConfigError(f"object orientation must be a quaternion (w, x, y, z), got {quat!r}")
            self._data.mocap_quat[handle.mocap_id] = q / np.linalg.norm(q)

    def remove(self, handle: ObjectHandle) -> None:
        """Take an object out of the world and free its slot."""
        if self._used.pop((handle.shape, handle.slot), None) is None:
            raise ConfigError(f"{handle} is not in the world (removed already?)")
        self._set_collision(handle, False)
        self._model.geom_group[handle.geom_id] = HIDDEN_GEOM_GROUP
        self._data.mocap_pos[handle.mocap_id] = (0.0, 0.0, HIDDEN_Z_M)
        self._data.mocap_quat[handle.mocap_id] = (1.0, 0.0, 0.0, 0.0)
        self._free[handle.shape].append(handle)

    def clear(self, shape: str | None = None) -> None:
        """Remove every placed object (of one shape, if given)."""
        for handle in self.placed:
            if shape is None or handle.shape == shape:
                self.remove(handle)
        for free in self._free.values():  # slot 0 first again, whatever the order of removal
            free.sort(key=lambda handle: -handle.slot)
