"""The dashboard's side of the live Pareto front: when to sweep, the nearest point, reference points.

:class:`FrontNavigator` (``studio.front``) starts the background sweep
(:class:`~cop_app.app.front_sweep.FrontSweep`) whenever a plan is known and none ran for it yet,
keeps the hypervolume history, shows the nearest computed point while a weight slider moves,
computes reference-point points (:mod:`cop_app.app.front_reference`; kind ``"point"``: latest
request wins, and it pre-empts the sweep), evaluates the front's points and builds the front CSV.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import numpy as np

from cop_app.app import workers as worker_fns
from cop_app.app.front_points import computed_front
from cop_app.app.front_reference import run_reference_point
from cop_app.app.front_sweep import FrontSweep
from cop_app.app.jobs import JobSpec, SweepStatus
from cop_app.app.loading import compiled
from cop_app.app.messages import EvaluationReady, WorkerMessage
from cop_app.config import PresetError
from cop_app.planning import front
from cop_app.planning.pipeline import PlanResult, StageResult

log = logging.getLogger(__name__)

REFERENCE_DEBOUNCE_S = 0.6
"""An aspiration slider computes the reference point once it rested this long."""
NEAREST_INTERVAL_S = 0.25
"""While a weight slider moves, the nearest computed point is re-selected at most this often."""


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
        if plan is None or not compiled(plan.preset):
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
        if not st.is_current(key):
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
            st.fail("Plan first: a reference point needs the utopia and nadir of a finished plan.")
            return False
        try:
            q = front.validate_reference(
                self.default_reference() if reference is None else reference, plan.utopia, plan.nadir
            )
        except PresetError as exc:
            st.fail(str(exc))
            return False
        self.reference = tuple(float(v) for v in q)
        job = _ReferenceJob(self, plan, problem, key, tuple(q), rho)
        st.jobs.submit("point", job.build, debounce_s=debounce_s, label=job.label)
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
            if st.is_current(key):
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
                on_error=st.fail,
            ),
            kind="front-evaluation",
        )
        return len(items)


class _ReferenceJob:
    """One reference-point request: its worker job, and the stored, selected point it yields."""

    def __init__(self, navigator: FrontNavigator, plan: PlanResult, problem, key: str, q: tuple, rho: float):
        self.navigator, self.plan, self.problem, self.key, self.q, self.rho = navigator, plan, problem, key, q, rho
        self.label = "reference point q=(" + ", ".join(f"{v:.3g}" for v in q) + ")"

    def build(self) -> JobSpec:
        """The job, with the stored points of the moment it starts (its warm starts)."""
        st = self.navigator.studio
        stages = {n: s.to_payload() for n, s in self.plan.stages.items()}
        points = st.store.list_points(self.key)
        return JobSpec(
            run_reference_point,
            (self.problem.to_dict(), stages, points, self.q, self.rho),
            label=self.label,
            on_done=self.on_done,
            on_error=st.fail,
        )

    def on_done(self, result: dict) -> None:
        """Store the point and its trajectory; select it if its problem is still the loaded one."""
        nav, st, key = self.navigator, self.navigator.studio, self.key
        if result["status"] in ("cancelled", "error"):
            if result["status"] == "error" and st.is_current(key):
                st.fail(result["message"])
            return
        point_id = st.store.add_point(key, result["stage"])
        name = f"point-{point_id}"
        st.store.put_blob(key, f"traj-{name}", result["trajectory"])
        if not st.is_current(key):
            return
        stage = StageResult.from_payload(result["stage"], point_id=point_id)
        nav._remember(key, point_id, result["stage"])
        with st.state.lock:
            st.state.points[name] = stage
            st.state.set_trajectory(name, result["trajectory"])
            st.state.selected, st.state.selected_by_user = name, True
            feasible = "" if stage.result.ok else f" — {stage.result.status}: {stage.result.message}"
            st.state.message = f"Reference point → Point {point_id}{feasible}"
        nav._record_hv()
        st.notify("points", "selection", "scene", "plots", "status", "front")
        st.request_evaluations()
