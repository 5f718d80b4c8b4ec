"""`--video-feedback` as a user runs it: the demo's two processes send the camera's JPEG frames over the
secure link, and the summary counts their bytes apart from the twin's downlink.

The command runs in this process (its sides' processes are real ones): a command of its own would import
the whole stack, and its fork server again, for nothing this test reads (tests/test_cli.py runs the demo
as a command of its own).
"""

import json

from typer.testing import CliRunner

from dualtwin.cli import app

runner = CliRunner()


def test_video_feedback_is_explained_on_demo_and_remote():
    for command in ("demo", "remote"):
        result = runner.invoke(app, [command, "--help"])
        assert "--video-feedback" in result.output and "JPEG" in result.output, command


def test_the_demo_with_video_feedback_reports_the_videos_bytes_apart_from_the_downlink(tmp_path):
    out = tmp_path / "summary.json"
    result = runner.invoke(
        app, ["demo", "--video-feedback", "--headless", "--duration", "3", "--no-console", "--json", str(out)]
    )
    assert result.exit_code == 0, result.output
    summary = json.loads(out.read_text())
    assert summary["video"] is True and summary["video_bytes_per_s"] > 0 and summary["video_frames_per_s"] > 0
    # A frame is many datagrams: the video costs more than the twin's whole downlink.
    assert summary["video_bytes_per_s"] > summary["downlink_bytes_per_s"] > 0
    assert "video feedback" in result.output and "video frames rebuilt per second" in result.output
