"""The *Pipeline* folder: Plan, per-stage progress, the payoff table."""

from __future__ import annotations

import viser

from cop_app.app.controller import Studio
from cop_app.app.panels.common import (
    Panel,
    _short,
)
from cop_app.app.state import AppState
from cop_app.evaluation import plots
from cop_app.planning.pipeline import SINGLE_STAGES, STAGES

OBJECTIVES = ("F_Π [m·s]", "F_Θ [(rev/s)²·s]", "F_E2LOG [–]")
STAGE_OBJECTIVE = {"pi": 0, "theta": 1, "e2log": 2}


def _stage_cost(n: str, st) -> str:
    """What stage ``n`` minimised, with its unit."""
    if n == "init":
        return "–"
    if n in STAGE_OBJECTIVE:
        i = STAGE_OBJECTIVE[n]
        return f"{_short(st.F[i])} {('m·s', '(rev/s)²·s', '')[i]}".strip()
    return f"U = {_short(st.result.U)}"


def populate_pipeline_panel(server: viser.ViserServer, state: AppState, studio: Studio) -> Panel:
    """Plan, per-stage progress and the payoff table (utopia and nadir)."""
    with server.gui.add_folder("Pipeline"):
        plan = server.gui.add_button(
            "Plan",
            hint="Run the COP pipeline: INIT, the three single-objective optima (utopia, nadir), SIS and COP, "
            "then the posterior filter; stages in the store are not recomputed",
        )
        stages = server.gui.add_markdown("")
        payoff = server.gui.add_markdown("")

    @plan.on_click
    def _(event) -> None:
        studio.request_plan()

    def draw() -> None:
        s = studio.state
        with s.lock:
            rows = ["| stage | evaluations | minimised value | status |", "|---|---|---|---|"]
            for n in STAGES:
                st, pg = s.stages.get(n), s.progress.get(n)
                label = plots.kind_label(n)
                if pg is not None and not pg.done:
                    rows.append(f"| {label} | {pg.evaluations} | {_short(pg.cost)} | running |")
                elif st is not None:
                    rows.append(f"| {label} | {st.result.evaluations} | {_stage_cost(n, st)} | {st.result.status} |")
                else:
                    rows.append(f"| {label} | – | – | – |")
            rows.append("")
            rows.append(
                "<small>INIT: the start point. Π-, Θ-optimal, E2LOG: each objective alone. SIS: U with "
                "w = (½, ½, 0); COP: w = (⅓, ⅓, ⅓). U: the Tchebycheff utility of the normalised "
                "objectives [–] (About tab).</small>"
            )
            table = payoff_markdown(s)
        stages.content = "\n".join(rows)
        payoff.content = table

    return Panel(
        "pipeline",
        frozenset({"progress", "points", "problem"}),
        draw,
        {"plan": plan, "stages": stages, "payoff": payoff},
    )


def payoff_markdown(s: AppState) -> str:
    """Payoff table F_i(a_j^O) with the utopia and nadir rows (markdown)."""
    if s.plan is None:
        return "*Payoff table: after the plan.*"
    rows = [
        "**Payoff table**: each single-objective optimum (row) scored on every objective (column); "
        "the diagonal (bold) is the best value of each objective.",
        "",
        "| | " + " | ".join(OBJECTIVES) + " |",
        "|---|---|---|---|",
    ]
    for j, n in enumerate(SINGLE_STAGES):
        rows.append(
            f"| {plots.kind_label(n)} | "
            + " | ".join((f"**{_short(v)}**" if i == j else _short(v)) for i, v in enumerate(s.plan.payoff[j]))
            + " |"
        )
    rows.append("| utopia (best each) | " + " | ".join(_short(v) for v in s.plan.utopia) + " |")
    rows.append("| nadir (worst of rows) | " + " | ".join(_short(v) for v in s.plan.nadir) + " |")
    return "\n".join(rows)
