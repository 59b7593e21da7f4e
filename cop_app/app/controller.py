"""The dashboard's actions: every user request, and where each job's results go.

:class:`Studio` owns the server-wide :class:`~cop_app.app.state.AppState`, the
:class:`~cop_app.app.jobs.JobManager` and the :class:`~cop_app.io.store.ResultStore`. A user action
(plan, compute a point, select, cancel, change preset or target) is one method; numerical work is
submitted to the worker pool, and its results come back through the job callbacks, which write
the store (only this process writes it) and then the state, and finally tell the listeners
(the drawing thread) which parts of the page changed.

Loading a problem (start, preset or target change) reads everything computed before from the
store: stages, user points, trajectories (blobs ``traj-<name>``) and evaluations (blobs
``eval-<name>``). When every stage is there the plan is rebuilt in-process by
``pipeline.plan(problem, store=store)``, which answers from the store (it only loads the cached
compiled library); otherwise, and for any missing trajectory, a worker does it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterable

import numpy as np

from cop_app.app import workers as worker_fns
from cop_app.app.access import checked_number, checked_target
from cop_app.app.jobs import JobEvent, JobManager, JobSpec
from cop_app.app.messages import (
    EvaluationReady,
    EvaluationStarted,
    Progress,
    StageFinished,
    TrajectoryReady,
    WorkerMessage,
)
from cop_app.app.state import (
    RHO_LOG10_RANGE,
    AppState,
    JobStatus,
    StageProgress,
    point_name,
    simplex_rescale,
)
from cop_app.config import PresetError, available_presets, load_preset
from cop_app.evaluation.plots import kind_label
from cop_app.io.store import ResultStore, StoreError
from cop_app.planning import pipeline, tchebycheff
from cop_app.planning.pipeline import STAGES, PlanResult, StageResult
from cop_app.vocabulary import JobState

log = logging.getLogger(__name__)

WARM_UP_DELAY_S = 4.0
"""Workers are started this long after the server (a page load needs the CPUs first)."""
WARM_UP_STAGGER_S = 0.5
AUTO_DEBOUNCE_S = 1.0
"""A weight or ρ change computes a point once the slider rested this long (coalesces a drag: on two
busy cores a drag's updates reached the server up to 0.7 s apart, and 0.6 s started four points)."""
TICK_S = 1.0
"""While a job runs, the status (its elapsed time) is redrawn this often."""
TARGET_FIELDS = ("x", "y", "z", "yaw")
TARGET_UNITS = ("m", "m", "m", "rad")

PARTS = ("problem", "status", "progress", "points", "selection", "scene", "plots", "weights", "error")
"""Parts of the page a change can concern (the listeners redraw only those)."""

Listener = Callable[[set[str]], None]


def parse_target(texts, box_low, box_high) -> tuple[np.ndarray | None, str]:
    """The target typed in the four fields (x, y, z [m], yaw [rad]), validated against the box.

    Returns ``(target (4,), "")``, or ``(None, error)`` with a one-line error naming the first bad
    field and its allowed range (an empty field, text that is not a number, a value outside the
    admissible box).
    """
    values = []
    for i, (axis, unit, text) in enumerate(zip(TARGET_FIELDS, TARGET_UNITS, texts, strict=True)):
        lo, hi = float(box_low[i]), float(box_high[i])
        allowed = f"allowed [{lo:g}, {hi:g}] {unit}"
        raw = str(text).strip()
        if not raw:
            return None, f"target {axis}: empty; enter a number, {allowed}"
        try:
            v = float(raw)
        except ValueError:
            return None, f"target {axis}: {raw!r} is not a number; {allowed}"
        if not np.isfinite(v):
            return None, f"target {axis}: {raw!r} is not a finite number; {allowed}"
        if not lo <= v <= hi:
            return None, f"target {axis}: {v:g} {unit} is outside the admissible box, {allowed}"
        values.append(v)
    return np.asarray(values, dtype=float), ""


def infeasible_reason(stage: StageResult) -> str:
    """Why a result is no candidate ("" if it is one): status infeasible (the violated envelope
    limits, from the optimiser's message) or another unusable status."""
    res = stage.result
    if res.status == "infeasible":
        return res.message or "infeasible: a flight-envelope limit is violated"
    if not res.ok:
        return f"{res.status}: {res.message}" if res.message else res.status
    return ""


def _trajectory_blob(name: str) -> str:
    return f"traj-{name}"


def _evaluation_blob(name: str) -> str:
    return f"eval-{name}"


class Studio:
    """Server-side application: state, jobs, store, and the actions on them.

    Args:
        preset: preset to load first (a name from ``presets/``).
        workers: processes of the worker pool.
        store: result store file (``None``: :func:`cop_app.io.store.default_store_path`).
        warm_up: start the workers right away and load the compiled flight in them.
    """

    def __init__(
        self,
        preset: str = "demo",
        *,
        workers: int = 2,
        store: str | None = None,
        warm_up: bool = True,
        front_sweep: bool = False,  # front (issue 13): the background sweep of the Pareto front after a plan
    ):
        self.store = ResultStore(store)
        self._initial_preset = preset  # the one preset outside presets/ a client may ask for (by its name)
        self._listeners: list[Listener] = []
        self._listeners_lock = threading.Lock()
        self.jobs = JobManager(workers, on_event=self._on_job_event)
        self.state: AppState = self._read_problem(load_preset(preset), None, previous=None)
        self._after_load()
        self._warm_timer: threading.Timer | None = None
        self._closed = threading.Event()
        self._ticker = threading.Thread(target=self._tick, name="cop-status-tick", daemon=True)
        self._ticker.start()
        if warm_up:  # later, so that spawning the workers does not compete with the first page load
            self._warm_timer = threading.Timer(WARM_UP_DELAY_S, self._warm_up, args=(workers,))
            self._warm_timer.daemon = True
            self._warm_timer.start()
        from cop_app.app.front_sweep import FrontNavigator  # front (issue 13)

        self.front = FrontNavigator(self, sweep=front_sweep, delay_s=WARM_UP_DELAY_S if warm_up else 0.0)  # front

    def _warm_up(self, workers: int) -> None:
        """Start the pool's processes and load the compiled flight in each (no job waits for it).

        Submitted WARM_UP_STAGGER_S apart: each later one finds the earlier worker still busy
        importing, so the pool spawns one process per warm-up.
        """
        with self.state.lock:
            problem = self.state.problem.to_dict()
        for i in range(workers):
            if i:
                time.sleep(WARM_UP_STAGGER_S)
            try:
                self.jobs.run(
                    JobSpec(worker_fns.warmup, (problem,), label="warm-up", on_error=lambda _t: None), "warm-up"
                )
            except RuntimeError:  # already shut down
                return

    def _tick(self) -> None:
        """Redraw the status once a second while a job runs (its elapsed time, the compile note)."""
        while not self._closed.wait(TICK_S):
            with self.state.lock:
                running = any(js.state.active for js in self.state.jobs.values())
            if running:
                self.notify("status")

    # ------------------------------------------------------------------ listeners
    def subscribe(self, listener: Listener) -> None:
        """Call ``listener(parts)`` after every change (from whatever thread made it)."""
        with self._listeners_lock:
            self._listeners.append(listener)

    def notify(self, *parts: str) -> None:
        with self.state.lock:
            self.state.touch()
        with self._listeners_lock:
            listeners = list(self._listeners)
        for listener in listeners:
            try:
                listener(set(parts))
            except Exception:  # noqa: BLE001 - drawing must not break the actions
                log.exception("state listener failed")

    # ------------------------------------------------------------------ loading
    def _read_problem(self, preset, target, previous: AppState | None) -> AppState:
        """A fresh state for ``preset`` at ``target`` with everything the store holds for it."""
        problem = pipeline.problem_for(preset, target)
        key = problem.problem_key()
        state = AppState(
            preset_name=preset.name,
            preset=preset,
            problem=problem,
            problem_key=key,
            target=problem.trajectory.resolved_target(),
        )
        if previous is not None:
            state.lock = previous.lock
            state.weights, state.log10_rho, state.auto_compute = (
                previous.weights,
                previous.log10_rho,
                previous.auto_compute,
            )
            state.shown, state.jobs, state.version = set(previous.shown), previous.jobs, previous.version
        for name in STAGES:
            payload = self._safe(self.store.get_stage, key, name)
            if payload is not None:
                state.stages[name] = StageResult.from_payload(payload)
        for payload in self._safe(self.store.list_points, key) or []:
            state.points[point_name(payload["id"])] = StageResult.from_payload(payload, point_id=payload["id"])
        blobs = set(self._safe(self.store.list_blobs, key) or [])
        for name in state.names():
            if _trajectory_blob(name) in blobs:
                payload = self._safe(self.store.get_blob, key, _trajectory_blob(name))
                if payload is not None:
                    state.set_trajectory(name, payload)
            if _evaluation_blob(name) in blobs:
                payload = self._safe(self.store.get_blob, key, _evaluation_blob(name))
                if payload is not None:
                    state.set_evaluation(name, payload)
        if all(n in state.stages for n in STAGES) and self._compiled(problem):
            try:
                state.plan = pipeline.plan(problem, store=self.store)  # answered from the store
                state.stages.update(state.plan.stages)
            except Exception as exc:  # noqa: BLE001 - shown, and the worker path still works
                log.exception("rebuilding the plan from the store failed")
                state.error = f"could not rebuild the stored plan: {exc}"
        state.selected = next((n for n in ("cop", "sis", "init") if n in state.stages), None)
        if state.points and state.selected is None:
            state.selected = list(state.points)[-1]
        n_points = len(state.points)
        if state.plan is not None:
            state.message = f"Loaded from the store: all {len(STAGES)} stages and {n_points} point(s)."
        elif state.stages:
            state.message = f"{len(state.stages)} of {len(STAGES)} stages in the store: press Plan to finish."
        else:
            state.message = "Nothing computed yet for this problem: press Plan."
        return state

    def _safe(self, fn, *args):
        try:
            return fn(*args)
        except StoreError as exc:
            log.warning("%s", exc)
            return None

    @staticmethod
    def _compiled(problem) -> bool:
        """Whether the compiled flight library of the problem's structure is cached."""
        from cop_app.core.flight import FlightStructure, library_paths

        return all(p.is_file() for p in library_paths(FlightStructure(problem).structure_key()).values())

    def _after_load(self) -> None:
        """Jobs a freshly loaded problem needs: the plan (from memory), trajectories, evaluations."""
        with self.state.lock:
            complete = self.state.plan is not None
            all_stages = all(n in self.state.stages for n in STAGES)
        if all_stages and not complete:
            self.request_plan()  # every stage known: the worker only reassembles the plan
        self.request_trajectories()
        self.request_evaluations()

    def load_problem(self, preset_name: str, target=None) -> str:
        """Switch to a preset (and target; ``None``: the preset's own). Returns an error text or ""."""
        try:
            preset = load_preset(self._preset_source(preset_name))
            if target is not None:
                target = checked_target(target)
            new = self._read_problem(preset, target, previous=self.state)
        except PresetError as exc:
            with self.state.lock:
                self.state.target_error = str(exc)
            self.notify("problem", "error")
            return str(exc)
        with self.state.lock:
            self.state = new
        self.notify(*PARTS)
        self._after_load()
        return ""

    def _preset_source(self, name) -> str:
        """A client may load only a shipped preset, or the one the server started with (by its name)."""
        shipped = available_presets()
        if isinstance(name, str) and name in shipped:
            return name
        initial = self._initial_preset
        if isinstance(name, str) and name in (initial, self._initial_name()):
            return initial
        raise PresetError(f"preset: {str(name)[:40]!r} is not allowed; expected one of {', '.join(shipped)}")

    def _initial_name(self) -> str | None:
        try:
            return load_preset(self._initial_preset).name
        except PresetError:
            return None

    def set_target(self, target) -> str:
        """Plan for a custom target (x, y, z [m], yaw [rad]); returns the validation error or ""."""
        with self.state.lock:
            name = self.state.preset_name
        return self.load_problem(name, target)  # checked (four finite numbers) in load_problem

    def check_target_texts(self, texts) -> tuple[np.ndarray | None, str]:
        """Validate the four target fields as typed; the error (or "") is shown by the problem panel."""
        with self.state.lock:
            t = self.state.preset.trajectory
            target, error = parse_target(texts, t.box_position_low, t.box_position_high)
            changed = self.state.target_error != error
            self.state.target_error = error
        if changed:
            self.notify("problem")
        return target, error

    def apply_target_texts(self, texts) -> str:
        """Apply the typed target if every field is valid; otherwise nothing changes (the error shows)."""
        target, error = self.check_target_texts(texts)
        if target is None:
            return error
        return self.set_target(target)

    # ------------------------------------------------------------------ choices
    def select(self, name: str) -> None:
        with self.state.lock:
            if name not in self.state.names() or name == self.state.selected:
                return
            self.state.selected = name
            self.state.selected_by_user = True
            self.state.message = ""  # it spoke of the previous selection or point
        self.notify("selection", "scene", "plots", "points", "status")
        self.request_evaluations()

    def delete_point(self, name: str) -> str:
        """Delete a user point from the store and the dashboard; returns an error text or ""."""
        with self.state.lock:
            stage = self.state.points.get(name)
            if stage is None or stage.point_id is None:
                return f"delete: {name!r} is not a stored point (only user points can be deleted)"
            point_id = stage.point_id
        try:
            self.store.delete_point(point_id)
        except StoreError as exc:
            self._fail(str(exc))
            return str(exc)
        with self.state.lock:
            for table in (self.state.points, self.state.trajectories, self.state.evaluations):
                table.pop(name, None)
            self.state.shown.discard(name)
            if self.state.selected == name:
                self.state.selected = next((n for n in ("cop", "sis", "init") if n in self.state.stages), None)
                self.state.selected_by_user = False
            self.state.message = f"Deleted {kind_label(name)}."
        self.notify("points", "selection", "scene", "plots", "status")
        return ""

    def set_shown(self, name: str, shown: bool) -> None:
        with self.state.lock:
            if name not in self.state.names() or (name in self.state.shown) == bool(shown):
                return
            (self.state.shown.add if shown else self.state.shown.discard)(name)
        self.notify("scene", "plots", "selection")
        if shown:
            self.request_evaluations()

    def set_weight(self, index: int, value: float) -> tuple[float, float, float]:
        """Move one weight; the others rescale proportionally (simplex). Auto-computes if enabled.

        A weight index outside 0-2 or a value that is not a finite number in [0, 1] is refused: the
        weights stay as they are (and the sliders are redrawn to them).
        """
        try:
            if isinstance(index, bool) or index not in (0, 1, 2):
                raise PresetError(f"weight index: expected 0, 1 or 2, got {index!r}")
            value = checked_number(value, 0.0, 1.0, "weight")
        except PresetError as exc:
            log.warning("refused: %s", exc)
            self.notify("weights")
            with self.state.lock:
                return self.state.weights
        with self.state.lock:
            self.state.weights = simplex_rescale(self.state.weights, index, value)
            weights, auto = self.state.weights, self.state.auto_compute and self.state.plan is not None
        self.notify("weights")
        self.front.on_weights(weights)  # front (issue 13): show the nearest computed point at once
        if auto:
            self.request_point(debounce_s=AUTO_DEBOUNCE_S)
        return weights

    def set_weights(self, weights) -> tuple[float, float, float]:
        """Set all three weights at once (validated on the simplex); no auto-compute."""
        w = tuple(float(v) for v in tchebycheff.validate_weights(weights))
        with self.state.lock:
            self.state.weights = w
        self.notify("weights")
        return w

    def set_log10_rho(self, value: float) -> float:
        """Set log10 ρ (clamped to RHO_LOG10_RANGE); a value that is not a finite number is refused."""
        lo, hi = RHO_LOG10_RANGE
        try:
            value = checked_number(value, -math.inf, math.inf, "log10 rho")
        except PresetError as exc:
            log.warning("refused: %s", exc)
            self.notify("weights")
            with self.state.lock:
                return self.state.rho
        with self.state.lock:
            self.state.log10_rho = float(min(max(value, lo), hi))
            rho, auto = self.state.rho, self.state.auto_compute and self.state.plan is not None
        self.notify("weights")
        if auto:
            self.request_point(debounce_s=AUTO_DEBOUNCE_S)
        return rho

    def set_auto_compute(self, on: bool) -> None:
        with self.state.lock:
            self.state.auto_compute = bool(on)
        self.notify("weights")

    # ------------------------------------------------------------------ jobs
    def _is_current(self, key: str) -> bool:
        with self.state.lock:
            return self.state.problem_key == key

    def _fail(self, text: str) -> None:
        with self.state.lock:
            self.state.error = text
        self.notify("status", "error")

    def request_plan(self) -> None:
        """The full pipeline for the current problem (stages in the store are not recomputed)."""
        compiling = not self._compiled(self.state.problem)
        with self.state.lock:
            problem, key = self.state.problem, self.state.problem_key
            self.state.error = ""
            self.state.compiling = compiling
            if self.state.plan is None:
                self.state.message = "Planning: each stage is stored as soon as it finishes."
        self.notify("status")
        job = _PlanJob(self, problem, key)
        self.jobs.submit("plan", job.build, label=f"plan {problem.name}")

    def request_point(self, weights=None, rho: float | None = None, *, debounce_s: float = 0.0) -> bool:
        """A (w, ρ) Pareto point from the finished plan (default: the current sliders). False if refused."""
        with self.state.lock:
            plan, problem, key = self.state.plan, self.state.problem, self.state.problem_key
            w = self.state.weights if weights is None else tuple(float(v) for v in weights)
            r = self.state.rho if rho is None else float(rho)
        if plan is None:
            self._fail("Plan first: a Pareto point needs the utopia and nadir of a finished plan.")
            return False
        try:
            w = tuple(float(v) for v in tchebycheff.validate_weights(w))
            r = tchebycheff.validate_rho(r)
        except PresetError as exc:
            self._fail(str(exc))
            return False
        label = f"point w=({w[0]:.2f}, {w[1]:.2f}, {w[2]:.2f}) ρ={r:.1e}"

        def on_message(msg: WorkerMessage) -> None:
            if isinstance(msg, Progress) and self._is_current(key):
                with self.state.lock:
                    self.state.progress["point"] = StageProgress(max(msg.evaluation, 0), msg.cost, msg.done)
                self.notify("progress")

        def on_done(result: dict) -> None:
            if result["status"] in ("cancelled", "error"):
                if self._is_current(key):
                    with self.state.lock:
                        if result["status"] == "error":
                            self.state.error = result["message"]
                        else:
                            self.state.message = "Point cancelled."
                        self.state.progress.pop("point", None)
                    self.notify("status", "progress", "error")
                return
            point_id = result.get("point_id") or self.store.add_point(key, result["stage"])
            name = point_name(point_id)
            self.store.put_blob(key, _trajectory_blob(name), result["trajectory"])
            if not self._is_current(key):
                return
            stage = StageResult.from_payload(result["stage"], point_id=point_id)
            with self.state.lock:
                self.state.points[name] = stage
                self.state.set_trajectory(name, result["trajectory"])
                self.state.selected, self.state.selected_by_user = name, True
                self.state.progress.pop("point", None)
                filt = "accepted" if stage.accepted else "rejected"
                self.state.message = f"{kind_label(name)}: {stage.result.status}, {filt} by the posterior filter."
            self.notify("points", "selection", "scene", "plots", "status", "progress")
            self.request_evaluations()

        def build() -> JobSpec:
            stages = {n: s.to_payload() for n, s in plan.stages.items()}
            points = self._safe(self.store.list_points, key) or []
            return JobSpec(
                worker_fns.run_point,
                (problem.to_dict(), stages, points, w, r),
                label=label,
                on_message=on_message,
                on_done=on_done,
                on_error=self._fail,
            )

        with self.state.lock:
            self.state.error = ""
        self.jobs.submit("point", build, debounce_s=debounce_s, label=label)
        return True

    def request_trajectories(self) -> None:
        """Nominal flights of every known trajectory that has none yet."""
        self._request_items(
            "trajectory",
            worker_fns.run_trajectories,
            AppState.missing_trajectories,
            _trajectory_blob,
            "trajectories",
            AppState.set_trajectory,
            ("scene", "selection"),
        )

    def request_evaluations(self) -> None:
        """Tracking and estimation evaluations of the compared trajectories that have none yet."""
        self._request_items(
            "evaluation",
            worker_fns.run_evaluations,
            AppState.missing_evaluations,
            _evaluation_blob,
            "evaluations",
            AppState.set_evaluation,
            ("plots", "status"),
        )

    def _request_items(self, kind, fn, missing, blob_name, attr, store_in, parts) -> None:
        with self.state.lock:
            problem, key = self.state.problem, self.state.problem_key
        done: set[str] = set()

        def put(name: str, payload: dict) -> None:
            if name in done:
                return
            done.add(name)
            self.store.put_blob(key, blob_name(name), payload)
            if self._is_current(key):
                with self.state.lock:
                    store_in(self.state, name, payload)
                    self.state.progress.pop(kind, None)
                self.notify(*parts)

        def on_message(msg: WorkerMessage) -> None:
            if isinstance(msg, EvaluationStarted) and self._is_current(key):
                with self.state.lock:
                    self.state.jobs[kind] = JobStatus(JobState.RUNNING, kind_label(msg.name))
                self.notify("status")
            elif isinstance(msg, TrajectoryReady | EvaluationReady):
                put(msg.name, msg.payload)

        def on_done(result: dict) -> None:
            for name, payload in result.get(attr, {}).items():
                put(name, payload)

        def build() -> JobSpec | None:
            if not self._is_current(key):
                return None
            with self.state.lock:
                items = {n: np.asarray(z) for n, z in missing(self.state).items()}
            if not items:
                return None
            return JobSpec(
                fn,
                (problem.to_dict(), items),
                label=f"{kind}: {', '.join(map(kind_label, items))}",
                on_message=on_message,
                on_done=on_done,
                on_error=self._fail,
            )

        with self.state.lock:
            if not missing(self.state):
                return
        self.jobs.submit(kind, build, label=kind)

    def request_export(self, name: str, fmt: str, deliver: Callable[[str, bytes], None]) -> bool:
        """The file of trajectory ``name`` in ``fmt`` ("csv" or "poly"), delivered to ``deliver``."""
        from cop_app.io.export import FORMATS

        if fmt not in FORMATS:
            self._fail(f"export: format {str(fmt)[:20]!r} is not allowed; expected one of {', '.join(FORMATS)}")
            return False
        with self.state.lock:
            result, problem = self.state.result_of(name), self.state.problem
        if result is None:
            self._fail(f"export: no trajectory {name!r}")
            return False
        reason = infeasible_reason(result)
        if reason:
            self._fail(f"export: {kind_label(name)} is not a usable plan ({reason}); select a feasible one")
            return False
        self.jobs.run(
            JobSpec(
                worker_fns.run_export,
                (problem.to_dict(), np.asarray(result.z), fmt, name),
                label=f"export {name}",
                on_done=lambda r: self._export_done(name, r, deliver),
                on_error=self._fail,
            ),
            kind="export",
        )
        return True

    def _export_done(self, name: str, r: dict, deliver: Callable[[str, bytes], None]) -> None:
        """Deliver an exported file and keep its feasibility report for the export panel."""
        verdict = "feasible" if r.get("feasible") else "NOT feasible"
        with self.state.lock:
            vehicle = self.state.problem.vehicle.airframe if self.state.problem is not None else "vehicle"
            self.state.export_report = f"{kind_label(name)} on the {vehicle}: {verdict}\n{r.get('report', '')}"
        self.notify("export")
        deliver(r["filename"], r["data"])

    def cancel(self, kinds: Iterable[str] | None = ("plan", "point", "evaluation", "trajectory", "sweep")) -> list[str]:
        """Cooperative cancel of the running jobs and drop of the waiting requests."""
        hit = self.jobs.cancel(None if kinds is None else tuple(kinds))
        with self.state.lock:
            self.state.message = "Cancelling: " + ", ".join(hit) if hit else "Nothing to cancel."
        self.notify("status")
        return hit

    # ------------------------------------------------------------------ job events
    def _on_job_event(self, event: JobEvent) -> None:
        if event.kind in ("warm-up", "direct"):
            return
        with self.state.lock:
            if event.what == JobState.POOL_REPLACED:
                self.state.message = "A worker process died; the worker pool was restarted."
            elif event.kind != "pool":
                previous = self.state.jobs.get(event.kind)
                started = (
                    time.monotonic() if event.what == JobState.STARTED or previous is None else previous.started_at
                )
                self.state.jobs[event.kind] = JobStatus(event.what, event.label or event.message, started)
                ended = event.what.ended
                if event.kind == "plan" and ended:
                    self.state.compiling = False
                if event.what == JobState.FAILED:
                    self.state.error = event.message
                if event.kind == "plan" and (ended or event.what == JobState.STARTED):  # no stale "running" rows
                    self.state.progress = {k: v for k, v in self.state.progress.items() if k not in STAGES}
                elif ended:
                    self.state.progress.pop(event.kind, None)
        self.notify("status", "progress", "error" if event.what == JobState.FAILED else "status")

    def close(self) -> None:
        """Stop the workers and close the store."""
        self._closed.set()
        if self._warm_timer is not None:
            self._warm_timer.cancel()
        self.jobs.shutdown()
        self.store.close()


class _PlanJob:
    """One plan request: what its worker needs when it starts, and where each result goes (the
    store first, then the state while the problem is still the current one)."""

    def __init__(self, studio: Studio, problem, key: str):
        self.studio, self.problem, self.key = studio, problem, key
        self.written: set[tuple[str, str]] = set()
        """("stage" | "traj", name) already delivered by a message (the final result repeats them)."""

    def build(self) -> JobSpec:
        """The job, from what the store holds when it starts (finished stages, drawn trajectories)."""
        st, key = self.studio, self.key
        cached = {n: p for n in STAGES if (p := st._safe(st.store.get_stage, key, n)) is not None}
        blobs = set(st._safe(st.store.list_blobs, key, "traj-") or [])
        have = [n for n in STAGES if _trajectory_blob(n) in blobs]
        st.store.put_problem(key, self.problem.to_dict())
        return JobSpec(
            worker_fns.run_plan,
            (self.problem.to_dict(), cached, have),
            label=f"plan {self.problem.name}",
            on_message=self.on_message,
            on_done=self.on_done,
            on_error=st._fail,
        )

    def on_message(self, msg: WorkerMessage) -> None:
        st = self.studio
        if isinstance(msg, Progress) and st._is_current(self.key):
            with st.state.lock:
                st.state.compiling = False  # optimising: the library is built
                st.state.progress[msg.stage] = StageProgress(max(msg.evaluation, 0), msg.cost, msg.done)
            st.notify("progress")
        elif isinstance(msg, StageFinished):
            self.written.add(("stage", msg.name))
            self.put_stage(msg.name, msg.payload)
        elif isinstance(msg, TrajectoryReady):
            self.put_trajectory(msg.name, msg.payload)

    def put_stage(self, name: str, payload: dict) -> None:
        st = self.studio
        st.store.put_stage(self.key, name, payload)
        if st._is_current(self.key):
            with st.state.lock:
                st.state.stages[name] = StageResult.from_payload(payload)
                if not st.state.selected_by_user and (st.state.selected is None or name == "cop"):
                    st.state.selected = name  # follow the plan: INIT first, COP when it is there
            st.notify("points", "progress", "scene", "plots", "selection")

    def put_trajectory(self, name: str, payload: dict) -> None:
        if ("traj", name) in self.written:
            return
        self.written.add(("traj", name))
        st = self.studio
        st.store.put_blob(self.key, _trajectory_blob(name), payload)
        if st._is_current(self.key):
            with st.state.lock:
                st.state.set_trajectory(name, payload)
            st.notify("scene", "selection")

    def on_done(self, result: dict) -> None:
        """Stages and trajectories the messages did not bring, then the plan (or the cancel note)."""
        st = self.studio
        for name, payload in result.get("stages", {}).items():
            if ("stage", name) not in self.written:
                self.put_stage(name, payload)
        for name, payload in result.get("trajectories", {}).items():
            self.put_trajectory(name, payload)
        if result["status"] != "done":
            if st._is_current(self.key):
                with st.state.lock:
                    st.state.message = "Plan cancelled: finished stages are kept in the store."
                st.notify("status", "progress")
            return
        plan = self.plan_result(result)
        if st._is_current(self.key):
            with st.state.lock:
                st.state.plan = plan
                st.state.stages.update(plan.stages)
                if st.state.selected is None or not st.state.selected_by_user:
                    st.state.selected = "cop"
                verdict = "accepted" if plan.cop_accepted else "rejected"
                st.state.message = f"Plan done in {plan.wall_time_s:.1f} s; COP {verdict} by the posterior filter."
            st.notify(*PARTS)
            st.request_trajectories()
            st.request_evaluations()

    def plan_result(self, result: dict) -> PlanResult:
        """The :class:`PlanResult` of a finished worker result (``run_plan``'s "done" keys)."""
        return PlanResult(
            preset=self.problem,
            problem_key=self.key,
            target=self.problem.trajectory.resolved_target(),
            stages={n: StageResult.from_payload(p) for n, p in result["all_stages"].items()},
            utopia=np.asarray(result["utopia"]),
            nadir=np.asarray(result["nadir"]),
            payoff=np.asarray(result["payoff"]),
            cop_accepted=bool(result["cop_accepted"]),
            wall_time_s=float(result["wall_time_s"]),
        )
