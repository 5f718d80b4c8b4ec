"""Boxes the pen may touch (Obstacles.box_pen_touchable): the pen reaches their surface, the arm keeps clear.

A known tool on the table is such a box (perception/tool_placement.py): RMPflow keeps the arm clear of
it, and the pen can be put on it, as on the paper, so the operator feels it.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from dualtwin.errors import ConfigError
from dualtwin.motion.rmpflow import TABLE_EXEMPT_PREFIXES, Obstacles, RmpFlow
from dualtwin.twin.scene import build_scene
from dualtwin.twin.scene_config import SceneConfig

DT_S = 0.001
HOME = np.array(SceneConfig().home_joints_rad)
# A tool-sized box lying on the table under the pen's reach: its top at z = 12 mm.
BOX_CENTRE_M = np.array([0.0, 0.0, 0.006])
BOX_HALF_M = np.array([0.06, 0.01, 0.006])
ON_TOP_M = BOX_CENTRE_M + [0.0, 0.0, BOX_HALF_M[2] + 0.001]


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return build_scene()


def _settle_on(model, touchable: bool) -> float:
    """Aim the pen tip 1 mm above the box's top for 3 s; return the tip's final distance to that target."""
    rmp = RmpFlow(model)
    rmp.reset(HOME)
    rmp.set_obstacles(
        Obstacles(box_centres_m=[BOX_CENTRE_M], box_half_sizes_m=[BOX_HALF_M], box_pen_touchable=[touchable])
    )
    rmp.set_target(ON_TOP_M)
    for _ in range(3000):
        rmp.step(DT_S)
    return float(np.linalg.norm(rmp.tip_position() - ON_TOP_M))


def test_the_pen_reaches_a_touchable_box_and_is_kept_off_an_untouchable_one(model):
    assert _settle_on(model, touchable=True) < 1e-3
    # The same box as an obstacle for every sphere: the gripper's spheres hold the pen off it.
    assert _settle_on(model, touchable=False) > 5e-3


def test_only_the_gripper_and_pen_spheres_skip_a_touchable_box(model):
    rmp = RmpFlow(model)
    n_spheres = len(rmp.sphere_names)
    n_exempt = sum(name.startswith(TABLE_EXEMPT_PREFIXES) for name in rmp.sphere_names)
    assert n_exempt >= 1
    boxes = {"box_centres_m": [BOX_CENTRE_M] * 2, "box_half_sizes_m": [BOX_HALF_M] * 2}
    rmp.set_obstacles(Obstacles(table_height_m=None, **boxes))
    assert rmp.collision_pair_count == 2 * n_spheres
    rmp.set_obstacles(Obstacles(table_height_m=None, box_pen_touchable=[True, False], **boxes))
    assert rmp.collision_pair_count == 2 * n_spheres - n_exempt


def test_touchable_flags_must_match_the_boxes():
    with pytest.raises(ConfigError, match="box_pen_touchable"):
        Obstacles(box_centres_m=[BOX_CENTRE_M], box_half_sizes_m=[BOX_HALF_M], box_pen_touchable=[True, True])
