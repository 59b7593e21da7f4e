"""The 3-D scene as a panel of the drawing thread."""

from __future__ import annotations

from cop_app.app.controller import Studio
from cop_app.app.panels.common import (
    Panel,
)
from cop_app.app.scene import SceneView
from cop_app.app.state import infeasible_reason


def populate_scene(scene: SceneView, studio: Studio) -> Panel:
    """The 3-D scene as a 'panel' of the drawing thread: curves and the selected trajectory's overlays."""
    drawn = {"problem": None}

    def draw() -> None:
        s = studio.state
        with s.lock:
            key, problem = s.problem_key, s.problem
            trajectories = dict(s.trajectories)
            shown, sel = set(s.shown), s.selected
            plan = s.plan
            results = {n: st for n, st in {**s.stages, **s.points}.items() if n != "init"}
        points = {n: st.F for n, st in results.items() if st.result.ok or st.result.status == "infeasible"}
        infeasible = frozenset(n for n, st in results.items() if infeasible_reason(st))
        if drawn["problem"] != key:
            scene.draw_problem(problem)
            drawn["problem"] = key
        scene.draw_curves(trajectories, shown, sel)
        scene.draw_selected(sel if sel in trajectories else None, trajectories.get(sel))
        scene.pareto.draw(
            problem,
            points,
            None if plan is None else plan.utopia,
            None if plan is None else plan.nadir,
            sel,
            studio.select,
            infeasible,
        )

    return Panel("scene", frozenset({"scene", "selection", "problem", "points"}), draw, {})
