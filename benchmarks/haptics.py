"""Haptics benchmark: the device-loop tick (read the stylus, publish it, take the force command, apply it)
and the shared-memory round trip between two processes (stylus sample out → force command back).

Run: .venv/bin/python benchmarks/haptics.py   →   benchmarks/results/haptics.json (about 10 s)
"""

from __future__ import annotations

import multiprocessing
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))

from _common import print_table, write_results  # noqa: E402
from dualtwin.haptics.shm import HapticChannel  # noqa: E402
from dualtwin.haptics.virtual import ScriptedStylus  # noqa: E402

TICKS = 20_000
ROUND_TRIPS = 5_000


def tick_cost_us() -> np.ndarray:
    """Return µs per device-loop tick body (as run_device_loop does it) with a ScriptedStylus."""
    stylus = ScriptedStylus()
    stylus.connect()
    command = np.zeros(3)
    samples = np.empty(TICKS)
    with HapticChannel.create() as channel:
        for i in range(TICKS):
            t0 = time.perf_counter()
            channel.write_state(stylus.read())
            channel.read_force_into(command)
            stylus.apply_force(command)
            samples[i] = time.perf_counter() - t0
    return samples * 1e6


def _echo(name: str, stop) -> None:
    """The DT1 side of the ping-pong: answer each new stylus sample with a force carrying its time."""
    with HapticChannel.attach(name) as channel:
        last = None
        while not stop.is_set():
            state = channel.read_state()
            if state is not None and state.timestamp_s != last:
                last = state.timestamp_s
                channel.write_force(np.zeros(3), timestamp_s=last)


def round_trip_us() -> np.ndarray:
    """Return µs from writing a stylus sample to seeing the other process's force answer to it."""
    context = multiprocessing.get_context("spawn")
    stop = context.Event()
    samples = []
    with HapticChannel.create() as channel:
        echo = context.Process(target=_echo, args=(channel.name, stop), daemon=True)
        echo.start()
        position, orientation = np.zeros(3), np.array([1.0, 0, 0, 0])
        time.sleep(2.0)  # the child imports numpy and attaches
        for _ in range(ROUND_TRIPS):
            sent = time.monotonic()
            channel.write_state_values(position, orientation, 0, sent)
            deadline = sent + 0.1
            while time.monotonic() < deadline:
                _, stamp = channel.read_force()
                if stamp == sent:
                    samples.append(time.monotonic() - sent)
                    break
        stop.set()
        echo.join(timeout=5)
    return np.array(samples) * 1e6


def main() -> None:
    tick = tick_cost_us()
    trip = round_trip_us()
    results = {
        "tick_us_p50": round(float(np.percentile(tick, 50)), 2),
        "tick_us_p99": round(float(np.percentile(tick, 99)), 2),
        "shm_round_trip_us_p50": round(float(np.percentile(trip, 50)), 2),
        "shm_round_trip_us_p99": round(float(np.percentile(trip, 99)), 2),
        "round_trips_answered": len(trip),
        "round_trips_tried": ROUND_TRIPS,
    }
    print_table(
        "Haptics: device-loop tick and shared-memory round trip",
        [
            ("device-loop tick (read + force out), p50", f"{results['tick_us_p50']:.1f} µs", "< 200 µs"),
            ("device-loop tick, p99", f"{results['tick_us_p99']:.1f} µs", ""),
            ("shm round trip across processes, p50", f"{results['shm_round_trip_us_p50']:.1f} µs", ""),
            ("shm round trip, p99", f"{results['shm_round_trip_us_p99']:.1f} µs", ""),
            ("round trips answered", f"{len(trip)} / {ROUND_TRIPS}", ""),
        ],
    )
    print(f"wrote {write_results('haptics', results)}")


if __name__ == "__main__":
    main()
