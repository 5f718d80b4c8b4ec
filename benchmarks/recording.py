"""Recording benchmark: what `--record` costs the loops, and how large a recording grows.

1. Missed ticks with and without `--record`: the real-time demo (both sides as processes on loopback)
   run PAIRS times each way, alternating (off, on, off, on, …), so that the machine's load falls on
   both alike; loop 1's missed ticks, the servo loop's missed ratio and loop 1's p99, and the records
   the rings had to drop (goal: none missed more with recording than without, nothing dropped).
2. The size of a recording: one real-time demo of --size-duration s (default 60) recorded; its bytes,
   its bytes per second of session, and that extrapolated to an hour (goal < 100 MB), with how much of
   it each topic takes.
   The same for a lock-step demo of --size-duration s (simulated time: every tick at its nominal rate,
   whatever the machine's load, which a loaded machine's real-time run does not reach).
3. What the hooks cost a tick, in this process: `SideRecorder.loop1_tick` (a row, and every 100th tick
   the batch into the ring) and a datagram's record, medians of 20 rounds of 1000 calls.
Run: .venv/bin/python benchmarks/recording.py [--duration 20] [--pairs 2] [--size-duration 300]
     → benchmarks/results/recording.json
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("MUJOCO_GL", "egl")

from _common import print_table, write_results  # noqa: E402
from dualtwin.experiments.demo import DemoConfig, run_demo  # noqa: E402
from dualtwin.record.reader import read_recording  # noqa: E402

LOOP_KEYS = (
    "loop1_missed_ticks",
    "loop1_rate_hz",
    "loop1_p99_ms",
    "servo_missed_ratio",
    "servo_teleop_ticks",
)
HOUR_GOAL_MB = 100.0


def demo(duration_s: float, record: Path | None) -> dict:
    """One real-time demo's summary figures (and, recorded, the rings' drops and the file's size)."""
    summary, _ = run_demo(DemoConfig(duration_s=duration_s, record=None if record is None else str(record)))
    figures = {key: getattr(summary, key) for key in LOOP_KEYS}
    if record is not None:
        recording = read_recording(record)
        dropped = recording.metadata.get("recorder", {})
        figures["records_dropped"] = sum(int(v) for k, v in dropped.items() if k.endswith("_dropped"))
        figures["recording_bytes"] = record.stat().st_size
        figures["recording_missing"] = recording.missing
    return figures


def topic_shares(path: Path) -> dict[str, int]:
    """Bytes of each topic's messages once zstd-compressed alone (which topics the file's size is)."""
    import zstandard

    compressor = zstandard.ZstdCompressor(level=3)
    recording = read_recording(path)
    import json

    return {
        topic: len(compressor.compress("\n".join(json.dumps(m.value) for m in messages).encode()))
        for topic, messages in sorted(recording.topics.items())
    }


def hook_costs() -> dict:
    """Median µs of a loop-1 row (batches included) and of a datagram's record, on DT1's real model."""
    import time
    from types import SimpleNamespace

    import numpy as np

    from dualtwin.haptics.device import HapticState
    from dualtwin.record.records import Direction
    from dualtwin.record.ring import RecordRing
    from dualtwin.runtime.clock import REAL_CLOCK
    from dualtwin.sides.operator import OperatorStats
    from dualtwin.sides.recording import SideRecorder
    from dualtwin.twin.scene_config import SceneConfig
    from dualtwin.twin.twin import DigitalTwin

    twin = DigitalTwin(SceneConfig(), name="DT1")
    side = SimpleNamespace(twin=twin, _tip_site=twin.model.site("pen_tip").id, stats=OperatorStats())
    state = HapticState(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), 0, 0.0)
    force, tip, datagram = np.zeros(3), np.zeros(3), bytes(95)
    rounds: dict[str, list[float]] = {"loop1_tick_us": [], "datagram_us": []}
    with RecordRing.create(64 << 20) as ring:
        recorder = SideRecorder(ring, "operator", REAL_CLOCK)
        for _ in range(20):
            start = time.perf_counter()
            for i in range(1000):
                recorder.loop1_tick(side, state, i * 0.001, 2e-4, force, False, tip)
            rounds["loop1_tick_us"].append((time.perf_counter() - start) * 1000)
            start = time.perf_counter()
            for _ in range(1000):
                recorder.message(Direction.RX, datagram)
            rounds["datagram_us"].append((time.perf_counter() - start) * 1000)
            ring.drain()
    return {name: round(float(np.median(values)), 2) for name, values in rounds.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of each on/off demo")
    parser.add_argument("--pairs", type=int, default=2, help="off/on pairs")
    parser.add_argument("--size-duration", type=float, default=60.0, help="seconds of the sized recording")
    args = parser.parse_args()
    results: dict = {"duration_s": args.duration, "pairs": args.pairs, "runs": [], "hooks": hook_costs()}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.pairs):
            for recorded in (False, True):
                path = Path(tmp) / f"run{i}.mcap" if recorded else None
                figures = demo(args.duration, path)
                results["runs"].append({"record": recorded, **figures})
                print(f"pair {i + 1}, record {'on ' if recorded else 'off'}: {figures}", flush=True)
        off = [r for r in results["runs"] if not r["record"]]
        on = [r for r in results["runs"] if r["record"]]
        for name, runs in (("off", off), ("on", on)):
            results[name] = {
                "loop1_missed_ticks": sum(r["loop1_missed_ticks"] for r in runs),
                "servo_missed_ratio_mean": round(sum(r["servo_missed_ratio"] for r in runs) / len(runs), 5),
                "loop1_p99_ms_mean": round(sum(r["loop1_p99_ms"] or 0 for r in runs) / len(runs), 3),
            }
        results["on"]["records_dropped"] = sum(r["records_dropped"] for r in on)
        sized = Path(tmp) / "sized.mcap"
        figures = demo(args.size_duration, sized)
        size = sized.stat().st_size
        per_s = size / args.size_duration
        stepped = Path(tmp) / "lockstep.mcap"
        from dualtwin.experiments.lockstep import run_lockstep

        run_lockstep(DemoConfig(duration_s=args.size_duration, record=str(stepped)))
        stepped_per_s = stepped.stat().st_size / args.size_duration
        results["size_lockstep"] = {
            "session_s": args.size_duration,
            "bytes": stepped.stat().st_size,
            "bytes_per_s": round(stepped_per_s, 1),
            "hour_mb": round(stepped_per_s * 3600 / 1e6, 1),
        }
        results["size"] = {
            "session_s": args.size_duration,
            "bytes": size,
            "bytes_per_s": round(per_s, 1),
            "hour_mb": round(per_s * 3600 / 1e6, 1),
            "goal_hour_mb": HOUR_GOAL_MB,
            "records_dropped": figures["records_dropped"],
            "missing": figures["recording_missing"],
            "loop1_missed_ticks": figures["loop1_missed_ticks"],
            "topics_zstd_bytes": topic_shares(sized),
        }
    off, on, hour_mb = results["off"], results["on"], results["size"]["hour_mb"]
    rows = [
        (
            "loop 1 missed ticks, all runs",
            f"{off['loop1_missed_ticks']} / {on['loop1_missed_ticks']}",
            "off / on",
        ),
        (
            "servo missed ratio, mean",
            f"{off['servo_missed_ratio_mean']} / {on['servo_missed_ratio_mean']}",
            "off / on",
        ),
        ("loop 1 p99, mean (ms)", f"{off['loop1_p99_ms_mean']} / {on['loop1_p99_ms_mean']}", "off / on"),
        ("records dropped (rings full)", str(on["records_dropped"]), "0"),
        ("loop-1 hook per tick (µs, median)", str(results["hooks"]["loop1_tick_us"]), "≪ 1000"),
        ("a datagram's record (µs, median)", str(results["hooks"]["datagram_us"]), ""),
        (f"recording of {args.size_duration:g} s", f"{size / 1e6:.2f} MB", ""),
        ("recording, one hour at that rate", f"{hour_mb:.1f} MB", f"< {HOUR_GOAL_MB:g} MB"),
        ("the same, lock-step (nominal rates)", f"{results['size_lockstep']['hour_mb']:.1f} MB", ""),
    ]
    print_table(
        f"Recording: {args.pairs} off/on pairs of {args.duration:g} s; a {args.size_duration:g} s recording",
        rows,
    )
    print(f"wrote {write_results('recording', results)}")


if __name__ == "__main__":
    main()
