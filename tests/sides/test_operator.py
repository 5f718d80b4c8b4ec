"""OperatorSide in-process: DT1 follows the stylus through the mapping, and its contact pushes back."""

import numpy as np
import pytest

from dualtwin.haptics.device import BUTTON_CLUTCH, HapticState
from dualtwin.haptics.shm import HapticChannel
from dualtwin.link.messages import RobotState
from dualtwin.link.netem import loopback_pair
from dualtwin.sides.operator import OperatorConfig, OperatorSide

LEVEL = np.array([1.0, 0.0, 0.0, 0.0])


@pytest.fixture
def rig():
    operator_end, _remote_end = loopback_pair()
    with HapticChannel.create() as channel:
        yield channel, operator_end


def make_side(rig, scaling="normal", fixed_rate=False):
    channel, transport = rig
    channel.write_state(HapticState(np.zeros(3), LEVEL, 0, 0.0))
    side = OperatorSide(OperatorConfig(scaling=scaling, fixed_rate=fixed_rate), transport, channel)
    side.calibrate()
    return side


def hold(side, channel, position, buttons=0, ticks=800, t0=[0.0]):  # noqa: B006 (a shared clock)
    for _ in range(ticks):
        t0[0] += 0.001
        channel.write_state(HapticState(np.asarray(position, float), LEVEL, buttons, t0[0]))
        side.tick()
    return side.twin.tool_tip_pose().position.copy()


def test_micro_scaling_moves_dt1_10_mm_for_13_mm_of_stylus(rig):
    channel, _ = rig
    side = make_side(rig, "micro")
    start = hold(side, channel, [0, 0, 0])
    moved = hold(side, channel, [0.013, 0, 0], ticks=1500)
    np.testing.assert_allclose(moved - start, [0.010, 0, 0], atol=3e-4)


def test_clutch_held_stylus_moves_nothing_and_release_does_not_jump(rig):
    channel, _ = rig
    side = make_side(rig)
    start = hold(side, channel, [0, 0, 0])
    during = hold(side, channel, [0.02, -0.01, 0.0], buttons=BUTTON_CLUTCH, ticks=800)
    np.testing.assert_allclose(during, start, atol=2e-4)
    after = hold(side, channel, [0.02, -0.01, 0.0], ticks=400)  # released where the hand now is
    np.testing.assert_allclose(after, start, atol=2e-4)
    moved = hold(side, channel, [0.03, -0.01, 0.0], ticks=1200)
    np.testing.assert_allclose(moved - start, [0.01, 0, 0], atol=3e-4)


def test_pressing_dt1s_pen_5_mm_into_the_table_pushes_the_stylus_up_within_limits(rig):
    channel, _ = rig
    side = make_side(rig)
    tip_z = side.twin.tool_tip_pose().position[2]
    hold(side, channel, [0, 0, -(tip_z - 0.02)], ticks=1500)  # 2 cm above the table: free
    free, _ = channel.read_force()
    np.testing.assert_allclose(free, 0.0, atol=1e-9)
    hold(side, channel, [0, 0, -(tip_z + 0.005)], ticks=2000)  # 5 mm below the table top
    force, _ = channel.read_force()
    limits = side.force.config.limits
    assert force[2] > 0.3 and np.linalg.norm(force[:2]) < 0.2 * force[2]  # up, along +z
    assert np.linalg.norm(force) <= limits.continuous_force_n + 1e-9  # a steady press: the sustained level
    assert side.stats.contact_ticks > 1000
    assert 0 < side.stats.stylus_force_max_n <= limits.peak_force_n


def test_a_recording_starts_with_the_calibration_sample_so_a_replay_maps_the_hand_alike(rig, tmp_path):
    from dualtwin.haptics.replay import ReplayStylus, StylusRecorder

    channel, transport = rig
    channel.write_state(HapticState(np.array([0.0, 0.0, 0.04]), LEVEL, 0, 0.0))  # where the hand was
    side = OperatorSide(OperatorConfig(), transport, channel)
    side.recorder = StylusRecorder(tmp_path / "hand.csv")
    side.calibrate()
    channel.write_state(HapticState(np.array([0.0, 0.0, 0.01]), LEVEL, 0, 0.5))  # moved before loop 1
    side.tick()
    side.recorder.save()
    replay = ReplayStylus(tmp_path / "hand.csv")
    np.testing.assert_allclose(replay.sample_at(0.0)[0], [0.0, 0.0, 0.04])
    np.testing.assert_allclose(replay.sample_at(0.5)[0], [0.0, 0.0, 0.01])


def test_a_robot_at_dt1s_joints_reads_no_drift_while_dt1s_pen_presses(rig):
    channel, _ = rig
    side = make_side(rig)
    tip_z = side.twin.tool_tip_pose().position[2]
    hold(side, channel, [0, 0, -(tip_z + 0.003)], ticks=2000)  # DT1's pen pressed 3 mm into the table
    assert side.stats.contact_ticks > 1000
    given_m = side.twin.tool_tip_pose().position - side.twin.tool_tip_rest_position()
    assert given_m[2] > 1e-3  # the held pen gives: its tip sits over a millimetre above the rest tip
    joints = tuple(float(q) for q in side.twin.joint_positions())
    state = RobotState(seq=1, send_time_us=0, joint_positions_rad=joints, joint_velocities_rad_s=(0.0,) * 6)
    side._take_robot_state(state)
    assert side.stats.drift_mm < 1e-3  # a robot exactly where DT1 is (float32 joints on the wire): no drift


def robot_state_at(joints, applied_seq, seq=1, **flags):
    return RobotState(
        seq=seq,
        send_time_us=0,
        joint_positions_rad=tuple(float(q) for q in joints),
        applied_pose_seq=applied_seq,
        **flags,
    )


def test_the_drift_monitor_compares_the_robot_with_dt1_as_it_was_when_the_pose_was_sent(rig):
    channel, _ = rig
    side = make_side(rig)
    joints, t = [], [10.0]
    for k in range(1500):  # the hand moves 30 mm along x in 1.5 s: DT1 follows at 20 mm/s
        t[0] += 0.001
        channel.write_state(HapticState(np.array([0.02 * k / 1000, 0, 0]), LEVEL, 0, t[0]))
        side.tick()
        joints.append(side.twin.joint_positions().copy())
    seq = side._seq - 3  # a pose sent 20-30 ms ago
    sent_tick = int(side._seq_tick[seq % 1024])
    lag_ticks = round(side.config.drift_lag_s * side.config.loop_rate_hz)
    # A robot exactly where DT1 was drift_lag_s before it sent that pose: on its path, no drift.
    side._take_robot_state(robot_state_at(joints[sent_tick - lag_ticks], seq))
    # Within one tick of DT1's motion (0.02 mm at 20 mm/s): the tip is read before its step integrates.
    assert side.stats.drift_compensated_mm < 0.021
    assert side.stats.drift_mm > 1.0  # while it is well behind DT1 now
    assert side.stats.drift_alerts == 0
    # A robot 6 mm off that path: the operator is told, once per episode.
    off = joints[sent_tick - lag_ticks].copy()
    off[0] += 0.02  # 2e-2 rad of shoulder pan at ~0.3 m reach: ~6 mm sideways
    side._take_robot_state(robot_state_at(off, seq, seq=2))
    assert side.stats.drift_compensated_mm > 3.0 and side.stats.drift_alerts == 1
    assert "ROBOT OFF DT1" in side.progress_line(1.5)
    side._take_robot_state(robot_state_at(off, seq, seq=3))
    assert side.stats.drift_alerts == 1
    side._take_robot_state(robot_state_at(joints[sent_tick - lag_ticks], seq, seq=4))
    assert side.stats.drift_max_mm > 3.0 and "ROBOT OFF DT1" not in side.progress_line(1.5)


# Frames in 100 ms of a still stylus, in the 400 ms it falls silent (it stops after 200 ms), in 100 ms after:
# a fixed-rate stream sends every 10 ms; the send-on-delta one a keepalive every 48 ms, and its first
# frame at once when the samples come again.
@pytest.mark.parametrize("fixed_rate, frames", [(True, (10, 20, 10)), (False, (3, 4, 3))])
def test_a_silent_stylus_stops_the_pose_stream_and_samples_start_it_again(rig, fixed_rate, frames):
    from dualtwin.link.messages import PoseFrame, decode

    channel, _ = rig
    operator_end, remote_end = loopback_pair()
    channel.write_state(HapticState(np.zeros(3), LEVEL, 0, 0.0))
    from dualtwin.runtime.clock import SimulatedClock

    clock = SimulatedClock(5.0)
    side = OperatorSide(OperatorConfig(fixed_rate=fixed_rate), operator_end, channel, clock=clock)
    side.calibrate()

    def run(ticks, fresh):
        frames = 0
        for _ in range(ticks):
            clock.advance(0.001)
            if fresh:
                channel.write_state(HapticState(np.zeros(3), LEVEL, 0, clock.now()))
            side.tick()
            while (data := remote_end.recv(0.0)) is not None:
                frames += isinstance(decode(data), PoseFrame)
        return frames

    assert run(100, fresh=True) == frames[0]
    # The device falls silent: 200 ms of stale samples, then the stream stops.
    assert run(400, fresh=False) == frames[1]
    assert side.stats.pose_stream_stops == 1 and "NO STYLUS" in side.progress_line(0.3)
    assert run(100, fresh=True) == frames[2]


def test_a_fault_in_loop_1_is_sent_to_the_remote_before_it_propagates(rig):
    from dualtwin.link.messages import decode

    channel, _ = rig
    operator_end, remote_end = loopback_pair()
    channel.write_state(HapticState(np.zeros(3), LEVEL, 0, 0.0))
    side = OperatorSide(OperatorConfig(), operator_end, channel)
    side.calibrate()
    side.report_fault("the device loop raised")
    frames = []
    while (data := remote_end.recv(0.0)) is not None:
        frames.append(decode(data))
    assert len(frames) == 3 and all(f.operator_fault and not f.deadman_held for f in frames)
    assert side.stats.fault == "the device loop raised"


def test_the_pose_stream_says_what_the_deadman_says_and_a_touch_deadman_button_does_not_clutch(rig):
    from dualtwin.haptics.deadman import DeadmanConfig
    from dualtwin.haptics.device import BUTTON_CLUTCH
    from dualtwin.link.messages import PoseFrame, decode

    channel, _ = rig
    operator_end, remote_end = loopback_pair()
    channel.write_state(HapticState(np.zeros(3), LEVEL, 0, 0.0))
    config = OperatorConfig(deadman=DeadmanConfig(kind="touch", touch_button_mask=BUTTON_CLUTCH))
    side = OperatorSide(config, operator_end, channel)
    side.calibrate()

    def frames(position, buttons, ticks=300):
        out = []
        for _ in range(ticks):
            hold(side, channel, position, buttons=buttons, ticks=1)
            while (data := remote_end.recv(0.0)) is not None:
                if isinstance(message := decode(data), PoseFrame):
                    out.append(message)
        return out

    released = frames([0, 0, 0], buttons=0)
    assert released and not any(f.deadman_held for f in released)
    assert "DEADMAN RELEASED" in side.progress_line(0.3)
    start = side.twin.tool_tip_pose().position.copy()
    held = frames([0.01, 0, 0], buttons=BUTTON_CLUTCH, ticks=1500)  # the deadman button, not the clutch
    assert all(f.deadman_held and not f.clutch_engaged for f in held)
    moved = side.twin.tool_tip_pose().position - start
    np.testing.assert_allclose(moved, [0.01, 0, 0], atol=3e-4)  # the hand moved DT1: no clutch
    side.close()


def test_the_remotes_fence_stops_dt1_and_is_felt_as_a_wall(rig):
    from dualtwin.link.messages import SafetyLimits

    channel, _ = rig
    side = make_side(rig)
    start = hold(side, channel, [0, 0, 0])
    limits = SafetyLimits(
        fence_box_m=(-0.15, start[0] + 0.005, -0.11, 0.11, -0.005, 0.15),
        tip_speed_m_s=0.25,
        contact_force_n=5.0,
        tilt_cone_deg=30.0,
    )
    side._take_limits(limits)
    assert side.remote_fence is not None and side.remote_limits == limits
    hold(side, channel, [0.02, 0, 0], ticks=1500)  # the hand 15 mm beyond the fence (scaling 1:1)
    tip = side.twin.tool_tip_pose().position
    assert tip[0] < start[0] + 0.0055  # DT1 waits at the fence
    force, _ = channel.read_force()
    stylus_x = side.mapper.r_align.T @ np.array([1.0, 0, 0])  # the table's +x in the stylus frame
    assert force @ stylus_x < -0.3  # pushed back into the fence
    assert side.force.stats.wall_ticks > 1000


def test_a_hand_faster_than_the_remotes_tip_speed_drags_dt1_at_that_speed_and_feels_it(rig):
    from dualtwin.link.messages import SafetyLimits

    channel, _ = rig
    side = make_side(rig)
    hold(side, channel, [0, 0, 0])
    side._take_limits(
        SafetyLimits(
            fence_box_m=(-0.15, 0.15, -0.11, 0.11, -0.005, 0.15),
            tip_speed_m_s=0.1,
            contact_force_n=5.0,
            tilt_cone_deg=30.0,
        )
    )
    before = side._last_target.copy()
    hold(side, channel, [0.05, 0, 0], ticks=100)  # the hand jumps 5 cm: DT1's goal goes 0.1 m/s
    np.testing.assert_allclose(side._last_target - before, [0.01, 0, 0], atol=1e-9)
    force, _ = channel.read_force()
    stylus_x = side.mapper.r_align.T @ np.array([1.0, 0, 0])
    assert force @ stylus_x < -0.3  # held back
    hold(side, channel, [0.05, 0, 0], ticks=900)  # caught up: no wall
    np.testing.assert_allclose(side._last_target - before, [0.05, 0, 0], atol=1e-9)


def test_the_drift_monitor_ignores_poses_sent_while_the_robot_was_held(rig):
    channel, _ = rig
    side = make_side(rig, fixed_rate=True)  # a pose every 10 ticks, whatever the (real) clock says
    hold(side, channel, [0, 0, 0], ticks=200)
    seq = side._seq - 1
    far = side.twin.joint_positions().copy()
    far[0] += 0.05  # 15 mm off
    side._take_robot_state(robot_state_at(far, seq, seq=1, watchdog_holding=True))
    side._reengage_tool = None  # (the re-engage glide itself is not what this test is about)
    side._take_robot_state(robot_state_at(far, seq, seq=2))  # follows a pose sent before the hold was seen
    assert side.stats.drift_alerts == 0 and np.isnan(side.stats.drift_compensated_mm)
    hold(side, channel, [0, 0, 0], ticks=200)
    side._take_robot_state(robot_state_at(far, side._seq - 1, seq=3))  # a pose sent since: compared
    assert side.stats.drift_alerts == 1


def test_a_restarted_remote_whose_states_count_from_0_again_is_heard_after_a_silence(rig):
    from dualtwin.runtime.clock import SimulatedClock

    channel, _ = rig
    operator_end, _remote_end = loopback_pair()
    clock = SimulatedClock(3.0)
    channel.write_state(HapticState(np.zeros(3), LEVEL, 0, 0.0))
    side = OperatorSide(OperatorConfig(), operator_end, channel, clock=clock)
    side.calibrate()
    joints = side.twin.joint_positions()
    side._take_robot_state(robot_state_at(joints, 0, seq=5000))
    clock.advance(0.1)
    side._take_robot_state(robot_state_at(joints, 0, seq=3))  # late and old: dropped
    assert side.robot_state.seq == 5000
    clock.advance(0.5)  # the old remote fell silent; a new one starts its count again
    side._take_robot_state(robot_state_at(joints, 0, seq=0, watchdog_holding=True))
    assert side.robot_state.seq == 0 and side.stats.remote_holding


def test_a_keepalive_goes_small_only_once_a_robot_state_acknowledged_the_last_full_frame():
    from dualtwin.link.messages import PoseFrame, PoseKeepalive, decode
    from dualtwin.runtime.clock import SimulatedClock

    operator_end, remote_end = loopback_pair()
    with HapticChannel.create() as channel:
        channel.write_state(HapticState(np.zeros(3), LEVEL, 0, 0.0))
        clock = SimulatedClock(5.0)
        side = OperatorSide(OperatorConfig(), operator_end, channel, clock=clock)
        side.calibrate()
        joints = side.twin.joint_positions()

        def run(ticks):
            out = []
            for _ in range(ticks):
                clock.advance(0.001)
                channel.write_state(HapticState(np.zeros(3), LEVEL, 0, clock.now()))
                side.tick()
                while (data := remote_end.recv(0.0)) is not None:
                    out.append(decode(data))
            return [m for m in out if isinstance(m, PoseFrame | PoseKeepalive)]

        # No robot state yet: every keepalive a full frame (a lost frame is corrected one keepalive later).
        sent = run(200)
        assert sent and all(isinstance(m, PoseFrame) for m in sent)
        # A state naming an older frame acknowledges nothing.
        side._take_robot_state(robot_state_at(joints, sent[-1].seq - 1, seq=1))
        (full,) = run(48)
        assert isinstance(full, PoseFrame)  # the next keepalive is full too
        # The remote follows it: the next keepalive goes small, based on it, in the same seq sequence.
        side._take_robot_state(robot_state_at(joints, full.seq, seq=2))
        (small,) = run(48)
        assert isinstance(small, PoseKeepalive) and small.based_on_seq == full.seq == small.seq - 1
        assert small.deadman_held and not small.operator_fault
        # A state naming the keepalive acknowledges the same frame; 96 ms after it a full frame refreshes.
        side._take_robot_state(robot_state_at(joints, small.seq, seq=3))
        (refresh,) = run(48)
        assert isinstance(refresh, PoseFrame) and refresh.seq == small.seq + 1
        # ...not yet acknowledged: full again; a holding robot's state acknowledges nothing.
        side._take_robot_state(robot_state_at(joints, refresh.seq, seq=4, watchdog_holding=True))
        (again,) = run(48)
        assert isinstance(again, PoseFrame)
        assert side.stats.pose_keepalive_messages == 1 and side.stats.pose_frames_sent == len(sent) + 3
        side.close()


def test_the_progress_line_says_when_loop_1_missed_over_5_percent_of_its_ticks_since_the_last_line(rig):
    from dualtwin.runtime.clock import SimulatedClock
    from dualtwin.runtime.deadline import DeadlineLoop

    side = make_side(rig)
    assert "LATE" not in side.progress_line(0.0)  # on simulated time (no run()) nothing is late
    clock = SimulatedClock()
    loop = side._deadline_loop = DeadlineLoop(1000.0, clock)
    loop.wait()
    clock.advance(0.2)  # the start: run()'s first tick comes after no_gc_pauses's collection
    loop.wait()
    assert loop.missed == 199 and "LATE" not in side.progress_line(0.2)  # the first line is not flagged
    for _ in range(95):  # then 95 ticks on time and one 6 ms late: 5 of 100 missed, not over 5 %
        loop.wait()
    clock.advance(0.006)
    loop.wait()
    assert loop.missed == 204 and "LATE" not in side.progress_line(1.0)
    for _ in range(9):  # since that line: 10 ticks, the last 21 ms late (20 deadlines missed)
        loop.wait()
    clock.advance(0.021)
    loop.wait()
    assert "LOOP 1 LATE: 67 % of its ticks missed since the last line" in side.progress_line(2.0)
    assert "LATE" not in side.progress_line(3.0)  # nothing ran since: nothing missed


def test_loop_1_runs_its_whole_duration_on_the_device_grid_after_the_collection_before_it(rig, monkeypatch):
    """no_gc_pauses collects first (0.1–0.16 s with DT1 built, here; seconds on a loaded machine): the run's
    duration and its schedule start after it, so none of its ticks are missed or lost to it."""
    import gc

    from dualtwin.runtime.clock import SimulatedClock

    channel, transport = rig
    clock = SimulatedClock(5.0)
    channel.write_state(HapticState(np.zeros(3), LEVEL, 0, clock.now()))
    side = OperatorSide(OperatorConfig(), transport, channel, clock=clock)
    side.calibrate()
    # The device loop's grid at loop 1's rate, as it publishes it: loop 1 phase-locks to it.
    channel._publish_loop(
        ticks=1,
        missed=0,
        stale=0,
        clamped=0,
        lateness_s=0.0,
        rate_hz=1000.0,
        applied_force_n=np.zeros(3),
        running=True,
        failed=False,
        schedule_origin_s=clock.now(),
    )
    monkeypatch.setattr(gc, "collect", lambda *args: clock.advance(0.3))  # a slow collection
    stats = side.run(0.2)
    assert stats.ticks == 201  # at 0, 1, …, 200 ms past the grid's offset: the last began before the end
    assert stats.missed_ticks == 0
    assert stats.loop_s == pytest.approx(0.2, abs=1e-3)
