"""One page's panel and virtual stylus: its widgets, built on its own `client.gui`, wired to the controls.

Each page has widgets of its own (viser's per-client GUI), so a watching page's controls are disabled
while the controlling page's are live, and a page's readouts say which it is. The handlers pass the
page's client id to `ConsoleControls`, which refuses a page that does not control; a refused dropdown
goes back to the preset in force.
"""

from __future__ import annotations

import numpy as np

from dualtwin.console.controls import SCALING_PRESETS, ConsoleControls

GIZMO_NAME = "/stylus_gizmo"
GIZMO_SCALE = 0.05  # metres: the gizmo's arms are about as long as the pen
# Keyboard nudges: (hotkey, axis, sign, label). Arrows move in the table's plane, PageUp/PageDown up/down.
NUDGE_KEYS = (
    ("arrowup", "x", 1, "Nudge +x (away from the robot)"),
    ("arrowdown", "x", -1, "Nudge −x (towards the robot)"),
    ("arrowleft", "y", 1, "Nudge +y (left)"),
    ("arrowright", "y", -1, "Nudge −y (right)"),
    ("pageup", "z", 1, "Nudge up"),
    ("pagedown", "z", -1, "Nudge down"),
)
VIDEO_PLACEHOLDER = np.zeros((48, 64, 3), dtype=np.uint8)


class ConsolePage:
    """The widgets of one connected page (a viser `ClientHandle`)."""

    def __init__(
        self, client, controls: ConsoleControls, *, device_console: bool, video_panel: bool, reset_camera
    ):
        self.client = client
        self.client_id: int = client.client_id
        self.aim_at_s: float | None = None  # when the server gives this page its view (console/server.py)
        self._preset_in_force = "normal"  # loop 1's, as the last snapshot said (show_preset)
        self._controls = controls
        gui = client.gui
        self.readouts = gui.add_markdown("Connecting…", order=0)
        with gui.add_folder("Control", order=1):
            self.take = gui.add_button(
                "Take control", color="blue", hint="Control is free: steer from this page"
            )
            self.release = gui.add_button("Release control", hint="Let another page take control")
            self.scaling = gui.add_dropdown("Scaling", SCALING_PRESETS, initial_value="normal")
            self.clutch = gui.add_checkbox("Clutch (held)", initial_value=False)
            self.deadman = gui.add_checkbox(
                "Deadman", initial_value=False, hint="Held while ticked, and while this page answers"
            )
            self.gripper = gui.add_button("Gripper (toggle)")
            self.home = gui.add_button("Home", hint="Re-anchor the stylus onto DT1's tool home")
            self.stop = gui.add_button("STOP", color="red", hint="Hold the robot (any page may)")
            self.resume = gui.add_button("Resume", color="green")
        self.reset_view = gui.add_button("Reset camera", order=2)
        self.video = None
        if video_panel:
            self.add_video_panel()
        self._wire(reset_camera)
        self.gizmo = None
        self.nudges = []
        if device_console:
            self._add_stylus()
        self.set_role(controls=False, free=False)

    def add_video_panel(self) -> None:
        """Add the video panel (the remote camera's frames, delayed by the link), once."""
        if self.video is not None:
            return
        with self.client.gui.add_folder("Video (remote camera, over the link)", order=3):
            self.video = self.client.gui.add_image(
                VIDEO_PLACEHOLDER, label="waiting for video", format="jpeg"
            )

    def _wire(self, reset_camera) -> None:
        c, cid = self._controls, self.client_id

        def from_page(action):
            # viser calls a widget's callbacks for the server's own assignments too (client_id None):
            # showing the state in force (set_role, a refused value put back) must not act as a request.
            return lambda event: None if event.client_id is None else action()

        self.take.on_click(from_page(lambda: c.arbiter.take(cid)))
        self.release.on_click(from_page(lambda: c.arbiter.release(cid)))
        self.scaling.on_update(from_page(self._scaling_changed))
        self.clutch.on_update(from_page(lambda: c.set_clutch(cid, self.clutch.value) or self._revert()))
        self.deadman.on_update(from_page(lambda: c.set_deadman(cid, self.deadman.value) or self._revert()))
        self.gripper.on_click(from_page(lambda: c.press_gripper(cid)))
        self.home.on_click(from_page(lambda: c.home(cid)))
        self.stop.on_click(from_page(lambda: c.stop(cid)))
        self.resume.on_click(from_page(lambda: c.resume(cid)))
        self.reset_view.on_click(from_page(lambda: reset_camera(self.client)))

    def _scaling_changed(self) -> None:
        if not self._controls.set_scaling(self.client_id, self.scaling.value):
            self._revert()

    def show_preset(self, preset: str) -> None:
        """Show the scaling preset in force (loop 1's), when it is one the dropdown offers."""
        if preset in SCALING_PRESETS:
            self._preset_in_force = preset
            if self.scaling.value != preset:
                self.scaling.value = preset

    def _revert(self) -> None:
        """Put a refused widget back to the state in force."""
        c = self._controls
        self.clutch.value = c.clutch_held and c.arbiter.controls(self.client_id)
        self.deadman.value = c.deadman_held and c.arbiter.controls(self.client_id)
        if self.scaling.value != self._preset_in_force:
            self.scaling.value = self._preset_in_force

    def _add_stylus(self) -> None:
        scene = self.client.scene
        self.gizmo = scene.add_transform_controls(
            GIZMO_NAME, scale=GIZMO_SCALE, disable_rotations=True, depth_test=False, visible=False
        )
        c, cid = self._controls, self.client_id

        @self.gizmo.on_update
        async def _(event) -> None:  # async: viser keeps the drag's phases in order on its event loop
            position = np.asarray(event.target.position, dtype=float)
            if event.phase == "start":
                c.drag_start(cid, position)
            elif event.phase == "update":
                c.drag_to(cid, position)
            else:
                c.drag_end(cid, position)  # the next follow_tip puts the gizmo back on DT1's tip

        for hotkey, axis, sign, label in NUDGE_KEYS:
            command = self.client.gui.add_command(label, hotkey=hotkey)
            command.on_trigger(lambda _, axis=axis, sign=sign: c.nudge(cid, axis, sign))
            self.nudges.append(command)

    def follow_tip(self, tip_m: np.ndarray) -> None:
        """Put the gizmo on DT1's tip, unless this page is dragging it."""
        if self.gizmo is None or self._controls.dragging(self.client_id):
            return
        if np.all(np.isfinite(tip_m)) and np.max(np.abs(self.gizmo.position - tip_m)) > 1e-6:
            self.gizmo.position = tip_m

    def set_role(self, *, controls: bool, free: bool) -> None:
        """Enable this page's controls when it controls; offer Take control to a watcher while it is free."""
        for widget in (
            self.release,
            self.scaling,
            self.clutch,
            self.deadman,
            self.gripper,
            self.home,
            self.resume,
        ):
            widget.disabled = not controls
        self.release.visible = controls
        self.take.visible = not controls
        self.take.disabled = not free
        if not controls:
            self.clutch.value = False
            self.deadman.value = False
        for command in self.nudges:
            command.disabled = not controls
        if self.gizmo is not None:
            self.gizmo.visible = controls

    def role_text(self, controller: int | None) -> str:
        """Return the first line of the readouts: whether this page controls, watches, or may take control."""
        if controller == self.client_id:
            return "### You control the robot"
        if controller is None:
            return "### Watching: control is free (Take control to steer)"
        return f"### Watching: page {controller} controls"
