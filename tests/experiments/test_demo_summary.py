"""The demo's summary from both sides' reports: its `--json` keys, its figures, and what a short run gives."""

import json

import numpy as np
import pytest

from dualtwin.experiments.demo import DemoConfig
from dualtwin.experiments.demo_summary import SETTLE_S, SUMMARY_LABELS, format_summary, summarise
from dualtwin.motion.safety import SafetyCounts
from dualtwin.perception.live_process import PerceptionReport
from dualtwin.sides.operator import OperatorStats
from dualtwin.sides.remote import RemoteStats
from dualtwin.sides.reports import OperatorReport, RemoteReport

# Every key of `dualtwin demo --json` that scripts read (benchmarks, the README, users): pinned by name.
DEMO_JSON_KEYS = {
    "duration_s",
    "rtt_ms",
    "loss",
    "pose_frame_bytes",
    "pose_frames_sent",
    "pose_frames_applied",
    "uplink_bytes_per_s",
    "downlink_bytes_per_s",
    "tracking_rms_mm",
    "tracking_max_mm",
    "tracking_measured_rms_mm",
    "lag_ms",
    "loop1_rate_hz",
    "loop1_p99_ms",
    "servo_rate_hz",
    "servo_missed_ratio",
    "watchdog_holds",
    "stylus_force_max_n",
    "stylus_force_mean_n",
    "contact_time_s",
    "device",
    "loop1_p50_ms",
    "pose_to_servo_p50_ms",
    "pose_to_servo_p99_ms",
    "pose_rate_hz",
    "scaling",
    "max_tip_step_mm",
    "dropped_stale",
    "dropped_duplicate_or_old",
    "hold_delays_ms",
    "reengaged",
    "perception",
    "perception_fps",
    "perception_frames",
    "perception_frame_ms_median",
    "foreign_objects_seen",
    "foreign_object_centroids_m",
    "clouds_sent",
    "clouds_received",
}
LAG_S = 0.05
SPEED_M_S = np.array([0.02, -0.01, 0.0])  # a straight line: interpolation is exact, the error after the lag 0
T0_S = 1_700_000_000.0  # wall-clock times, as the sides log them


def _reports(duration_s: float, poses_applied: bool = True) -> tuple[OperatorReport, RemoteReport]:
    """Both sides' reports of a run in which the robot follows DT1 exactly, LAG_S behind."""
    t_op = T0_S + np.arange(round(duration_s * 1000)) * 1e-3  # loop 1 at 1 kHz
    t_rem = T0_S + np.arange(round((duration_s + 0.3) * 500)) * 2e-3  # the servo at 500 Hz, a bit longer
    op = OperatorReport(
        stats=OperatorStats(
            ticks=len(t_op),
            pose_frames_sent=100,
            bytes_sent=4600,
            bytes_received=9000,
            contact_ticks=500,
            stylus_force_max_n=1.23456,
            stylus_force_sum_in_contact_n=250.0,
            clouds_received=2,
        ),
        duration_s=duration_s,
        loop_rate_hz=1000.0,
        latency_p50_ms=0.0512,
        latency_p99_ms=0.61234,
        time_s=t_op,
        dt1_tip_m=(t_op - T0_S)[:, None] * SPEED_M_S,
        netem=None,
        dt1_rest_tip_m=(t_op - T0_S)[:, None] * SPEED_M_S,
    )
    rem = RemoteReport(
        stats=RemoteStats(pose_frames_applied=99, watchdog_holds=1, hold_delays_s=[0.10234]),
        duration_s=duration_s + 0.3,
        servo_rate_hz=500.0,
        missed_ratio=0.000123456,
        pose_to_servo_p50_ms=0.25 if poses_applied else float("nan"),
        pose_to_servo_p99_ms=0.5 if poses_applied else float("nan"),
        time_s=t_rem,
        physical_tip_m=np.clip(t_rem - T0_S - LAG_S, 0.0, None)[:, None] * SPEED_M_S,
        holding=np.zeros(len(t_rem), dtype=bool),
        netem=None,
        ink_xy_m=np.zeros((0, 2)),
        tick_time_s=t_rem,
        measured_tip_m=np.clip(t_rem - T0_S - LAG_S, 0.0, None)[:, None] * SPEED_M_S,
    )
    return op, rem


def test_the_summary_json_keeps_every_key_scripts_read():
    summary = summarise(DemoConfig(), *_reports(6.0))
    written = json.loads(json.dumps(summary.to_json()))
    assert set(written) >= DEMO_JSON_KEYS
    assert written["not_computed"] == {}


def test_the_summary_finds_the_lag_and_rounds_as_the_table_shows():
    summary = summarise(DemoConfig(), *_reports(6.0))
    assert (
        summary.lag_ms == LAG_S * 1000 and summary.tracking_rms_mm == 0.0 and summary.tracking_max_mm == 0.0
    )
    assert summary.uplink_bytes_per_s == round(4600 / 6.0, 1) and summary.downlink_bytes_per_s == 1500.0
    assert summary.stylus_force_max_n == 1.2346 and summary.stylus_force_mean_n == 0.5
    assert summary.loop1_p99_ms == 0.612 and summary.servo_missed_ratio == 0.00012
    assert summary.hold_delays_ms == [102.34] and summary.contact_time_s == 0.5
    assert summary.perception is False and summary.perception_fps is None and summary.clouds_received == 2
    table = format_summary(summary)
    assert "50 ms" in table and "not computed" not in table
    assert "perception frames per second                  off" in table


def test_the_uplink_counts_what_the_link_sent_and_on_the_wire_28_b_of_headers_a_datagram():
    import dataclasses

    from dualtwin.sides.reports import LinkSent

    op, rem = _reports(6.0)
    op.stats.datagrams_sent = 100
    summary = summarise(DemoConfig(), op, rem)  # an in-memory link counts nothing: the side's messages
    assert summary.uplink_bytes_per_s == round(4600 / 6.0, 1)
    assert summary.uplink_wire_bytes_per_s == round((4600 + 28 * 100) / 6.0, 1)
    # A secure link: 100 frames of 46 B sealed and 3 handshake/heartbeat datagrams of 60 B.
    sealed = dataclasses.replace(op, link_sent=LinkSent(datagrams=103, bytes=100 * 46 + 3 * 60))
    summary = summarise(DemoConfig(), sealed, rem)
    assert summary.uplink_bytes_per_s == round(4780 / 6.0, 1)
    assert summary.uplink_wire_bytes_per_s == round((4780 + 28 * 103) / 6.0, 1)
    assert summary.pose_frames_per_s == round(100 / 6.0, 2)


def test_a_run_shorter_than_the_settling_time_reports_what_it_has_and_why_tracking_is_missing():
    summary = summarise(DemoConfig(duration_s=1.0), *_reports(1.0))
    assert summary.tracking_rms_mm is None and summary.tracking_max_mm is None and summary.lag_ms is None
    assert summary.not_computed == {"tracking": f"the run was shorter than the {SETTLE_S:g} s settling time"}
    assert summary.pose_frames_sent == 100 and summary.loop1_rate_hz == 1000.0  # what it has, it reports
    written = json.loads(json.dumps(summary.to_json(), allow_nan=False))  # valid JSON: null, never NaN
    assert written["lag_ms"] is None and written["not_computed"]["tracking"].startswith("the run was")
    table = format_summary(summary)
    assert "robot behind DT1 (best-aligned lag)           n/a" in table
    assert table.splitlines()[-1] == "tracking: not computed — the run was shorter than the 2 s settling time"


def test_a_figure_nothing_was_measured_for_is_none_with_its_reason():
    summary = summarise(DemoConfig(), *_reports(6.0, poses_applied=False))
    assert summary.pose_to_servo_p50_ms is None and summary.pose_to_servo_p99_ms is None
    assert summary.not_computed == {"pose_to_servo": "no pose reached the servo loop"}
    assert "pose to servo: not computed — no pose reached the servo loop" in format_summary(summary)


def test_perception_figures_it_could_not_measure_read_n_a_not_off():
    op, rem = _reports(6.0)
    rem.perception = PerceptionReport(frames=0, fps=0.0, clouds_applied=0)  # on, but no frame came
    summary = summarise(DemoConfig(), op, rem)
    assert summary.perception is True and summary.perception_frame_ms_median is None
    assert summary.perception_fps == 0.0 and summary.foreign_objects_seen == 0
    assert "perception frame (camera + pipeline), median  n/a" in format_summary(summary)


@pytest.mark.parametrize(("duration_s", "judged"), [(2.05, False), (2.3, False), (2.6, True)])
def test_tracking_needs_the_lag_searchs_span_past_the_settling_time(duration_s, judged):
    summary = summarise(DemoConfig(), *_reports(duration_s))
    if judged:
        assert summary.lag_ms == LAG_S * 1000 and summary.not_computed == {}
    else:  # a lag found on a few samples would be whatever lag leaves enough overlap: none is given
        assert summary.lag_ms is None
        assert "the lag search needs 0.5 s" in summary.not_computed["tracking"]


# An uncalibrated base: the true tip is 3 mm off what DT2 computes; across the circle's plane, so that no
# shift in time can explain it away.
OFFSET_M = np.array([0.0, 0.0, 0.003])
PEN_GIVE_M = 0.0025  # the held pen gives this much while pressing (every other second): no joint shows it


def _circle(t: np.ndarray) -> np.ndarray:
    return np.stack([0.05 * np.cos(t), 0.05 * np.sin(t), np.zeros_like(t)], axis=1)


def _pressed(t: np.ndarray) -> np.ndarray:
    return _circle(t) + np.outer(np.floor(t) % 2, [0.0, 0.0, PEN_GIVE_M])


def _offset_reports() -> tuple[OperatorReport, RemoteReport]:
    t_op = np.arange(0.0, 10.0, 0.001)
    op = OperatorReport(
        stats=OperatorStats(),
        duration_s=10.0,
        loop_rate_hz=1000.0,
        latency_p50_ms=0.1,
        latency_p99_ms=0.2,
        time_s=t_op,
        dt1_tip_m=_pressed(t_op),
        netem=None,
        dt1_rest_tip_m=_circle(t_op),
    )
    # The world records its true tip on its own time axis; the ticks log the measured-joint tip on theirs.
    t_world = np.arange(0.0, 10.0, 0.002) + 0.0005
    t_tick = np.arange(0.0, 10.0, 0.002)
    rem = RemoteReport(
        stats=RemoteStats(),
        duration_s=10.0,
        servo_rate_hz=500.0,
        missed_ratio=0.0,
        pose_to_servo_p50_ms=0.1,
        pose_to_servo_p99_ms=0.2,
        time_s=t_world,
        physical_tip_m=_pressed(t_world - LAG_S) + OFFSET_M,
        holding=np.zeros(len(t_tick), bool),
        netem=None,
        ink_xy_m=np.zeros((0, 2)),
        tick_time_s=t_tick,
        measured_tip_m=_circle(t_tick - LAG_S),
    )
    return op, rem


def test_the_true_tip_shows_a_base_offset_that_the_measured_joints_do_not():
    summary = summarise(DemoConfig(), *_offset_reports())
    assert summary.lag_ms == pytest.approx(LAG_S * 1000)
    assert summary.tracking_rms_mm == pytest.approx(3.0, abs=1e-3)
    assert summary.tracking_max_mm == pytest.approx(3.0, abs=1e-3)
    assert summary.tracking_measured_rms_mm < 0.01  # DT2's kinematics on the measured joints agree
    assert "tracking_measured_rms_mm" in [key for key, _, _ in SUMMARY_LABELS]
    assert "measured joints vs DT1 after the lag" in format_summary(summary)


def test_the_summary_reports_loop_1s_missed_ticks():
    op, rem = _reports(6.0)
    op.stats.missed_ticks = 7
    assert summarise(DemoConfig(), op, rem).loop1_missed_ticks == 7
    assert summarise(DemoConfig(), op, rem).to_json()["loop1_missed_ticks"] == 7


def test_the_summary_says_which_safety_rules_acted():
    op, rem = _reports(6.0)
    rem.stats.safety_interventions = 12
    rem.stats.safety_counts = SafetyCounts(speed=9, joint_accel=3)
    summary = summarise(DemoConfig(), op, rem)
    assert summary.to_json()["safety_interventions_by_rule"] == {"speed": 9, "joint_accel": 3}
    line = next(line for line in format_summary(summary).splitlines() if "safety interventions" in line)
    assert line.endswith("  12 (speed 9, joint accel 3)")
    quiet = summarise(DemoConfig(), *_reports(6.0))
    assert quiet.safety_interventions_by_rule == {}
    assert next(
        line for line in format_summary(quiet).splitlines() if "safety interventions" in line
    ).endswith("  0")


def test_a_loop_that_did_not_keep_real_time_is_a_warning_after_the_table():
    op, rem = _reports(6.0)
    op.stats.missed_ticks = 1500  # of 6,000 run: 20 % of the 7,500 scheduled
    rem.missed_ratio = 0.08
    summary = summarise(DemoConfig(), op, rem)
    assert summary.loop1_missed_ratio == 0.2 and summary.to_json()["loop1_missed_ratio"] == 0.2
    table = format_summary(summary).splitlines()
    assert table[-2].startswith("warning: loop 1 missed 20.0 % of its ticks (1500): the operator's core")
    assert table[-1].startswith("warning: the servo loop missed 8.0 % of its ticks: the remote's core")
    assert "perception" not in table[-1]  # it was off: lowering its rate is no advice
    # The table gives the ratios in percent (the JSON keeps them as ratios, as scripts read them).
    assert any(line.split() == ["loop", "1", "ticks", "missed", "20", "%"] for line in table)
    assert any(line.split() == ["servo", "ticks", "missed", "8", "%"] for line in table)
    op.stats.missed_ticks, rem.missed_ratio = 300, 0.05  # 4.8 % and 5 %: within what a busy machine does
    assert not any(
        line.startswith("warning") for line in format_summary(summarise(DemoConfig(), op, rem)).splitlines()
    )
