"""The simulated operator: its population, its hand, and what a delay it does not know does to it; its
kernels (experiments/operator_kernels.py) against the numpy code they replaced, tick by tick."""

import dataclasses
import math

import numpy as np
import pytest

from dualtwin.errors import ConfigError, DeviceError
from dualtwin.experiments import operator_model as om
from dualtwin.experiments.operator_kernels import P_CROSSOVER, P_HEADING_SD, P_HEADING_TAU, P_RATIO, P_SPEED
from dualtwin.experiments.operator_model import (
    SimulatedOperator,
    TracingTask,
    draw_participants,
)
from dualtwin.haptics.device import HapticDevice
from dualtwin.runtime.clock import SimulatedClock
from dualtwin.twin.spiral import SpiralConfig, spiral_points
from fakes.tip_views import DelayedHandView

SPIRAL = SpiralConfig(turns=1.0)


def _task(ratio=1.0, mechanism="hand_speed") -> TracingTask:
    return TracingTask(
        path_m=spiral_points(SPIRAL, spacing_m=0.0002),
        path_width_m=SPIRAL.path_width_m,
        paper_z_m=0.0,
        stylus_home_m=(0.0, 0.0, 0.045),
        tool_home_m=(0.0, 0.0, 0.1),
        ratio=ratio,
        speed_mechanism=mechanism,
    )


def _robot_tip(task: TracingTask, stylus_m: np.ndarray) -> np.ndarray:
    """The MotionMapper's map (identity alignment): stylus → robot."""
    return np.asarray(task.tool_home_m) + (stylus_m - np.asarray(task.stylus_home_m)) / task.ratio


def _trace(operator: SimulatedOperator, clock: SimulatedClock, view=None, limit_s=60.0):
    """Read the operator at 1 kHz until it is done; return (times, robot-space tips)."""
    if view is not None:
        operator.attach_view(view)
    operator.connect()
    times, tips = [], []
    k = 0
    while not operator.finished() and k < limit_s * 1000:
        clock.set(k / 1000)
        state = operator.read()
        tip = _robot_tip(operator.task, state.position_m)
        if view is not None:
            view.record(clock.now(), tip)
        times.append(clock.now())
        tips.append(tip)
        k += 1
    return np.array(times), np.array(tips)


def _lateral_error_mm(task: TracingTask, tips: np.ndarray, from_s: float, times: np.ndarray) -> np.ndarray:
    on = tips[times >= from_s][:, :2]
    d = np.linalg.norm(on[:, None, :] - task.path_m[None, ::5, :], axis=2).min(axis=1)
    return 1000 * d


def test_participants_are_drawn_from_the_literature_ranges_and_repeat_for_a_seed():
    people = draw_participants(12, seed=3)
    assert len(people) == 12 and [p.index for p in people] == list(range(12))
    assert people == draw_participants(12, seed=3)
    assert people != draw_participants(12, seed=4)
    for p in people:
        assert om.VISUOMOTOR_DELAY_S[0] <= p.visuomotor_delay_s <= om.VISUOMOTOR_DELAY_S[1]
        assert om.NEUROMUSCULAR_TAU_S[0] <= p.neuromuscular_tau_s <= om.NEUROMUSCULAR_TAU_S[1]
        assert om.TREMOR_HZ[0] <= p.tremor_hz <= om.TREMOR_HZ[1]
        assert om.TREMOR_RMS_M[0] <= p.tremor_rms_m <= om.TREMOR_RMS_M[1]
        assert om.STEERING_B_S[0] <= p.steering_b_s <= om.STEERING_B_S[1]
        assert om.CROSSOVER_RAD_S[0] <= p.crossover_rad_s <= om.CROSSOVER_RAD_S[1]
    # The first participant of seed 0, exactly (the experiments' default population starts here).
    assert draw_participants(1, seed=0)[0].to_json() == {
        "index": 0,
        "visuomotor_delay_ms": 163.7,
        "neuromuscular_tau_ms": 25.4,
        "tremor_hz": 8.16,
        "tremor_rms_um": 20.7,
        "steering_b_s": 0.181,
        "crossover_rad_s": 4.83,
        "heading_sd_deg": 3.21,
    }
    with pytest.raises(ConfigError, match="positive integer"):
        draw_participants(0, seed=0)


def test_the_operator_is_a_haptic_device_that_needs_connecting():
    operator = SimulatedOperator(draw_participants(1, 0)[0], _task(), SimulatedClock())
    assert isinstance(operator, HapticDevice)
    with pytest.raises(DeviceError, match="connect"):
        operator.read()
    operator.connect()
    assert np.allclose(operator.read().position_m, (0.0, 0.0, 0.045), atol=1e-4)  # at home, tremor aside
    with pytest.raises(ConfigError, match="finite"):
        operator.apply_force(np.array([np.nan, 0.0, 0.0]))


def test_a_blind_operator_traces_at_its_steering_law_speed():
    participant = draw_participants(1, 0)[0]
    task = _task()
    clock = SimulatedClock()
    operator = SimulatedOperator(participant, task, clock)
    times, tips = _trace(operator, clock)
    expected_s = task.length_m / (task.path_width_m / participant.steering_b_s)  # W / b, no error seen
    assert operator.trace.trace_end_s - operator.trace.trace_start_s == pytest.approx(expected_s, abs=2e-3)
    assert operator.trace.waiting_s == 0.0
    assert tips[-1][2] == pytest.approx(task.lift_m, abs=1e-3)  # the pen lifted at the end


def test_seeing_the_tip_keeps_the_pen_on_the_path():
    participant = draw_participants(1, 0)[0]
    task = _task()
    clock = SimulatedClock()
    operator = SimulatedOperator(participant, task, clock)
    times, tips = _trace(operator, clock, DelayedHandView(clock, delay_s=0.0))
    error = _lateral_error_mm(task, tips, operator.trace.trace_start_s + 0.3, times)
    assert error.max() < task.path_width_m * 1000 / 2  # inside the printed width all along
    assert operator.trace.views > 0


def test_a_delay_the_operator_does_not_know_slows_it_down():
    participant = draw_participants(1, 0)[0]
    task = _task()
    durations = {}
    for delay_s in (0.0, 0.1, 0.3):
        clock = SimulatedClock()
        operator = SimulatedOperator(participant, task, clock)
        _trace(operator, clock, DelayedHandView(clock, delay_s=delay_s))
        durations[delay_s] = operator.trace.trace_end_s - operator.trace.trace_start_s
    assert durations[0.0] < durations[0.1] < durations[0.3]


def test_the_hand_speed_mechanism_scales_time_with_the_ratio_and_visual_width_does_not():
    participant = draw_participants(1, 0)[0]
    normal = _task(1.0).robot_speed_m_s(participant)
    assert _task(1.3).robot_speed_m_s(participant) == pytest.approx(normal / 1.3)
    assert _task(0.7).robot_speed_m_s(participant) == pytest.approx(normal / 0.7)
    assert _task(1.3, "visual_width").robot_speed_m_s(participant) == pytest.approx(normal)
    with pytest.raises(ConfigError, match="speed_mechanism"):
        _task(1.0, "fast")


def test_tremor_has_the_participants_rms_and_frequency():
    participant = draw_participants(1, 0)[0]
    operator = SimulatedOperator(participant, _task(), SimulatedClock())
    operator.connect()
    held = np.asarray(operator.task.tool_home_m, dtype=float)  # the intention still: the hand's noise alone
    samples = np.array([operator._hand(held, 1e-3) for _ in range(20000)])[2000:, 0]
    samples = samples - operator.task.stylus_home_m[0]
    assert np.sqrt(np.mean(samples**2)) == pytest.approx(participant.tremor_rms_m, rel=0.25)
    spectrum = np.abs(np.fft.rfft(samples - samples.mean()))
    peak_hz = np.fft.rfftfreq(len(samples), 1e-3)[int(np.argmax(spectrum))]
    assert abs(peak_hz - participant.tremor_hz) < 2.0
    assert math.isfinite(peak_hz)


def test_a_delay_it_does_not_know_carries_the_pen_off_the_curve_and_practice_takes_that_away():
    # Behind the pen by a delay it does not know, the operator steers along the path's direction at a point
    # the pen has passed: on the spiral's tight inner turn the pen drifts out of the curve.
    participant = draw_participants(1, 0)[0]
    half_width_mm = SPIRAL.path_width_m * 1000 / 2
    worst = {}
    for delay_s, practised in ((0.0, False), (0.1, False), (0.2, False), (0.2, True)):
        task = TracingTask(**{**_task().__dict__, "practised": practised})
        clock = SimulatedClock()
        operator = SimulatedOperator(participant, task, clock)
        times, tips = _trace(operator, clock, DelayedHandView(clock, delay_s=delay_s))
        assert operator.finished()
        worst[delay_s, practised] = _lateral_error_mm(task, tips, operator.trace.trace_start_s, times).max()
        if practised:  # it learned the lag: the view's delay and its own muscles' two stages (ms)
            learned_ms = operator._lag_sum / operator._lag_weight
            expected_ms = 1000 * (delay_s + 2 * participant.neuromuscular_tau_s)
            assert learned_ms == pytest.approx(expected_ms, abs=15)
    assert worst[0.0, False] < worst[0.1, False] < worst[0.2, False]
    assert worst[0.0, False] < half_width_mm < worst[0.2, False]  # inside the printed width, then out of it
    assert worst[0.2, True] < half_width_mm  # the expert's internal model holds the lag: it stays inside


# --- the kernels against the numpy code they replaced ----------------------------------------------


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
    task = dataclasses.replace(_task(ratio), practised=True)
    operator = SimulatedOperator(draw_participants(1, 3)[0], task, clock)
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
