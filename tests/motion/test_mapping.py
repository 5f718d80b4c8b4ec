"""MotionMapper: home calibration, scaling, clutch, preset switches, the gripper toggle, force rotation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dualtwin.errors import ConfigError, DualTwinError
from dualtwin.haptics.device import BUTTON_CLUTCH, BUTTON_GRIPPER, HapticState
from dualtwin.motion.mapping import (
    GRIPPER_CLOSED,
    GRIPPER_OPEN,
    MotionMapper,
    MotionMapperConfig,
    resolve_scaling,
)
from dualtwin.spatial import Pose, quat_from_axis_angle, quat_to_matrix, rotation_angle_between

STYLUS_HOME = np.array([0.01, -0.02, 0.03])
TOOL_HOME = Pose(np.array([0.05, 0.0, 0.12]), np.array([0.0, 1.0, 0.0, 0.0]))
IDENTITY_Q = np.array([1.0, 0.0, 0.0, 0.0])
X = np.array([1.0, 0.0, 0.0])


def _state(position, t: float = 0.0, buttons: int = 0, orientation=IDENTITY_Q) -> HapticState:
    return HapticState(position_m=position, orientation=orientation, buttons=buttons, timestamp_s=t)


def _mapper(**config) -> MotionMapper:
    mapper = MotionMapper(MotionMapperConfig(**config))
    mapper.calibrate(Pose(STYLUS_HOME, IDENTITY_Q), TOOL_HOME)
    return mapper


def test_calibration_maps_the_stylus_home_onto_the_tool_home_exactly():
    target = _mapper(scaling="micro").map(_state(STYLUS_HOME))
    np.testing.assert_array_equal(target.position_m, TOOL_HOME.position)
    assert rotation_angle_between(target.orientation, TOOL_HOME.quaternion) < 1e-7
    assert target.gripper == GRIPPER_OPEN and not target.clutch


def test_map_before_calibrate_is_an_error():
    with pytest.raises(DualTwinError, match="calibrate"):
        MotionMapper().map(_state(STYLUS_HOME))


@pytest.mark.parametrize(("preset", "stylus_mm"), [("micro", 13.0), ("normal", 10.0), ("macro", 7.0)])
def test_presets_turn_their_stylus_travel_into_10_mm_of_robot_travel(preset, stylus_mm):
    target = _mapper(scaling=preset).map(_state(STYLUS_HOME + X * stylus_mm * 1e-3))
    np.testing.assert_allclose(target.position_m - TOOL_HOME.position, X * 0.010, atol=1e-12)


def test_clutch_holds_the_target_and_release_continues_without_a_jump():
    mapper = _mapper()
    before = mapper.map(_state(STYLUS_HOME + [0.01, 0.0, 0.0], t=0.0)).position_m
    held = mapper.map(_state(STYLUS_HOME + [0.03, 0.02, -0.01], t=0.1, buttons=BUTTON_CLUTCH))
    assert held.clutch
    np.testing.assert_array_equal(held.position_m, before)
    released = mapper.map(_state(STYLUS_HOME + [0.03, 0.02, -0.01], t=0.2))
    np.testing.assert_allclose(released.position_m, before, atol=1e-15)
    after = mapper.map(_state(STYLUS_HOME + [0.035, 0.02, -0.01], t=0.3))
    np.testing.assert_allclose(after.position_m - before, [0.005, 0.0, 0.0], atol=1e-12)


def test_clutch_holds_orientation_and_release_keeps_it():
    mapper = _mapper()
    turned = quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), 0.4)
    before = mapper.map(_state(STYLUS_HOME)).orientation
    mapper.map(_state(STYLUS_HOME, t=0.1, buttons=BUTTON_CLUTCH, orientation=turned))
    released = mapper.map(_state(STYLUS_HOME, t=0.2, orientation=turned))
    assert rotation_angle_between(released.orientation, before) < 1e-7


def test_switching_presets_mid_run_causes_no_jump():
    mapper = _mapper(scaling="normal")
    p = STYLUS_HOME + [0.02, 0.0, 0.0]
    before = mapper.map(_state(p)).position_m
    mapper.set_scaling("micro")
    assert mapper.ratio == 1.3
    np.testing.assert_allclose(mapper.map(_state(p)).position_m, before, atol=1e-15)
    after = mapper.map(_state(p + [0.013, 0.0, 0.0])).position_m
    np.testing.assert_allclose(after - before, [0.010, 0.0, 0.0], atol=1e-12)
    mapper.set_scaling(2.5)
    np.testing.assert_allclose(mapper.map(_state(p + [0.013, 0.0, 0.0])).position_m, after, atol=1e-15)


def test_button_one_toggles_the_gripper_once_per_press_despite_bounce():
    mapper = _mapper(gripper_debounce_s=0.03)
    # 1 ms samples: a bouncy press, held, a bouncy release, then a second clean press.
    pattern = [0, 1, 0, 1, 1] + [1] * 40 + [0, 1, 0, 0] + [0] * 40 + [1] * 40
    grippers = [
        mapper.map(_state(STYLUS_HOME, t=k * 1e-3, buttons=b * BUTTON_GRIPPER)).gripper
        for k, b in enumerate(pattern)
    ]
    assert grippers[0] == GRIPPER_OPEN
    transitions = [k for k in range(1, len(grippers)) if grippers[k] != grippers[k - 1]]
    assert transitions == [1, len(pattern) - 40]
    assert grippers[-1] == GRIPPER_OPEN and max(grippers) == GRIPPER_CLOSED


def test_clutch_does_not_touch_the_gripper():
    mapper = _mapper()
    target = mapper.map(_state(STYLUS_HOME, buttons=BUTTON_CLUTCH | BUTTON_GRIPPER))
    assert target.clutch and target.gripper == GRIPPER_CLOSED


def test_scaling_must_be_a_preset_or_a_positive_ratio():
    assert resolve_scaling("macro") == 0.7
    with pytest.raises(ConfigError, match="preset"):
        resolve_scaling("tiny")
    for bad in (0.0, -1.0, float("nan"), True):
        with pytest.raises(ConfigError):
            resolve_scaling(bad)
    with pytest.raises(ConfigError, match="unit quaternion"):
        MotionMapperConfig(stylus_to_table_quat=(1.0, 1.0, 0.0, 0.0))


def test_force_to_stylus_is_the_inverse_rotation_of_the_alignment():
    q = quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), np.pi / 2)  # stylus x → table y
    mapper = _mapper(stylus_to_table_quat=tuple(q))
    np.testing.assert_allclose(mapper.force_to_stylus(np.array([0.0, 2.0, 0.0])), [2.0, 0.0, 0.0], atol=1e-12)
    target = mapper.map(_state(STYLUS_HOME + [0.01, 0.0, 0.0]))
    np.testing.assert_allclose(target.position_m - TOOL_HOME.position, [0.0, 0.01, 0.0], atol=1e-12)


def test_stylus_rotation_about_up_turns_the_tool_about_table_up():
    mapper = _mapper()
    yaw = quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), 0.3)
    target = mapper.map(_state(STYLUS_HOME, orientation=yaw))
    expected = quat_to_matrix(yaw) @ TOOL_HOME.rotation
    np.testing.assert_allclose(quat_to_matrix(target.orientation), expected, atol=1e-12)
    fixed = _mapper(follow_orientation=False).map(_state(STYLUS_HOME, orientation=yaw))
    assert rotation_angle_between(fixed.orientation, TOOL_HOME.quaternion) < 1e-7


unit = st.floats(-1.0, 1.0, allow_nan=False)
move = st.floats(-0.05, 0.05, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(
    ratio=st.floats(0.2, 5.0),
    axis=st.tuples(unit, unit, unit).filter(lambda a: np.linalg.norm(a) > 1e-3),
    angle=st.floats(-np.pi, np.pi),
    home=st.tuples(move, move, move),
    displacement=st.tuples(move, move, move),
)
def test_target_displacement_is_the_aligned_stylus_displacement_over_the_ratio(
    ratio, axis, angle, home, displacement
):
    q = quat_from_axis_angle(np.array(axis), angle)
    mapper = MotionMapper(MotionMapperConfig(stylus_to_table_quat=tuple(q), scaling=ratio))
    mapper.calibrate(Pose(np.array(home), IDENTITY_Q), TOOL_HOME)
    target = mapper.map(_state(np.array(home) + displacement))
    expected = quat_to_matrix(q) @ np.array(displacement) / ratio
    np.testing.assert_allclose(target.position_m - TOOL_HOME.position, expected, atol=1e-12)
