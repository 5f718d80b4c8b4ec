"""Freshness without synchronised clocks: the operator's wall clock 2 minutes off the remote's, both ways.

In-process on simulated time over the emulator: the remote estimates the operator's clock from the
heartbeats, a pose delayed past max_pose_age_ms is still stale, and the lock-step demo drives the robot
exactly as it does without the skew.
"""

import pytest

from dualtwin.experiments.demo import DemoConfig
from dualtwin.experiments.lockstep import run_lockstep
from dualtwin.link.messages import PoseFrame, encode, now_us
from dualtwin.link.netem import LinkImpairment, NetemConfig, NetworkEmulator, loopback_pair
from dualtwin.robot.simulated import SimulatedUR3
from dualtwin.runtime.clock import OffsetClock, SimulatedClock
from dualtwin.runtime.deadline import DeadlineLoop
from dualtwin.sides.remote import RemoteConfig, RemoteSide
from dualtwin.sides.runner import LinkOptions
from fakes.clock_peer import sync_clocks

DOWN = (0.0, 1.0, 0.0, 0.0)
SKEWS_S = [120.0, -120.0]


@pytest.mark.parametrize("skew_s", SKEWS_S, ids=["operator+120s", "operator-120s"])
@pytest.mark.parametrize(
    "one_way_ms, fresh", [(450.0, True), (550.0, False)], ids=["450ms-fresh", "550ms-stale"]
)
def test_with_the_operators_clock_2_min_off_a_pose_is_judged_by_its_true_age(skew_s, one_way_ms, fresh):
    clock = SimulatedClock(10.0)
    operator_clock = OffsetClock(clock, skew_s)  # the operator's host
    operator_end, remote_end = loopback_pair()
    impairment = LinkImpairment(delay_ms=one_way_ms)
    op = NetworkEmulator(operator_end, NetemConfig(outgoing=impairment, incoming=impairment), clock)
    robot = SimulatedUR3()
    side = RemoteSide(RemoteConfig(), remote_end, robot, clock=clock)  # max_pose_age_ms 500
    side.start()
    loop = DeadlineLoop(500.0, clock)

    def step():
        loop.wait()
        side.tick()
        op.pump()

    sync_clocks(op, operator_clock, step, max_steps=2000)
    while side.heartbeats.estimator.offset_us is None:  # the operator's second heartbeat is on its way
        step()
    s = side.stats
    # Symmetric delays: the estimate is within a servo tick of the skew, and rtt/2 bounds its error.
    assert abs(s.clock_offset_ms - skew_s * 1000) <= s.clock_rtt_ms / 2
    assert 2 * one_way_ms <= s.clock_rtt_ms <= 2 * one_way_ms + 6.0
    tip = side.rmp.tip_position().copy()
    for k in range(600):  # 50 poses at 100 Hz, then time for the last to arrive
        if k % 5 == 0 and k < 250:
            frame = PoseFrame(
                seq=k // 5,
                send_time_us=now_us(operator_clock),
                position_m=tuple(tip),
                orientation=DOWN,
                deadman_held=True,
            )
            op.send(encode(frame))
        step()
    assert s.pose_frames_received == 50 and s.dropped_no_clock_offset == 0 and s.dropped_from_future == 0
    if fresh:  # followed, then held by the watchdog once the stream ended
        assert (s.pose_frames_applied, s.dropped_stale, s.watchdog_holds) == (50, 0, 1)
    else:  # never followed
        assert (s.pose_frames_applied, s.dropped_stale, s.watchdog_holds) == (0, 50, 0)
        assert s.hold_reason == "link" and s.robot_states_sent > 0  # the operator is told it holds
    robot.close()


def lockstep(skew_s: float):
    config = DemoConfig(
        link=LinkOptions(rtt_ms=60.0, jitter_ms=5.0, seed=2), duration_s=3.0, operator_clock_offset_s=skew_s
    )
    return run_lockstep(config)[0]


@pytest.fixture(scope="module")
def unskewed():
    return lockstep(0.0)


@pytest.mark.parametrize("skew_s", SKEWS_S, ids=["operator+120s", "operator-120s"])
def test_a_skewed_operator_drives_the_lockstep_demo_as_an_unskewed_one(unskewed, skew_s):
    skewed = lockstep(skew_s)
    # The send-on-delta stream: some 21 frames a second for 3 s (its prediction runs on the frames' send
    # times, which the skew moves by 120 s: it sees only their differences).
    assert skewed.pose_frames_applied == unskewed.pose_frames_applied > 55
    assert skewed.tracking_rms_mm == unskewed.tracking_rms_mm < 0.3
    # The lag is measured on DT1's log moved onto the remote's clock by the estimated offset (the
    # unskewed run's resolves to 0), whose error is half the chosen heartbeat sample's asymmetry, at most
    # the 5 ms jitter; on the secure link the first heartbeat goes before the handshake is done, so the
    # samples (and that error: 2 ms) differ from an insecure link's. One lag step more for the search.
    assert abs(skewed.lag_ms - unskewed.lag_ms) <= 5.0 + 1.0
    assert skewed.watchdog_holds == unskewed.watchdog_holds == 0 and skewed.reengaged == 0
