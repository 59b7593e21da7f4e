"""The live front on the demo preset, without a browser: the sweep after a plan, a user point
pre-empting it, the instant slider, a reference point, the front CSV, and the same sweep from the store."""

from __future__ import annotations

import time

import numpy as np
import pytest
from browser_helpers import wait_for as poll_until

from cop_app.app.controller import Studio
from cop_app.app.front_sweep import FrontSweep
from cop_app.app.jobs import JobManager
from cop_app.io.store import ResultStore
from cop_app.planning import front


def wait_for(predicate, timeout: float = 120.0, what: str = "condition") -> None:
    poll_until(predicate, timeout, what)  # the shared poll, with this module's longer default


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    return str(tmp_path_factory.mktemp("front") / "store.sqlite")


@pytest.fixture(scope="module")
def studio(store_path):
    s = Studio("demo", workers=2, store=store_path, warm_up=False, front_sweep=True)
    s.set_auto_compute(False)
    s.request_plan()
    wait_for(lambda: s.state.plan is not None, 600, "the demo plan")
    yield s
    s.close()


def sweep_points(studio):
    return [p for p in studio.front.points() if p.origin == "sweep"]


def test_the_sweep_starts_after_the_plan_and_covers_the_grid(studio):
    t0 = time.monotonic()
    wait_for(lambda: studio.jobs.last_sweep is not None, 30, "the sweep to start")
    assert studio.jobs.wait_idle(300, "sweep"), "the sweep did not finish"
    status = studio.jobs.sweep_status()
    assert status.state == "done" and status.total == 15 and status.lost == []
    grid = front.simplex_grid(0.25)
    assert sorted(status.delivered) == list(range(15))
    pts = studio.front.points()
    rho = studio.state.rho
    for w in grid:  # every grid point is in the computed set, once (SIS answers (1/2, 1/2, 0))
        same = [p for p in pts if p.rho is not None and front.same_weights(p.weights, w) and abs(p.rho - rho) < 1e-12]
        assert len(same) == 1, (w, [p.name for p in same])
    swept = sweep_points(studio)
    assert len(swept) == 14
    # the points reached the state (scatter, inset) and the store as they came
    with studio.state.lock:
        assert all(p.name in studio.state.points and p.name in studio.state.trajectories for p in swept)
    stored = ResultStore(studio.store.path).list_points(studio.state.problem_key)
    assert {p["id"] for p in stored if p.get("front", {}).get("origin") == "sweep"} == {p.point_id for p in swept}
    hv = [h for _, h in studio.front.hv_history]
    assert len(hv) >= 2 and np.all(np.diff(hv) >= -1e-12) and hv[-1] > hv[0]
    # recorded hypervolume equals an independent recomputation over the feasible points
    ok = np.array([p.F for p in pts if p.feasible])
    assert studio.front.hypervolume() == pytest.approx(
        front.hypervolume(ok, studio.state.plan.utopia, studio.state.plan.nadir)
    )
    print(f"demo sweep: {time.monotonic() - t0:.1f} s after the plan")


def test_slider_shows_the_nearest_computed_point_at_once_then_the_exact_one(studio):
    assert studio.jobs.wait_idle(300)
    studio.set_auto_compute(True)
    try:
        before = set(studio.state.points)
        t0 = time.perf_counter()
        w = studio.set_weight(0, 0.62)  # w = (0.62, ...) rescaled: no grid point there
        elapsed = time.perf_counter() - t0
        near = studio.front.nearest
        assert near is not None and studio.state.selected == near["name"]
        want = front.nearest_point([p for p in studio.front.points() if p.reference is None], w, studio.state.rho)
        assert near["name"] == want.name and near["weights"] == want.weights
        assert not front.same_weights(near["weights"], w)
        assert elapsed < 0.2, f"set_weight with the nearest-point lookup took {elapsed:.3f} s"
        # one job, latest wins: the exact point arrives and is selected
        wait_for(lambda: set(studio.state.points) - before, 120, "the exact point")
        assert studio.jobs.wait_idle(120)
        new = sorted(set(studio.state.points) - before)
        assert len(new) == 1
        assert studio.state.selected == new[0]
        np.testing.assert_allclose(studio.state.points[new[0]].weights, w)
    finally:
        studio.set_auto_compute(False)


def test_a_user_point_preempts_a_running_sweep_and_the_sweep_finishes(studio):
    assert studio.jobs.wait_idle(300)
    n0 = studio.jobs.starts["sweep"]
    studio.set_log10_rho(-3.0)  # a new ρ: a new sweep (nothing of it computed yet)
    wait_for(lambda: studio.jobs.starts["sweep"] >= n0 + 2, 60, "two sweep points to run")
    before = set(studio.state.points)
    assert studio.request_point((0.1, 0.3, 0.6), 10**-3.0)
    assert studio.jobs.wait_idle(600)
    status = studio.jobs.sweep_status()
    assert status.state == "done" and sorted(status.delivered) == list(range(15))
    assert status.preemptions >= 1
    new = set(studio.state.points) - before
    user = [
        n
        for n in new
        if not (studio.front._extra(studio.state.problem_key).get(int(n.split("-")[1])) or {}).get("front")
    ]
    assert len(user) == 1
    studio.set_log10_rho(-4.0)
    assert studio.jobs.wait_idle(300)


def test_reference_point_minimises_the_achievement_function_over_the_computed_set(studio):
    assert studio.jobs.wait_idle(300)
    plan = studio.state.plan
    q = tuple(0.7 * plan.utopia + 0.3 * plan.nadir)
    before = studio.front.points()
    assert studio.front.request_reference(q)
    wait_for(lambda: any(p.reference is not None for p in studio.front.points()), 120, "the reference point")
    assert studio.jobs.wait_idle(120)
    ref = [p for p in studio.front.points() if p.reference is not None][-1]
    assert ref.feasible and ref.origin == "reference"
    np.testing.assert_allclose(ref.reference, q)
    s = lambda F: front.achievement(F, q, plan.utopia, plan.nadir, rho=studio.state.rho)
    best_known = min(s(p.F) for p in before if p.feasible)
    assert s(ref.F) <= best_known + 1e-9  # warm-started from the best known point: never worse
    assert studio.state.selected == ref.name


def test_front_csv_of_the_dashboard_round_trips(studio):
    text = studio.front.csv_text()
    table = front.read_front_csv(text)
    assert table.problem_key == studio.state.problem_key
    pts = studio.front.points()
    assert [p.name for p in table.points] == [p.name for p in pts]
    assert {p.origin for p in table.points} >= {"stage", "sweep", "reference"}
    np.testing.assert_allclose([p.F for p in table.points], [p.F for p in pts], rtol=0, atol=0)


def test_a_headless_sweep_answers_from_the_store(studio, store_path):
    """`cop-app front`'s path: a second sweep of the same plan finds every point in the store."""
    assert studio.jobs.wait_idle(300)
    jobs = JobManager(1)
    try:
        store = ResultStore(store_path)
        sweep = FrontSweep(jobs, store)
        status = sweep.start(studio.state.plan, rho=1e-4, step=0.25)
        assert jobs.wait_idle(60)
        assert status.state == "done" and len(status.delivered) == 15
        assert jobs.starts["sweep"] == 0  # nothing recomputed
    finally:
        jobs.shutdown()
