"""The dashboard's *Front* panel and plot tab (issue 13): the live Pareto front.

* :func:`populate_front_panel` (control panel, *Pareto* tab): the sweep's progress and density, the
  hypervolume readout, the nearest-point marker of the instant slider, the reference-point mode
  (an aspiration slider per objective between utopia and nadir, in the objective's own units),
  *Evaluate front* and the front CSV download.
* :func:`populate_front_plots` (plots window, *Front* tab): the parallel-coordinates view of every
  computed point and the hypervolume history.

The panels only read :class:`~cop_app.app.front_navigator.FrontNavigator` (``studio.front``) and the
state; the figures come from :mod:`cop_app.evaluation.front_plots`.
"""

from __future__ import annotations

import math

import numpy as np
import viser

from cop_app.app.panels import Panel, _empty_figure, _user, on_user_values
from cop_app.evaluation import front_plots
from cop_app.evaluation.plots import kind_label
from cop_app.planning import front

DENSITIES = {
    "off": None,
    "6 points (step 1/2)": 0.5,
    "10 points (step 1/3)": 1 / 3,
    "15 points (step 1/4)": 0.25,
    "21 points (step 1/5)": 0.2,
    "45 points (step 1/8)": 0.125,
    "66 points (step 1/10)": 0.1,
}
MODES = {"Weights (Tchebycheff)": "weights", "Reference point (aspiration levels)": "reference"}
ASPIRATION_LABELS = ("q F_Π [m s]", "q F_Θ [(rev/s)² s]", "q F_E2LOG [-]")
PARTS = frozenset({"front", "points", "problem", "weights", "selection", "status"})


def _density_label(step: float | None) -> str:
    for label, s in DENSITIES.items():
        if s is not None and step is not None and abs(s - step) < 1e-9:
            return label
    return "off"


def front_summary(navigator, state) -> str:
    """The panel's text: sweep progress, hypervolume, the nearest-point marker (markdown)."""
    lines = []
    with state.lock:
        plan, weights, selected = state.plan, state.weights, state.selected
        n_points = len(state.points)
    st = navigator.studio.jobs.sweep_status()
    if plan is None:
        return "The front is swept as soon as a plan is there (press **Plan**)."
    if st is None or not navigator.auto:
        lines.append("Sweep: off." if not navigator.auto else "Sweep: not started.")
    else:
        done = len(st.delivered)
        what = {"running": "running", "done": "done", "cancelled": "cancelled", "replaced": "replaced"}[st.state]
        extra = f", {st.running} running" if st.running else ""
        extra += f", {len(st.lost)} lost" if st.lost else ""
        lines.append(f"Sweep ({what}): **{done} / {st.total}** grid points{extra}, nearest-first from the sliders.")
    hv = navigator.hv_history[-1] if navigator.hv_history else None
    if hv is not None:
        lines.append(f"Hypervolume **{hv[1]:.4f}** over {hv[0]} feasible points (normalised, reference 1.1).")
    lines.append(f"{n_points} point(s) in the store for this problem.")
    near = navigator.nearest
    if near is not None and near["name"] == selected and not front.same_weights(near["weights"], weights, 5e-3):
        w = near["weights"]
        lines.append(
            f"Showing the **nearest computed point** {kind_label(near['name'])} "
            f"(its w = {w[0]:.2f}/{w[1]:.2f}/{w[2]:.2f}); the exact point follows when the slider rests."
        )
    return "  \n".join(lines)


def populate_front_panel(server: viser.ViserServer, state, studio) -> Panel:
    """Sweep density and progress, hypervolume, reference-point navigation, front CSV."""
    h = _front_controls(server, studio.front)
    _wire_front_controls(h, studio)
    return Panel("front", PARTS, _FrontDraw(h, studio), h)


def _front_controls(server: viser.ViserServer, nav) -> dict:
    """The controls of the *Front* folder, by name."""
    with server.gui.add_folder("Front"):
        return {
            "summary": server.gui.add_markdown(""),
            "density": server.gui.add_dropdown(
                "Sweep density",
                tuple(DENSITIES),
                initial_value=_density_label(nav.step if nav.auto else None),
                hint="weight grid swept in the background after a plan (a user request pre-empts it)",
            ),
            "resume": server.gui.add_button(
                "Sweep now", hint="(re)start the sweep, e.g. after Cancel: computed points are kept"
            ),
            "mode": server.gui.add_dropdown("Navigate by", tuple(MODES), initial_value=next(iter(MODES))),
            "aspiration": [
                server.gui.add_slider(label, min=0.0, max=1.0, step=0.01, initial_value=0.5, visible=False)
                for label in ASPIRATION_LABELS
            ],
            "reference": server.gui.add_button("Compute reference point", visible=False),
            "reference_note": server.gui.add_markdown("", visible=False),
            "evaluate": server.gui.add_button("Evaluate front", hint="tracking and EKF medians of every point (slow)"),
            "download": server.gui.add_button("Download front CSV"),
        }


def _wire_front_controls(h: dict, studio) -> None:
    """What each control of the *Front* folder does."""
    nav = studio.front

    @h["density"].on_update
    def _(event) -> None:
        if not _user(event):
            return
        step = DENSITIES[event.target.value]
        if step is None:
            nav.set_auto(False)
        else:
            nav.auto = True
            nav.start_sweep(step)

    @h["resume"].on_click
    def _(event) -> None:
        nav.auto = True
        nav.start_sweep()

    @h["mode"].on_update
    def _(event) -> None:
        if _user(event):
            nav.set_mode(MODES[event.target.value])

    on_user_values(h["aspiration"], lambda index, value: nav.set_reference(index, value))

    @h["reference"].on_click
    def _(event) -> None:
        nav.request_reference(tuple(float(s.value) for s in h["aspiration"]))

    @h["evaluate"].on_click
    def _(event) -> None:
        n = nav.evaluate_front()
        with studio.state.lock:
            studio.state.message = f"Evaluating {n} front point(s)." if n else "Every front point is evaluated."
        studio.notify("status")

    @h["download"].on_click
    def _(event) -> None:
        with studio.state.lock:
            key = studio.state.problem_key
        data = nav.csv_text().encode()
        if event.client is not None:
            event.client.send_file_download(f"front-{key}.csv", data, save_immediately=True)


REFERENCE_NOTE = (
    "Point of the achievement function s(F; q) = max_i λ_i (F_i − q_i) + ρ Σ_j c_j (F_j − q_j) "
    "(Wierzbicki 1980): the utopia of the Tchebycheff utility replaced by your aspiration levels q, "
    "between utopia (left) and nadir (right). It is computed when a slider rests."
)


class _FrontDraw:
    """Redraws the *Front* folder: the summary, the reference-point controls, the density."""

    def __init__(self, h: dict, studio):
        self.h, self.studio, self.nav = h, studio, studio.front
        self.plan_key: tuple | None = None  # utopia and nadir the aspiration sliders span

    def __call__(self) -> None:
        h, nav, s = self.h, self.nav, self.studio.state
        h["summary"].content = front_summary(nav, s)
        with s.lock:
            plan = s.plan
        ref_mode = nav.mode == "reference" and plan is not None
        for handle in (*h["aspiration"], h["reference"], h["reference_note"]):
            if handle.visible != ref_mode:
                handle.visible = ref_mode
        if plan is None:
            return
        self._aspiration(plan, ref_mode)
        if ref_mode:
            h["reference_note"].content = REFERENCE_NOTE
        target = _density_label(nav.step if nav.auto else None)
        if h["density"].value != target:
            h["density"].value = target

    def _aspiration(self, plan, ref_mode: bool) -> None:
        """Span the aspiration sliders from utopia to nadir (once per plan) and follow q."""
        nav, sliders = self.nav, self.h["aspiration"]
        key = (tuple(plan.utopia), tuple(plan.nadir))
        q = nav.reference if nav.reference is not None else nav.default_reference()
        if self.plan_key != key:
            self.plan_key = key
            for i, slider in enumerate(sliders):
                lo, hi = sorted((float(plan.utopia[i]), float(plan.nadir[i])))
                span = hi - lo if hi > lo else max(abs(hi), 1.0) * 1e-3
                slider.min, slider.max = lo, hi
                slider.step = float(f"{span / 200:.2g}")
                slider.value = float(min(max(q[i], lo), hi))
        elif ref_mode:
            for i, slider in enumerate(sliders):
                if abs(float(slider.value) - q[i]) > 1e-9 * max(1.0, abs(q[i])):
                    slider.value = float(q[i])


def populate_front_plots(server: viser.ViserServer, studio, window) -> Panel:
    """The *Front* tab of the plots window: parallel coordinates and the hypervolume history.

    Redrawn on new points and selections, not on the nearest-point preview of a slider drag
    (part ``"front"``): re-rendering plotly figures in the browser during a drag delays its input
    events.
    """
    nav = studio.front
    with window.add_tab("Front"):
        note = server.gui.add_markdown("")
        parcoords = server.gui.add_plotly(_empty_figure("No front yet: press Plan."), aspect=1.4)
        hv_plot = server.gui.add_plotly(_empty_figure("No hypervolume yet."), aspect=2.4)
    drawn: dict[str, object] = {}

    def draw() -> None:
        s = studio.state
        with s.lock:
            selected, key = s.selected, s.problem_key
        pts = nav.points()
        pc_key = (key, selected, tuple((p.name, p.F, p.status, tuple(sorted(p.medians.items()))) for p in pts))
        if drawn.get("pc") != pc_key and pts:
            drawn["pc"] = pc_key
            parcoords.figure = front_plots.parallel_coordinates_figure(pts, selected)
        hist = list(nav.hv_history)
        if drawn.get("hv") != (key, tuple(hist)) and hist:
            drawn["hv"] = (key, tuple(hist))
            hv_plot.figure = front_plots.hypervolume_figure(hist)
        hv = hist[-1][1] if hist else math.nan
        note.content = (
            f"Every computed point over the objectives and, once evaluated (*Evaluate front*), the medians. "
            f"Grey: infeasible (never offered as a result). Hypervolume {hv:.4f}."
            if np.isfinite(hv)
            else "Every computed point over the objectives (and evaluation medians, once evaluated)."
        )

    return Panel(
        "front-plots",
        frozenset({"points", "selection", "problem", "plots"}),
        draw,
        {
            "parcoords": parcoords,
            "hypervolume": hv_plot,
            "note": note,
        },
    )
