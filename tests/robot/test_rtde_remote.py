"""`dualtwin remote --robot ur:HOST`: the remote side on a real UR, against the loopback fake UR controller.

The run is the real CLI command in this process (the fake is in its own, tests/fakes/ur_controller.py),
with ur_rtde in a child process of its own (RtdeProcessUR): it serves at the controller's rate, stops the
arm with servoStop at the end and the script on close; a crashed child, or a lost controller, is a fault
the side reports, not the end of the remote.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import socket
import sys
import threading
import time

import pytest
from typer.testing import CliRunner

from dualtwin.cli import app
from fakes.ur_controller import (
    CMD_SERVO_STOP,
    CMD_SET_WATCHDOG,
    CMD_STOP_SCRIPT,
    FakeUrControllerProcess,
    free_loopback_host,
)

runner = CliRunner()


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.mark.parametrize(("series", "rate_hz"), [("e", 500.0), ("cb3", 125.0)])
def test_remote_robot_ur_serves_the_real_driver_at_the_controllers_rate(tmp_path, series, rate_hz):
    pytest.importorskip("rtde_control", reason="ur_rtde is not installed (pip install 'dualtwin[ur]')")
    out = tmp_path / "remote.json"
    with FakeUrControllerProcess(free_loopback_host(), series=series) as fake:
        result = runner.invoke(
            app,
            [
                "remote",
                "--robot",
                # A slower watchdog than the default 10 Hz: a loaded test machine can keep this process off
                # the CPU for 100 ms (measured: 1 run in 37 at load 10), and a real controller's watchdog
                # would then rightly end the program before stopScript. Its 10 Hz behaviour: test_rtde.py.
                f"ur:{fake.host},watchdog_hz=2",
                "--listen",
                f"127.0.0.1:{free_udp_port()}",
                "--duration",
                "2",  # long enough that a loaded machine still runs ticks after the loop's set-up
                "--json",
                str(out),
                "--insecure",
            ],
        )
        assert result.exit_code == 0, result.output
        written = json.loads(out.read_text())
        assert written["stats"]["ticks"] > 0, result.output
        assert fake.call("command_types")[-3:] == [CMD_SET_WATCHDOG, CMD_SERVO_STOP, CMD_STOP_SCRIPT]
        assert [args[0] for _, cmd, args in fake.get("commands") if cmd == CMD_SET_WATCHDOG] == [2.0]
        # No operator came: the arm was held where it stood, streamed every tick at the controller's period
        # (its servo loop runs at the controller's rate), and the watchdog never tripped.
        calls = fake.get("servoj_calls")
        assert calls and all(call.time_s == pytest.approx(1.0 / rate_hz) for call in calls)
        assert not fake.get("watchdog_tripped")
        # The ur_rtde process's own status at close is in the report: every servoJ it made reached the
        # fake (its stopScript came after them on the same connection), and what it took of the channel.
        rtde = written["rtde"]
        assert rtde["servo_calls"] == len(calls) and rtde["servo_rate_hz"] == rate_hz
        assert rtde["pid"] != os.getpid() and rtde["device_fault"] == "" and not rtde["gc_enabled"]
        stops = sum(cmd == CMD_SERVO_STOP for _, cmd, _ in fake.get("commands"))
        assert rtde["commands_applied"] == rtde["servo_calls"] + stops + rtde["commands_overwritten"]
        assert rtde["missed_periods"] >= 0 and rtde["publishes"] > 0


def test_remote_robot_option_says_what_it_takes():
    result = runner.invoke(app, ["remote", "--help"])
    assert "--robot" in result.output and "ur:HOST" in result.output
    result = runner.invoke(app, ["remote", "--robot", "kuka:10.0.0.2"])
    assert result.exit_code == 2 and "sim or ur:HOST" in result.output
    result = runner.invoke(app, ["remote", "--robot", "ur:10.0.0.2,gripper=2f140"])
    assert result.exit_code == 2 and "gripper=robotiq|none" in result.output
    result = runner.invoke(app, ["remote", "--robot", "ur:10.0.0.2,watchdog_hz=fast"])
    assert result.exit_code == 2 and "takes a number (Hz), got 'fast'" in result.output
    result = runner.invoke(app, ["remote", "--robot", "ur:10.0.0.2,watchdog_hz=500"])
    assert result.exit_code == 2 and "watchdog_min_frequency_hz" in result.output
    result = runner.invoke(app, ["remote", "--robot", "ur:10.0.0.2", "--camera", "sim"])
    assert result.exit_code == 2 and "--camera realsense[:SERIAL]" in result.output
    # A RealSense beside a real UR takes its extrinsics from the scene file (test_remote_realsense.py).
    result = runner.invoke(app, ["remote", "--robot", "ur:10.0.0.2", "--camera", "realsense"])
    assert result.exit_code == 2 and "needs its extrinsics" in result.output


def test_remote_robot_ur_without_ur_rtde_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "rtde_control", None)  # `import rtde_control` now raises ImportError
    args = ["remote", "--robot", "ur:10.0.0.2", "--listen", f"127.0.0.1:{free_udp_port()}", "--insecure"]
    result = runner.invoke(app, [*args, "--duration", "1"])
    assert result.exit_code == 2 and "pip install 'dualtwin[ur]'" in result.output


def _remote_args(fake, out) -> list[str]:
    return [
        "remote",
        "--robot",
        f"ur:{fake.host},watchdog_hz=2",  # as above: a loaded machine's 100 ms stall is no fault here
        "--listen",
        f"127.0.0.1:{free_udp_port()}",
        "--duration",
        "30",  # ended by the fault long before
        "--json",
        str(out),
        "--insecure",
    ]


def _once_streaming(fake, act) -> threading.Thread:
    """Run act(ur_rtde child process) in a thread once the remote streams servoJ to the fake."""

    def watch() -> None:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            children = [p for p in multiprocessing.active_children() if p.name == "dualtwin-rtde-robot"]
            if children and len(fake.get("servoj_calls")) > 10:
                act(children[0])
                return
            time.sleep(0.05)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


def test_remote_robot_ur_reports_a_crashed_ur_rtde_process_as_a_fault_and_writes_its_report(tmp_path):
    pytest.importorskip("rtde_control", reason="ur_rtde is not installed (pip install 'dualtwin[ur]')")
    out = tmp_path / "remote.json"
    with FakeUrControllerProcess(free_loopback_host()) as fake:
        watcher = _once_streaming(fake, lambda child: os.kill(child.pid, signal.SIGSEGV))
        result = runner.invoke(app, _remote_args(fake, out))
        watcher.join(5.0)
        assert result.exit_code == 3, result.output  # the fault's exit code, after the report
        written = json.loads(out.read_text())
        fault = written["stats"]["fault"]
        assert "was ended by SIGSEGV (signal 11)" in fault and "watchdog stops" in fault, fault
        assert written["rtde"] is None  # a dead child has no status to give: the fault says how it ended
        # Nothing stopped the program but the controller's watchdog: no servoJ came after the crash.
        deadline = time.monotonic() + 2.0
        while not fake.get("watchdog_tripped") and time.monotonic() < deadline:
            time.sleep(0.01)
        assert fake.get("watchdog_tripped") and not fake.get("program_running")


def test_remote_robot_ur_reports_a_lost_controller_as_a_fault_and_writes_its_report(tmp_path):
    pytest.importorskip("rtde_control", reason="ur_rtde is not installed (pip install 'dualtwin[ur]')")
    out = tmp_path / "remote.json"
    with FakeUrControllerProcess(free_loopback_host()) as fake:
        watcher = _once_streaming(fake, lambda child: fake.kill())
        result = runner.invoke(app, _remote_args(fake, out))
        watcher.join(5.0)
        assert result.exit_code == 3, result.output
        fault = json.loads(out.read_text())["stats"]["fault"]
        # However the lost controller shows first, it is the fault: ur_rtde's own DeviceError, its segfault
        # on this (its servoJ/receive-thread race), or the gripper's URCap socket on that controller closing
        # (the same process served it: which the servo tick meets first depends on the load).
        lost_gripper = f"URCap on {fake.host} closed its socket" in fault
        assert "connection" in fault.lower() or "SIGSEGV (signal 11)" in fault or lost_gripper, fault
