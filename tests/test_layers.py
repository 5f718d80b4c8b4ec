"""The import rules of docs/architecture.md, checked on every module's imports (those inside functions too).

Layers, bottom to top; a module may import its own package, any package in a lower layer, and, in the
same layer, only what `SIDEWAYS` allows. `camera/` never imports `robot/`. `dualtwin/__init__.py` runs
on every import of the package, so it imports the base layer only.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

SRC = Path(__file__).parents[1] / "src" / "dualtwin"

LAYERS: tuple[frozenset[str], ...] = tuple(
    frozenset(layer)
    for layer in (
        {"errors", "small_vectors"},  # small_vectors: numba helpers any tick may use
        {"config", "spatial", "runtime"},
        {"link", "twin"},
        {"sim", "record"},  # record: the session recording's ring, writer and reader (on link/ only)
        {"motion", "haptics", "robot", "camera"},
        {"perception"},
        {"sides"},
        {"experiments", "console"},
        {"cli", "doctor", "__main__"},
    )
)
LAYER_OF = {package: i for i, layer in enumerate(LAYERS) for package in layer}

# Same-layer imports allowed: (importing package, imported module prefix). A device kind's package may
# use another kind's protocol module (its data types), never a backend.
SIDEWAYS: frozenset[tuple[str, str]] = frozenset(
    {
        ("motion", "dualtwin.haptics.device"),  # the mapper maps a HapticState; haptics/ knows no motion
        ("cli", "dualtwin.doctor"),  # `dualtwin doctor` is a command of the CLI
        ("__main__", "dualtwin.cli"),  # `python -m dualtwin` runs the CLI
    }
)

# Imports that break a rule today, each with its reason and who removes it. Keep this list short: a
# new entry needs a reason as good as these.
KNOWN_VIOLATIONS: dict[tuple[str, str], str] = {}

FORBIDDEN: frozenset[tuple[str, str]] = frozenset({("camera", "robot")})  # whatever the layers say


@dataclass(frozen=True)
class Import:
    """One `dualtwin` import: the importing file (relative to src/dualtwin), the module, the line."""

    path: str
    module: str
    line: int


def package_of(path: str) -> str:
    """Return the top-level part of dualtwin a file belongs to: `twin` for twin/twin.py, `cli` for cli.py."""
    parts = Path(path).parts
    return parts[0] if len(parts) > 1 else Path(path).stem


def imports_of(path: str, source: str) -> list[Import]:
    """Return every dualtwin import in the source, at any depth (functions, conditionals), resolved."""
    found = []
    package_parts = ["dualtwin", *Path(path).parts[:-1]]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from the file's package, up level − 1
                base = package_parts[: len(package_parts) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            # `from dualtwin import robot` imports the package dualtwin.robot.
            names = [f"{module}.{alias.name}" for alias in node.names] if module == "dualtwin" else [module]
        else:
            continue
        found += [Import(path, name, node.lineno) for name in names if name.split(".")[0] == "dualtwin"]
    return found


def violation(imp: Import) -> str | None:
    """Return why an import breaks the rules, or None if it keeps them."""
    source = package_of(imp.path)
    parts = imp.module.split(".")
    if len(parts) == 1:
        return "imports the dualtwin package itself: import the module it needs"
    target = parts[1]
    if target == source:
        return None
    if (source, target) in FORBIDDEN:
        return f"{source}/ never imports {target}/"
    if source == "__init__":
        return None if LAYER_OF.get(target, 99) <= 1 else "dualtwin/__init__.py imports the base layer only"
    if source not in LAYER_OF:
        return f"{source} has no layer: add it to LAYERS in tests/test_layers.py and docs/architecture.md"
    if target not in LAYER_OF:
        return f"{target} has no layer: add it to LAYERS in tests/test_layers.py and docs/architecture.md"
    if LAYER_OF[target] < LAYER_OF[source]:
        return None
    if LAYER_OF[target] > LAYER_OF[source]:
        return f"{source} imports {target}, a layer above it"
    if any(
        imp.module == allowed or imp.module.startswith(allowed + ".")
        for s, allowed in SIDEWAYS
        if s == source
    ):
        return None
    return f"{source} imports {target} sideways (same layer), which SIDEWAYS does not allow"


def all_imports(root: Path = SRC) -> list[Import]:
    """Return the dualtwin imports of every module under src/dualtwin."""
    return [
        imp
        for file in sorted(root.rglob("*.py"))
        for imp in imports_of(file.relative_to(root).as_posix(), file.read_text(encoding="utf-8"))
    ]


def test_every_import_goes_down_the_layers():
    broken = [
        f"{imp.path}:{imp.line} imports {imp.module}: {why}"
        for imp in all_imports()
        if (why := violation(imp)) is not None and (imp.path, imp.module) not in KNOWN_VIOLATIONS
    ]
    assert not broken, "\n".join(broken)


def test_the_known_violations_still_exist_so_the_list_shrinks_when_they_are_fixed():
    present = {(imp.path, imp.module) for imp in all_imports() if violation(imp) is not None}
    gone = set(KNOWN_VIOLATIONS) - present
    assert not gone, f"fixed, remove from KNOWN_VIOLATIONS: {sorted(gone)}"


def test_every_package_has_a_layer():
    packages = {package_of(f.relative_to(SRC).as_posix()) for f in SRC.rglob("*.py")} - {"__init__"}
    assert packages <= set(LAYER_OF), sorted(packages - set(LAYER_OF))


# --- the checker itself, on synthetic modules -----------------------------------------------------------


@pytest.mark.parametrize(
    ("path", "source"),
    [
        ("twin/scene.py", "from dualtwin.motion.rmpflow import RmpFlow\n"),  # up
        ("robot/simulated.py", "def f():\n    import dualtwin.sides.remote\n"),  # up, inside a function
        ("camera/source.py", "from dualtwin.robot.driver import JointState\n"),  # camera never imports robot
        ("haptics/force.py", "from dualtwin.motion.mapping import MotionMapper\n"),  # sideways, not allowed
        ("motion/mapping.py", "from dualtwin.haptics.touch import TouchDevice\n"),  # sideways into a backend
        ("link/udp.py", "from dualtwin.twin import twin\n"),  # same layer
        ("errors.py", "from dualtwin.config import load\n"),  # the base layer's own order
        ("__init__.py", "from dualtwin.sides.operator import OperatorSide\n"),
        ("perception/foreign.py", "if True:\n    from ..sides import remote\n"),  # relative, up
        ("newpkg/thing.py", "from dualtwin.errors import ConfigError\n"),  # a package with no layer
    ],
)
def test_the_checker_catches_a_bad_import(path, source):
    (imp,) = imports_of(path, source)
    assert violation(imp) is not None, imp


@pytest.mark.parametrize(
    ("path", "source"),
    [
        ("sides/remote.py", "from dualtwin.motion.rmpflow import RmpFlow\n"),
        ("motion/mapping.py", "from dualtwin.haptics.device import HapticState\n"),
        ("cli.py", "def demo():\n    from dualtwin.experiments.demo import run_demo\n"),
        ("twin/scene.py", "from .scene_config import SceneConfig\n"),  # relative, own package
        ("config.py", "from dualtwin.errors import ConfigError\n"),
        ("__init__.py", "from dualtwin.spatial import Pose\n"),
    ],
)
def test_the_checker_accepts_a_good_import(path, source):
    (imp,) = imports_of(path, source)
    assert violation(imp) is None, imp


def test_the_checker_finds_a_new_violation_in_a_tree(tmp_path):
    (tmp_path / "camera").mkdir()
    (tmp_path / "camera" / "depth.py").write_text("def f():\n    from dualtwin.robot.driver import X\n")
    (imp,) = all_imports(tmp_path)
    assert (imp.path, imp.module, imp.line) == ("camera/depth.py", "dualtwin.robot.driver", 2)
    assert "never imports robot" in violation(imp)


# Ground truth (the simulated world's true tip, ink, object poses) is for evaluation: only sim/, which
# keeps it, and experiments/, which scores with it, read it; the runner copies the world's record into
# the remote's report at the end of a run, never into the side's logic; the simulated robot's own
# process (its loop body, robot/sim_loop.py) hands its world's record back to its owner, never into
# the channel the remote reads.
GROUND_TRUTH_READERS = ("sim/", "experiments/", "sides/runner.py", "robot/sim_loop.py")


def test_only_the_world_the_evaluations_and_the_report_copy_read_ground_truth():
    readers = set()
    for path in SRC.rglob("*.py"):
        relative = path.relative_to(SRC).as_posix()
        tree = ast.parse(path.read_text(), filename=relative)
        if any(isinstance(node, ast.Attribute) and node.attr == "ground_truth" for node in ast.walk(tree)):
            readers.add(relative)
    assert readers, "the check found no reader at all: it no longer sees the attribute"
    assert {r for r in readers if not r.startswith(GROUND_TRUTH_READERS)} == set()
