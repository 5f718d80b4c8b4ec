"""ToolPlacement: ObjectUpdates add, move, mark stale and remove the catalogue's tools in a twin; bad ones
are dropped and counted, never raised; each tool is a touchable oriented box for RMPflow."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dualtwin.link.messages import ObjectUpdate
from dualtwin.perception.tool_placement import ToolPlacement
from dualtwin.spatial import quat_from_euler_xyz, quat_to_matrix
from dualtwin.twin.tool_slots import STALE_TOOL_RGBA
from dualtwin.twin.tools import TOOL_CATALOGUE, TOOL_RGBA, tool_kind
from dualtwin.twin.twin import DigitalTwin

FORCEPS = tool_kind("forceps")
ON_TABLE_M = (0.05, -0.03, FORCEPS.dimensions_m[2] / 2)


@pytest.fixture(scope="module")
def twin():
    with DigitalTwin(name="DT1 (test)") as dt:
        yield dt


@pytest.fixture
def placement(twin):
    twin.tools.clear()
    return ToolPlacement(twin)


def update(object_id=1, class_id=FORCEPS.class_id, position=ON_TABLE_M, yaw_rad=0.0, **flags) -> ObjectUpdate:
    quat = tuple(quat_from_euler_xyz(np.array([0.0, 0.0, yaw_rad])))
    return ObjectUpdate(
        object_id=object_id,
        class_id=class_id,
        confidence=0.95,
        position_m=position,
        orientation=quat,
        **flags,
    )


def test_an_update_places_the_tool_then_moves_it_marks_it_stale_and_removes_it(twin, placement):
    assert placement.apply(update()) is True
    (handle,) = twin.tools.placed
    assert handle.kind == "forceps"
    position, _ = twin.tools.pose(handle)
    np.testing.assert_allclose(position, ON_TABLE_M, atol=1e-6)
    # The same pose again (a keepalive) changes nothing.
    assert placement.apply(update()) is False
    assert placement.counts.moved == 0
    moved_to = (0.06, -0.03, ON_TABLE_M[2])
    assert placement.apply(update(position=moved_to, yaw_rad=0.3)) is True
    position, quat = twin.tools.pose(handle)
    np.testing.assert_allclose(position, moved_to, atol=1e-6)
    np.testing.assert_allclose(quat, quat_from_euler_xyz(np.array([0, 0, 0.3])), atol=1e-6)
    # Stale: kept at its pose, recoloured, still an obstacle; no geometry changed.
    assert placement.apply(update(position=moved_to, yaw_rad=0.3, visible=False)) is False
    assert twin.tools.is_stale(handle)
    np.testing.assert_allclose(twin.model.geom_rgba[handle.geom_ids[0]], STALE_TOOL_RGBA)
    assert len(placement.obstacles().box_centres_m) == 1
    # Seen again: steel again.
    placement.apply(update(position=moved_to, yaw_rad=0.3))
    np.testing.assert_allclose(twin.model.geom_rgba[handle.geom_ids[0]], TOOL_RGBA)
    assert placement.apply(update(position=moved_to, removed=True)) is True
    assert twin.tools.placed == [] and placement.tools == {}
    c = placement.counts
    assert (c.added, c.moved, c.marked_stale, c.removed, c.dropped) == (1, 1, 1, 1, 0)


def test_a_tool_first_heard_of_as_stale_is_placed_stale(twin, placement):
    placement.apply(update(visible=False))
    (handle,) = twin.tools.placed
    assert twin.tools.is_stale(handle)


def test_a_new_class_for_an_object_id_replaces_the_tool(twin, placement):
    placement.apply(update())
    placement.apply(update(class_id=tool_kind("scalpel").class_id))
    assert [h.kind for h in twin.tools.placed] == ["scalpel"]


def test_bad_updates_are_dropped_and_counted_never_raised(twin, placement):
    assert placement.apply(update(class_id=len(TOOL_CATALOGUE))) is False  # the wire allows any u16
    bad = update(object_id=2)
    object.__setattr__(bad, "position_m", (math.nan, 0.0, 0.0))  # made in-process, past the codec's check
    assert placement.apply(bad) is False
    infinite = update(object_id=3)
    object.__setattr__(infinite, "orientation", (math.inf, 0.0, 0.0, 0.0))
    assert placement.apply(infinite) is False
    assert placement.apply(update(object_id=4, removed=True)) is False  # never placed
    capacity = twin.tools.capacity("forceps")
    for k in range(capacity + 2):
        placement.apply(update(object_id=10 + k, position=(0.01 * k, 0.1, ON_TABLE_M[2])))
    c = placement.counts
    assert (c.dropped_unknown_class, c.dropped_bad_pose, c.dropped_no_slot) == (1, 2, 2)
    assert c.removals_of_unknown_objects == 1
    assert len(twin.tools.placed) == capacity


def test_each_tool_is_its_catalogue_bounding_box_turned_by_its_yaw_and_touchable(placement):
    placement.apply(update(yaw_rad=0.5))
    placement.apply(update(object_id=7, class_id=tool_kind("retractor").class_id, position=(0, 0.1, 0.02)))
    cloud = np.array([[0.2, 0.0, 0.05]])
    obstacles = placement.obstacles(cloud)
    np.testing.assert_allclose(obstacles.box_centres_m, [ON_TABLE_M, (0, 0.1, 0.02)], atol=1e-6)
    np.testing.assert_allclose(obstacles.box_half_sizes_m[0], np.array(FORCEPS.dimensions_m) / 2)
    np.testing.assert_allclose(
        obstacles.box_rotations[0], quat_to_matrix(quat_from_euler_xyz(np.array([0, 0, 0.5]))), atol=1e-6
    )
    assert obstacles.box_pen_touchable.tolist() == [True, True]
    np.testing.assert_allclose(obstacles.points_m, cloud)
    assert len(placement.geom_ids()) == len(FORCEPS.parts) + len(tool_kind("retractor").parts)
