"""What the page's controls do: the commands record (any device) and the virtual stylus (`--device console`).

Every control goes through `ConsoleControls`, whose methods take the id of the page that acted and
refuse (return False) a page that does not control, except STOP, which any page may press: a watcher
who sees danger must be able to hold the robot. What they change is written to the console input
channel (haptics/console_input.py), which loop 1 reads as it reads a Touch's buttons:

- commands: the scaling preset asked for, counters for home / stop / resume (the side acts when one
  grows), the page's gripper and clutch buttons (OR'd into the stylus's), and the heartbeat stamp;
- the stylus (with `--device console`): the position the gizmo and the keyboard nudges make, the same
  buttons, the page's deadman, the heartbeat stamp.

The gizmo moves the stylus by its own displacement (stylus frame = table frame by default): a drag
that starts at the gizmo's position g0 with the stylus at s0 puts the stylus at s0 + (g − g0), clipped
to the Touch's workspace, as a Touch would be. When the drag ends, the page puts the gizmo back on DT1's
tip and the stylus keeps its position, so the next drag continues from where the robot is drawn.

The gripper button is a press, as a Touch's: the bit is held for GRIPPER_PRESS_S (longer than the
mapper's debounce, and seen by many 1 kHz ticks), then released by `tick`.
"""

from __future__ import annotations

import threading

import numpy as np

from dualtwin.console.arbitration import ControlArbiter
from dualtwin.console.heartbeat import PageHeartbeat
from dualtwin.errors import ConfigError
from dualtwin.haptics.console_input import ConsoleCommands
from dualtwin.haptics.console_stylus import CONSOLE_STYLUS_HOME_M
from dualtwin.haptics.device import BUTTON_CLUTCH, BUTTON_GRIPPER, GEOMAGIC_TOUCH_LIMITS, HapticLimits
from dualtwin.runtime.clock import Clock

SCALING_PRESETS = ("micro", "normal", "macro")
STYLUS_HOME_M = CONSOLE_STYLUS_HOME_M  # where the virtual stylus reads before the page wrote anything
GRIPPER_PRESS_S = 0.15
NUDGE_STEP_M = 0.001  # one key press: 1 mm of stylus (0.77 mm of tool in micro, 1.43 mm in macro)
IDENTITY_WXYZ = (1.0, 0.0, 0.0, 0.0)
AXES = {"x": 0, "y": 1, "z": 2}


class ConsoleControls:
    """The controls' state and effects; viser's handlers (console/server.py) call these methods.

    `inputs` is the console input channel (its `write_commands` and `write_stylus`); `clock` stamps the
    stylus samples and times the gripper press.
    """

    def __init__(
        self,
        inputs,
        arbiter: ControlArbiter,
        heartbeat: PageHeartbeat,
        clock: Clock,
        *,
        device_console: bool = False,
        limits: HapticLimits = GEOMAGIC_TOUCH_LIMITS,
    ):
        self._inputs = inputs
        self.arbiter = arbiter
        self.heartbeat = heartbeat
        self._clock = clock
        self.device_console = device_console
        half = np.asarray(limits.workspace_m, dtype=float) / 2
        self._low, self._high = -half, half
        self._lock = threading.RLock()
        self.scaling_preset: str | None = None
        self.home_count = 0
        self.stop_count = 0
        self.resume_count = 0
        self.clutch_held = False
        self.deadman_held = False
        self._gripper_until_s: float | None = None
        self.stylus_position_m = np.array(STYLUS_HOME_M, dtype=float)
        self._drag_anchor: tuple[np.ndarray, np.ndarray] | None = None  # (gizmo at start, stylus at start)
        self._published_wall_s = -1.0
        self.publish()

    # -- state -----------------------------------------------------------------------------------

    @property
    def buttons(self) -> int:
        """Return the page's buttons as a Touch's bitmask (gripper while pressed, clutch while held)."""
        gripper = BUTTON_GRIPPER if self._gripper_until_s is not None else 0
        return gripper | (BUTTON_CLUTCH if self.clutch_held else 0)

    def commands(self) -> ConsoleCommands:
        """Return the commands record as it stands."""
        with self._lock:
            return ConsoleCommands(
                scaling_preset=self.scaling_preset,
                home_count=self.home_count,
                stop_count=self.stop_count,
                resume_count=self.resume_count,
                buttons=self.buttons,
                heartbeat_wall_s=self.heartbeat.heartbeat_wall_s,
            )

    def close(self) -> None:
        """Stop writing: the channel is about to close (a page's late disconnect then changes nothing)."""
        with self._lock:
            self._inputs = None

    def publish(self) -> None:
        """Write the commands record (and, with `--device console`, the stylus record) as they stand."""
        with self._lock:
            if self._inputs is None:
                return
            commands = self.commands()
            self._inputs.write_commands(commands)
            if self.device_console:
                self._inputs.write_stylus(
                    self.stylus_position_m.copy(),
                    IDENTITY_WXYZ,
                    commands.buttons,
                    self.deadman_held and self.arbiter.controller is not None,
                    commands.heartbeat_wall_s,
                    self._clock.now(),
                )
            self._published_wall_s = commands.heartbeat_wall_s

    def tick(self) -> None:
        """Release a gripper press whose time is up, and publish a heartbeat stamp that advanced."""
        with self._lock:
            changed = False
            if self._gripper_until_s is not None and self._clock.now() >= self._gripper_until_s:
                self._gripper_until_s = None
                changed = True
            if changed or self.heartbeat.heartbeat_wall_s != self._published_wall_s:
                self.publish()

    def controller_changed(self, old: int | None, new: int | None) -> None:
        """A new page controls (or none): its deadman, clutch and gripper start released."""
        with self._lock:
            self.heartbeat.controller_changed(new)
            self.deadman_held = False
            self.clutch_held = False
            self._gripper_until_s = None
            self._drag_anchor = None
            self.publish()

    # -- controls --------------------------------------------------------------------------------

    def _act(self, client_id: int, change) -> bool:
        with self._lock:
            if not self.arbiter.controls(client_id):
                return False
            change()
            self.publish()
            return True

    def set_scaling(self, client_id: int, preset: str) -> bool:
        """Ask for a scaling preset (micro, normal or macro)."""
        if preset not in SCALING_PRESETS:
            raise ConfigError(f"scaling preset must be one of {SCALING_PRESETS}, got {preset!r}")
        return self._act(client_id, lambda: setattr(self, "scaling_preset", preset))

    def home(self, client_id: int) -> bool:
        """Ask the side to re-anchor the stylus onto DT1's tool home."""
        return self._act(client_id, lambda: setattr(self, "home_count", self.home_count + 1))

    def stop(self, client_id: int) -> bool:
        """Hold the robot (any page may): the side latches a released deadman until resume."""
        with self._lock:
            if client_id not in self.arbiter.clients():
                return False
            self.stop_count += 1
            self.publish()
            return True

    def resume(self, client_id: int) -> bool:
        """Lift the stop latch (the controlling page only)."""
        return self._act(client_id, lambda: setattr(self, "resume_count", self.resume_count + 1))

    def set_clutch(self, client_id: int, held: bool) -> bool:
        """Hold or let go of the clutch (the stylus moves without moving DT1 while held)."""
        return self._act(client_id, lambda: setattr(self, "clutch_held", bool(held)))

    def set_deadman(self, client_id: int, held: bool) -> bool:
        """Engage or release the page's deadman (it also releases when the page stops answering)."""
        return self._act(client_id, lambda: setattr(self, "deadman_held", bool(held)))

    def press_gripper(self, client_id: int) -> bool:
        """Press the gripper button once (it toggles the gripper, as a Touch's button 1 does)."""
        return self._act(
            client_id, lambda: setattr(self, "_gripper_until_s", self._clock.now() + GRIPPER_PRESS_S)
        )

    # -- the virtual stylus ----------------------------------------------------------------------

    def _clip(self, position_m: np.ndarray) -> np.ndarray:
        return np.minimum(np.maximum(position_m, self._low), self._high)

    def dragging(self, client_id: int) -> bool:
        """Return whether `client_id` controls and is dragging the gizmo."""
        with self._lock:
            return self._drag_anchor is not None and self.arbiter.controls(client_id)

    def drag_start(self, client_id: int, gizmo_m) -> bool:
        """A drag of the gizmo begins at `gizmo_m` (table frame)."""
        gizmo = np.asarray(gizmo_m, dtype=float)
        return self._act(
            client_id, lambda: setattr(self, "_drag_anchor", (gizmo.copy(), self.stylus_position_m.copy()))
        )

    def drag_to(self, client_id: int, gizmo_m) -> bool:
        """The gizmo is at `gizmo_m`: the stylus moves by the gizmo's displacement since the drag began."""
        gizmo = np.asarray(gizmo_m, dtype=float)

        def move() -> None:
            if self._drag_anchor is None:  # an update without its start (it came first): start here
                self._drag_anchor = (gizmo.copy(), self.stylus_position_m.copy())
            start_gizmo, start_stylus = self._drag_anchor
            self.stylus_position_m = self._clip(start_stylus + (gizmo - start_gizmo))

        return self._act(client_id, move)

    def drag_end(self, client_id: int, gizmo_m) -> bool:
        """The drag ends at `gizmo_m`; the stylus keeps its position (the page re-centres the gizmo)."""
        if not self.drag_to(client_id, gizmo_m):
            return False
        with self._lock:
            self._drag_anchor = None
        return True

    def nudge(self, client_id: int, axis: str, sign: int, step_m: float = NUDGE_STEP_M) -> bool:
        """Move the stylus by one step along the stylus frame's x, y or z (a keyboard nudge)."""
        if axis not in AXES or sign not in (-1, 1):
            raise ConfigError(f"nudge needs an axis in {tuple(AXES)} and a sign ±1, got {axis!r}, {sign!r}")

        def move() -> None:
            position = self.stylus_position_m.copy()
            position[AXES[axis]] += sign * step_m
            self.stylus_position_m = self._clip(position)
            if self._drag_anchor is not None:  # a nudge during a drag moves the drag's origin with it
                gizmo, stylus = self._drag_anchor
                stylus = stylus.copy()
                stylus[AXES[axis]] += sign * step_m
                self._drag_anchor = (gizmo, stylus)

        return self._act(client_id, move)
