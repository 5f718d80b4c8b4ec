"""The 1 kHz haptic device loop, in its own process: device → shared memory → device.

It reads the device, publishes the stylus sample on the HapticChannel, and renders DT1's force
command, clamped to the device's peak force and zeroed when DT1 goes quiet.
"""

from __future__ import annotations

import logging
import math
import signal
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Protocol, Self

import numpy as np

from dualtwin.errors import ConfigError, DeviceError
from dualtwin.haptics.device import HapticDevice
from dualtwin.haptics.force import clamp_magnitude
from dualtwin.haptics.shm import DeviceLoopStats, HapticChannel
from dualtwin.runtime.child_start import child_context
from dualtwin.runtime.children import ChildFailure, logged_target
from dualtwin.runtime.clock import REAL_CLOCK, Clock
from dualtwin.runtime.deadline import DeadlineLoop
from dualtwin.runtime.shm import DEFAULT_MAX_RETRIES

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class DeviceLoopConfig:
    """How the device loop runs: its rate, and when it stops trusting DT1's force command."""

    rate_hz: float = 1000.0
    force_timeout_s: float = 0.05  # render zero once no new force command has come for this long
    max_retries: int = DEFAULT_MAX_RETRIES

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and 1.0 <= self.rate_hz <= 10_000.0):
            raise ConfigError(f"DeviceLoopConfig.rate_hz must be in [1, 10000] Hz, got {self.rate_hz!r}")
        if not (math.isfinite(self.force_timeout_s) and self.force_timeout_s > 0):
            raise ConfigError(
                f"DeviceLoopConfig.force_timeout_s must be positive, got {self.force_timeout_s!r}"
            )
        if self.max_retries < 0:
            raise ConfigError(f"DeviceLoopConfig.max_retries must be ≥ 0, got {self.max_retries!r}")


class StopSignal(Protocol):
    """What the device loop polls to know when to stop: a multiprocessing (or threading) Event."""

    def is_set(self) -> bool:
        """Return whether the loop should stop."""
        ...


class DeviceLoop:
    """One haptic device's loop body: each `tick()` reads the device, publishes the sample, renders force.

    The force rendered is DT1's newest command, clamped to the device's peak force, or zero once DT1 has
    sent nothing new for force_timeout_s. `run_device_loop` ticks it on a deadline schedule in its own
    process; the lock-step demo ticks it on simulated time.
    """

    def __init__(self, device: HapticDevice, channel: HapticChannel, config: DeviceLoopConfig, clock: Clock):
        self.device = device
        self.channel = channel
        self.config = config
        self.schedule = DeadlineLoop(config.rate_hz, clock)
        self._peak_n = float(device.limits.peak_force_n)
        self._timeout_ticks = max(1, math.ceil(config.force_timeout_s * config.rate_hz))
        self._command = np.zeros(3)
        self.applied_n = np.zeros(3)
        self.stale = self.clamped = 0
        self._last_count = 0
        self._quiet_ticks = self._timeout_ticks  # no command yet: render zero until the first one comes

    def tick(self) -> None:
        """Read the device, publish its sample, render DT1's force command (clamped, or zero if stale)."""
        channel, command, applied = self.channel, self._command, self.applied_n
        channel.write_state(self.device.read())
        count = channel.read_force_into(command)
        if count != self._last_count:
            self._last_count, self._quiet_ticks = count, 0
        else:
            self._quiet_ticks += 1
        if self._quiet_ticks >= self._timeout_ticks:
            applied[...] = 0.0
            self.stale += 1
        else:
            if float(command @ command) > self._peak_n * self._peak_n:
                self.clamped += 1
            clamp_magnitude(command, self._peak_n, out=applied)
        self.device.apply_force(applied)

    def publish(self, running: bool, failed: bool) -> None:
        """Publish the loop's counters on the channel (its schedule too, for loop 1 to phase-lock to)."""
        schedule = self.schedule
        self.channel._publish_loop(
            ticks=schedule.ticks,
            missed=schedule.missed,
            stale=self.stale,
            clamped=self.clamped,
            lateness_s=schedule.max_lateness_s,
            rate_hz=self.config.rate_hz,
            applied_force_n=self.applied_n,
            running=running,
            failed=failed,
            schedule_origin_s=schedule.origin_s,
        )

    def zero_force(self) -> None:
        """Render zero force: never leave a force on the operator's hand."""
        self.applied_n[...] = 0.0
        self.device.apply_force(self.applied_n)


def run_device_loop(
    device_factory: Callable[[], HapticDevice],
    channel_name: str,
    stop: StopSignal,
    config: DeviceLoopConfig | None = None,
    clock: Clock = REAL_CLOCK,
) -> DeviceLoopStats | None:
    """Run the device loop until `stop` (a multiprocessing Event) is set; return its final counters.

    Ticks (DeviceLoop.tick) follow a fixed deadline schedule; a tick that starts over a period late skips
    the slots it missed (counted, not replayed in a burst). The device is built here, from the picklable
    factory, so the loop runs in a spawned process. On exit the device renders zero force and is closed.
    """
    config = config if config is not None else DeviceLoopConfig()
    channel = HapticChannel.attach(channel_name, max_retries=config.max_retries)
    loop: DeviceLoop | None = None
    failed = True
    try:
        device = device_factory()
        loop = DeviceLoop(device, channel, config, clock)
        device.connect()
        logger.info("haptic device loop started: %s at %g Hz", type(device).__name__, config.rate_hz)
        try:
            wait, tick, publish = loop.schedule.wait, loop.tick, loop.publish
            while not stop.is_set():
                wait()
                tick()
                publish(running=True, failed=False)
            failed = False
            schedule = loop.schedule
            logger.info(
                "haptic device loop stopped: %d ticks, %d missed, %d with a stale force command",
                schedule.ticks,
                schedule.missed,
                loop.stale,
            )
        finally:
            try:
                loop.zero_force()
            finally:
                device.close()
    finally:
        if loop is not None:
            loop.publish(running=False, failed=failed)
        else:
            channel._publish_loop(
                ticks=0,
                missed=0,
                stale=0,
                clamped=0,
                lateness_s=0.0,
                rate_hz=config.rate_hz,
                applied_force_n=np.zeros(3),
                running=False,
                failed=True,
                schedule_origin_s=math.nan,
            )
        stats = channel.read_loop_stats()
        channel.close()
    return stats


def _device_loop_process(device_factory, channel_name, stop, config, failures) -> None:
    # Ctrl-C in a terminal reaches the whole process group: the loop must go on rendering (and end on
    # zero force) until its owner, which handles the signal, stops it through the event.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        run_device_loop(device_factory, channel_name, stop, config)
    except BaseException as exc:  # to the owner, which logs its traceback and fails with its line
        failures.send(ChildFailure.capture("the haptic device loop", exc))
        raise SystemExit(1) from None
    finally:
        failures.close()


class DeviceProcess:
    """The device loop in its own process (runtime/child_start.py), with an Event to stop it.

    Usage::

        with HapticChannel.create() as channel, DeviceProcess(factory, channel.name) as device_loop:
            state = channel.read_state()   # DT1's tick
    """

    def __init__(
        self,
        device_factory: Callable[[], HapticDevice],
        channel_name: str,
        config: DeviceLoopConfig | None = None,
        start_method: str | None = None,
    ):
        context = child_context(start_method)
        self._stop = context.Event()
        self._failures, child_end = context.Pipe(duplex=False)
        target, args = logged_target(
            _device_loop_process, device_factory, channel_name, self._stop, config, child_end
        )
        self._process = context.Process(
            target=target,
            args=args,
            name="dualtwin-haptic-device",
            daemon=True,
        )

    def start(self) -> None:
        """Start the process."""
        self._process.start()

    def is_alive(self) -> bool:
        """Return whether the loop's process is running."""
        return self._process.is_alive()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Ask the loop to stop and wait for it; DeviceError if it failed or did not stop in time."""
        self._stop.set()
        self._process.join(timeout_s)
        if self._process.is_alive():
            self._process.kill()
            self._process.join()
            raise DeviceError(f"the haptic device loop did not stop within {timeout_s} s and was killed")
        if self._process.exitcode != 0:
            failure = self._failures.recv() if self._failures.poll() else None
            if failure is None:
                logger.error("the haptic device loop exited with code %s", self._process.exitcode)
                raise DeviceError(f"the haptic device loop exited with code {self._process.exitcode}")
            failure.log(logger)
            raise DeviceError(f"the haptic device loop failed: {failure.exception}")

    def __enter__(self) -> Self:
        """Start the process and return self."""
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        """Stop the process, whether or not the block raised."""
        self.stop()
