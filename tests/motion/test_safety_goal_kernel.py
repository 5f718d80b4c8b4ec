"""Fence.limited_goal (DT1's goal under the remote's limits, safety_kernels.limited_goal) equals the numpy
code it replaces to the bit: Fence.project, then the rate limit, the velocity and the wall's penetration."""

import math

import numpy as np
import pytest

from dualtwin.motion.safety import Fence
from dualtwin.motion.safety_config import ConvexPolytope, FenceBox, SafetyConfig
from fakes.exact_fma import fma_dot

DT_S = 0.001
CUBE_NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=float)


def numpy_limited_goal(fence: Fence, asked, last, max_step_m: float):
    """The operator side's numpy version: (goal, velocity or None, penetration)."""
    goal = fence.project(asked)
    if last is not None:
        step = goal - last
        distance = math.sqrt(fma_dot(step, step))  # numpy's `step @ step` on the Haswell BLAS
        if distance > max_step_m:
            goal = last + step * (max_step_m / distance)
    velocity = (goal - last) / DT_S if last is not None else None
    return goal, velocity, asked - goal


def tilted_polytope() -> ConvexPolytope:
    c, s = math.cos(0.4), math.sin(0.4)
    normals = CUBE_NORMALS @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T
    return ConvexPolytope(normals=normals.tolist(), offsets=(normals @ [0.0, 0.0, 0.05] + 0.08).tolist())


@pytest.mark.parametrize(
    "config",
    [
        SafetyConfig(),
        SafetyConfig(polytopes=(tilted_polytope(),)),
        SafetyConfig(keep_out=(FenceBox(lower_m=(-0.03, -0.03, -0.01), upper_m=(0.03, 0.02, 0.04)),)),
    ],
    ids=["box", "polytope", "keep-out"],
)
def test_limited_goal_is_the_numpy_projection_and_rate_limit_to_the_bit(config):
    fence = Fence(config)
    rng = np.random.default_rng(7)
    goal, velocity, penetration = np.zeros(3), np.zeros(3), np.zeros(3)
    for i in range(3000):
        asked = rng.uniform([-0.25, -0.2, -0.1], [0.25, 0.2, 0.25])
        last = None if i % 10 == 0 else fence.project(rng.uniform([-0.15, -0.11, -0.005], [0.15, 0.11, 0.15]))
        if i % 3 == 0 and last is not None:
            asked = last + rng.normal(size=3) * 1e-4  # near: the speed limit does not act
        max_step_m = 0.25 * DT_S
        expected_goal, expected_velocity, expected_penetration = numpy_limited_goal(
            fence, asked, last, max_step_m
        )
        velocity[:] = -1.0
        fence.limited_goal(asked, last, max_step_m, DT_S, goal, velocity, penetration)
        assert goal.tobytes() == expected_goal.tobytes()
        assert penetration.tobytes() == expected_penetration.tobytes()
        if expected_velocity is None:
            assert (velocity == -1.0).all()  # untouched
        else:
            assert velocity.tobytes() == expected_velocity.tobytes()


def test_limited_goal_may_write_over_last():
    fence = Fence(SafetyConfig())
    last = np.array([0.0, 0.0, 0.05])
    expected, _, _ = numpy_limited_goal(fence, np.array([0.1, 0.0, 0.05]), last.copy(), 0.00025)
    fence.limited_goal(np.array([0.1, 0.0, 0.05]), last, 0.00025, DT_S, last, np.zeros(3), np.zeros(3))
    assert last.tobytes() == expected.tobytes()
