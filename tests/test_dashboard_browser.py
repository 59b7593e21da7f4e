"""The dashboard in a real headless Chromium (Playwright, Debian's /usr/bin/chromium; VISER-NOTES).

One server (demo preset, a fresh store, planned once for the module) and one browser serve every
test; each test opens its own page. A failing test leaves a screenshot in ``test-artifacts/``.
"""

from __future__ import annotations

import os
import re
import signal
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from cop_app.app.measure import CHROMIUM_ARGS

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(
        not CHROMIUM.exists(), reason="needs Debian's chromium at /usr/bin/chromium (apt install chromium)"
    ),
]


def wait_for(predicate, timeout: float = 30.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


# ------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def app(tmp_path_factory):
    from cop_app.app.server import build_app

    app = build_app("demo", port=0, workers=2, store=str(tmp_path_factory.mktemp("dash") / "store.sqlite"))
    app.studio.set_auto_compute(False)
    app.studio.request_plan()
    assert app.studio.jobs.wait_idle(600), "the demo plan did not finish"
    assert app.studio.state.plan is not None, app.studio.state.error
    yield app
    app.stop()


@pytest.fixture(scope="module")
def browser_context():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            tempfile.mkdtemp(prefix="cop-chromium-"),
            executable_path=str(CHROMIUM),
            args=CHROMIUM_ARGS,
            headless=True,
            viewport={"width": 1600, "height": 1000},
            accept_downloads=True,
        )
        yield context
        context.close()


def open_page(context, app):
    page = context.new_page()
    page.set_default_timeout(30_000)
    page.goto(app.url)
    page.wait_for_function("() => !document.body.innerText.includes('Connecting...')", timeout=60_000)
    return page


@pytest.fixture
def page(request, browser_context, app):
    page = open_page(browser_context, app)
    failed_before = request.session.testsfailed
    yield page
    if request.session.testsfailed > failed_before:  # the call phase failed: keep what the page showed
        ARTIFACTS.mkdir(exist_ok=True)
        name = re.sub(r"[^A-Za-z0-9_.-]+", "_", request.node.name)
        try:
            page.screenshot(path=str(ARTIFACTS / f"{name}.png"), full_page=True)
        except Exception:  # noqa: BLE001 - a screenshot must not hide the failure
            pass
    page.close()


def tab(page, name: str) -> None:
    page.get_by_role("tab", name=name, exact=True).first.click()


def set_slider(page, label: str, value: float) -> None:
    """Type a value into the number box beside a viser slider (fill + Enter)."""
    slider_id = page.locator("label", has_text=label).first.get_attribute("for")
    box = page.locator(f"[id='{slider_id}']").locator("xpath=..").locator("input.mantine-NumberInput-input")
    box.fill(f"{value:g}")
    box.press("Enter")


def slider_value(page, label: str) -> float:
    slider_id = page.locator("label", has_text=label).first.get_attribute("for")
    return float(page.locator(f"[id='{slider_id}'] [role=slider]").get_attribute("aria-valuenow"))


def choose(page, combobox: str, option: str) -> None:
    page.get_by_role("combobox", name=combobox).click()
    page.get_by_role("option", name=option, exact=True).click()


def body_text(page) -> str:
    return page.evaluate("() => document.body.innerText")


def latest_point(app) -> str:
    with app.studio.state.lock:
        return list(app.studio.state.points)[-1]


# ---------------------------------------------------------------------------------------- tests
def test_page_loads_and_draws_the_scene(page, app):
    assert page.locator("canvas").count() >= 1
    assert "Connecting..." not in body_text(page)
    tab(page, "Pareto")
    page.get_by_text("Θ-optimal").first.wait_for()  # the computed-points table
    assert set(app.scene.curves) >= {"init", "pi", "theta", "e2log", "sis", "cop"}
    assert app.scene.selected == "cop" and app.scene.quad.visible  # flying the selection, drawn by λ_min colour
    assert app.scene.curves["sis"].visible and not app.scene.curves["pi"].visible  # default comparison set


def test_weight_slider_and_compute_adds_a_point_and_its_curve(page, app):
    tab(page, "Pareto")
    before = set(app.studio.state.points)
    set_slider(page, "w_Π", 0.6)
    wait_for(lambda: abs(app.studio.state.weights[0] - 0.6) < 1e-9, 10, "the weight to reach the server")
    w = app.studio.state.weights
    assert w[1] == pytest.approx(0.2) and w[2] == pytest.approx(0.2)  # rescaled onto the simplex
    wait_for(lambda: abs(slider_value(page, "w_Θ") - 0.2) < 1e-9, 10, "the other sliders to follow")
    page.get_by_role("button", name="Compute point", exact=True).click()
    wait_for(lambda: set(app.studio.state.points) - before, 60, "a new point")
    name = latest_point(app)
    label = name.replace("point-", "Point ")
    page.get_by_role("cell", name=label).first.wait_for()  # in the points table
    wait_for(lambda: app.scene.selected == name and name in app.scene.curves, 10, "its curve")
    assert app.studio.state.points[name].weights == pytest.approx((0.6, 0.2, 0.2))


def test_selecting_a_point_updates_the_box_plots(page, app):
    name = latest_point(app)
    label = name.replace("point-", "Point ")
    choose(page, "Trajectory", "SIS")
    wait_for(lambda: app.studio.state.selected == "sis", 10, "SIS selected")
    choose(page, "Trajectory", label)
    wait_for(lambda: app.scene.selected == name, 10, "the point drawn as selected")
    tracking = app.panels["plots"].handles["tracking"]
    estimation = app.panels["plots"].handles["estimation"]
    wait_for(lambda: label in {t.name for t in tracking.figure.data}, 60, "the point in the tracking box plot")
    wait_for(lambda: label in {t.name for t in estimation.figure.data}, 10, "the point in the estimation box plot")
    tab(page, "Tracking")
    page.get_by_text(re.compile(rf"Shown: .*{label}")).first.wait_for()
    page.locator(".js-plotly-plot:visible").filter(has_text=label).first.wait_for()  # rendered in the browser


def test_csv_download_is_a_valid_trajectory(page, app):
    from cop_app.export import read_polynomial_csv, read_sampled_csv

    tab(page, "Export")
    with page.expect_download(timeout=30_000) as info:
        page.get_by_role("button", name="Download", exact=True).click()
    download = info.value
    assert download.suggested_filename.endswith(".csv")
    data = read_sampled_csv(Path(download.path()).read_text())
    problem = app.studio.state.problem
    assert data["t_s"][0] == 0.0 and data["t_s"][-1] == pytest.approx(problem.trajectory.duration_s)
    r = np.column_stack([data["x_m"], data["y_m"], data["z_m"]])
    np.testing.assert_allclose(r[0], problem.trajectory.start[:3], atol=1e-9)
    assert np.linalg.norm(r[-1] - app.studio.state.target[:3]) < 0.05
    assert data["meta"]["problem_key"] == app.studio.state.problem_key

    choose(page, "Format", "Polynomial CSV (Crazyswarm)")
    with page.expect_download(timeout=30_000) as info:
        page.get_by_role("button", name="Download", exact=True).click()
    pieces = read_polynomial_csv(Path(info.value.path()).read_text())
    assert len(pieces) == problem.trajectory.pieces
    assert sum(d for d, _ in pieces) == pytest.approx(problem.trajectory.duration_s)


def test_a_second_tab_sees_the_same_points(page, app, browser_context):
    tab(page, "Pareto")
    labels = [n.replace("point-", "Point ") for n in app.studio.state.points]
    assert labels
    other = open_page(browser_context, app)
    try:
        tab(other, "Pareto")
        for label in labels:
            other.get_by_role("cell", name=label).first.wait_for()
        assert (
            other.get_by_role("combobox", name="Trajectory").input_value()
            == page.get_by_role("combobox", name="Trajectory").input_value()
        )
    finally:
        other.close()


def test_a_burst_of_slider_moves_starts_one_computation(page, app):
    # Pause the flying quadrotor first: software WebGL renders only a few frames a second while it
    # plays, which slows every browser event down.
    tab(page, "View")
    page.get_by_role("button", name="Pause", exact=True).click()
    wait_for(lambda: not app.scene.playing, 10, "the animation to pause")
    app.studio.set_auto_compute(True)
    updates = []
    original = app.studio.set_weight

    def counting(index, value):
        updates.append(value)
        return original(index, value)

    app.studio.set_weight = counting
    try:
        tab(page, "Pareto")
        assert app.studio.jobs.wait_idle(60)
        starts = app.studio.jobs.starts["point"]
        slider_id = page.locator("label", has_text="w_E2LOG").first.get_attribute("for")
        thumb = page.locator(f"[id='{slider_id}'] [role=slider]").bounding_box()
        track = page.locator(f"[id='{slider_id}']").bounding_box()
        y = thumb["y"] + thumb["height"] / 2
        page.mouse.move(thumb["x"] + thumb["width"] / 2, y)
        page.mouse.down()
        page.mouse.move(track["x"] + 0.9 * track["width"], y, steps=40)  # a 40-step drag
        page.mouse.up()
        wait_for(lambda: app.studio.state.weights[2] > 0.8, 10, "the drag to reach the server")
        time.sleep(1.5)  # past the debounce
        assert app.studio.jobs.wait_idle(60)
        assert len(updates) >= 5  # the server saw a burst ...
        assert app.studio.jobs.starts["point"] - starts == 1  # ... and computed one point
    finally:
        app.studio.set_weight = original
        app.studio.set_auto_compute(False)


def test_a_killed_worker_shows_an_error_and_the_next_request_succeeds(page, app):
    tab(page, "Pareto")
    assert app.studio.jobs.wait_idle(60)
    before = set(app.studio.state.points)
    set_slider(page, "w_Θ", 0.5)
    wait_for(lambda: abs(app.studio.state.weights[1] - 0.5) < 1e-9, 10, "the weight")
    page.get_by_role("button", name="Compute point", exact=True).click()
    wait_for(lambda: app.studio.state.progress.get("point") is not None, 30, "the point to run")
    os.kill(app.studio.jobs.worker_pids()[0], signal.SIGKILL)
    page.get_by_text("worker process died").first.wait_for()  # status line (and a notification)
    assert not set(app.studio.state.points) - before
    page.get_by_role("button", name="Compute point", exact=True).click()
    wait_for(lambda: set(app.studio.state.points) - before, 60, "the next point")
    label = latest_point(app).replace("point-", "Point ")
    page.get_by_role("cell", name=label).first.wait_for()
    status = app.panels["status"].handles["status"]
    wait_for(lambda: "died" not in status.content, 10, "the status line to clear the error")
