"""DigitalTwin: commands, sensing at the pen tip, objects while running, sync, rendering."""

import math

import mujoco
import numpy as np
import pytest

from dualtwin.errors import ConfigError
from dualtwin.twin import twin as twin_module
from dualtwin.twin.gripper import PEN_STIFFNESS_N_PER_M
from dualtwin.twin.scene import SHEET_THICKNESS_M
from dualtwin.twin.twin import DigitalTwin


@pytest.fixture
def twin():
    with DigitalTwin() as t:
        yield t


def solve_pen_down_ik(twin: DigitalTwin, target: np.ndarray) -> np.ndarray:
    """Damped least squares on position and pen axis: an independent reference, not RMPflow."""
    m = twin.model
    data = mujoco.MjData(m)
    data.qpos[:6] = twin.joint_positions()  # the jaws and the pen's spring at rest
    site = m.site("pen_tip").id
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for _ in range(200):
        mujoco.mj_kinematics(m, data)
        mujoco.mj_comPos(m, data)
        mujoco.mj_jacSite(m, data, jp, jr, site)
        axis = data.site_xmat[site].reshape(3, 3)[:, 2]
        err = np.concatenate([target - data.site_xpos[site], np.cross(axis, [0, 0, -1])])
        jac = np.vstack([jp[:, :6], jr[:, :6]])
        data.qpos[:6] += jac.T @ np.linalg.solve(jac @ jac.T + 1e-6 * np.eye(6), err)
    return data.qpos[:6].copy()


def test_commanded_joints_are_reached(twin):
    q = twin.joint_positions() + np.array([0.1, -0.1, 0.1, 0.05, -0.05, 0.2])
    twin.command_joints(q)
    twin.step(1500)
    np.testing.assert_allclose(twin.joint_positions(), q, atol=2e-3)
    assert np.all(np.abs(twin.joint_velocities()) < 1e-2)


def test_contact_sensor_reads_zero_in_free_space(twin):
    twin.command_joints(solve_pen_down_ik(twin, np.array([0.03, 0.02, 0.05])))
    twin.step(1000)
    contact = twin.tool_tip_contact()
    assert not contact.in_contact
    assert contact.force_n == 0.0


def test_contact_sensor_reads_a_force_along_the_table_normal_when_the_pen_presses(twin):
    for depth in (0.002, 0.005):
        twin.command_joints(solve_pen_down_ik(twin, np.array([0.03, 0.02, -depth])))
        twin.step(1500)
        contact = twin.tool_tip_contact()
        assert contact.in_contact
        np.testing.assert_allclose(contact.normal, [0, 0, 1], atol=1e-6)
        # Mostly along +z: the table pushes the pen up; friction adds a little sideways.
        assert contact.force_vector_n[2] > 0.9 * contact.force_n
        # The held pen gives along its axis: the force is its spring's, for the depth below the paper.
        compression = depth + SHEET_THICKNESS_M
        assert contact.normal_force_n == pytest.approx(PEN_STIFFNESS_N_PER_M * compression, rel=0.15)
        # MuJoCo's own touch sensor at the tip agrees with the summed contacts.
        assert np.isclose(twin.data.sensor("pen_tip_touch").data[0], contact.normal_force_n, rtol=0.02)


def test_the_pen_contact_kernel_gives_what_mj_contact_force_does_to_the_bit(twin, monkeypatch):
    """tool_tip_contact reads an elliptic cone's forces in its kernel: the very sums that calling MuJoCo's
    mj_contactForce for each pen contact (its path for other cones) gives."""
    for depth in (0.002, 0.006):
        twin.command_joints(solve_pen_down_ik(twin, np.array([0.03, 0.02, -depth])))
        twin.step(700)
        kernel = twin.tool_tip_contact()
        with monkeypatch.context() as patch:
            patch.setattr(twin_module, "_ELLIPTIC", -1)  # as for a pyramidal cone: MuJoCo's function
            reference = twin.tool_tip_contact()
        assert kernel.in_contact and reference.in_contact
        assert np.array_equal(kernel.force_vector_n, reference.force_vector_n)
        assert np.array_equal(kernel.normal, reference.normal)


def test_the_rest_tip_is_where_the_kinematics_of_the_joints_alone_puts_it_while_the_pen_gives(twin):
    target = np.array([0.03, 0.02, -0.003])
    q = solve_pen_down_ik(twin, target)  # the pen at rest would reach 3 mm below the paper
    twin.command_joints(q)
    twin.step(1500)
    pressed = twin.tool_tip_pose().position
    rest = twin.tool_tip_rest_position()
    assert pressed[2] > 0.0 > rest[2]  # the pen gave: its tip stays on the paper
    data = mujoco.MjData(twin.model)
    data.qpos[:6] = twin.joint_positions()  # the joints alone, the pen's spring at rest
    mujoco.mj_kinematics(twin.model, data)
    np.testing.assert_allclose(rest, data.site_xpos[twin.model.site("pen_tip").id], atol=1e-12)
    out = np.zeros(3)
    assert twin.tool_tip_rest_position(out=out) is out and np.array_equal(out, rest)


def test_objects_are_added_moved_and_removed_without_recompiling(twin):
    model_before = twin.model
    twin.command_joints(solve_pen_down_ik(twin, np.array([0.05, 0.0, 0.02])))
    twin.step(800)
    box = twin.add_object("box", [0.04, 0.04, 0.04], [0.05, 0.0, 0.005])
    twin.step(50)
    # The box sits where the pen is: the tip now touches it and is pushed.
    assert twin.tool_tip_contact().in_contact
    twin.move_object(box, [0.3, 0.2, 0.02])
    twin.step(300)
    assert not twin.tool_tip_contact().in_contact
    twin.remove_object(box)
    assert twin.objects.placed == []
    assert twin.model is model_before
    handles = twin.set_obstacle_spheres(np.array([[0.1, 0.1, 0.05], [0.12, 0.1, 0.05]]), 0.01)
    assert len(handles) == 2 and len(twin.objects.placed) == 2
    twin.set_obstacle_spheres(np.zeros((0, 3)), 0.01)
    assert twin.objects.placed == []


def test_object_slots_run_out_with_a_clear_error(twin):
    for _ in range(twin.objects.capacity("capsule")):
        twin.add_object("capsule", [0.02, 0.05], [0.3, 0.0, 0.05])
    with pytest.raises(ValueError, match="no free capsule slot"):
        twin.add_object("capsule", [0.02, 0.05], [0.3, 0.0, 0.05])
    with pytest.raises(ValueError, match="diameter"):
        twin.add_object("sphere", [0.02, 0.05], [0.3, 0.0, 0.05])


def test_sync_joints_mirrors_a_measured_robot(twin):
    q = np.array([0.3, -1.2, 1.1, -1.4, -1.6, 0.5])
    twin.sync_joints(q, gripper=120)
    np.testing.assert_allclose(twin.joint_positions(), q)
    assert abs(twin.gripper_position() - 120) < 1e-6
    twin.step(200)  # the servos hold the mirrored pose
    np.testing.assert_allclose(twin.joint_positions(), q, atol=2e-3)
    with pytest.raises(ValueError, match="6 finite numbers"):
        twin.sync_joints(np.array([0.0, np.nan, 0, 0, 0, 0]))


def test_render_sizes_and_segmentation(twin):
    frame = twin.render("d415", segmentation=True)
    assert frame.rgb.shape == (480, 640, 3) and frame.rgb.dtype == np.uint8
    assert frame.depth.shape == (480, 640) and frame.depth.dtype == np.float32
    assert frame.segmentation.shape == (480, 640)
    assert np.isclose(frame.intrinsics.fx, 240 / np.tan(np.radians(20)))
    seen = set(np.unique(frame.segmentation))
    assert twin.model.geom("sheet").id in seen
    assert seen & set(twin.robot_geom_ids.tolist())
    overview = twin.render("overview", depth=False)
    assert overview.rgb.shape == (600, 800, 3) and overview.depth is None
    with pytest.raises(ValueError, match="unknown camera"):
        twin.render("nope")


def test_a_smaller_segmentation_render_agrees_with_the_full_one(twin):
    full = twin.render("d415", segmentation=True).segmentation
    for scale in (2, 4):
        small = twin.render("d415", rgb=False, depth=False, segmentation=True, segmentation_scale=scale)
        assert small.segmentation.shape == (480 // scale, 640 // scale)
        # Each small pixel covers scale×scale full ones: at its centre they show the same geom, bar edges.
        centres = full[scale // 2 :: scale, scale // 2 :: scale]
        assert (small.segmentation == centres).mean() > 0.97
    with pytest.raises(ValueError, match="segmentation_scale"):
        twin.render("d415", segmentation=True, segmentation_scale=3)


def test_unused_object_slots_are_not_drawn_and_a_placed_object_is(twin):
    from dualtwin.twin.scene import HIDDEN_GEOM_GROUP

    assert not twin.render_option.geomgroup[HIDDEN_GEOM_GROUP]  # no view draws the waiting slots
    handle = twin.add_object("box", [0.04, 0.04, 0.04], [0.05, 0.05, 0.02])
    try:
        assert twin.model.geom_group[handle.geom_id] != HIDDEN_GEOM_GROUP
        assert handle.geom_id in set(np.unique(twin.render("d415", segmentation=True).segmentation))
    finally:
        twin.remove_object(handle)
    assert twin.model.geom_group[handle.geom_id] == HIDDEN_GEOM_GROUP


ROUND_GEOMS = {
    int(g)
    for g in (mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER)
}


def test_depth_agrees_with_a_mujoco_ray_cast_to_1_mm(twin):
    frame = twin.render("d415")
    k = frame.intrinsics
    cam = twin.model.camera("d415").id
    origin = twin.data.cam_xpos[cam]
    rot = twin.data.cam_xmat[cam].reshape(3, 3)
    rng = np.random.default_rng(1)
    geom_id = np.zeros(1, np.int32)
    checked = 0
    for u, v in zip(rng.integers(0, 640, 300), rng.integers(0, 480, 300), strict=True):
        # MuJoCo cameras look along −z with y up; image rows grow downwards.
        ray_cam = np.array([(u - k.cx) / k.fx, -(v - k.cy) / k.fy, -1.0])
        direction = rot @ (ray_cam / np.linalg.norm(ray_cam))
        dist = mujoco.mj_ray(twin.model, twin.data, origin, direction, None, 1, -1, geom_id)
        if dist < 0:
            continue
        z_expected = dist / np.linalg.norm(ray_cam)
        # Skip pixels on depth edges, where a sub-pixel shift changes the depth by more than 1 mm.
        patch = frame.depth[max(v - 1, 0) : v + 2, max(u - 1, 0) : u + 2]
        if patch.max() - patch.min() > 0.004:
            continue
        # Round geoms are drawn as 16-sided prisms (twin.scene): a chord sits up to 2 % of the radius
        # inside the circle, more along a grazing ray, where mj_ray sees the true surface.
        tolerance = 1e-3
        if int(twin.model.geom_type[geom_id[0]]) in ROUND_GEOMS:
            tolerance += 0.05 * twin.model.geom_size[geom_id[0], 0]
        assert abs(frame.depth[v, u] - z_expected) < tolerance, (u, v, frame.depth[v, u], z_expected)
        checked += 1
    assert checked > 200


def test_depth_with_a_full_size_segmentation_comes_from_its_pass_and_equals_the_colour_passs(twin):
    both = twin.render("d415", segmentation=True)
    one_pass = twin.render("d415", rgb=False, segmentation=True)
    assert one_pass.rgb is None
    np.testing.assert_array_equal(one_pass.segmentation, both.segmentation)
    np.testing.assert_allclose(one_pass.depth, both.depth, atol=1e-6)


def test_joint_commands_set_the_same_servo_setpoints_from_arrays_and_lists_and_bad_ones_are_refused(twin):
    rng = np.random.default_rng(0)
    for _ in range(50):
        q, qd = twin.joint_positions() + rng.normal(0.0, 0.5, 6), rng.normal(0.0, 1.0, 6)
        for velocity in (None, qd):
            twin.command_joints(q, velocity)  # float arrays: the kernel's checks
            from_arrays = twin.data.ctrl.copy()
            twin.data.ctrl[:] = 0.0
            twin.command_joints(q.tolist(), None if velocity is None else velocity.tolist())  # numpy's
            assert np.array_equal(twin.data.ctrl, from_arrays)
    before = twin.data.ctrl.copy()
    for bad in (np.array([0.0, math.nan, 0, 0, 0, 0]), np.zeros(5), np.zeros(7)):
        with pytest.raises(ConfigError, match="joint targets"):
            twin.command_joints(bad)
    with pytest.raises(ConfigError, match="joint velocity targets"):
        twin.command_joints(np.zeros(6), np.array([0.0, 0, math.inf, 0, 0, 0]))
    assert np.array_equal(twin.data.ctrl, before)  # nothing set by a refused command


def test_the_robot_model_drops_the_slots_and_gives_the_twins_kinematics_to_the_bit():
    from dualtwin.spatial import Pose, quat_from_axis_angle
    from dualtwin.twin.scene import WorldVariant
    from dualtwin.twin.scene_config import RobotMountConfig, SceneConfig

    scene = SceneConfig(robot=RobotMountConfig(base_pos_m=(-0.28, 0.03, 0.01), base_yaw_deg=170.0))
    offset = Pose(np.array([0.002, -0.001, 0.0005]), quat_from_axis_angle([0, 0, 1], 0.004))
    with DigitalTwin(scene, variant=WorldVariant(base_offset=offset)) as full:
        lean = full.robot_model()
        names = [lean.body(b).name for b in range(lean.nbody)]
        assert lean.nmocap == 0 and not [n for n in names if n.startswith(("slot_", "tool_"))]
        assert full.model.nmocap > 0  # the twin keeps its slots
        site, sites = full.model.site("pen_tip").id, lean.site("pen_tip").id
        a, b = mujoco.MjData(full.model), mujoco.MjData(lean)
        jac = [np.zeros((3, full.model.nv)) for _ in range(4)]
        rng = np.random.default_rng(3)
        for _ in range(20):
            q = full.config.home_joints_rad + rng.uniform(-0.8, 0.8, 6)
            for model, data, (jp, jr) in ((full.model, a, jac[:2]), (lean, b, jac[2:])):
                data.qpos[:6] = q
                mujoco.mj_kinematics(model, data)
                mujoco.mj_comPos(model, data)
                mujoco.mj_jacSite(model, data, jp, jr, model.site("pen_tip").id)
            assert np.array_equal(a.site_xpos[site], b.site_xpos[sites])
            assert np.array_equal(a.site_xmat[site], b.site_xmat[sites])
            for name in names[1:]:
                assert np.array_equal(a.body(name).xpos, b.body(name).xpos), name
            assert np.array_equal(jac[0], jac[2]) and np.array_equal(jac[1], jac[3])
