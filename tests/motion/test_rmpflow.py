"""RMPflow on the UR3 twin model: reaching, joint limits, clearance, unreachable targets, singularities.

The policy is integrated kinematically (the returned q is the state) at dt = 1 ms. Reachability of the
random targets is decided independently of RMPflow, by a damped-least-squares IK from the home pose.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from dualtwin.errors import ConfigError
from dualtwin.motion.obstacles import box_distances
from dualtwin.motion.rmpflow import Obstacles, RmpFlow, RmpFlowConfig
from dualtwin.twin.scene import build_scene
from dualtwin.twin.scene_config import SceneConfig

DT_S = 0.001
HOME = np.array(SceneConfig().home_joints_rad)
DOWN = np.array([0.0, 0.0, -1.0])
POSITION_TOL_M = 1e-3
AXIS_TOL_DEG = 2.0
# Clearance is a soft constraint (a metric, not a hard limit): allow this much intrusion into it.
CLEARANCE_TOL_M = 0.004
# The workspace of the reaching test: over the sheet, table frame.
WORKSPACE_LOW_M = np.array([-0.12, -0.15, 0.005])
WORKSPACE_HIGH_M = np.array([0.12, 0.15, 0.12])


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return build_scene()


@pytest.fixture
def rmp(model) -> RmpFlow:
    flow = RmpFlow(model)
    flow.reset(HOME)
    return flow


def _axis_error_deg(axis: np.ndarray, target: np.ndarray = DOWN) -> float:
    return float(np.degrees(np.arccos(np.clip(axis @ target, -1.0, 1.0))))


def _sphere_sites(model) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (site ids, radii, checked-against-table mask) of the collision spheres, read from the model."""
    ids, table = [], []
    for i in range(model.nsite):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, i) or ""
        if name.startswith("collision_sphere_"):
            ids.append(i)
            table.append(not name.startswith(("collision_sphere_tool_", "collision_sphere_pen_")))
    ids = np.array(ids)
    return ids, model.site_size[ids, 0].copy(), np.array(table)


def _dls_ik(model, target_m: np.ndarray, q0: np.ndarray, iterations: int = 300) -> np.ndarray | None:
    """Damped-least-squares IK for tip position + pen-down axis within joint limits; None if it fails."""
    data = mujoco.MjData(model)
    site = model.site("pen_tip").id
    lower, upper = model.jnt_range[:6, 0], model.jnt_range[:6, 1]
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    q = q0.copy()
    for _ in range(iterations):
        data.qpos[:6] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        x = data.site_xpos[site]
        n = data.site_xmat[site].reshape(3, 3)[:, 2]
        err = np.concatenate([target_m - x, DOWN - n])
        if np.linalg.norm(err[:3]) < 1e-5 and _axis_error_deg(n) < 0.1:
            return q
        mujoco.mj_jacSite(model, data, jacp, jacr, site)
        jac = np.vstack([jacp[:, :6], -np.cross(n, jacr[:, :6].T).T])
        step = jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(6), err)
        q = np.clip(q + np.clip(step, -0.2, 0.2), lower, upper)
    return None


def _clear_of_table(model, q: np.ndarray, clearance_m: float) -> bool:
    data = mujoco.MjData(model)
    data.qpos[:6] = q
    mujoco.mj_kinematics(model, data)
    ids, radii, table = _sphere_sites(model)
    return bool(np.all(data.site_xpos[ids[table], 2] - radii[table] >= clearance_m))


def _run_to(
    flow: RmpFlow, target_m, max_s: float = 2.0, settle_speed_m_s: float = 0.005, axis=DOWN, on_step=None
) -> tuple[bool, float]:
    """Step towards target until within tolerance and settled (or max_s); return (reached, time s)."""
    flow.set_target(target_m, axis=axis)
    target_m = np.asarray(target_m)
    previous = flow.tip_position()
    for k in range(1, int(round(max_s / DT_S)) + 1):
        flow.step(DT_S)
        if on_step is not None:
            on_step(flow)
        tip = flow.tip_position()
        moved, previous = tip - previous, tip
        settled = np.linalg.norm(moved) < settle_speed_m_s * DT_S
        if (
            np.linalg.norm(tip - target_m) < POSITION_TOL_M
            and settled
            and _axis_error_deg(flow.tip_axis(), axis) < AXIS_TOL_DEG
        ):
            return True, k * DT_S
    return False, max_s


def _assert_within_limits(flow: RmpFlow) -> None:
    q = flow.q
    assert np.all(q >= flow.joint_lower_rad) and np.all(q <= flow.joint_upper_rad), q
    assert np.all(np.abs(flow.qd) <= np.array(flow.config.joint_speed_limit_rad_s) + 1e-12)
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(flow.qd))


# ---- the tree itself -----------------------------------------------------------------------------------


def test_home_keyframe_puts_pen_tip_above_sheet_centre_pointing_down(rmp):
    assert np.allclose(rmp.tip_position(), [0.0, 0.0, 0.10], atol=1e-3)
    assert _axis_error_deg(rmp.tip_axis()) < 0.1
    assert np.allclose(rmp.posture_rad, HOME)


def test_collision_jacobians_from_joint_axes_match_mujoco(model, rmp):
    """The pair Jacobians nᵀ∂c/∂q equal nᵀ·mj_jac at the sphere centres, for every pair kind."""
    rmp.set_obstacles(
        Obstacles(
            sphere_centres_m=[[0.02, 0.05, 0.25]],
            sphere_radii_m=[0.02],
            box_centres_m=[[-0.05, -0.1, 0.2]],
            box_half_sizes_m=[[0.05, 0.03, 0.02]],
            points_m=[[0.1, 0.1, 0.3], [-0.2, 0.1, 0.35]],
        )
    )
    rng = np.random.default_rng(3)
    q = HOME + rng.normal(0.0, 0.3, 6)
    rmp.accelerations(q, np.zeros(6))  # fills the pair normals and Jacobians at q
    pairs = np.arange(len(rmp._pair_sphere))
    jd = rmp._pair_jac[pairs]
    data = mujoco.MjData(model)
    data.qpos[:6] = q
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    ids, _, _ = _sphere_sites(model)
    jacp = np.zeros((3, model.nv))
    for k, s in enumerate(rmp._pair_sphere):
        mujoco.mj_jac(model, data, jacp, None, data.site_xpos[ids[s]], model.site_bodyid[ids[s]])
        assert np.allclose(jd[k], rmp._pair_normal[k] @ jacp[:, :6], atol=1e-12)
    assert {"table", "sphere", "box", "point"} and len(pairs) == 17 + 23 + 23 + 23


def test_position_leaf_alone_resolves_to_least_squares(model):
    """With only the position leaf (and an infinitesimal regulariser) q̈ is the least-squares solution."""
    config = RmpFlowConfig(
        cspace_metric_scalar=0.0,
        cspace_inertia=1e-9,
        axis_metric_scalar=0.0,
        damping_inertia=0.0,
        damping_metric_scalar_s_per_m=0.0,
        joint_limit_metric_scalar=0.0,
        max_acceleration_norm_rad_s2=1e9,
    )
    flow = RmpFlow(model, config)
    flow.set_obstacles(Obstacles(table_height_m=None))
    q = HOME + np.array([0.1, -0.2, 0.3, 0.1, 0.2, -0.1])
    flow.reset(q)
    target = flow.tip_position() + np.array([0.03, -0.02, 0.01])
    flow.set_target(target)
    qd = np.zeros(6)
    qdd = flow.accelerations(q, qd)
    data = mujoco.MjData(model)
    data.qpos[:6] = q
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    jacp = np.zeros((3, model.nv))
    mujoco.mj_jacSite(model, data, jacp, None, model.site("pen_tip").id)
    error = target - data.site_xpos[model.site("pen_tip").id]
    a = config.target_accel_p_gain_m_s2 * error / (np.linalg.norm(error) + config.target_accel_norm_eps_m)
    # The tip task is 3-D on a 6-DOF arm: JᵀMJ q̈ = JᵀMa has many solutions; every one maps to J q̈ = a.
    assert np.allclose(jacp[:, :6] @ qdd, a, rtol=1e-5, atol=1e-6)


def test_metric_weighting_shifts_priority_between_leaves(model):
    """Two conflicting leaves: the one with the larger metric gets its acceleration."""
    q = HOME + np.array([0.0, 0.1, -0.2, 0.0, 0.0, 0.0])
    config = RmpFlowConfig(axis_metric_scalar=0.0, joint_limit_metric_scalar=0.0)
    tip_first = RmpFlow(model, dataclasses.replace(config, cspace_metric_scalar=1e-3))
    posture_first = RmpFlow(
        model, dataclasses.replace(config, cspace_metric_scalar=1e6, max_acceleration_norm_rad_s2=1e9)
    )
    results = []
    for flow in (tip_first, posture_first):
        flow.set_obstacles(Obstacles(table_height_m=None))
        flow.reset(q)
        flow.set_target(flow.tip_position() + np.array([0.05, 0.0, 0.0]))
        qdd = flow.accelerations(q, np.zeros(6))
        expected_posture = config.cspace_position_gain_per_s2 * (HOME - q)
        results.append(np.linalg.norm(qdd - expected_posture) / np.linalg.norm(expected_posture))
    assert results[1] < 0.01 < results[0]


# ---- behaviour -------------------------------------------------------------------------------------------


def test_reaches_random_reachable_targets_within_1mm_and_2deg(model, rmp):
    rng = np.random.default_rng(20260613)
    candidates = rng.uniform(WORKSPACE_LOW_M, WORKSPACE_HIGH_M, size=(200, 3))
    clearance = rmp.config.clearance_m
    kept = [
        t
        for t in candidates
        if (q := _dls_ik(model, t, HOME)) is not None and _clear_of_table(model, q, clearance)
    ]
    print(f"reachable targets kept by the IK filter: {len(kept)} of {len(candidates)}")
    assert len(kept) >= 150, "the workspace should be mostly reachable"
    reached, times = 0, []
    for target in kept:
        rmp.reset(HOME)
        ok, seconds = _run_to(rmp, target)
        reached += ok
        times.append(seconds)
        _assert_within_limits(rmp)
    print(
        f"reached {reached} of {len(kept)}; settled after {np.median(times):.2f} s median, "
        f"{max(times):.2f} s max"
    )
    assert reached >= 0.95 * len(kept), f"reached {reached} of {len(kept)}"
    assert rmp.speed_clip_count == 0


def test_target_that_drives_a_joint_to_its_limit_stays_within_limits(model):
    """Narrow the base joint to ±0.2 rad around home; a target far to the side pushes it to the limit."""
    limited = build_scene()
    limited.jnt_range[0] = (HOME[0] - 0.2, HOME[0] + 0.2)
    flow = RmpFlow(limited)
    flow.reset(HOME)
    worst = []
    flow.set_target((0.0, 0.25, 0.05))
    for _ in range(2000):
        flow.step(DT_S)
        _assert_within_limits(flow)
        worst.append(flow.q[0])
    assert max(worst) > HOME[0] + 0.15, "the base should have gone towards its upper limit"
    assert max(worst) <= HOME[0] + 0.2
    # The RMP keeps it off the hard limit by itself (the clip is only a backstop).
    assert flow.limit_clip_count == 0


def test_keeps_clearance_from_a_sphere_on_the_straight_path(model, rmp):
    start, goal = np.array([-0.08, -0.1, 0.03]), np.array([0.08, 0.1, 0.03])
    centre, radius = (start + goal) / 2, 0.03  # on the straight tip path: going straight would hit it
    rmp.set_obstacles(Obstacles(sphere_centres_m=[centre], sphere_radii_m=[radius]))
    _run_to(rmp, start)
    _, radii, _ = _sphere_sites(model)
    closest = []

    def watch(flow):
        centres = flow.sphere_centres(flow.q)
        closest.append(np.min(np.linalg.norm(centres - centre, axis=1) - radii - radius))

    _run_to(rmp, goal, max_s=3.0, on_step=watch)
    print(
        f"sphere: closest approach {min(closest) * 1000:.1f} mm, "
        f"goal miss {np.linalg.norm(rmp.tip_position() - goal) * 1000:.1f} mm"
    )
    assert min(closest) >= rmp.config.clearance_m - CLEARANCE_TOL_M
    assert np.linalg.norm(rmp.tip_position() - goal) < 0.02


def test_keeps_clearance_from_a_box_on_the_straight_path(model, rmp):
    start, goal = np.array([-0.1, 0.0, 0.03]), np.array([0.1, 0.0, 0.03])
    centre, half = np.array([0.0, 0.0, 0.03]), np.array([0.02, 0.04, 0.03])
    rmp.set_obstacles(Obstacles(box_centres_m=[centre], box_half_sizes_m=[half]))
    _run_to(rmp, start)
    _, radii, _ = _sphere_sites(model)
    closest = []

    def watch(flow):
        centres = flow.sphere_centres(flow.q)
        sd, _ = box_distances(centres, centre[None], half[None], np.eye(3)[None])
        closest.append(np.min(sd[:, 0] - radii))

    _run_to(rmp, goal, max_s=3.0, on_step=watch)
    print(
        f"box: closest approach {min(closest) * 1000:.1f} mm, "
        f"goal miss {np.linalg.norm(rmp.tip_position() - goal) * 1000:.1f} mm"
    )
    assert min(closest) >= rmp.config.clearance_m - CLEARANCE_TOL_M
    assert np.linalg.norm(rmp.tip_position() - goal) < 0.05


def test_unreachable_target_ends_still_at_the_closest_point_without_oscillation(rmp):
    target = np.array([1.2, 0.9, 0.1])  # 1.5 m from the base
    rmp.set_target(target)
    distances, along = [], []
    direction = None
    previous = rmp.tip_position()
    for _ in range(3000):
        rmp.step(DT_S)
        tip = rmp.tip_position()
        if direction is None:
            direction = (target - tip) / np.linalg.norm(target - tip)
        along.append((tip - previous) @ direction / DT_S)
        previous = tip
        distances.append(np.linalg.norm(target - tip))
        assert np.all(np.isfinite(rmp.q))
    distances = np.array(distances)
    # Non-increasing trend: every 100 ms window ends no farther than it began (1 mm slack).
    windows = distances[::100]
    assert np.all(np.diff(windows) <= 1e-3)
    assert np.linalg.norm(rmp.qd) < 0.02
    last = np.sign(np.array(along[-1000:]))
    assert np.count_nonzero(np.diff(last[np.abs(np.array(along[-1000:])) > 1e-4])) <= 4


@pytest.mark.parametrize(
    "name, q_offset",
    [
        ("wrist q5 ≈ 0", np.array([0.0, 0.0, 0.0, 0.0, 1.5708 - 1e-3, 0.0])),
        ("elbow straight", np.array([0.0, 0.0, -1.7912 + 1e-3, 0.0, 0.0, 0.0])),
    ],
)
def test_near_singularities_velocities_stay_bounded_and_finite(rmp, name, q_offset):
    q0 = HOME + q_offset
    rng = np.random.default_rng(5)
    limit = np.array(rmp.config.joint_speed_limit_rad_s)
    for target in rng.uniform(WORKSPACE_LOW_M, WORKSPACE_HIGH_M, size=(3, 3)):
        rmp.reset(q0)
        rmp.set_target(target)
        for _ in range(700):
            rmp.step(DT_S)
            qdd = rmp.accelerations(rmp.q, rmp.qd)
            assert np.all(np.isfinite(qdd))
            assert np.linalg.norm(qdd) <= rmp.config.max_acceleration_norm_rad_s2 + 1e-9
            assert np.all(np.abs(rmp.qd) <= limit)
    assert rmp.speed_clip_count == 0, f"{name}: the hard speed clip had to act"


def test_wrist_centre_over_the_base_axis_stays_bounded(rmp):
    """Arm straight up (shoulder −π/2, elbow 0): the wrist centre sits near the base axis."""
    q0 = np.array([0.0, -np.pi / 2, 1e-3, -np.pi / 2, 1e-3, 0.0])
    rmp.reset(q0)
    rmp.set_target((0.0, 0.0, 0.1))
    for _ in range(1500):
        rmp.step(DT_S)
        _assert_within_limits(rmp)
    assert rmp.speed_clip_count == 0


# ---- validation ------------------------------------------------------------------------------------------


def test_config_rejects_bad_values():
    with pytest.raises(ConfigError, match="clearance_m"):
        RmpFlowConfig(clearance_m=-0.01)
    with pytest.raises(ConfigError, match="target_accel_p_gain_m_s2"):
        RmpFlowConfig(target_accel_p_gain_m_s2=float("nan"))
    with pytest.raises(ConfigError, match="joint_velocity_cap_rad_s"):
        RmpFlowConfig(joint_velocity_cap_rad_s=(10.0,) * 6)


def test_obstacles_validate_shapes():
    with pytest.raises(ConfigError, match="sphere"):
        Obstacles(sphere_centres_m=[[0, 0, 0]], sphere_radii_m=[])
    with pytest.raises(ConfigError, match="box_rotations"):
        Obstacles(
            box_centres_m=[[0, 0, 0]], box_half_sizes_m=[[0.1, 0.1, 0.1]], box_rotations=[np.ones((3, 3))]
        )
    with pytest.raises(ConfigError, match="points_m"):
        Obstacles(points_m=[[0, 0]])
    assert Obstacles().points_m.shape == (0, 3)


def test_coincident_centres_and_inside_box_give_no_nan(rmp):
    centres = rmp.sphere_centres(HOME)
    rmp.set_obstacles(
        Obstacles(
            sphere_centres_m=centres[:2],
            sphere_radii_m=[0.01, 0.01],
            box_centres_m=[centres[-1]],
            box_half_sizes_m=[[0.05, 0.05, 0.05]],
            points_m=centres[3:5],
        )
    )
    qdd = rmp.accelerations(HOME, np.zeros(6))
    assert np.all(np.isfinite(qdd))
    for _ in range(100):
        assert np.all(np.isfinite(rmp.step(DT_S)))
