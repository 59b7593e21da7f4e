"""The live Pareto front on the worker pool: the background sweep, the nearest point, reference points.

:class:`FrontSweep` (headless; ``cop-app front`` and the dashboard) turns a finished plan into a
:meth:`~cop_app.app.jobs.JobManager.start_sweep` over the simplex grid of weights
(:func:`cop_app.planning.front.simplex_grid`), nearest-first from the given weights. Each item, when it
starts, reads the store: a grid point already computed for the same ρ (by an earlier sweep, a
user, or the SIS stage) is skipped, so a sweep answers from the store and resumes after a kill;
otherwise it runs ``workers.run_point`` (the point is warm-started from the computed point best
for its utility, ``pipeline._warm_start``). Every result goes to the store at once as a user point
whose payload carries ``"front": {"origin": "sweep", "step", "grid"}``.

:class:`FrontNavigator` is the dashboard's side: it starts the sweep when a plan is there, keeps
the hypervolume history, shows the nearest computed point while a weight slider moves, computes
reference-point points (kind ``"point"``: latest request wins, and it pre-empts the sweep), and
builds the front CSV.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cop_app.app import workers as worker_fns
from cop_app.app.jobs import JobManager, JobSpec, SweepItem, SweepStatus
from cop_app.app.messages import EvaluationReady, WorkerMessage
from cop_app.config import PresetError, preset_from_dict
from cop_app.planning import front, pipeline
from cop_app.planning.optimize import Cancelled
from cop_app.planning.pipeline import PlanResult, StageResult

log = logging.getLogger(__name__)

REFERENCE_DEBOUNCE_S = 0.6
"""An aspiration slider computes the reference point once it rested this long."""
NEAREST_INTERVAL_S = 0.25
"""While a weight slider moves, the nearest computed point is re-selected at most this often."""


def stage_points(plan_stages: dict[str, StageResult]) -> list[front.FrontPoint]:
    """The plan's weighted stages as front points (single-objective stages with unit weights, no ρ)."""
    out = []
    for i, name in enumerate(pipeline.SINGLE_STAGES):
        if name in plan_stages:
            st = plan_stages[name]
            out.append(_stage_point(name, st, tuple(np.eye(3)[i]), None))
    for name in ("sis", "cop"):
        if name in plan_stages:
            st = plan_stages[name]
            out.append(_stage_point(name, st, st.weights, st.rho))
    return out


def _stage_point(name: str, st: StageResult, weights, rho) -> front.FrontPoint:
    r = st.result
    return front.FrontPoint(
        name=name,
        weights=None if weights is None else tuple(float(v) for v in weights),
        rho=rho,
        F=tuple(float(v) for v in r.F),
        U=float(r.U),
        status=r.status,
        point_id=st.point_id,
        origin="stage",
        message=r.message,
        envelope=dict(r.envelope),
    )


def computed_front(plan_stages: dict[str, StageResult], point_payloads: list[dict], evaluations=None):
    """Every computed point: the plan's stages, then the stored points by id, with evaluation medians."""
    pts = stage_points(plan_stages) + [front.point_from_payload(p) for p in point_payloads]
    if evaluations:
        pts = [
            front.FrontPoint(**{**p.__dict__, "medians": front.evaluation_medians(evaluations.get(p.name))})
            if p.name in evaluations
            else p
            for p in pts
        ]
    return pts


def run_reference_point(
    problem_dict: dict, plan_stages: dict, user_points: list, reference, rho: float, *, cancel, emit
):
    """Worker: the point of the achievement function s(F; q) (``front.reference_goal``) and its trajectory.

    Warm-started from the computed point with the lowest s(F; q). Returns like ``workers.run_point``;
    the stage payload carries ``"reference": q``.
    """
    problem = preset_from_dict(problem_dict)
    memory = worker_fns.MemoryStore(stages=plan_stages, points=user_points)
    try:
        result = pipeline.plan(problem, store=memory)  # every stage is known: nothing is optimised
        stage = reference_point(
            result, reference, rho, points=user_points, progress=worker_fns._throttled(emit), cancel=cancel
        )
    except Cancelled:
        return {"status": "cancelled", "message": "cancelled"}
    except PresetError as exc:
        return {"status": "error", "message": str(exc)}
    if stage.result.status == "cancelled":
        return {"status": "cancelled", "message": "cancelled"}
    payload = stage.to_payload()
    payload["reference"] = [float(v) for v in reference]
    return {
        "status": stage.result.status,
        "message": stage.result.message,
        "stage": payload,
        "trajectory": worker_fns.trajectory_payload(problem, stage.z),
    }


def reference_point(
    result: PlanResult, reference, rho: float | None = None, *, points=(), progress=None, cancel=None, max_evals=None
) -> StageResult:
    """The reference-point Pareto point of a finished plan (s(F; q) minimised, equal weights).

    Args:
        result: the plan (utopia, nadir, stages).
        reference: (3,) aspiration levels q in the objectives' units.
        rho: augmentation (default ``planning.rho``).
        points: stored point payloads (warm starts).
    """
    from cop_app.planning import tchebycheff as tch

    problem = result.preset
    rho = tch.validate_rho(problem.planning.rho if rho is None else rho)
    q = front.validate_reference(reference, result.utopia, result.nadir)
    norm = problem.planning.rho_normalised
    known = computed_front(result.stages, list(points))
    init = result.stages["init"]
    if init.result.ok:
        known.append(_stage_point("init", init, None, None))
    best = front.best_for_reference(known, q, result.utopia, result.nadir, rho, norm)
    by_name = {**{n: s.z for n, s in result.stages.items()}, **{f"point-{p['id']}": p["result"]["z"] for p in points}}
    z0 = np.asarray(by_name[best.name]) if best is not None else init.z
    goal = front.reference_goal(q, result.utopia, result.nadir, rho, norm)
    limits = pipeline._limits(problem, None)
    limits["max_evals"] = problem.planning.point_max_evals if max_evals is None else max_evals
    stage = pipeline.run_stage(problem.to_dict(), "point", goal, z0, limits, progress, cancel)
    stage.weights, stage.rho = goal.weights, rho
    stage.accepted = bool(stage.result.ok and result.u_sis(stage.F) < result.u_sis(init.F) and stage.F[2] < init.F[2])
    return stage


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

        problem, key = plan.preset, plan.problem_key
        rho = tch.validate_rho(problem.planning.rho if rho is None else rho)
        grid = front.simplex_grid(step)
        order = front.nearest_first(grid, weights)
        self.plan = SweepPlan(grid, order, rho, step)
        problem_dict = problem.to_dict()
        stages = {n: s.to_payload() for n, s in plan.stages.items()}

        def item(index: int) -> SweepItem:
            w = tuple(float(v) for v in grid[index])

            def put(result: dict) -> None:
                if result.get("status") in ("cancelled", "error"):
                    if result.get("status") == "error":
                        self.errors.append(result.get("message", ""))
                    return
                payload = dict(result["stage"])
                payload["front"] = {"origin": "sweep", "step": float(step), "grid": int(index)}
                point_id = self.store.add_point(key, payload)
                self.store.put_blob(key, f"traj-point-{point_id}", result["trajectory"])
                if self.on_point is not None:
                    self.on_point(key, point_id, payload, result["trajectory"])

            def build() -> JobSpec | None:
                points = self.store.list_points(key)
                if front.covered(computed_front(plan.stages, points), w, rho):
                    return None  # in the store already: answered, not recomputed
                return JobSpec(
                    worker_fns.run_point,
                    (problem_dict, stages, points, w, rho),
                    label=f"front w=({w[0]:.2f}, {w[1]:.2f}, {w[2]:.2f})",
                    on_done=put,
                    on_error=self.errors.append,
                )

            return SweepItem(index, build)

        return self.jobs.start_sweep(
            [item(i) for i in order],
            parallel=parallel,
            label=f"front of {problem.name} (step {step:g}, {len(order)} points)",
            on_finished=on_finished,
        )

    def prioritise(self, weights) -> None:
        """Reorder what is still waiting nearest-first from ``weights`` (the slider moved)."""
        if self.plan is not None:
            self.jobs.reorder_sweep(front.nearest_first(self.plan.grid, weights))


@dataclass(frozen=True, eq=False)
class _SweptFor:
    """What the last sweep was started for: the plan object itself (held, so that it cannot be
    confused with a later plan the way a reused ``id()`` could), the step and ρ."""

    problem_key: str
    plan: object
    step: float
    rho: float

    def same(self, other: _SweptFor | None) -> bool:
        return (
            other is not None
            and other.plan is self.plan
            and (other.problem_key, other.step, other.rho) == (self.problem_key, self.step, self.rho)
        )


class FrontNavigator:
    """The dashboard's front: sweep after a plan, hypervolume history, nearest point, reference points.

    Created by :class:`cop_app.app.controller.Studio` (``studio.front``); it listens to the
    studio's changes and starts a sweep whenever a plan is known and none ran for it yet.

    Args:
        studio: the dashboard's controller.
        sweep: run the background sweep automatically (the dashboard: yes).
        step: grid step (density) of the sweep.
    """

    MODES = ("weights", "reference")

    def __init__(self, studio, *, sweep: bool = True, step: float = front.DEFAULT_STEP, delay_s: float = 0.0):
        self.studio = studio
        self.auto = bool(sweep)
        self.step = float(step)
        self.mode = "weights"
        self.reference: tuple[float, float, float] | None = None
        self.nearest: dict | None = None
        """While a slider moves: ``{"name", "weights" (its own), "requested", "at"}`` of the shown point."""
        self.hv_history: list[tuple[int, float]] = []
        """(number of feasible points, hypervolume) after each change of the computed set."""
        self.status: SweepStatus | None = None
        self.nearest_lookup_s: float = float("nan")
        self._swept_for: _SweptFor | None = None
        self._meta: dict[str, dict[int, dict]] = {}
        self._lock = threading.RLock()
        self._last_nearest = -1e9
        self._pending_weights: tuple | None = None
        self._nearest_timer: threading.Timer | None = None
        self.sweep = FrontSweep(studio.jobs, studio.store, on_point=self._on_point)
        studio.subscribe(self._on_change)
        if delay_s > 0:
            timer = threading.Timer(delay_s, self._on_change, args=(set(),))
            timer.daemon = True
            timer.start()
        else:
            self._on_change(set())

    # ------------------------------------------------------------------ sweep
    def _on_change(self, parts: set[str]) -> None:
        """A change of the studio's state: start the sweep once per (problem, plan, step, ρ)."""
        if not self.auto:
            return
        s = self.studio.state
        with s.lock:
            plan, rho = s.plan, s.rho
            ident = _SweptFor(s.problem_key, plan, self.step, round(rho, 12))
        if plan is None or not self.studio._compiled(plan.preset):
            return
        with self._lock:
            if ident.same(self._swept_for):
                return
            self._swept_for = ident
        try:
            self.start_sweep()
        except RuntimeError:  # the studio is closing: its job manager is shut down
            log.debug("front sweep not started: the job manager is shut down")

    def start_sweep(self, step: float | None = None) -> SweepStatus | None:
        """(Re)start the sweep of the current plan at the slider's ρ, nearest-first from the slider's w."""
        if step is not None:
            front.divisions(step)  # validates: 1/m
            self.step = float(step)
        s = self.studio.state
        with s.lock:
            plan, weights, rho = s.plan, s.weights, s.rho
            self._swept_for = _SweptFor(s.problem_key, plan, self.step, round(rho, 12))
        if plan is None:
            return None
        self.status = self.sweep.start(
            plan, weights=weights, rho=rho, step=self.step, on_finished=lambda _st: self.studio.notify("front")
        )
        self._record_hv()
        self.studio.notify("front", "status")
        return self.status

    def set_auto(self, on: bool) -> None:
        self.auto = bool(on)
        if not on:
            self.studio.jobs.cancel(("sweep",))
        else:
            with self._lock:
                self._swept_for = None
            self._on_change(set())
        self.studio.notify("front")

    def _on_point(self, key: str, point_id: int, payload: dict, trajectory: dict) -> None:
        st = self.studio
        self._remember(key, point_id, payload)
        if not st._is_current(key):
            return
        name = f"point-{point_id}"
        with st.state.lock:
            st.state.points[name] = StageResult.from_payload(payload, point_id=point_id)
            st.state.set_trajectory(name, trajectory)
        self._record_hv()
        st.notify("points", "scene", "plots", "front")

    def _extra(self, key: str) -> dict[int, dict]:
        """``front`` and ``reference`` entries of the stored point payloads of ``key`` (read once per key)."""
        with self._lock:
            if key in self._meta:
                return self._meta[key]
        meta = {}
        try:
            for p in self.studio.store.list_points(key):
                meta[int(p["id"])] = {k: p[k] for k in ("front", "reference") if k in p}
        except Exception as exc:  # noqa: BLE001 - a store problem shows elsewhere; the front shows w only
            log.warning("reading the front's point details failed: %s", exc)
        with self._lock:
            return self._meta.setdefault(key, meta)

    def _remember(self, key: str, point_id: int, payload: dict) -> None:
        extra = self._extra(key)
        with self._lock:
            extra[int(point_id)] = {k: payload[k] for k in ("front", "reference") if k in payload}

    def points(self) -> list[front.FrontPoint]:
        """The computed front of the current problem (stages and points, with evaluation medians)."""
        s = self.studio.state
        with s.lock:
            key = s.problem_key
            stages = dict(s.stages)
            payloads = [{**p.to_payload(), "id": p.point_id} for p in s.points.values()]
            evaluations = dict(s.evaluations)
        extra = self._extra(key)
        for p in payloads:
            p.update(extra.get(p["id"], {}))
        return computed_front(stages, payloads, evaluations)

    def _record_hv(self) -> None:
        s = self.studio.state
        with s.lock:
            plan = s.plan
        if plan is None:
            return
        pts = [p for p in self.points() if p.feasible]
        hv = front.front_hypervolume(pts, plan.utopia, plan.nadir)
        with self._lock:
            if not self.hv_history or self.hv_history[-1] != (len(pts), hv):
                self.hv_history.append((len(pts), hv))

    def hypervolume(self) -> float:
        s = self.studio.state
        with s.lock:
            plan = s.plan
        return float("nan") if plan is None else front.front_hypervolume(self.points(), plan.utopia, plan.nadir)

    # ------------------------------------------------------------------ instant slider
    def on_weights(self, weights) -> str | None:
        """A weight slider moved: select the nearest computed point (marked), reorder the sweep.

        The first move of a drag shows its nearest point at once; later moves within
        :data:`NEAREST_INTERVAL_S` are coalesced into one trailing update (latest wins), so a drag
        redraws the scene and plots a few times a second, not once per slider step. The exact point
        follows from the studio's debounced ``request_point``. Returns the name shown now, or ``None``.
        """
        t0 = time.perf_counter()
        with self.studio.state.lock:
            if self.studio.state.plan is None:
                return None
        self.sweep.prioritise(weights)
        now = time.monotonic()
        with self._lock:
            self._pending_weights = tuple(weights)
            wait = self._last_nearest + NEAREST_INTERVAL_S - now
            if wait > 0:
                if self._nearest_timer is None:
                    self._nearest_timer = threading.Timer(wait, self._trailing_nearest)
                    self._nearest_timer.daemon = True
                    self._nearest_timer.start()
                return None
            self._last_nearest = now
        name = self._show_nearest(tuple(weights))
        self.nearest_lookup_s = time.perf_counter() - t0
        return name

    def _trailing_nearest(self) -> None:
        with self._lock:
            self._nearest_timer = None
            weights = self._pending_weights
            self._last_nearest = time.monotonic()
        if weights is not None:
            self._show_nearest(weights)

    def _show_nearest(self, weights) -> str | None:
        s = self.studio.state
        with s.lock:
            rho = s.rho
            if not front.same_weights(s.weights, weights):
                return None  # the slider moved on (or an exact point was requested) meanwhile
        best = front.nearest_point([p for p in self.points() if p.reference is None], weights, rho)
        if best is None:
            return None
        with s.lock:
            if not front.same_weights(s.weights, weights):
                return None
            changed = s.selected != best.name
            s.selected, s.selected_by_user = best.name, True
            self.nearest = {
                "name": best.name,
                "weights": best.weights,
                "requested": tuple(weights),
                "at": time.monotonic(),
            }
        # light: the 3-D scene and the status line follow at once; the plots and tables (plotly
        # figures re-rendered in the browser) follow with the exact point, so a drag stays fluid
        self.studio.notify("front", *(("scene", "status") if changed else ()))
        return best.name

    def clear_nearest(self) -> None:
        with self.studio.state.lock:
            self.nearest = None

    # ------------------------------------------------------------------ reference point
    def set_mode(self, mode: str) -> None:
        if mode not in self.MODES:
            raise PresetError(f"front mode: {mode!r} is not allowed; expected one of {self.MODES}")
        self.mode = mode
        self.studio.notify("front")

    def set_reference(self, index: int, value: float, *, debounce_s: float = REFERENCE_DEBOUNCE_S) -> bool:
        """Move aspiration level ``index`` (objective units); computes the reference point when it rests."""
        s = self.studio.state
        with s.lock:
            plan = s.plan
        if plan is None:
            return False
        q = list(self.reference if self.reference is not None else self.default_reference())
        q[int(index)] = float(value)
        self.reference = tuple(q)
        self.studio.notify("front")
        return self.request_reference(self.reference, debounce_s=debounce_s)

    def default_reference(self) -> tuple[float, float, float]:
        """The middle of utopia and nadir."""
        with self.studio.state.lock:
            plan = self.studio.state.plan
        return tuple(float(v) for v in 0.5 * (np.asarray(plan.utopia) + np.asarray(plan.nadir)))

    def request_reference(self, reference=None, *, debounce_s: float = 0.0) -> bool:
        """Compute the achievement-function point of ``reference`` (default: the current aspiration levels)."""
        st = self.studio
        with st.state.lock:
            plan, problem, key, rho = st.state.plan, st.state.problem, st.state.problem_key, st.state.rho
        if plan is None:
            st._fail("Plan first: a reference point needs the utopia and nadir of a finished plan.")
            return False
        try:
            q = front.validate_reference(
                self.default_reference() if reference is None else reference, plan.utopia, plan.nadir
            )
        except PresetError as exc:
            st._fail(str(exc))
            return False
        self.reference = tuple(float(v) for v in q)
        label = "reference point q=(" + ", ".join(f"{v:.3g}" for v in q) + ")"

        def on_done(result: dict) -> None:
            if result["status"] in ("cancelled", "error"):
                if result["status"] == "error" and st._is_current(key):
                    st._fail(result["message"])
                return
            point_id = st.store.add_point(key, result["stage"])
            name = f"point-{point_id}"
            st.store.put_blob(key, f"traj-{name}", result["trajectory"])
            if not st._is_current(key):
                return
            stage = StageResult.from_payload(result["stage"], point_id=point_id)
            self._remember(key, point_id, result["stage"])
            with st.state.lock:
                st.state.points[name] = stage
                st.state.set_trajectory(name, result["trajectory"])
                st.state.selected, st.state.selected_by_user = name, True
                feasible = "" if stage.result.ok else f" — {stage.result.status}: {stage.result.message}"
                st.state.message = f"Reference point → Point {point_id}{feasible}"
            self._record_hv()
            st.notify("points", "selection", "scene", "plots", "status", "front")
            st.request_evaluations()

        def build() -> JobSpec:
            stages = {n: s.to_payload() for n, s in plan.stages.items()}
            points = st.store.list_points(key)
            return JobSpec(
                run_reference_point,
                (problem.to_dict(), stages, points, tuple(q), rho),
                label=label,
                on_done=on_done,
                on_error=st._fail,
            )

        st.jobs.submit("point", build, debounce_s=debounce_s, label=label)
        return True

    # ------------------------------------------------------------------ export
    def csv_text(self) -> str:
        """The front CSV of the current problem (every computed point, feasibility, medians)."""
        s = self.studio.state
        with s.lock:
            plan, key = s.plan, s.problem_key
        return front.write_front_csv(
            self.points(),
            problem_key=key,
            utopia=None if plan is None else plan.utopia,
            nadir=None if plan is None else plan.nadir,
        )

    def evaluate_front(self) -> int:
        """Tracking and estimation of every feasible front point without an evaluation (one job)."""
        st = self.studio
        with st.state.lock:
            problem, key = st.state.problem, st.state.problem_key
            items = {
                n: np.asarray(p.z) for n, p in st.state.points.items() if n not in st.state.evaluations and p.result.ok
            }
        if not items:
            return 0

        def put(name: str, payload: dict) -> None:
            st.store.put_blob(key, f"eval-{name}", payload)
            if st._is_current(key):
                with st.state.lock:
                    st.state.set_evaluation(name, payload)
                st.notify("plots", "front")

        def on_message(msg: WorkerMessage) -> None:
            if isinstance(msg, EvaluationReady):
                put(msg.name, msg.payload)

        st.jobs.run(
            JobSpec(
                worker_fns.run_evaluations,
                (problem.to_dict(), items),
                label=f"evaluate {len(items)} front points",
                on_message=on_message,
                on_error=st._fail,
            ),
            kind="front-evaluation",
        )
        return len(items)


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
        status = sweep.start(plan, weights=pipeline.COP_WEIGHTS, rho=rho, step=step)

        def report() -> SweepStatus:
            snap = jobs.sweep_status()
            if progress is not None:
                pts = computed_front(plan.stages, store.list_points(key))
                progress(snap, front.front_hypervolume(pts, plan.utopia, plan.nadir))
            return snap

        while jobs.is_busy("sweep"):
            report()
            time.sleep(poll_s)
        status = report()
        if sweep.errors:
            log.warning("front sweep: %s", "; ".join(sweep.errors))
        if evaluate:
            _evaluate_stored(jobs, plan, store, progress=progress, poll_s=poll_s)
            status = jobs.last_sweep if status is None else status
    finally:
        jobs.shutdown()
    evaluations = {}
    for name in store.list_blobs(key, "eval-"):
        payload = store.get_blob(key, name)
        if payload is not None:
            evaluations[name[len("eval-") :]] = payload
    return computed_front(plan.stages, store.list_points(key), evaluations), status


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
