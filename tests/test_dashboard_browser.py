"""The dashboard in a real headless Chromium (Playwright, Debian's /usr/bin/chromium; VISER-NOTES).

One server (demo preset, a fresh store, planned once for the module) and one browser serve every
test; each test opens its own page. A failing test leaves a screenshot in ``test-artifacts/``.
Timeouts are generous and the quadrotor is paused where a test clicks: the suite passes with both
cores busy (software WebGL then draws a frame or two a second).
"""

from __future__ import annotations

import os
import re
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from browser_helpers import ARTIFACTS, BROWSER_MARKS, chromium_context, open_dashboard, screenshot_on_failure, wait_for
from PIL import Image

from cop_app.app.scene_camera import fit_camera

pytestmark = BROWSER_MARKS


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
    with chromium_context(viewport={"width": 1600, "height": 1000}, accept_downloads=True) as context:
        yield context


def open_page(context, app, viewport=None):
    page = open_dashboard(context, app.url, viewport=viewport)
    page.set_default_timeout(60_000)
    return page


def new_client(app, before: set, width: int, timeout: float = 30.0):
    """The viser client of a page ``width`` px wide opened after ``before`` (client ids) was taken."""

    def found():
        new = [c for i, c in app.server.get_clients().items() if i not in before]
        return next((c for c in new if int(c.camera.image_width) == width), None)

    wait_for(lambda: found() is not None, timeout, "the page's websocket client")
    return found()


def quat_matrix(wxyz) -> np.ndarray:
    w, x, y, z = np.asarray(wxyz, float) / np.linalg.norm(wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def project(camera, point, width: float, height: float) -> tuple[float, float]:
    """Pixel (u, v) in the canvas of a world point, by the pinhole model of the client's camera
    (viser reports it in OpenCV convention: camera z forward, y down; fov vertical)."""
    pc = quat_matrix(camera.wxyz).T @ (np.asarray(point, float) - np.asarray(camera.position, float))
    assert pc[2] > 0, "the point is behind the camera"
    focal = (height / 2) / np.tan(camera.fov / 2)
    return width / 2 + focal * pc[0] / pc[2], height / 2 + focal * pc[1] / pc[2]


def pause(page, app) -> None:
    """Pause the flying quadrotor (software WebGL renders a few frames a second while it plays)."""
    app.scene.animation.playing = False
    app.panels["animation"].handles["play"].label = "Play"


@pytest.fixture
def page(request, browser_context, app):
    page = open_page(browser_context, app)
    with screenshot_on_failure(request, page):
        yield page
    page.close()


def tab(page, name: str) -> None:
    """Open a tab. A JavaScript click: on busy cores a rendering page made Playwright's actionability
    checks wait for 30 s and more (a timed-out second-tab test), the click itself is instant."""
    control = page.locator("button[role=tab]").filter(has_text=re.compile(f"^{re.escape(name)}$"))
    if control.count():  # a tab of the control panel (Mantine)
        control.first.evaluate("(e) => e.click()")
    else:  # a tab of the plots window (viser's dock)
        page.locator(f"[role=tab][title='{name}']").first.click(timeout=90_000)


def js_click(page, button: str) -> None:
    """Click a button by its text, in JavaScript (see :func:`tab`)."""
    element = page.get_by_role("button", name=button, exact=True).first
    element.wait_for(state="attached", timeout=90_000)
    element.evaluate("(e) => e.click()")


def set_slider(page, label: str, value: float) -> None:
    """Type a value into the number box beside a viser slider (fill + Enter)."""
    slider_id = page.locator("label", has_text=label).first.get_attribute("for")
    box = page.locator(f"[id='{slider_id}']").locator("xpath=..").locator("input.mantine-NumberInput-input")
    box.fill(f"{value:g}")
    box.press("Enter")


def text_box(page, label: str):
    """The input of a viser text field (its label's ``for`` names no element: take the nearest input)."""
    return page.locator("label", has_text=label).first.locator("xpath=ancestor::*[.//input][1]//input").first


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
    pause(page, app)
    assert page.locator("canvas").count() >= 1
    assert "Connecting..." not in body_text(page)
    tab(page, "Pareto")
    page.locator(".cop-points td", has_text="Θ-optimal").first.wait_for()  # the computed-points table
    assert set(app.scene.curves) >= {"init", "e2log", "sis"}  # the default comparison set, drawn
    flying = app.scene.animation.quad.visible  # flying the selection, drawn by λ_min colour
    assert app.scene.selected == "cop" and flying
    assert app.scene.curves["sis"].visible and "pi" not in app.scene.curves  # hidden ones: no scene node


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
    wait_for(lambda: app.scene.selected == name, 10, "its curve (the λ_min overlay of the selection)")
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
    from cop_app.io.export import read_polynomial_csv, read_sampled_csv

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
    pause(page, app)
    tab(page, "Pareto")
    labels = [n.replace("point-", "Point ") for n in app.studio.state.points]
    assert labels
    t0 = time.monotonic()
    other = open_page(browser_context, app)
    try:
        tab(other, "Pareto")
        for label in labels:
            other.get_by_role("cell", name=label).first.wait_for(timeout=60_000)
        seconds = time.monotonic() - t0
        assert (
            other.get_by_role("combobox", name="Trajectory").input_value()
            == page.get_by_role("combobox", name="Trajectory").input_value()
        )
        assert seconds < 30, f"the second tab listed the points after {seconds:.1f} s"
    finally:
        other.close()


def test_a_15_step_drag_with_auto_compute_starts_one_computation(page, app):
    pause(page, app)
    app.studio.set_auto_compute(True)
    updates = []
    original = app.studio.set_weight

    def counting(index, value):
        updates.append(value)
        return original(index, value)

    app.studio.set_weight = counting
    try:
        tab(page, "Pareto")
        assert app.studio.jobs.wait_idle(120)
        starts = app.studio.jobs.starts["point"]
        slider_id = page.locator("label", has_text="w_E2LOG").first.get_attribute("for")
        thumb = page.locator(f"[id='{slider_id}'] [role=slider]").bounding_box()
        track = page.locator(f"[id='{slider_id}']").bounding_box()
        y = thumb["y"] + thumb["height"] / 2
        page.mouse.move(thumb["x"] + thumb["width"] / 2, y)
        page.mouse.down()
        page.mouse.move(track["x"] + 0.9 * track["width"], y, steps=15)  # a 15-step drag
        page.mouse.up()
        wait_for(lambda: app.studio.state.weights[2] > 0.8, 30, "the drag to reach the server")
        time.sleep(2.5)  # past the debounce
        assert app.studio.jobs.wait_idle(120)
        assert len(updates) >= 5  # the server saw a burst ...
        assert app.studio.jobs.starts["point"] - starts == 1  # ... and computed one point
    finally:
        app.studio.set_weight = original
        app.studio.set_auto_compute(False)


def _sphere_pixels(app, client, canvas) -> dict[str, tuple[float, float]]:
    names = [n for n in app.scene.pareto.handles if not n.startswith("_")]
    return {
        n: project(client.camera, app.scene.pareto.handles[n].position, canvas["width"], canvas["height"])
        for n in names
    }


def _patch_distance(page, canvas, uv, colour, path) -> float:
    """Smallest RGB distance to ``colour`` among the pixels within 8 px of canvas pixel ``uv``."""
    page.screenshot(
        path=str(path), clip={"x": canvas["x"] + uv[0] - 8, "y": canvas["y"] + uv[1] - 8, "width": 16, "height": 16}
    )
    patch = np.asarray(Image.open(path).convert("RGB"), float).reshape(-1, 3)
    return float(np.linalg.norm(patch - np.asarray(colour, float), axis=1).min())


def test_the_inset_draws_coloured_points_and_a_click_selects_one(app, browser_context):
    """At 1280×800 and 1920×1080: every sphere of the 3-D Pareto inset is inside the view, is drawn in
    its colour where the client's own camera projects it, and a click there selects its point."""
    ARTIFACTS.mkdir(exist_ok=True)
    for viewport in ({"width": 1280, "height": 800}, {"width": 1920, "height": 1080}):
        app.studio.select("init")  # INIT is not in the inset: no sphere is enlarged as the selection
        before = set(app.server.get_clients())
        inset_page = open_page(browser_context, app, viewport)
        try:
            pause(inset_page, app)
            client = new_client(app, before, viewport["width"])
            tab(inset_page, "View")
            js_click(inset_page, "Fit all in view")  # for this tab's own size
            cam = client.camera
            position, _ = fit_camera(
                *app.scene.view_bounds(), cam.fov, app.scene.canvas_aspect(cam.image_width, cam.image_height)
            )
            # the tab reports its camera once it moved there (within the orbit controls' damping)
            try:
                wait_for(lambda c=cam, p=position: np.allclose(c.position, p, atol=0.1), 30, "the fitted camera")
            except AssertionError as exc:
                raise AssertionError(f"{viewport}: camera at {cam.position}, fitted {position}") from exc
            canvas = inset_page.locator("canvas").last.bounding_box()
            names = [n for n in app.scene.pareto.handles if not n.startswith("_")]
            assert len(names) >= 5
            selected = app.studio.state.selected
            shot = ARTIFACTS / f"inset-patch-{viewport['width']}.png"
            found: dict = {}

            def drawn(
                names=names, selected=selected, canvas=canvas, client=client, shot=shot, found=found, pg=inset_page
            ):
                # the scene fades in and the camera settles: project with the camera the client reports now
                pixels = _sphere_pixels(app, client, canvas)
                if not all(
                    10 < u < canvas["width"] - 10 and 10 < v < canvas["height"] - 10 for u, v in pixels.values()
                ):
                    found["why"] = f"spheres outside the view {canvas}: {pixels}"
                    return False
                clearance = {
                    n: min(np.hypot(*np.subtract(pixels[n], pixels[m])) for m in names if m != n)
                    for n in names
                    if n != selected
                }
                name = max(clearance, key=clearance.get)
                colour = [int(c) for c in app.scene.pareto.handles[name].color]
                distance = _patch_distance(pg, canvas, pixels[name], colour, shot)
                found.update(name=name, uv=pixels[name], why=f"{name}: closest pixel {distance:.0f} from {colour}")
                return distance < 90

            try:
                wait_for(drawn, 45, "the inset's spheres drawn in their colours")
            except AssertionError as exc:
                inset_page.screenshot(path=str(ARTIFACTS / f"inset-{viewport['width']}.png"))
                raise AssertionError(f"{viewport}: {found.get('why')}") from exc
            u, v = found["uv"]
            name = found["name"]
            inset_page.mouse.move(canvas["x"] + u, canvas["y"] + v)
            inset_page.mouse.click(canvas["x"] + u, canvas["y"] + v)
            try:
                wait_for(lambda name=name: app.studio.state.selected == name, 30, f"a click to select {name}")
            except AssertionError:
                inset_page.screenshot(path=str(ARTIFACTS / f"inset-click-{viewport['width']}.png"))
                raise
        finally:
            inset_page.close()


PARETO_TRACES_JS = (
    "() => { const d = [...document.querySelectorAll('.js-plotly-plot')].find(e => e.layout && "
    "e.layout.meta === 'cop-pareto'); return d ? d.data.filter(t => t.type === 'scatter').length : -1; }"
)


def test_a_preset_switch_clears_the_scatter(page, app):
    pause(page, app)
    tab(page, "Plan")
    assert app.studio.state.plan is not None
    other = next(p for p in ("aggressive", "paper") if p != app.studio.state.preset_name)
    page.wait_for_function(f"() => ({PARETO_TRACES_JS})() > 3", timeout=60_000)
    try:
        choose(page, "Preset", other)
        wait_for(lambda: app.studio.state.preset_name == other, 30, "the preset switch")
        page.wait_for_function(f"() => ({PARETO_TRACES_JS})() === 0", timeout=60_000)
        page.get_by_text("No points for this problem yet").first.wait_for()
        assert not [n for n in app.scene.pareto.handles if not n.startswith("_")]  # the 3-D inset is cleared too
    finally:
        choose(page, "Preset", "demo")
        wait_for(lambda: app.studio.state.preset_name == "demo" and app.studio.state.plan is not None, 60, "demo back")
    page.wait_for_function(f"() => ({PARETO_TRACES_JS})() > 3", timeout=60_000)


def test_a_bad_target_field_shows_an_error_and_apply_does_nothing(page, app):
    pause(page, app)
    tab(page, "Plan")
    key = app.studio.state.problem_key
    calls = []
    original = app.studio.set_target
    app.studio.set_target = lambda target: calls.append(target) or original(target)
    box = text_box(page, "Target x [m]")
    try:
        for text, error in (("abc", "'abc' is not a number"), ("-", "'-' is not a number"), ("", "empty")):
            box.fill(text)
            page.get_by_text(re.compile("Invalid target: target x: " + re.escape(error))).first.wait_for()
            apply = page.get_by_role("button", name="Apply target", exact=True)
            wait_for(apply.is_disabled, 30, "Apply to be disabled")
            apply.click(force=True)  # a click on the disabled button
            time.sleep(0.5)
            assert app.studio.state.problem_key == key and not calls
        box.fill("1.5")
        wait_for(lambda: app.studio.state.target_error == "", 30, "the error to clear")
        wait_for(lambda: not page.get_by_role("button", name="Apply target", exact=True).is_disabled(), 30, "Apply")
    finally:
        app.studio.set_target = original
        box.fill("1.5")
    assert app.studio.state.problem_key == key


def test_space_plays_and_pauses(page, app):
    app.scene.animation.playing = True
    app.panels["animation"].handles["play"].label = "Pause"
    page.wait_for_function("() => document.title === 'COP Studio'")  # the page script is installed
    page.evaluate("() => document.activeElement && document.activeElement.blur()")  # not typing in a field
    page.keyboard.press("Space")
    wait_for(lambda: not app.scene.animation.playing, 30, "space to pause")
    page.keyboard.press("Space")
    wait_for(lambda: app.scene.animation.playing, 30, "space to play")
    pause(page, app)


def test_figure_svg_png_and_points_csv_downloads(page, app):
    import csv
    import io

    pause(page, app)
    tab(page, "Pareto front")
    with page.expect_download(timeout=60_000) as info:
        page.get_by_role("button", name="Save SVG", exact=True).first.click()
    assert info.value.suggested_filename == "cop-pareto.svg"
    svg = Path(info.value.path()).read_text()
    assert svg.lstrip().startswith("<svg") and "F_Π" in svg
    with page.expect_download(timeout=60_000) as info:
        page.get_by_role("button", name="Save PNG", exact=True).first.click()
    assert Path(info.value.path()).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    tab(page, "Pareto")
    with page.expect_download(timeout=60_000) as info:
        page.get_by_role("button", name="Download points CSV", exact=True).click()
    rows = list(csv.DictReader(io.StringIO(Path(info.value.path()).read_text())))
    assert [r["name"] for r in rows] == app.studio.state.names()


def test_deleting_the_selected_point_removes_its_row(page, app):
    pause(page, app)
    assert app.studio.request_point((0.45, 0.1, 0.45), 1e-3)
    assert app.studio.jobs.wait_idle(120)
    name = latest_point(app)
    label = name.replace("point-", "Point ")
    tab(page, "Pareto")
    page.get_by_role("cell", name=label).first.wait_for()
    choose(page, "Trajectory", label)
    wait_for(lambda: app.studio.state.selected == name, 30, "the point selected")
    page.get_by_role("button", name="Delete selected point", exact=True).click()
    wait_for(lambda: name not in app.studio.state.points, 30, "the deletion")
    page.get_by_role("cell", name=label).first.wait_for(state="detached")
    with app.studio.state.lock:
        key = app.studio.state.problem_key
    assert all(p["id"] != int(name.split("-")[1]) for p in app.studio.store.list_points(key))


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
