"""`--record` on the real-time demo: each side's process puts its records into the parent's recorder,
which writes both into one file; and a side on its own (`run_operator` with a path) writes its own.

Real time on a loaded machine: these assert what load cannot change (every message a side sent or took
in is there, both sides' ends are there, the report's counts are the live summary's); the figures'
exact agreement is the lock-step test's (tests/experiments/test_session_report.py).
"""

import pytest

from dualtwin.experiments.demo import DemoConfig, run_demo
from dualtwin.experiments.session_report import session_report
from dualtwin.record.reader import read_recording

pytestmark = pytest.mark.slow


def test_the_real_time_demo_records_both_sides_into_one_file(tmp_path):
    path = tmp_path / "demo.mcap"
    summary, _ = run_demo(DemoConfig(duration_s=4.0, record=str(path)))
    recording = read_recording(path)
    assert recording.missing == [], recording.missing
    assert {"operator", "operator_end", "remote", "remote_end", "demo", "session"} <= set(recording.metadata)
    assert recording.metadata["recorder"]["operator_records_dropped"] == "0"
    assert recording.metadata["recorder"]["remote_records_dropped"] == "0"
    figures = session_report(recording).figures
    assert figures["pose_frames_sent"] == summary.pose_frames_sent
    assert figures["pose_keepalive_messages"] == summary.pose_keepalive_messages
    assert figures["safety_interventions"] == summary.safety_interventions
    assert abs(len(recording.batch("loop1")) - summary.loop1_rate_hz * summary.duration_s) <= 1
    # What the operator sent, the remote took in (loopback, no emulated loss; the secure link drops
    # what went before its session was up).
    assert figures["measured_uplink_loss"] < 0.05
    assert len(recording.messages("/sim/robot_tip_truth")) > 0
