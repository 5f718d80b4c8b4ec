"""Known-tool detection beside the servo loop: the 500 Hz servo loop's missed ticks while a scripted
operator teleoperates, with live perception on the known-tools scene, without and with the YOLOv8
detector beside the discrepancy path (the same process, at its default rate: 5 detections a second); and
what an ObjectUpdate costs loop 1.

The servo figures come from the demo itself (`run_demo`: both sides in their own processes, pinned, the
device loop, the scripted operator tracing the spiral), alternating the two settings `RUNS` times each,
so that a load that comes and goes on a shared machine falls on both alike. The run checks that
teleoperation happened and that the detector ran, and fails if not.

The detector: `--detector FILE.onnx --classes FILE` (default: the shipped model, where present). Its cost
does not depend on its weights, so an untrained export of the same architecture measures it as well.

Loop 1's cost: DT1 (the operator's twin) applies an update that moves a tool and rebuilds RMPflow's
obstacles (what happens at most on each update, ≤ ~30 Hz), and one that changes nothing (a keepalive).

Run: .venv/bin/python benchmarks/known_tools.py [--detector M.onnx --classes C.txt]
  →  benchmarks/results/known_tools.json (about 3 minutes)
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from _common import print_table, write_results  # noqa: E402
from dualtwin.experiments.demo import DemoConfig, run_demo  # noqa: E402
from dualtwin.link.messages import ObjectUpdate  # noqa: E402
from dualtwin.perception.live_known import KnownToolOptions, shipped_detector_options  # noqa: E402
from dualtwin.perception.live_process import PerceptionOptions  # noqa: E402
from dualtwin.perception.tool_placement import ToolPlacement  # noqa: E402
from dualtwin.sides.operator import OperatorConfig  # noqa: E402
from dualtwin.sides.remote import RemoteConfig  # noqa: E402
from dualtwin.twin.scene_file import load_scene_file  # noqa: E402

SCENE = Path(__file__).parents[1] / "examples" / "scenes" / "known_tools.toml"
SERVO_S = float(os.environ.get("DUALTWIN_BENCH_SERVO_S", "14"))  # shorter only to try the script out
RUNS = int(os.environ.get("DUALTWIN_BENCH_RUNS", "2"))
UPDATES = 2000
DETECTOR_FRAMES = 40
SUMMARY_KEYS = (
    "servo_missed_ratio",
    "servo_teleop_ticks",
    "servo_rate_hz",
    "pose_frames_applied",
    "loop1_missed_ticks",
    "perception_fps",
    "perception_frames",
    "perception_frame_ms_median",
    "perception_holds",
    "detector_fps",
    "known_objects_seen",
    "object_updates_sent",
    "object_updates_received",
    "foreign_objects_seen",
)


def teleoperated_servo(known: KnownToolOptions | None) -> dict:
    """Run the demo on the known-tools scene for SERVO_S with perception; return its summary's figures."""
    scene = load_scene_file(SCENE)
    config = DemoConfig(
        operator=OperatorConfig(scene=scene),
        remote=RemoteConfig(scene=scene),
        duration_s=SERVO_S,
        perception=PerceptionOptions(known=known),
    )
    summary = run_demo(config)[0].to_json()
    what = "with the detector" if known is not None else "without the detector"
    if summary["pose_frames_applied"] <= 0 or summary["servo_teleop_ticks"] <= 0:
        raise SystemExit(
            f"known-tools benchmark invalid: the run {what} was not teleoperated; nothing written"
        )
    if summary["perception_frames"] <= 0 or (known is not None and summary["detector_fps"] is None):
        raise SystemExit(f"known-tools benchmark invalid: perception ({what}) ran no frame; nothing written")
    return {key: summary[key] for key in SUMMARY_KEYS} | {"pinned_cores": summary.get("pinned_cores")}


def loop1_update_cost_us() -> dict:
    """The operator's cost of an ObjectUpdate in loop 1: a move (and RMPflow's obstacles rebuilt), a
    keepalive at the same pose; medians and p99 over UPDATES each, µs on this host."""
    from dualtwin.motion.rmpflow import RmpFlow
    from dualtwin.twin.twin import DigitalTwin

    scene = load_scene_file(SCENE)
    with DigitalTwin(scene, name="DT1 (benchmark)") as twin:
        rmp = RmpFlow(twin.model)
        tools = ToolPlacement(twin)
        moves, keepalives = [], []
        for k in range(UPDATES):
            update = ObjectUpdate(
                object_id=1, class_id=1, confidence=0.95, position_m=(0.1 + 1e-4 * (k % 50), 0, 0.003)
            )
            started = time.perf_counter()
            if tools.apply(update):
                rmp.set_obstacles(tools.obstacles())
            moves.append(time.perf_counter() - started)
            started = time.perf_counter()
            if tools.apply(update):
                rmp.set_obstacles(tools.obstacles())
            keepalives.append(time.perf_counter() - started)

    def stats(samples):
        us = 1e6 * np.array(samples[10:])  # the first ones warm the caches
        return {"median_us": round(float(np.median(us)), 1), "p99_us": round(float(np.percentile(us, 99)), 1)}

    return {"move": stats(moves), "keepalive": stats(keepalives)}


def detector_alone_ms(known: KnownToolOptions) -> float:
    """The detector's cost on one frame of the known-tools scene (detect, 3D), alone in this process:
    the median of DETECTOR_FRAMES runs, ms."""
    from dualtwin.camera.simulated import SimulatedD415
    from dualtwin.sim.world import PhysicalWorld

    detector = known.load_detector()
    with SimulatedD415(PhysicalWorld(load_scene_file(SCENE))) as camera:
        frame = camera.read()
    samples = []
    for _ in range(DETECTOR_FRAMES):
        started = time.perf_counter()
        detector.observe(frame, frame.camera_pose)
        samples.append(time.perf_counter() - started)
    return round(1000 * float(np.median(samples[3:])), 2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--detector", type=Path, help="a YOLOv8 ONNX export (default: the shipped model)")
    parser.add_argument("--classes", type=Path, help="its class list (.json model card or .txt)")
    args = parser.parse_args()
    known = (
        KnownToolOptions(model_path=args.detector, classes_path=args.classes)
        if args.detector is not None
        else shipped_detector_options()
    )
    if known is None:
        raise SystemExit("no detector: the shipped model is absent; give --detector FILE.onnx --classes FILE")
    known.load_detector()  # a bad file fails here, before the runs
    without, beside = [], []
    for _ in range(RUNS):
        without.append(teleoperated_servo(None))
        beside.append(teleoperated_servo(known))
    update_cost = loop1_update_cost_us()
    alone_ms = detector_alone_ms(known)

    def mean(runs, key):
        return round(float(np.mean([r[key] for r in runs])), 5)

    results = {
        "servo_missed_ratio_without_detector": mean(without, "servo_missed_ratio"),
        "servo_missed_ratio_with_detector": mean(beside, "servo_missed_ratio"),
        "servo_missed_ratio_runs_without": [r["servo_missed_ratio"] for r in without],
        "servo_missed_ratio_runs_with": [r["servo_missed_ratio"] for r in beside],
        "loop1_missed_ticks_without": [r["loop1_missed_ticks"] for r in without],
        "loop1_missed_ticks_with": [r["loop1_missed_ticks"] for r in beside],
        "perception_fps_without_detector": mean(without, "perception_fps"),
        "perception_fps_with_detector": mean(beside, "perception_fps"),
        "detector_fps": mean(beside, "detector_fps"),
        "detector_alone_ms": alone_ms,
        "detector_alone_fps": round(1000 / alone_ms, 1),
        "known_objects_seen": [r["known_objects_seen"] for r in beside],
        "object_updates_sent": [r["object_updates_sent"] for r in beside],
        "loop1_object_update_us": update_cost,
        "detector_model": str(known.model_path),
        "runs_without": without,
        "runs_with": beside,
        "servo_s": SERVO_S,
        "runs": RUNS,
        "load_average_1min_at_end": round(os.getloadavg()[0], 2),
    }
    print_table(
        "Known tools: the detector beside the teleoperated servo loop, and an update's cost in loop 1",
        [
            (
                "servo missed ticks, perception without the detector",
                f"{100 * results['servo_missed_ratio_without_detector']:.3f} %",
                "",
            ),
            (
                "servo missed ticks, perception with the detector",
                f"{100 * results['servo_missed_ratio_with_detector']:.3f} %",
                "unchanged",
            ),
            (
                "live perception, without / with the detector",
                f"{results['perception_fps_without_detector']:.1f} / "
                f"{results['perception_fps_with_detector']:.1f} fps",
                "",
            ),
            (
                "detector (detect + 3D + track) beside the servo loop",
                f"{results['detector_fps']:.1f} fps",
                "≥ 15 fps",
            ),
            ("detector (detect + 3D) alone in a process", f"{results['detector_alone_fps']:.1f} fps", ""),
            (
                "loop 1: an update that moves a tool, median / p99",
                f"{update_cost['move']['median_us']:.0f} / {update_cost['move']['p99_us']:.0f} µs",
                "",
            ),
            (
                "loop 1: a keepalive update, median / p99",
                f"{update_cost['keepalive']['median_us']:.0f} / {update_cost['keepalive']['p99_us']:.0f} µs",
                "",
            ),
        ],
    )
    print(f"wrote {write_results('known_tools', results)}")


if __name__ == "__main__":
    main()
