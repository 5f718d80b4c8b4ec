"""`dualtwin report`: a recorded lock-step demo's figures, recomputed from its messages, match the run's
live summary; a file cut short is read as far as it goes and says what is missing.

On simulated time both are exact, so the figures are compared for equality, except where the two
definitions differ (experiments/session_report.py's module doc): the uplink, which the live summary
counts at the socket (the secure link's handshake datagrams included, the messages it drops before its
session is up excluded), and nothing else.
"""

import json
import struct

import pytest
from typer.testing import CliRunner

from dualtwin.cli import app
from dualtwin.experiments.demo import DemoConfig
from dualtwin.experiments.lockstep import run_lockstep
from dualtwin.experiments.session_report import session_report
from dualtwin.record.reader import read_recording
from dualtwin.sides.runner import INSECURE, LinkOptions

DURATION_S = 5.0  # the summary judges tracking after 2 s, and its lag search needs 0.5 s more
# The live summary's keys the report recomputes; the uplink's are compared within HANDSHAKE_BYTES.
SAME_KEYS = (
    "duration_s",
    "rtt_ms",
    "loss",
    "device",
    "pose_rate_hz",
    "scaling",
    "fixed_rate",
    "pose_frame_bytes",
    "pose_frames_sent",
    "pose_frames_per_s",
    "pose_keepalive_messages",
    "pose_keepalive_messages_per_s",
    "downlink_bytes_per_s",
    "video_bytes_per_s",
    "clouds_received",
    "tracking_rms_mm",
    "tracking_max_mm",
    "tracking_measured_rms_mm",
    "lag_ms",
    "max_tip_step_mm",
    "loop1_rate_hz",
    "loop1_p50_ms",
    "loop1_p99_ms",
    "loop1_missed_ticks",
    "servo_rate_hz",
    "servo_missed_ratio",
    "servo_teleop_ticks",
    "watchdog_holds",
    "deadman_holds",
    "perception_holds",
    "safety_interventions",
    "stylus_force_max_n",
    "stylus_force_mean_n",
    "contact_time_s",
    "fault",
    "pose_to_servo_p50_ms",
    "pose_to_servo_p99_ms",
)
UPLINK_KEYS = ("uplink_bytes_per_s", "uplink_wire_bytes_per_s")
HANDSHAKE_BYTES = 1024  # the secure link's handshake and the few datagrams before its session, at most


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A 5 s lock-step demo (authenticated link, its ephemeral key) recorded; (summary, path, config)."""
    path = tmp_path_factory.mktemp("rec") / "demo.mcap"
    config = DemoConfig(duration_s=DURATION_S, record=str(path))
    summary, _ = run_lockstep(config)
    return summary.to_json(), path, config


@pytest.fixture(scope="module")
def recorded_insecure_lossy(tmp_path_factory):
    """An unauthenticated 4 s lock-step demo over a 40 ms, 5 %-loss link, recorded."""
    path = tmp_path_factory.mktemp("rec") / "lossy.mcap"
    link = LinkOptions(rtt_ms=40.0, loss=0.05, seed=2)
    summary, _ = run_lockstep(DemoConfig(duration_s=4.0, record=str(path), security=INSECURE, link=link))
    return summary.to_json(), path


def test_the_report_recomputes_the_live_summary_from_the_recording(recorded):
    live, path, _ = recorded
    report = session_report(read_recording(path))
    assert report.missing == [] and report.sides == ["operator", "remote"]
    for key in SAME_KEYS:
        assert report.figures[key] == live[key], key
    assert live["tracking_rms_mm"] is not None and live["pose_frames_sent"] > 0
    for key in UPLINK_KEYS:
        assert abs(report.figures[key] - live[key]) <= HANDSHAKE_BYTES / DURATION_S, key


def test_on_an_unauthenticated_link_the_uplink_is_exact_and_the_loss_is_measured(recorded_insecure_lossy):
    live, path = recorded_insecure_lossy
    figures = session_report(read_recording(path)).figures
    for key in (*SAME_KEYS, *UPLINK_KEYS):
        assert figures[key] == live[key], key
    # 5 % each way on ~100 uplink and ~400 downlink messages a second: well away from none and from all.
    assert 0.01 < figures["measured_uplink_loss"] < 0.15
    assert 0.01 < figures["measured_downlink_loss"] < 0.15
    assert figures["pose_one_way_p50_ms"] >= 20.0  # half the round trip


def test_the_file_holds_the_keys_fingerprint_never_the_key(recorded):
    _, path, config = recorded
    recording = read_recording(path)
    key = config.security.key
    assert recording.metadata["operator"]["key_fingerprint"] == key.key_id.hex()
    assert recording.metadata["remote"]["key_fingerprint"] == key.key_id.hex()
    texts = [json.dumps(m.value) for ms in recording.topics.values() for m in ms]
    texts += [json.dumps(recording.metadata)]
    for text in texts:
        assert key.secret.hex() not in text
    assert key.secret not in path.read_bytes()
    assert "commit" in recording.metadata["session"]
    assert float(recording.metadata["operator_end"]["clock_rtt_ms"]) > 0  # the clock offset's estimate


def test_the_recording_has_the_viewers_schemas_and_zstd_chunks(recorded):
    from mcap.reader import make_reader

    _, path, _ = recorded
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {s.name for s in summary.schemas.values()}
        topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        assert all(c.message_encoding == "json" for c in summary.channels.values())
    assert "foxglove.FrameTransform" in schemas
    assert topics["/operator/dt1_tool"] == topics["/remote/dt2_tool"] == "foxglove.FrameTransform"
    assert topics["/operator/loop1"] == "dualtwin.SampleBatch"
    for side, way in (("operator", "tx"), ("remote", "rx"), ("remote", "tx"), ("operator", "rx")):
        assert any(t.startswith(f"/{side}/{way}/") for t in topics)
    # 1 kHz samples batched: a message per 100 ticks, not one per tick.
    assert summary.statistics.channel_message_counts[
        next(c.id for c in summary.channels.values() if c.topic == "/operator/loop1")
    ] == pytest.approx(DURATION_S * 10, abs=1)


def _summary_start(data: bytes) -> int:
    """Where an MCAP file's summary section starts (its footer's first field: the footer is the last
    record, 20 bytes of body before the closing 8-byte magic)."""
    return struct.unpack_from("<Q", data, len(data) - 8 - 20)[0]


@pytest.mark.parametrize("where", ["early", "middle", "summary"])
def test_a_cut_short_file_is_reported_with_what_is_missing(recorded, tmp_path, where):
    """Cut in its first chunks, in the middle (the sides' ends lost with the rest), or in the summary
    (every message there, only the indexes and footer missing)."""
    live, path, _ = recorded
    data = path.read_bytes()
    start = _summary_start(data)
    end = {"early": len(data) // 50, "middle": start // 2, "summary": (start + len(data)) // 2}[where]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:end])
    recording = read_recording(cut)
    missing = " | ".join(recording.missing)
    assert "the file ends inside" in missing and "summary and footer" in missing
    report = session_report(recording)
    assert report.missing == recording.missing
    if where == "middle":
        assert "the operator side's end metadata" in missing and "the remote side's end metadata" in missing
        assert report.figures["duration_s"] < live["duration_s"]
    if where == "summary":
        assert "end metadata" not in missing
        assert report.figures["tracking_rms_mm"] == live["tracking_rms_mm"]
    runner = CliRunner()
    result = runner.invoke(app, ["report", str(cut), "--no-plot", "--json", str(tmp_path / "r.json")])
    assert result.exit_code == 0, result.output
    assert "the file is incomplete" in result.output
    assert json.loads((tmp_path / "r.json").read_text())["missing"] == recording.missing


def test_report_writes_its_json_and_plot(recorded, tmp_path):
    live, path, _ = recorded
    out, png = tmp_path / "report.json", tmp_path / "plot.png"
    result = CliRunner().invoke(app, ["report", str(path), "--json", str(out), "--plot", str(png)])
    assert result.exit_code == 0, result.output
    figures = json.loads(out.read_text())
    assert figures["tracking_rms_mm"] == live["tracking_rms_mm"] and figures["missing"] == []
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_a_file_that_is_no_recording_is_refused_with_a_line(tmp_path):
    bogus = tmp_path / "bogus.mcap"
    bogus.write_bytes(b"not an mcap file at all")
    result = CliRunner().invoke(app, ["report", str(bogus), "--no-plot"])
    assert result.exit_code == 2 and "not an MCAP file" in result.output
