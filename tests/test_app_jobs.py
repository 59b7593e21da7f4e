"""Dashboard jobs without a browser: coalescing, cancel, crash recovery, persistence (cop_app.app).

One demo-preset plan is computed for the module (about 8 s once the compiled library is cached);
every test then drives :class:`cop_app.app.controller.Studio`, the object behind the GUI callbacks,
and checks what the job manager started and what reached the state and the store.
"""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest
from browser_helpers import wait_for as poll_until

from cop_app.app.controller import Studio
from cop_app.app.state import simplex_rescale
from cop_app.planning.pipeline import SINGLE_STAGES, STAGES


def wait_for(predicate, timeout: float = 60.0, what: str = "condition") -> None:
    poll_until(predicate, timeout, what, poll_s=0.01)  # the shared poll, with this module's defaults


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    return str(tmp_path_factory.mktemp("app-jobs") / "store.sqlite")


@pytest.fixture(scope="module")
def studio(store_path):
    s = Studio("demo", workers=2, store=store_path)
    s.request_plan()
    assert s.jobs.wait_idle(600), "the demo plan did not finish"
    assert s.state.plan is not None, s.state.error
    yield s
    s.close()


def new_points(studio: Studio, before: set[str]) -> list[str]:
    with studio.state.lock:
        return [n for n in studio.state.points if n not in before]


# ------------------------------------------------------------------------------------------ pure
def test_simplex_rescale_keeps_ratios_and_sum():
    w = simplex_rescale((0.2, 0.2, 0.6), 0, 0.5)
    np.testing.assert_allclose(w, (0.5, 0.125, 0.375))
    assert sum(w) == pytest.approx(1.0, abs=1e-15)
    np.testing.assert_allclose(simplex_rescale((1.0, 0.0, 0.0), 0, 0.4), (0.4, 0.3, 0.3))  # others were 0
    np.testing.assert_allclose(simplex_rescale((0.3, 0.3, 0.4), 2, 1.7), (0.0, 0.0, 1.0))  # clipped
    assert min(simplex_rescale((0.5, 0.5, 0.0), 1, 0.9)) >= 0.0


# ------------------------------------------------------------------------------------- the plan
def test_plan_reaches_state_store_and_trajectories(studio):
    s = studio.state
    assert set(s.stages) == set(STAGES)
    assert set(s.trajectories) >= set(STAGES)  # every stage has its nominal flight for the 3-D view
    traj = s.trajectories["cop"]
    n = s.problem.steps + 1
    assert traj.r.shape == (n, 3) and traj.q_wxyz.shape == (n, 4) and traj.pi_norm.shape == (n,)
    np.testing.assert_allclose(traj.r[0], s.problem.trajectory.start[:3], atol=1e-12)
    assert np.linalg.norm(traj.r[-1] - s.target[:3]) < 0.05
    for name in STAGES:
        assert studio.store.get_stage(s.problem_key, name) is not None
        assert studio.store.get_blob(s.problem_key, f"traj-{name}") is not None
    # the comparison set was evaluated in the pool and stored
    for name in s.compared():
        assert studio.store.get_blob(s.problem_key, f"eval-{name}") is not None


# ----------------------------------------------------------------------------------- coalescing
def test_burst_of_point_requests_starts_at_most_two(studio):
    starts0 = studio.jobs.starts["point"]
    before = set(studio.state.points)
    assert studio.request_point((0.2, 0.6, 0.2), 1e-2)
    wait_for(lambda: studio.jobs.starts["point"] == starts0 + 1, 10, "the first point to start")
    burst = [(0.2 + 0.01 * i, 0.4, 0.4 - 0.01 * i) for i in range(20)]
    for w in burst:  # while the first one runs: each replaces the waiting one
        assert studio.request_point(w, 1e-3)
    assert studio.jobs.starts["point"] == starts0 + 1, "the first point finished before the burst was queued"
    assert studio.jobs.wait_idle(120)
    assert studio.jobs.starts["point"] - starts0 == 2  # the running one and the last waiting one
    added = new_points(studio, before)
    assert len(added) == 2
    last = studio.state.points[added[-1]]
    np.testing.assert_allclose(last.weights, burst[-1], atol=1e-12)
    assert last.rho == pytest.approx(1e-3)


def test_slider_drag_is_debounced_into_one_computation(studio):
    studio.set_auto_compute(True)
    starts0 = studio.jobs.starts["point"]
    before = set(studio.state.points)
    for v in np.linspace(0.2, 0.6, 41):  # a drag fires one update per step
        studio.set_weight(0, float(v))
    assert studio.jobs.wait_idle(120)
    assert studio.jobs.starts["point"] - starts0 == 1
    (added,) = new_points(studio, before)
    w = studio.state.points[added].weights
    assert w[0] == pytest.approx(0.6) and sum(w) == pytest.approx(1.0)
    assert studio.state.selected == added  # a new point is selected, hence drawn and evaluated
    assert added in studio.state.evaluations
    studio.set_auto_compute(False)


def test_point_request_without_plan_is_refused_with_a_message(studio):
    studio.set_target([1.0, 0.5, 0.3, 0.0])  # a new problem: nothing computed for it
    try:
        assert studio.state.plan is None
        assert not studio.request_point((0.3, 0.3, 0.4))
        assert "Plan first" in studio.state.error
        assert studio.set_target([9.0, 0.5, 0.3, 0.0]).startswith("target: x = 9")  # names field and range
        assert "[-1, 3]" in studio.state.target_error
    finally:
        studio.load_problem("demo")


# ---------------------------------------------------------------------------------------- cancel
def test_cancel_stops_a_running_plan(studio):
    studio.set_target([1.0, 0.5, 0.3, 0.0])
    key = studio.state.problem_key
    try:
        studio.request_plan()
        wait_for(
            lambda: any(
                studio.state.progress.get(n) is not None and studio.state.progress[n].evaluations >= 3
                for n in SINGLE_STAGES
            ),
            120,
            "the plan to reach a single-objective stage",
        )
        t0 = time.monotonic()
        assert "plan" in studio.cancel()
        assert studio.jobs.wait_idle(30, "plan")
        assert time.monotonic() - t0 < 5.0
        assert studio.state.jobs["plan"].state == "cancelled"
        assert studio.state.plan is None
        stored = [studio.store.get_stage(key, n) for n in STAGES]
        assert all(p is None or p["result"]["status"] != "cancelled" for p in stored)  # cancelled is not cached
        assert any(p is None for p in stored)
    finally:
        studio.load_problem("demo")
        assert studio.jobs.wait_idle(60)


# --------------------------------------------------------------------------------- crash recovery
def test_killed_worker_is_reported_and_the_next_request_succeeds(studio):
    replacements = studio.jobs.pool_replacements
    assert studio.request_point((0.3, 0.3, 0.4), 1e-4)
    wait_for(lambda: studio.state.progress.get("point") is not None, 30, "the point to report progress")
    pids = studio.jobs.worker_pids()
    assert pids
    os.kill(pids[0], signal.SIGKILL)
    wait_for(lambda: "died" in studio.state.error, 30, "the crash to be reported")
    assert studio.state.jobs["point"].state == "failed"
    assert studio.jobs.pool_replacements == replacements + 1
    assert all(p not in studio.jobs.worker_pids() for p in pids)
    before = set(studio.state.points)
    assert studio.request_point((0.3, 0.3, 0.4), 1e-4)
    assert studio.jobs.wait_idle(120)
    (added,) = new_points(studio, before)
    assert studio.state.points[added].result.ok
    assert studio.state.error == ""


# ----------------------------------------------------------------------------------- persistence
def test_results_persist_for_a_new_studio(studio, store_path):
    with studio.state.lock:
        names, evaluated = studio.state.names(), set(studio.state.evaluations)
        points = {n: p.weights for n, p in studio.state.points.items()}
    again = Studio("demo", workers=1, store=store_path, warm_up=False)
    try:
        s = again.state
        assert s.plan is not None  # rebuilt from the store without optimising
        assert s.names() == names
        assert {n: p.weights for n, p in s.points.items()} == points
        assert set(s.trajectories) >= set(names)
        assert set(s.evaluations) >= evaluated
        assert again.jobs.starts["plan"] == 0 and again.jobs.starts["trajectory"] == 0
    finally:
        again.close()


def test_pareto_inset_spheres_are_placed_by_objectives_and_select_on_click(studio):
    """The 3-D Pareto scatter: a sphere per point at (F - F^O)/(F^N - F^O); a click selects it."""
    import viser

    from cop_app.app.scene import SceneView
    from cop_app.app.scene_pareto import PARETO_SIZE, pareto_origin

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        view = SceneView(server)
        spheres = view.pareto.handles  # the inset's scene nodes by name (cleared in place)
        with studio.state.lock:
            plan, problem = studio.state.plan, studio.state.problem
            points = {n: st.F for n, st in studio.state.stages.items() if n != "init"}
        view.pareto.draw(problem, points, plan.utopia, plan.nadir, None, studio.select)
        assert set(points) <= set(spheres)
        t = problem.trajectory
        origin = pareto_origin(problem)
        assert origin[0] > t.box_position_high[0]  # beside the admissible box, not inside it
        pi_pos = (np.asarray(spheres["pi"].position) - origin) / PARETO_SIZE
        assert pi_pos[0] == pytest.approx(0.0, abs=1e-6)  # the Pi-optimal point defines F_Pi's utopia
        e2_pos = (np.asarray(spheres["e2log"].position) - origin) / PARETO_SIZE
        assert e2_pos[2] == pytest.approx(0.0, abs=1e-6)
        view.pareto.callbacks["sis"]()
        wait_for(lambda: studio.state.selected == "sis", 10, "selection by a click on the SIS sphere")
        # a point worse than COP in every objective is drawn as a wireframe; COP stays solid
        view.pareto.draw(
            problem, {**points, "point-999": points["cop"] + 1.0}, plan.utopia, plan.nadir, None, studio.select
        )
        assert spheres["point-999"].wireframe and not spheres["cop"].wireframe
        # the inset's lines are in screen pixels (world units drew 1.5 m wide lines: a grey blob)
        assert spheres["_axes"].thickness_units == "screen" and spheres["_axes"].thickness <= 3
        # an infeasible point is grey; the selection is larger and labelled
        view.pareto.draw(problem, points, plan.utopia, plan.nadir, "sis", studio.select, frozenset({"pi"}))
        assert tuple(spheres["pi"].color) == (170, 170, 170)
        assert spheres["sis"].radius > spheres["cop"].radius and spheres["_selected"].text == "SIS"
        view.pareto.draw(problem, {}, None, None, None, studio.select)  # a new problem clears it
        assert not spheres
    finally:
        server.stop()


def test_points_table_marks_a_dominated_point_and_names_the_dominating_one(studio):
    """A point worse than the COP stage in all three objectives gets ⊘ with COP named; the COP row
    itself is not marked by it."""
    import dataclasses
    import re

    from cop_app.app.panels import points_html
    from cop_app.planning.pipeline import StageResult

    s = studio.state
    with s.lock:
        cop = s.stages["cop"]
        worse = dataclasses.replace(cop.result, F=np.asarray(cop.F) + np.array([1.0, 1.0, 1.0]))
        s.points["point-999"] = StageResult("point-999", worse, cop.weights, cop.rho, False, 999)
        try:
            text = points_html(s)
        finally:
            del s.points["point-999"]
    rows = {re.sub(r"<[^>]+>", "", r.split("</td>")[1]).strip(): r for r in text.split("<tr")[2:]}
    point_row = next(r for label, r in rows.items() if label.startswith("Point 999"))
    assert 'class="dom"' in point_row
    by = re.search(r'title="dominated by ([^"]*)"', point_row).group(1)
    assert "COP" in by.split(", ")
    cop_row = next(r for label, r in rows.items() if label.startswith("COP"))
    assert "Point 999" not in (re.search(r'title="dominated by ([^"]*)"', cop_row) or [None, ""])[1]


# ------------------------------------------------------------------------------- pure app helpers
@pytest.mark.parametrize(
    "texts, message",
    [
        (["abc", "1", "0.5", "0"], "target x: 'abc' is not a number; allowed [-1, 3] m"),
        (["1", "-", "0.5", "0"], "target y: '-' is not a number; allowed [-1, 3] m"),
        (["1", "1", "", "0"], "target z: empty; enter a number, allowed [-1, 2] m"),
        (["1", "1", "0.5", "9"], "target yaw: 9 rad is outside the admissible box, allowed [-3.14159, 3.14159] rad"),
        (["1", "1", "nan", "0"], "target z: 'nan' is not a finite number; allowed [-1, 2] m"),
    ],
)
def test_parse_target_names_the_field_and_its_range(texts, message):
    from cop_app.app.target import parse_target
    from cop_app.config import load_preset

    t = load_preset("demo").trajectory
    target, error = parse_target(texts, t.box_position_low, t.box_position_high)
    assert target is None and error == message
    assert error.count("target") == 1  # the old message said "target:" twice
    ok, none = parse_target([" 1.5", "1", "0.5 ", "-0.25"], t.box_position_low, t.box_position_high)
    assert none == "" and ok.tolist() == [1.5, 1.0, 0.5, -0.25]


def test_a_bad_target_text_changes_nothing(studio):
    key = studio.state.problem_key
    assert studio.apply_target_texts(["abc", "1", "0.5", "0"]).startswith("target x:")
    assert studio.state.problem_key == key and "abc" in studio.state.target_error
    assert studio.check_target_texts(["1.5", "1", "0.5", "0.5"])[1] == ""
    assert studio.state.target_error == ""


def test_fit_camera_keeps_every_corner_in_the_view():
    """Project the box corners through the pinhole camera that fit_camera returns (independent oracle)."""
    from cop_app.app.scene_camera import fit_camera

    lo, hi = np.array([-1.0, -1.0, -1.0]), np.array([5.6, 3.0, 2.0])
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    for aspect in (0.55, 1.0, 1.8):
        fov = np.radians(50.0)
        position, look_at = fit_camera(lo, hi, fov, aspect)
        forward = (look_at - position) / np.linalg.norm(look_at - position)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        rel = corners - position
        depth = rel @ forward
        assert np.all(depth > 0)
        x = (rel @ right) / depth / (np.tan(fov / 2) * aspect)
        y = (rel @ up) / depth / np.tan(fov / 2)
        assert np.all(np.abs(x) <= 1.0) and np.all(np.abs(y) <= 1.0)
        assert max(np.abs(x).max(), np.abs(y).max()) > 0.45  # and fills a fair part of it


def test_tube_rings_are_capped_and_marked():
    from cop_app.app.scene_geometry import RING_SIDES, tube_segments

    r = np.column_stack([np.linspace(0, 2, 50), np.zeros(50), np.ones(50)])
    radius = np.where(np.arange(50) < 25, 0.1, 5.0)
    segs, capped = tube_segments(r, radius, max_radius=0.3, return_capped=True)
    assert segs.shape[0] == capped.shape[0]
    ring = segs[:RING_SIDES]  # the first ring: radius 0.1 about r[0]
    np.testing.assert_allclose(np.linalg.norm(ring[:, 0] - r[0], axis=1), 0.1, rtol=1e-5)
    widest = np.linalg.norm(segs[..., 1:] - r[0, 1:], axis=-1).max()
    assert widest <= 0.3 + 1e-5  # nothing drawn wider than the cap
    assert capped.any() and not capped[:RING_SIDES].any()


def test_points_csv_and_delete_a_point(studio):
    import csv
    import io

    from cop_app.app.panels import points_csv

    assert studio.request_point((0.5, 0.25, 0.25), 1e-4)
    assert studio.jobs.wait_idle(120)
    name = list(studio.state.points)[-1]
    with studio.state.lock:
        rows = list(csv.DictReader(io.StringIO(points_csv(studio.state))))
        F = studio.state.points[name].F
    row = next(r for r in rows if r["name"] == name)
    np.testing.assert_array_equal([float(row[k]) for k in ("F_pi_m_s", "F_theta_rev2_s", "F_e2log")], F)
    assert float(row["w_pi"]) == 0.5 and float(row["rho"]) == 1e-4
    assert {r["name"] for r in rows} >= set(STAGES)
    point_id = studio.state.points[name].point_id
    assert studio.delete_point(name) == ""
    assert name not in studio.state.points and name not in studio.state.trajectories
    assert studio.store.get_point(point_id) is None
    assert studio.state.selected != name
    assert "not a stored point" in studio.delete_point("cop")  # stages cannot be deleted


def test_an_infeasible_point_shows_its_reason_and_is_not_exported(studio):
    """Envelope results: the table shows the measured envelope; an infeasible point is greyed with the
    violated limit, named in the status, and refused by the export (no plan file); a result stored
    before the envelope existed (``envelope == {}``) shows dashes."""
    import dataclasses

    from cop_app.app.panels import points_html, status_markdown
    from cop_app.planning.pipeline import StageResult

    s = studio.state
    with s.lock:
        cop = s.stages["cop"]
        reason = "tilt_max_deg: 50.2° > 45°"
        bad = dataclasses.replace(cop.result, status="infeasible", message=reason)
        old = dataclasses.replace(cop.result, envelope={})
        s.points["point-998"] = StageResult("point-998", bad, cop.weights, cop.rho, False, 998)
        s.points["point-997"] = StageResult("point-997", old, cop.weights, cop.rho, False, 997)
        selected = s.selected
        s.selected = "point-998"
        try:
            table = points_html(s)
            status = status_markdown(s)
            row = next(r for r in table.split("<tr")[1:] if '">Point 998' in r)
            old_row = next(r for r in table.split("<tr")[1:] if '">Point 997' in r)
        finally:
            s.selected = selected
    try:
        import html

        assert 'class="bad"' in row and html.escape(reason) in row and "infeasible" in row
        assert f"{cop.result.envelope['tracking_error_max_m']:.3g}" in table  # the measured envelope
        assert old_row.count("<td>–</td>") >= 4  # no envelope: dashes, no error
        assert html.escape(reason) in status and "Not a usable plan" in status
        delivered = []
        assert not studio.request_export("point-998", "csv", lambda name, data: delivered.append(name))
        assert "not a usable plan" in studio.state.error and reason in studio.state.error and not delivered
    finally:
        with s.lock:
            s.points.pop("point-998", None)
            s.points.pop("point-997", None)
            s.error = ""


def test_an_export_delivers_the_file_and_shows_the_vehicles_feasibility_report(studio):
    """Exporting a feasible stage delivers the CSV and leaves the preset vehicle's feasibility
    report (speed, acceleration, thrust, tilt, body rates, lowest z) for the export panel."""
    delivered: list[tuple[str, bytes]] = []
    done = threading.Event()

    def deliver(name, data):
        delivered.append((name, data))
        done.set()

    assert studio.request_export("sis", "csv", deliver)
    assert done.wait(120), "the export never arrived"
    name, data = delivered[0]
    assert name.endswith(".csv") and data
    report = studio.state.export_report
    assert "SIS" in report and ("feasible" in report)
    for limit in ("speed_max_m_s", "tilt_max_deg", "z_min_m"):
        assert limit in report, report


def test_layers_legend_states_the_colour_scale_flights_and_tube():
    """The *Layers* legend: the λ_min scale spans the 5th percentile .. max of log10 λ_min (closed
    form), the flight count and level and the tube's σ and capped samples are the scene's."""
    from types import SimpleNamespace

    from cop_app.app.panels.layers import legend_html

    lam = np.logspace(-4.0, 2.0, 121)  # log10 in steps of 0.05 from -4 to 2: 5th percentile -3.7
    traj = SimpleNamespace(lambda_min=lam, mc_r=np.zeros((7, 3, 10)), mc_level=0.05)
    scene = SimpleNamespace(show_flights=True, show_tube=True, tube_level=0.02, tube_capped=3)
    text = legend_html(["sis", "cop"], traj, scene)
    assert "10<sup>-3.7</sup> … 10<sup>2.0</sup>" in text
    assert "grey: 7 closed-loop flights" in text and "±5 %" in text
    assert "rings: ‖Π_r‖ × 2 %" in text and "3 sample(s) wider than" in text
    assert text.count("background:") >= 3  # two swatches and the colour bar
    quiet = SimpleNamespace(show_flights=False, show_tube=False, tube_level=0.02, tube_capped=0)
    bare = legend_html(
        ["sis"], SimpleNamespace(lambda_min=np.zeros(4), mc_r=np.zeros((7, 3, 10)), mc_level=0.05), quiet
    )
    assert "λ_min" not in bare and "grey:" not in bare and "rings:" not in bare
