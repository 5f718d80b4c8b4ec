"""`--video-feedback` as a user runs it: the demo's two processes send the camera's JPEG frames over the
secure link, and the summary counts their bytes apart from the twin's downlink."""

import json
import subprocess
import sys

from typer.testing import CliRunner

from dualtwin.cli import app

runner = CliRunner()


def test_video_feedback_is_explained_on_demo_and_remote():
    for command in ("demo", "remote"):
        result = runner.invoke(app, [command, "--help"])
        assert "--video-feedback" in result.output and "JPEG" in result.output, command


def test_the_demo_with_video_feedback_reports_the_videos_bytes_apart_from_the_downlink(tmp_path):
    out = tmp_path / "summary.json"
    result = subprocess.run(
        [sys.executable, "-m", "dualtwin", "demo", "--video-feedback", "--headless", "--duration", "3"]
        + ["--json", str(out)],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    summary = json.loads(out.read_text())
    assert summary["video"] is True and summary["video_bytes_per_s"] > 0 and summary["video_frames_per_s"] > 0
    # A frame is many datagrams: the video costs more than the twin's whole downlink.
    assert summary["video_bytes_per_s"] > summary["downlink_bytes_per_s"] > 0
    assert "video feedback" in result.stdout and "video frames rebuilt per second" in result.stdout
