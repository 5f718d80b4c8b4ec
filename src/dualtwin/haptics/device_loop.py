"""The 1 kHz haptic device loop, in its own process: device → shared memory → device.

It reads the device, publishes the stylus sample on the HapticChannel, and renders DT1's force
command, clamped to the device's peak force and zeroed when DT1 goes quiet.
"""

from __future__ import annotations

import math
import multiprocessing
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Protocol, Self

import numpy as np

from dualtwin.errors import ConfigError, DeviceError
from dualtwin.haptics.device import HapticDevice
from dualtwin.haptics.shm import DEFAULT_MAX_RETRIES, DeviceLoopStats, HapticChannel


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


def run_device_loop(
    device_factory: Callable[[], HapticDevice],
    channel_name: str,
    stop: StopSignal,
    config: DeviceLoopConfig | None = None,
) -> DeviceLoopStats | None:
    """Run the device loop until `stop` (a multiprocessing Event) is set; return its final counters.

    Each tick: read the device, publish the sample, read DT1's force command, clamp it to the device's
    peak force (zero if DT1 sent nothing new for force_timeout_s), render it, publish the counters.
    Ticks follow a fixed deadline schedule; a tick that starts over a period late skips the slots it
    missed (counted, not replayed in a burst). The device is built here, from the picklable factory, so
    the loop runs in a spawned process. On exit the device renders zero force and is closed.
    """
    config = config if config is not None else DeviceLoopConfig()
    channel = HapticChannel.attach(channel_name, max_retries=config.max_retries)
    period_s = 1.0 / config.rate_hz
    timeout_ticks = max(1, math.ceil(config.force_timeout_s * config.rate_hz))
    command = np.zeros(3)
    applied = np.zeros(3)
    ticks = missed = stale = clamped = 0
    max_lateness_s = 0.0
    last_count = 0
    quiet_ticks = timeout_ticks  # no command yet: render zero until the first one comes
    failed = True
    origin_s = math.nan  # the first deadline: every tick is due at origin_s + k * period_s
    monotonic, sleep = time.monotonic, time.sleep  # locals: cheaper per tick than global lookups
    try:
        device = device_factory()
        peak_n = float(device.limits.peak_force_n)
        device.connect()
        try:
            deadline = origin_s = monotonic()
            while not stop.is_set():
                now = monotonic()
                if now < deadline:
                    sleep(deadline - now)
                    now = monotonic()
                lateness_s = now - deadline
                if lateness_s >= period_s:
                    skipped = int(lateness_s / period_s)
                    missed += skipped
                    deadline += skipped * period_s
                    lateness_s -= skipped * period_s
                max_lateness_s = max(max_lateness_s, lateness_s)

                channel.write_state(device.read())
                count = channel.read_force_into(command)
                if count != last_count:
                    last_count, quiet_ticks = count, 0
                else:
                    quiet_ticks += 1
                if quiet_ticks >= timeout_ticks:
                    applied[...] = 0.0
                    stale += 1
                else:
                    norm2 = float(command @ command)
                    if norm2 > peak_n * peak_n:
                        np.multiply(command, peak_n / math.sqrt(norm2), out=applied)
                        clamped += 1
                    else:
                        applied[...] = command
                device.apply_force(applied)

                ticks += 1
                channel._publish_loop(
                    ticks=ticks,
                    missed=missed,
                    stale=stale,
                    clamped=clamped,
                    lateness_s=max_lateness_s,
                    rate_hz=config.rate_hz,
                    applied_force_n=applied,
                    running=True,
                    failed=False,
                    schedule_origin_s=origin_s,
                )
                deadline += period_s
            failed = False
        finally:
            try:
                applied[...] = 0.0
                device.apply_force(applied)  # never leave a force on the operator's hand
            finally:
                device.close()
    finally:
        channel._publish_loop(
            ticks=ticks,
            missed=missed,
            stale=stale,
            clamped=clamped,
            lateness_s=max_lateness_s,
            rate_hz=config.rate_hz,
            applied_force_n=applied,
            running=False,
            failed=failed,
            schedule_origin_s=origin_s,
        )
        stats = channel.read_loop_stats()
        channel.close()
    return stats


def _device_loop_process(device_factory, channel_name, stop, config) -> None:
    # Ctrl-C in a terminal reaches the whole process group: the loop must go on rendering (and end on
    # zero force) until its owner, which handles the signal, stops it through the event.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    run_device_loop(device_factory, channel_name, stop, config)


class DeviceProcess:
    """The device loop in its own process (spawned by default), with an Event to stop it.

    Usage::

        with HapticChannel.create() as channel, DeviceProcess(factory, channel.name) as device_loop:
            state = channel.read_state()   # DT1's tick
    """

    def __init__(
        self,
        device_factory: Callable[[], HapticDevice],
        channel_name: str,
        config: DeviceLoopConfig | None = None,
        start_method: str = "spawn",
    ):
        context = multiprocessing.get_context(start_method)
        self._stop = context.Event()
        self._process = context.Process(
            target=_device_loop_process,
            args=(device_factory, channel_name, self._stop, config),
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
            raise DeviceError(
                f"the haptic device loop exited with code {self._process.exitcode}: see its traceback above"
            )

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
