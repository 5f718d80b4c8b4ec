"""A console around a run: its two shared-memory segments and its process, for as long as the run lasts.

    with ConsoleSession(ConsoleOptions(), scene_config) as console:
        print(f"console: {console.url}")
        run_demo(DemoConfig(..., console=console.channels))   # the operator process attaches both

The session creates (and at exit unlinks) the `ConsoleFeed` the operator side writes and the
`ConsoleInputChannel` the console writes, starts the console process and waits until it serves.
"""

from __future__ import annotations

from types import TracebackType
from typing import Self

from dualtwin.console.options import ConsoleOptions
from dualtwin.console.process import ConsoleProcess
from dualtwin.haptics.console_input import ConsoleInputChannel
from dualtwin.sides.console_feed import ConsoleChannels, ConsoleFeed
from dualtwin.twin.scene import build_scene
from dualtwin.twin.scene_config import SceneConfig


class ConsoleSession:
    """The console for one run: `.channels` to hand to the operator side, `.url` to print.

    `__enter__` raises ConfigError when the port is taken and DeviceError when the process does not
    serve; whatever it made until then is undone.
    """

    def __init__(self, options: ConsoleOptions, scene: SceneConfig):
        self.options = options
        self.scene = scene
        self.feed: ConsoleFeed | None = None
        self.inputs: ConsoleInputChannel | None = None
        self.process: ConsoleProcess | None = None
        self.channels: ConsoleChannels | None = None
        self.url: str | None = None

    def __enter__(self) -> Self:
        """Create the segments, start the console process, wait until it serves; return self."""
        try:
            self.feed = ConsoleFeed.create(build_scene(self.scene).nq)
            self.inputs = ConsoleInputChannel.create()
            self.channels = ConsoleChannels(
                feed_name=self.feed.name,
                input_name=self.inputs.name,
                heartbeat_timeout_s=self.options.heartbeat_timeout_s,
            )
            self.process = ConsoleProcess(self.options, self.scene, self.channels)
            self.process.start()
            self.url = self.process.wait_ready()
        except BaseException:
            self.close()
            raise
        return self

    def check(self) -> None:
        """Raise DeviceError if the console process failed or died meanwhile."""
        if self.process is not None:
            self.process.check()

    def close(self) -> None:
        """Stop the process, then close and unlink both segments; idempotent."""
        if self.process is not None:
            self.process.stop()
            self.process = None
        for segment in (self.feed, self.inputs):
            if segment is not None:
                segment.close()
                segment.unlink()
        self.feed = self.inputs = None

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        """Stop the console and remove its segments."""
        self.close()
