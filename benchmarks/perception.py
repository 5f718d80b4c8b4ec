"""Perception benchmark: the foreign-object pipeline at 640×480 (frames per second from a received frame
to its clouds, DT2's render included), bytes per cloud update, and the 500 Hz servo loop's missed ticks
while a scripted operator teleoperates, with live perception beside it (its own process, as the remote
side runs it) against a run without perception, at the default 15 Hz and at 30 Hz (issue 13's live goal:
≥ 15 fps), and at 30 Hz with the shipped known-tool detector beside it where it is present. Also the
simulated D415's own cost per frame with the robot moving (`camera_read_ms_median`; the pipeline's fps
leaves it out, as a real camera costs nothing there) and the machine's load average, since the live
figures are real time on a shared machine.

The servo figures come from the demo itself (`run_demo`: both sides, the device loop, the scripted
operator tracing the spiral) on the foreign-object scene, so RMPflow and DT2 run every tick the misses
are counted over. The run checks that teleoperation happened (pose frames applied, teleoperated ticks)
and fails if not.

Run: .venv/bin/python benchmarks/perception.py   →   benchmarks/results/perception.json (about 4 min)
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("MUJOCO_GL", "egl")

from _common import print_table, write_results  # noqa: E402
from dualtwin.experiments.demo import DemoConfig, run_demo  # noqa: E402
from dualtwin.experiments.foreign_eval import ForeignEvalConfig, run_foreign_eval  # noqa: E402
from dualtwin.perception.live_known import shipped_detector_options  # noqa: E402
from dualtwin.perception.live_process import PerceptionOptions  # noqa: E402
from dualtwin.sides.operator import OperatorConfig  # noqa: E402
from dualtwin.sides.remote import RemoteConfig  # noqa: E402
from dualtwin.twin.scene_file import load_scene_file  # noqa: E402

SCENE = Path(__file__).parents[1] / "examples" / "scenes" / "foreign_objects.toml"
FRAMES = 300
SERVO_S = float(os.environ.get("DUALTWIN_BENCH_SERVO_S", "14"))  # shorter only to try the script out
SUMMARY_KEYS = (
    "servo_missed_ratio",
    "servo_teleop_ticks",
    "servo_rate_hz",
    "pose_frames_applied",
    "pose_to_servo_p99_ms",
    "tracking_rms_mm",
    "perception_fps",
    "perception_frames",
    "perception_frame_ms_median",
    "perception_priority",
    "clouds_sent",
)


def teleoperated_servo(perception: PerceptionOptions | None) -> dict:
    """Run the demo on the foreign-object scene for SERVO_S; return its summary's servo figures.

    Fails when the robot was not teleoperated (no pose applied, no teleoperated tick) or, with
    perception, when perception ran no frame: the figures would then not be the ones they claim.
    """
    scene = load_scene_file(SCENE)
    config = DemoConfig(
        operator=OperatorConfig(scene=scene),
        remote=RemoteConfig(scene=scene),
        duration_s=SERVO_S,
        perception=perception,
    )
    summary = run_demo(config)[0].to_json()
    what = "with perception" if perception else "without perception"
    if summary["pose_frames_applied"] <= 0 or summary["servo_teleop_ticks"] <= 0:
        raise SystemExit(
            f"perception benchmark invalid: the run {what} was not teleoperated "
            f"({summary['pose_frames_applied']} pose frames applied, {summary['servo_teleop_ticks']} "
            "teleoperated servo ticks); nothing written"
        )
    if perception and summary["perception_frames"] <= 0:
        raise SystemExit("perception benchmark invalid: perception ran no frame beside the servo loop")
    return {key: summary[key] for key in SUMMARY_KEYS} | {"pinned_cores": summary.get("pinned_cores")}


def camera_read_ms(frames: int = 100) -> float:
    """Return the simulated D415's median cost of a frame (render and noise) while the robot moves."""
    from dualtwin.camera.simulated import SimulatedD415
    from dualtwin.robot.simulated import SimulatedUR3
    from dualtwin.sim.world import PhysicalWorld

    world = PhysicalWorld(load_scene_file(SCENE))
    with SimulatedUR3(world=world) as robot, SimulatedD415(world) as camera:
        home = robot.read_joints().position_rad.copy()
        costs = []
        for k in range(frames):
            robot.servo(home + 0.15 * np.sin(2 * np.pi * k / frames) * np.eye(6)[0], 1 / 30)
            started = time.perf_counter()
            camera.read()
            costs.append(time.perf_counter() - started)
    return round(1000 * float(np.median(costs)), 2)


def main() -> None:
    load_before = os.getloadavg()
    alone = teleoperated_servo(None)
    beside = teleoperated_servo(PerceptionOptions())
    beside_30 = teleoperated_servo(PerceptionOptions(rate_hz=30.0))
    # The camera read beside DT2's render (PerceptionOptions.read_beside_render, off by default).
    beside_30_overlap = teleoperated_servo(PerceptionOptions(rate_hz=30.0, read_beside_render=True))
    known = shipped_detector_options()
    beside_30_known = teleoperated_servo(PerceptionOptions(rate_hz=30.0, known=known)) if known else None
    figures = run_foreign_eval(load_scene_file(SCENE), ForeignEvalConfig(frames=FRAMES))
    camera_ms = camera_read_ms()
    load_after = os.getloadavg()
    results = {
        "pipeline_fps": figures["fps"],
        "cloud_bytes_per_update": figures["cloud_bytes_per_update"],
        "mask_iou_mean": figures["mask_iou_mean"],
        "servo_missed_ratio_alone": alone["servo_missed_ratio"],
        "servo_missed_ratio_with_perception": beside["servo_missed_ratio"],
        "servo_teleop_ticks": beside["servo_teleop_ticks"],
        "servo_teleop_ticks_alone": alone["servo_teleop_ticks"],
        "pose_frames_applied": beside["pose_frames_applied"],
        "pose_frames_applied_alone": alone["pose_frames_applied"],
        "live_perception_fps": beside["perception_fps"],
        "live_perception_frames": beside["perception_frames"],
        "perception_priority": beside["perception_priority"],
        "mask_iou_min": figures["mask_iou_min"],
        "centroid_error_mm_median": figures["centroid_error_mm_median"],
        "false_positive_clusters": figures["false_positive_clusters"],
        "camera_read_ms_median": camera_ms,
        "live_perception_fps_30hz": beside_30["perception_fps"],
        "live_perception_frame_ms_median_30hz": beside_30["perception_frame_ms_median"],
        "servo_missed_ratio_with_perception_30hz": beside_30["servo_missed_ratio"],
        "live_perception_fps_30hz_read_beside_render": beside_30_overlap["perception_fps"],
        "servo_missed_ratio_with_perception_30hz_read_beside_render": beside_30_overlap["servo_missed_ratio"],
        "live_perception_fps_30hz_known": beside_30_known["perception_fps"] if beside_30_known else None,
        "servo_missed_ratio_with_perception_30hz_known": (
            beside_30_known["servo_missed_ratio"] if beside_30_known else None
        ),
        "load_average_1_5_15_min": {"before": load_before, "after": load_after},
        "teleop_alone": alone,
        "teleop_with_perception": beside,
        "teleop_with_perception_30hz": beside_30,
        "teleop_with_perception_30hz_read_beside_render": beside_30_overlap,
        "teleop_with_perception_30hz_known": beside_30_known,
        "servo_s": SERVO_S,
        "frames": FRAMES,
    }
    print_table(
        "Perception: foreign-object pipeline at 640×480 and the teleoperated servo loop beside it",
        [
            ("pipeline (DT2 render + discrepancy + clouds)", f"{figures['fps']:.1f} fps", "≥ 30 fps"),
            ("bytes per cloud update", f"{figures['cloud_bytes_per_update']:.0f} B", ""),
            ("simulated D415 frame (render + noise), median", f"{camera_ms:.1f} ms", ""),
            ("live perception beside the servo loop (≤ 15 Hz)", f"{beside['perception_fps']:.1f} fps", ""),
            ("live perception, ≤ 30 Hz", f"{beside_30['perception_fps']:.1f} fps", "≥ 15 fps"),
            ("servo ticks while teleoperating", f"{beside['servo_teleop_ticks']}", "> 0"),
            ("servo missed ticks, no perception", f"{100 * alone['servo_missed_ratio']:.2f} %", "< 0.1 %"),
            (
                "servo missed ticks, perception beside it",
                f"{100 * beside['servo_missed_ratio']:.2f} %",
                "< 0.1 %",
            ),
            (
                "servo missed ticks, perception at ≤ 30 Hz",
                f"{100 * beside_30['servo_missed_ratio']:.2f} %",
                "< 0.1 %",
            ),
            (
                "live perception, ≤ 30 Hz, camera read beside DT2's render",
                f"{beside_30_overlap['perception_fps']:.1f} fps",
                "≥ 15 fps",
            ),
            (
                "servo missed ticks, that run",
                f"{100 * beside_30_overlap['servo_missed_ratio']:.2f} %",
                "< 0.1 %",
            ),
            *(
                [
                    (
                        "live perception, ≤ 30 Hz, known-tool detector",
                        f"{beside_30_known['perception_fps']:.1f} fps",
                        "",
                    ),
                    (
                        "servo missed ticks, that run",
                        f"{100 * beside_30_known['servo_missed_ratio']:.2f} %",
                        "< 0.1 %",
                    ),
                ]
                if beside_30_known
                else []
            ),
            ("load average (1 min) before / after", f"{load_before[0]:.1f} / {load_after[0]:.1f}", ""),
        ],
    )
    print(f"wrote {write_results('perception', results)}")


if __name__ == "__main__":
    main()
