"""The console's virtual stylus end to end: the page's records drive DT1 through the device loop process.

The test plays the console process: it writes the page's stylus (with a live heartbeat) into the input
channel and reads the feed, while `run_operator` runs loop 1 and a real device process with the
ConsoleStylus in it. It asserts what the run cannot miss (where DT1 ends up), not its timing.
"""

from __future__ import annotations

import socket
import threading

import numpy as np
import pytest

from dualtwin.experiments.stylus_choice import stylus_device
from dualtwin.haptics.console_input import ConsoleCommands, ConsoleInputChannel
from dualtwin.haptics.console_stylus import CONSOLE_STYLUS_HOME_M
from dualtwin.link.udp import UdpConfig
from dualtwin.runtime.clock import REAL_CLOCK
from dualtwin.sides.console_feed import ConsoleChannels, ConsoleFeed
from dualtwin.sides.operator import OperatorConfig
from dualtwin.sides.runner import INSECURE, LinkOptions, run_operator
from dualtwin.twin.twin import DigitalTwin

LEVEL = (1.0, 0.0, 0.0, 0.0)
MOVE_M = np.array([0.02, 0.0, 0.0])


def _page(
    inputs: ConsoleInputChannel,
    feed: ConsoleFeed,
    done: threading.Event,
    failures: list,
    stop_after_s: float | None = None,
    seen: dict | None = None,
) -> None:
    """The page: once loop 1 runs (scenes appear), drag the gizmo 20 mm along x in 1 s, then hold it;
    with stop_after_s, press STOP that long after the drag began (the scenes then and before go in seen)."""
    try:
        home = np.array(CONSOLE_STYLUS_HOME_M)
        while feed.scene_seq() < 4 and not done.is_set():  # two scenes: loop 1 is calibrated and running
            done.wait(0.01)
        start = REAL_CLOCK.now()
        stopped = False
        while not done.is_set():
            elapsed_s = REAL_CLOCK.now() - start
            u = min(1.0, elapsed_s / 1.0)
            now = REAL_CLOCK.wall_time()
            inputs.write_stylus(home + u * MOVE_M, LEVEL, 0, True, now, REAL_CLOCK.now())
            if seen is not None and "start" not in seen:
                seen["start"] = feed.read_scene()
            if stop_after_s is not None and elapsed_s >= stop_after_s and not stopped:
                seen["before_stop"] = feed.read_scene()
                inputs.write_commands(ConsoleCommands(stop_count=1, heartbeat_wall_s=now))
                stopped = True
            done.wait(0.02)  # a page's ~50 Hz
    except BaseException as exc:  # to the test, which fails with it
        failures.append(exc)


def test_the_pages_gizmo_moves_dt1_through_the_device_loop_and_the_feed_shows_it():
    config = OperatorConfig()
    with DigitalTwin(config.scene) as twin:
        nq = twin.model.nq
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a silent remote: poses go nowhere
    sink.bind(("127.0.0.1", 0))
    done, failures = threading.Event(), []
    with sink, ConsoleFeed.create(nq) as feed, ConsoleInputChannel.create() as inputs:
        factory, natural_s = stylus_device("console", config, 0.02, console_input_name=inputs.name)
        assert natural_s is None
        page = threading.Thread(target=_page, args=(inputs, feed, done, failures), daemon=True)
        page.start()
        try:
            report = run_operator(
                config,
                factory,
                UdpConfig(remote_host="127.0.0.1", remote_port=sink.getsockname()[1]),
                LinkOptions(),
                INSECURE,
                duration_s=3.0,
                console=ConsoleChannels(feed.name, inputs.name),
            )
        finally:
            done.set()
            page.join(timeout=5)
        assert not failures, failures
        scene = feed.read_scene()
    tips = report.dt1_tip_m
    np.testing.assert_allclose(tips[-1] - tips[0], MOVE_M, atol=1e-3)  # DT1 followed the page's drag
    assert report.stats.pose_stream_stops == 0  # a page's slow updates are a still stylus, not a lost one
    assert scene.deadman_held and not scene.stopped
    np.testing.assert_allclose(scene.dt1_tip_m - tips[0], MOVE_M, atol=1e-3)
    assert scene.ticks > 1000


@pytest.mark.slow
def test_in_the_demo_the_pages_drag_moves_the_robot_and_its_stop_holds_it():
    from dualtwin.experiments.demo import DemoConfig, run_demo

    config = OperatorConfig()
    with DigitalTwin(config.scene) as twin:
        nq = twin.model.nq
    done, failures, seen = threading.Event(), [], {}

    with ConsoleFeed.create(nq) as feed, ConsoleInputChannel.create() as inputs:
        thread = threading.Thread(target=_page, args=(inputs, feed, done, failures, 2.5, seen), daemon=True)
        thread.start()
        try:
            summary, _ = run_demo(
                DemoConfig(device="console", console=ConsoleChannels(feed.name, inputs.name), duration_s=5.0)
            )
        finally:
            done.set()
            thread.join(timeout=5)
        assert not failures, failures
        final = feed.read_scene()
    moved = seen["before_stop"]
    # The robot followed the page's 20 mm drag from DT1's home (its tip from the measured joints, as the
    # ghost shows it).
    np.testing.assert_allclose(moved.robot_tip_m - seen["start"].dt1_tip_m, MOVE_M, atol=2e-3)
    assert summary.pose_frames_applied > 0 and summary.device == "console"
    # After the page's stop the remote holds the robot, for the deadman the latch released.
    assert summary.deadman_holds >= 1, summary
    assert final.stopped and final.remote_holding and final.hold_reason == "deadman"
