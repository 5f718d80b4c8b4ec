"""Benchmark RMPflow: µs per control step with the table, a few obstacle spheres and a box, plus reaching.

Run: `.venv/bin/python benchmarks/rmpflow.py` (under a minute). Prints a table and writes
benchmarks/results/rmpflow.json.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))

from _common import print_table, write_results  # noqa: E402
from dualtwin.motion.rmpflow import Obstacles, RmpFlow  # noqa: E402
from dualtwin.twin.scene import build_scene  # noqa: E402
from dualtwin.twin.scene_config import SceneConfig  # noqa: E402

DT_S = 0.001


def _obstacles() -> Obstacles:
    """The benchmark scene: the table, three spheres and one box placed around the drawing workspace."""
    return Obstacles(
        sphere_centres_m=[[0.05, 0.12, 0.10], [-0.05, -0.15, 0.15], [0.15, 0.0, 0.25]],
        sphere_radii_m=[0.03, 0.03, 0.04],
        box_centres_m=[[0.10, -0.15, 0.04]],
        box_half_sizes_m=[[0.03, 0.03, 0.04]],
    )


def time_steps(flow: RmpFlow, targets: np.ndarray, steps_per_target: int) -> np.ndarray:
    """Return the wall time (µs) of every step while moving between the given targets."""
    samples = []
    for target in targets:
        flow.set_target(target)
        for _ in range(steps_per_target):
            t0 = time.perf_counter_ns()
            flow.step(DT_S)
            samples.append(time.perf_counter_ns() - t0)
    return np.array(samples) / 1000.0


def reach_ratio(flow: RmpFlow, targets: np.ndarray, home: np.ndarray) -> tuple[float, float]:
    """Return (fraction of targets reached within 1 mm and 2° in 2 s, median time to reach in s)."""
    reached, times = 0, []
    for target in targets:
        flow.reset(home)
        flow.set_target(target)
        for k in range(1, 2001):
            flow.step(DT_S)
            pen_down = -flow.tip_axis()[2] > np.cos(np.radians(2))
            if np.linalg.norm(flow.tip_position() - target) < 1e-3 and pen_down:
                reached += 1
                times.append(k * DT_S)
                break
    return reached / len(targets), float(np.median(times)) if times else float("nan")


def main() -> None:
    model = build_scene()
    home = np.array(SceneConfig().home_joints_rad)
    t0 = time.perf_counter()
    flow = RmpFlow(model)  # loads the compiled kernels from numba's cache (compiles them the first time)
    construct_s = time.perf_counter() - t0
    obstacles = _obstacles()
    flow.set_obstacles(obstacles)
    flow.reset(home)
    rng = np.random.default_rng(7)
    targets = rng.uniform([-0.12, -0.15, 0.005], [0.12, 0.15, 0.12], size=(12, 3))
    time_steps(flow, targets[:1], 300)  # warm-up
    step_us = time_steps(flow, targets, 1000)
    table_only = RmpFlow(model)
    table_only.reset(home)
    step_us_table = time_steps(table_only, targets[:4], 1000)
    reach_targets = rng.uniform([-0.12, -0.15, 0.005], [0.12, 0.15, 0.12], size=(30, 3))
    ratio, reach_s = reach_ratio(RmpFlow(model), reach_targets, home)
    results = {
        "step_us_median": float(np.median(step_us)),
        "step_us_p99": float(np.percentile(step_us, 99)),
        "step_us_mean": float(np.mean(step_us)),
        "step_us_median_table_only": float(np.median(step_us_table)),
        "steps_timed": int(step_us.size),
        "reach_success_ratio": ratio,
        "reach_targets": len(reach_targets),
        "reach_time_median_s": reach_s,
        "robot_spheres": len(flow.sphere_names),
        "obstacle_spheres": len(obstacles.sphere_centres_m),
        "obstacle_boxes": len(obstacles.box_centres_m),
        "obstacle_points": len(obstacles.points_m),
        "table_plane": obstacles.table_height_m is not None,
        "collision_pairs": flow.collision_pair_count,
        "dt_s": DT_S,
        "first_flow_construct_s": construct_s,
    }
    print_table(
        f"RMPflow benchmark (table, {results['obstacle_spheres']} spheres, {results['obstacle_boxes']} box, "
        f"{results['robot_spheres']} robot spheres, {results['collision_pairs']} pairs)",
        [
            ("step median", f"{results['step_us_median']:.0f} µs", "≤ 150 µs"),
            ("step p99", f"{results['step_us_p99']:.0f} µs", "< 1000 µs (1 kHz)"),
            ("step mean", f"{results['step_us_mean']:.0f} µs", ""),
            ("step median, table only", f"{results['step_us_median_table_only']:.0f} µs", ""),
            ("reached within 1 mm, 2° in 2 s", f"{ratio:.0%} of {len(reach_targets)}", "100 %"),
            ("time to reach, median", f"{reach_s:.2f} s", ""),
            ("first RmpFlow() (kernel load)", f"{construct_s:.2f} s", ""),
        ],
    )
    print(f"wrote {write_results('rmpflow', results)}")


if __name__ == "__main__":
    main()
