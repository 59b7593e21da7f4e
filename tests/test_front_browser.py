"""The live front in a real headless Chromium (Playwright, Debian's /usr/bin/chromium; VISER-NOTES).

One server (demo preset, a fresh store, nothing planned) for the module: Plan is the only click
before the scatter fills with the sweep's points; a weight-slider drag shows the nearest computed
point at once; the front CSV downloads. A failing test leaves a screenshot in ``test-artifacts/``.
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np
import pytest
from browser_helpers import BROWSER_MARKS, chromium_context, open_dashboard, screenshot_on_failure, wait_for

from cop_app.app.controller import AUTO_DEBOUNCE_S
from cop_app.planning import front

pytestmark = BROWSER_MARKS

PLOTTED_POINTS_JS = """() => Math.max(0, ...Array.from(document.querySelectorAll('.js-plotly-plot'))
    .map(gd => (gd._fullData || []).filter(t => t.name === 'points (id)').reduce((n, t) => n + (t.x || []).length, 0)))"""
"""The most user points (the Pareto scatter's one "points (id)" trace) that one plotly figure draws
(``_fullData``: plotly's decoded arrays; ``data`` keeps the figure's base64-encoded ones)."""


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    from cop_app.app.server import build_app

    app = build_app("demo", port=0, workers=2, store=str(tmp_path_factory.mktemp("front-dash") / "store.sqlite"))
    app.studio.set_auto_compute(False)
    yield app
    app.stop()


@pytest.fixture(scope="module")
def page(app, request):
    with chromium_context(viewport={"width": 1600, "height": 1000}, accept_downloads=True) as context:
        page = open_dashboard(context, app.url, timeout_ms=60_000)
        page.set_default_timeout(30_000)
        yield page


@pytest.fixture(autouse=True)
def _screenshot_on_failure(request, page):
    with screenshot_on_failure(request, page):
        yield


def tab(page, name: str) -> None:
    page.get_by_role("tab", name=name, exact=True).first.click()


def test_after_plan_the_scatter_fills_with_the_sweeps_points_without_any_click(page, app):
    tab(page, "Plan")
    page.get_by_role("button", name="Plan", exact=True).click()  # the only click
    wait_for(lambda: app.studio.state.plan is not None, 600, "the demo plan")
    wait_for(lambda: app.studio.jobs.last_sweep is not None, 30, "the sweep to start")
    # the scatter in the browser grows while the sweep runs, not only at its end
    seen = set()
    deadline = time.monotonic() + 300
    while app.studio.jobs.is_busy("sweep") and time.monotonic() < deadline:
        seen.add(page.evaluate(PLOTTED_POINTS_JS))
        time.sleep(0.2)
    assert app.studio.jobs.wait_idle(300)
    status = app.studio.jobs.sweep_status()
    assert status.state == "done" and len(status.delivered) == 15
    n_swept = len([p for p in app.studio.front.points() if p.origin == "sweep"])
    assert n_swept == 14
    page.wait_for_function(f"() => ({PLOTTED_POINTS_JS})() >= {n_swept}", timeout=30_000)
    assert {n for n in seen if 0 < n < n_swept}, seen  # streamed in while the sweep ran
    tab(page, "Pareto")
    page.get_by_text(re.compile(r"Sweep \(done\): 15 / 15")).first.wait_for()
    page.get_by_text(re.compile(r"Hypervolume \d\.\d{4}")).first.wait_for()
    tab(page, "Front")
    page.locator(".js-plotly-plot:visible").filter(has_text="F_E2LOG").first.wait_for()  # parallel coordinates


def test_a_slider_drag_shows_a_computed_point_immediately(page, app):
    assert app.studio.state.plan is not None and app.studio.jobs.wait_idle(300)
    tab(page, "View")
    pause = page.get_by_role("button", name="Pause", exact=True)
    if pause.count():
        pause.first.click()  # software WebGL slows every browser event down while the quadrotor flies
    app.studio.set_auto_compute(True)
    seen: list[tuple[float, str | None]] = []
    original = app.studio.set_weight

    def timed(index, value):
        t0 = time.perf_counter()
        out = original(index, value)
        seen.append((time.perf_counter() - t0, t0))
        return out

    app.studio.set_weight = timed
    try:
        tab(page, "Pareto")
        before = set(app.studio.state.points)
        slider_id = page.locator("label", has_text="w_Π").first.get_attribute("for")
        thumb = page.locator(f"[id='{slider_id}'] [role=slider]").bounding_box()
        track = page.locator(f"[id='{slider_id}']").bounding_box()
        y = thumb["y"] + thumb["height"] / 2
        page.mouse.move(thumb["x"] + thumb["width"] / 2, y)
        page.mouse.down()
        page.mouse.move(track["x"] + 0.62 * track["width"], y, steps=15)
        t_release = time.perf_counter()
        page.mouse.up()
        # the nearest computed point, marked as such with its own w, shows before the exact one exists
        page.get_by_text("nearest computed point").first.wait_for(timeout=10_000)
        shown_after_s = time.perf_counter() - t_release
        assert seen and not (set(app.studio.state.points) - before)
        assert max(s for s, _ in seen) < 0.2, seen  # server: the lookup and selection per update
        name = app.studio.front.nearest["name"]
        label = "Point " + name.split("-")[1] if name.startswith("point-") else None
        if label:  # the dropdown follows in the same redraw; its message may land just after the text
            combo = page.get_by_role("combobox", name="Trajectory")
            wait_for(lambda: label in combo.input_value(), 10, f"the Trajectory dropdown to show {label}")
        # then the exact point, computed once the slider rests, replaces it (latest wins: one
        # computation per pause longer than the debounce in the stream of slider updates)
        wait_for(lambda: set(app.studio.state.points) - before, 120, "the exact point")
        assert app.studio.jobs.wait_idle(120)
        new = sorted(set(app.studio.state.points) - before, key=lambda n: int(n.split("-")[1]))
        starts = [t for _, t in seen]
        pauses = sum(b - a > AUTO_DEBOUNCE_S for a, b in zip(starts, starts[1:], strict=False))
        assert 1 <= len(new) <= 1 + pauses, (len(new), np.diff(starts))
        final = app.studio.state.points[new[-1]]
        assert app.studio.state.selected == new[-1]
        np.testing.assert_allclose(final.weights, app.studio.state.weights)
        page.get_by_text("nearest computed point").first.wait_for(state="detached", timeout=15_000)
        print(
            f"nearest point visible {shown_after_s:.2f} s after the mouse was released; "
            f"{len(seen)} slider updates, set_weight max {1e3 * max(d for d, _ in seen):.1f} ms"
        )
    finally:
        app.studio.set_weight = original
        app.studio.set_auto_compute(False)


def test_front_csv_download(page, app):
    tab(page, "Pareto")
    with page.expect_download(timeout=30_000) as info:
        page.get_by_role("button", name="Download front CSV", exact=True).click()
    table = front.read_front_csv(Path(info.value.path()).read_text())
    assert table.problem_key == app.studio.state.problem_key
    assert len([p for p in table.points if p.origin == "sweep"]) == 14
    assert all(p.feasible == (p.status in front.FEASIBLE_STATUSES) for p in table.points)


def test_reference_point_mode_from_the_aspiration_sliders(page, app):
    assert app.studio.jobs.wait_idle(300)
    plan = app.studio.state.plan
    tab(page, "Pareto")
    page.get_by_role("combobox", name="Navigate by").click()
    page.get_by_role("option", name="Reference point (aspiration levels)", exact=True).click()
    page.get_by_text("q F_E2LOG [-]").first.wait_for()
    sliders = app.panels["front"].handles["aspiration"]
    for i, s in enumerate(sliders):  # between utopia and nadir, in the objective's own units
        assert (s.min, s.max) == pytest.approx(tuple(sorted((plan.utopia[i], plan.nadir[i]))))
    before = set(app.studio.state.points)
    q_e2log = float(0.8 * plan.utopia[2] + 0.2 * plan.nadir[2])
    slider_id = page.locator("label", has_text="q F_E2LOG").first.get_attribute("for")
    box = page.locator(f"[id='{slider_id}']").locator("xpath=..").locator("input.mantine-NumberInput-input")
    box.fill(f"{q_e2log:.0f}")
    box.press("Enter")
    wait_for(lambda: set(app.studio.state.points) - before, 120, "the reference point")
    assert app.studio.jobs.wait_idle(120)
    (name,) = sorted(set(app.studio.state.points) - before)
    ref = next(p for p in app.studio.front.points() if p.name == name)
    assert ref.origin == "reference" and ref.reference[2] == pytest.approx(q_e2log, abs=sliders[2].step)
    assert app.studio.state.selected == name
