"""The lock-step demo: both sides, the device and the emulated link in one process on simulated time.

Deterministic for a seed, so the figures are asserted exactly: the lag the network adds, the frames in
flight at the end, the tick that holds the robot after a cut.
"""

from pathlib import Path

import numpy as np
import pytest

from dualtwin.camera.scene_cameras import perception_camera_names, simulated_d415_configs
from dualtwin.errors import ConfigError
from dualtwin.experiments.demo import DemoConfig, run_demo
from dualtwin.experiments.lockstep import run_lockstep
from dualtwin.link.messages import POSE_FRAME_BYTES, POSE_KEEPALIVE_BYTES
from dualtwin.perception.live_loop import PerceptionOptions
from dualtwin.sides.operator import SAMPLE_READ_OFFSET_S, OperatorConfig
from dualtwin.sides.remote import RemoteConfig
from dualtwin.sides.runner import LinkOptions
from dualtwin.sim.variant import PhysicalVariant
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.scene_file import load_scene_file
from dualtwin.twin.scene_objects import SceneObject

DURATION_S = 3.0  # the summary judges tracking after 2 s
# The figures below that count frames are the paper's fixed-rate stream's (a pose every 10 ms), as the
# experiments run it; the default send-on-delta stream has tests of its own at the end.
FIXED_RATE = OperatorConfig(fixed_rate=True)
LAG_STEP_MS = 1.0  # the lag search's resolution


def lossy(seed: int) -> DemoConfig:
    """100 ms round trip, 5 % loss each way; the seed seeds the link and the physical world."""
    return DemoConfig(
        operator=FIXED_RATE,
        link=LinkOptions(rtt_ms=100.0, loss=0.05, seed=seed),
        physical=PhysicalVariant(seed=seed),
        duration_s=DURATION_S,
    )


@pytest.fixture(scope="module")
def seed_3():
    return run_lockstep(lossy(3))


@pytest.fixture(scope="module")
def clean_link():
    return run_lockstep(DemoConfig(operator=FIXED_RATE, duration_s=DURATION_S))


def test_the_same_seed_gives_the_same_summary(seed_3):
    first, first_ink = seed_3
    again, again_ink = run_lockstep(lossy(3))
    for key in ("tracking_rms_mm", "lag_ms", "pose_frames_sent", "pose_frames_applied"):
        assert getattr(again, key) == getattr(first, key), key
    # Every figure, in fact: nothing in a lock-step run depends on the host (perception is off).
    assert again.to_json() == first.to_json()
    assert (again_ink == first_ink).all()


def test_a_different_seed_gives_a_different_loss_pattern(seed_3):
    first, _ = seed_3
    other, _ = run_lockstep(lossy(4))
    assert other.pose_frames_sent == first.pose_frames_sent  # the same operator
    lost = (first.pose_frames_applied, first.downlink_bytes_per_s)
    assert (other.pose_frames_applied, other.downlink_bytes_per_s) != lost


def test_the_summary_has_the_demos_figures_exact_on_simulated_time(clean_link):
    summary, _ = clean_link
    assert summary.duration_s == DURATION_S
    # All but the first six. On the secure link (the default) the first pose and the first heartbeat go
    # out before the handshake is done: the secure layer drops them. The remote's first heartbeat is
    # answered REPLY_MIN_INTERVAL_S (50 ms) after that lost one, so the poses of 10 to 50 ms reach the
    # remote before it has estimated the operator's clock: dropped too.
    assert summary.pose_frames_sent == summary.pose_frames_applied + 6 == 100 * DURATION_S
    assert summary.loop1_rate_hz == 1000.0 and summary.servo_rate_hz == 500.0
    assert summary.servo_missed_ratio == 0.0 and summary.watchdog_holds == 0
    # The protective layer is there and never needed: DT1 keeps to the remote's limits.
    assert summary.safety_interventions == 0 and summary.fault is None and summary.drift_alerts == 0
    # Loop 1 reads each sample SAMPLE_READ_OFFSET_S after the device loop wrote it, every tick.
    assert summary.loop1_p50_ms == summary.loop1_p99_ms == round(SAMPLE_READ_OFFSET_S * 1000, 3)
    assert summary.pose_to_servo_p99_ms == 0.0  # a servo tick takes no simulated time
    assert summary.tracking_rms_mm < 0.3


def test_the_robot_lags_dt1_by_the_one_way_delay_plus_the_controllers_lag(seed_3, clean_link):
    lossy_summary, clean_summary = seed_3[0], clean_link[0]
    config = DemoConfig()
    # The controller's lag alone: the servoj lookahead (a ramp lags by exactly it), half a pose period
    # of sampling, and then a few ms of the drives' lag and DT2's own RMPflow.
    at_least_ms = config.robot.lookahead_time_s * 1000 + 0.5 * 1000 / config.operator.pose_rate_hz
    assert at_least_ms <= clean_summary.lag_ms <= at_least_ms + 15.0
    # The network adds its one-way delay, and only that (loss does not delay the poses that arrive).
    one_way_ms = lossy_summary.rtt_ms / 2
    assert lossy_summary.lag_ms - clean_summary.lag_ms == pytest.approx(one_way_ms, abs=LAG_STEP_MS)


@pytest.mark.parametrize(
    "link",
    [
        LinkOptions(rtt_ms=20.0, loss=0.10, seed=3),
        # Seed 5: with the handshake on the link, seed 4's bursts take all five of the remote's first
        # heartbeats (its only downlink before it answers), so the robot starts 1.2 s late, behind DT1,
        # and its catch-up (not a lost pose) is the run's largest step.
        LinkOptions(rtt_ms=20.0, burst_p_good_to_bad=0.03, burst_p_bad_to_good=0.2, seed=5),
    ],
    ids=["random-10%", "bursts-of-5"],
)
def test_lost_poses_neither_make_the_robot_jump_nor_spoil_the_tracking(link):
    summary, _ = run_lockstep(DemoConfig(link=link, duration_s=DURATION_S))
    assert summary.pose_frames_applied < summary.pose_frames_sent  # losses happened
    assert summary.max_tip_step_mm < 0.1  # 20 mm/s moves 0.04 mm a servo tick
    assert summary.tracking_rms_mm < 0.3


def test_frames_in_flight_when_the_run_ends_are_the_last_one_way_delays_worth():
    summary, _ = run_lockstep(
        DemoConfig(operator=FIXED_RATE, link=LinkOptions(rtt_ms=100.0), duration_s=DURATION_S)
    )
    # Poses every 10 ms, 50 ms on the way: the last five are still travelling. The first 11 (0 to 100 ms)
    # are sent before the handshake's round trip is done: the secure layer drops them, and the first
    # heartbeat with them. The remote then hears the operator's next heartbeat (the 200 ms one) before
    # its own is answered (the 250 ms one, 50 ms later, reaches it at 300 ms), so the 15 poses of 110 to
    # 250 ms arrive before it has estimated the operator's clock: dropped.
    assert summary.pose_frames_sent - summary.pose_frames_applied == 5 + 11 + 15


def test_a_cut_link_holds_the_robot_at_the_first_tick_past_the_timeout_and_resumes_without_a_jump():
    # 101 ms: off the 2 ms servo grid, so the holding tick is unambiguous (102 ms after the last pose).
    config = DemoConfig(
        link=LinkOptions(rtt_ms=20.0, outages_s=((1.5, 2.0),)),
        remote=RemoteConfig(link_timeout_ms=101.0),
        duration_s=4.0,
    )
    summary, _ = run_lockstep(config)
    assert summary.watchdog_holds == 1
    assert summary.hold_delays_ms == [102.0]
    assert summary.reengaged == 1
    assert summary.max_tip_step_mm < 2.0
    # It resumed: far more poses were applied than the 0.5 s of the cut (50 poses) and those in flight.
    assert summary.pose_frames_applied > summary.pose_frames_sent - 100


def test_a_touch_is_refused_since_it_lives_in_real_time():
    with pytest.raises(ConfigError, match="--lockstep"):
        run_lockstep(DemoConfig(device="touch", duration_s=DURATION_S))


@pytest.mark.slow
def test_a_real_process_demo_lags_at_least_as_much_as_the_lockstep_one(clean_link):
    """The real-process demo on the same seed and duration: its link and processes add to the lag (never
    take from it; the servo phase is within a tick of the lock-step's). Only that: a loaded machine
    moves its other figures (benchmarks/lockstep.py compares them on a quiet one)."""
    lockstep, _ = clean_link
    real, _ = run_demo(DemoConfig(duration_s=DURATION_S))
    assert real.lag_ms is not None, f"the real demo's lag was not computed: {real.not_computed}"
    assert real.lag_ms >= lockstep.lag_ms - 2 * LAG_STEP_MS


def test_perception_runs_in_step_at_its_rate_and_its_cloud_reaches_dt1():
    box = SceneObject(shape="box", size_m=(0.04, 0.04, 0.04), pos_m=(0.09, -0.10, 0.02))
    scene = SceneConfig(objects=(box,))
    rate_hz = 5.0
    config = DemoConfig(
        operator=OperatorConfig(scene=scene),
        remote=RemoteConfig(scene=scene),
        perception=PerceptionOptions(rate_hz=rate_hz),
        duration_s=DURATION_S,
    )
    summary, _ = run_lockstep(config)
    assert summary.perception_frames == DURATION_S * rate_hz  # every frame on time: no host in the way
    assert summary.perception_fps == rate_hz
    assert summary.foreign_objects_seen == 1
    assert summary.clouds_sent >= 1 and summary.clouds_received >= 1
    (centroid,) = summary.foreign_object_centroids_m
    assert np.linalg.norm(np.subtract(centroid, box.pos_m)) < 0.03  # the box's visible faces


def test_the_send_on_delta_stream_keeps_to_the_budget_and_the_tracking():
    summary, _ = run_lockstep(DemoConfig(duration_s=DURATION_S))
    assert not summary.fixed_rate
    # A keepalive every 48 ms and the corrections DT1's start needs: exact on simulated time, 65 datagrams of
    # the pose stream as when every keepalive was a full frame. Of the 60 keepalives 29 go as the small
    # PoseKeepalive: every other one once robot states acknowledge the full frames (the stream's
    # full_refresh_s), none before the first acknowledgement. The full frames: the first, 4 corrections and 31
    # keepalives (DT1's start from rest is where the parabola's acceleration first comes in). The first goes
    # before the secure link's handshake is done (the secure layer drops it), the second reaches the remote
    # before it has an estimate of the operator's clock: dropped.
    assert summary.pose_frames_sent == 36 and summary.pose_frames_applied == 34
    assert summary.pose_keepalives == 60 and summary.pose_keepalive_messages == 29
    assert summary.pose_sends_position == 4 and summary.pose_frames_suppressed == 234
    assert summary.pose_keepalives_unmatched == 0  # no frame lost after the start
    # Sealed (46 B a frame, 31 B a small keepalive) with two 45 B clock heartbeats a second: within the
    # 1,100 B/s of issue 10, and the uplink as counted (the handshake in it) too.
    assert summary.pose_frames_per_s * 46 + summary.pose_keepalive_messages_per_s * 31 + 2 * 45 <= 1000
    assert summary.uplink_bytes_per_s <= 1000
    # The wire: the sealed poses and keepalives, the heartbeats (5 Hz in the first second) and the
    # handshake's Init and Confirm, each with its 28 B of IP and UDP headers.
    assert summary.pose_frame_bytes == POSE_FRAME_BYTES + 13
    small_bytes = POSE_KEEPALIVE_BYTES + 13
    # The first full frame went before the session.
    poses_per_s = ((summary.pose_frame_bytes + 28) * 35 + (small_bytes + 28) * 29) / DURATION_S
    assert 0 < summary.uplink_wire_bytes_per_s - poses_per_s < 300
    assert summary.tracking_rms_mm < 0.2 and summary.max_tip_step_mm < 0.1
    assert summary.safety_interventions == 0 and summary.watchdog_holds == 0


def test_perception_in_step_reads_both_cameras_of_a_two_camera_scene_and_fuses_them():
    scene_file = Path(__file__).parents[2] / "examples" / "scenes" / "two_cameras.toml"
    scene = load_scene_file(scene_file)
    first, *more = simulated_d415_configs(scene, 0, perception_camera_names(scene, None))
    rate_hz = 5.0
    config = DemoConfig(
        operator=OperatorConfig(scene=scene),
        remote=RemoteConfig(scene=scene),
        perception=PerceptionOptions(rate_hz=rate_hz, camera=first, extra_cameras=tuple(more)),
        duration_s=1.0,
    )
    summary, _ = run_lockstep(config)
    assert set(summary.perception_camera_fps) == {"d415", "d415_side"}
    assert summary.perception_camera_fps["d415_side"] == rate_hz  # read each frame, in step
    assert summary.perception_frames == rate_hz
    # The scene's three objects, each one fused cloud though both cameras see most of them.
    assert summary.foreign_objects_seen == 3


def test_a_run_stopped_before_its_first_tick_reports_nothing_ran_without_dividing_by_zero():
    import threading

    stop = threading.Event()
    stop.set()  # Ctrl-C as the demo starts
    summary, ink = run_lockstep(DemoConfig(duration_s=1.0), stop=stop)
    assert summary.duration_s == 0.0 and summary.pose_frames_sent == 0 and len(ink) == 0
    rates = summary.uplink_bytes_per_s, summary.pose_frames_per_s, summary.video_frames_per_s
    assert rates == (0.0, 0.0, 0.0)
    assert "loop1_latency" in summary.not_computed
