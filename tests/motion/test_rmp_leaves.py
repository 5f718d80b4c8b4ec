"""The leaf RMPs and the box distance on their own, away from the tree."""

from __future__ import annotations

import numpy as np

from dualtwin.motion.obstacles import box_distances
from dualtwin.motion.rmp_leaves import collision_gains, collision_leaf, joint_limit_gains, joint_limit_leaf
from dualtwin.motion.rmpflow import RmpFlowConfig

CONFIG = RmpFlowConfig()


def test_collision_leaf_is_off_beyond_the_modulation_radius_and_gated_while_receding():
    gains = collision_gains(CONFIG)
    far = CONFIG.clearance_m + CONFIG.collision_metric_modulation_radius_m + 1e-3
    assert collision_leaf(far, -0.1, gains)[1] == 0.0
    near = CONFIG.clearance_m + 0.01
    _, approaching = collision_leaf(near, -0.1, gains)
    _, receding = collision_leaf(near, 0.1, gains)
    assert approaching > 100 * receding > 0.0
    assert collision_leaf(0.0, -10.0, gains)[1] == CONFIG.collision_metric_max


def test_joint_limit_leaf_pushes_away_from_the_limit_and_weighs_most_when_approaching():
    gains = joint_limit_gains(CONFIG)
    a_near, m_near = joint_limit_leaf(0.01, -0.1, gains)
    a_far, m_far = joint_limit_leaf(0.5, -0.1, gains)
    assert a_near > a_far > 0.0 and m_near > m_far > 0.0
    assert joint_limit_leaf(0.01, 0.1, gains)[1] < 0.01 * m_near


def test_box_distance_outside_edge_and_inside():
    centre, half = np.zeros((1, 3)), np.array([[0.1, 0.2, 0.3]])
    rotation = np.eye(3)[None]
    points = np.array([[0.3, 0.0, 0.0], [0.2, 0.3, 0.0], [0.08, 0.0, 0.0]])
    dist, normal = box_distances(points, centre, half, rotation)
    assert np.allclose(dist[:, 0], [0.2, np.hypot(0.1, 0.1), -0.02])
    assert np.allclose(normal[:, 0], [[1, 0, 0], [np.sqrt(0.5), np.sqrt(0.5), 0], [1, 0, 0]])
    # A rotated box: the same point, seen through a 90° turn about z, is at the far face along y.
    turn = np.array([[[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]])
    dist, normal = box_distances(np.array([[0.3, 0.0, 0.0]]), centre, half, turn)
    assert np.isclose(dist[0, 0], 0.1) and np.allclose(normal[0, 0], [1, 0, 0])
