"""The simulated physical UR3: servoj-like tracking, limits, model mismatch, ground truth, validation."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from dualtwin.errors import ConfigError, DeviceError
from dualtwin.robot.driver import JointState, RobotDriver
from dualtwin.robot.simulated import SimulatedUR3, SimulatedUR3Config
from dualtwin.spatial import Pose, matrix_to_quat, quat_from_euler_xyz, rotation_angle_between
from dualtwin.twin.scene import build_scene
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.ur3 import LINK_NAMES, UR3_JOINT_SPEED_RAD_S

SERVO_DT_S = 0.002  # 500 Hz stream
SHEET_TOP_Z_M = 0.0002
PRESS_DEPTH_M = 0.0003


@pytest.fixture(scope="module")
def nominal_model() -> mujoco.MjModel:
    """The twins' model: nominal masses, no friction, no base offset."""
    return build_scene(SceneConfig())


@pytest.fixture
def robot():
    with SimulatedUR3(SimulatedUR3Config()) as r:
        yield r


def _home(robot: SimulatedUR3) -> np.ndarray:
    return np.array(robot.config.scene.home_joints_rad)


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


def _stream(robot: SimulatedUR3, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stream each row of targets for one tick; return send times, measured times and measured joints."""
    sent_s, measured_s, measured_q = np.zeros(len(targets)), np.zeros(len(targets)), np.zeros(targets.shape)
    for k, target in enumerate(targets):
        sent_s[k] = robot.time_s
        robot.servo(target, SERVO_DT_S)
        state = robot.read_joints()
        measured_s[k], measured_q[k] = state.timestamp_s, state.position_rad
    return sent_s, measured_s, measured_q


# --- following a stream ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "config",
    [
        SimulatedUR3Config(),
        SimulatedUR3Config(lookahead_time_s=0.03, gain=2000.0),  # the UR ROS 2 driver's defaults
        SimulatedUR3Config(servo_rate_hz=125.0),  # a CB3 controller
    ],
    ids=["defaults", "ur-ros2-defaults", "cb3-125hz"],
)
def test_follows_streamed_sinusoid_with_the_lag_the_controller_predicts(config):
    # Linear part of the reference generator: q̈ = gain·(r − q − T·q̇), so a sinusoid of angular frequency ω
    # lags by atan2(gain·T·ω, gain − ω²)/ω (≈ T); the drives' first-order lag τ adds atan(ω·τ)/ω.
    omega = 2 * math.pi * 0.5
    gain, lookahead, tau = config.gain, config.lookahead_time_s, config.actuator_lag_s
    expected_lag_s = (math.atan2(gain * lookahead * omega, gain - omega**2) + math.atan(omega * tau)) / omega
    with SimulatedUR3(config) as robot:
        _check_sinusoid_lag(robot, omega, expected_lag_s)


def _check_sinusoid_lag(robot: SimulatedUR3, omega: float, expected_lag_s: float) -> None:
    home = _home(robot)
    amplitude = np.array([0.15, 0.15, 0.15, 0.3, 0.3, 0.3])
    times = np.arange(int(3.0 / SERVO_DT_S)) * SERVO_DT_S
    targets = home + amplitude * np.sin(omega * times)[:, None]
    sent_s, measured_s, q = _stream(robot, targets)
    np.testing.assert_allclose(sent_s, times, atol=1e-9)  # each target was sent at its own time

    settled = measured_s > 1.0
    candidate_lags_s = np.arange(0.0, 0.15, 0.0002)
    for j in range(6):

        def misfit(lag_s: float, j: int = j) -> float:
            delayed = home[j] + amplitude[j] * np.sin(omega * (measured_s[settled] - lag_s))
            return float(np.sqrt(np.mean((q[settled, j] - delayed) ** 2)))

        errors = [misfit(lag) for lag in candidate_lags_s]
        lag_s = candidate_lags_s[int(np.argmin(errors))]
        assert abs(lag_s - expected_lag_s) < 0.002, (
            f"joint {j}: lag {lag_s:.4f} s, expected {expected_lag_s:.4f} s"
        )
        assert min(errors) < 0.02 * amplitude[j], f"joint {j}: shape differs from the delayed target"


def test_step_has_no_overshoot(robot):
    home = _home(robot)
    robot.servo(home, 0.3)
    for step_rad in (0.05, 0.4):
        start = robot.read_joints().position_rad.copy()
        step = step_rad * np.array([1.0, -1.0, 1.0, 1.0, -1.0, 1.0])
        _, _, q = _stream(robot, np.tile(start + step, (int(1.5 / SERVO_DT_S), 1)))
        travelled = (q - start) * np.sign(step)
        overshoot = travelled.max(axis=0) - np.abs(step)
        assert np.all(overshoot < 0.01 * step_rad), f"{step_rad} rad step overshoots by {overshoot} rad"
        assert np.allclose(q[-1], start + step, atol=1e-3), "the step target is not reached"


@pytest.mark.parametrize("servo_rate_hz", [500.0, 125.0])
def test_joint_speed_never_exceeds_limit_on_large_step(servo_rate_hz):
    with SimulatedUR3(SimulatedUR3Config(servo_rate_hz=servo_rate_hz)) as robot:
        _check_large_step_speed(robot)


def _check_large_step_speed(robot: SimulatedUR3) -> None:
    home = _home(robot)
    step = np.array([1.0, -1.0, 1.0, 1.5, 1.5, 1.5])
    peak_speed = np.zeros(6)
    for _ in range(1500):  # 1 ms ticks here, to see every physics step's velocity
        robot.servo(home + step, 0.001)
        np.maximum(peak_speed, np.abs(robot.read_joints().velocity_rad_s), out=peak_speed)
    limits = np.array(UR3_JOINT_SPEED_RAD_S)
    assert np.all(peak_speed <= limits), f"peak speed / limit = {peak_speed / limits}"
    assert np.all(peak_speed > 0.9 * limits), "the large step should run at (nearly) the speed limit"
    assert np.allclose(robot.read_joints().position_rad, home + step, atol=1e-3)


def test_stop_decelerates_and_holds(robot):
    home = _home(robot)
    target = home + np.array([1.0, -1.0, 1.0, 1.5, 1.5, 1.5])
    for _ in range(75):
        robot.servo(target, SERVO_DT_S)
    moving = robot.read_joints()
    assert np.max(np.abs(moving.velocity_rad_s)) > 1.0
    robot.stop()
    stopped = robot.read_joints()
    assert np.max(np.abs(stopped.velocity_rad_s)) < 0.05
    # Decelerating at the acceleration limit a_max covers v²/(2·a_max); allow the servo's tracking error.
    braking_m = moving.velocity_rad_s**2 / (2 * np.array(robot.config.joint_accel_limit_rad_s2))
    travelled = np.abs(stopped.position_rad - moving.position_rad)
    assert np.all(travelled < 1.2 * braking_m + 0.01), f"travelled {travelled}, braking distance {braking_m}"
    robot.advance(0.5)
    held = robot.read_joints()
    assert np.max(np.abs(held.position_rad - stopped.position_rad)) < 2e-3
    assert np.max(np.abs(held.position_rad - target)) > 0.1, "stop() must not keep heading for the target"


# --- the world differs from the twin ----------------------------------------------------------------------


def test_link_masses_differ_within_spread_and_are_seeded(nominal_model):
    def link_masses(config: SimulatedUR3Config) -> np.ndarray:
        with SimulatedUR3(config) as r:
            return np.array([r.model.body(name).mass[0] for name in LINK_NAMES])

    nominal = np.array([nominal_model.body(name).mass[0] for name in LINK_NAMES])
    masses = link_masses(SimulatedUR3Config(seed=7))
    ratio = masses / nominal
    assert np.all((ratio >= 0.9) & (ratio <= 1.1)), ratio
    assert np.max(np.abs(ratio - 1.0)) > 0.01, "masses should differ from the twin's"
    np.testing.assert_array_equal(masses, link_masses(SimulatedUR3Config(seed=7)))
    assert not np.allclose(masses, link_masses(SimulatedUR3Config(seed=8)))


def test_friction_is_present_and_gravity_compensation_uses_nominal_masses(robot, nominal_model):
    assert np.all(robot.model.dof_frictionloss[:6] > 0)
    assert np.all(nominal_model.dof_frictionloss[:6] == 0)
    # The controller's compensation is the twin's (nominal) gravity torque, not the true one.
    nominal_data = mujoco.MjData(nominal_model)
    nominal_data.qpos[:6] = robot.data.qpos[:6]
    mujoco.mj_forward(nominal_model, nominal_data)
    mujoco.mj_forward(robot.model, robot.data)
    np.testing.assert_allclose(robot.data.qfrc_gravcomp[:6], nominal_data.qfrc_gravcomp[:6], atol=1e-9)


def test_zero_base_offset_leaves_tool_tip_at_nominal(robot, nominal_model):
    home = _home(robot)
    truth = robot.ground_truth.tool_tip_pose()
    nominal = _nominal_tool_tip(nominal_model, home)
    np.testing.assert_allclose(truth.position, nominal.position, atol=1e-12)
    assert rotation_angle_between(truth.quaternion, nominal.quaternion) < 1e-9


def test_base_offset_moves_true_tool_tip(nominal_model):
    offset_m, rpy_deg = (0.01, -0.02, 0.005), (0.5, -0.3, 1.0)
    config = SimulatedUR3Config(base_offset_m=offset_m, base_offset_rpy_deg=rpy_deg)
    with SimulatedUR3(config) as r:
        truth = r.ground_truth.tool_tip_pose()
        true_base = r.ground_truth.base_pose()
    nominal_base = config.nominal_base_pose()
    delta = Pose(np.array(offset_m), quat_from_euler_xyz(np.radians(rpy_deg)))
    # The offset is expressed in the nominal base frame: true base = nominal base ∘ delta.
    expected_base = nominal_base.compose(delta)
    np.testing.assert_allclose(true_base.position, expected_base.position, atol=1e-12)
    nominal_tip = _nominal_tool_tip(nominal_model, np.array(config.scene.home_joints_rad))
    expected_tip = expected_base.compose(nominal_base.inverse().compose(nominal_tip))
    np.testing.assert_allclose(truth.position, expected_tip.position, atol=1e-9)
    assert rotation_angle_between(truth.quaternion, expected_tip.quaternion) < 1e-9
    assert np.linalg.norm(truth.position - nominal_tip.position) > 0.01


# --- ground truth: pen marks ----------------------------------------------------------------------------


def test_free_space_motion_records_no_marks(robot):
    home = _home(robot)
    times = np.arange(500) * SERVO_DT_S
    _stream(robot, home + 0.1 * np.sin(2 * math.pi * times)[:, None] * np.array([1, 0.3, -0.3, 0.5, 1, 1]))
    assert len(robot.ground_truth.marks().time_s) == 0


def test_pressing_pen_on_sheet_records_marks(robot, nominal_model):
    home = _home(robot)
    start = robot.ground_truth.tool_tip_pose().position
    # Aim below the sheet's surface: the position servos press the tip onto the paper (5–30 N).
    press = _ik_pen_tip(nominal_model, home, np.array([start[0], start[1], SHEET_TOP_Z_M - PRESS_DEPTH_M]))
    robot.servo(press, 1.0)
    assert len(robot.ground_truth.marks().time_s) > 0
    robot.ground_truth.clear_marks()
    assert len(robot.ground_truth.marks().time_s) == 0
    # Draw a 3 cm line along x while pressing.
    along = [
        _ik_pen_tip(nominal_model, press, np.array([start[0] + dx, start[1], SHEET_TOP_Z_M - PRESS_DEPTH_M]))
        for dx in np.linspace(0.0, 0.03, 7)
    ]
    targets = np.concatenate([np.linspace(a, b, 100) for a, b in zip(along[:-1], along[1:], strict=True)])
    t_begin = robot.time_s
    _stream(robot, targets)
    robot.servo(targets[-1], 0.3)
    marks = robot.ground_truth.marks()
    assert len(marks.time_s) > 100
    assert np.all(np.diff(marks.time_s) >= 0) and marks.time_s[0] >= t_begin
    assert np.all(marks.normal_force_n > robot.config.mark_force_threshold_n)
    assert np.all(np.abs(marks.position_m[:, 2] - SHEET_TOP_Z_M) < 0.002)
    assert np.all(np.abs(marks.position_m[:, 1] - start[1]) < 0.003)
    drawn_x = marks.position_m[:, 0] - start[0]
    assert drawn_x.min() < 0.003 and drawn_x.max() > 0.027, "the marks should cover the drawn line"


# --- gripper ------------------------------------------------------------------------------------------


def test_gripper_closes_on_pen_and_opens(robot):
    home = _home(robot)
    assert robot.read_joints().gripper < 5
    robot.command_gripper(255)
    robot.servo(home, 1.0)
    closed = robot.read_joints().gripper
    assert 150 < closed < 255, f"the jaws should stop on the pen, read {closed}"
    robot.command_gripper(0)
    robot.servo(home, 1.0)
    assert robot.read_joints().gripper < 5


# --- interface and validation -------------------------------------------------------------------------


def test_satisfies_protocol_and_reports_time(robot):
    assert isinstance(robot, RobotDriver)
    state = robot.read_joints()
    assert isinstance(state, JointState) and state.position_rad.shape == (6,)
    with pytest.raises(ValueError):
        state.position_rad[0] = 1.0  # read-only: a JointState is a frozen measurement
    t0 = robot.time_s
    robot.servo(_home(robot), SERVO_DT_S)
    assert robot.time_s == pytest.approx(t0 + SERVO_DT_S, abs=1e-12)
    assert robot.read_joints().timestamp_s == robot.time_s


def test_encoder_quantisation():
    with SimulatedUR3(SimulatedUR3Config(encoder_resolution_rad=0.001)) as r:
        r.servo(_home(r) + 0.0123, 0.2)
        q = r.read_joints().position_rad
    np.testing.assert_allclose(q / 0.001, np.round(q / 0.001), atol=1e-9)


def test_unconnected_driver_says_to_connect():
    r = SimulatedUR3()
    with pytest.raises(DeviceError, match="connect"):
        r.read_joints()
    r.connect()
    r.close()
    r.close()
    with pytest.raises(DeviceError, match="connect"):
        r.servo(np.zeros(6), SERVO_DT_S)


@pytest.mark.parametrize(
    ("target", "dt_s", "message"),
    [
        (np.zeros(5), SERVO_DT_S, r"shape \(6,\)"),
        (np.array([0, 0, np.nan, 0, 0, 0]), SERVO_DT_S, "finite"),
        (np.array([0, 0, 4.0, 0, 0, 0]), SERVO_DT_S, r"joint 2 .* outside its limits \[-3.1416, 3.1416\]"),
        (None, 0.0, r"dt_s must be a duration in \(0, 10\] s"),
        (None, float("nan"), "dt_s must be"),
    ],
)
def test_invalid_servo_input_is_refused(robot, target, dt_s, message):
    with pytest.raises(ValueError, match=message):
        robot.servo(_home(robot) if target is None else target, dt_s)


@pytest.mark.parametrize("value", [300, -1, float("nan"), True, "128"])
def test_invalid_gripper_command_is_refused(robot, value):
    with pytest.raises(ValueError, match=r"gripper command must be .*\[0, 255\]"):
        robot.command_gripper(value)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"lookahead_time_s": 0.01}, r"lookahead_time_s must be in \[0.03, 0.2\] s"),
        ({"gain": 50.0}, r"gain must be in \[100, 2000\]"),
        ({"gain": 3000.0}, r"gain must be in \[100, 2000\]"),
        ({"mass_spread": 0.6}, r"mass_spread must be in \[0, 0.5\)"),
        ({"joint_friction_nm": (0.5, -0.1, 0, 0, 0, 0)}, r"joint_friction_nm must be 6 numbers in \[0, 10\]"),
        ({"joint_friction_nm": (0.5,)}, r"joint_friction_nm must be 6 numbers"),
        ({"servo_rate_hz": 300.0}, "servo_rate_hz must be positive and divide the physics rate 1000 Hz"),
        (
            {"joint_speed_limit_rad_s": (4.0,) * 6},
            "joint_speed_limit_rad_s must be 6 positive numbers within",
        ),
        ({"base_offset_m": (0.5, 0.0, 0.0)}, "base_offset_m must be 3 numbers within ±0.1 m"),
        ({"actuator_lag_s": -0.001}, r"actuator_lag_s must be in \[0, 0.05\] s"),
        ({"seed": -1}, "seed must be a non-negative integer"),
    ],
)
def test_invalid_config_is_refused(overrides, message):
    with pytest.raises(ConfigError, match=message):
        SimulatedUR3Config(**overrides)
