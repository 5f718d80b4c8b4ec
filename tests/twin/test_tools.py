"""The known-tool catalogue: names and class ids, true sizes, the tool frame as the compiled model has it."""

import mujoco
import numpy as np
import pytest

from dualtwin.errors import ConfigError
from dualtwin.spatial import quat_from_euler_xyz
from dualtwin.twin.tools import CLASS_NAMES, TOOL_CATALOGUE, TOOL_RGBA, tool_kind
from dualtwin.twin.twin import DigitalTwin

# Overall lengths the instrument patterns have (module doc): a tool far outside these is not to size.
LENGTH_RANGE_M = {
    "scalpel": (0.14, 0.17),
    "forceps": (0.12, 0.16),
    "scissors": (0.15, 0.19),
    "needle_driver": (0.13, 0.17),
    "retractor": (0.19, 0.23),
    "suction_tip": (0.22, 0.30),
}


def test_the_catalogue_has_the_contracts_names_in_class_id_order():
    assert CLASS_NAMES == ("scalpel", "forceps", "scissors", "needle_driver", "retractor", "suction_tip")
    assert [kind.class_id for kind in TOOL_CATALOGUE] == list(range(6))
    for kind in TOOL_CATALOGUE:
        assert tool_kind(kind.name) is kind and tool_kind(kind.class_id) is kind
        assert kind.description and kind.yaw_symmetry_deg in (180.0, 360.0)


def test_an_unknown_kind_is_an_error_listing_the_names():
    with pytest.raises(ConfigError, match="unknown tool kind 'clamp'.*scalpel, forceps, scissors"):
        tool_kind("clamp")
    with pytest.raises(ConfigError, match="class ids are 0..5"):
        tool_kind(6)


@pytest.mark.parametrize("kind", TOOL_CATALOGUE, ids=lambda k: k.name)
def test_each_tool_is_true_to_size(kind):
    low, high = LENGTH_RANGE_M[kind.name]
    length, width, height = kind.dimensions_m
    assert low <= length <= high
    assert 0.001 < height < 0.05 and width < length / 2


def _world_aabb(model, data, geom_ids) -> tuple[np.ndarray, np.ndarray]:
    """The placed geoms' tight world-frame bounding box, from MuJoCo's compiled geom poses and sizes."""
    lows, highs = [], []
    for g in geom_ids:
        rotation, size, kind = data.geom_xmat[g].reshape(3, 3), model.geom_size[g], model.geom_type[g]
        if kind == mujoco.mjtGeom.mjGEOM_BOX:
            half = np.abs(rotation) @ size
        elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
            half = np.full(3, size[0])
        else:
            axis = rotation[:, 2]
            rim = size[0] if kind == mujoco.mjtGeom.mjGEOM_CAPSULE else size[0] * np.sqrt(1 - axis**2)
            half = np.abs(axis) * size[1] + rim
        lows.append(data.geom_xpos[g] - half)
        highs.append(data.geom_xpos[g] + half)
    return np.min(lows, axis=0), np.max(highs, axis=0)


@pytest.mark.parametrize("kind", TOOL_CATALOGUE, ids=lambda k: k.name)
def test_the_reference_point_is_the_centre_of_the_bounding_box_and_x_is_the_long_axis(kind):
    with DigitalTwin() as twin:
        reference = np.array([0.1, 0.05, kind.dimensions_m[2] / 2])  # lying flat on the table
        for yaw_deg, extents in ((0.0, kind.dimensions_m), (90.0, np.array(kind.dimensions_m)[[1, 0, 2]])):
            quat = quat_from_euler_xyz(np.radians([0.0, 0.0, yaw_deg]))
            handle = twin.tools.add(kind.name, reference, quat)
            low, high = _world_aabb(twin.model, twin.data, handle.geom_ids)
            np.testing.assert_allclose((low + high) / 2, reference, atol=1e-9)
            np.testing.assert_allclose(high - low, extents, atol=1e-9)
            assert low[2] == pytest.approx(0.0, abs=1e-9)  # it rests on the table top
            twin.tools.remove(handle)


def test_every_tool_has_the_one_steel_colour():
    with DigitalTwin() as twin:
        for kind in CLASS_NAMES:
            twin.tools.add(kind, [0.1, 0.0, 0.01])
        colours = {tuple(np.round(twin.model.geom_rgba[g], 6)) for g in twin.tools.geom_ids()}
        assert colours == {tuple(np.round(np.array(TOOL_RGBA, np.float32), 6))}
