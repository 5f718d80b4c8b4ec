"""The protective layer on DT2's model: the fence's projection, the target filter, the command check."""

from __future__ import annotations

import dataclasses
import itertools
import math

import mujoco
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dualtwin.motion.safety import Fence, Rule, SafetyFilter
from dualtwin.motion.safety_config import ConvexPolytope, FenceBox, SafetyActions, SafetyConfig
from dualtwin.motion.safety_kernels import fence_excess
from dualtwin.spatial import quat_from_axis_angle, quat_to_matrix
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.twin import DigitalTwin

DT_S = 0.002
HOME = np.array(SceneConfig().home_joints_rad)
DOWN = np.array([0.0, 0.0, -1.0])
ZERO3 = np.zeros(3)
CUBE_NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=float)
PROPERTY = settings(deadline=None, max_examples=150, suppress_health_check=[HealthCheck.too_slow])

coords = st.floats(-0.6, 0.6, allow_nan=False)
points = st.tuples(coords, coords, coords).map(np.array)


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return DigitalTwin(SceneConfig()).model


def make_filter(model, **overrides) -> SafetyFilter:
    safety = SafetyFilter(SafetyConfig(**overrides), model, DT_S)
    safety.reset(safety.tip_position(HOME), safety.tip_axis(HOME), 0)
    return safety


def rotated_polytope(axis, angle: float, half_m: float, centre) -> ConvexPolytope:
    """A cube of half-size half_m about centre, turned by angle about axis: a polytope with tilted faces."""
    rot = quat_to_matrix(quat_from_axis_angle(axis, angle))
    normals = CUBE_NORMALS @ rot.T
    return ConvexPolytope(normals=normals.tolist(), offsets=(normals @ centre + half_m).tolist())


polytopes = st.builds(
    rotated_polytope,
    st.tuples(st.floats(0.1, 1), st.floats(-1, 1), st.floats(-1, 1)),
    st.floats(0.0, math.pi),
    st.floats(0.04, 0.12),
    st.tuples(st.floats(-0.05, 0.05), st.floats(-0.05, 0.05), st.floats(0.03, 0.1)).map(np.array),
)


# ---- kinematics -------------------------------------------------------------------------------------


def test_forward_kinematics_matches_mujoco_with_the_pen_at_rest(model):
    safety = SafetyFilter(SafetyConfig(), model, DT_S)
    data = mujoco.MjData(model)
    tip = model.site("pen_tip").id
    for q in np.random.default_rng(3).uniform(-3.0, 3.0, size=(50, 6)):
        data.qpos[:] = model.qpos0
        data.qpos[:6] = q
        mujoco.mj_kinematics(model, data)
        assert np.allclose(safety.tip_position(q), data.site_xpos[tip], atol=1e-12)
        assert np.allclose(safety.tip_axis(q), data.site_xmat[tip].reshape(3, 3)[:, 2], atol=1e-12)
        centres = safety.sphere_centres(q)
        for k, name in enumerate(safety.sphere_names):
            assert np.allclose(centres[k], data.site_xpos[model.site(name).id], atol=1e-12)


def test_the_default_fence_holds_the_home_pose(model):
    safety = SafetyFilter(SafetyConfig(), model, DT_S)
    safety.check_home(HOME)
    assert safety.condition_number(HOME) < SafetyConfig().singularity_lower_condition


def test_a_keep_out_box_over_the_wrist_at_home_is_refused(model):
    safety = SafetyFilter(SafetyConfig(), model, DT_S)
    wrist = safety.sphere_centres(HOME)[safety.sphere_names.index("collision_sphere_wrist_2_link_0")]
    box = FenceBox(lower_m=tuple(wrist + [0.03, -0.01, -0.01]), upper_m=tuple(wrist + [0.06, 0.01, 0.01]))
    blocked = SafetyFilter(SafetyConfig(keep_out=(box,)), model, DT_S)
    with pytest.raises(Exception, match=r"keep_out\[0\].*collision_sphere_wrist_2_link_0"):
        blocked.check_home(HOME)


# ---- the fence --------------------------------------------------------------------------------------


@PROPERTY
@given(points)
def test_projection_onto_the_box_is_the_clip_and_inside(p):
    fence = Fence(SafetyConfig())
    x = fence.project(p)
    assert np.array_equal(x, np.clip(p, fence.lower, fence.upper))
    assert fence.contains(x, 1e-9)
    assert np.array_equal(fence.project(x), x)
    assert np.allclose(fence.penetration(p), p - x)


@PROPERTY
@given(points, polytopes, st.lists(st.tuples(st.floats(0, 1), st.floats(0, 1), st.floats(0, 1)), max_size=20))
def test_projection_onto_box_and_polytope_is_inside_idempotent_and_nearest(p, polytope, samples):
    fence = Fence(SafetyConfig(polytopes=(polytope,)))
    x = fence.project(p)
    planes = np.column_stack([fence.normals, fence.offsets])
    assert fence_excess(x, planes) <= 0.0  # the safety property: inside by the filter's own test
    assert np.allclose(fence.project(x), x, atol=1e-9)
    # No point of the set is nearer to p (sampled inside the set by rejection from the box).
    for u in samples:
        s = fence.lower + np.array(u) * (fence.upper - fence.lower)
        if fence.contains(s):
            assert np.linalg.norm(p - s) >= np.linalg.norm(p - x) - 1e-7


def test_projection_onto_a_thin_tilted_polytope_is_the_nearest_point():
    # A far point and a thin tilted polytope (hypothesis's example): alternating projections stop 1 cm short.
    polytope = rotated_polytope((1.0, -1.0, 0.0), 1.0, 0.09375, np.array((0.0, -0.03125, 0.03125)))
    fence = Fence(SafetyConfig(polytopes=(polytope,)))
    p = np.array((-0.25, -0.5, 0.5))
    x = fence.project(p)
    s = fence.lower + np.array((0.375, 0.125, 0.625)) * (fence.upper - fence.lower)
    assert fence.contains(s) and fence.contains(x, 1e-9)
    assert np.linalg.norm(p - s) >= np.linalg.norm(p - x) - 1e-7


def _nearest_by_enumeration(p: np.ndarray, normals: np.ndarray, offsets: np.ndarray) -> float:
    """The distance from p to {x : N x ≤ d}, p outside: the nearest point is p's projection onto the
    planes of one, two or three of the faces (those active there), so try every such set."""
    best = math.inf
    for size in (1, 2, 3):
        for faces in itertools.combinations(range(len(normals)), size):
            a, b = normals[list(faces)], offsets[list(faces)]
            gram = a @ a.T
            if abs(np.linalg.det(gram)) < 1e-12:
                continue
            x = p - a.T @ np.linalg.solve(gram, a @ p - b)
            if np.all(normals @ x <= offsets + 1e-12):
                best = min(best, float(np.linalg.norm(x - p)))
    return best


def test_projection_is_the_nearest_point_of_every_face_edge_and_vertex_candidate():
    # Fences of one or two tilted polytopes, some of them thin slabs (where alternating projections
    # converge slowest), and points near and far: the projection is the exact nearest point.
    rng = np.random.default_rng(11)
    checked = 0
    for case in range(120):
        polys = []
        for _ in range(int(rng.integers(1, 3))):
            axis = rng.uniform(-1.0, 1.0, 3)
            axis[0] = abs(axis[0]) + 0.1
            centre = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), rng.uniform(0.05, 0.1)])
            normals = CUBE_NORMALS @ quat_to_matrix(quat_from_axis_angle(axis, rng.uniform(0.0, math.pi))).T
            half_m = np.full(6, rng.uniform(0.04, 0.12))
            half_m[4:] *= rng.choice([1.0, 0.1, 0.02])  # the faces of its z axis: a slab where < 1
            polys.append(
                ConvexPolytope(normals=normals.tolist(), offsets=(normals @ centre + half_m).tolist())
            )
        fence = Fence(SafetyConfig(polytopes=tuple(polys)))
        p = rng.uniform(-2.0, 2.0, 3) if case % 2 else rng.uniform(-0.6, 0.6, 3)
        x = fence.project(p)
        assert fence.convex_excess(x) <= 1e-15
        if fence.convex_excess(p) <= 0.0:
            assert np.array_equal(x, p)
            continue
        assert np.linalg.norm(x - p) == pytest.approx(
            _nearest_by_enumeration(p, fence.normals, fence.offsets), abs=1e-12
        )
        checked += 1
    assert checked >= 100  # most points lie outside such small fences


@PROPERTY
@given(points)
def test_projection_leaves_the_keep_out_box_and_stays_in_the_fence(p):
    box = FenceBox(lower_m=(-0.03, -0.03, -0.01), upper_m=(0.03, 0.02, 0.04))
    fence = Fence(SafetyConfig(keep_out=(box,)))
    x = fence.project(p)
    assert fence.contains(x, 1e-9)
    assert np.allclose(fence.project(x), x)


def test_the_nearest_way_out_of_overlapping_keep_out_boxes_may_cross_the_other_box():
    # A wall (b) across the +x face of a block (a): out through a's +x face lands in b, and b's far face
    # (25 mm away) is nearer than a's side faces (50 mm), the first way out a search of a's faces finds.
    a = FenceBox(lower_m=(-0.05, -0.05, 0.0), upper_m=(0.05, 0.05, 0.12))
    b = FenceBox(lower_m=(0.04, -0.2, 0.0), upper_m=(0.06, 0.2, 0.12))
    fence = Fence(SafetyConfig(keep_out=(a, b)))
    assert np.allclose(fence.project([0.035, 0.0, 0.06]), [0.06, 0.0, 0.06])


def test_a_point_in_a_keep_out_box_goes_to_its_nearest_face():
    box = FenceBox(lower_m=(-0.03, -0.03, -0.01), upper_m=(0.03, 0.02, 0.04))
    fence = Fence(SafetyConfig(keep_out=(box,)))
    assert np.allclose(fence.project([0.0, 0.015, 0.01]), [0.0, 0.02, 0.01])
    assert not fence.contains([0.0, 0.015, 0.01]) and fence.contains([0.0, 0.02, 0.01])
    assert np.allclose(fence.penetration([0.0, 0.015, 0.01]), [0.0, -0.005, 0.0])


# ---- the target filter ------------------------------------------------------------------------------


def run_stream(safety: SafetyFilter, positions, axes=None, forces=None, q_now=HOME, grippers=None):
    """Feed one requested pose per servo tick; return the SafeTargets."""
    out = []
    for k, p in enumerate(positions):
        axis = DOWN if axes is None else axes[k]
        force = ZERO3 if forces is None else forces[k]
        gripper = 0 if grippers is None else grippers[k]
        out.append(safety.filter_target(p, axis, ZERO3, gripper, force, q_now, (k + 1) * DT_S))
    return out


def test_a_10_m_s_jump_stream_becomes_an_approach_at_the_speed_limit(model):
    safety = make_filter(model)
    home_tip = safety.tip_position(HOME)
    # An adversary alternates between two points 10 cm apart, one frame each: 50 m/s pose-to-pose.
    goals = [home_tip + ([0.1, 0.0, 0.0] if k % 2 else [-0.1, 0.02, -0.05]) for k in range(400)]
    targets = run_stream(safety, goals)
    prev = home_tip
    for target in targets:
        assert not target.hold
        assert np.linalg.norm(target.position_m - prev) <= 0.25 * DT_S * (1 + 1e-9)
        assert np.linalg.norm(target.velocity_m_s) <= 0.25 * (1 + 1e-9)
        prev = target.position_m
    ramp = [safety.tip_position(HOME) + [v * 0.002 * k, 0.0, 0.0] for k, v in enumerate([10.0] * 100)]
    safety.reset(home_tip, DOWN, 0)
    targets = run_stream(safety, ramp)
    steps = np.linalg.norm(np.diff([home_tip] + [t.position_m for t in targets], axis=0), axis=1) / DT_S
    assert steps.max() <= 0.25 * (1 + 1e-9)
    assert steps[-1] == pytest.approx(0.25)  # it reached the limit by accelerating at ≤ 1.2 m/s²
    assert np.all(np.diff(steps) <= max(1.2 * DT_S, 0.05) + 1e-9)
    assert safety.counts.speed > 0 and safety.counts.accel > 0


def test_slow_motion_passes_unchanged(model):
    safety = make_filter(model)
    start = safety.tip_position(HOME)
    path = [start + [0.02 * DT_S * k, 0.01 * DT_S * k, 0.0] for k in range(1, 200)]
    targets = run_stream(safety, path)
    assert all(
        t.rules == Rule(0) and np.array_equal(t.position_m, p) for t, p in zip(targets, path, strict=True)
    )
    assert safety.counts.total == 0


@settings(deadline=None, max_examples=40, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(points, min_size=5, max_size=60), st.booleans())
def test_poses_outside_the_fence_never_give_a_target_outside(model, stream, with_polytope):
    poly = (rotated_polytope((0, 0, 1), 0.4, 0.09, np.array([0.0, 0.0, 0.08])),) if with_polytope else ()
    safety = make_filter(model, polytopes=poly)
    # Start at home, which the polytope holds too (tip at 10 cm above the sheet centre).
    for target in run_stream(safety, stream):
        assert safety.fence.contains(target.position_m, 1e-9)


def test_the_fence_clips_to_the_wall_and_zeroes_the_outward_velocity(model):
    safety = make_filter(model, tip_speed_m_s=100.0, tip_accel_m_s2=1e6)
    target = safety.filter_target([0.3, 0.0, 0.1], DOWN, [0.1, 0.05, 0.0], 0, ZERO3, HOME, DT_S)
    assert target.position_m[0] == pytest.approx(0.15) and Rule.FENCE in target.rules
    assert target.velocity_m_s[0] <= 0.0


def test_a_fence_on_hold_holds_at_the_last_safe_target(model):
    safety = make_filter(model, actions=SafetyActions(fence="hold"))
    start = safety.tip_position(HOME)
    target = safety.filter_target([0.3, 0.0, 0.1], DOWN, ZERO3, 0, ZERO3, HOME, DT_S)
    assert target.hold and np.array_equal(target.position_m, start) and Rule.FENCE in target.rules
    assert safety.counts.holds == 1 and safety.counts.fence == 1


def test_a_target_in_a_keep_out_box_holds(model):
    box = FenceBox(lower_m=(0.05, -0.02, 0.0), upper_m=(0.09, 0.02, 0.12))
    safety = make_filter(model, keep_out=(box,))
    target = safety.filter_target([0.07, 0.0, 0.05], DOWN, ZERO3, 0, ZERO3, HOME, DT_S)
    assert target.hold and Rule.KEEP_OUT in target.rules
    # Creeping towards it, the filtered target stops before the box.
    creep = [safety.tip_position(HOME) + [0.001 * k, 0.0, 0.0] for k in range(1, 120)]
    targets = run_stream(safety, creep)
    assert all(not safety.fence.in_keep_out(t.position_m) >= 0 for t in targets)
    assert any(t.hold for t in targets)


def test_the_tilt_cone_turns_the_axis_onto_the_cone(model):
    safety = make_filter(model)
    tilt = math.radians(60.0)
    tilted = np.array([math.sin(tilt), 0.0, -math.cos(tilt)])
    start = safety.tip_position(HOME)
    targets = run_stream(safety, [start] * 500, axes=[tilted] * 500)
    for t in targets:
        assert math.degrees(math.acos(-t.axis[2])) <= 30.0 + 1e-9
        assert abs(t.axis[1]) < 1e-4 and t.axis[0] >= 0.0  # in the plane of the tilt (home is ~1e-4 off down)
    assert math.degrees(math.acos(-targets[-1].axis[2])) == pytest.approx(30.0)
    turns = [math.acos(np.clip(a.axis @ b.axis, -1, 1)) for a, b in zip(targets, targets[1:], strict=False)]
    assert max(turns) <= 1.05 * DT_S * (1 + 1e-6)  # the turn rate limit
    assert Rule.TILT in targets[0].rules and Rule.ANGULAR_SPEED in targets[0].rules


def test_over_the_force_limit_the_target_goes_no_deeper_than_the_tip(model):
    safety = make_filter(model)
    tip = safety.tip_position(HOME)
    deeper = [tip - [0.0, 0.0, 0.0002 * k] for k in range(1, 50)]
    pushing = [np.array([0.0, 0.0, 6.0])] * len(deeper)  # the sheet pushes the pen up with 6 N
    targets = run_stream(safety, deeper, forces=pushing)
    assert all(t.position_m[2] >= tip[2] - 1e-12 for t in targets)
    assert all(Rule.FORCE in t.rules for t in targets)
    sideways = safety.filter_target(tip + [0.0003, 0.0, -0.001], DOWN, ZERO3, 0, pushing[0], HOME, 60 * DT_S)
    assert sideways.position_m[0] > tip[0] and sideways.position_m[2] == pytest.approx(tip[2])
    # Under the limit it presses on.
    light = make_filter(model)
    targets = run_stream(light, deeper, forces=[np.array([0.0, 0.0, 4.0])] * len(deeper))
    assert targets[-1].position_m[2] < tip[2] - 0.005 and light.counts.force == 0


def test_the_gripper_command_is_rate_limited(model):
    safety = make_filter(model)
    start = safety.tip_position(HOME)
    targets = run_stream(safety, [start] * 400, grippers=[255] * 400)
    values = [0] + [t.gripper for t in targets]
    assert max(np.diff(values)) <= 1  # 450 units/s at 500 Hz: under one unit a tick
    assert values[-1] == 255 and targets[0].rules == Rule.GRIPPER
    assert targets[int(255 / 450 / DT_S) - 5].gripper < 255


def test_a_non_finite_request_holds(model):
    safety = make_filter(model)
    target = safety.filter_target([math.nan, 0, 0], DOWN, ZERO3, 0, ZERO3, HOME, DT_S)
    assert target.hold and target.rules == Rule.NON_FINITE


def test_finite_inputs_whose_sum_overflows_hold_as_non_finite(model):
    """The check is the inputs' sum: huge finite numbers that overflow it hold too, as NaN does."""
    safety = make_filter(model)
    for request, force in (([1e308, 1e308, 0.0], ZERO3), ([0.3, 0.0, 0.1], [1e308, 1e308, 1e308])):
        target = safety.filter_target(request, DOWN, ZERO3, 0, force, HOME, DT_S)
        assert target.hold and target.rules == Rule.NON_FINITE
    # Large but summable: no hold for finiteness (the fence clips the position).
    target = safety.filter_target([1e300, 0.0, 0.1], DOWN, ZERO3, 0, ZERO3, HOME, DT_S)
    assert Rule.NON_FINITE not in target.rules


def wrist_singular_joints(safety: SafetyFilter, condition: float) -> np.ndarray:
    """Home with wrist 2 turned towards 0 (wrists 1 and 3 aligned) to the given condition number."""
    low, high = 1e-4, abs(HOME[4])
    for _ in range(60):
        mid = 0.5 * (low + high)
        q = HOME.copy()
        q[4] = -mid
        if safety.condition_number(q) > condition:
            low = mid
        else:
            high = mid
    q = HOME.copy()
    q[4] = -0.5 * (low + high)
    return q


def test_near_the_wrist_singularity_the_speed_goes_down_and_stops(model):
    safety = make_filter(model)
    for condition, factor in ((10.0, 1.0), (23.5, 0.75), (200.0, 0.0)):
        q = wrist_singular_joints(safety, condition)
        assert safety.condition_number(q) == pytest.approx(condition, rel=1e-3)
        tip = safety.tip_position(q)
        safety.reset(tip, safety.tip_axis(q), 0)
        moved = []
        for direction in np.eye(3):
            safety.reset(tip, safety.tip_axis(q), 0, now_s=0.0)
            for k in range(1, 120):  # long enough to reach the (scaled) speed limit
                target = safety.filter_target(
                    tip + 0.05 * direction, safety.tip_axis(q), ZERO3, 0, ZERO3, q, k * DT_S
                )
            moved.append(np.linalg.norm(target.velocity_m_s))
        if factor == 1.0:
            assert max(moved) == pytest.approx(0.25)
        else:
            # Approaching, MoveIt's ramp gives (30 − c)/13; leaving, the stop moves out to 43: (43 − c)/26.
            assert max(moved) <= 0.25 * factor * (1 + 1e-9)
            assert max(moved) < 0.25
            assert Rule.SINGULARITY in target.rules
    assert safety.last_condition > 100


# ---- the command check ------------------------------------------------------------------------------


def test_check_command_passes_a_normal_step(model):
    safety = make_filter(model)
    q_new = HOME + 1e-5
    assert np.array_equal(safety.check_command(HOME, q_new, DT_S), q_new)
    assert safety.counts.total == 0 and safety.last_rules == Rule(0)


def test_check_command_clips_a_joint_speed_violation(model):
    safety = make_filter(model, joint_accel_limit_rad_s2=(1e6,) * 6)
    step = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.1])  # wrist 3 turns the pen about its own axis: 50 rad/s
    q = safety.check_command(HOME, HOME + step, DT_S)
    assert q is not None
    assert q[5] - HOME[5] == pytest.approx(2 * math.pi * DT_S)
    assert np.array_equal(q[:5], HOME[:5])
    assert Rule.JOINT_VELOCITY in safety.last_rules and safety.command_counts.joint_velocity == 1


def test_check_command_clips_a_joint_acceleration_from_rest(model):
    safety = make_filter(model)
    step = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.004])  # 2 rad/s at once
    q = safety.check_command(HOME, HOME + step, DT_S)
    assert q[5] - HOME[5] == pytest.approx(60.0 * DT_S * DT_S)
    q2 = safety.check_command(q, q + step, DT_S)  # continuing: the velocity grows by 60 rad/s² · dt
    assert (q2[5] - q[5]) / DT_S == pytest.approx(2 * 60.0 * DT_S)
    assert safety.command_counts.joint_accel == 2


def test_check_command_holds_on_a_joint_limit_or_nan(model):
    safety = make_filter(model)
    q_prev = HOME.copy()
    q_prev[2] = math.pi - 0.1 - 1e-4  # the elbow just inside its limit less the margin
    q_new = q_prev.copy()
    q_new[2] += 2e-4
    assert safety.check_command(q_prev, q_new, DT_S) is None
    assert safety.counts.joint_position == 1 and safety.counts.holds == 1
    back = q_prev.copy()
    back[2] -= 1e-5
    assert safety.check_command(q_new, back, DT_S) is not None  # moving back in is allowed
    assert safety.check_command(HOME, HOME + [math.nan, 0, 0, 0, 0, 0], DT_S) is None
    assert Rule.NON_FINITE in safety.last_rules and safety.counts.non_finite == 1


def test_check_command_keeps_the_tip_speed_under_the_limit(model):
    safety = make_filter(model, joint_accel_limit_rad_s2=(1e6,) * 6)
    q_new = HOME + np.array([0.005, 0.0, 0.0, 0.0, 0.0, 0.0])  # the base turns: the tip moves ~1.5 mm
    q = safety.check_command(HOME, q_new, DT_S)
    moved = np.linalg.norm(safety.tip_position(q) - safety.tip_position(HOME))
    assert moved == pytest.approx(0.25 * DT_S, rel=1e-6)
    assert Rule.SPEED in safety.last_rules


def test_check_command_keeps_the_tip_in_the_fence_plus_a_millimetre(model):
    loose = dict(joint_accel_limit_rad_s2=(1e6,) * 6, tip_speed_m_s=100.0)
    tight = SafetyConfig().with_geofence(FenceBox(lower_m=(-0.15, -0.11, 0.0), upper_m=(0.15, 0.11, 0.1005)))
    safety = SafetyFilter(dataclasses.replace(tight, **loose), model, DT_S)
    q_new = HOME.copy()
    q_new[1] -= 0.02  # the shoulder lifts the tip ~5 mm
    assert safety.tip_position(q_new)[2] > 0.1005 + 0.001
    q = safety.check_command(HOME, q_new, DT_S)
    assert safety.tip_position(q)[2] <= 0.1005 + 0.001 + 1e-12
    assert safety.tip_position(q)[2] > 0.1005 + 0.001 - 1e-5  # the largest safe fraction of the step
    assert Rule.FENCE in safety.last_rules
    holding = SafetyFilter(
        dataclasses.replace(tight, actions=SafetyActions(fence="hold"), **loose), model, DT_S
    )
    assert holding.check_command(HOME, q_new, DT_S) is None


def test_check_command_holds_when_a_collision_sphere_enters_a_keep_out_box(model):
    probe = SafetyFilter(SafetyConfig(), model, DT_S)
    q_new = HOME.copy()
    q_new[0] += 0.006  # the base turns the whole arm: the wrist moves ~1.8 mm
    k = probe.sphere_names.index("collision_sphere_wrist_2_link_0")
    before, after = probe.sphere_centres(HOME)[k], probe.sphere_centres(q_new)[k]
    r = probe.sphere_radii_m[k]
    # A small box just beyond the sphere at home, in the way of its motion.
    direction = (after - before) / np.linalg.norm(after - before)
    centre = before + direction * (r + 0.001)
    box = FenceBox(lower_m=tuple(centre - 0.0003), upper_m=tuple(centre + 0.0003))
    assert box.sphere_overlaps(after, r) and not box.sphere_overlaps(before, r)
    safety = SafetyFilter(
        SafetyConfig(keep_out=(box,), joint_accel_limit_rad_s2=(1e6,) * 6, tip_speed_m_s=100.0), model, DT_S
    )
    safety.check_home(HOME)
    assert safety.check_command(HOME, q_new, DT_S) is None
    assert Rule.KEEP_OUT in safety.last_rules and safety.counts.keep_out == 1


def test_counts_add_up_and_serialise(model):
    safety = make_filter(model)
    safety.filter_target([0.3, 0.0, 0.1], DOWN, ZERO3, 255, ZERO3, HOME, DT_S)
    report = safety.counts.to_json()
    assert report["fence"] == 1 and report["gripper"] == 1 and report["total"] == safety.counts.total >= 3


def test_the_condition_number_matches_numpy_s_singular_values(model):
    safety = SafetyFilter(SafetyConfig(), model, DT_S)
    data = mujoco.MjData(model)
    tip = model.site("pen_tip").id
    weights = np.array([1.0, 1.0, 1.0, 0.2, 0.2, 0.2])[:, None]
    for q in np.random.default_rng(4).uniform(-3.0, 3.0, size=(40, 6)):
        data.qpos[:] = model.qpos0
        data.qpos[:6] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        jac_p, jac_r = np.zeros((3, model.nv)), np.zeros((3, model.nv))
        mujoco.mj_jacSite(model, data, jac_p, jac_r, tip)
        singular = np.linalg.svd(weights * np.vstack([jac_p, jac_r])[:, :6], compute_uv=False)
        assert safety.condition_number(q) == pytest.approx(singular[0] / singular[-1], rel=1e-6)


@PROPERTY
@given(st.lists(st.floats(-10, 10), min_size=36, max_size=36))
def test_the_jacobi_eigensolver_matches_numpy(values):
    from dualtwin.motion.safety_kernels import _symmetric_eigen

    a = np.array(values).reshape(6, 6)
    a = a + a.T
    eigenvalues, eigenvectors = np.empty(6), np.empty((6, 6))
    _symmetric_eigen(a.copy(), eigenvalues, eigenvectors)
    assert np.allclose(eigenvalues, np.linalg.eigvalsh(a), atol=1e-9)
    assert np.allclose(a @ eigenvectors, eigenvectors * eigenvalues, atol=1e-8)


def test_after_a_gap_or_a_hold_the_target_moves_on_by_one_bounded_step(model):
    safety = make_filter(model)
    tip = safety.tip_position(HOME)
    safety.reset(tip, DOWN, 0, now_s=0.0)
    far = tip + [0.05, 0.0, 0.0]
    after_gap = safety.filter_target(far, DOWN, ZERO3, 0, ZERO3, HOME, 0.09)  # 90 ms without a pose
    assert np.linalg.norm(after_gap.position_m - tip) <= 0.05 * 0.01 + 1e-12  # free speed × 10 ms at most
    held = safety.filter_target([0.3, 0.0, 0.1], DOWN, ZERO3, 0, ZERO3, HOME, 1.0)
    assert not held.hold  # the fence clips by default; make it hold:
    holding = make_filter(model, actions=SafetyActions(fence="hold"))
    holding.reset(tip, DOWN, 0, now_s=0.0)
    assert holding.filter_target([0.3, 0.0, 0.1], DOWN, ZERO3, 0, ZERO3, HOME, 1.0).hold
    resumed = holding.filter_target(far, DOWN, ZERO3, 0, ZERO3, HOME, 1.0 + DT_S)
    assert np.linalg.norm(resumed.position_m - tip) <= 0.05 * DT_S + 1e-12  # from rest, one tick's worth
