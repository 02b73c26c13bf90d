"""A real headless Chromium for the ground station's page tests (Selenium + chromedriver).

Debian's ``chromium`` and ``chromium-driver`` (``.ci/run`` installs them); nothing is
downloaded. ``browser_or_skip()`` skips the test with the reason when either is missing.
"""

from __future__ import annotations

import os
import shutil
import tempfile

import pytest

CHROMIUM_CANDIDATES = ("chromium", "chromium-browser")
DRIVER_CANDIDATES = ("chromedriver", "chromium-driver")
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run",
         "--disable-dev-shm-usage", "--window-size=1500,950")


def _which(names, env):
    if os.environ.get(env):
        return os.environ[env]
    for n in names:
        p = shutil.which(n)
        if p:
            return p
    return None


def browser_or_skip():
    """A selenium Chrome WebDriver on Debian's Chromium, or pytest.skip with the reason."""
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        pytest.skip("selenium is not installed (pip install -e '.[test]')")
    chromium = _which(CHROMIUM_CANDIDATES, "FLOCKCTL_CHROMIUM")
    driver = _which(DRIVER_CANDIDATES, "FLOCKCTL_CHROMEDRIVER")
    if chromium is None or driver is None:
        pytest.skip("no Chromium / chromedriver on PATH (Debian: apt-get install chromium chromium-driver)")
    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    profile = tempfile.mkdtemp(prefix="flockctl-chromium-")
    for f in FLAGS:
        opts.add_argument(f)
    opts.add_argument(f"--user-data-dir={profile}")
    try:
        drv = webdriver.Chrome(service=Service(executable_path=driver), options=opts)
    except Exception as exc:  # noqa: BLE001 - a broken browser install is a skip, with why
        shutil.rmtree(profile, ignore_errors=True)
        pytest.skip(f"Chromium did not start: {exc}")
    drv.set_page_load_timeout(30)
    drv._flockctl_profile = profile  # type: ignore[attr-defined]
    return drv


def close(drv) -> None:
    try:
        drv.quit()
    finally:
        shutil.rmtree(getattr(drv, "_flockctl_profile", ""), ignore_errors=True)


def run_page_test(drv, main) -> None:
    """Run the coroutine function ``main`` (the test's swarm and clicks), then close ``drv``
    whatever happened."""
    import asyncio

    try:
        asyncio.run(main())
    finally:
        close(drv)


def wait_for(drv, predicate_js: str, timeout_s: float, what: str, poll_s: float = 0.1):
    """Poll a JavaScript expression in the page until truthy; returns its value or fails."""
    import time

    end = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < end:
        last = drv.execute_script("return (" + predicate_js + ");")
        if last:
            return last
        time.sleep(poll_s)
    raise AssertionError(f"page: timed out after {timeout_s} s waiting for {what} (last {last!r})")
