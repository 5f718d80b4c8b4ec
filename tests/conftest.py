"""Shared test setup: headless rendering, the `hardware` marker skipped unless --hardware is given,
Hypothesis's profiles, and what pytest-xdist keeps on one worker.

Property tests run derandomized by default (the same examples every run), so that a landing run on a clean
clone is red only for a change, never for a draw; `HYPOTHESIS_PROFILE=explore pytest` searches afresh
(new examples each run, more of them), which is how new falsifying examples are found.
"""

import json
import os
from pathlib import Path

import pytest
from hypothesis import settings

os.environ.setdefault("MUJOCO_GL", "egl")

settings.register_profile("deterministic", derandomize=True)
settings.register_profile("explore", max_examples=500)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "deterministic"))


def pytest_addoption(parser):
    parser.addoption("--hardware", action="store_true", help="run tests that need real devices")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--hardware"):
        return
    skip = pytest.mark.skip(reason="needs real hardware: run with --hardware")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)


# Each unit's summed test time in one measured run (seconds; only the relative sizes matter): the longest
# start first. Regenerate from `pytest -n 3 --dist loadfile --junitxml=FILE` when files grow or shrink.
UNIT_DURATIONS = Path(__file__).parent / "file_durations.json"


@pytest.hookimpl(tryfirst=True)
def pytest_xdist_make_scheduler(config, log):
    """`--dist loadfile` (`make test`'s): each test file on one worker, all of tests/console/ on one, the
    longest first.

    A file's tests share its module-scoped fixtures (a lock-step run, a rendered world), which a file split
    across the workers would build once on each. The console's browser tests share one session-scoped
    Chromium (tests/console/conftest.py), which renders in software on the same two cores: on one worker
    it starts once, and no two pages render at once. xdist's own order (most tests first) starts files of
    two to six long tests last (`experiment all`'s 2 tests are 5 % of the suite's time), where one can
    run on while the other worker has nothing left; longest first, the short files fill in at the end.
    """
    if config.getvalue("dist") != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    durations_s = json.loads(UNIT_DURATIONS.read_text()) if UNIT_DURATIONS.exists() else {}

    class FilesAndTheConsole(LoadFileScheduling):
        def _split_scope(self, nodeid):
            return "tests/console" if nodeid.startswith("tests/console/") else super()._split_scope(nodeid)

        def _assign_work_unit(self, node):
            # The first call comes when schedule() has queued every unit: order them once, then xdist hands
            # them out in that order (its indexes into each worker's collection stay as they are).
            if not getattr(self, "_longest_first", False):
                self._longest_first = True
                # A unit not measured yet counts as short tests (2 s each): it fills in between the long.
                units = sorted(
                    self.workqueue.items(), key=lambda unit: -durations_s.get(unit[0], 2.0 * len(unit[1]))
                )
                self.workqueue.clear()
                self.workqueue.update(units)
            super()._assign_work_unit(node)

    return FilesAndTheConsole(config, log)
