"""Worker functions of the dashboard: top-level, plain picklable arguments, plain results.

Each runs in a process of the job manager's spawn-context pool (:mod:`cop_app.app.jobs`), which
calls it as ``fn(*args, cancel=cancel, emit=emit)``: ``cancel()`` is true once the user pressed
Cancel (cooperative: passed on to the optimiser), ``emit(message)`` relays a
:data:`~cop_app.app.messages.WorkerMessage` to the server (progress, and each partial result as
soon as it exists). Workers never write the result store:
they return (and emit) payloads, and the server process stores them.

A :class:`MemoryStore` stands in for the store inside a worker: it answers ``pipeline.plan`` and
``pipeline.pareto_point`` from the stage and point payloads the server sent along, so a worker
rebuilds a finished plan without recomputing it, and it relays every newly finished stage.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from cop_app.app import messages
from cop_app.config import Preset, preset_from_dict
from cop_app.planning import pipeline
from cop_app.planning.optimize import Cancelled

Emit = Callable[[messages.WorkerMessage], None]

MC_FLIGHTS = 5
"""Perturbed flights drawn around each trajectory (the first of the evaluation's seeded draws)."""
PROGRESS_INTERVAL_S = 0.1
"""Progress messages of one stage are relayed at most this often (stage ends always)."""


class MemoryStore:
    """The part of :class:`cop_app.io.store.ResultStore` that the pipeline uses, in memory.

    Args:
        stages: stage payloads already known (name -> ``StageResult.to_payload()``).
        points: user point payloads (with ``"id"``), used to warm-start new points.
        on_stage: called with each stage the pipeline finishes here (``put_stage``).
    """

    def __init__(self, stages=None, points=None, on_stage: Callable[[str, dict], None] | None = None):
        self.stages = dict(stages or {})
        self.points = list(points or [])
        self.on_stage = on_stage

    def put_problem(self, key, preset) -> None:  # noqa: D102 - the server records problems
        pass

    def get_stage(self, key, stage):
        return self.stages.get(stage)

    def put_stage(self, key, stage, payload) -> None:
        self.stages[stage] = payload
        if self.on_stage is not None:
            self.on_stage(stage, payload)

    def list_points(self, key):
        return list(self.points)

    def add_point(self, key, payload):
        return None  # the server assigns ids when it stores the point


def _throttled(emit: Emit) -> Callable[[str, int, float], None]:
    """A ``pipeline`` progress callback relaying at most every PROGRESS_INTERVAL_S per stage."""
    last: dict[str, float] = {}

    def progress(stage: str, evaluation_index: int, cost: float) -> None:
        now = time.monotonic()
        if evaluation_index == -1 or now - last.get(stage, 0.0) >= PROGRESS_INTERVAL_S:
            last[stage] = now
            emit(messages.Progress(stage, int(evaluation_index), float(cost)))

    return progress


def trajectory_payload(problem: Preset, z) -> dict:
    """What the 3-D view draws of one trajectory: its nominal flight and a few perturbed flights.

    The server reads it as a :class:`~cop_app.app.messages.Trajectory` (``from_payload``); the
    dict is what crosses the process boundary and what the store keeps.

    Returns:
        ``t`` (N+1,) s; ``r`` (N+1, 3) m and ``q_wxyz`` (N+1, 4) body→world of the nominal closed
        loop; ``r_ref`` (N+1, 3) m reference; ``pi_norm`` (N+1,) m ‖Π_r D‖_F (position
        sensitivity per unit relative parameter change); ``lambda_min`` (W,) and ``t_windows``
        (W,) s per E2LOG window; ``F`` (3,); ``mc_r`` (K, N+1, 3) m flights at
        ``p_c (1 + mc_delta)``, ``mc_delta`` (K, 2), drawn at level ``mc_level`` (the preset's
        largest evaluation level).
    """
    from cop_app.core.flight import get_flight
    from cop_app.evaluation import monte_carlo as evaluation

    z = np.asarray(z, dtype=float)
    start = np.asarray(problem.trajectory.start, dtype=float)
    target = problem.trajectory.resolved_target()
    nominal = get_flight(problem).nominal(z, start, target)
    level = float(max(problem.evaluation.levels))
    delta = evaluation.perturbations(problem, level)[:MC_FLIGHTS]
    p_nominal = problem.vehicle.p_nominal
    mc = [evaluation.true_flight(problem, z, target, p_nominal * (1.0 + d))["Z"][0:3].T for d in delta]
    Z = nominal["Z"]
    return {
        "t": nominal["t"],
        "r": Z[0:3].T.copy(),
        "q_wxyz": Z[6:10].T.copy(),
        "r_ref": nominal["REF"][0:3].T.copy(),
        "pi_norm": nominal["pi_norm"],
        "lambda_min": nominal["lambda_min"],
        "t_windows": nominal["t_windows"],
        "F": nominal["F"],
        "mc_r": np.asarray(mc, dtype=float).reshape(len(mc), Z.shape[1], 3),
        "mc_delta": np.asarray(delta, dtype=float),
        "mc_level": level,
    }


# -------------------------------------------------------------------------------------- jobs
def warmup(problem_dict: dict, *, cancel, emit) -> dict:
    """Import the numerics and load the compiled flight of ``problem_dict`` if it is cached.

    Never builds a library (a build takes a minute; the first real job does it).
    """
    from cop_app.core.flight import FlightStructure, get_flight, library_paths

    t0 = time.perf_counter()
    problem = preset_from_dict(problem_dict)
    cached = all(p.is_file() for p in library_paths(FlightStructure(problem).structure_key()).values())
    if cached:
        get_flight(problem)
    return {"status": "ok", "loaded": cached, "seconds": time.perf_counter() - t0}


def run_plan(problem_dict: dict, cached_stages: dict, have_trajectories: list, *, cancel, emit) -> dict:
    """The whole pipeline for one problem (``pipeline.plan``), answering known stages from memory.

    Emits :class:`~cop_app.app.messages.Progress`, a ``StageFinished`` for every stage finished
    here (cancelled stages excluded) and a ``TrajectoryReady`` for every stage without a
    trajectory in ``have_trajectories``.

    Returns:
        ``{"status": "done" | "cancelled", "stages": {name: payload}, "trajectories": {...},
        "utopia", "nadir", "payoff", "cop_accepted", "computed": [names], "wall_time_s"}``; the
        plan keys only with status "done".
    """
    problem = preset_from_dict(problem_dict)
    have = set(have_trajectories)
    new_stages: dict[str, dict] = {}
    trajectories: dict[str, dict] = {}

    def finished(name: str, payload: dict) -> None:
        if payload["result"]["status"] == "cancelled":
            return
        new_stages[name] = payload
        emit(messages.StageFinished(name, payload))
        if name not in have:
            trajectories[name] = trajectory_payload(problem, payload["result"]["z"])
            have.add(name)
            emit(messages.TrajectoryReady(name, trajectories[name]))

    memory = MemoryStore(stages=cached_stages, on_stage=finished)
    t0 = time.perf_counter()
    try:
        result = pipeline.plan(problem, store=memory, progress=_throttled(emit), cancel=cancel)
    except Cancelled:
        return {"status": "cancelled", "stages": new_stages, "trajectories": trajectories}
    cancelled = any(s.result.status == "cancelled" for s in result.stages.values())
    for name, stage in result.stages.items():  # stages answered from memory without a trajectory
        if name not in have and stage.result.status != "cancelled" and not cancel():
            trajectories[name] = trajectory_payload(problem, stage.z)
            have.add(name)
    out = {"status": "cancelled" if cancelled else "done", "stages": new_stages, "trajectories": trajectories}
    if not cancelled:
        out.update(
            all_stages={n: s.to_payload() for n, s in result.stages.items()},
            utopia=result.utopia,
            nadir=result.nadir,
            payoff=result.payoff,
            cop_accepted=bool(result.cop_accepted),
            wall_time_s=time.perf_counter() - t0,
        )
    return out


def run_point(problem_dict: dict, plan_stages: dict, user_points: list, weights, rho: float, *, cancel, emit) -> dict:
    """One (w, ρ) Pareto point (``pipeline.pareto_point``) of a finished plan, and its trajectory.

    Returns:
        ``{"status": <optimiser status> | "cancelled" | "error", "stage": payload, "trajectory":
        payload, "message": str, "point_id": id of the identical stored point that answered, or None}``.
    """
    from cop_app.config import PresetError

    problem = preset_from_dict(problem_dict)
    memory = MemoryStore(stages=plan_stages, points=user_points)
    try:
        result = pipeline.plan(problem, store=memory)  # every stage is known: nothing is optimised
        stage = pipeline.pareto_point(result, weights, rho, store=memory, progress=_throttled(emit), cancel=cancel)
    except Cancelled:
        return {"status": "cancelled", "message": "cancelled"}
    except PresetError as exc:
        return {"status": "error", "message": str(exc)}
    status = stage.result.status
    if status == "cancelled":
        return {"status": "cancelled", "message": "cancelled"}
    return {
        "status": status,
        "message": stage.result.message,
        "stage": stage.to_payload(),
        "trajectory": trajectory_payload(problem, stage.z),
        "point_id": stage.point_id if stage.from_store else None,  # an identical stored point answered
    }


def run_trajectories(problem_dict: dict, items: dict, *, cancel, emit) -> dict:
    """Trajectories (:func:`trajectory_payload`) of ``items`` (name -> z); emits each one (``TrajectoryReady``)."""
    problem = preset_from_dict(problem_dict)
    out = {}
    for name, z in items.items():
        if cancel():
            return {"status": "cancelled", "trajectories": out}
        out[name] = trajectory_payload(problem, z)
        emit(messages.TrajectoryReady(name, out[name]))
    return {"status": "done", "trajectories": out}


def run_evaluations(problem_dict: dict, items: dict, *, cancel, emit) -> dict:
    """``evaluation.summary`` (tracking at every level, EKF estimation) of ``items`` (name -> z).

    Emits ``EvaluationStarted`` and ``EvaluationReady`` for each one; checks ``cancel`` in between.
    """
    from cop_app.evaluation import (
        monte_carlo as evaluation,  # workers only: the server never imports the EKF and scipy.stats
    )

    problem = preset_from_dict(problem_dict)
    target = problem.trajectory.resolved_target()
    out = {}
    for name, z in items.items():
        if cancel():
            return {"status": "cancelled", "evaluations": out}
        emit(messages.EvaluationStarted(name))
        out[name] = evaluation.summary(problem, np.asarray(z, dtype=float), target)
        emit(messages.EvaluationReady(name, out[name]))
    return {"status": "done", "evaluations": out}


def run_export(problem_dict: dict, z, fmt: str, label: str, *, cancel, emit) -> dict:
    """A trajectory file (``export.export_trajectory``) and the vehicle's feasibility report of it:
    ``{"status", "filename", "data", "report" (text table), "feasible"}``."""
    from cop_app.io import export

    problem = preset_from_dict(problem_dict)
    start = np.asarray(problem.trajectory.start, dtype=float)
    target = problem.trajectory.resolved_target()
    filename, data = export.export_trajectory(problem, np.asarray(z, dtype=float), start, target, fmt=fmt, label=label)
    report = export.feasibility_report(problem, np.asarray(z, dtype=float), start, target)
    return {"status": "done", "filename": filename, "data": data, "report": report.to_text(), "feasible": report.ok}
