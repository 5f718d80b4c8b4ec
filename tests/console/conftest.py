"""Headless Chromium for the console tests: Debian's /usr/bin/chromium driven by Playwright.

The browser comes from `executable_path` (never `playwright install`), with software WebGL, a 1280×800
viewport and a fresh profile (user-data-dir) for the session. Where Chromium or Playwright is missing the
tests skip and say why; `.ci/run` installs Chromium and sets DUALTWIN_REQUIRE_BROWSER=1, under which a
missing browser fails the tests instead, so that CI runs them rather than skips them.
"""

import os
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).parents[2] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))  # _browser.py and _console_listener.py: shared with the benchmarks

from _browser import chromium_context, chromium_missing  # noqa: E402


@pytest.fixture(scope="session")
def browser_context(tmp_path_factory):
    """One headless Chromium for the session (a fresh profile); skips, or fails in CI, without one."""
    why = chromium_missing()
    if why is not None:
        if os.environ.get("DUALTWIN_REQUIRE_BROWSER"):
            pytest.fail(f"DUALTWIN_REQUIRE_BROWSER is set but {why}")
        pytest.skip(why)
    with chromium_context(tmp_path_factory.mktemp("chromium-profile")) as context:
        yield context


@pytest.fixture
def page(browser_context):
    """A new page (tab) in the session's browser, closed after the test."""
    page = browser_context.new_page()
    yield page
    page.close()
