"""run_remote with the robot in its own process (robot/sim_process.py): poses over UDP on loopback move
the robot process's arm, the run ends with the arm stopped on purpose (no watchdog trip), and the ground
truth comes from the robot process's owner. Real time: generous bounds, nothing timed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest

from dualtwin.errors import ConfigError
from dualtwin.link.messages import PoseFrame, encode, now_us
from dualtwin.link.udp import UdpConfig, UdpTransport
from dualtwin.perception.live_process import PerceptionOptions
from dualtwin.robot.sim_process import RobotProcess
from dualtwin.robot.simulated import SimulatedUR3Config
from dualtwin.runtime.clock import REAL_CLOCK
from dualtwin.runtime.deadline import DeadlineLoop
from dualtwin.sides.remote import RemoteConfig
from dualtwin.sides.runner import INSECURE, LinkOptions, run_remote, with_physical_truth
from dualtwin.sim.variant import PhysicalVariant
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.twin import DigitalTwin
from fakes.clock_peer import sync_clocks

DOWN = (0.0, 1.0, 0.0, 0.0)  # pen pointing down: 180° about x
SRC = Path(__file__).resolve().parents[2] / "src"


def _home_tip() -> np.ndarray:
    twin = DigitalTwin(SceneConfig(), name="test")
    twin.sync_joints(np.array(SceneConfig().home_joints_rad))
    return twin.tool_tip_pose().position.copy()


@pytest.mark.slow
def test_poses_move_the_robot_process_and_the_run_ends_with_the_arm_stopped_on_purpose():
    with RobotProcess() as robot:
        address: list = []
        result: dict = {}
        ready = threading.Event()

        def remote() -> None:
            def on_ready(a):
                address.append(a)
                ready.set()

            try:
                result["report"] = run_remote(
                    RemoteConfig(),
                    SimulatedUR3Config(),
                    UdpConfig(),
                    LinkOptions(),
                    INSECURE,  # this test's poses are plain datagrams from a bare socket
                    4.0,
                    ready=on_ready,
                    robot_process=robot.name,
                )
            except BaseException as exc:
                result["error"] = exc
                ready.set()

        thread = threading.Thread(target=remote)
        thread.start()
        try:
            assert ready.wait(60) and "error" not in result, result.get("error")
            host, port = address[0]
            start = _home_tip()
            with UdpTransport(UdpConfig(remote_host=host, remote_port=port)) as operator:
                _send_poses(operator, start, 0.02, 100)  # 1 s: 20 mm along x, from the held tip
        finally:
            thread.join(30)
        assert "error" not in result, result.get("error")
        report = result["report"]
        assert report.stats.pose_frames_applied > 50
        assert len(report.time_s) == 0 and len(report.physical_tip_m) == 0, "no ground truth in the remote"
        final = robot.stop()
    # The remote's servo stream drove the robot process; the run ended with stop(), not the watchdog.
    assert final.watchdog_trips == 0 and final.rejected_commands == 0
    assert final.commands_applied >= report.stats.ticks - 5
    report = with_physical_truth(report, final.truth)
    tip = report.physical_tip_m
    assert len(tip) == len(report.time_s) > 0
    moved_m = tip[-1] - tip[0]
    assert 0.015 < moved_m[0] < 0.025 and abs(moved_m[1]) < 0.005, f"the tip moved {moved_m} m"


REMOTE = """
    import sys
    from dualtwin.link.udp import UdpConfig
    from dualtwin.robot.simulated import SimulatedUR3Config
    from dualtwin.sides.remote import RemoteConfig
    from dualtwin.sides.runner import INSECURE, LinkOptions, run_remote

    if __name__ == "__main__":
        run_remote(
            RemoteConfig(), SimulatedUR3Config(), UdpConfig(), LinkOptions(), INSECURE, 60.0,
            ready=lambda address: print(address[0], address[1], flush=True),
            robot_process=sys.argv[1],
        )
"""


def _send_poses(
    operator: UdpTransport, start: np.ndarray, speed_m_s: float, ticks: int, seq0: int = 0
) -> None:
    sync_clocks(operator, REAL_CLOCK, lambda: REAL_CLOCK.sleep(0.005), max_steps=400)  # the heartbeats first
    loop = DeadlineLoop(100.0)
    for k in range(ticks):
        loop.wait()
        position = start + np.array([speed_m_s * k / 100.0, 0.0, 0.0])
        frame = PoseFrame(
            seq=seq0 + k,
            send_time_us=now_us(REAL_CLOCK),
            position_m=tuple(position),
            orientation=DOWN,
            deadman_held=True,
        )
        operator.send(encode(frame))


@pytest.mark.slow
def test_the_remote_process_sigkilled_mid_motion_the_robot_process_stops_the_arm_within_half_a_second():
    # The `dualtwin eval faults` path: the robot process is this test's, the remote a process attached to it.
    with RobotProcess() as robot:
        env = dict(os.environ, PYTHONPATH=str(SRC), MUJOCO_GL="egl")
        remote = subprocess.Popen(
            [sys.executable, "-c", textwrap.dedent(REMOTE), robot.name],
            stdout=subprocess.PIPE,
            stdin=subprocess.DEVNULL,
            text=True,
            env=env,
        )
        try:
            host, port = remote.stdout.readline().split()
            with UdpTransport(UdpConfig(remote_host=host, remote_port=int(port))) as operator:
                _send_poses(operator, _home_tip(), 0.05, 60)  # 0.6 s at 50 mm/s: moving when killed
                killed_at_s = REAL_CLOCK.wall_time()
                os.kill(remote.pid, signal.SIGKILL)
        finally:
            remote.kill()
            remote.wait(10)
        REAL_CLOCK.sleep(1.0)  # the robot process runs on: its watchdog, then a record of the arm at rest
        truth = robot.truth()
        final = robot.stop()
    tip = truth.tip
    speed = np.linalg.norm(np.diff(tip.position_m, axis=0), axis=1) / np.diff(tip.time_s)
    before = (tip.wall_time_s[1:] > killed_at_s - 0.1) & (tip.wall_time_s[1:] <= killed_at_s)
    assert speed[before].max() > 0.02, "the tip should have been moving when the remote was killed"
    came_to_rest_s = truth.came_to_rest_s(killed_at_s)
    assert came_to_rest_s is not None and came_to_rest_s - killed_at_s < 0.5, (came_to_rest_s, killed_at_s)
    assert final.watchdog_trips == 1, "the robot's own watchdog stopped it, nobody else could"


def test_perception_or_a_physical_variant_with_a_robot_process_is_a_config_error():
    args = (RemoteConfig(), SimulatedUR3Config(), UdpConfig(), LinkOptions(), INSECURE, 1.0)
    with pytest.raises(ConfigError, match="perception with the robot in its own process"):
        run_remote(*args, perception=PerceptionOptions(), robot_process="dualtwin_unused")
    with pytest.raises(ConfigError, match=r"RobotProcessConfig\(physical=\.\.\.\)"):
        run_remote(*args, physical=PhysicalVariant(), robot_process="dualtwin_unused")
