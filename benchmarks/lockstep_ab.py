"""Lock-step A/B: an older source tree against this one, alternated on one load; the same results, to the bit.

For a change that only makes the lock-step demo cheaper: each round runs one process per tree (old, then
new), each doing a warm run and REPS default-demo runs of --duration simulated seconds, and reports the CPU
seconds of each run's event loop (the median and the least of a process's runs: other work on the machine
only adds). Then every tree runs the same configs once (the default demo, a lossy seeded link, the paper's
fixed-rate stream without a key, an outage with reordering and duplicates) and the summaries (`--json`'s
keys) and the ink must be equal, key by key and bit for bit.

Make the old tree with `git archive COMMIT src | tar -x -C DIR` (then DIR/src); run from the repo root:

    .venv/bin/python benchmarks/lockstep_ab.py DIR/src [--rounds 3] [--duration 8] [--reps 3]

It prints the table and exits 1 when any result differs. Nothing is written to benchmarks/results: a
loaded machine's ratio is the figure to quote, with the load beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
NEW_SRC = HERE.parent / "src"

_TIMING = """
import sys, time
from dualtwin.experiments.demo import DemoConfig
from dualtwin.experiments.lockstep import LockstepHooks, run_lockstep
class Started(LockstepHooks):
    def started(self, run):
        self.cpu_s = time.process_time()
run_lockstep(DemoConfig(duration_s=3.0))  # warm: the first run in a process loads the kernels
loops = []
for _ in range(int(sys.argv[2])):
    hooks = Started()
    run_lockstep(DemoConfig(duration_s=float(sys.argv[1])), hooks=hooks)
    loops.append(time.process_time() - hooks.cpu_s)
print(" ".join(f"{s:.4f}" for s in loops))
"""

_RESULTS = """
import json, sys
import numpy as np
from pathlib import Path
from dualtwin.experiments.demo import DemoConfig
from dualtwin.experiments.lockstep import run_lockstep
from dualtwin.sides.operator import OperatorConfig
from dualtwin.sides.runner import INSECURE, LinkOptions
from dualtwin.sim.variant import PhysicalVariant
out = Path(sys.argv[1])
configs = {
    "default": DemoConfig(),
    "seed3_lossy": DemoConfig(
        link=LinkOptions(rtt_ms=100.0, jitter_ms=5.0, loss=0.05, seed=3), physical=PhysicalVariant(seed=3),
        duration_s=8.0,
    ),
    "fixed_rate_insecure": DemoConfig(
        operator=OperatorConfig(fixed_rate=True), security=INSECURE, duration_s=6.0
    ),
    "outage_reorder": DemoConfig(
        link=LinkOptions(rtt_ms=20.0, outages_s=((2.0, 2.6),), reorder=0.1, duplicate=0.05, seed=1),
        duration_s=6.0,
    ),
}
for name, config in configs.items():
    summary, ink = run_lockstep(config)
    (out / f"{name}.json").write_text(json.dumps(summary.to_json(), sort_keys=True, default=str))
    np.save(out / f"{name}_ink.npy", ink)
"""


def _python(src: Path, code: str, *args: str) -> str:
    env = os.environ | {"PYTHONPATH": str(src), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    done = subprocess.run(
        [sys.executable, "-c", code, *args],
        env=env,
        capture_output=True,
        text=True,
        check=False,
        timeout=3600,
    )
    if done.returncode != 0:
        raise SystemExit(f"the run on {src} failed:\n{done.stderr[-3000:]}")
    return done.stdout


def _compare(old_dir: Path, new_dir: Path) -> list[str]:
    """Return what differs between the two trees' results (nothing: identical)."""
    import numpy as np

    differences = []
    for new_json in sorted(new_dir.glob("*.json")):
        old, new = json.loads((old_dir / new_json.name).read_text()), json.loads(new_json.read_text())
        keys = sorted(k for k in old.keys() | new.keys() if old.get(k, KeyError) != new.get(k, KeyError))
        differences += [f"{new_json.stem}: {k} {old.get(k)!r} → {new.get(k)!r}" for k in keys]
        ink = new_json.name.replace(".json", "_ink.npy")
        if not np.array_equal(np.load(old_dir / ink), np.load(new_dir / ink)):
            differences.append(f"{new_json.stem}: the ink differs")
    return differences


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("old_src", type=Path, help="the older tree's src folder")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--duration", type=float, default=8.0, help="simulated s of each timed run")
    parser.add_argument("--reps", type=int, default=3, help="timed runs per process")
    parser.add_argument("--no-timing", action="store_true", help="only compare the results")
    args = parser.parse_args()
    trees = {"old": args.old_src.resolve(), "new": NEW_SRC}
    if not args.no_timing:
        cpu: dict[str, list[float]] = {"old": [], "new": []}
        for round_ in range(args.rounds):
            for which, src in trees.items():
                load = os.getloadavg()[0]
                runs = [float(s) for s in _python(src, _TIMING, str(args.duration), str(args.reps)).split()]
                cpu[which] += runs
                seconds = " ".join(f"{s:.2f}" for s in runs)
                print(f"round {round_ + 1} {which}: loop CPU s {seconds}  (load {load:.2f})")
        for label, pick in (("median", statistics.median), ("least", min)):
            old_s, new_s = pick(cpu["old"]), pick(cpu["new"])
            print(f"{label}: old {old_s:.3f} s, new {new_s:.3f} s, old/new {old_s / new_s:.3f}")
    with tempfile.TemporaryDirectory() as tmp:
        dirs = {which: Path(tmp) / which for which in trees}
        for which, src in trees.items():
            dirs[which].mkdir()
            _python(src, _RESULTS, str(dirs[which]))
        differences = _compare(dirs["old"], dirs["new"])
    if differences:
        print("DIFFERENT:\n  " + "\n  ".join(differences))
        raise SystemExit(1)
    print("the same results: every summary key and the ink, bit for bit (4 configs)")


if __name__ == "__main__":
    main()
