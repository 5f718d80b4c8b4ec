"""Benchmark the registration (`dualtwin calibrate`) on seeded cells: its errors against the offsets set.

Run: `.venv/bin/python benchmarks/calibration.py [--count N] [--held-out]` (the first N seeds, 6 by default;
4.9–7.7 s a cell on the 2-vCPU AMD VM). Each
seed draws a physical world with a random base offset (each axis within ±5 mm, each angle within ±0.5°)
and random pose errors of both scene cameras (±5 mm, ±0.5°), calibrates it, and compares. Seeds 0–5 are
the ones the method was tuned on; `--held-out` runs seeds 100–105, kept out of the tuning. Prints a table
and writes benchmarks/results/calibration.json (or calibration_held_out.json). Goals: base within 1 mm
and 0.2°, cameras within 2 mm and 0.3°.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))

from _common import print_table, write_results  # noqa: E402
from dualtwin.perception.calibration_sim import calibrate_simulated_cell  # noqa: E402
from dualtwin.sim.variant import CameraPoseError, PhysicalVariant  # noqa: E402
from dualtwin.twin.scene_config import SceneConfig  # noqa: E402


def seeded_variant(seed: int, scene: SceneConfig) -> PhysicalVariant:
    """Return a physical world with random base and camera offsets (±5 mm, ±0.5° each axis)."""
    rng = np.random.default_rng(seed)

    def draw() -> tuple[tuple[float, ...], tuple[float, ...]]:
        return tuple(rng.uniform(-0.005, 0.005, 3)), tuple(rng.uniform(-0.5, 0.5, 3))

    base_m, base_deg = draw()
    cameras = []
    for camera in scene.cameras:
        error_m, error_deg = draw()
        cameras.append(CameraPoseError(name=camera.name, pose_error_m=error_m, pose_error_deg=error_deg))
    return PhysicalVariant(seed=seed, base_offset_m=base_m, base_offset_deg=base_deg, cameras=tuple(cameras))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--held-out", action="store_true", help="seeds 100–105, kept out of the tuning")
    parser.add_argument("--count", type=int, default=6)
    args = parser.parse_args()
    first = 100 if args.held_out else 0
    scene = SceneConfig()
    cells = {}
    rows = []
    for seed in range(first, first + args.count):
        variant = seeded_variant(seed, scene)
        started = time.perf_counter()
        result = calibrate_simulated_cell(scene, variant, seed=seed)
        wall_s = time.perf_counter() - started
        base_m, base_deg = result.calibration.base.error_to(variant.base_offset)
        cell = {"base_error_mm": base_m * 1000, "base_error_deg": base_deg, "wall_s": wall_s}
        for camera in result.cameras:
            error_m, error_deg = camera.offset.error_to(variant.camera_error(camera.name))
            cell[f"{camera.name}_error_mm"] = error_m * 1000
            cell[f"{camera.name}_error_deg"] = error_deg
        cells[str(seed)] = cell
        rows.append(
            (
                f"seed {seed}",
                f"base {cell['base_error_mm']:.3f} mm {cell['base_error_deg']:.3f}°",
                "  ".join(
                    f"{c.name} {cell[c.name + '_error_mm']:.2f} mm {cell[c.name + '_error_deg']:.3f}°"
                    for c in result.cameras
                ),
            )
        )
        print(rows[-1], flush=True)
    worst = {key: max(cell[key] for cell in cells.values()) for key in next(iter(cells.values()))}
    rows.append(("worst", f"base {worst['base_error_mm']:.3f} mm {worst['base_error_deg']:.3f}°", ""))
    print_table("registration errors (goals: base 1 mm 0.2°, cameras 2 mm 0.3°)", rows)
    name = "calibration_held_out" if args.held_out else "calibration"
    path = write_results(name, {"cells": cells, "worst": worst})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
