"""Benchmark the protective layer: µs per call of check_command, filter_target and Fence.project.

Run: `.venv/bin/python benchmarks/safety.py` (about 20 s). Prints a table and writes
benchmarks/results/safety.json. check_command runs every servo tick (budget ~10 µs: the lock-step demo
must stay fast); filter_target once per applied pose. Beside them, the forward kinematics the check needs,
two ways: the numba chain of motion/safety_kernels.py and `mj_kinematics` on a private MjData of DT2.
"""

from __future__ import annotations

import os
import sys
import time

import mujoco
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))

from _common import print_table, write_results  # noqa: E402
from dualtwin.motion.safety import Fence, SafetyFilter  # noqa: E402
from dualtwin.motion.safety_config import ConvexPolytope, FenceBox, SafetyConfig  # noqa: E402
from dualtwin.motion.safety_kernels import forward_kinematics  # noqa: E402
from dualtwin.twin.scene_config import SceneConfig  # noqa: E402
from dualtwin.twin.twin import DigitalTwin  # noqa: E402

DT_S = 0.002
CALLS = 20_000
HOME = np.array(SceneConfig().home_joints_rad)
DOWN = np.array([0.0, 0.0, -1.0])


def per_call_us(fn, args_list) -> np.ndarray:
    """Return the wall time (µs) of fn(*args) for every args in args_list, after a warm-up of 200."""
    for args in args_list[:200]:
        fn(*args)
    samples = np.empty(len(args_list))
    for i, args in enumerate(args_list):
        t0 = time.perf_counter_ns()
        fn(*args)
        samples[i] = time.perf_counter_ns() - t0
    return samples / 1000.0


def main() -> None:
    model = DigitalTwin(SceneConfig()).model
    safety = SafetyFilter(SafetyConfig(), model, DT_S)
    rng = np.random.default_rng(5)
    # A slow joint-space walk from home: the normal case, no rule acts.
    walk = HOME + np.cumsum(rng.normal(0.0, 2e-5, size=(CALLS + 1, 6)), axis=0)
    normal = [(walk[i], walk[i + 1], DT_S) for i in range(CALLS)]
    check_us = per_call_us(safety.check_command, normal)
    normal_interventions = safety.command_counts.total
    # Steps that break the joint speed and the tip speed: clipped.
    fast = [(HOME, HOME + rng.normal(0.0, 0.02, 6), DT_S) for _ in range(CALLS // 4)]
    check_clip_us = per_call_us(safety.check_command, fast)

    tip, axis = safety.tip_position(HOME), safety.tip_axis(HOME)
    safety.reset(tip, axis, 0, now_s=0.0)
    zero = np.zeros(3)
    n = CALLS // 4
    slow = [(tip + [2e-5 * i, 0.0, 0.0], axis, zero, 0, zero, HOME, DT_S * (i + 1)) for i in range(n)]
    filter_us = per_call_us(safety.filter_target, slow)
    safety.reset(tip, axis, 0, now_s=0.0)
    jumps = [(tip + rng.uniform(-0.5, 0.5, 3), axis, zero, 255, zero, HOME, DT_S * (i + 1)) for i in range(n)]
    filter_jump_us = per_call_us(safety.filter_target, jumps)

    points = [(p,) for p in rng.uniform(-0.4, 0.4, size=(CALLS // 4, 3))]
    project_box_us = per_call_us(Fence(SafetyConfig()).project, points)
    normals = np.array([[1, 1, 0], [-1, 1, 0], [1, -1, 0], [-1, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=float)
    octagon = ConvexPolytope(normals=normals.tolist(), offsets=[0.12, 0.12, 0.12, 0.12, 0.14, 0.0])
    project_poly_us = per_call_us(Fence(SafetyConfig(polytopes=(octagon,))).project, points)
    # Two keep-out boxes, a block and a wall across its +x face, and points in the block: the search for
    # the nearest way out (through the wall or out a side), which DT1's goal runs in loop 1 there.
    block = FenceBox(lower_m=(-0.05, -0.05, 0.0), upper_m=(0.05, 0.05, 0.12))
    wall = FenceBox(lower_m=(0.04, -0.2, 0.0), upper_m=(0.06, 0.2, 0.12))
    keep_out = Fence(SafetyConfig(keep_out=(block, wall)))
    inside = [(p,) for p in rng.uniform((-0.05, -0.05, 0.0), (0.05, 0.05, 0.12), size=(CALLS // 4, 3))]
    project_keep_out_us = per_call_us(keep_out.project, inside)
    assert all(keep_out.contains(keep_out.project(p)) for (p,) in inside[:100])  # each a way out

    # The forward kinematics behind the check, two ways.
    base, chain, sites = safety._base, safety._chain, safety._sites
    out = (np.zeros((len(sites), 3)), np.zeros((6, 3)), np.zeros((6, 3)), np.zeros((3, 3)))
    joints = [(q,) for q in walk[:CALLS]]
    fk_numba_us = per_call_us(lambda q: forward_kinematics(q, base, chain, sites, *out), joints)
    data = mujoco.MjData(model)

    def mj_fk(q):
        data.qpos[:6] = q
        mujoco.mj_kinematics(model, data)

    fk_mujoco_us = per_call_us(mj_fk, joints)

    results = {
        "check_command_us_median": float(np.median(check_us)),
        "check_command_us_p99": float(np.percentile(check_us, 99)),
        "check_command_clipping_us_median": float(np.median(check_clip_us)),
        "check_command_normal_interventions": normal_interventions,
        "filter_target_us_median": float(np.median(filter_us)),
        "filter_target_us_p99": float(np.percentile(filter_us, 99)),
        "filter_target_jumps_us_median": float(np.median(filter_jump_us)),
        "project_box_us_median": float(np.median(project_box_us)),
        "project_polytope_us_median": float(np.median(project_poly_us)),
        "project_keep_out_us_median": float(np.median(project_keep_out_us)),
        "project_keep_out_us_p99": float(np.percentile(project_keep_out_us, 99)),
        "fk_numba_chain_us_median": float(np.median(fk_numba_us)),
        "fk_mj_kinematics_us_median": float(np.median(fk_mujoco_us)),
        "collision_spheres": len(safety.sphere_names),
        "calls": CALLS,
        "dt_s": DT_S,
    }
    print_table(
        "Protective layer (motion/safety.py), µs per call",
        [
            ("check_command, median", f"{results['check_command_us_median']:.2f}", "≤ ~10 µs"),
            ("check_command, p99", f"{results['check_command_us_p99']:.2f}", ""),
            ("check_command clipping, median", f"{results['check_command_clipping_us_median']:.2f}", ""),
            ("filter_target, median", f"{results['filter_target_us_median']:.1f}", "once per pose"),
            ("filter_target on jumps, median", f"{results['filter_target_jumps_us_median']:.1f}", ""),
            (
                "Fence.project box / polytope",
                f"{np.median(project_box_us):.1f} / {np.median(project_poly_us):.1f}",
                "",
            ),
            (
                "Fence.project out of 2 keep-out boxes, median / p99",
                f"{np.median(project_keep_out_us):.1f} / {np.percentile(project_keep_out_us, 99):.1f}",
                "",
            ),
            ("FK numba chain", f"{np.median(fk_numba_us):.2f}", ""),
            ("FK mj_kinematics on DT2", f"{np.median(fk_mujoco_us):.2f}", ""),
        ],
    )
    print(f"wrote {write_results('safety', results)}")


if __name__ == "__main__":
    main()
