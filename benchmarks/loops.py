"""Loop benchmark: both sides as processes on loopback at RTT 1 ms and 100 ms (dualtwin demo's path).

Measures loop-1 stylus-sample → DT1-command latency (p50/p99), remote pose-in → servo-out latency
(p50/p99), the servo's missed-tick ratio, and bytes per second each way. Then, at RTT 1 ms, loop 1 with
the browser console serving (its own process, one websocket client receiving every scene update without
rendering it) beside the same run with the console off, under "console" (goal: loop-1 p99 within 0.2 ms,
servo misses unchanged).
Run: .venv/bin/python benchmarks/loops.py   →   benchmarks/results/loops.json (about 90 s)
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("MUJOCO_GL", "egl")

from _common import print_table, write_results  # noqa: E402
from dualtwin.experiments.demo import DemoConfig, run_demo  # noqa: E402
from dualtwin.sides.runner import LinkOptions  # noqa: E402

CONSOLE_KEYS = (
    "loop1_rate_hz",
    "loop1_p50_ms",
    "loop1_p99_ms",
    "loop1_missed_ticks",
    "servo_rate_hz",
    "servo_missed_ratio",
    "tracking_rms_mm",
)
P99_GOAL_MS = 0.2  # the console may add at most this to loop 1's p99

DURATION_S = 10.0
START_AND_RUN_S = DURATION_S + 180.0  # building the worlds (the first run compiles RMPflow), then the run
KEYS = (
    "loop1_rate_hz",
    "loop1_p50_ms",
    "loop1_p99_ms",
    "pose_to_servo_p50_ms",
    "pose_to_servo_p99_ms",
    "servo_rate_hz",
    "servo_missed_ratio",
    "uplink_bytes_per_s",
    "uplink_wire_bytes_per_s",
    "pose_frames_per_s",
    "downlink_bytes_per_s",
    "lag_ms",
    "tracking_rms_mm",
)


def console_on_off() -> dict:
    """Loop 1 with the console off, then serving one receiving client; the figures side by side."""
    from _console_demo import console_demo
    from _console_listener import ConsoleListener

    off, _ = run_demo(DemoConfig(link=LinkOptions(rtt_ms=1.0), duration_s=DURATION_S))
    demo_on = console_demo(device="spiral", duration_s=DURATION_S, link=LinkOptions(rtt_ms=1.0))
    with demo_on as demo, ConsoleListener(demo.url) as listener:
        demo.wait_for(lambda scene: scene.ticks > 0, START_AND_RUN_S, "loop 1 running")
        listener.reset_counts()  # the live updates alone, not the scene's first build
        on = demo.wait(START_AND_RUN_S)
        received = listener.stats()
    figures = {
        "off": {key: getattr(off, key) for key in CONSOLE_KEYS},
        "on": {key: getattr(on, key) for key in CONSOLE_KEYS},
        "client": received.to_json(),  # what the console sent the receiving client while the demo ran
    }
    figures["loop1_p99_delta_ms"] = round(on.loop1_p99_ms - off.loop1_p99_ms, 3)
    figures["servo_missed_ratio_delta"] = round(on.servo_missed_ratio - off.servo_missed_ratio, 5)
    figures["p99_goal_met"] = figures["loop1_p99_delta_ms"] <= P99_GOAL_MS
    figures["load_average_1min"] = round(os.getloadavg()[0], 2)
    return figures


def main() -> None:
    results = {}
    for rtt_ms in (1.0, 100.0):
        summary, _ = run_demo(DemoConfig(link=LinkOptions(rtt_ms=rtt_ms), duration_s=DURATION_S))
        results[f"rtt_{rtt_ms:g}ms"] = {key: getattr(summary, key) for key in KEYS}
        results[f"rtt_{rtt_ms:g}ms"]["pinned_cores"] = summary.pinned_cores  # None: sides shared cores
    rows = []
    for key in KEYS:
        goal = {
            "loop1_p99_ms": "< 2 ms",
            "servo_missed_ratio": "< 0.001",
            "loop1_rate_hz": "1000",
            "servo_rate_hz": "500",
        }.get(key, "")
        rows.append((key, "  /  ".join(f"{results[r][key]:g}" for r in results), goal))
    print_table(f"Loops, {DURATION_S:g} s each, RTT 1 ms / 100 ms (both sides on this machine)", rows)
    results["duration_s"] = DURATION_S
    console = results["console"] = console_on_off()
    rows = [(key, f"{console['off'][key]:g}  /  {console['on'][key]:g}", "") for key in CONSOLE_KEYS]
    rows.append(("loop1_p99_delta_ms", f"{console['loop1_p99_delta_ms']:g}", f"<= {P99_GOAL_MS:g} ms"))
    rows.append(("client frames/s", f"{console['client']['frames_per_s']:g}", "<= 30"))
    rows.append(("client bytes/s", f"{console['client']['bytes_per_s']:g}", ""))
    print_table(f"Loop 1, {DURATION_S:g} s, RTT 1 ms: console off / serving one receiving client", rows)
    print(f"wrote {write_results('loops', results)}")


if __name__ == "__main__":
    main()
