"""Loop benchmark: both sides as processes on loopback at RTT 1 ms and 100 ms (dualtwin demo's path).

Measures loop-1 stylus-sample → DT1-command latency (p50/p99), remote pose-in → servo-out latency
(p50/p99), the servo's missed-tick ratio, and bytes per second each way.
Run: .venv/bin/python benchmarks/loops.py   →   benchmarks/results/loops.json (about 30 s)
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("MUJOCO_GL", "egl")

from _common import print_table, write_results  # noqa: E402
from dualtwin.experiments.demo import DemoConfig, run_demo  # noqa: E402
from dualtwin.sides.runner import LinkOptions  # noqa: E402

DURATION_S = 10.0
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
    print(f"wrote {write_results('loops', results)}")


if __name__ == "__main__":
    main()
