"""Twin benchmark: physics real-time factor at 1 kHz and RGB+depth render rate at 640×480.

Run: .venv/bin/python benchmarks/twin.py   →   benchmarks/results/twin.json
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("MUJOCO_GL", "egl")

from _common import print_table, write_results  # noqa: E402
from dualtwin.twin.twin import DigitalTwin  # noqa: E402


def physics_rtf(twin: DigitalTwin, seconds: float = 5.0, repeats: int = 5) -> tuple[float, float]:
    """Return (median real-time factor, median µs per step) while the arm moves and the pen touches."""
    rtfs, step_us = [], []
    steps = int(seconds / twin.timestep_s)
    home = twin.joint_positions()
    for r in range(repeats):
        twin.reset()
        t0 = time.perf_counter()
        for k in range(steps):
            if k % 10 == 0:  # a slow sweep of every joint, commanded like a 100 Hz stream
                twin.command_joints(home + 0.2 * np.sin(2 * np.pi * 0.3 * k * twin.timestep_s + r))
            twin.step()
        wall = time.perf_counter() - t0
        rtfs.append(seconds / wall)
        step_us.append(wall / steps * 1e6)
    return float(np.median(rtfs)), float(np.median(step_us))


def render_fps(twin: DigitalTwin, frames: int = 150) -> tuple[float, float]:
    """Return (median fps of one RGB+depth render at 640×480, median ms per frame) over batches."""
    twin.render("d415")  # warm up: context and textures
    times = []
    for _ in range(frames):
        t0 = time.perf_counter()
        twin.render("d415", rgb=True, depth=True)
        times.append(time.perf_counter() - t0)
    ms = float(np.median(times) * 1000)
    return 1000.0 / ms, ms


def main() -> None:
    with DigitalTwin() as twin:
        rtf, step_us = physics_rtf(twin)
        fps, frame_ms = render_fps(twin)
        seg_t0 = time.perf_counter()
        for _ in range(30):
            twin.render("d415", rgb=False, depth=False, segmentation=True)
        seg_ms = (time.perf_counter() - seg_t0) / 30 * 1000
    results = {
        "physics_rtf": round(rtf, 2),
        "physics_step_us_median": round(step_us, 1),
        "render_fps_640x480": round(fps, 1),
        "render_ms_640x480_median": round(frame_ms, 2),
        "segmentation_ms_640x480_mean": round(seg_ms, 2),
        "timestep_s": 0.001,
    }
    print_table(
        "DigitalTwin benchmark (UR3 + 2F-85 + pen, table, sheet, 84 object slots)",
        [
            ("physics real-time factor at 1 kHz", f"{rtf:.1f}×", "≥ 5×"),
            ("physics step", f"{step_us:.0f} µs", "< 200 µs"),
            ("RGB + depth 640×480", f"{fps:.0f} fps", "≥ 30 fps"),
            ("segmentation 640×480", f"{seg_ms:.1f} ms", ""),
        ],
    )
    print(f"wrote {write_results('twin', results)}")


if __name__ == "__main__":
    main()
