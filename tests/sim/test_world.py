"""PhysicalWorld: its variant applied to the model, its encoders, its ground truth (tip, marks, objects,
the tip record and its time stamps), and a mirror posed from published state."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest

from dualtwin.errors import ConfigError
from dualtwin.robot.simulated import SimulatedUR3
from dualtwin.runtime.clock import SimulatedClock
from dualtwin.sim import UR3_ENCODER_RESOLUTION_RAD, PhysicalVariant, PhysicalWorld, nominal_base_pose
from dualtwin.sim.world import _pair_contacts
from dualtwin.spatial import Pose, matrix_to_quat, quat_from_euler_xyz, quat_multiply, rotation_angle_between
from dualtwin.twin.scene import build_scene
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.scene_objects import SceneObject
from dualtwin.twin.ur3 import LINK_NAMES

SERVO_DT_S = 0.002
SHEET_TOP_Z_M = 0.0002
PRESS_DEPTH_M = 0.0003
BOX = SceneObject(shape="box", size_m=(0.04, 0.04, 0.04), pos_m=(0.05, -0.08, 0.02), euler_deg=(0, 0, 30))
TOOL = SceneObject(shape="cylinder", size_m=(0.03, 0.06), pos_m=(-0.08, 0.1, 0.03), known=True, name="tool")


@pytest.fixture(scope="module")
def nominal_model() -> mujoco.MjModel:
    """The twins' model: nominal masses, no friction, no base offset."""
    return build_scene(SceneConfig())


def _nominal_tool_tip(model: mujoco.MjModel, q: np.ndarray) -> Pose:
    data = mujoco.MjData(model)
    data.qpos[:6] = q
    mujoco.mj_kinematics(model, data)
    site = model.site("pen_tip").id
    return Pose(data.site_xpos[site].copy(), matrix_to_quat(data.site_xmat[site].reshape(3, 3)))


def _ik_pen_tip(model: mujoco.MjModel, q0: np.ndarray, target_m: np.ndarray) -> np.ndarray:
    """Return joints that put the nominal pen tip at target_m with the orientation it has at q0."""
    data = mujoco.MjData(model)
    site = model.site("pen_tip").id
    data.qpos[:6] = q0
    mujoco.mj_kinematics(model, data)
    r_goal = data.site_xmat[site].reshape(3, 3).copy()
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    q = q0.copy()
    for _ in range(100):
        data.qpos[:6] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        r = data.site_xmat[site].reshape(3, 3)
        rot_err = 0.5 * sum(np.cross(r[:, i], r_goal[:, i]) for i in range(3))
        err = np.concatenate([target_m - data.site_xpos[site], rot_err])
        if np.linalg.norm(err) < 1e-10:
            break
        mujoco.mj_jacSite(model, data, jacp, jacr, site)
        jac = np.vstack([jacp[:, :6], jacr[:, :6]])
        q += np.linalg.solve(jac.T @ jac + 1e-8 * np.eye(6), jac.T @ err)
    return q


# --- the variant, applied ---------------------------------------------------------------------------


def test_link_masses_differ_within_spread_and_are_seeded(nominal_model):
    def link_masses(world: PhysicalWorld) -> np.ndarray:
        return np.array([world.model.body(name).mass[0] for name in LINK_NAMES])

    nominal = np.array([nominal_model.body(name).mass[0] for name in LINK_NAMES])
    masses = link_masses(PhysicalWorld(variant=PhysicalVariant(seed=7)))
    ratio = masses / nominal
    assert np.all((ratio >= 0.9) & (ratio <= 1.1)), ratio
    assert np.max(np.abs(ratio - 1.0)) > 0.01, "masses should differ from the twin's"
    np.testing.assert_array_equal(masses, link_masses(PhysicalWorld(variant=PhysicalVariant(seed=7))))
    assert not np.allclose(masses, link_masses(PhysicalWorld(variant=PhysicalVariant(seed=8))))
    # A seed given to the world replaces the variant's, and is what the world's variant says.
    seeded = PhysicalWorld(variant=PhysicalVariant(seed=8, mass_spread=0.2), seed=7)
    assert seeded.variant == PhysicalVariant(seed=7, mass_spread=0.2)
    np.testing.assert_array_equal(seeded.ground_truth.link_mass_kg, seeded.variant.link_mass_kg())


def test_friction_is_present_and_gravity_compensation_uses_nominal_masses(nominal_model):
    world = PhysicalWorld()
    assert np.all(world.model.dof_frictionloss[:6] > 0)
    assert np.all(nominal_model.dof_frictionloss[:6] == 0)
    np.testing.assert_array_equal(world.model.dof_frictionloss[:6], PhysicalVariant().joint_friction_nm)
    # The controller's compensation is the twin's (nominal) gravity torque, not the true one.
    nominal_data = mujoco.MjData(nominal_model)
    nominal_data.qpos[:6] = world.data.qpos[:6]
    mujoco.mj_forward(nominal_model, nominal_data)
    mujoco.mj_forward(world.model, world.data)
    np.testing.assert_allclose(world.data.qfrc_gravcomp[:6], nominal_data.qfrc_gravcomp[:6], atol=1e-9)


def test_the_drives_follow_their_setpoint_with_the_variants_first_order_lag():
    lag_s = 0.004
    world = PhysicalWorld(variant=PhysicalVariant(actuator_lag_s=lag_s))
    start = world.data.qpos[:6].copy()
    step = start + 0.01
    world.advance(0.005, lambda: step)  # five physics steps towards a setpoint 0.01 rad away
    expected = step - 0.01 * math.exp(-0.005 / lag_s)  # exactly discretised: (1 − blend)⁵ = e^(−5 ms/τ)
    np.testing.assert_allclose(world.data.ctrl[:6], expected, rtol=0, atol=1e-15)


def test_zero_base_offset_leaves_tool_tip_at_nominal(nominal_model):
    world = PhysicalWorld()
    truth = world.ground_truth.tool_tip_pose()
    nominal = _nominal_tool_tip(nominal_model, np.array(world.scene.home_joints_rad))
    np.testing.assert_allclose(truth.position, nominal.position, atol=1e-12)
    assert rotation_angle_between(truth.quaternion, nominal.quaternion) < 1e-9


def test_base_offset_in_the_table_frame_moves_the_true_base_and_tool_tip(nominal_model):
    offset_m, turn_deg = (0.01, -0.02, 0.005), (0.5, -0.3, 1.0)
    scene = SceneConfig()
    world = PhysicalWorld(scene, PhysicalVariant(base_offset_m=offset_m, base_offset_deg=turn_deg))
    truth = world.ground_truth.tool_tip_pose()
    true_base = world.ground_truth.base_pose()
    nominal_base = nominal_base_pose(scene)
    # Table frame: shifted by the offset, turned about the table's axes through the nominal base origin.
    turn = quat_from_euler_xyz(np.radians(turn_deg))
    np.testing.assert_allclose(true_base.position, nominal_base.position + offset_m, atol=1e-12)
    expected_rotation = quat_multiply(turn, nominal_base.quaternion)
    assert rotation_angle_between(true_base.quaternion, expected_rotation) < 1e-9
    expected_base = Pose(nominal_base.position + offset_m, expected_rotation)
    nominal_tip = _nominal_tool_tip(nominal_model, np.array(scene.home_joints_rad))
    expected_tip = expected_base.compose(nominal_base.inverse().compose(nominal_tip))
    np.testing.assert_allclose(truth.position, expected_tip.position, atol=1e-9)
    assert rotation_angle_between(truth.quaternion, expected_tip.quaternion) < 1e-9
    assert np.linalg.norm(truth.position - nominal_tip.position) > 0.01


def test_a_3_mm_and_0_3_degree_offset_moves_the_tip_by_the_rigid_transform_it_is(nominal_model):
    # Pure x shift: the tip moves by exactly the shift; a yaw about the base moves it on a circle.
    scene = SceneConfig()
    home = np.array(scene.home_joints_rad)
    nominal_tip = _nominal_tool_tip(nominal_model, home).position
    shifted = PhysicalWorld(scene, PhysicalVariant(base_offset_m=(0.003, 0.0, 0.0)))
    np.testing.assert_allclose(
        shifted.ground_truth.tool_tip_pose().position, nominal_tip + [0.003, 0.0, 0.0], atol=1e-12
    )
    turned = PhysicalWorld(scene, PhysicalVariant(base_offset_deg=(0.0, 0.0, 0.3)))
    lever = np.linalg.norm((nominal_tip - nominal_base_pose(scene).position)[:2])
    moved = np.linalg.norm(turned.ground_truth.tool_tip_pose().position - nominal_tip)
    assert moved == pytest.approx(2 * lever * math.sin(math.radians(0.3) / 2), rel=1e-9)


# --- encoders ---------------------------------------------------------------------------------------


def test_encoder_quantisation_is_on_by_default_at_the_ur3_resolution():
    assert PhysicalVariant().encoder_resolution_rad == UR3_ENCODER_RESOLUTION_RAD == 2 * math.pi / 2**18


@pytest.mark.parametrize("resolution", [UR3_ENCODER_RESOLUTION_RAD, 0.001])
def test_the_encoders_read_the_nearest_count_exactly(resolution):
    world = PhysicalWorld(variant=PhysicalVariant(encoder_resolution_rad=resolution))
    counts = np.array([1000.4, -2000.6, 3000.0, -4000.49, 5000.51, 123.2])
    qpos = world.data.qpos.copy()
    qpos[:6] = counts * resolution
    world.follow_state(qpos, 0.0)
    read = world.encoder_positions_rad()
    np.testing.assert_array_equal(read, np.round(counts) * resolution)
    assert np.all(np.abs(read - qpos[:6]) <= resolution / 2)
    with SimulatedUR3(world=world) as robot:
        np.testing.assert_array_equal(robot.read_joints().position_rad, np.round(counts) * resolution)


def test_zero_resolution_reads_the_joints_exactly():
    world = PhysicalWorld(variant=PhysicalVariant(encoder_resolution_rad=0.0))
    world.advance(0.01)
    np.testing.assert_array_equal(world.encoder_positions_rad(), world.data.qpos[:6])


# --- ground truth -----------------------------------------------------------------------------------


def test_the_scene_objects_are_in_the_world_with_their_true_poses():
    world = PhysicalWorld(SceneConfig(objects=(BOX, TOOL)))
    assert [o.name for o in world.objects] == ["scene_object_0", "tool"]
    assert [o.known for o in world.objects] == [False, True]
    assert world.objects[0].spec is BOX
    box = world.objects[0]
    np.testing.assert_allclose(world.model.geom_size[box.geom_id], [0.02, 0.02, 0.02])
    poses = world.ground_truth.object_poses()
    np.testing.assert_allclose(poses["scene_object_0"].position, BOX.pos_m, atol=1e-12)
    assert (
        rotation_angle_between(
            poses["scene_object_0"].quaternion, quat_from_euler_xyz(np.radians([0, 0, 30]))
        )
        < 1e-9
    )
    np.testing.assert_allclose(poses["tool"].position, TOOL.pos_m, atol=1e-12)


def test_free_space_motion_records_no_marks():
    with SimulatedUR3() as robot:
        home = np.array(robot.world.scene.home_joints_rad)
        for k in range(500):
            wave = 0.1 * math.sin(2 * math.pi * k * SERVO_DT_S) * np.array([1, 0.3, -0.3, 0.5, 1, 1])
            robot.servo(home + wave, SERVO_DT_S)
        assert len(robot.world.ground_truth.marks().time_s) == 0


def test_pressing_pen_on_sheet_records_marks(nominal_model):
    world = PhysicalWorld()
    truth = world.ground_truth
    with SimulatedUR3(world=world) as robot:
        home = np.array(world.scene.home_joints_rad)
        start = truth.tool_tip_pose().position
        # Aim below the sheet's surface: the position servos press the tip onto the paper (5–30 N).
        depth = SHEET_TOP_Z_M - PRESS_DEPTH_M
        press = _ik_pen_tip(nominal_model, home, np.array([start[0], start[1], depth]))
        robot.servo(press, 1.0)
        assert len(truth.marks().time_s) > 0
        truth.clear_marks()
        assert len(truth.marks().time_s) == 0
        # Draw a 3 cm line along x while pressing.
        along = [
            _ik_pen_tip(nominal_model, press, np.array([start[0] + dx, start[1], depth]))
            for dx in np.linspace(0.0, 0.03, 7)
        ]
        targets = np.concatenate([np.linspace(a, b, 100) for a, b in zip(along[:-1], along[1:], strict=True)])
        t_begin = robot.time_s
        for target in targets:
            robot.servo(target, SERVO_DT_S)
        robot.servo(targets[-1], 0.3)
    marks = truth.marks()
    assert len(marks.time_s) > 100
    assert np.all(np.diff(marks.time_s) >= 0) and marks.time_s[0] >= t_begin
    assert np.all(marks.normal_force_n > world.variant.mark_force_threshold_n)
    assert np.all(np.abs(marks.position_m[:, 2] - SHEET_TOP_Z_M) < 0.002)
    assert np.all(np.abs(marks.position_m[:, 1] - start[1]) < 0.003)
    drawn_x = marks.position_m[:, 0] - start[0]
    assert drawn_x.min() < 0.003 and drawn_x.max() > 0.027, "the marks should cover the drawn line"


def test_the_world_records_its_true_tip_at_each_servo_tick_on_the_wall_clock_it_is_given():
    clock = SimulatedClock(start_s=5.0)
    world = PhysicalWorld(wall_time=clock.wall_time)
    truth = world.ground_truth
    with SimulatedUR3(world=world) as robot:
        home = np.array(world.scene.home_joints_rad)
        tips, walls = [], []
        for k in range(20):
            clock.advance(SERVO_DT_S)
            robot.servo(home + 0.002 * k, SERVO_DT_S)
            tips.append(truth.tool_tip_pose().position)
            walls.append(clock.wall_time())
    record = truth.tip_record()
    np.testing.assert_allclose(record.time_s, SERVO_DT_S * np.arange(1, 21), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(record.wall_time_s, walls)  # the end of each tick: nothing behind
    np.testing.assert_array_equal(record.position_m, np.array(tips))
    truth.clear_tip_record()
    assert len(truth.tip_record().time_s) == 0


def test_records_of_one_long_advance_are_stamped_when_the_world_was_in_that_state():
    # A servo loop that missed ticks catches up in one call: the earlier records are stamped earlier.
    world = PhysicalWorld(wall_time=lambda: 1000.0)
    world.reserve_tip_record(0.01)
    world.advance(0.010)
    record = world.ground_truth.tip_record()
    np.testing.assert_allclose(record.time_s, [0.002, 0.004, 0.006, 0.008, 0.010], rtol=0, atol=1e-12)
    behind = np.array([4, 3, 2, 1, 0]) * 2 * world.timestep_s
    np.testing.assert_array_equal(record.wall_time_s, 1000.0 - behind)


def test_the_record_rate_must_divide_the_physics_rate():
    assert len(_advanced(PhysicalWorld(tip_record_hz=1000.0)).time_s) == 10
    assert len(_advanced(PhysicalWorld(tip_record_hz=125.0)).time_s) == 1
    with pytest.raises(ConfigError, match="tip_record_hz must be positive and divide the physics rate"):
        PhysicalWorld(tip_record_hz=300.0)


def _advanced(world: PhysicalWorld):
    world.advance(0.010)
    return world.ground_truth.tip_record()


# --- a mirror ---------------------------------------------------------------------------------------


def test_a_mirror_posed_from_published_state_is_in_the_same_state_without_stepping():
    scene = SceneConfig(objects=(BOX,))
    variant = PhysicalVariant(seed=4, base_offset_m=(0.003, 0.0, 0.0), base_offset_deg=(0.0, 0.0, 0.3))
    original, mirror = PhysicalWorld(scene, variant), PhysicalWorld(scene, variant)
    with SimulatedUR3(world=original) as robot:
        robot.servo(np.array(scene.home_joints_rad) + 0.1, 0.4)
    mirror.follow_state(original.data.qpos, original.time_s)
    assert mirror.time_s == original.time_s == pytest.approx(0.4)
    mujoco.mj_kinematics(original.model, original.data)
    mujoco.mj_camlight(original.model, original.data)
    np.testing.assert_array_equal(mirror.data.geom_xpos, original.data.geom_xpos)
    np.testing.assert_array_equal(mirror.data.cam_xpos, original.data.cam_xpos)
    assert len(mirror.ground_truth.tip_record().time_s) == 0  # posed, never stepped


def test_an_invalid_variant_or_advance_is_refused():
    with pytest.raises(ConfigError, match=r"PhysicalVariant.base_offset_m must be 3 numbers within ±0.1 m"):
        PhysicalVariant(base_offset_m=(0.5, 0.0, 0.0))
    with pytest.raises(ConfigError, match="PhysicalVariant.base_offset_deg must be 3 numbers within ±10°"):
        PhysicalVariant(base_offset_deg=(0.0, 0.0))
    for field, value, message in [
        ("mass_spread", 0.6, r"mass_spread must be in \[0, 0.5\)"),
        ("joint_friction_nm", (0.5, -0.1, 0, 0, 0, 0), r"joint_friction_nm must be 6 numbers in \[0, 10\]"),
        ("actuator_lag_s", -0.001, r"actuator_lag_s must be in \[0, 0.05\] s"),
        ("encoder_resolution_rad", -1e-5, r"encoder_resolution_rad must be in \[0, 0.01\] rad"),
        ("seed", -1, "seed must be a non-negative integer"),
    ]:
        with pytest.raises(ConfigError, match=message):
            dataclasses.replace(PhysicalVariant(), **{field: value})
    with pytest.raises(ConfigError, match="positive duration"):
        PhysicalWorld().advance(0.0)


def test_the_pen_sheet_contacts_are_found_in_order_either_way_round():
    geom1 = np.array([4, 7, 9, 7, 2, 9], dtype=np.int32)
    geom2 = np.array([7, 9, 7, 4, 9, 7], dtype=np.int32)
    out = np.zeros(len(geom1), dtype=np.int64)
    count = _pair_contacts(geom1, geom2, 7, 9, out)
    assert out[:count].tolist() == [1, 2, 5]
    assert _pair_contacts(geom1, geom2, 3, 9, out) == 0
    assert _pair_contacts(geom1[:0], geom2[:0], 7, 9, out) == 0


def test_the_encoders_read_numpys_rint_of_the_counts_to_the_bit():
    world = PhysicalWorld()
    resolution = world.variant.encoder_resolution_rad
    rng = np.random.default_rng(0)
    qpos = world.data.qpos.copy()
    for k in range(300):
        q = rng.uniform(-6.0, 6.0, 6)
        if k % 2:  # half-way between two counts, where rounding ties go to the even count
            q = (np.floor(q / resolution) + 0.5) * resolution
        qpos[:6] = q
        world.follow_state(qpos, 0.0)
        assert np.array_equal(world.encoder_positions_rad(), np.rint(q / resolution) * resolution)


def test_the_world_has_tool_slots_but_no_object_slots():
    world = PhysicalWorld(SceneConfig(objects=(BOX, TOOL)))
    names = [world.model.body(b).name for b in range(world.model.nbody)]
    assert not [n for n in names if n.startswith("slot_")]  # nothing adds objects to the cell at run time
    assert world.tools.capacity("forceps") == SceneConfig().object_slots.tools_per_kind
