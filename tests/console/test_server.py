"""The console server's update step on the real feed: newest snapshot wins, nothing is redrawn without
a new one, clouds and limits are shown when they come; a taken port is a ConfigError (no browser)."""

import contextlib
import io
import socket
from types import SimpleNamespace

import numpy as np
import pytest

from dualtwin.console.options import ConsoleOptions
from dualtwin.console.server import ConsoleServer
from dualtwin.errors import ConfigError
from dualtwin.haptics.console_input import ConsoleInputChannel
from dualtwin.runtime.clock import SimulatedClock
from dualtwin.sides.console_feed import ConsoleFeed
from dualtwin.twin.scene_config import SceneConfig
from fakes.console_scene import home_qpos, scene_snapshot


@pytest.fixture
def segments():
    with ConsoleFeed.create(len(home_qpos())) as feed, ConsoleInputChannel.create() as inputs:
        yield feed, inputs


@pytest.fixture
def server(segments):
    feed, inputs = segments
    with contextlib.redirect_stdout(io.StringIO()):
        server = ConsoleServer(ConsoleOptions(port=0), SceneConfig(), feed, inputs, clock=SimulatedClock())
    yield server
    with contextlib.redirect_stdout(io.StringIO()):
        server.close()


def test_step_shows_only_the_newest_snapshot(server, segments):
    feed, _ = segments
    assert not server.step()  # nothing published yet
    qpos = home_qpos()
    for k in range(3):
        moved = qpos.copy()
        moved[0] += 0.1 * (k + 1)
        feed.write_scene(scene_snapshot(dt1_qpos=moved, ticks=k))
    assert server.step()
    assert server.snapshot.ticks == 2
    np.testing.assert_array_equal(server.snapshot.dt1_qpos, moved)
    shown = server.scene.pose_of("dt1/wrist_3_link")
    assert not server.step()  # no new snapshot: nothing redrawn
    np.testing.assert_array_equal(server.scene.pose_of("dt1/wrist_3_link")[0], shown[0])


def test_step_shows_cloud_and_limits_when_they_come(server, segments):
    feed, _ = segments
    feed.write_cloud(np.array([[0.0, 0.0, 0.01], [0.02, 0.0, 0.01]]))
    feed.write_limits(np.array([-0.1, -0.1, 0.0]), np.array([0.1, 0.1, 0.1]), [])
    server.step()
    assert server.scene.cloud_version is not None
    assert server.scene.limits_version is not None
    assert len(server.scene._limit_nodes) == 1


def test_controls_start_published_and_the_heartbeat_says_no_page(server, segments):
    _, inputs = segments
    commands = inputs.read_commands()
    assert commands is not None and commands.heartbeat_wall_s == 0.0


def test_a_taken_port_is_a_config_error_naming_the_flag(segments):
    feed, inputs = segments
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(ConfigError, match="--console-port"), contextlib.redirect_stdout(io.StringIO()):
            ConsoleServer(ConsoleOptions(port=port), SceneConfig(), feed, inputs)


@pytest.mark.parametrize("video_panel", [True, False])
def test_the_video_panel_shows_the_remote_cameras_jpeg(segments, video_panel):
    """With video_panel the page has the panel from the start; without, it comes with the first frame."""
    import cv2

    from dualtwin.console.page import ConsolePage

    feed, inputs = segments
    with contextlib.redirect_stdout(io.StringIO()):
        server = ConsoleServer(
            ConsoleOptions(port=0, video_panel=video_panel),
            SceneConfig(),
            feed,
            inputs,
            clock=SimulatedClock(),
        )
    try:
        client = SimpleNamespace(client_id=1, gui=server.viser.gui, scene=server.viser.scene)
        page = ConsolePage(
            client,
            server.controls,
            device_console=False,
            video_panel=video_panel,
            reset_camera=lambda c: None,
        )
        server.pages[1] = page
        assert (page.video is not None) == video_panel
        frame = np.zeros((48, 64, 3), dtype=np.uint8)
        frame[:, :32] = (255, 0, 0)  # left half red (RGB)
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        assert ok
        feed.write_video(jpeg.tobytes(), 0.0)
        server.step()
        shown = page.video.image
        assert shown.shape == (48, 64, 3)
        assert shown[24, 10, 0] > 200 and shown[24, 10, 2] < 60  # red stays red: decoded as RGB
        assert shown[24, 50].max() < 60
    finally:
        with contextlib.redirect_stdout(io.StringIO()):
            server.close()


def _connect(server) -> socket.socket:
    return socket.create_connection(("127.0.0.1", server.port), timeout=30.0)


def test_a_connection_that_sends_nothing_is_dropped_and_a_page_request_is_served(server):
    # A browser's spare connection: open, and nothing sent. websockets would wait 10 s for its handshake and
    # viser's stop() for that (6 s); the console's server drops it after OPENING_TIMEOUT_S by itself, so
    # close() has nothing to wait for.
    idle = _connect(server)
    with idle:
        assert idle.recv(1) == b""  # the server closed it (a stuck server: the 30 s socket timeout raises)
    with _connect(server) as page:  # a request sent at once is answered as before
        page.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        assert page.recv(12) == b"HTTP/1.1 200"


def test_the_opening_timeout_fails_closed_when_no_server_starts_through_it():
    from dualtwin.console.access import opening_timeout
    from dualtwin.errors import DualTwinError

    with (
        pytest.raises(DualTwinError, match="could not bound its server's opening handshakes"),
        opening_timeout(),
    ):
        pass


def test_the_console_starts_its_server_with_the_opening_timeout(segments, monkeypatch):
    import websockets.asyncio.server as ws_server

    from dualtwin.console.access import OPENING_TIMEOUT_S

    started_with = []
    original = ws_server.serve

    def spy(*args, **kwargs):
        started_with.append(kwargs)
        return original(*args, **kwargs)

    monkeypatch.setattr(ws_server, "serve", spy)
    feed, inputs = segments
    with contextlib.redirect_stdout(io.StringIO()):
        server = ConsoleServer(ConsoleOptions(port=0), SceneConfig(), feed, inputs, clock=SimulatedClock())
        server.close()
    (kwargs,) = started_with
    assert kwargs["open_timeout"] == OPENING_TIMEOUT_S and kwargs["process_request"] is not None
