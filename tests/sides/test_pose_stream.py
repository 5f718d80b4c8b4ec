"""The send-on-delta decision and the shared prediction, on scripted trajectories: exact counts."""

import math

import numpy as np
import pytest

from dualtwin.errors import ConfigError
from dualtwin.sides.pose_stream import (
    MAX_TARGET_ACCEL_M_S2,
    PREDICTION_HORIZON_S,
    FrameHistory,
    PoseStream,
    PoseStreamConfig,
    SendReason,
    frame_velocity,
    predict_position,
)

DOWN = np.array([0.0, 0.0, -1.0])
TICK_S = 0.001  # loop 1
POSE_PERIOD_S = 0.01  # the highest rate, 100 Hz


DEFAULT = PoseStreamConfig()


SMALL = "small"  # in run's sends: a keepalive that went as the small PoseKeepalive


def run(trajectory, ticks, config=DEFAULT, axis=lambda t: DOWN, discrete=lambda t: 0, small=False):
    """Drive a stream tick by tick at 1 kHz along trajectory(t); return [(tick, reason)] of the sends and
    the largest distance, over all ticks, between the trajectory and what the remote predicts. small: the
    remote acknowledges every full frame at once, so a keepalive goes small when `keepalive_small` says
    (its reason is SMALL then, and the prediction goes on from the last full frame)."""
    stream = PoseStream(config, min_interval_s=POSE_PERIOD_S)
    sends, worst = [], 0.0
    anchor = None
    history = FrameHistory()  # the remote's, over the frames it applied
    for i in range(ticks):
        t = i * TICK_S
        p = trajectory(t)
        reason = stream.decide(t, p, axis(t), discrete(t))
        if reason is SendReason.KEEPALIVE and small and stream.keepalive_small(t):
            stream.sent_keepalive(t)
            sends.append((i, SMALL))
        elif reason is not SendReason.NONE:
            send_us = round(t * 1e6)
            position = p.astype(np.float32).astype(float)  # as on the wire
            accel = np.zeros(3)
            velocity = history.velocity(position, send_us, accel_out=accel)
            history.push(position, send_us)
            anchor = (position, send_us, velocity, t, accel)
            stream.sent(t, send_us, position, axis(t), discrete(t))
            sends.append((i, reason))
        predicted = predict_position(anchor[0], anchor[2], t - anchor[3], accel_m_s2=anchor[4])
        worst = max(worst, float(np.linalg.norm(p - predicted)))
    return sends, worst


def test_a_still_pen_sends_only_keepalives_every_48_ms():
    sends, worst = run(lambda t: np.array([0.1, 0.0, 0.05]), 1000)
    assert [i for i, _ in sends] == list(range(0, 1000, 48))  # 0, 48, …, 960: 21 frames in 1 s
    assert sends[0][1] is SendReason.FIRST
    assert {r for _, r in sends[1:]} == {SendReason.KEEPALIVE}
    assert worst < 1e-8  # the float32 of the wire


def test_a_straight_line_needs_one_frame_for_the_velocity_then_keepalives():
    # 30 mm/s: 0.1 mm from the first frame's no-motion prediction after 3.3 ms, sent at the first tick
    # past the pose period (10 ms); from then on both sides predict the line exactly.
    speed = np.array([0.03, 0.0, 0.0])
    sends, worst = run(lambda t: np.array([0.1, 0.0, 0.05]) + speed * t, 1000)
    assert [(i, r) for i, r in sends[:3]] == [
        (0, SendReason.FIRST),
        (10, SendReason.POSITION),
        (58, SendReason.KEEPALIVE),
    ]
    assert [i for i, _ in sends[2:]] == list(range(58, 1000, 48))
    assert len(sends) == 22
    assert worst == pytest.approx(0.03 * 0.009, rel=1e-5)  # only before the second frame: 0.27 mm


def test_on_a_circle_the_remote_is_never_off_by_more_than_the_threshold_and_a_tick():
    radius, speed = 0.01, 0.02  # the demo spiral's pace on a tight 10 mm turn
    omega = speed / radius

    def circle(t):
        return np.array([radius * math.cos(omega * t), radius * math.sin(omega * t), 0.05])

    sends, worst = run(circle, 5000)
    after_start = [i for i, _ in sends if i > 20]
    threshold = PoseStreamConfig().position_threshold_m
    assert worst <= threshold + speed * POSE_PERIOD_S  # the threshold, and one pose period of motion at most
    assert 5 * 21 <= len(sends) <= 5 * 40  # keepalives and the corrections a 10 mm turn needs
    assert min(np.diff(after_start)) >= 10  # never faster than the pose rate
    assert max(np.diff([i for i, _ in sends])) <= 48  # never a longer gap than the keepalive


def test_a_still_pen_sends_every_other_keepalive_small():
    sends, worst = run(lambda t: np.array([0.1, 0.0, 0.05]), 1000, small=True)
    assert [i for i, _ in sends] == list(range(0, 1000, 48))  # the same times as with full keepalives
    # The first full frame 48 ms ago: small; 96 ms ago (full_refresh_s): full again.
    assert [r for _, r in sends[:5]] == [
        SendReason.FIRST,
        SMALL,
        SendReason.KEEPALIVE,
        SMALL,
        SendReason.KEEPALIVE,
    ]
    assert [r for _, r in sends[1::2]] == [SMALL] * 10
    assert worst < 1e-8


def test_on_a_line_the_small_keepalives_leave_the_prediction_on_the_last_full_frame():
    speed = np.array([0.03, 0.0, 0.0])
    sends, worst = run(lambda t: np.array([0.1, 0.0, 0.05]) + speed * t, 1000, small=True)
    assert sends[:5] == [
        (0, SendReason.FIRST),
        (10, SendReason.POSITION),
        (58, SMALL),  # exactly on frame 10's line
        (106, SendReason.KEEPALIVE),  # frame 10 is 96 ms old
        (154, SMALL),
    ]
    assert len(sends) == 22 and [r for _, r in sends].count(SMALL) == 10
    assert worst == pytest.approx(0.03 * 0.009, rel=1e-5)  # as with full keepalives


def test_on_a_wide_circle_small_keepalives_keep_the_remote_within_the_threshold_for_fewer_bytes():
    # 50 mm: 48 ms after a frame DT1 is 9 µm off its straight prediction, under half the threshold. (On the
    # tight 10 mm turn above it is 46 µm off by then: every keepalive goes full to re-anchor the line.)
    radius, speed = 0.05, 0.02
    omega = speed / radius

    def circle(t):
        return np.array([radius * math.cos(omega * t), radius * math.sin(omega * t), 0.05])

    full, _ = run(circle, 5000)
    sends, worst = run(circle, 5000, small=True)
    threshold = PoseStreamConfig().position_threshold_m
    assert worst <= threshold + speed * POSE_PERIOD_S
    assert max(np.diff([i for i, _ in sends])) <= 48  # the remote's watchdog sees the same stream
    small = [r for _, r in sends].count(SMALL)
    assert small > 0
    # Sealed, 46 B a full frame and 31 B a small keepalive: fewer bytes than every keepalive full.
    assert (len(sends) - small) * 46 + small * 31 < len(full) * 46


def test_a_keepalive_goes_full_while_dt1_is_off_the_prediction_by_more_than_half_the_threshold():
    stream = PoseStream(DEFAULT, min_interval_s=POSE_PERIOD_S)
    assert not stream.keepalive_small(0.0)  # nothing sent yet
    p = np.array([0.1, 0.0, 0.05])
    stream.sent(0.0, 0, p, DOWN, 0)
    off = p + [0.6 * DEFAULT.position_threshold_m, 0, 0]
    assert stream.decide(0.048, off, DOWN, 0) is SendReason.KEEPALIVE and not stream.keepalive_small(0.048)
    near = p + [0.4 * DEFAULT.position_threshold_m, 0, 0]
    assert stream.decide(0.048, near, DOWN, 0) is SendReason.KEEPALIVE and stream.keepalive_small(0.048)
    stream.sent_keepalive(0.048)
    assert stream.decide(0.095, near, DOWN, 0) is SendReason.NONE  # 47 ms since the small keepalive
    assert stream.decide(0.096, near, DOWN, 0) is SendReason.KEEPALIVE and not stream.keepalive_small(0.096)
    stream.reset()
    assert not stream.keepalive_small(0.2)


def test_a_discrete_change_is_sent_at_the_next_pose_period():
    sends, _ = run(lambda t: np.zeros(3), 100, discrete=lambda t: 1 if t >= 0.0305 else 0)
    assert sends[:2] == [(0, SendReason.FIRST), (31, SendReason.DISCRETE)]
    sends, _ = run(lambda t: np.zeros(3), 100, discrete=lambda t: 1 if t >= 0.0045 else 0)
    assert sends[:2] == [(0, SendReason.FIRST), (10, SendReason.DISCRETE)]  # not before the pose period


def test_turning_the_pen_past_the_axis_threshold_sends():
    def tilted(t):  # 0.1°/ms from t = 20 ms: past 0.5° at 25.x ms
        angle = math.radians(max(t - 0.02, 0.0) * 100.0)
        return np.array([math.sin(angle), 0.0, -math.cos(angle)])

    sends, _ = run(lambda t: np.zeros(3), 40, axis=tilted)
    assert sends[:2] == [(0, SendReason.FIRST), (26, SendReason.AXIS)]


def test_frame_velocity_is_zero_across_a_gap_or_a_glitch_and_the_prediction_stops_at_the_horizon():
    a, b = np.zeros(3), np.array([0.001, 0.0, 0.0])
    np.testing.assert_allclose(frame_velocity(a, 0, b, 50_000), [0.02, 0, 0])
    np.testing.assert_allclose(frame_velocity(a, 0, b, 100_000), [0.01, 0, 0])  # one lost keepalive
    assert not frame_velocity(a, 0, b, 100_001).any()  # a gap
    assert not frame_velocity(a, 0, b, 1_000).any()  # 1 m/s: a jump, not a motion
    assert not frame_velocity(a, 5, b, 5).any()
    v = np.array([0.02, 0.0, 0.0])
    np.testing.assert_allclose(predict_position(a, v, 1.0), v * PREDICTION_HORIZON_S)
    np.testing.assert_allclose(predict_position(a, v, -1.0), a)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"position_threshold_m": 0.0},
        {"axis_threshold_deg": 20.0},
        {"keepalive_s": 0.2},
        {"keepalive_s": 0.0},
        {"full_refresh_s": 0.04},  # below the keepalive
        {"small_keepalive_error": 1.5},
    ],
)
def test_config_refuses_thresholds_out_of_range(kwargs):
    with pytest.raises(ConfigError):
        PoseStreamConfig(**kwargs)


def test_the_velocity_is_taken_over_20_ms_at_least_so_a_frame_10_ms_after_the_last_does_not_set_it_alone():
    history = FrameHistory()
    assert not history.velocity(np.zeros(3), 0).any()  # nothing kept: no motion
    history.push(np.zeros(3), 0)
    history.push(np.array([0.001, 0.0, 0.0]), 48_000)  # 48 ms later: 20.8 mm/s
    # 10 ms after that, 0.3 mm further (a jittered 30 mm/s): over the 58 ms since the first frame.
    v = history.velocity(np.array([0.0013, 0.0, 0.0]), 58_000)
    np.testing.assert_allclose(v, [0.0013 / 0.058, 0, 0])
    # 20 ms after the 48 ms frame: from it.
    np.testing.assert_allclose(history.velocity(np.array([0.0015, 0.0, 0.0]), 68_000), [0.025, 0, 0])
    history.clear()
    assert not history.velocity(np.ones(3), 100_000).any()


def test_a_parabola_through_three_frames_predicts_a_constant_acceleration_exactly():
    # x(t) = 0.02 t + ½ 0.1 t² (an accelerating hand), frames 48 ms apart, as keepalives go.
    def x(t):
        return np.array([0.02 * t + 0.05 * t * t, 0.0, 0.05])

    history = FrameHistory()
    for send_us in (0, 48_000):
        history.push(x(send_us / 1e6), send_us)
    accel = np.zeros(3)
    velocity = history.velocity(x(0.096), 96_000, accel_out=accel)
    np.testing.assert_allclose(accel, [0.1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(velocity, [0.02 + 0.1 * 0.096, 0, 0], atol=1e-12)
    for tau in (0.01, 0.05, PREDICTION_HORIZON_S):
        predicted = predict_position(x(0.096), velocity, tau, accel_m_s2=accel)
        np.testing.assert_allclose(predicted, x(0.096 + tau), atol=1e-12)


def test_a_slowing_target_is_predicted_to_stop_never_to_come_back():
    v, a = np.array([0.01, 0.0, 0.0]), np.array([-0.2, 0.0, 0.0])  # stops after 50 ms, 0.25 mm on
    stop = predict_position(np.zeros(3), v, 0.05, accel_m_s2=a)
    np.testing.assert_allclose(stop, [0.00025, 0, 0], atol=1e-15)
    np.testing.assert_allclose(predict_position(np.zeros(3), v, 0.09, accel_m_s2=a), stop, atol=1e-15)


def test_a_jolt_or_too_few_frames_leave_the_prediction_on_the_chord():
    history = FrameHistory()
    history.push(np.zeros(3), 0)
    accel = np.ones(3)
    # Two frames: no parabola, the chord's velocity and no acceleration.
    velocity = history.velocity(np.array([0.001, 0, 0]), 50_000, accel_out=accel)
    np.testing.assert_allclose(velocity, [0.02, 0, 0])
    assert not accel.any()
    history.push(np.array([0.001, 0, 0]), 50_000)
    # 20 mm/s, then 40 mm/s: 0.4 m/s² over the midpoints' 50 ms, above MAX_TARGET_ACCEL_M_S2 (a jolt).
    velocity = history.velocity(np.array([0.003, 0, 0]), 100_000, accel_out=accel)
    assert MAX_TARGET_ACCEL_M_S2 < 0.4
    np.testing.assert_allclose(velocity, [0.04, 0, 0])
    assert not accel.any()


def test_on_a_tight_circle_the_parabola_leaves_only_keepalives():
    radius, speed = 0.01, 0.02  # the demo spiral's pace on a 10 mm turn: 0.04 m/s² towards its centre
    omega = speed / radius

    def circle(t):
        return np.array([radius * math.cos(omega * t), radius * math.sin(omega * t), 0.05])

    sends, worst = run(circle, 5000)
    after_start = [reason for i, reason in sends if i > 200]
    assert set(after_start) == {SendReason.KEEPALIVE}  # the curvature is predicted: no correction needed
    assert worst <= PoseStreamConfig().position_threshold_m + speed * POSE_PERIOD_S
