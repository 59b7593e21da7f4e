"""The dashboard's actions: every user request, and the state, jobs and store they act on.

:class:`Studio` owns the server-wide :class:`~cop_app.app.state.AppState`, the
:class:`~cop_app.app.jobs.JobManager` and the :class:`~cop_app.io.store.ResultStore`. A user action
(plan, compute a point, select, cancel, change preset or target) is one method; numerical work is
submitted to the worker pool as one of the studio's jobs (:mod:`cop_app.app.studio_jobs`), whose
callbacks write the store (only this process writes it) and then the state, and finally tell the
listeners (the drawing thread) which parts of the page changed.

Loading a problem (start, preset or target change) reads everything computed before from the
store (:mod:`cop_app.app.loading`); what is still missing then (the plan's reassembly, nominal
flights, evaluations) is requested from the workers.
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
from cop_app.app.job import JobEvent, JobSpec
from cop_app.app.jobs import JobManager
from cop_app.app.loading import DEFAULT_SELECTION, compiled, read_problem
from cop_app.app.state import (
    PARTS,
    RHO_LOG10_RANGE,
    AppState,
    JobStatus,
    infeasible_reason,
    simplex_rescale,
)
from cop_app.app.studio_jobs import EVALUATIONS, TRAJECTORIES, ItemKind, ItemsJob, PlanJob, PointJob
from cop_app.app.target import parse_target
from cop_app.config import PresetError, available_presets, load_preset
from cop_app.evaluation.plots import kind_label
from cop_app.io.store import ResultStore, StoreError
from cop_app.planning import tchebycheff
from cop_app.planning.pipeline import STAGES
from cop_app.vocabulary import JobState

log = logging.getLogger(__name__)

WARM_UP_DELAY_S = 4.0
"""Workers are started this long after the server (a page load needs the CPUs first)."""
AUTO_DEBOUNCE_S = 1.0
"""A weight or ρ change computes a point once the slider rested this long (coalesces a drag: on two
busy cores a drag's updates reached the server up to 0.7 s apart, and 0.6 s started four points)."""
TICK_S = 1.0
"""While a job runs, the status (its elapsed time) is redrawn this often."""


Listener = Callable[[set[str]], None]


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
        self.state: AppState = read_problem(self.store, load_preset(preset), None, previous=None)
        self._after_load()
        self._warm_timer: threading.Timer | None = None
        self._closed = threading.Event()
        self._ticker = threading.Thread(target=self._tick, name="cop-status-tick", daemon=True)
        self._ticker.start()
        if warm_up:  # later, so that spawning the workers does not compete with the first page load
            self._warm_timer = threading.Timer(WARM_UP_DELAY_S, self._warm_up, args=(workers,))
            self._warm_timer.daemon = True
            self._warm_timer.start()
        from cop_app.app.front_navigator import FrontNavigator  # front (issue 13)

        self.front = FrontNavigator(self, sweep=front_sweep, delay_s=WARM_UP_DELAY_S if warm_up else 0.0)  # front

    def _warm_up(self, workers: int) -> None:
        """Start the pool's processes and load the compiled flight in each (no job waits for it).

        Submitted together: the pool spawns a process for a job unless one sits idle, and none has
        finished a job yet, so each warm-up gets its own process. (Staggered submissions let a
        quick first warm-up finish in time to take the second: one process on a quiet machine.)
        """
        with self.state.lock:
            problem = self.state.problem.to_dict()
        for _ in range(workers):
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
            new = read_problem(self.store, preset, target, previous=self.state)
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
            self.fail(str(exc))
            return str(exc)
        with self.state.lock:
            for table in (self.state.points, self.state.trajectories, self.state.evaluations):
                table.pop(name, None)
            self.state.shown.discard(name)
            if self.state.selected == name:
                self.state.selected = next((n for n in DEFAULT_SELECTION if n in self.state.stages), None)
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
    def is_current(self, key: str) -> bool:
        """Whether ``key`` is still the loaded problem (a job's results for another one only go to the store)."""
        with self.state.lock:
            return self.state.problem_key == key

    def fail(self, text: str) -> None:
        """Show ``text`` as the error (a refused request, a failed job)."""
        with self.state.lock:
            self.state.error = text
        self.notify("status", "error")

    def request_plan(self) -> None:
        """The full pipeline for the current problem (stages in the store are not recomputed)."""
        compiling = not compiled(self.state.problem)
        with self.state.lock:
            problem, key = self.state.problem, self.state.problem_key
            self.state.error = ""
            self.state.compiling = compiling
            if self.state.plan is None:
                self.state.message = "Planning: each stage is stored as soon as it finishes."
        self.notify("status")
        job = PlanJob(self, problem, key)
        self.jobs.submit("plan", job.build, label=f"plan {problem.name}")

    def request_point(self, weights=None, rho: float | None = None, *, debounce_s: float = 0.0) -> bool:
        """A (w, ρ) Pareto point from the finished plan (default: the current sliders). False if refused."""
        with self.state.lock:
            plan, problem, key = self.state.plan, self.state.problem, self.state.problem_key
            w = self.state.weights if weights is None else tuple(float(v) for v in weights)
            r = self.state.rho if rho is None else float(rho)
        if plan is None:
            self.fail("Plan first: a Pareto point needs the utopia and nadir of a finished plan.")
            return False
        try:
            w = tuple(float(v) for v in tchebycheff.validate_weights(w))
            r = tchebycheff.validate_rho(r)
        except PresetError as exc:
            self.fail(str(exc))
            return False
        label = f"point w=({w[0]:.2f}, {w[1]:.2f}, {w[2]:.2f}) ρ={r:.1e}"

        label = f"point w=({w[0]:.2f}, {w[1]:.2f}, {w[2]:.2f}) ρ={r:.1e}"
        job = PointJob(self, plan, problem, key, w, r, label)
        with self.state.lock:
            self.state.error = ""
        self.jobs.submit("point", job.build, debounce_s=debounce_s, label=label)
        return True

    def request_trajectories(self) -> None:
        """Nominal flights of every known trajectory that has none yet."""
        self._request_items(TRAJECTORIES)

    def request_evaluations(self) -> None:
        """Tracking and estimation evaluations of the compared trajectories that have none yet."""
        self._request_items(EVALUATIONS)

    def _request_items(self, items: ItemKind) -> None:
        with self.state.lock:
            problem, key = self.state.problem, self.state.problem_key
        job = ItemsJob(self, items, problem, key)
        with self.state.lock:
            if not items.missing(self.state):
                return
        self.jobs.submit(items.kind, job.build, label=items.kind)

    def request_export(self, name: str, fmt: str, deliver: Callable[[str, bytes], None]) -> bool:
        """The file of trajectory ``name`` in ``fmt`` ("csv" or "poly"), delivered to ``deliver``."""
        from cop_app.io.export import FORMATS

        if fmt not in FORMATS:
            self.fail(f"export: format {str(fmt)[:20]!r} is not allowed; expected one of {', '.join(FORMATS)}")
            return False
        with self.state.lock:
            result, problem = self.state.result_of(name), self.state.problem
        if result is None:
            self.fail(f"export: no trajectory {name!r}")
            return False
        reason = infeasible_reason(result)
        if reason:
            self.fail(f"export: {kind_label(name)} is not a usable plan ({reason}); select a feasible one")
            return False
        self.jobs.run(
            JobSpec(
                worker_fns.run_export,
                (problem.to_dict(), np.asarray(result.z), fmt, name),
                label=f"export {name}",
                on_done=lambda r: self._export_done(name, r, deliver),
                on_error=self.fail,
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
