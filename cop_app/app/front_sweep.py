"""The Pareto front's background sweep on the worker pool, for the dashboard and ``cop-app front``.

:class:`FrontSweep` (headless; ``cop-app front`` and the dashboard) turns a finished plan into a
:meth:`~cop_app.app.jobs.JobManager.start_sweep` over the simplex grid of weights
(:func:`cop_app.planning.front.simplex_grid`), nearest-first from the given weights. Each item
(:class:`_GridPoint`), when it starts, reads the store: a grid point already computed for the
same ρ (by an earlier sweep, a user, or the SIS stage) is skipped, so a sweep answers from the
store and resumes after a kill; otherwise it runs ``workers.run_point`` (the point is
warm-started from the computed point best for its utility, ``pipeline._warm_start``). Every
result goes to the store at once as a user point whose payload carries
``"front": {"origin": "sweep", "step", "grid"}``.

:func:`run_headless` is ``cop-app front``: the same sweep on a fresh pool, blocking until it is
done, optionally followed by the evaluation of every feasible point. The dashboard's side of the
front (when to sweep, the nearest point, reference points) is
:class:`cop_app.app.front_navigator.FrontNavigator`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cop_app.app import workers as worker_fns
from cop_app.app.front_points import computed_front
from cop_app.app.jobs import JobManager, JobSpec, SweepItem, SweepStatus
from cop_app.planning import front, pipeline
from cop_app.planning.pipeline import PlanResult

log = logging.getLogger(__name__)


@dataclass
class SweepPlan:
    """What a sweep runs: the grid in visiting order."""

    grid: np.ndarray
    """(K, 3) weight vectors."""
    order: list[int]
    """Grid indices, nearest-first from the weights it started at."""
    rho: float
    step: float
    started_at: float = field(default_factory=time.monotonic)


class FrontSweep:
    """The background sweep of one problem on a :class:`JobManager` (headless).

    Args:
        jobs: the job manager whose pool runs the points.
        store: the result store (read when an item starts; written with every result).
        on_point: ``on_point(problem_key, point_id, stage_payload, trajectory_payload)`` after each stored point.
    """

    def __init__(self, jobs: JobManager, store, on_point: Callable[[str, int, dict, dict], None] | None = None):
        self.jobs, self.store, self.on_point = jobs, store, on_point
        self.plan: SweepPlan | None = None
        self.errors: list[str] = []

    def start(
        self,
        plan: PlanResult,
        *,
        weights=(1 / 3, 1 / 3, 1 / 3),
        rho: float | None = None,
        step: float = front.DEFAULT_STEP,
        parallel: int | None = None,
        on_finished: Callable[[SweepStatus], None] | None = None,
    ) -> SweepStatus:
        """Start the sweep of ``plan``'s problem (replacing a running one); returns its live status."""
        from cop_app.planning import tchebycheff as tch

        problem = plan.preset
        rho = tch.validate_rho(problem.planning.rho if rho is None else rho)
        grid = front.simplex_grid(step)
        order = front.nearest_first(grid, weights)
        self.plan = SweepPlan(grid, order, rho, step)
        problem_dict = problem.to_dict()
        stages = {n: s.to_payload() for n, s in plan.stages.items()}
        items = [_GridPoint(self, plan, problem_dict, stages, i, grid[i], rho, step).item() for i in order]
        return self.jobs.start_sweep(
            items,
            parallel=parallel,
            label=f"front of {problem.name} (step {step:g}, {len(order)} points)",
            on_finished=on_finished,
        )

    def prioritise(self, weights) -> None:
        """Reorder what is still waiting nearest-first from ``weights`` (the slider moved)."""
        if self.plan is not None:
            self.jobs.reorder_sweep(front.nearest_first(self.plan.grid, weights))


class _GridPoint:
    """One grid point of a sweep: skipped if the store has it already, else computed and stored."""

    def __init__(
        self, sweep: FrontSweep, plan: PlanResult, problem_dict: dict, stages: dict, index: int, weights, rho, step
    ):
        self.sweep, self.plan, self.problem_dict, self.stages = sweep, plan, problem_dict, stages
        self.index, self.rho, self.step = index, rho, step
        self.weights = tuple(float(v) for v in weights)
        """(3,) the grid point's weights (``grid[index]``)."""

    def item(self) -> SweepItem:
        return SweepItem(self.index, self.build)

    def build(self) -> JobSpec | None:
        """The point's job (``None``: the store has a point for these weights and ρ already)."""
        key, w, rho = self.plan.problem_key, self.weights, self.rho
        points = self.sweep.store.list_points(key)
        if front.covered(computed_front(self.plan.stages, points), w, rho):
            return None  # in the store already: answered, not recomputed
        return JobSpec(
            worker_fns.run_point,
            (self.problem_dict, self.stages, points, w, rho),
            label=f"front w=({w[0]:.2f}, {w[1]:.2f}, {w[2]:.2f})",
            on_done=self.put,
            on_error=self.sweep.errors.append,
        )

    def put(self, result: dict) -> None:
        """Store a computed point (marked as the sweep's) and its trajectory, then tell ``on_point``."""
        sweep, key = self.sweep, self.plan.problem_key
        if result.get("status") in ("cancelled", "error"):
            if result.get("status") == "error":
                sweep.errors.append(result.get("message", ""))
            return
        payload = dict(result["stage"])
        payload["front"] = {"origin": "sweep", "step": float(self.step), "grid": int(self.index)}
        point_id = sweep.store.add_point(key, payload)
        sweep.store.put_blob(key, f"traj-point-{point_id}", result["trajectory"])
        if sweep.on_point is not None:
            sweep.on_point(key, point_id, payload, result["trajectory"])


def run_headless(
    plan: PlanResult,
    store,
    *,
    step: float = front.DEFAULT_STEP,
    rho: float | None = None,
    workers: int = 2,
    evaluate: bool = False,
    progress: Callable[[SweepStatus, float], None] | None = None,
    poll_s: float = 0.2,
) -> tuple[list[front.FrontPoint], SweepStatus]:
    """``cop-app front``: the dashboard's sweep on a fresh worker pool, blocking until it is done.

    Points already in ``store`` are answered from it (a killed run resumes where it stopped).
    With ``evaluate``, every feasible point then gets its tracking and estimation evaluation
    (stored as ``eval-point-<id>`` blobs, as the dashboard does), whose medians go into the front.

    Args:
        progress: ``progress(status, hypervolume)`` every ``poll_s`` while it runs, and at the end.

    Returns:
        (every computed point of the problem, the sweep's final status).
    """
    key = plan.problem_key
    jobs = JobManager(workers)
    try:
        sweep = FrontSweep(jobs, store)
        sweep.start(plan, weights=pipeline.COP_WEIGHTS, rho=rho, step=step)
        status = _wait_for_sweep(jobs, plan, store, progress, poll_s)
        if sweep.errors:
            log.warning("front sweep: %s", "; ".join(sweep.errors))
        if evaluate:
            _evaluate_stored(jobs, plan, store, progress=progress, poll_s=poll_s)
            status = jobs.last_sweep if status is None else status
    finally:
        jobs.shutdown()
    return computed_front(plan.stages, store.list_points(key), _stored_evaluations(store, key)), status


def _wait_for_sweep(jobs: JobManager, plan: PlanResult, store, progress, poll_s: float) -> SweepStatus | None:
    """Block until the sweep is done, calling ``progress(status, hypervolume)`` every ``poll_s``
    and at the end; returns the sweep's final status."""

    def report() -> SweepStatus | None:
        snap = jobs.sweep_status()
        if progress is not None:
            pts = computed_front(plan.stages, store.list_points(plan.problem_key))
            progress(snap, front.front_hypervolume(pts, plan.utopia, plan.nadir))
        return snap

    while jobs.is_busy("sweep"):
        report()
        time.sleep(poll_s)
    return report()


def _stored_evaluations(store, key: str) -> dict[str, dict]:
    """The evaluation payloads the store holds for problem ``key``, by trajectory name."""
    evaluations = {}
    for name in store.list_blobs(key, "eval-"):
        payload = store.get_blob(key, name)
        if payload is not None:
            evaluations[name[len("eval-") :]] = payload
    return evaluations


def _evaluate_stored(jobs: JobManager, plan: PlanResult, store, *, progress=None, poll_s: float = 0.2) -> None:
    """Evaluate every feasible stored point without an ``eval-`` blob, two at a time, as a sweep."""
    key = plan.problem_key
    have = set(store.list_blobs(key, "eval-"))
    todo = [
        p
        for p in store.list_points(key)
        if f"eval-point-{p['id']}" not in have and p["result"]["status"] in front.FEASIBLE_STATUSES
    ]
    problem_dict = plan.preset.to_dict()

    def item(p: dict) -> SweepItem:
        name = f"point-{p['id']}"

        def put(result: dict) -> None:
            for n, payload in result.get("evaluations", {}).items():
                store.put_blob(key, f"eval-{n}", payload)

        return SweepItem(
            name,
            lambda: JobSpec(
                worker_fns.run_evaluations,
                (problem_dict, {name: np.asarray(p["result"]["z"])}),
                label=f"evaluate {name}",
                on_done=put,
            ),
        )

    status = jobs.start_sweep([item(p) for p in todo], label=f"evaluation of {len(todo)} points")
    while jobs.is_busy("sweep"):
        if progress is not None:
            progress(jobs.sweep_status(), float("nan"))
        time.sleep(poll_s)
    if progress is not None:
        progress(status, float("nan"))
