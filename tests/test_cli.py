"""The `dualtwin` command as a user runs it: help, doctor, snapshot, bad scene files."""

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from dualtwin.cli import app
from dualtwin.errors import DualTwinError

runner = CliRunner()


def test_help_lists_the_commands():
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for command in ("demo", "snapshot", "doctor"):
        assert command in result.output


def test_doctor_finds_egl_rendering_and_says_what_to_do_about_missing_extras():
    result = subprocess.run(
        [sys.executable, "-m", "dualtwin", "doctor"], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert "ok  rendering (egl)" in result.stdout
    for name in ("OpenHaptics", "RealSense", "ur_rtde", "zenoh", "onnxruntime"):
        assert name in result.stdout
    # Every missing piece comes with an instruction.
    lines = result.stdout.splitlines()
    for i, line in enumerate(lines):
        if line.strip().startswith("--"):
            assert "→" in lines[i + 1]


def test_snapshot_writes_the_d415_colour_depth_and_overview_panels(tmp_path):
    out = tmp_path / "shot.png"
    result = runner.invoke(app, ["snapshot", "--out", str(out)])
    assert result.exit_code == 0, result.output
    image = np.asarray(Image.open(out))
    assert image.shape == (600, 640 + 640 + 800, 3)
    # The panels are not blank: the scene has structure in each.
    for x0, x1 in ((0, 640), (640, 1280), (1280, 2080)):
        assert image[:, x0:x1].std() > 20


def test_snapshot_rejects_a_scene_file_with_a_typo_naming_the_key(tmp_path):
    scene = tmp_path / "scene.toml"
    scene.write_text("[sheet.spiral]\npath_widht_m = 0.004\n")
    result = runner.invoke(app, ["snapshot", "--scene", str(scene), "--out", str(tmp_path / "x.png")])
    assert result.exit_code == 2
    assert "path_widht_m" in result.output and "valid keys" in result.output


def test_snapshot_rejects_a_malformed_toml_with_its_line(tmp_path):
    scene = tmp_path / "scene.toml"
    scene.write_text("[table]\nheight_m = = 0.8\n")
    result = runner.invoke(app, ["snapshot", "--scene", str(scene), "--out", str(tmp_path / "x.png")])
    assert result.exit_code == 2
    assert "line 2" in result.output


DEMO_KEYS = [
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
    "lag_ms",
    "loop1_rate_hz",
    "loop1_p99_ms",
    "servo_rate_hz",
    "servo_missed_ratio",
    "watchdog_holds",
    "stylus_force_max_n",
    "stylus_force_mean_n",
    "contact_time_s",
    "tracking_measured_rms_mm",
    "perception_fps",
    "foreign_objects_seen",
    "clouds_sent",
    "clouds_received",
]


def test_demo_runs_both_sides_and_writes_the_summary_json(tmp_path):
    out = tmp_path / "summary.json"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "dualtwin",
            "demo",
            "--duration",
            "4",
            "--rtt-ms",
            "20",
            "--headless",
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Summary" in result.stdout and "t=" not in result.stdout  # headless: no progress lines
    summary = json.loads(out.read_text())
    for key in DEMO_KEYS:
        assert key in summary, key
    assert summary["pose_frame_bytes"] <= 46 and summary["rtt_ms"] == 20
    assert summary["pose_frames_applied"] > 0
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    expected = {"operator": cores[:1], "remote": cores[1:2]} if len(cores) >= 2 else None
    assert summary["pinned_cores"] == expected  # each side on a core of its own where there are two
    # The default scene has no foreign object: perception is off, and the table says so.
    assert summary["perception"] is False and summary["perception_fps"] is None
    assert "off" in result.stdout
    # No --video-feedback: no video went, and the table has no video lines.
    assert summary["video"] is False and summary["video_bytes_per_s"] == 0 and "video" not in result.stdout


def test_no_pin_lets_the_demo_sides_share_every_core(monkeypatch):
    import dualtwin.experiments.demo as demo_module

    seen = []

    def fake_run_demo(config, report=None, stop=None):
        seen.append(config.pin_cores)
        raise DualTwinError("stopped by the test")

    monkeypatch.setattr(demo_module, "run_demo", fake_run_demo)
    for args, pinned in (([], True), (["--no-pin"], False)):
        result = runner.invoke(app, ["demo", "--duration", "2", "--headless", *args])
        assert result.exit_code == 2 and "stopped by the test" in result.output
        assert seen.pop() is pinned


def test_a_one_second_demo_reports_what_it_has_and_its_children_log_to_the_log_file(tmp_path):
    out, log = tmp_path / "summary.json", tmp_path / "run.log"
    result = subprocess.run(
        [sys.executable, "-m", "dualtwin", "demo", "--headless", "--duration", "1", "--json", str(out)]
        + ["--log-level", "info", "--log-file", str(log)],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Traceback" not in result.stdout + result.stderr
    assert "tracking: not computed — the run was shorter than the 2 s settling time" in result.stdout, (
        result.stdout
    )
    assert "robot behind DT1 (best-aligned lag)           n/a" in result.stdout, result.stdout
    summary = json.loads(out.read_text())
    assert summary["lag_ms"] is None and summary["tracking_rms_mm"] is None
    assert summary["pose_frames_applied"] > 0 and "tracking" in summary["not_computed"]
    # Every process of the run logs to the one file, each line naming its process; none to stderr.
    logged = log.read_text()
    assert "INFO dualtwin-remote dualtwin.sides.remote: robot connected" in logged
    assert "INFO dualtwin-haptic-device dualtwin.haptics.device_loop: haptic device loop started" in logged
    assert "INFO dualtwin-operator dualtwin.sides.operator: calibrated" in logged
    assert "INFO" not in result.stderr


def test_demo_rejects_bad_flags_with_what_to_do():
    result = runner.invoke(app, ["demo", "--scaling", "huge"])
    assert result.exit_code == 2 and "micro" in result.output
    result = runner.invoke(app, ["demo", "--pose-rate-hz", "300"])
    assert result.exit_code == 2 and "divide" in result.output
    # 10 Hz at most cannot keep the remote's watchdog fed on change; at a fixed rate it is the user's choice.
    result = runner.invoke(app, ["demo", "--pose-rate-hz", "10"])
    assert result.exit_code == 2 and "keepalive" in result.output and "fixed rate" in result.output
    result = runner.invoke(app, ["operator", "--remote", "nohost"])
    assert result.exit_code == 2 and "HOST:PORT" in result.output


def test_a_bad_flag_value_ends_in_one_error_line_and_exit_2_without_a_traceback():
    for args in (
        ["demo", "--scaling", "huge"],
        ["remote", "--listen", "nohost"],
        ["trace", "--speed-mm-s", "0"],
    ):
        result = subprocess.run(
            [sys.executable, "-m", "dualtwin", *args], capture_output=True, text=True, timeout=120
        )
        assert result.returncode == 2, (args, result.stdout, result.stderr)
        assert "Traceback" not in result.stdout + result.stderr
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), (args, result.stderr)


def test_a_recorded_stylus_stream_replays_through_the_lockstep_demo_to_the_same_run(tmp_path):
    recording, first, second = tmp_path / "stylus.csv", tmp_path / "a.json", tmp_path / "b.json"
    for args, out in (
        (["--record-stylus", str(recording)], first),
        (["--device", f"replay:{recording}"], second),
    ):
        # In this process: a lock-step demo starts none (a command of its own would import the stack again).
        result = runner.invoke(
            app, ["demo", "--lockstep", "--duration", "8", "--headless", "--json", str(out), *args]
        )
        assert result.exit_code == 0, result.output
    assert recording.read_text().startswith("# dualtwin stylus recording v2")
    recorded, replayed = json.loads(first.read_text()), json.loads(second.read_text())
    assert replayed["device"].startswith("replay:")
    # The same hand, so the same motion: the pen reaches the paper and the robot follows alike; on
    # simulated time, to the millisecond.
    assert replayed["contact_time_s"] > 0.5 and recorded["contact_time_s"] > 0.5
    assert replayed["lag_ms"] == recorded["lag_ms"]
    assert replayed["tracking_rms_mm"] == pytest.approx(recorded["tracking_rms_mm"], abs=0.002)
    assert replayed["stylus_force_max_n"] == pytest.approx(recorded["stylus_force_max_n"], rel=0.01)


def test_perception_flags_are_explained_and_bad_ones_say_what_to_do():
    result = runner.invoke(app, ["demo", "--help"])
    assert "--no-perception" in result.output and "foreign objects" in result.output
    result = runner.invoke(app, ["remote", "--help"])
    assert "--camera" in result.output and "realsense" in result.output
    result = runner.invoke(app, ["remote", "--camera", "realsense"])
    assert result.exit_code == 2 and "--robot ur:HOST" in result.output and "--camera sim" in result.output
    result = runner.invoke(app, ["remote", "--camera", "kinect"])
    assert result.exit_code == 2 and "auto, sim, none, realsense" in result.output
    result = runner.invoke(app, ["demo", "--perception", "--perception-rate-hz", "0"])
    assert result.exit_code == 2 and "rate_hz" in result.output


def test_demo_with_a_touch_but_no_sdk_fails_at_once_naming_the_virtual_devices():
    result = runner.invoke(app, ["demo", "--device", "touch", "--duration", "2"])
    assert result.exit_code == 2
    assert "OpenHaptics" in result.output and "--device spiral" in result.output
    result = runner.invoke(app, ["demo", "--device", "mouse"])
    assert result.exit_code == 2 and "replay:FILE" in result.output


def test_lockstep_is_explained_and_refuses_a_real_time_device():
    result = runner.invoke(app, ["demo", "--help"])
    assert "--lockstep" in result.output and "simulated" in result.output
    result = runner.invoke(app, ["demo", "--lockstep", "--device", "touch", "--duration", "2"])
    assert result.exit_code == 2 and "real time" in result.output and "--device spiral" in result.output


def test_snapshot_with_objects_shows_the_physical_worlds_extra_objects(tmp_path):
    scene = tmp_path / "scene.toml"
    scene.write_text(
        '[[object]]\nshape = "box"\nsize_m = [0.05, 0.05, 0.05]\npos_m = [0.0, -0.1, 0.025]\n'
        "rgba = [0.9, 0.1, 0.1, 1]\n"
    )
    shots = []
    for extra in ([], ["--objects"]):
        out = tmp_path / f"shot{len(shots)}.png"
        result = runner.invoke(app, ["snapshot", "--scene", str(scene), "--out", str(out), *extra])
        assert result.exit_code == 0, result.output
        shots.append(np.asarray(Image.open(out)).astype(int))
    red = [((s[..., 0] > 180) & (s[..., 1] < 60) & (s[..., 2] < 60)).sum() for s in shots]
    assert red[0] < 50 < red[1]  # the twin's view has no red box; the physical world's has


def test_a_malformed_physical_table_is_refused_naming_its_line(tmp_path):
    scene = tmp_path / "scene.toml"
    scene.write_text("[table]\nheight_m = 0.75\n\n[physical]\nbase_offset_m = [0.3, 0, 0]\n")
    for command in (["demo"], ["remote"], ["eval", "foreign"], ["trace"]):
        result = runner.invoke(app, [*command, "--scene", str(scene)])
        assert result.exit_code == 2, (command, result.output)
        assert "scene.toml:5: [physical]" in result.output and "base_offset_m" in result.output, result.output


def _listening_remote(port: int, *args: str) -> tuple[subprocess.Popen, list[str]]:
    """Start `dualtwin remote` on 127.0.0.1:port; return it once it listens, and the lines it printed."""
    remote = subprocess.Popen(
        [sys.executable, "-m", "dualtwin", "remote", "--listen", f"127.0.0.1:{port}", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    before: list[str] = []
    while "listening on 127.0.0.1:" not in (line := remote.stdout.readline()):
        if not line:
            remote.kill()
            raise AssertionError("".join(before))
        before.append(line)
    return remote, before


def test_sigterm_stops_the_remote_side_and_it_still_writes_its_report(tmp_path):
    import signal
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    out = tmp_path / "remote.json"
    # The physical world's base stands 3 mm off where the twins believe it: the true tip shows it, the
    # tip computed from the measured joints does not.
    scene = tmp_path / "scene.toml"
    scene.write_text("[physical]\nbase_offset_m = [0.003, 0.0, 0.0]\n")
    remote, before = _listening_remote(
        port,
        "--duration",
        "120",
        "--json",
        str(out),
        "--log",
        str(tmp_path / "remote.npz"),
        "--scene",
        str(scene),
        "--insecure",
    )
    try:
        # It says what it enforces, and that its link is not authenticated, before it listens.
        assert any("the remote enforces" in b for b in before) and any("geofence" in b for b in before)
        assert any("--insecure: the link is not authenticated" in b for b in before)
        time.sleep(1.0)  # let the servo loop run
        remote.send_signal(signal.SIGTERM)
        output = remote.communicate(timeout=60)[0]
    finally:
        remote.kill()
    assert remote.returncode == 0, output
    assert "stopped" in output
    assert json.loads(out.read_text())["stats"]["ticks"] > 0
    log = np.load(tmp_path / "remote.npz")
    assert len(log["time_s"]) > 0 and log["physical_tip_m"].shape == (len(log["time_s"]), 3)
    assert len(log["tick_time_s"]) > 0 and log["measured_tip_m"].shape == (len(log["tick_time_s"]), 3)
    # One wall clock: the world records its tip during a tick's servo call, before the tick is logged.
    world_t, tick_t = log["time_s"], log["tick_time_s"]
    assert world_t[0] <= tick_t[0] and tick_t[-2] <= world_t[-1] <= tick_t[-1]
    offset = log["physical_tip_m"][-1] - log["measured_tip_m"][-1]
    np.testing.assert_allclose(offset, [0.003, 0.0, 0.0], atol=2e-4)  # the offset, less sag and encoders


def test_ctrl_c_stops_the_demo_early_and_it_still_prints_and_writes_its_summary(tmp_path):
    import os
    import signal

    out = tmp_path / "demo.json"
    demo = subprocess.Popen(
        [sys.executable, "-m", "dualtwin", "demo", "--duration", "60", "--json", str(out), "--no-console"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,  # its own process group, as a terminal's Ctrl-C reaches every process
    )
    try:
        for line in demo.stdout:  # wait until the operator side runs
            if line.startswith("t=  2."):
                break
        os.killpg(demo.pid, signal.SIGINT)
        output = demo.communicate(timeout=90)[0]
    finally:
        if demo.poll() is None:
            os.killpg(demo.pid, signal.SIGKILL)
    assert demo.returncode == 0, output
    assert "stopped early" in output and "Summary" in output
    summary = json.loads(out.read_text())
    # The send-on-delta stream: a full frame at least every 96 ms (the small keepalives between them are
    # not pose frames), so more than 15 in the 2 s the operator ran.
    assert 2.0 < summary["duration_s"] < 30.0 and summary["pose_frames_applied"] > 15


def test_the_deadman_flag_is_explained_and_bad_forms_are_refused_naming_the_valid_ones():
    result = runner.invoke(app, ["operator", "--help"])
    assert "--deadman" in result.output and "evdev" in result.output
    result = runner.invoke(app, ["demo", "--deadman", "pedal", "--duration", "2"])
    assert result.exit_code == 2 and "touch:clutch" in result.output and "evdev:" in result.output
    result = runner.invoke(
        app, ["operator", "--remote", "127.0.0.1:47000", "--deadman", "evdev:/nonexistent", "--insecure"]
    )
    assert result.exit_code == 2 and "/nonexistent" in result.output


def test_a_bad_geofence_is_refused_naming_the_value_and_the_remote_prints_its_fence(tmp_path):
    result = runner.invoke(app, ["remote", "--geofence", "0.1,-0.1,-0.1,0.1,0,0.1", "--duration", "1"])
    assert result.exit_code == 2 and "geofence" in result.output and "0.1" in result.output
    result = runner.invoke(app, ["demo", "--geofence", "nan,1,0,1,0,1", "--duration", "2"])
    assert result.exit_code == 2 and "geofence" in result.output
    scene = tmp_path / "scene.toml"
    scene.write_text(
        "[safety]\n[[safety.keep_out]]\nlower_m = [-0.05, -0.05, 0.05]\nupper_m = [0.05, 0.05, 0.2]\n"
    )
    result = runner.invoke(app, ["demo", "--scene", str(scene), "--duration", "2"])
    assert result.exit_code == 2 and "keep" in result.output and "home" in result.output


def test_a_demo_whose_robot_a_fatal_fault_stopped_writes_its_summary_and_exits_3(tmp_path, monkeypatch):
    import dataclasses

    from dualtwin.experiments import lockstep

    real = lockstep.run_lockstep

    def faulted(config, report=None, stop=None):
        summary, ink = real(dataclasses.replace(config, duration_s=1.0), report, stop)
        return dataclasses.replace(summary, fault="RMPflow returned a non-finite joint target"), ink

    monkeypatch.setattr(lockstep, "run_lockstep", faulted)
    out = tmp_path / "demo.json"
    result = runner.invoke(app, ["demo", "--lockstep", "--duration", "1", "--json", str(out), "--headless"])
    assert result.exit_code == 3, result.output
    assert "fatal fault" in result.output and "non-finite" in result.output
    assert json.loads(out.read_text())["fault"] == "RMPflow returned a non-finite joint target"


def test_fixed_rate_sends_every_pose_at_the_pose_rate_and_the_default_sends_on_change(tmp_path):
    figures = {}
    for flags in ([], ["--fixed-rate"]):
        out = tmp_path / f"demo{len(flags)}.json"
        args = ["demo", "--lockstep", "--headless", "--duration", "3", "--json", str(out), *flags]
        result = runner.invoke(app, args)
        assert result.exit_code == 0, result.output
        figures[bool(flags)] = json.loads(out.read_text())
    fixed, delta = figures[True], figures[False]
    assert fixed["fixed_rate"] and fixed["pose_frames_sent"] == 300 and fixed["pose_keepalives"] == 0
    # 100 poses a second, and the clock heartbeats beside them; on the wire 28 B more a datagram.
    frame = fixed["pose_frame_bytes"]
    heartbeats_per_s = fixed["uplink_bytes_per_s"] - 100 * frame
    assert 0 < heartbeats_per_s < 200
    assert fixed["uplink_wire_bytes_per_s"] > fixed["uplink_bytes_per_s"] + 100 * 28
    # On change: 65 datagrams of the pose stream, 29 of them small keepalives (why those counts:
    # tests/experiments/test_lockstep.py).
    assert not delta["fixed_rate"] and delta["pose_frames_sent"] == 36 and delta["pose_keepalives"] == 60
    assert delta["pose_keepalive_messages"] == 29


def test_operator_and_remote_refuse_to_start_without_a_key_or_insecure_and_say_how():
    for args in (["operator", "--remote", "127.0.0.1:47000"], ["remote", "--duration", "1"]):
        result = runner.invoke(app, args)
        assert result.exit_code == 2, (args, result.output)
        assert "dualtwin keygen --out" in result.output and "--insecure" in result.output, result.output
    result = runner.invoke(app, ["remote", "--duration", "1", "--key", "k", "--insecure"])
    assert result.exit_code == 2 and "contradict" in result.output


def test_a_remote_with_a_key_serves_the_operator_with_that_key_and_nobody_else(tmp_path):
    import socket

    key, other = tmp_path / "link.key", tmp_path / "other.key"
    for path in (key, other):
        result = runner.invoke(app, ["keygen", "--out", str(path)])
        assert result.exit_code == 0, result.output
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    remote_json = tmp_path / "remote.json"
    remote, before = _listening_remote(
        port, "--duration", "60", "--key", str(key), "--json", str(remote_json)
    )
    try:
        assert any("authenticated and encrypted with key" in b for b in before), before
        # The operators run in this process (a command of its own would import the stack again): the remote
        # serving them is the command of its own.
        operator = ["operator", "--remote", f"127.0.0.1:{port}", "--no-console"]
        # First an operator with another key: refused at the handshake, it moves nothing.
        stranger = runner.invoke(
            app,
            [*operator, "--key", str(other), "--duration", "2", "--json", str(tmp_path / "stranger.json")],
        )
        assert stranger.exit_code == 0, stranger.output
        refused = json.loads((tmp_path / "stranger.json").read_text())
        assert refused["link_security"]["handshakes_completed"] == 0
        assert refused["stats"]["robot_states_received"] == 0
        # Then the operator with the key: it drives.
        driver = runner.invoke(
            app, [*operator, "--key", str(key), "--duration", "3", "--json", str(tmp_path / "operator.json")]
        )
        assert driver.exit_code == 0, driver.output
        remote.send_signal(__import__("signal").SIGTERM)
        remote.communicate(timeout=60)
    finally:
        remote.kill()
    op = json.loads((tmp_path / "operator.json").read_text())
    rem = json.loads(remote_json.read_text())
    # The key's operator drives: its poses are applied and the robot's states come back. How many in its 3 s
    # is the machine's: quiet, some 20 datagrams a second and over 50 states; at load 20-30, 8 states after
    # 4 handshakes (a starved remote answered the Inits late). The rates are the lock-step tests'.
    assert op["link_security"]["handshakes_completed"] >= 1 and op["stats"]["robot_states_received"] > 0
    assert rem["stats"]["pose_frames_applied"] > 0
    assert rem["link_security"]["handshakes_refused"] >= 1  # the stranger's Inits
    # Every datagram the operator's socket sent was sealed, or a handshake's (a 45 B Init, a 13 B Confirm
    # per session), and none of the sealed ones (poses, heartbeats) was over 46 B.
    security = op["link_security"]
    handshake_bytes = 45 * security["handshakes_sent"] + 13 * security["handshakes_completed"]
    assert op["link_sent"]["bytes"] == security["sealed_bytes"] + handshake_bytes
    assert security["sealed_bytes"] <= 46 * security["sealed"]


def test_eval_foreign_takes_the_scenes_d415s_by_name_and_refuses_others(tmp_path):
    from pathlib import Path

    scene = Path(__file__).parents[1] / "examples" / "scenes" / "two_cameras.toml"
    out = tmp_path / "two.json"
    result = runner.invoke(
        app,
        [
            "eval",
            "foreign",
            "--scene",
            str(scene),
            "--frames",
            "1",
            "--cameras",
            "d415_side",
            "--json",
            str(out),
        ],
    )
    assert result.exit_code == 0, result.output
    figures = json.loads(out.read_text())
    assert figures["cameras"] == ["d415_side"] and "fused_surface_coverage_min" in figures
    refused = runner.invoke(app, ["eval", "foreign", "--scene", str(scene), "--cameras", "d415,overview"])
    assert refused.exit_code == 2, refused.output
    assert "camera 'overview' is kind 'view'" in refused.output
