"""The console's viser server: the scene, one panel a page, the update loop and the heartbeat.

It runs in the console process (console/process.py), never in the operator process: viser's threads
and asyncio loop would take the GIL from loop 1. Loop 1 publishes snapshots at ≤ 30 Hz into the feed;
`step()` reads the newest (older ones are skipped: newest wins), and sends what changed to every page
in one `atomic()` batch. A slow or absent browser only makes viser's buffers coalesce; nothing here
waits on a page, and loop 1 never waits on this process.

The readouts refresh at most READOUT_RATE_HZ (text need not move at 30 Hz). In `micro` scaling every
page's camera zooms onto the work area around DT1's tip; leaving micro, or Reset camera, puts it back.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import threading

import cv2
import numpy as np

from dualtwin.console.access import opening_timeout, token_gate
from dualtwin.console.arbitration import ControlArbiter
from dualtwin.console.controls import ConsoleControls
from dualtwin.console.heartbeat import PageHeartbeat, ping_loop
from dualtwin.console.options import ConsoleOptions
from dualtwin.console.page import ConsolePage
from dualtwin.console.page_script import page_script_hook
from dualtwin.console.readouts import readout_markdown, snapshot_text
from dualtwin.console.scene_model import ConsoleScene
from dualtwin.errors import ConfigError
from dualtwin.runtime.clock import REAL_CLOCK, Clock
from dualtwin.twin.scene_config import SceneConfig

READOUT_RATE_HZ = 5.0
JOIN_AIM_DELAY_S = 1.0
HEARTBEAT_PERIOD_S = 0.1
HEARTBEAT_KEY = "dualtwin-heartbeat"
DEFAULT_VIEW = ((0.75, -0.85, 0.75), (-0.12, 0.0, 0.12))  # (position, look-at): the overview camera's
DEFAULT_FOV_DEG = 45.0
NEAR_M = 0.005  # micro's close-up comes within centimetres of the pen
MICRO_VIEW_OFFSET_M = np.array([0.2, -0.23, 0.18])  # from DT1's tip: the sheet's work area fills the view

logger = logging.getLogger(__name__)


def default_view(scene: SceneConfig) -> tuple[tuple[float, ...], tuple[float, ...], float]:
    """Return (position, look-at, vertical fov in degrees) of the page's default camera: the scene's
    overview camera's (what `dualtwin snapshot` draws)."""
    for camera in scene.cameras:
        if camera.name == "overview":
            return tuple(camera.pos_m), tuple(camera.look_at_m), camera.fovy_deg
    return (*DEFAULT_VIEW, DEFAULT_FOV_DEG)


def _refuse_share_url(*args, **kwargs) -> None:
    logger.warning("console: a page asked for a public share link; refused (the console is never shared)")


class ConsoleServer:
    """The viser server and everything it shows, on `feed` (a ConsoleFeed) and `inputs` (a
    ConsoleInputChannel). ConfigError when the port is taken; `close()` stops it."""

    def __init__(
        self,
        options: ConsoleOptions,
        scene_config: SceneConfig,
        feed,
        inputs,
        clock: Clock = REAL_CLOCK,
        model=None,
    ):
        import viser

        from dualtwin.console import viser_event

        viser_event.install()  # before the server makes its buffers: see viser_event.py
        self.options = options
        self._feed = feed
        self._clock = clock
        # viser prints a table of its URLs to stdout whatever `verbose` says: the session prints ours.
        # The token check is the outer hook (installed first): a refused request never reaches the page.
        # A connection that sends nothing is dropped after OPENING_TIMEOUT_S (access.py), so close() waits
        # for no browser's spare one.
        with (
            token_gate(options.token),
            page_script_hook(),
            opening_timeout(),
            contextlib.redirect_stdout(io.StringIO()),
        ):
            self.viser = viser.ViserServer(
                host=options.host, port=options.port, label="DualTwin", verbose=False
            )
        self.port = self.viser.get_port()
        if options.port != 0 and self.port != options.port:
            self.viser.stop()  # viser moved to the next free port: the printed URL would be wrong
            raise ConfigError(
                f"the console's port {options.port} is taken (another console, or another program): give "
                "--console-port PORT, or run with --no-console"
            )
        self.url = options.page_url(self.port)
        self._default_view = default_view(scene_config)
        self.viser.scene.set_up_direction("+z")
        camera = self.viser.initial_camera
        camera.position, camera.look_at, fov_deg = self._default_view
        camera.fov = math.radians(fov_deg)
        camera.near = NEAR_M
        self.viser.gui.configure_theme(control_width="large", show_logo=False, show_share_button=False)
        # viser opens a public tunnel (share.viser.studio) when any page asks: that would put the console,
        # its controls included, on the internet past the host binding and the token. Never.
        self.viser.request_share_url = _refuse_share_url
        self.scene = ConsoleScene(self.viser.scene, scene_config, model)
        self.heartbeat = PageHeartbeat(options.heartbeat_timeout_s, clock)
        self.arbiter = ControlArbiter(on_change=self._controller_changed)
        self.controls = ConsoleControls(
            inputs, self.arbiter, self.heartbeat, clock, device_console=options.device_console
        )
        self.pages: dict[int, ConsolePage] = {}
        self._pages_lock = threading.Lock()
        self.snapshot = None
        self._scene_seq = -1
        self._video_version: int | None = None
        self._micro = False
        self._preset: str | None = None
        self._next_readout_s = 0.0
        self.steps = 0
        self.viser.on_client_connect(self._connected)
        self.viser.on_client_disconnect(self._disconnected)
        self._stop = threading.Event()
        self._heartbeat_thread: threading.Thread | None = None

    # -- pages -----------------------------------------------------------------------------------

    def _connected(self, client) -> None:
        page = ConsolePage(
            client,
            self.controls,
            device_console=self.options.device_console,
            video_panel=self.options.video_panel,
            reset_camera=self.reset_camera,
        )
        with self._pages_lock:
            self.pages[client.client_id] = page
        if not self.arbiter.connected(client.client_id):
            self._apply_role(page)
        snapshot = self.snapshot
        if snapshot is not None:
            page.show_preset(snapshot_text(snapshot.scaling_preset))
        # A page applies viser's initial camera after it connects: its own view is set a moment later.
        page.aim_at_s = self._clock.now() + JOIN_AIM_DELAY_S
        self._refresh_readouts(force=True)

    def _disconnected(self, client) -> None:
        with self._pages_lock:
            self.pages.pop(client.client_id, None)
        self.arbiter.disconnected(client.client_id)

    def _controller_changed(self, old: int | None, new: int | None) -> None:
        self.controls.controller_changed(old, new)
        with self._pages_lock:
            pages = list(self.pages.values())
        for page in pages:
            self._apply_role(page)
        self._refresh_readouts(force=True)
        logger.info("console: page %s controls (was %s)", new, old)

    def _apply_role(self, page: ConsolePage) -> None:
        if self.options.replay_of:  # a replay: every page watches, none may take control or stop
            page.set_role(controls=False, free=False)
            page.stop.disabled = True
            return
        controller = self.arbiter.controller
        page.set_role(controls=controller == page.client_id, free=controller is None)

    def _role_text(self, page: ConsolePage, controller: int | None) -> str:
        if self.options.replay_of:
            return f"### REPLAY of {self.options.replay_of}: read-only, the controls move nothing"
        return page.role_text(controller)

    def reset_camera(self, client) -> None:
        """Put a page's camera back on the default view (the overview camera's)."""
        position, look_at, _ = self._default_view
        self._aim(client, np.asarray(position), np.asarray(look_at))

    def _aim(self, client, position: np.ndarray, look_at: np.ndarray) -> None:
        with client.atomic():
            client.camera.up_direction = (0.0, 0.0, 1.0)
            client.camera.position = position
            client.camera.look_at = look_at

    def _zoom_all(self, micro: bool, tip_m: np.ndarray) -> None:
        with self._pages_lock:
            clients = [page.client for page in self.pages.values()]
        for client in clients:
            if micro:
                self._aim_micro(client, tip_m)
            else:
                self.reset_camera(client)

    def _aim_micro(self, client, tip_m: np.ndarray) -> None:
        if np.all(np.isfinite(tip_m)):
            self._aim(client, tip_m + MICRO_VIEW_OFFSET_M, tip_m)

    # -- the update loop ---------------------------------------------------------------------------

    def step(self) -> bool:
        """Show what the feed holds that is new; return whether a new scene came. Never blocks on a page."""
        feed = self._feed
        fresh = False
        seq = feed.scene_seq()
        if seq != self._scene_seq:
            snapshot = feed.read_scene()
            self._scene_seq = seq
            if snapshot is not None and snapshot is not self.snapshot:
                self.snapshot, fresh = snapshot, True
        cloud = feed.read_cloud()
        limits = feed.read_limits()
        tools = feed.read_tools()
        # Without video_panel the panel still appears with the first frame (a remote with --video-feedback).
        video = feed.read_video() if self.options.video_panel or feed.video_seq() > 0 else None
        with self.viser.atomic():
            if fresh:
                self.scene.show_snapshot(self.snapshot)
            if self.snapshot is not None:  # every step: a drag that ended, a page that just came
                with self._pages_lock:
                    pages = list(self.pages.values())
                for page in pages:
                    page.follow_tip(np.asarray(self.snapshot.dt1_tip_m, dtype=float))
            if cloud is not None:
                self.scene.show_cloud(*cloud)
            if limits is not None:
                self.scene.show_limits(limits)
            if tools is not None:
                self.scene.show_tools(tools)
            if video is not None:
                self._show_video(*video)
        if fresh:
            preset = snapshot_text(self.snapshot.scaling_preset)
            if preset != self._preset:
                self._preset = preset
                with self._pages_lock:
                    pages = list(self.pages.values())
                for page in pages:
                    page.show_preset(preset)
            micro = preset == "micro"
            if micro != self._micro:
                self._micro = micro
                self._zoom_all(micro, np.asarray(self.snapshot.dt1_tip_m, dtype=float))
        self._aim_new_pages()
        self.controls.tick()
        self._refresh_readouts()
        self.steps += 1
        return fresh

    def _aim_new_pages(self) -> None:
        now_s = self._clock.now()
        with self._pages_lock:
            due = [
                page for page in self.pages.values() if page.aim_at_s is not None and now_s >= page.aim_at_s
            ]
        for page in due:
            page.aim_at_s = None
            if self._micro and self.snapshot is not None:
                self._aim_micro(page.client, np.asarray(self.snapshot.dt1_tip_m, dtype=float))

    def _show_video(self, version: int, jpeg: bytes, wall_time_s: float) -> None:
        if version == self._video_version:
            return
        self._video_version = version
        image = cv2.imdecode(np.frombuffer(jpeg, dtype=np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            return  # a torn or foreign JPEG: keep showing the previous frame
        rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        age_ms = 1000 * (self._clock.wall_time() - wall_time_s)
        with self._pages_lock:
            pages = list(self.pages.values())
        for page in pages:
            page.add_video_panel()
            if page.video is not None:
                page.video.image = rgb
                page.video.label = f"remote camera, {age_ms:.0f} ms old"

    def _refresh_readouts(self, force: bool = False) -> None:
        now_s = self._clock.now()
        if not force and now_s < self._next_readout_s:
            return
        self._next_readout_s = now_s + 1.0 / READOUT_RATE_HZ
        controller = self.arbiter.controller
        with self._pages_lock:
            pages = list(self.pages.values())
        for page in pages:
            text = readout_markdown(self.snapshot, self._role_text(page, controller))
            if page.readouts.content != text:
                page.readouts.content = text

    # -- the heartbeat -----------------------------------------------------------------------------

    def ping(self, client_id: int, timeout_s: float) -> bool:
        """Ask page `client_id`'s script for a value and wait for its answer; return whether it answered."""
        server = self.viser
        client = None if server is None else server.get_clients().get(client_id)
        if client is None:
            return False
        try:
            client.local_storage.get_item(HEARTBEAT_KEY, timeout=timeout_s)
        except (TimeoutError, RuntimeError):
            return False
        return True

    def start_heartbeat(self) -> None:
        """Start pinging the controlling page (a thread of this process)."""
        self._heartbeat_thread = threading.Thread(
            target=ping_loop,
            args=(self.heartbeat, lambda: self.arbiter.controller, self.ping, self._stop, HEARTBEAT_PERIOD_S),
            name="dualtwin-console-heartbeat",
            daemon=True,
        )
        self._heartbeat_thread.start()

    def serve(self, stop: threading.Event, parent_alive=lambda: True) -> None:
        """Run the update loop at options.update_rate_hz until `stop` is set or the parent is gone."""
        from dualtwin.runtime.deadline import DeadlineLoop

        self.start_heartbeat()
        loop = DeadlineLoop(self.options.update_rate_hz, REAL_CLOCK)
        while not stop.is_set() and parent_alive():
            self.step()
            loop.wait()

    def close(self) -> None:
        """Stop the heartbeat and the server; idempotent. The channels are not written afterwards."""
        self._stop.set()
        self.controls.close()
        if self.viser is not None:
            self.viser.stop()  # first: a ping waiting on a page then ends at once (its page is gone)
            self.viser = None
        if self._heartbeat_thread is not None:
            self._heartbeat_thread.join(timeout=1.0)
            self._heartbeat_thread = None
