"""Shared test setup: headless rendering, the `hardware` marker skipped unless --hardware is given, and
Hypothesis's profiles.

Property tests run derandomized by default (the same examples every run), so that a landing run on a clean
clone is red only for a change, never for a draw; `HYPOTHESIS_PROFILE=explore pytest` searches afresh
(new examples each run, more of them), which is how new falsifying examples are found.
"""

import os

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
