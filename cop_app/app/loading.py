"""Loading a problem into the dashboard: a fresh :class:`~cop_app.app.state.AppState` from the store.

Loading a problem (start, preset or target change) reads everything computed before from the
store: stages, user points, trajectories (blobs ``traj-<name>``, :func:`trajectory_blob`) and
evaluations (blobs ``eval-<name>``, :func:`evaluation_blob`). When every stage is there and the
compiled flight library is cached (:func:`compiled`), the plan is rebuilt in-process by
``pipeline.plan(problem, store=store)``, which answers from the store (it only loads the cached
compiled library); otherwise, and for any missing trajectory, a worker does it (the studio's
jobs, :mod:`cop_app.app.studio_jobs`).

A store that cannot be read (:class:`~cop_app.io.store.StoreError`) is logged and read as empty
(:func:`safe_read`): the dashboard then computes what it would have loaded.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any, TypeVar

from cop_app.app.state import AppState, point_name
from cop_app.io.store import ResultStore, StoreError
from cop_app.planning import pipeline
from cop_app.planning.pipeline import STAGES, StageResult

log = logging.getLogger(__name__)

T = TypeVar("T")

DEFAULT_SELECTION = ("cop", "sis", "init")
"""The stage selected after a load (the first of these that is there)."""


def trajectory_blob(name: str) -> str:
    """Store blob name of trajectory ``name``'s nominal flight."""
    return f"traj-{name}"


def evaluation_blob(name: str) -> str:
    """Store blob name of trajectory ``name``'s tracking and estimation evaluation."""
    return f"eval-{name}"


def safe_read(fn: Callable[..., T], *args: Any) -> T | None:
    """``fn(*args)``, or ``None`` (logged) when the store cannot answer."""
    try:
        return fn(*args)
    except StoreError as exc:
        log.warning("%s", exc)
        return None


def compiled(problem) -> bool:
    """Whether the compiled flight library of the problem's structure is cached."""
    from cop_app.core.flight import FlightStructure, library_paths

    return all(p.is_file() for p in library_paths(FlightStructure(problem).structure_key()).values())


def read_problem(store: ResultStore, preset, target, previous: AppState | None) -> AppState:
    """A fresh state for ``preset`` at ``target`` with everything ``store`` holds for it.

    The user's choices (weights, ρ, auto-compute, shown curves), the job rows and the lock carry
    over from ``previous`` (``None``: the first load).
    """
    state = _fresh_state(preset, target, previous)
    _read_results(state, store)
    if all(n in state.stages for n in STAGES) and compiled(state.problem):
        _rebuild_plan(state, store)
    state.selected = next((n for n in DEFAULT_SELECTION if n in state.stages), None)
    if state.points and state.selected is None:
        state.selected = list(state.points)[-1]
    state.message = _load_message(state)
    return state


def _fresh_state(preset, target, previous: AppState | None) -> AppState:
    """The problem of ``preset`` at ``target``, with the choices carried over from ``previous``."""
    problem = pipeline.problem_for(preset, target)
    state = AppState(
        preset_name=preset.name,
        preset=preset,
        problem=problem,
        problem_key=problem.problem_key(),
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
    return state


def _read_results(state: AppState, store: ResultStore) -> None:
    """Stages, user points, and the trajectories and evaluations of each, as the store holds them."""
    key = state.problem_key
    for name in STAGES:
        payload = safe_read(store.get_stage, key, name)
        if payload is not None:
            state.stages[name] = StageResult.from_payload(payload)
    for payload in safe_read(store.list_points, key) or []:
        state.points[point_name(payload["id"])] = StageResult.from_payload(payload, point_id=payload["id"])
    blobs = set(safe_read(store.list_blobs, key) or [])
    for name in state.names():
        if trajectory_blob(name) in blobs:
            payload = safe_read(store.get_blob, key, trajectory_blob(name))
            if payload is not None:
                state.set_trajectory(name, payload)
        if evaluation_blob(name) in blobs:
            payload = safe_read(store.get_blob, key, evaluation_blob(name))
            if payload is not None:
                state.set_evaluation(name, payload)


def _rebuild_plan(state: AppState, store: ResultStore) -> None:
    """The finished plan, answered from the store (a failure is shown; the worker path still works)."""
    try:
        state.plan = pipeline.plan(state.problem, store=store)  # answered from the store
        state.stages.update(state.plan.stages)
    except Exception as exc:  # noqa: BLE001 - shown, and the worker path still works
        log.exception("rebuilding the plan from the store failed")
        state.error = f"could not rebuild the stored plan: {exc}"


def _load_message(state: AppState) -> str:
    """What the status line says after a load: how much of the problem the store answered."""
    n_points = len(state.points)
    if state.plan is not None:
        return f"Loaded from the store: all {len(STAGES)} stages and {n_points} point(s)."
    if state.stages:
        return f"{len(state.stages)} of {len(STAGES)} stages in the store: press Plan to finish."
    return "Nothing computed yet for this problem: press Plan."
