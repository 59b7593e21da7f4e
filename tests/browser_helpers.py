"""What the browser tests share: Debian's chromium launched as the latency script launches it
(``scripts/measure_dashboard.py``: ``--chromium``/``$COP_STUDIO_CHROMIUM``, else
``/usr/bin/chromium``; never ``playwright install``), a polling wait, and a screenshot of the page
of a failing test in ``test-artifacts/``."""

from __future__ import annotations

import contextlib
import importlib.util
import re
import tempfile
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ARTIFACTS = REPO / "test-artifacts"


def _load_measure_script():
    spec = importlib.util.spec_from_file_location("measure_dashboard", REPO / "scripts" / "measure_dashboard.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


measure_dashboard = _load_measure_script()
CHROMIUM = Path(measure_dashboard.chromium_path())
CHROMIUM_ARGS = measure_dashboard.CHROMIUM_ARGS

needs_chromium = pytest.mark.skipif(
    not CHROMIUM.exists(), reason=f"needs Debian's chromium at {CHROMIUM} (apt install chromium)"
)
BROWSER_MARKS = [pytest.mark.browser, needs_chromium]
"""``pytestmark`` of a module whose every test drives the browser."""


def wait_for(predicate, timeout: float = 30.0, what: str = "condition", poll_s: float = 0.02) -> None:
    """Poll ``predicate()`` every ``poll_s`` until it is true; fail the test after ``timeout`` s
    (the job and sweep tests use it too)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@contextlib.contextmanager
def chromium_context(extra_args=(), **options):
    """A headless Chromium context (a fresh profile), closed on exit; ``options``: Playwright's."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        context = measure_dashboard.launch_browser(
            pw, tempfile.mkdtemp(prefix="cop-chromium-"), str(CHROMIUM), extra_args=extra_args, **options
        )
        try:
            yield context
        finally:
            context.close()


def open_dashboard(context, url: str, timeout_ms: float = 90_000, viewport=None):
    """A new page of ``context`` at ``url``, once the dashboard replaced "Connecting..."."""
    page = context.new_page()
    if viewport:
        page.set_viewport_size(viewport)
    page.goto(url)
    page.wait_for_function("() => !document.body.innerText.includes('Connecting...')", timeout=timeout_ms)
    return page


@contextlib.contextmanager
def screenshot_on_failure(request, page):
    """Save ``page`` as ``test-artifacts/<test>.png`` if the test failed inside this block."""
    failed_before = request.session.testsfailed
    yield
    if request.session.testsfailed > failed_before:
        ARTIFACTS.mkdir(exist_ok=True)
        name = re.sub(r"[^A-Za-z0-9_.-]+", "_", request.node.name)
        try:
            page.screenshot(path=str(ARTIFACTS / f"{name}.png"), full_page=True)
        except Exception:  # noqa: BLE001 - a screenshot must not hide the failure
            pass
