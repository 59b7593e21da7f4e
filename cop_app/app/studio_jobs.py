"""The studio's jobs: what each request's worker gets when it starts, and where each result goes.

One object per request of :class:`~cop_app.app.controller.Studio`: :class:`PlanJob` (the full
pipeline), :class:`PointJob` (a (w, ρ) Pareto point of a finished plan) and :class:`ItemsJob`
(the nominal flights, :data:`TRAJECTORIES`, or the tracking and estimation evaluations,
:data:`EVALUATIONS`, of the trajectories that have none yet). Its ``build()`` is handed to
:meth:`~cop_app.app.jobs.JobManager.submit` and returns the :class:`~cop_app.app.job.JobSpec` when
the job starts (so it sees what the store holds then); its ``on_message`` and ``on_done`` receive
the worker's messages (:mod:`cop_app.app.messages`) and result.

Every result goes to the store first (only the server process writes it), then to the state while
the problem is still the current one (``studio.is_current(key)``: the user may have switched
preset or target meanwhile), and finally the studio tells its listeners which parts changed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from cop_app.app import workers as worker_fns
from cop_app.app.job import JobSpec
from cop_app.app.loading import evaluation_blob, safe_read, trajectory_blob
from cop_app.app.messages import (
    EvaluationReady,
    EvaluationStarted,
    Progress,
    StageFinished,
    TrajectoryReady,
    WorkerMessage,
)
from cop_app.app.state import PARTS, AppState, JobStatus, StageProgress, point_name
from cop_app.evaluation.plots import kind_label
from cop_app.planning.pipeline import STAGES, PlanResult, StageResult
from cop_app.vocabulary import JobState

if TYPE_CHECKING:
    from cop_app.app.controller import Studio


class PlanJob:
    """One plan request: what its worker needs when it starts, and where each result goes (the
    store first, then the state while the problem is still the current one)."""

    def __init__(self, studio: Studio, problem, key: str):
        self.studio, self.problem, self.key = studio, problem, key
        self.written: set[tuple[str, str]] = set()
        """("stage" | "traj", name) already delivered by a message (the final result repeats them)."""

    def build(self) -> JobSpec:
        """The job, from what the store holds when it starts (finished stages, drawn trajectories)."""
        st, key = self.studio, self.key
        cached = {n: p for n in STAGES if (p := safe_read(st.store.get_stage, key, n)) is not None}
        blobs = set(safe_read(st.store.list_blobs, key, "traj-") or [])
        have = [n for n in STAGES if trajectory_blob(n) in blobs]
        st.store.put_problem(key, self.problem.to_dict())
        return JobSpec(
            worker_fns.run_plan,
            (self.problem.to_dict(), cached, have),
            label=f"plan {self.problem.name}",
            on_message=self.on_message,
            on_done=self.on_done,
            on_error=st.fail,
        )

    def on_message(self, msg: WorkerMessage) -> None:
        st = self.studio
        if isinstance(msg, Progress) and st.is_current(self.key):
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
        if st.is_current(self.key):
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
        st.store.put_blob(self.key, trajectory_blob(name), payload)
        if st.is_current(self.key):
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
            if st.is_current(self.key):
                with st.state.lock:
                    st.state.message = "Plan cancelled: finished stages are kept in the store."
                st.notify("status", "progress")
            return
        plan = self.plan_result(result)
        if st.is_current(self.key):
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


class PointJob:
    """One (w, ρ) Pareto point of a finished plan: the worker warm-starts from the stored points;
    the result is stored as a user point with its trajectory, selected, then evaluated."""

    def __init__(self, studio: Studio, plan: PlanResult, problem, key: str, weights, rho: float, label: str):
        self.studio, self.plan, self.problem, self.key = studio, plan, problem, key
        self.weights, self.rho, self.label = weights, rho, label

    def build(self) -> JobSpec:
        """The job, with the stored points of the moment it starts (its warm starts)."""
        stages = {n: s.to_payload() for n, s in self.plan.stages.items()}
        points = safe_read(self.studio.store.list_points, self.key) or []
        return JobSpec(
            worker_fns.run_point,
            (self.problem.to_dict(), stages, points, self.weights, self.rho),
            label=self.label,
            on_message=self.on_message,
            on_done=self.on_done,
            on_error=self.studio.fail,
        )

    def on_message(self, msg: WorkerMessage) -> None:
        st = self.studio
        if isinstance(msg, Progress) and st.is_current(self.key):
            with st.state.lock:
                st.state.progress["point"] = StageProgress(max(msg.evaluation, 0), msg.cost, msg.done)
            st.notify("progress")

    def on_done(self, result: dict) -> None:
        """A cancelled or failed point is reported; a computed one is stored, then shown selected."""
        if result["status"] in ("cancelled", "error"):
            self._not_computed(result)
            return
        st, key = self.studio, self.key
        point_id = result.get("point_id") or st.store.add_point(key, result["stage"])
        name = point_name(point_id)
        st.store.put_blob(key, trajectory_blob(name), result["trajectory"])
        if not st.is_current(key):
            return
        stage = StageResult.from_payload(result["stage"], point_id=point_id)
        with st.state.lock:
            st.state.points[name] = stage
            st.state.set_trajectory(name, result["trajectory"])
            st.state.selected, st.state.selected_by_user = name, True
            st.state.progress.pop("point", None)
            filt = "accepted" if stage.accepted else "rejected"
            st.state.message = f"{kind_label(name)}: {stage.result.status}, {filt} by the posterior filter."
        st.notify("points", "selection", "scene", "plots", "status", "progress")
        st.request_evaluations()

    def _not_computed(self, result: dict) -> None:
        st = self.studio
        if not st.is_current(self.key):
            return
        with st.state.lock:
            if result["status"] == "error":
                st.state.error = result["message"]
            else:
                st.state.message = "Point cancelled."
            st.state.progress.pop("point", None)
        st.notify("status", "progress", "error")


@dataclass(frozen=True)
class ItemKind:
    """A per-trajectory job kind: which trajectories it needs, its worker, where its results go."""

    kind: str
    """The job kind (its coalescing slot)."""
    fn: Callable[..., dict]
    """Worker function ``fn(problem_dict, {name: z}, cancel=, emit=)``."""
    missing: Callable[[AppState], dict[str, np.ndarray]]
    """The trajectories of the state that still need it, with their decision vectors."""
    blob_name: Callable[[str], str]
    """Store blob name of one result."""
    result_key: str
    """Key of the worker's final result holding ``{name: payload}``."""
    store_in: Callable[[AppState, str, dict], object]
    """Puts one payload in the state."""
    parts: tuple[str, ...]
    """Parts of the page a new result changes."""


TRAJECTORIES = ItemKind(
    "trajectory",
    worker_fns.run_trajectories,
    AppState.missing_trajectories,
    trajectory_blob,
    "trajectories",
    AppState.set_trajectory,
    ("scene", "selection"),
)
"""Nominal flights of every known trajectory that has none yet."""

EVALUATIONS = ItemKind(
    "evaluation",
    worker_fns.run_evaluations,
    AppState.missing_evaluations,
    evaluation_blob,
    "evaluations",
    AppState.set_evaluation,
    ("plots", "status"),
)
"""Tracking and estimation evaluations of the compared trajectories that have none yet."""


class ItemsJob:
    """One request of an :class:`ItemKind`: each result is delivered once, whether it comes as a
    message (as soon as the worker has it) or in the final result."""

    def __init__(self, studio: Studio, items: ItemKind, problem, key: str):
        self.studio, self.items, self.problem, self.key = studio, items, problem, key
        self.done: set[str] = set()

    def build(self) -> JobSpec | None:
        """The job for what is still missing when it starts (``None``: nothing, or another problem)."""
        st, kind = self.studio, self.items
        if not st.is_current(self.key):
            return None
        with st.state.lock:
            items = {n: np.asarray(z) for n, z in kind.missing(st.state).items()}
        if not items:
            return None
        return JobSpec(
            kind.fn,
            (self.problem.to_dict(), items),
            label=f"{kind.kind}: {', '.join(map(kind_label, items))}",
            on_message=self.on_message,
            on_done=self.on_done,
            on_error=st.fail,
        )

    def put(self, name: str, payload: dict) -> None:
        if name in self.done:
            return
        self.done.add(name)
        st, kind = self.studio, self.items
        st.store.put_blob(self.key, kind.blob_name(name), payload)
        if st.is_current(self.key):
            with st.state.lock:
                kind.store_in(st.state, name, payload)
                st.state.progress.pop(kind.kind, None)
            st.notify(*kind.parts)

    def on_message(self, msg: WorkerMessage) -> None:
        st = self.studio
        if isinstance(msg, EvaluationStarted) and st.is_current(self.key):
            with st.state.lock:
                st.state.jobs[self.items.kind] = JobStatus(JobState.RUNNING, kind_label(msg.name))
            st.notify("status")
        elif isinstance(msg, TrajectoryReady | EvaluationReady):
            self.put(msg.name, msg.payload)

    def on_done(self, result: dict) -> None:
        for name, payload in result.get(self.items.result_key, {}).items():
            self.put(name, payload)
