"""The computed Pareto front of a problem: the plan's stages and the stored points as front points.

:func:`computed_front` is what the dashboard's front, the headless sweep and the reference point
all read: the plan's weighted stages (:func:`stage_points`: the single-objective stages with unit
weights and no ρ, then SIS and COP with theirs) followed by the stored user and sweep points in
id order (:func:`cop_app.planning.front.point_from_payload`), each with the medians of its
tracking and estimation evaluation when one is given.
"""

from __future__ import annotations

import numpy as np

from cop_app.planning import front, pipeline
from cop_app.planning.pipeline import StageResult


def stage_points(plan_stages: dict[str, StageResult]) -> list[front.FrontPoint]:
    """The plan's weighted stages as front points (single-objective stages with unit weights, no ρ)."""
    out = []
    for i, name in enumerate(pipeline.SINGLE_STAGES):
        if name in plan_stages:
            st = plan_stages[name]
            out.append(stage_point(name, st, tuple(np.eye(3)[i]), None))
    for name in ("sis", "cop"):
        if name in plan_stages:
            st = plan_stages[name]
            out.append(stage_point(name, st, st.weights, st.rho))
    return out


def stage_point(name: str, st: StageResult, weights, rho) -> front.FrontPoint:
    """Stage ``name`` as a front point (``weights``/``rho`` ``None``: not a weighted stage)."""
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
