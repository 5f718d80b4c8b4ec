"""Tool slots in every compiled model: hidden until placed, then drawn, colliding, recoloured when stale."""

import mujoco
import numpy as np
import pytest

from dualtwin.errors import ConfigError
from dualtwin.spatial import quat_from_euler_xyz
from dualtwin.twin.scene import HIDDEN_GEOM_GROUP
from dualtwin.twin.scene_config import ObjectSlotsConfig, SceneConfig
from dualtwin.twin.tool_slots import STALE_TOOL_RGBA
from dualtwin.twin.tools import CLASS_NAMES, TOOL_RGBA, tool_kind
from dualtwin.twin.twin import DigitalTwin

IN_VIEW = np.array([0.10, 0.10, 0.002])  # on the table, well inside the D415's view


def _pixels(twin, handle) -> int:
    view = twin.render("d415", rgb=False, depth=False, segmentation=True)
    return int(np.isin(view.segmentation, handle.geom_ids).sum())


def test_every_model_has_hidden_slots_for_each_kind():
    with DigitalTwin() as twin:
        for kind in CLASS_NAMES:
            assert twin.tools.capacity(kind) == ObjectSlotsConfig().tools_per_kind
        assert twin.tools.placed == [] and len(twin.tools.geom_ids()) == 0
        view = twin.render("d415", rgb=False, depth=False, segmentation=True)
        slot_geoms = [g for g in range(twin.model.ngeom) if twin.model.geom(g).name.startswith("tool_")]
        assert len(slot_geoms) == 2 * sum(len(tool_kind(k).parts) for k in CLASS_NAMES)
        assert not np.isin(view.segmentation, slot_geoms).any()
        assert all(twin.model.geom_group[g] == HIDDEN_GEOM_GROUP for g in slot_geoms)
        assert all(twin.model.geom_contype[g] == 0 == twin.model.geom_conaffinity[g] for g in slot_geoms)


def test_a_placed_tool_is_drawn_where_it_was_put_and_collides():
    with DigitalTwin() as twin:
        handle = twin.tools.add("scissors", IN_VIEW, quat_from_euler_xyz([0, 0, 0.3]))
        assert twin.tools.placed == [handle] and set(twin.tools.geom_ids()) == set(handle.geom_ids)
        assert len(handle.geom_ids) == len(tool_kind("scissors").parts)
        assert _pixels(twin, handle) > 200
        position, quat = twin.tools.pose(handle)
        np.testing.assert_allclose(position, IN_VIEW)
        np.testing.assert_allclose(twin.data.xpos[handle.body_id], IN_VIEW)  # no mj_forward needed
        assert all(twin.model.geom_contype[g] and twin.model.geom_conaffinity[g] for g in handle.geom_ids)
        twin.tools.move(handle, IN_VIEW + [0.0, 0.0, 3.0])  # far above the camera's view
        assert _pixels(twin, handle) == 0


def test_the_pen_touches_a_placed_tool():
    with DigitalTwin() as twin:
        tip = twin.tool_tip_pose().position
        height = tool_kind("retractor").dimensions_m[2]
        # The retractor's band (2.5 mm thick, at the bottom of its box) 1 mm into the pen's tip.
        band_top = -height / 2 + 0.0025
        handle = twin.tools.add("retractor", tip - [0.0, 0.0, band_top - 0.001])
        mujoco.mj_forward(twin.model, twin.data)
        pen = twin.model.geom("pen_tip_geom").id
        touching = {
            (c.geom1, c.geom2) for c in twin.data.contact[: twin.data.ncon] if pen in (c.geom1, c.geom2)
        }
        assert any(set(pair) & set(handle.geom_ids) for pair in touching)
        assert twin.tool_tip_contact().in_contact
        twin.tools.remove(handle)
        mujoco.mj_forward(twin.model, twin.data)
        assert not twin.tool_tip_contact().in_contact


def test_a_stale_tool_is_recoloured_and_back():
    with DigitalTwin() as twin:
        handle = twin.tools.add("retractor", IN_VIEW + [0.0, 0.0, 0.017])
        before = twin.render("d415", depth=False).rgb
        twin.tools.set_stale(handle, True)
        assert twin.tools.is_stale(handle)
        np.testing.assert_allclose(
            twin.model.geom_rgba[list(handle.geom_ids)], [STALE_TOOL_RGBA] * 3, atol=1e-6
        )
        stale = twin.render("d415", depth=False).rgb
        assert np.abs(stale.astype(int) - before).sum() > 0
        twin.tools.set_stale(handle, False)
        assert not twin.tools.is_stale(handle)
        np.testing.assert_allclose(twin.model.geom_rgba[list(handle.geom_ids)], [TOOL_RGBA] * 3, atol=1e-6)


def test_removing_frees_the_slot_and_hides_the_tool():
    with DigitalTwin() as twin:
        first = twin.tools.add("forceps", IN_VIEW)
        second = twin.tools.add("forceps", IN_VIEW + [0.05, 0.0, 0.0])
        with pytest.raises(ConfigError, match="no free forceps slot.*tools_per_kind"):
            twin.tools.add("forceps", IN_VIEW)
        twin.tools.remove(first)
        assert _pixels(twin, first) == 0 and twin.tools.placed == [second]
        assert all(twin.model.geom_contype[g] == 0 for g in first.geom_ids)
        with pytest.raises(ConfigError, match="not in the world"):
            twin.tools.remove(first)
        with pytest.raises(ConfigError, match="not in the world"):
            twin.tools.move(first, IN_VIEW)
        assert twin.tools.add("forceps", IN_VIEW).slot == first.slot
        twin.tools.clear()
        assert twin.tools.placed == []


@pytest.mark.parametrize(
    ("kind", "pos", "quat", "reason"),
    [
        ("clamp", IN_VIEW, None, "unknown tool kind 'clamp'.*scalpel"),
        ("scalpel", [0.1, 0.2], None, "3 finite numbers"),
        ("scalpel", [0.1, np.nan, 0.0], None, "3 finite numbers"),
        ("scalpel", IN_VIEW, [0, 0, 0, 0], "quaternion"),
    ],
)
def test_bad_placements_are_errors(kind, pos, quat, reason):
    with DigitalTwin() as twin, pytest.raises(ConfigError, match=reason):
        twin.tools.add(kind, pos, quat)


def test_a_reset_keeps_the_placed_tools():
    with DigitalTwin() as twin:
        handle = twin.tools.add("suction_tip", IN_VIEW)
        twin.step(5)
        twin.reset()
        np.testing.assert_allclose(twin.data.xpos[handle.body_id], IN_VIEW)


def test_tools_per_kind_sets_the_slots():
    config = SceneConfig(object_slots=ObjectSlotsConfig(tools_per_kind=0))
    with DigitalTwin(config) as twin:
        assert twin.tools.capacity("scalpel") == 0
        with pytest.raises(ConfigError, match="no free scalpel slot"):
            twin.tools.add("scalpel", IN_VIEW)
    with pytest.raises(ConfigError, match="tools_per_kind"):
        ObjectSlotsConfig(tools_per_kind=-1)
