"""ConsoleStylus: the browser console's draggable gizmo as a HapticDevice (`--device console`).

The console process writes the page's stylus into the console input channel (haptics/console_input.py);
this device, in the device loop process like any other, reads the newest sample at 1 kHz. A page moves
its gizmo at its own frame rate (tens of Hz), so most reads return the same position with a new
timestamp: the stylus is still, not silent, and loop 1's stylus watchdog keeps to the device loop.

The deadman is the page's: held only while the page holds its deadman control AND its heartbeat is
fresh (the device clock's wall time minus the page's last heartbeat ≤ heartbeat_timeout_s). A page that
stops answering (its tab closed, its machine asleep, the console process gone) so releases the deadman,
and the remote holds the robot. Before the page wrote anything the stylus rests at its home, released.

A page renders no force: apply_force only records what loop 1 asked (as a scripted stylus does).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import TracebackType
from typing import Self

import numpy as np

from dualtwin.errors import ConfigError, DeviceError
from dualtwin.haptics.console_input import ConsoleInputChannel
from dualtwin.haptics.device import GEOMAGIC_TOUCH_LIMITS, HapticLimits, HapticState
from dualtwin.haptics.virtual import AppliedForceLog
from dualtwin.runtime.clock import REAL_CLOCK, Clock

# Where the stylus rests before the page moves it: the scripted operator's home (experiments/
# stylus_choice.STYLUS_HOME_M), in the Touch's workspace with room to go down 100 mm.
CONSOLE_STYLUS_HOME_M = (0.0, 0.0, 0.045)
_IDENTITY = (1.0, 0.0, 0.0, 0.0)


# The controlling page must answer its heartbeat within this, or its deadman counts as released. A page that
# hangs cannot move the gizmo either, so the robot holds still meanwhile; 0.5 s released the deadman on and
# off under Chromium's software WebGL on a 2-core machine with the demo running (a frame took 0.1-0.3 s
# there, and the page answers between frames), 1 s did not.
DEFAULT_HEARTBEAT_TIMEOUT_S = 1.0


@dataclass(frozen=True, kw_only=True)
class ConsoleStylusConfig:
    """Which console input channel the stylus reads, and when the page counts as gone."""

    channel_name: str
    heartbeat_timeout_s: float = DEFAULT_HEARTBEAT_TIMEOUT_S  # the page's heartbeat older: deadman released
    limits: HapticLimits = field(default_factory=lambda: GEOMAGIC_TOUCH_LIMITS)  # the device it stands in for

    def __post_init__(self) -> None:
        if not (isinstance(self.channel_name, str) and self.channel_name):
            raise ConfigError(
                f"ConsoleStylusConfig.channel_name must name the console's input channel, got "
                f"{self.channel_name!r}"
            )
        timeout = self.heartbeat_timeout_s
        if not (isinstance(timeout, int | float) and math.isfinite(timeout) and 0.05 <= timeout <= 10.0):
            raise ConfigError(
                f"ConsoleStylusConfig.heartbeat_timeout_s must be in [0.05, 10] s, got {timeout!r}"
            )
        if not isinstance(self.limits, HapticLimits):
            raise ConfigError(f"ConsoleStylusConfig.limits must be HapticLimits, got {self.limits!r}")


class ConsoleStylus:
    """A HapticDevice whose pose, buttons and deadman come from the browser console's page.

    Time comes from `clock` (the real clock by default): now() stamps the samples, wall_time() is
    compared with the page's heartbeat (the console stamps it with its wall clock).
    """

    def __init__(self, config: ConsoleStylusConfig, clock: Clock = REAL_CLOCK):
        self._config = config
        self._clock = clock
        self._channel: ConsoleInputChannel | None = None
        self._home = np.array(CONSOLE_STYLUS_HOME_M)
        self._home.setflags(write=False)
        self._identity = np.array(_IDENTITY)
        self._identity.setflags(write=False)
        self._forces = AppliedForceLog()

    @property
    def config(self) -> ConsoleStylusConfig:
        """Return the stylus's configuration."""
        return self._config

    @property
    def limits(self) -> HapticLimits:
        """Return the limits of the device this stylus stands in for (the Touch by default)."""
        return self._config.limits

    @property
    def last_force_n(self) -> np.ndarray:
        """Return a copy of the last force loop 1 asked for, newtons in the stylus frame (zeros before)."""
        return self._forces.last_force_n.copy()

    @property
    def peak_force_n(self) -> float:
        """Return the largest force magnitude asked for since connect()."""
        return self._forces.peak_force_n

    def connect(self) -> None:
        """Attach to the console's input channel; DeviceError if the console has not created it."""
        if self._channel is None:
            self._channel = ConsoleInputChannel.attach(self._config.channel_name)
        self._forces.reset()

    def read(self) -> HapticState:
        """Return the page's newest stylus sample, stamped now; the deadman released if the page is gone."""
        channel = self._channel
        if channel is None:
            raise DeviceError("ConsoleStylus.read() before connect(): call connect() or use it as a context")
        clock = self._clock
        now_s = float(clock.now())
        sample = channel.read_stylus()
        if sample is None:
            return HapticState.trusted(self._home, self._identity, 0, now_s, False)
        fresh = clock.wall_time() - sample.heartbeat_wall_s <= self._config.heartbeat_timeout_s
        # The sample's arrays are read-only copies checked when the console wrote them: shared, not copied.
        return HapticState.owning(
            sample.position_m, sample.orientation, sample.buttons, now_s, sample.deadman_held and fresh
        )

    def apply_force(self, force_n: np.ndarray) -> None:
        """Record force_n (3,), newtons in the stylus frame: a page renders no force."""
        if self._channel is None:
            raise DeviceError("ConsoleStylus.apply_force() before connect(): call connect() first")
        self._forces.record(force_n)

    def close(self) -> None:
        """Detach from the channel (the console owns it); safe to call twice."""
        if self._channel is not None:
            self._channel.close()
            self._channel = None

    def __enter__(self) -> Self:
        """Connect and return the stylus."""
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        """Close the stylus, whether or not the block raised."""
        self.close()


def make_console_stylus(config: ConsoleStylusConfig, clock: Clock = REAL_CLOCK) -> ConsoleStylus:
    """Return a ConsoleStylus (on the real clock by default): a picklable factory for a device process."""
    return ConsoleStylus(config, clock=clock)
