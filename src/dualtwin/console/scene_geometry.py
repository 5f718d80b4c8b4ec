"""The console's meshes, made from the MuJoCo model's own geoms (the twin's model, not a second description).

Each body's visible geoms become triangle meshes in the body's frame, merged by colour, so the page
draws a few meshes a body (software WebGL pays per draw call) and the body's pose alone moves them.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import trimesh

from dualtwin.spatial import quat_to_matrix

VISIBLE_GROUPS = (0, 1, 2)  # the groups MuJoCo's own viewer draws by default; slots wait in group 5
ROUND_SECTIONS = 16  # as the twin's renderer (twin/scene.py: numslices 16)


@dataclass(frozen=True)
class BodyMesh:
    """One colour's geoms of one body, as a triangle mesh in the body's frame."""

    body_id: int
    body_name: str
    vertices: np.ndarray  # (V, 3) float32, metres, body frame
    faces: np.ndarray  # (F, 3) uint32
    rgba: tuple[float, float, float, float]

    @property
    def rgb255(self) -> tuple[int, int, int]:
        """Return the colour as 0–255 integers."""
        r, g, b, _ = self.rgba
        return int(round(255 * r)), int(round(255 * g)), int(round(255 * b))


def geom_primitive(model: mujoco.MjModel, geom_id: int) -> trimesh.Trimesh | None:
    """Return geom `geom_id` as a mesh in its own frame, or None for a type the console does not draw."""
    kind = model.geom_type[geom_id]
    size = model.geom_size[geom_id]
    types = mujoco.mjtGeom
    if kind == types.mjGEOM_BOX:
        return trimesh.creation.box(extents=2 * size)
    if kind == types.mjGEOM_SPHERE:
        return trimesh.creation.icosphere(subdivisions=2, radius=size[0])
    if kind == types.mjGEOM_ELLIPSOID:
        sphere = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        sphere.apply_scale(size)
        return sphere
    if kind == types.mjGEOM_CYLINDER:  # MuJoCo's size: radius, half-length along z
        return trimesh.creation.cylinder(radius=size[0], height=2 * size[1], sections=ROUND_SECTIONS)
    if kind == types.mjGEOM_CAPSULE:
        return trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=[ROUND_SECTIONS, 8])
    if kind == types.mjGEOM_MESH:
        mesh_id = model.geom_dataid[geom_id]
        v0, nv = model.mesh_vertadr[mesh_id], model.mesh_vertnum[mesh_id]
        f0, nf = model.mesh_faceadr[mesh_id], model.mesh_facenum[mesh_id]
        return trimesh.Trimesh(model.mesh_vert[v0 : v0 + nv].copy(), model.mesh_face[f0 : f0 + nf].copy())
    return None  # planes (the floor: the page draws a grid), heightfields, SDFs


def geom_rgba(model: mujoco.MjModel, geom_id: int) -> tuple[float, float, float, float]:
    """Return the geom's colour: its material's when it has one, else its own rgba."""
    material = model.geom_matid[geom_id]
    rgba = model.mat_rgba[material] if material >= 0 else model.geom_rgba[geom_id]
    return tuple(float(c) for c in rgba)


def _in_body_frame(model: mujoco.MjModel, geom_id: int, mesh: trimesh.Trimesh) -> np.ndarray:
    rotation = quat_to_matrix(model.geom_quat[geom_id])
    return mesh.vertices @ rotation.T + model.geom_pos[geom_id]


def drawn_geoms(model: mujoco.MjModel, body_id: int, any_group: bool = False) -> list[int]:
    """Return the ids of the body's geoms the console draws (visible groups, or with any_group those
    waiting hidden too: a tool slot's; not transparent)."""
    return [
        g
        for g in range(model.ngeom)
        if model.geom_bodyid[g] == body_id
        and (any_group or model.geom_group[g] in VISIBLE_GROUPS)
        and geom_rgba(model, g)[3] > 0
        and model.geom_type[g] != mujoco.mjtGeom.mjGEOM_PLANE
    ]


def body_meshes(
    model: mujoco.MjModel,
    body_id: int,
    merge_colours: bool = False,
    exclude: tuple[str, ...] = (),
    any_group: bool = False,
) -> list[BodyMesh]:
    """Return the body's drawn geoms (but those named in `exclude`; of any group with any_group) as meshes
    in its frame, one a colour (one in all with merge_colours, in the first geom's colour: the ghost)."""
    groups: dict[tuple, list[tuple[np.ndarray, np.ndarray]]] = {}
    geoms = [g for g in drawn_geoms(model, body_id, any_group) if model.geom(g).name not in exclude]
    for geom_id in geoms:
        mesh = geom_primitive(model, geom_id)
        if mesh is None:
            continue
        key = () if merge_colours else geom_rgba(model, geom_id)
        groups.setdefault(key, []).append((_in_body_frame(model, geom_id, mesh), np.asarray(mesh.faces)))
    meshes = []
    for key, parts in groups.items():
        vertices, faces, offset = [], [], 0
        for part_vertices, part_faces in parts:
            vertices.append(part_vertices)
            faces.append(part_faces + offset)
            offset += len(part_vertices)
        rgba = key if key else geom_rgba(model, geoms[0])
        meshes.append(
            BodyMesh(
                body_id=body_id,
                body_name=model.body(body_id).name,
                vertices=np.concatenate(vertices).astype(np.float32),
                faces=np.concatenate(faces).astype(np.uint32),
                rgba=rgba,
            )
        )
    return meshes


def robot_bodies(model: mujoco.MjModel, root_name: str = "robot_mount") -> list[int]:
    """Return the ids of the bodies of the robot (the subtree under `root_name`) that have drawn geoms."""
    root = model.body(root_name).id
    return [b for b in range(model.nbody) if model.body_rootid[b] == root and drawn_geoms(model, b)]


def body_poses(model: mujoco.MjModel, data: mujoco.MjData, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return every body's world position (nbody, 3) and quaternion (nbody, 4, w x y z) at `qpos`.

    Forward kinematics alone (`mj_kinematics`): the poses loop 1's DT1 has at that qpos, exactly.
    """
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    return data.xpos.copy(), data.xquat.copy()
