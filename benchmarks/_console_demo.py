"""The demo with its console, run from Python for the console benchmarks, the screenshot and the tests.

It wires what `dualtwin demo` wires (a `ConsoleSession`, then `run_demo` with its channels) and runs the
demo on a thread of this process (its sides are processes of their own), so the caller can open the
page, read DT1's and the robot's state from the console feed while the demo runs, and get the summary.
"""

from __future__ import annotations

import dataclasses
import socket
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

REPO = Path(__file__).parents[1]
FOREIGN_OBJECTS_SCENE = REPO / "examples" / "scenes" / "foreign_objects.toml"


def free_port() -> int:
    """Return a loopback TCP port that was free a moment ago (the console binds it next)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class RunningDemo:
    """A demo running with its console: the page's URL, the feed it draws from, its summary at the end."""

    def __init__(self, session, feed, thread: threading.Thread, stop: threading.Event, outcome: dict):
        self.session = session
        self.url: str = session.url
        self.feed = feed
        self._thread, self._stop, self._outcome = thread, stop, outcome

    def scene(self):
        """Return the newest SceneSnapshot the operator side wrote (None before the first)."""
        return self.feed.read_scene()

    def wait_for(self, condition: Callable, timeout_s: float, what: str):
        """Return the first SceneSnapshot for which `condition(snapshot)` holds; raise after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.raise_if_failed()
            snapshot = self.scene()
            if snapshot is not None and condition(snapshot):
                return snapshot
            time.sleep(0.05)
        raise TimeoutError(f"the demo did not reach '{what}' in {timeout_s:g} s (last: {self.scene()})")

    def raise_if_failed(self) -> None:
        """Raise the demo's error if its thread has failed."""
        if "error" in self._outcome:
            raise RuntimeError(f"the demo failed: {self._outcome['error']}") from self._outcome["error"]

    def finish(self, timeout_s: float = 120.0):
        """Stop the demo (if still running), wait for it, and return its DemoSummary."""
        self._stop.set()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            raise TimeoutError(f"the demo did not stop within {timeout_s:g} s")
        self.raise_if_failed()
        return self._outcome["summary"]

    def wait(self, timeout_s: float):
        """Wait for the demo to end by itself (its duration) and return its DemoSummary."""
        self._thread.join(timeout_s)
        return self.finish()


def demo_config(*, device: str, duration_s: float | None, foreign_objects: bool, video: bool, **demo):
    """Return the DemoConfig `dualtwin demo` builds for these choices (default scene or the foreign one)."""
    from dualtwin.experiments.demo import DemoConfig
    from dualtwin.sides.operator import OperatorConfig
    from dualtwin.sides.remote import RemoteConfig
    from dualtwin.twin.scene_config import SceneConfig

    if foreign_objects:
        from dualtwin.camera.simulated import SimulatedD415Config
        from dualtwin.perception.live_process import PerceptionOptions
        from dualtwin.sim.physical_file import load_physical_file
        from dualtwin.twin.scene_file import load_scene_file

        scene = load_scene_file(FOREIGN_OBJECTS_SCENE)
        demo.setdefault("perception", PerceptionOptions(camera=SimulatedD415Config()))
        demo.setdefault("physical", load_physical_file(FOREIGN_OBJECTS_SCENE))
    else:
        scene = SceneConfig()
    remote = RemoteConfig(scene=scene)
    if video:
        from dualtwin.camera.video_feedback import VideoFeedbackConfig

        remote = dataclasses.replace(remote, video=VideoFeedbackConfig())
    return DemoConfig(
        operator=OperatorConfig(scene=scene), remote=remote, device=device, duration_s=duration_s, **demo
    )


@contextmanager
def console_demo(
    *,
    device: str = "spiral",
    duration_s: float | None = None,
    foreign_objects: bool = False,
    video: bool = False,
    port: int | None = None,
    heartbeat_timeout_s: float | None = None,
    **demo,
):
    """Run the demo with its console on a free loopback port; yield a RunningDemo; stop it at exit.

    heartbeat_timeout_s: the page heartbeat's (None: the console's default)."""
    from dualtwin.console.options import ConsoleOptions
    from dualtwin.console.session import ConsoleSession
    from dualtwin.experiments.demo import run_demo
    from dualtwin.sides.console_feed import ConsoleFeed

    config = demo_config(
        device=device, duration_s=duration_s, foreign_objects=foreign_objects, video=video, **demo
    )
    beat = {} if heartbeat_timeout_s is None else {"heartbeat_timeout_s": heartbeat_timeout_s}
    options = ConsoleOptions(
        port=free_port() if port is None else port,
        device_console=device == "console",
        video_panel=video,
        **beat,
    )
    with ConsoleSession(options, config.operator.scene) as session:
        config = dataclasses.replace(config, console=session.channels)
        feed = ConsoleFeed.attach(session.channels.feed_name)
        stop, outcome = threading.Event(), {}

        def run() -> None:
            try:
                outcome["summary"] = run_demo(config, stop=stop)[0]
            except BaseException as exc:  # to the caller, through raise_if_failed
                outcome["error"] = exc

        thread = threading.Thread(target=run, name="demo", daemon=True)
        thread.start()
        running = RunningDemo(session, feed, thread, stop, outcome)
        try:
            yield running
        finally:
            stop.set()
            thread.join(120.0)
            feed.close()
