"""Known-tool detector benchmark: frames per second of the run-time path at 320 px on this CPU.

The path a remote side runs per camera frame: letterbox and onnxruntime (KnownToolDetector.run_model),
decoding and NMS at the run-time threshold, then the 3D pose of each tool (KnownToolDetector.locate).
The frames are the live SimulatedD415's, rendered once beforehand with 1–4 catalogue tools placed as
`dualtwin eval known` places them (the rendering is not timed: a real camera does it). So that the 3D
part costs what it will with a trained model, whatever the model given finds, the boxes located are the
true ones (confidence 1); an untrained model of the same architecture has the same compute.

Timed: per frame the three parts; a round is all frames; the figure is the median over rounds of each
round's median frame. With onnxruntime on one intra-op thread (the default: it runs beside the servo
loop) and on two.

Run: .venv/bin/python benchmarks/known_detector.py [--detector FILE.onnx --classes FILE]
     → benchmarks/results/known_detector.json (about a minute)
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("MUJOCO_GL", "egl")

from _common import print_table, write_results  # noqa: E402
from dualtwin.camera.simulated import SimulatedD415, SimulatedD415Config  # noqa: E402
from dualtwin.experiments.known_eval import KnownEvalConfig, place_random_tools, true_tool_boxes  # noqa: E402
from dualtwin.perception.known import KnownDetectorConfig, KnownToolDetector  # noqa: E402
from dualtwin.perception.yolo import Detection, decode_yolov8  # noqa: E402
from dualtwin.runtime.clock import REAL_CLOCK  # noqa: E402
from dualtwin.sim.world import PhysicalWorld  # noqa: E402
from dualtwin.twin.scene_config import SceneConfig  # noqa: E402
from dualtwin.twin.tools import TOOL_CATALOGUE  # noqa: E402

FRAMES = 20
ROUNDS = 7
GOAL_FPS = 15.0


def render_frames(detector: KnownToolDetector, seed: int = 11):
    """Return FRAMES (frame, true detections) pairs of randomly placed catalogue tools."""
    world = PhysicalWorld(SceneConfig(), seed=seed)
    class_ids = {name: k for k, name in enumerate(detector.class_names)}
    kinds = [kind for kind in TOOL_CATALOGUE if kind.name in class_ids]
    rng = np.random.default_rng(seed)
    config = KnownEvalConfig(images=FRAMES, seed=seed)
    frames = []
    with SimulatedD415(world, SimulatedD415Config(seed=seed)) as camera:
        for _ in range(FRAMES):
            place_random_tools(world, camera, kinds, rng, config)
            frame = camera.read()
            segmentation = camera.ground_truth_view().segmentation
            boxes = true_tool_boxes(segmentation, world, class_ids, config.min_visible_px)
            frames.append((frame, [Detection(c, 1.0, box) for _, c, box in boxes]))
    return frames


def time_path(detector: KnownToolDetector, frames) -> dict:
    """Return the median frame time (ms) of each part and of the whole path, median over ROUNDS rounds."""
    rounds = []
    for _ in range(ROUNDS):
        parts = []
        for frame, truth in frames:
            t0 = REAL_CLOCK.now()
            output, fit = detector.run_model(frame.rgb)
            t1 = REAL_CLOCK.now()
            decode_yolov8(
                output,
                conf_threshold=detector.config.conf_threshold,
                iou_threshold=detector.config.iou_threshold,
                letterbox=fit,
            )
            t2 = REAL_CLOCK.now()
            observations = detector.locate(frame, truth)
            t3 = REAL_CLOCK.now()
            if len(observations) == 0 and truth:
                raise SystemExit("known_detector benchmark invalid: no true box gave a 3D pose")
            parts.append((t1 - t0, t2 - t1, t3 - t2, t3 - t0))
        rounds.append(np.median(np.array(parts), axis=0))
    model_s, decode_s, locate_s, total_s = np.median(np.array(rounds), axis=0)
    return {
        "model_ms": round(1000 * model_s, 2),
        "decode_ms": round(1000 * decode_s, 3),
        "pose_3d_ms": round(1000 * locate_s, 2),
        "frame_ms": round(1000 * total_s, 2),
        "fps": round(1.0 / total_s, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--detector", default=None, help="YOLOv8 ONNX model (default: the shipped one)")
    parser.add_argument("--classes", default=None, help="its class list (.json model card or .txt)")
    args = parser.parse_args()
    results: dict = {"frames": FRAMES, "rounds": ROUNDS, "input_px": None, "model": None}
    results["load_average_1min_before"] = round(os.getloadavg()[0], 2)  # others' work on the same cores
    frames = None
    for threads in (1, 2):
        detector = KnownToolDetector.from_files(
            args.detector, args.classes, config=KnownDetectorConfig(threads=threads)
        )
        if frames is None:
            frames = render_frames(detector)
            results["input_px"] = detector.input_size_px
            results["model"] = os.path.basename(detector.source)
            results["boxes_per_frame"] = round(float(np.mean([len(t) for _, t in frames])), 2)
        results[f"threads_{threads}"] = time_path(detector, frames)
    results["fps"] = results["threads_1"]["fps"]
    path = write_results("known_detector", results)
    one, two = results["threads_1"], results["threads_2"]
    print_table(
        f"known-tool detector at {results['input_px']} px ({results['model']}, "
        f"{results['boxes_per_frame']} boxes a frame)",
        [
            ("fps, 1 thread", f"{one['fps']}", f"≥ {GOAL_FPS:g}"),
            ("  model / decode / 3D ms", f"{one['model_ms']} / {one['decode_ms']} / {one['pose_3d_ms']}", ""),
            ("fps, 2 threads", f"{two['fps']}", ""),
            ("  model / decode / 3D ms", f"{two['model_ms']} / {two['decode_ms']} / {two['pose_3d_ms']}", ""),
        ],
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
