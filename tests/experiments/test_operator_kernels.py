"""The operator's tracing kernel against the numpy step it replaced, tick by tick on real traces."""

import math

import numpy as np
import pytest

from dualtwin.experiments import operator_model as om
from dualtwin.experiments.operator_kernels import P_CROSSOVER, P_HEADING_SD, P_HEADING_TAU, P_RATIO, P_SPEED
from dualtwin.experiments.operator_model import SimulatedOperator, TracingTask, draw_participants
from dualtwin.runtime.clock import SimulatedClock
from dualtwin.twin.spiral import SpiralConfig, spiral_points
from fakes.tip_views import DelayedHandView

SPIRAL = SpiralConfig(turns=1.0)


def numpy_step(
    walk, shown, intentions, seen_row, before_row, geometry, last, window, params, tracing, dt, draw
):
    """operator_model.py's tracing step as it was written on numpy 2-vectors (before the kernel)."""
    path, tangent, normal = geometry[:, 0:2], geometry[:, 2:4], geometry[:, 4:6]
    spacing, length, half_width = params[0], params[1], params[2]
    intent, drift, heading = walk[0:2].copy(), walk[2:4].copy(), walk[4]

    def interpolate(progress_m):
        f = progress_m / spacing
        i = min(int(f), len(path) - 2)
        u = f - i
        return path[i] + u * (path[i + 1] - path[i])

    pen = shown[seen_row] + intent - intentions[before_row] if seen_row >= 0 and before_row >= 0 else intent
    lo, hi = max(0, last - window), min(len(path), last + window + 1)
    offsets = pen - path[lo:hi]
    k = int(np.argmin(np.einsum("ij,ij->i", offsets, offsets)))
    index, offset = lo + k, offsets[k]
    along = float(offset @ tangent[index])
    believed_m = min(max(index * spacing + along, 0.0), length)
    lateral = float(offset @ normal[index]) * normal[index]
    seen_error = abs(float(offset @ normal[index]))
    room = max(0.0, 1.0 - seen_error / half_width)
    ahead_m, speed = -1.0, 0.0
    if tracing:
        speed = params[P_SPEED] * room
        ahead_m = min(believed_m + speed * dt, length)
        intent = intent + interpolate(ahead_m) - interpolate(believed_m)
    intent = intent - params[P_CROSSOVER] * lateral * dt
    if dt > 0:
        tau = params[P_HEADING_TAU]
        heading += -heading * dt / tau + params[P_HEADING_SD] * math.sqrt(2 * dt / tau) * draw
        drift += speed * params[P_RATIO] * math.sin(heading) * normal[index] * dt
    return (index, seen_error, room, believed_m, ahead_m), np.concatenate([intent, drift, [heading]])


def _task(ratio: float) -> TracingTask:
    return TracingTask(
        path_m=spiral_points(SPIRAL, spacing_m=0.0002),
        path_width_m=SPIRAL.path_width_m,
        paper_z_m=0.0,
        stylus_home_m=(0.0, 0.0, 0.045),
        tool_home_m=(0.0, 0.0, 0.1),
        ratio=ratio,
        practised=True,
    )


@pytest.mark.parametrize(("ratio", "delay_s"), [(1.0, 0.0), (0.7, 0.15)])
def test_the_kernel_steps_as_the_numpy_code_did(monkeypatch, ratio, delay_s):
    kernel, compared = om.trace_step, []

    def both(walk, *args):
        before = walk.copy()
        expected, expected_walk = numpy_step(before, *args)
        found = kernel(walk, *args)
        assert found[0] == expected[0]  # the same nearest point
        np.testing.assert_allclose(found[1:], expected[1:], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(walk, expected_walk, rtol=1e-12, atol=1e-15)
        compared.append(found[2] < 1.0)  # an error seen across the path
        return found

    monkeypatch.setattr(om, "trace_step", both)
    clock = SimulatedClock()
    operator = SimulatedOperator(draw_participants(1, 3)[0], _task(ratio), clock)
    view = DelayedHandView(clock, delay_s=delay_s)
    operator.attach_view(view)
    operator.connect()
    for k in range(12_000):
        clock.set(k / 1000)
        state = operator.read()
        tip = np.asarray(operator.task.tool_home_m) + (state.position_m - (0.0, 0.0, 0.045)) / ratio
        view.record(clock.now(), tip)
        if operator.finished():
            break
    assert len(compared) > 1000 and sum(compared) > 500  # traced, off the centre line most of the time
    assert operator.trace.trace_end_s is not None


def numpy_hand(intended, homes, hand, noise, first, ratio, a, dt, shaking, scale, damping, stiffness):
    """operator_model.py's to_stylus, _neuromuscular and _tremor as they were written on numpy 3-vectors."""
    stage1, stage2, x, v = (row.copy() for row in hand)
    stylus = homes[0] + ratio * (intended - homes[1])
    if first:
        stage1, stage2 = stylus.copy(), stylus.copy()
    else:
        stage1 += a * (stylus - stage1)
        stage2 += a * (stage1 - stage2)
    if shaking:
        v += (noise * scale - damping * v - stiffness * x) * dt
        x += v * dt
    return stage2 + x, np.array([stage1, stage2, x, v])


def test_the_hand_kernel_is_the_numpy_hand_to_the_bit(monkeypatch):
    kernel, ticks = om.hand_step, []

    def both(intended, homes, hand, noise, first, ratio, a, dt, shaking, scale, damping, stiffness, out):
        expected, expected_hand = numpy_hand(
            intended, homes, hand, noise, first, ratio, a, dt, shaking, scale, damping, stiffness
        )
        kernel(intended, homes, hand, noise, first, ratio, a, dt, shaking, scale, damping, stiffness, out)
        assert np.array_equal(out, expected) and np.array_equal(hand, expected_hand)
        ticks.append(shaking)

    monkeypatch.setattr(om, "hand_step", both)
    clock = SimulatedClock()
    operator = SimulatedOperator(draw_participants(1, 5)[0], _task(1.3), clock)
    operator.connect()
    for k in range(3000):
        clock.set(k / 1000)
        operator.read()
    assert len(ticks) == 3000 and ticks[0] is False and all(ticks[1:])  # the first read: no time passed
