"""RemoteSide in-process over the in-memory link, on a simulated clock: the pose filter, the watchdog,
resuming without a jump, the simulated robot's time under missed ticks; all exact."""

import numpy as np
import pytest

from dualtwin.link.messages import HoldReason, PoseFrame, PoseKeepalive, RobotState, decode, encode, now_us
from dualtwin.link.netem import loopback_pair
from dualtwin.robot.simulated import SimulatedUR3
from dualtwin.runtime.clock import SimulatedClock
from dualtwin.runtime.deadline import DeadlineLoop
from dualtwin.sides.remote import RemoteConfig, RemoteSide
from fakes.clock_peer import sync_clocks

DOWN = (0.0, 1.0, 0.0, 0.0)  # pen pointing down: 180° about x
SERVO_TICK_S = 0.002
# Off the 2 ms tick grid, so the tick that holds is unambiguous: the first one more than 101 ms after
# the last pose, 102 ms after it.
LINK_TIMEOUT_MS = 101.0


@pytest.fixture
def unsynced_link():
    """A started remote side and the operator's end of its link: no datagram has passed yet."""
    operator_end, remote_end = loopback_pair()
    robot = SimulatedUR3()
    side = RemoteSide(
        RemoteConfig(link_timeout_ms=LINK_TIMEOUT_MS), remote_end, robot, clock=SimulatedClock(10.0)
    )
    side.start()
    yield side, operator_end
    robot.close()


@pytest.fixture
def link(unsynced_link):
    """The same once the remote has estimated the operator's clock (5 servo ticks of heartbeats)."""
    side, operator_end = unsynced_link
    sync_clocks(operator_end, side.clock, side.tick)
    return side, operator_end


@pytest.fixture
def prediction_link():
    """A synced link whose remote aims RMPflow at the prediction as it is (`shape_target` off): the tests
    of the prediction's exact values (the shaper after it: tests/sides/test_target_shaper.py)."""
    operator_end, remote_end = loopback_pair()
    robot = SimulatedUR3()
    config = RemoteConfig(link_timeout_ms=LINK_TIMEOUT_MS, shape_target=False)
    side = RemoteSide(config, remote_end, robot, clock=SimulatedClock(10.0))
    side.start()
    sync_clocks(operator_end, side.clock, side.tick)
    yield side, operator_end
    robot.close()


def pose(seq, position, clock, sent_us=None, orientation=DOWN, **flags):
    return encode(
        PoseFrame(
            seq=seq,
            send_time_us=now_us(clock) if sent_us is None else sent_us,
            position_m=tuple(position),
            orientation=orientation,
            **({"deadman_held": True} | flags),
        )
    )


def follow(side, op, loop, seq, ticks, target=None, every=5):
    """Stream poses at 100 Hz (every 5th servo tick) at target (the home tip if None); return the next seq."""
    target = home_tip(side) if target is None else target
    for k in range(ticks):
        loop.wait()
        if k % every == 0:
            op.send(pose(seq, target, side.clock))
            seq += 1
        side.tick()
    return seq


def last_state(op):
    state = None
    while (data := op.recv(0.0)) is not None:
        message = decode(data)
        if isinstance(message, RobotState):
            state = message
    return state


def home_tip(side):
    return side.rmp.tip_position().copy()


def test_duplicate_old_and_stale_poses_are_dropped(link):
    side, op = link
    tip = home_tip(side)
    op.send(pose(10, tip, side.clock))
    op.send(pose(10, tip, side.clock))  # duplicate
    op.send(pose(9, tip, side.clock))  # out of order
    op.send(pose(11, tip, side.clock, sent_us=now_us(side.clock) - 2_000_000))  # sent 2 s ago: stale
    op.send(b"\x01\x02garbage")
    side.tick()
    s = side.stats
    assert (s.pose_frames_received, s.pose_frames_applied) == (4, 1)
    assert s.dropped_duplicate_or_old == 2 and s.dropped_stale == 1 and s.bad_datagrams == 1
    # The robot state goes back to the sender once it has spoken.
    state = last_state(op)
    assert isinstance(state, RobotState) and not state.watchdog_holding


def test_watchdog_holds_at_the_first_tick_past_the_timeout_and_resumes_only_near_the_robot(link):
    side, op = link
    tip = home_tip(side)
    loop = DeadlineLoop(500.0, side.clock)
    seq = 0
    # Stream a slow move (10 mm/s along +x) for 0.4 s at 100 Hz, then fall silent.
    for k in range(200):
        loop.wait()
        if k % 5 == 0:
            op.send(pose(seq, tip + [0.01 * k / 500, 0, 0], side.clock))
            seq += 1
        side.tick()
    assert not side.stats.holding
    last_target = side.rmp.tip_position().copy()
    for _ in range(100):  # 0.2 s of silence
        loop.wait()
        side.tick()
    assert side.stats.holding and side.stats.watchdog_holds == 1
    # Held at the first servo tick more than link_timeout_ms after the tick that applied the last pose.
    assert side.stats.hold_delays_s == [pytest.approx(0.102, abs=1e-9)]
    truth = side.robot.world.ground_truth  # evaluation only
    for _ in range(100):  # let the servoj smoothing bring it to rest
        loop.wait()
        side.tick()
    rest = truth.tool_tip_pose().position
    for _ in range(100):
        loop.wait()
        side.tick()
    assert np.linalg.norm(truth.tool_tip_pose().position - rest) < 1e-4  # still (settling creep only)
    # A fresh pose far from the held robot is refused; one near it resumes.
    op.send(pose(seq, last_target + [0.03, 0, 0], side.clock))
    seq += 1
    side.tick()
    assert side.stats.holding and side.stats.rejected_far_after_hold == 1
    before = truth.tool_tip_pose().position
    steps = []
    for k in range(150):
        loop.wait()
        if k % 5 == 0:
            op.send(pose(seq, last_target + [0.002 + 0.01 * k / 500, 0, 0], side.clock))
            seq += 1
        side.tick()
        now = truth.tool_tip_pose().position
        steps.append(np.linalg.norm(now - before))
        before = now
    assert not side.stats.holding
    assert max(steps) < 2e-4  # no jump: under 0.2 mm per 2 ms tick (10 mm/s moves 0.02 mm)
    assert np.linalg.norm(truth.tool_tip_pose().position - rest) > 0.001  # and it moves again


def test_robot_waits_for_the_first_pose(unsynced_link):
    side, _ = unsynced_link
    truth = side.robot.world.ground_truth  # evaluation only
    start = truth.tool_tip_pose().position
    for _ in range(50):
        side.tick()
    assert side.stats.holding and side.stats.watchdog_holds == 0
    assert np.linalg.norm(side.robot.world.ground_truth.tool_tip_pose().position - start) < 1e-4  # sag only
    assert side.stats.robot_states_sent == 0  # nothing was sent: no peer to answer


def test_a_simulated_robots_time_keeps_to_the_loops_clock_when_servo_ticks_are_missed(unsynced_link):
    side, _ = unsynced_link
    robot = side.robot
    stalls = 0

    def stall(s):  # every 50th tick takes 9 ms: the next deadline is 7 ms late, 3 periods are skipped
        nonlocal stalls
        if s.stats.ticks % 50 == 0:
            side.clock.advance(0.009)
            stalls += 1

    start_s, robot_start_s = side.clock.now(), robot.time_s
    stats = side.run(1.0, on_tick=stall)
    assert stalls > 0 and stats.missed_ticks == 3 * stalls
    # A real robot's time goes on while the loop is late; so does the simulation's: it advanced by every
    # scheduled period, the skipped ones too, and is within one period of the loop's clock.
    robot_elapsed_s = robot.time_s - robot_start_s
    assert robot_elapsed_s == pytest.approx((stats.ticks + stats.missed_ticks) * SERVO_TICK_S, abs=1e-9)
    assert abs(robot_elapsed_s - (side.clock.now() - start_s)) <= SERVO_TICK_S + 1e-9


def test_a_stall_longer_than_a_servo_target_may_stand_is_time_the_simulated_robot_lets_pass(unsynced_link):
    from dualtwin.robot.driver import MAX_SERVO_DT_S

    side, _ = unsynced_link
    robot = side.robot
    stalled = []

    def stall(s):  # one tick takes 25 s (a suspended process): more than one target may stand
        if not stalled:
            side.clock.advance(25.0)
            stalled.append(s.stats.ticks)

    robot_start_s = robot.time_s
    stats = side.run(26.0, on_tick=stall)
    assert 2 * MAX_SERVO_DT_S < 25.0  # three catch-up steps
    assert not side.faulted and stats.missed_ticks == 12498  # 25 s of 2 ms periods, less the tick's own
    robot_elapsed_s = robot.time_s - robot_start_s
    assert robot_elapsed_s == pytest.approx((stats.ticks + stats.missed_ticks) * SERVO_TICK_S, abs=1e-6)


def test_releasing_the_deadman_holds_at_once_and_engaging_needs_the_pen_axis_within_5_degrees(link):
    side, op = link
    loop = DeadlineLoop(500.0, side.clock)
    tip = home_tip(side)
    seq = follow(side, op, loop, 0, 50)
    assert not side.stats.holding
    op.send(pose(seq, tip, side.clock, deadman_held=False))
    seq += 1
    loop.wait()
    side.tick()  # the very tick that took the frame holds
    assert side.stats.holding and side.stats.hold_reason == "deadman" and side.stats.deadman_holds == 1
    state = last_state(op)
    assert state.watchdog_holding and state.hold_reason is HoldReason.DEADMAN
    # The link is alive meanwhile: released frames keep the watchdog quiet.
    for k in range(100):
        loop.wait()
        if k % 5 == 0:
            op.send(pose(seq, tip, side.clock, deadman_held=False))
            seq += 1
        side.tick()
    assert side.stats.watchdog_holds == 0 and side.stats.hold_reason == "deadman"
    # Held again, at the right place, but with the pen tilted 8° from the held axis: refused.
    c, s8 = np.cos(np.radians(4.0)), np.sin(np.radians(4.0))  # half-angles: 8° about y, then pen down
    tilted = (-s8 * 0.0 + 0.0, c, 0.0, s8)  # DOWN (180° about x) followed by 8° about the world y axis
    tilted = tuple(np.array(tilted) / np.linalg.norm(tilted))
    op.send(pose(seq, tip, side.clock, orientation=tilted))
    seq += 1
    loop.wait()
    side.tick()
    assert side.stats.holding and side.stats.rejected_axis_after_hold == 1
    seq = follow(side, op, loop, seq, 10)  # pen axis as held: resumes
    assert not side.stats.holding and side.stats.hold_reason == ""


def test_an_operator_fault_stops_the_robot_and_the_side_ends(link):
    side, op = link
    loop = DeadlineLoop(500.0, side.clock)
    seq = follow(side, op, loop, 0, 50, target=home_tip(side) + [0.02, 0, 0])  # moving towards +x
    op.send(pose(seq, home_tip(side), side.clock, operator_fault=True))
    loop.wait()
    side.tick()
    assert side.faulted and side.stats.fault == "the operator side reported a fault"
    assert side.stats.hold_reason == "fault"
    state = last_state(op)
    assert state.fault and state.hold_reason is HoldReason.FAULT
    truth = side.robot.world.ground_truth  # evaluation only: stop() brought it to rest
    speed = np.abs(side.robot.read_joints().velocity_rad_s).max()
    assert speed < 0.01
    before = truth.tool_tip_pose().position
    ticks = side.stats.ticks
    side.tick()  # a faulted side ticks no more
    assert side.stats.ticks == ticks and np.array_equal(truth.tool_tip_pose().position, before)
    assert side.run(1.0).ticks == ticks  # and its loop ends at once


def test_a_non_finite_rmpflow_target_and_a_driver_error_are_fatal_faults(link, monkeypatch):
    side, op = link
    loop = DeadlineLoop(500.0, side.clock)
    follow(side, op, loop, 0, 20)
    monkeypatch.setattr(side.rmp, "step", lambda dt: np.full(6, np.nan))
    loop.wait()
    side.tick()
    assert side.faulted and side.stats.fault.startswith("RMPflow returned a non-finite joint target")


def test_a_driver_error_in_the_tick_is_a_fatal_fault_not_an_exception(link, monkeypatch):
    side, op = link
    loop = DeadlineLoop(500.0, side.clock)
    follow(side, op, loop, 0, 20)

    def broken(q, dt):
        raise RuntimeError("controller connection lost")

    monkeypatch.setattr(side.robot, "servo", broken)
    loop.wait()
    side.tick()
    assert side.faulted
    assert side.stats.fault == "RuntimeError in the servo tick: controller connection lost"


def test_perception_falling_behind_holds_and_it_resumes_when_frames_come_again(link):
    side, op = link
    loop = DeadlineLoop(500.0, side.clock)
    side.watch_perception()
    tip, seq = home_tip(side), 0
    for k in range(800):  # 1.6 s: a frame every 0.1 s for 0.4 s, then none
        loop.wait()
        if k < 200 and k % 50 == 0:
            side.perception_frame()
        if k % 5 == 0:
            op.send(pose(seq, tip, side.clock))
            seq += 1
        side.tick()
        # Held at the first tick 1 s after the last frame (tick 150; the tick at exactly 1 s may go either
        # way in floating point).
        if k != 650:
            assert side.stats.holding == (k > 650)
    assert side.stats.holding and side.stats.hold_reason == "perception" and side.stats.perception_holds == 1
    seq = follow(side, op, loop, seq, 20)
    assert side.stats.holding  # poses alone do not clear it
    side.perception_frame()
    follow(side, op, loop, seq, 10)
    assert not side.stats.holding and side.stats.perception_holds == 1


def test_the_remote_sends_its_limits_at_the_start_of_a_session_and_every_second(unsynced_link):
    from dualtwin.link.messages import SafetyLimits

    side, op = unsynced_link
    sync_clocks(op, side.clock, side.tick)  # heartbeats only: the first state follows the first pose
    loop = DeadlineLoop(500.0, side.clock)
    received = []
    seq = 0
    for k in range(1100):  # 2.2 s
        loop.wait()
        if k % 5 == 0:
            op.send(pose(seq, home_tip(side), side.clock))
            seq += 1
        side.tick()
        while (data := op.recv(0.0)) is not None:
            if isinstance(message := decode(data), SafetyLimits):
                received.append((k, message))
    assert [k for k, _ in received] == [0, 500, 1000]  # at the first state, then every second
    limits = received[0][1]
    assert limits.fence_box_m == tuple(np.float32(v) for v in (-0.15, 0.15, -0.11, 0.11, -0.005, 0.15))
    assert limits.tip_speed_m_s == pytest.approx(0.25) and limits.contact_force_n == pytest.approx(5.0)


def test_poses_far_outside_the_fence_at_10_m_s_leave_the_robot_inside_at_the_speed_limit(link):
    side, op = link
    loop = DeadlineLoop(500.0, side.clock)
    truth = side.robot.world.ground_truth  # evaluation only
    seq = follow(side, op, loop, 0, 20)
    rng = np.random.default_rng(7)
    tips = []
    for k in range(1500):  # 3 s of a target jumping across and beyond the fence
        loop.wait()
        if k % 5 == 0:
            target = rng.uniform([-0.6, -0.5, -0.2], [0.6, 0.5, 0.5])
            op.send(pose(seq, target, side.clock))
            seq += 1
        side.tick()
        tips.append(truth.tool_tip_pose().position.copy())
    tips = np.array(tips)
    lower, upper = np.array([-0.15, -0.11, -0.005]), np.array([0.15, 0.11, 0.15])
    outside = np.maximum(lower - tips, 0) + np.maximum(tips - upper, 0)
    assert outside.max() < 0.001  # never more than 1 mm outside
    speed = np.linalg.norm(np.diff(tips, axis=0), axis=1) / SERVO_TICK_S
    assert speed.max() <= 0.25 * 1.05
    assert side.stats.safety_interventions > 100 and not side.faulted
    by_rule = side.stats.safety_by_rule  # which rules acted, adding up to the total
    assert {"fence", "accel"} <= set(by_rule) and sum(by_rule.values()) == side.stats.safety_interventions
    state = last_state(op)
    assert state.safety_limited and 100 < state.safety_interventions <= side.stats.safety_interventions


def test_between_frames_the_target_is_predicted_along_the_last_two_frames_and_a_new_frame_never_steps_it(
    prediction_link,
):
    from dualtwin.sides.pose_stream import CORRECTION_FADE_S

    side, op = prediction_link
    clock = side.clock
    a = home_tip(side)
    b = a + np.array([50e-6, -20e-6, 0.0])  # 50 ms later: 1 mm/s, -0.4 mm/s
    sent_a = now_us(clock)
    op.send(pose(0, a, clock, sent_us=sent_a))
    side.tick()
    assert not side.stats.holding
    for _ in range(25):  # 50 ms without a frame: the first frame predicts no motion
        clock.advance(SERVO_TICK_S)
        side.tick()
    np.testing.assert_allclose(side.rmp._target_pos, np.float32(a), atol=1e-9)
    op.send(pose(1, b, clock, sent_us=sent_a + 50_000))
    side.tick()  # the new frame's prediction starts where the last one's had got to: still a
    np.testing.assert_allclose(side.rmp._target_pos, np.float32(a), atol=1e-9)
    b32, a32 = np.float32(b).astype(float), np.float32(a).astype(float)
    velocity = (b32 - a32) / 0.05
    for k in range(1, 45):  # up to 90 ms after it (the watchdog holds at 102 ms)
        clock.advance(SERVO_TICK_S)
        side.tick()
        tau = k * SERVO_TICK_S
        expected = b32 + velocity * tau + (a32 - b32) * np.exp(-tau / CORRECTION_FADE_S)
        np.testing.assert_allclose(side.rmp._target_pos, expected, atol=1e-12)
        np.testing.assert_allclose(side.rmp._target_vel, velocity, atol=1e-12)
    assert side.stats.safety_interventions == 0 and not side.stats.holding


def test_a_frame_that_came_late_is_predicted_from_its_send_time_without_a_step(prediction_link):
    from dualtwin.sides.pose_stream import CORRECTION_FADE_S
    from dualtwin.sides.remote import TRANSIT_FLOOR_CREEP

    side, op = prediction_link
    clock = side.clock
    a = home_tip(side)
    b = a + np.array([50e-6, 0.0, 0.0])
    sent_a = now_us(clock)
    op.send(pose(0, a, clock, sent_us=sent_a))
    side.tick()
    for _ in range(27):  # b, sent 50 ms after a, comes 4 ms later than a's transit
        clock.advance(SERVO_TICK_S)
        side.tick()
    op.send(pose(1, b, clock, sent_us=sent_a + 50_000))
    side.tick()
    np.testing.assert_allclose(side.rmp._target_pos, np.float32(a), atol=1e-9)  # no step
    a32, b32 = np.float32(a).astype(float), np.float32(b).astype(float)
    velocity = (b32 - a32) / 0.05
    late_s = 0.004 - 0.054 * TRANSIT_FLOOR_CREEP  # the least transit (a's) crept up meanwhile
    correction = a32 - (b32 + velocity * late_s)
    for k in range(1, 20):
        clock.advance(SERVO_TICK_S)
        side.tick()
        tau = k * SERVO_TICK_S
        expected = b32 + velocity * (tau + late_s) + correction * np.exp(-tau / CORRECTION_FADE_S)
        np.testing.assert_allclose(side.rmp._target_pos, expected, atol=1e-9)  # send times are whole µs


def test_until_it_has_estimated_the_operators_clock_every_pose_is_dropped_and_the_robot_held(unsynced_link):
    side, op = unsynced_link
    loop = DeadlineLoop(500.0, side.clock)
    follow(side, op, loop, 0, 100)  # 20 poses, no heartbeat
    s = side.stats
    assert (s.pose_frames_received, s.dropped_no_clock_offset, s.pose_frames_applied) == (20, 20, 0)
    assert s.holding and s.hold_reason == "link" and s.watchdog_holds == 0
    # It answers with heartbeats only, and waits for the operator's.
    assert s.robot_states_sent == 0 and last_state(op) is None
    assert s.heartbeats_sent == 1 and s.heartbeats_received == 0


def test_a_pose_from_the_future_beyond_half_the_rtt_plus_the_margin_is_stale(link):
    side, op = link
    # Over the loopback link the estimate's round trip is 0: the tolerance is the 5 ms margin exactly.
    assert (side.stats.clock_offset_ms, side.stats.clock_rtt_ms) == (0.0, 0.0)
    tip = home_tip(side)
    now = now_us(side.clock)
    op.send(pose(1, tip, side.clock, sent_us=2**63 - 1))  # forged far in the future
    op.send(pose(2, tip, side.clock, sent_us=2**64 - 1))
    op.send(pose(3, tip, side.clock, sent_us=now + 5_001))
    side.tick()
    s = side.stats
    assert (s.dropped_from_future, s.dropped_stale, s.pose_frames_applied) == (3, 3, 0)
    op.send(pose(4, tip, side.clock, sent_us=now + 5_000))  # within the tolerance
    side.tick()
    assert (s.dropped_from_future, s.pose_frames_applied) == (3, 1) and not s.holding


def test_a_servo_tick_takes_in_a_bounded_number_of_datagrams_so_a_flood_cannot_hold_it(link):
    from dualtwin.sides.remote import MAX_DATAGRAMS_PER_TICK

    side, op = link
    for _ in range(3 * MAX_DATAGRAMS_PER_TICK):
        op.send(b"\x01\x02garbage")
    op.send(pose(10, home_tip(side), side.clock))  # behind the flood
    side.tick()
    assert side.stats.bad_datagrams == MAX_DATAGRAMS_PER_TICK and side.stats.pose_frames_received == 0
    side.tick()
    side.tick()
    assert side.stats.bad_datagrams == 3 * MAX_DATAGRAMS_PER_TICK and side.stats.pose_frames_received == 0
    side.tick()  # the fourth tick reaches the pose: late, never lost
    assert side.stats.pose_frames_received == 1 and side.stats.pose_frames_applied == 1


def keepalive(seq, based_on, clock, sent_us=None, **flags):
    return encode(
        PoseKeepalive(
            seq=seq,
            send_time_us=now_us(clock) if sent_us is None else sent_us,
            based_on_seq=based_on,
            **({"deadman_held": True} | flags),
        )
    )


def test_keepalives_keep_the_watchdog_quiet_and_the_prediction_going_and_name_their_seq_as_applied(
    prediction_link,
):
    side, op = prediction_link
    clock = side.clock
    loop = DeadlineLoop(500.0, clock)
    a = home_tip(side)
    b = a + np.array([50e-6, 0.0, 0.0])  # 50 ms later: 1 mm/s along x
    sent_a = now_us(clock)
    op.send(pose(0, a, clock, sent_us=sent_a))
    side.tick()
    for _ in range(25):
        loop.wait()
        side.tick()
    op.send(pose(1, b, clock, sent_us=sent_a + 50_000))
    # 0.3 s of keepalives every 48 ms (24 servo ticks), all based on frame 1: no full frame after it.
    targets = []
    seq = 2
    for k in range(150):
        loop.wait()
        if k % 24 == 23:
            op.send(keepalive(seq, 1, clock))
            seq += 1
        side.tick()
        targets.append(side.rmp._target_pos.copy())
    s = side.stats
    assert not s.holding and s.watchdog_holds == 0  # 300 ms of keepalives, no pose: the link is alive
    assert (s.pose_keepalives_received, s.pose_keepalives_applied, s.pose_keepalives_unmatched) == (6, 6, 0)
    assert last_state(op).applied_pose_seq == 7  # the newest keepalive: the robot follows its frame's line
    # The target went along frame 1's velocity for the horizon (100 ms) and then waited: never further.
    b32, a32 = np.float32(b).astype(float), np.float32(a).astype(float)
    np.testing.assert_allclose(targets[-1], b32 + (b32 - a32) / 0.05 * 0.1, atol=1e-10)  # float times
    # Waiting since 100 ms after frame 1 (by 200 ms the correction from frame 0 has faded below 1e-15 m).
    np.testing.assert_allclose(targets[-1], targets[99], atol=1e-14)


def test_a_released_deadman_in_a_keepalive_holds_at_once_and_keepalives_never_resume(link):
    side, op = link
    loop = DeadlineLoop(500.0, side.clock)
    tip = home_tip(side)
    seq = follow(side, op, loop, 0, 50)  # poses 0..9
    op.send(keepalive(seq, seq - 1, side.clock, deadman_held=False))
    seq += 1
    loop.wait()
    side.tick()  # the very tick that took the keepalive holds
    assert side.stats.holding and side.stats.hold_reason == "deadman" and side.stats.deadman_holds == 1
    target = side.rmp._target_pos.copy()
    # Held: keepalives with the deadman held again, at the held tip's frame, keep the link alive but never
    # resume (a full frame near the held tip must) and never move the target.
    for k in range(200):
        loop.wait()
        if k % 24 == 0:
            op.send(keepalive(seq, 9, side.clock))
            seq += 1
        side.tick()
    assert side.stats.holding and side.stats.hold_reason == "deadman" and side.stats.watchdog_holds == 0
    np.testing.assert_array_equal(side.rmp._target_pos, target)
    assert side.stats.pose_keepalives_applied == 0
    op.send(pose(seq, tip, side.clock))  # a full frame at the held tip resumes
    loop.wait()
    side.tick()
    assert not side.stats.holding


def test_a_keepalive_after_a_lost_frame_keeps_the_link_alive_without_naming_its_seq(link):
    side, op = link
    loop = DeadlineLoop(500.0, side.clock)
    seq = follow(side, op, loop, 0, 50)  # poses 0..9 applied
    # Frame 10 is lost; the keepalives name it: the remote's prediction is frame 9's.
    for k in range(120):
        loop.wait()
        if k % 24 == 0:
            op.send(keepalive(seq + 1 + k // 24, seq, side.clock))
        side.tick()
    s = side.stats
    assert not s.holding and s.watchdog_holds == 0
    assert (s.pose_keepalives_applied, s.pose_keepalives_unmatched) == (0, 5)
    assert last_state(op).applied_pose_seq == 9  # the operator sees frame 10 was not taken: it sends full


def test_an_operator_fault_in_a_keepalive_stops_the_robot(link):
    side, op = link
    loop = DeadlineLoop(500.0, side.clock)
    seq = follow(side, op, loop, 0, 20)
    op.send(keepalive(seq, seq - 1, side.clock, operator_fault=True))
    side.tick()
    assert side.faulted and side.stats.fault == "the operator side reported a fault"


def test_stale_future_duplicate_and_old_keepalives_are_dropped(link):
    side, op = link
    loop = DeadlineLoop(500.0, side.clock)
    seq = follow(side, op, loop, 0, 50)  # poses 0..9
    now = now_us(side.clock)
    op.send(keepalive(seq, 9, side.clock, sent_us=now - 2_000_000))  # sent 2 s ago: stale
    op.send(keepalive(seq, 9, side.clock, sent_us=now + 2_000_000))  # 2 s in the future
    op.send(keepalive(5, 4, side.clock, deadman_held=False))  # older than pose 9: never holds
    op.send(pose(seq, home_tip(side), side.clock))
    op.send(keepalive(seq, seq - 1, side.clock, deadman_held=False))  # the pose's own seq: a duplicate
    side.tick()
    s = side.stats
    assert s.dropped_stale == 2 and s.dropped_from_future == 1 and s.dropped_duplicate_or_old == 2
    assert not s.holding and s.pose_keepalives_received == 4 and s.pose_keepalives_applied == 0
    # A stale keepalive does not keep the link alive: the watchdog holds 102 ms after pose 10.
    for k in range(60):
        loop.wait()
        if k % 10 == 0:
            op.send(keepalive(seq + 1 + k, seq, side.clock, sent_us=now_us(side.clock) - 2_000_000))
        side.tick()
    assert s.holding and s.watchdog_holds == 1
