"""Both sides as separate processes over 127.0.0.1 with the emulator between them (dualtwin demo's path).

Each run takes its duration in real time plus a few seconds to start. A loaded machine delivers late
and ticks late, so these assert only what it cannot break (the lag is at least the one-way delay, the
robot never jumps, a cut link holds it); the exact figures are the lock-step demo's
(tests/experiments/test_lockstep.py).
"""

import pytest

from dualtwin.experiments.demo import DemoConfig, run_demo
from dualtwin.robot.simulated import SimulatedUR3Config
from dualtwin.sides.runner import LinkOptions

pytestmark = pytest.mark.slow


def test_at_100_ms_rtt_the_robot_follows_dt1_at_least_the_one_way_delay_behind():
    config = DemoConfig(link=LinkOptions(rtt_ms=100.0), duration_s=9.0, robot=SimulatedUR3Config())
    summary, ink = run_demo(config)
    # Causality: a pose cannot act before it arrives, and the servoj lookahead comes on top.
    assert summary.lag_ms >= 50.0 + config.robot.lookahead_time_s * 1000, summary
    # How closely it tracks is the lock-step test's: here a loaded machine (7-26 % of servo ticks missed
    # beside other work) measured 1.8-2.1 mm against 0.13 mm on a quiet one.
    assert 0 < summary.pose_frames_applied <= summary.pose_frames_sent
    assert summary.watchdog_holds == 0
    assert len(ink) > 500  # the robot's pen drew on the paper


@pytest.mark.parametrize(
    "link",
    [
        LinkOptions(rtt_ms=20.0, loss=0.10, seed=3),
        LinkOptions(rtt_ms=20.0, burst_p_good_to_bad=0.03, burst_p_bad_to_good=0.2, seed=4),
    ],
    ids=["random-10%", "bursts-of-5"],
)
def test_lost_poses_never_make_the_robot_jump(link):
    # How closely it tracks through the losses is the lock-step test's (a loaded machine moves it here).
    summary, _ = run_demo(DemoConfig(link=link, duration_s=8.0))
    assert summary.pose_frames_applied < summary.pose_frames_sent  # losses happened
    assert summary.max_tip_step_mm < 2.0, summary


def test_a_cut_link_holds_the_robot_and_restoring_it_resumes_without_a_jump():
    config = DemoConfig(link=LinkOptions(rtt_ms=20.0, outages_s=((6.0, 7.0),)), duration_s=10.0)
    summary, _ = run_demo(config)
    # The cut holds the robot. A loaded machine may add a hold of its own: the emulator's thread, starved
    # of the CPU, delivered poses over 100 ms late in 2 of about 10 suite runs (the lock-step test has the
    # exact count, tests/experiments/test_lockstep.py).
    assert summary.watchdog_holds >= 1, summary
    assert all(d >= config.remote.link_timeout_ms for d in summary.hold_delays_ms), summary  # never early
    assert summary.reengaged == summary.watchdog_holds
    assert summary.max_tip_step_mm < 2.0, summary
    # It resumed: poses went on being applied after the cut.
    assert summary.pose_frames_applied > summary.pose_frames_sent - 150


@pytest.mark.parametrize("skew_s", [120.0, -120.0], ids=["operator+120s", "operator-120s"])
def test_an_operator_whose_wall_clock_is_2_minutes_off_still_drives_the_robot(skew_s):
    config = DemoConfig(link=LinkOptions(rtt_ms=20.0), duration_s=6.0, operator_clock_offset_s=skew_s)
    summary, _ = run_demo(config)
    # Judged by the sender's clock the poses would all be stale (or from the future): they are applied,
    # and the tracking, on the two logs put on one time axis by the estimated offset, is computed.
    assert summary.pose_frames_applied > 0.9 * summary.pose_frames_sent, summary
    assert summary.lag_ms >= 10.0 + config.robot.lookahead_time_s * 1000, summary
    assert "tracking" not in summary.not_computed, summary
