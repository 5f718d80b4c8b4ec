"""ConsoleSession: the segments, the console's own process serving the page, and the clean-up."""

import urllib.request

import numpy as np
import pytest

from dualtwin.console import ConsoleOptions, ConsoleSession
from dualtwin.errors import DeviceError
from dualtwin.haptics.console_input import ConsoleInputChannel
from dualtwin.sides.console_feed import ConsoleFeed
from dualtwin.twin.scene_config import SceneConfig
from fakes.console_scene import scene_snapshot


def test_session_serves_the_page_and_removes_its_segments_at_exit():
    with ConsoleSession(ConsoleOptions(port=0), SceneConfig()) as console:
        assert console.url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(console.url, timeout=20) as response:
            assert response.status == 200
            assert b"<html" in response.read().lower()
        # The operator side attaches both segments by the names it is given.
        with ConsoleFeed.attach(console.channels.feed_name) as feed:
            feed.write_scene(scene_snapshot())
        with ConsoleInputChannel.attach(console.channels.input_name) as inputs:
            commands = inputs.read_commands()  # the console process publishes its controls at start
            assert commands is not None and commands.heartbeat_wall_s == 0.0
        console.check()
        names = console.channels
    for attach, name in (
        (ConsoleFeed.attach, names.feed_name),
        (ConsoleInputChannel.attach, names.input_name),
    ):
        with pytest.raises(DeviceError):
            attach(name)


def test_the_console_process_runs_below_the_loops():
    with ConsoleSession(ConsoleOptions(port=0), SceneConfig()) as console:
        assert "nice" in console.process.priority
        assert np.isfinite(float(console.process.priority.split(",")[0].split()[1]))
