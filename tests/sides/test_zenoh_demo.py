"""The demo's two processes over Zenoh (`dualtwin demo --transport zenoh`): they behave as over UDP, and
an observer holding the observer key reads the robot's stream without disturbing it, commanding nothing.

Real time on a machine others load: these assert what load cannot break, the bounds a real-time demo over
UDP meets (tests/sides/test_two_processes.py runs those and says why; the exact figures are the lock-step
demo's). A UDP demo beside this one, as a control, cost 20 CPU-s and checked nothing those do not.
"""

from __future__ import annotations

import json
import os
import socket
import threading

import pytest
from typer.testing import CliRunner

from dualtwin.cli import app
from dualtwin.experiments.demo import DemoConfig, run_demo
from dualtwin.link.keys import generate_key, observer_key
from dualtwin.link.messages import PoseFrame, RobotState, decode, encode
from dualtwin.link.secure import LinkRole, SecureTransport
from dualtwin.link.zenoh_transport import REMOTE_ADDRESS, ZenohConfig, ZenohTransport
from dualtwin.sides.remote import RemoteConfig
from dualtwin.sides.runner import LinkSecurity

if os.environ.get("DUALTWIN_REQUIRE_ZENOH"):  # .ci/run installs the extra: there these must run
    import zenoh
else:
    zenoh = pytest.importorskip("zenoh", reason="eclipse-zenoh is not installed: pip install dualtwin[zenoh]")
pytestmark = pytest.mark.slow


def demo_summary(tmp_path, *transport: str) -> dict:
    """Run `dualtwin demo` for 6 s in this process (its sides' processes fork from this one's fork server,
    its imports done: a command of its own cost 3.3 CPU-s more), and return its --json summary."""
    out = tmp_path / "summary.json"
    result = CliRunner().invoke(
        app, ["demo", "--duration", "6", "--headless", "--no-console", "--json", str(out), *transport]
    )
    assert result.exit_code == 0, result.output
    return json.loads(out.read_text())


def test_the_demo_over_zenoh_behaves_as_over_udp(tmp_path):
    summary = demo_summary(tmp_path, "--transport", "zenoh")
    assert summary["pose_frame_bytes"] == 46, summary  # the same sealed datagrams
    # Frames go on change: how many depends on how far 6 s of a loaded machine take the spiral (70 were
    # seen over UDP at load 15, ~110 quiet); a transport that does not stream sends none.
    assert summary["pose_frames_sent"] > 30, summary
    assert summary["pose_frames_applied"] >= 0.95 * summary["pose_frames_sent"], summary
    assert summary["fault"] is None, summary
    assert_holds_only_as_a_loaded_machine_makes_them(summary)
    assert summary["dropped_duplicate_or_old"] == 0, summary
    # It tracks and never jumps; how closely is the machine's (0.3-3 mm RMS over UDP or Zenoh at load 15,
    # 8 and 11 mm at load 20-30) and the lock-step test's.
    assert "tracking" not in summary["not_computed"], summary
    assert summary["max_tip_step_mm"] < 2.0, summary
    assert summary["lag_ms"] >= 1000 * 0.05, summary  # at least the servoj lookahead (0.05 s)
    assert summary["uplink_bytes_per_s"] > 0 and summary["downlink_bytes_per_s"] > 0, summary


def assert_holds_only_as_a_loaded_machine_makes_them(summary: dict, name: str = "") -> None:
    """No hold but one a starved link thread makes: never before the link timeout, and each re-engaged.

    A loaded machine may hold the robot once (a pose over 100 ms late: test_two_processes says when); the
    exact count, zero here, is the lock-step demo's.
    """
    assert all(d >= RemoteConfig().link_timeout_ms for d in summary["hold_delays_ms"]), (name, summary)
    assert summary["reengaged"] == summary["watchdog_holds"], (name, summary)


def free_endpoint() -> str:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{probe.getsockname()[1]}"


class Observer(threading.Thread):
    """A third party with the observer key: it reads the remote's robot states, and tries to command."""

    def __init__(self, endpoint: str, key) -> None:
        super().__init__(daemon=True)
        self.endpoint, self.key = endpoint, key
        self.stop = threading.Event()
        self.states: list[RobotState] = []
        self.commands_sent = 0
        self.counters = None

    def run(self) -> None:
        end = ZenohTransport(ZenohConfig.operator(self.endpoint, session_name="demo-observed"))
        with SecureTransport(end, self.key, LinkRole.INITIATOR, peer=REMOTE_ADDRESS) as link:
            while not self.stop.is_set():
                data = link.recv(0.01)
                if data is not None:
                    message = decode(data)
                    if isinstance(message, RobotState):
                        self.states.append(message)
                if link.connected:
                    # Far from the sheet, and numbered ahead of the operator's: applied, it would move
                    # the robot off DT1 and make the operator's own poses old.
                    pose = PoseFrame(seq=1_000_000 + self.commands_sent, position_m=(0.2, 0.2, 0.3))
                    link.send(encode(pose))
                    self.commands_sent += 1
            self.counters = link.counters


def test_an_observer_reads_a_zenoh_demo_and_commands_nothing():
    key = generate_key()
    endpoint = free_endpoint()
    observer = Observer(endpoint, observer_key(key))
    config = DemoConfig(
        duration_s=6.0,
        security=LinkSecurity(key=key),
        zenoh=ZenohConfig.remote(endpoint, session_name="demo-observed"),
    )
    observer.start()
    try:
        summary, _ = run_demo(config)
    finally:
        observer.stop.set()
        observer.join(timeout=10.0)
    # It read the stream: the robot's states, sealed for it, as the remote sends them (100 Hz). How many
    # of the ~600 arrive is the machine's: 440 quiet; 49 in a suite on a VM at half the usual speed, whose
    # starved observer heard nothing for 0.3 s twelve times and handshook again each time (rekeys=12).
    assert len(observer.states) > 20, observer.counters
    assert any(state.applied_pose_seq > 0 for state in observer.states)
    # It commanded nothing: every pose it sent was dropped, and the operator's were applied as ever.
    assert observer.commands_sent > 100
    assert all(state.applied_pose_seq < 1_000_000 for state in observer.states)
    assert summary.dropped_duplicate_or_old == 0, summary
    assert summary.pose_frames_applied >= 0.95 * summary.pose_frames_sent, summary
    assert_holds_only_as_a_loaded_machine_makes_them(summary.to_json())
    assert "tracking" not in summary.not_computed and summary.max_tip_step_mm < 2.0, summary
