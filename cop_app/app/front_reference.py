"""The reference-point Pareto point: the point of a finished plan closest to aspiration levels q.

The user gives aspiration levels q (one per objective, in its units); the point minimises the
achievement function s(F; q) (:func:`cop_app.planning.front.reference_goal`, equal weights, the
augmentation ρ) warm-started from the computed point with the lowest s(F; q)
(:func:`cop_app.planning.front.best_for_reference`). :func:`reference_point` computes it in
process; :func:`run_reference_point` is its worker function (the dashboard's kind ``"point"``,
:meth:`cop_app.app.front_navigator.FrontNavigator.request_reference`).
"""

from __future__ import annotations

import numpy as np

from cop_app.app import workers as worker_fns
from cop_app.app.front_points import computed_front, stage_point
from cop_app.config import PresetError, preset_from_dict
from cop_app.planning import front, pipeline
from cop_app.planning.optimize import Cancelled
from cop_app.planning.pipeline import PlanResult, StageResult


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
        known.append(stage_point("init", init, None, None))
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
