"""A tool's reference point and yaw from the simulated D415's depth inside its box (perception/tool_pose.py).

The tools here are made of scene objects (boxes) laid out as a kind's parts (tests/fakes/box_tools.py),
so the test does not depend on the catalogue's shapes; the box given to `locate_tool` is the tool's true
image box (what a perfect detector would return), from the ground-truth segmentation.
"""

import math

import numpy as np
import pytest

from dualtwin.perception.tool_pose import (
    footprint_of,
    generic_footprint,
    locate_tool,
    wrap_yaw,
    yaw_error_rad,
)
from fakes.box_tools import BAR, SCALPEL, frame_and_box, placed


def test_the_scalpels_footprint_is_its_handle_off_centre():
    footprint = footprint_of(SCALPEL)
    assert footprint.threshold_m == pytest.approx(0.0032)  # 0.4 of 8 mm: the 1 mm blade is below it
    assert footprint.centre_m == pytest.approx([-0.02, 0.0], abs=0.001)
    assert footprint.axis_angle_rad == pytest.approx(0.0, abs=1e-6)
    assert footprint.directional
    assert not footprint_of(BAR).directional


@pytest.mark.parametrize("yaw_deg", [0.0, 40.0, 100.0, -150.0])
def test_a_tool_is_located_within_3_mm_and_its_direction_found(yaw_deg):
    reference = (0.06, -0.12, 0.004)
    frame, box = frame_and_box(placed(SCALPEL, reference, yaw_deg))
    estimate = locate_tool(frame.depth_m, frame.intrinsics, frame.camera_pose, box, footprint_of(SCALPEL))
    assert estimate is not None
    assert np.linalg.norm(estimate.position_m - reference) < 0.003
    assert math.degrees(yaw_error_rad(estimate.yaw_rad, math.radians(yaw_deg), 360.0)) < 2.0


def test_a_symmetric_tool_gets_its_yaw_modulo_a_half_turn():
    reference = (0.10, 0.07, 0.003)
    frame, box = frame_and_box(placed(BAR, reference, 120.0))
    estimate = locate_tool(frame.depth_m, frame.intrinsics, frame.camera_pose, box, footprint_of(BAR))
    assert estimate is not None
    assert np.linalg.norm(estimate.position_m - reference) < 0.003
    assert -math.pi / 2 <= estimate.yaw_rad < math.pi / 2
    assert math.degrees(yaw_error_rad(estimate.yaw_rad, math.radians(120.0), 180.0)) < 2.0


def test_a_class_outside_the_catalogue_is_located_from_its_points_alone():
    reference = (0.10, 0.07, 0.003)
    frame, box = frame_and_box(placed(BAR, reference, 30.0))
    estimate = locate_tool(
        frame.depth_m, frame.intrinsics, frame.camera_pose, box, generic_footprint("probe")
    )
    assert estimate is not None
    assert np.linalg.norm(estimate.position_m[:2] - reference[:2]) < 0.003
    assert estimate.position_m[2] == pytest.approx(0.003, abs=0.0015)


def test_a_box_on_the_bare_table_gives_no_pose():
    frame, _ = frame_and_box(placed(BAR, (0.10, 0.07, 0.003), 30.0))
    empty = np.array([400.0, 300.0, 460.0, 340.0])  # the table's near corner, nothing on it
    assert locate_tool(frame.depth_m, frame.intrinsics, frame.camera_pose, empty, footprint_of(BAR)) is None


def test_yaw_wraps_and_errors_are_taken_modulo_the_symmetry():
    assert wrap_yaw(math.radians(100), 180.0) == pytest.approx(math.radians(-80))
    assert wrap_yaw(math.radians(190), 360.0) == pytest.approx(math.radians(-170))
    assert math.degrees(yaw_error_rad(math.radians(175), math.radians(-175), 360.0)) == pytest.approx(10.0)
    assert math.degrees(yaw_error_rad(math.radians(10), math.radians(185), 180.0)) == pytest.approx(5.0)
