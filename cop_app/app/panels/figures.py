"""The plots window: Pareto scatter, tracking and estimation box plots, convergence histories."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import viser

from cop_app.app.controller import Studio
from cop_app.app.panels.common import (
    PLOTS_WIDTH_PX,
    Panel,
    _empty_figure,
)
from cop_app.app.panels.page import figure_download_script, install_deferred_plotly, run_javascript
from cop_app.app.state import AppState, infeasible_reason
from cop_app.evaluation import plots
from cop_app.planning.pipeline import SINGLE_STAGES

PARETO_AXES = {
    "F_Π vs F_E2LOG": ("F_Pi", "F_E2LOG"),
    "F_Π vs F_Θ": ("F_Pi", "F_Theta"),
    "F_Θ vs F_E2LOG": ("F_Theta", "F_E2LOG"),
}
PARETO_SCALES = {
    "log (λ_min for E2LOG)": "log",
    "linear": "linear",
    "normalised (utopia 0, nadir 1)": "normalised",
}
FIGURES = {
    "pareto": "cop-pareto",
    "tracking": "cop-tracking",
    "estimation": "cop-estimation",
    "convergence": "cop-convergence",
}
"""Figure key -> ``layout.meta`` tag and download file stem (the browser finds the figure by it)."""


def _tag(fig, key: str):
    """Mark a figure for the browser-side PNG/SVG download (``layout.meta``)."""
    fig.update_layout(meta=FIGURES[key])
    return fig


def _export_buttons(server: viser.ViserServer, key: str) -> dict:
    """PNG and SVG buttons that save figure ``key`` as shown in the clicking tab."""
    png = server.gui.add_button("Save PNG", color="gray", hint=f"Download this figure as {FIGURES[key]}.png")
    svg = server.gui.add_button("Save SVG", color="gray", hint=f"Download this figure as {FIGURES[key]}.svg (vector)")
    for handle, fmt in ((png, "png"), (svg, "svg")):

        def on_click(event, fmt=fmt) -> None:
            if event.client is not None:
                run_javascript(event.client, figure_download_script(FIGURES[key], fmt, FIGURES[key]))

        handle.on_click(on_click)
    return {f"{key}_png": png, f"{key}_svg": svg}


def pareto_points(s: AppState) -> list[dict]:
    """The points of the Pareto scatter (every stage but INIT, every user point) with w, ρ and status."""
    out = []
    for n in s.names():
        if n == "init":
            continue
        st = s.result_of(n)
        w = st.weights
        if w is None and n in SINGLE_STAGES:
            w = tuple(np.eye(3)[SINGLE_STAGES.index(n)])
        out.append(
            {
                "label": plots.kind_label(n),
                "kind": n,
                "F": np.asarray(st.F, float),
                "id": st.point_id,
                "weights": w,
                "rho": st.rho,
                "infeasible": infeasible_reason(st) or None,
            }
        )
    return out


@dataclass(frozen=True)
class _PlotsInput:
    """What the plots window shows, read from the state under its lock (then drawn without it)."""

    key: str
    selected: str | None
    points: list[dict]
    utopia: np.ndarray | None
    nadir: np.ndarray | None
    evaluations: dict[str, dict]
    evaluation_serials: tuple[tuple[str, int], ...]
    waiting: list[str]
    histories: dict[str, dict]

    @classmethod
    def read(cls, s: AppState) -> _PlotsInput:
        with s.lock:
            compared = s.compared()
            evaluated = [n for n in compared if n in s.evaluations]
            return cls(
                key=s.problem_key,
                selected=s.selected,
                points=pareto_points(s),
                utopia=None if s.plan is None else s.plan.utopia,
                nadir=None if s.plan is None else s.plan.nadir,
                evaluations={n: s.evaluations[n] for n in evaluated},
                evaluation_serials=tuple((n, s.evaluation_serials.get(n, 0)) for n in evaluated),
                waiting=[n for n in compared if n not in s.evaluations],
                histories={n: s.result_of(n).result.history for n in compared},
            )


def _add_plot_tabs(server: viser.ViserServer, panel) -> dict:
    """The window's four tabs and their elements (the figures start blank)."""
    h: dict = {"panel": panel}
    with panel.add_tab("Pareto front"):
        h["axes"] = server.gui.add_dropdown(
            "Axes",
            tuple(PARETO_AXES),
            hint="The two objectives on x and y (the third is in the hover and the 3-D inset)",
        )
        h["scale"] = server.gui.add_dropdown(
            "Scale",
            tuple(PARETO_SCALES),
            hint="log: both axes logarithmic (E2LOG as λ_min = −F_E2LOG); linear; normalised: utopia 0, nadir 1",
        )
        h["pareto"] = server.gui.add_plotly(_empty_figure("No points yet: press Plan."), aspect=0.85)
        h.update(_export_buttons(server, "pareto"))
    with panel.add_tab("Tracking"):
        h["tracking_note"] = server.gui.add_markdown("")
        h["tracking"] = server.gui.add_plotly(_empty_figure("No evaluation yet."), aspect=0.8)
        h.update(_export_buttons(server, "tracking"))
    with panel.add_tab("Estimation"):
        h["estimation_note"] = server.gui.add_markdown("")
        h["estimation"] = server.gui.add_plotly(_empty_figure("No evaluation yet."), aspect=0.8)
        h.update(_export_buttons(server, "estimation"))
    with panel.add_tab("Convergence"):
        h["convergence_note"] = server.gui.add_markdown(
            "Each optimisation's costs divided by their first value, log scale, smaller is better; "
            "E2LOG as λ_min(0)/λ_min."
        )
        h["convergence"] = server.gui.add_plotly(_empty_figure("No optimisation yet."), aspect=0.8)
        h.update(_export_buttons(server, "convergence"))
    return h


def _draw_pareto(h: dict, drawn: dict, snap: _PlotsInput) -> None:
    """The Pareto scatter with the selection ringed (an empty problem clears it)."""
    axes, utopia = h["axes"].value, snap.utopia
    scale = PARETO_SCALES[h["scale"].value]
    if scale == "normalised" and utopia is None:
        scale = "linear"
    key = (
        snap.key,
        tuple((p["kind"], tuple(p["F"]), p["infeasible"]) for p in snap.points),
        snap.selected,
        axes,
        scale,
        None if utopia is None else tuple(utopia),
    )
    if drawn.get("pareto") == key:
        return
    if snap.points:
        fig = plots.pareto_figure(snap.points, utopia, snap.nadir, axes=PARETO_AXES[axes], scale=scale)
        _ring_selection(fig, snap.points, snap.selected, PARETO_AXES[axes], scale, utopia, snap.nadir)
    else:
        fig = _empty_figure("No points for this problem yet: press Plan (Plan tab).")
    h["pareto"].figure = _tag(fig, "pareto")
    drawn["pareto"] = key


def _draw_evaluations(h: dict, drawn: dict, snap: _PlotsInput) -> None:
    """Tracking and estimation box plots of the evaluated trajectories (keyed by their serials)."""
    key = (snap.key, snap.evaluation_serials)
    if drawn.get("evaluations") == key:
        return
    drawn["evaluations"] = key
    if snap.evaluations:
        errors = {
            n: {float(lv): np.asarray(tr["errors"]) for lv, tr in p["tracking"].items()}
            for n, p in snap.evaluations.items()
        }
        h["tracking"].figure = _tag(plots.tracking_box_figure(errors), "tracking")
        stds = {n: np.asarray(p["estimation"]["relative_std"]) for n, p in snap.evaluations.items()}
        h["estimation"].figure = _tag(plots.estimation_box_figure(stds), "estimation")
    else:
        h["tracking"].figure = _tag(_empty_figure("No evaluation yet."), "tracking")
        h["estimation"].figure = _tag(_empty_figure("No evaluation yet."), "estimation")


def _draw_notes(h: dict, snap: _PlotsInput) -> None:
    """Which trajectories the box plots show and which are still being evaluated."""
    wait_text = f"Evaluating: {', '.join(map(plots.kind_label, snap.waiting))}…" if snap.waiting else ""
    shown_text = f"Shown: {', '.join(plots.kind_label(n) for n in snap.evaluations)}" if snap.evaluations else ""
    note = "  \n".join(t for t in (shown_text, wait_text) if t)
    h["tracking_note"].content = (
        note + "  \nTime-averaged position error of closed-loop flights with k_f, k_m perturbed (paper Fig. 4)."
        if note
        else ""
    )
    h["estimation_note"].content = (
        note + "  \nFinal relative standard deviation of the EKF's k_f, k_m estimates (paper Fig. 5)." if note else ""
    )


def _draw_convergence(h: dict, drawn: dict, snap: _PlotsInput) -> None:
    """Cost histories of the compared optimisations."""
    runs = _convergence_runs(snap.histories)
    key = (snap.key, tuple((n, len(r[0].get("e2log", ()))) for n, r in runs.items()))
    if drawn.get("convergence") == key:
        return
    drawn["convergence"] = key
    convergence = h["convergence"]
    if runs:
        convergence.aspect = plots.convergence_aspect(len(runs))
        convergence.figure = _tag(plots.convergence_figure(runs), "convergence")
    else:
        convergence.aspect = 0.8
        convergence.figure = _tag(
            _empty_figure("Compare SIS, E2LOG, COP or a point to see its history."), "convergence"
        )


def populate_plots_panel(server: viser.ViserServer, state: AppState, studio: Studio) -> Panel:
    """A dockable window with the Pareto scatter, the box plots and the convergence histories."""
    install_deferred_plotly(server)
    panel = server.gui.add_panel()
    handles = _add_plot_tabs(server, panel)
    panel.dock_right()
    panel.set_width(PLOTS_WIDTH_PX)
    drawn: dict[str, object] = {}
    """The key each figure was last drawn for."""

    for choice in (handles["axes"], handles["scale"]):
        choice.on_update(lambda _event: studio.notify("plots"))

    def draw() -> None:
        snap = _PlotsInput.read(studio.state)
        _draw_pareto(handles, drawn, snap)
        _draw_evaluations(handles, drawn, snap)
        _draw_notes(handles, snap)
        _draw_convergence(handles, drawn, snap)

    return Panel("plots", frozenset({"plots", "points", "selection", "problem"}), draw, handles)


def _convergence_runs(histories: dict[str, dict]) -> dict[str, list[dict]]:
    """Cost histories per optimisation in the form of ``plots.convergence_figure`` (one run each)."""
    runs = {}
    for name, h in histories.items():
        if "U" not in h or "F_E2LOG" not in h:
            continue
        if name == "sis":
            runs[name] = [{"sis": np.asarray(h["U"]), "e2log": np.asarray(h["F_E2LOG"])}]
        elif name == "e2log":
            runs[name] = [{"e2log": np.asarray(h["F_E2LOG"])}]
        elif name == "cop":
            runs[name] = [{"cop": np.asarray(h["U"]), "e2log": np.asarray(h["F_E2LOG"])}]
        elif name.startswith("point-"):  # its own (w, rho) utility, not U_COP
            runs[name] = [{"U": np.asarray(h["U"]), "e2log": np.asarray(h["F_E2LOG"])}]
    return runs


def _ring_selection(fig, pts: list[dict], selected: str | None, axes: tuple[str, str], scale, utopia, nadir) -> None:
    index = {"F_Pi": 0, "F_Theta": 1, "F_E2LOG": 2}
    for p in pts:
        if p["kind"] != selected:
            continue
        F = np.asarray(p["F"], float)
        if scale == "log":
            F = F * np.array([1.0, 1.0, -1.0])
        elif scale == "normalised":
            F = (F - np.asarray(utopia)) / np.where(
                np.abs(np.asarray(nadir) - utopia) > 0, np.asarray(nadir) - utopia, 1
            )
        x, y = F[index[axes[0]]], F[index[axes[1]]]
        if scale == "log" and (x <= 0 or y <= 0):
            return
        fig.add_scatter(
            x=[x],
            y=[y],
            mode="markers",
            name=f"selected: {p['label']}",
            marker={"symbol": "circle-open", "size": 24, "color": "black", "line": {"width": 2.5}},
            hoverinfo="skip",
        )
