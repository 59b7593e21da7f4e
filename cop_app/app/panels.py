"""The dashboard's GUI: one ``populate_*_panel(server, state, studio)`` function per GUI folder.

Every element lives on ``server.gui`` (shared by all tabs and reloads). A panel function adds its
elements, wires their callbacks to :class:`~cop_app.app.controller.Studio` actions, and returns a
:class:`Panel` whose ``draw()`` refreshes the elements from the state; the drawing thread calls it
when one of the panel's ``parts`` changed. Callbacks caused by the server itself setting a value
(``event.client is None``) are ignored, so drawing never triggers actions.

Nothing here computes: tables and figures are built from results with :mod:`cop_app.plots`.
"""

from __future__ import annotations

import html
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import viser

from cop_app import plots
from cop_app import tchebycheff as tch
from cop_app.app.controller import Studio
from cop_app.app.scene import SceneView, lambda_scale
from cop_app.app.state import RHO_LOG10_RANGE, AppState
from cop_app.config import available_presets
from cop_app.pipeline import SINGLE_STAGES, STAGE_LABELS, STAGES

OBJECTIVES = ("F_Π", "F_Θ", "F_E2LOG")
WEIGHT_LABELS = ("w_Π", "w_Θ", "w_E2LOG")
PARETO_AXES = {
    "F_Π vs F_E2LOG": ("F_Pi", "F_E2LOG"),
    "F_Π vs F_Θ": ("F_Pi", "F_Theta"),
    "F_Θ vs F_E2LOG": ("F_Theta", "F_E2LOG"),
}
EXPORT_FORMATS = {"Sampled CSV (reference + flight)": "csv", "Polynomial CSV (Crazyswarm)": "poly"}
SPEEDS = {"0.25×": 0.25, "0.5×": 0.5, "1×": 1.0, "2×": 2.0}


@dataclass
class Panel:
    """A populated GUI folder: which state parts it shows, and how to redraw it."""

    name: str
    parts: frozenset[str]
    draw: Callable[[], None]
    handles: dict = field(default_factory=dict)
    """Its GUI handles by role (tests and the measurement script read them)."""


def _user(event) -> bool:
    """Whether an update came from a browser (not from the server setting the value)."""
    return event.client is not None


def _fmt(x: float) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.4g}"


def trajectory_option(name: str) -> str:
    """The dropdown text of a trajectory name ("COP", "Point 3")."""
    return plots.kind_label(name)


# ----------------------------------------------------------------------------------- status
def populate_status_panel(server: viser.ViserServer, state: AppState, studio: Studio) -> Panel:
    """Top of the control panel: status line, progress bar, the selected trajectory."""
    with server.gui.add_folder("Status", order=0):
        status = server.gui.add_markdown("Starting…")
        bar = server.gui.add_progress_bar(0.0, animated=False)
        selected = server.gui.add_dropdown(
            "Trajectory", ("(none)",), hint="the trajectory flown, exported and evaluated"
        )

    @selected.on_update
    def _(event) -> None:
        if not _user(event):
            return
        with studio.state.lock:
            by_label = {trajectory_option(n): n for n in studio.state.names()}
        if event.target.value in by_label:
            studio.select(by_label[event.target.value])

    def draw() -> None:
        s = studio.state
        with s.lock:
            t = s.target
            lines = [
                f"**{html.escape(s.preset_name)}** · target ({t[0]:g}, {t[1]:g}, {t[2]:g}) m, yaw {t[3]:g} rad"
                f" · key `{s.problem_key}`"
            ]
            jobs = []
            for kind, title in (
                ("plan", "Plan"),
                ("point", "Point"),
                ("evaluation", "Evaluation"),
                ("trajectory", "Flights"),
            ):
                js = s.jobs.get(kind)
                if js is None or js.state in ("idle", "done"):
                    continue
                detail = ""
                if js.state == "running" or js.state == "started":
                    prog = s.progress.get("point") if kind == "point" else None
                    if kind == "plan":
                        running = [n for n in STAGES if n in s.progress and not s.progress[n].done]
                        if running:
                            pg = s.progress[running[-1]]
                            detail = f" ({STAGE_LABELS[running[-1]]}, {pg.evaluations} evaluations)"
                    elif prog is not None:
                        detail = f" ({prog.evaluations} evaluations, U = {_fmt(prog.cost)})"
                    elif js.message:
                        detail = f" ({html.escape(js.message)})"
                state_text = {"started": "running"}.get(js.state, js.state)
                jobs.append(f"{title}: {state_text}{detail}")
            if jobs:
                lines.append(" · ".join(jobs))
            chosen = s.result_of(s.selected) if s.selected else None
            if chosen is not None:
                F = chosen.F
                lines.append(
                    f"Selected: **{plots.kind_label(s.selected)}** · F_Π {_fmt(F[0])}, F_Θ {_fmt(F[1])}, "
                    f"F_E2LOG {_fmt(F[2])}"
                )
            if s.message:
                lines.append(f"ℹ️ {html.escape(s.message)}")
            if s.error:
                lines.append(f"⚠️ **Error:** {html.escape(s.error)}")
            names = s.names()
            sel = s.selected
            options = [trajectory_option(n) for n in names] or ["(none)"]
            value = trajectory_option(sel) if sel in names else options[0]
            progress = _progress_fraction(s)
        status.content = "  \n".join(lines)
        bar.value = float(np.clip(progress * 100.0, 0.0, 100.0))
        bar.animated = 0.0 < progress < 1.0
        if tuple(selected.options) != tuple(options):
            selected.options = options
        if selected.value != value:
            selected.value = value

    return Panel(
        "status",
        frozenset({"status", "progress", "points", "selection", "problem", "error"}),
        draw,
        {"status": status, "progress": bar, "trajectory": selected},
    )


def _progress_fraction(s: AppState) -> float:
    """Plan progress in [0, 1] (finished stages plus the running one's share), else the point's."""
    running = s.jobs.get("plan")
    max_evals = max(s.problem.planning.max_evals, 1)
    if running is not None and running.state in ("started", "running"):
        done = sum(1 for n in STAGES if n in s.progress and s.progress[n].done)
        current = [n for n in STAGES if n in s.progress and not s.progress[n].done]
        partial = s.progress[current[-1]].evaluations / max_evals if current else 0.0
        return min(1.0, (done + min(partial, 1.0)) / len(STAGES))
    point = s.jobs.get("point")
    if point is not None and point.state in ("started", "running") and "point" in s.progress:
        return min(1.0, s.progress["point"].evaluations / max_evals)
    return 1.0 if s.plan is not None else 0.0


# ----------------------------------------------------------------------------------- problem
def populate_problem_panel(server: viser.ViserServer, state: AppState, studio: Studio) -> Panel:
    """Preset and custom target (validated with ``config.check_target``)."""
    presets = available_presets()
    with server.gui.add_folder("Problem"):
        preset = server.gui.add_dropdown(
            "Preset", presets, initial_value=state.preset_name if state.preset_name in presets else presets[0]
        )
        description = server.gui.add_markdown("")
        t = state.target
        inputs = [
            server.gui.add_number(label, float(round(v, 4)), step=0.01)
            for label, v in zip(("Target x [m]", "Target y [m]", "Target z [m]", "Target yaw [rad]"), t, strict=True)
        ]
        apply = server.gui.add_button("Apply target")
        reset = server.gui.add_button("Preset target", color="gray")
        error = server.gui.add_markdown("")

    @preset.on_update
    def _(event) -> None:
        if _user(event):
            studio.load_problem(event.target.value)

    @apply.on_click
    def _(event) -> None:
        studio.set_target([float(h.value) for h in inputs])

    @reset.on_click
    def _(event) -> None:
        with studio.state.lock:
            name = studio.state.preset_name
        studio.load_problem(name)

    def draw() -> None:
        s = studio.state
        with s.lock:
            name, desc, target, err = s.preset_name, s.preset.description, s.target.copy(), s.target_error
            lo, hi = s.preset.trajectory.box_position_low, s.preset.trajectory.box_position_high
        if preset.value != name:
            preset.value = name
        box = ", ".join(f"{a} ∈ [{lo[i]:g}, {hi[i]:g}]" for i, a in enumerate(("x", "y", "z", "yaw")))
        description.content = f"{html.escape(desc)}  \nAdmissible target: {box}"
        if not err:
            for h, v in zip(inputs, target, strict=True):
                if abs(float(h.value) - float(v)) > 1e-9:
                    h.value = float(round(float(v), 4))
        error.content = f"⚠️ **Invalid target:** {html.escape(err)}" if err else ""

    return Panel(
        "problem",
        frozenset({"problem", "error"}),
        draw,
        {"preset": preset, "target": inputs, "apply": apply, "error": error},
    )


# ----------------------------------------------------------------------------------- pipeline
def populate_pipeline_panel(server: viser.ViserServer, state: AppState, studio: Studio) -> Panel:
    """Plan / Cancel, per-stage progress and the utopia/nadir payoff table."""
    with server.gui.add_folder("Pipeline"):
        plan = server.gui.add_button("Plan", hint="run the whole COP pipeline")
        cancel = server.gui.add_button("Cancel", color="red")
        stages = server.gui.add_markdown("")
        payoff = server.gui.add_markdown("")

    @plan.on_click
    def _(event) -> None:
        studio.request_plan()

    @cancel.on_click
    def _(event) -> None:
        studio.cancel()

    def draw() -> None:
        s = studio.state
        with s.lock:
            rows = ["| stage | evaluations | U | status |", "|---|---|---|---|"]
            for n in STAGES:
                st, pg = s.stages.get(n), s.progress.get(n)
                if pg is not None and not pg.done:
                    rows.append(f"| {STAGE_LABELS[n]} | {pg.evaluations} | {_fmt(pg.cost)} | running |")
                elif st is not None:
                    rows.append(
                        f"| {STAGE_LABELS[n]} | {st.result.evaluations} | {_fmt(st.result.U)} | {st.result.status} |"
                    )
                else:
                    rows.append(f"| {STAGE_LABELS[n]} | – | – | – |")
            table = payoff_markdown(s)
        stages.content = "\n".join(rows)
        payoff.content = table

    return Panel(
        "pipeline",
        frozenset({"progress", "points", "problem"}),
        draw,
        {"plan": plan, "cancel": cancel, "stages": stages, "payoff": payoff},
    )


def payoff_markdown(s: AppState) -> str:
    """Payoff table F_i(a_j^O) with the utopia and nadir rows (markdown)."""
    if s.plan is None:
        return "*Payoff table: after the plan.*"
    rows = [
        "**Payoff table** (row: minimiser a_j^O, column: objective)",
        "",
        "| | " + " | ".join(OBJECTIVES) + " |",
        "|---|---|---|---|",
    ]
    for j, n in enumerate(SINGLE_STAGES):
        rows.append(
            f"| {STAGE_LABELS[n]} | "
            + " | ".join((f"**{_fmt(v)}**" if i == j else _fmt(v)) for i, v in enumerate(s.plan.payoff[j]))
            + " |"
        )
    rows.append("| utopia F^O | " + " | ".join(_fmt(v) for v in s.plan.utopia) + " |")
    rows.append("| nadir F^N | " + " | ".join(_fmt(v) for v in s.plan.nadir) + " |")
    return "\n".join(rows)


# ----------------------------------------------------------------------------------- weights
def populate_weights_panel(server: viser.ViserServer, state: AppState, studio: Studio) -> Panel:
    """Weights on the simplex, ρ on a log scale, Compute point."""
    with server.gui.add_folder("Weights"):
        sliders = [
            server.gui.add_slider(label, min=0.0, max=1.0, step=0.01, initial_value=round(float(w), 2))
            for label, w in zip(WEIGHT_LABELS, state.weights, strict=True)
        ]
        lo, hi = RHO_LOG10_RANGE
        rho = server.gui.add_slider(
            "log₁₀ ρ",
            min=lo,
            max=hi,
            step=0.05,
            initial_value=float(state.log10_rho),
            marks=((lo, "1e-4"), (-3.0, "1e-3"), (hi, "1e-2")),
        )
        summary = server.gui.add_markdown("")
        auto = server.gui.add_checkbox(
            "Auto-compute", state.auto_compute, hint="compute a point when the sliders rest (latest request wins)"
        )
        compute = server.gui.add_button("Compute point")

    for index, slider in enumerate(sliders):

        def on_weight(event, index=index) -> None:
            if _user(event):
                studio.set_weight(index, float(event.target.value))

        slider.on_update(on_weight)

    @rho.on_update
    def _(event) -> None:
        if _user(event):
            studio.set_log10_rho(float(event.target.value))

    @auto.on_update
    def _(event) -> None:
        if _user(event):
            studio.set_auto_compute(bool(event.target.value))

    @compute.on_click
    def _(event) -> None:
        studio.request_point()

    def draw() -> None:
        s = studio.state
        with s.lock:
            weights, log_rho, rho_value, on = s.weights, s.log10_rho, s.rho, s.auto_compute
        for slider, w in zip(sliders, weights, strict=True):
            if abs(float(slider.value) - w) > 0.005:
                slider.value = round(w, 2)
        if abs(float(rho.value) - log_rho) > 1e-9:
            rho.value = log_rho
        if auto.value != on:
            auto.value = on
        summary.content = (
            f"w = ({weights[0]:.3f}, {weights[1]:.3f}, {weights[2]:.3f}), Σw = 1 · **ρ = {rho_value:.2e}**"
        )

    return Panel(
        "weights",
        frozenset({"weights"}),
        draw,
        {"weights": sliders, "rho": rho, "summary": summary, "auto": auto, "compute": compute},
    )


# ----------------------------------------------------------------------------------- points
def points_rows(s: AppState) -> list[dict]:
    """One row per known trajectory: name, weights, ρ, F, posterior filter, status."""
    rows = []
    for n in s.names():
        st = s.result_of(n)
        w = st.weights
        if w is None and n in SINGLE_STAGES:
            w = tuple(np.eye(3)[SINGLE_STAGES.index(n)])
        rows.append(
            {
                "name": n,
                "label": plots.kind_label(n),
                "weights": w,
                "rho": st.rho,
                "F": st.F,
                "accepted": st.accepted if (n == "cop" or n.startswith("point-")) else None,
                "status": st.result.status,
            }
        )
    return rows


def _short(x) -> str:
    """Three significant digits, compact exponent: 6.38e4, -483, 0.0812."""
    if x is None or not np.isfinite(x):
        return "–"
    return f"{x:.3g}".replace("e+0", "e").replace("e-0", "e-").replace("e+", "e")


OK_STATUSES = ("converged", "max_evals", "max_time")

TABLE_STYLE = (
    "<style>.cop-points{border-collapse:collapse;font-size:0.78em;width:100%}"
    ".cop-points th,.cop-points td{padding:2px 4px;border-bottom:1px solid #e3e3e3;text-align:right;white-space:nowrap}"
    ".cop-points th:nth-child(2),.cop-points td:nth-child(2){text-align:left}"
    ".cop-points tr.sel td{background:#eaf3fb;font-weight:600}</style>"
)


def points_html(s: AppState) -> str:
    """The computed points as a compact HTML table (selected row highlighted, ▶)."""
    rows = points_rows(s)
    if not rows:
        return "<i>No trajectories yet: press Plan.</i>"
    head = "".join(
        f"<th>{h}</th>" for h in ("", "trajectory", "w_Π/w_Θ/w_E2LOG", "ρ", "F_Π", "F_Θ", "F_E2LOG", "filter")
    )
    body = []
    usable = [i for i, r in enumerate(rows) if r["status"] in OK_STATUSES]
    doms = dict(zip(usable, tch.dominators([rows[i]["F"] for i in usable]), strict=True))
    for i, r in enumerate(rows):
        w = "–" if r["weights"] is None else "/".join(f"{v:.2f}" for v in r["weights"])
        rho = "–" if r["rho"] is None else _short(r["rho"])
        filt = "–" if r["accepted"] is None else ("✓" if r["accepted"] else "✗")
        selected = r["name"] == s.selected
        label = html.escape(r["label"])
        warn = (
            ""
            if r["status"] in OK_STATUSES
            else f' <span title="{html.escape(r["status"])}">⚠ {html.escape(r["status"])}</span>'
        )
        if doms.get(i):
            by = ", ".join(rows[usable[a]]["label"] for a in doms[i])
            warn += f' <span class="dom" title="dominated by {html.escape(by)}">⊘</span>'
        colour = plots.kind_color(r["name"])
        tds = (
            f"<td>{'▶' if selected else ''}</td>"
            f'<td style="border-left:4px solid {colour}">{label}{warn}</td>'
            + "".join(f"<td>{c}</td>" for c in (w, rho, *(_short(v) for v in r["F"]), filt))
        )
        body.append(f'<tr class="{"sel" if selected else ""}">{tds}</tr>')
    return (
        f'{TABLE_STYLE}<table class="cop-points"><thead><tr>{head}</tr></thead><tbody>{"".join(body)}</tbody></table>'
    )


def populate_points_panel(server: viser.ViserServer, state: AppState, studio: Studio) -> Panel:
    """The computed points (w, ρ, objectives, posterior filter) as a table; select via the Trajectory dropdown."""
    with server.gui.add_folder("Computed points"):
        server.gui.add_markdown(
            "Select one with **Trajectory** (top); compare several under *View → Trajectories*. "
            "Filter ✓: U_SIS and F_E2LOG both below INIT's. ⊘: dominated by another point in all three "
            "objectives (hover for which; the optimiser is local, so a later point can beat an earlier one)."
        )
        table = server.gui.add_html("")

    def draw() -> None:
        with studio.state.lock:
            text = points_html(studio.state)
        table.content = text

    return Panel("points", frozenset({"points", "selection", "problem"}), draw, {"table": table})


# ----------------------------------------------------------------------------------- view
def populate_animation_panel(server: viser.ViserServer, state: AppState, studio: Studio, scene: SceneView) -> Panel:
    """Play/pause, time scrubber, speed."""
    with server.gui.add_folder("Animation"):
        play = server.gui.add_button("Pause")
        duration = float(state.problem.trajectory.duration_s)
        time_slider = server.gui.add_slider("Time [s]", min=0.0, max=duration, step=0.02, initial_value=0.0)
        speed = server.gui.add_dropdown("Speed", tuple(SPEEDS), initial_value="1×")
        clock = server.gui.add_markdown("t = 0.00 s")

    @play.on_click
    def _(event) -> None:
        scene.playing = not scene.playing
        play.label = "Pause" if scene.playing else "Play"

    @time_slider.on_update
    def _(event) -> None:
        if not _user(event):
            return
        scene.playing = False
        play.label = "Play"
        scene.set_time(float(event.target.value))
        clock.content = f"t = {scene.time_s:.2f} s"

    @speed.on_update
    def _(event) -> None:
        scene.speed = SPEEDS.get(event.target.value, 1.0)

    last = {"shown": -1.0}

    def on_tick(t_s: float) -> None:
        if abs(t_s - last["shown"]) >= 0.1:  # 10 Hz is plenty for the slider and the clock
            last["shown"] = t_s
            time_slider.value = round(t_s, 2)
            clock.content = f"t = {t_s:.2f} s"

    scene.on_tick = on_tick

    def draw() -> None:
        with studio.state.lock:
            duration = float(studio.state.problem.trajectory.duration_s)
        if float(time_slider.max) != duration:
            time_slider.max = duration

    return Panel("animation", frozenset({"problem"}), draw, {"play": play, "time": time_slider, "clock": clock})


def populate_layers_panel(server: viser.ViserServer, state: AppState, studio: Studio, scene: SceneView) -> Panel:
    """Overlays of the selected trajectory: sensitivity tube, λ_min colour, perturbed flights; the legend."""
    with server.gui.add_folder("Layers"):
        tube = server.gui.add_checkbox(
            "Sensitivity tube", scene.show_tube, hint="radius ‖Π_r D‖_F × σ: first-order position deviation"
        )
        level = server.gui.add_slider("Tube σ [%]", min=0.5, max=10.0, step=0.5, initial_value=scene.tube_level * 100)
        lam = server.gui.add_checkbox("Colour by λ_min", scene.show_lambda, hint="per E2LOG window, log scale")
        flights = server.gui.add_checkbox(
            "Perturbed flights", scene.show_flights, hint="closed-loop flights with perturbed k_f, k_m"
        )
        legend = server.gui.add_html("")

    def on_change(event) -> None:
        scene.show_tube, scene.show_lambda, scene.show_flights = bool(tube.value), bool(lam.value), bool(flights.value)
        scene.tube_level = float(level.value) / 100.0
        studio.notify("scene")  # redraw through the drawing thread

    for h in (tube, level, lam, flights):
        h.on_update(on_change)

    def draw() -> None:
        s = studio.state
        with s.lock:
            names = [n for n in s.names() if n in s.trajectories]
            sel = s.selected
            traj = s.trajectories.get(sel) if sel else None
            mc_level = None if traj is None else float(traj["mc_level"])
        items = "".join(
            f'<span style="display:inline-block;margin-right:10px;white-space:nowrap">'
            f'<span style="display:inline-block;width:18px;height:4px;vertical-align:middle;background:{plots.kind_color(n)}">'
            f"</span> {html.escape(plots.kind_label(n))}</span>"
            for n in names
        )
        lam_text = ""
        if traj is not None:
            _, lo, hi = lambda_scale(traj["lambda_min"])
            if np.isfinite(lo):
                lam_text = (
                    '<div style="margin-top:6px">λ_min per window: '
                    f'<span style="display:inline-block;width:90px;height:8px;vertical-align:middle;'
                    'background:linear-gradient(90deg,#440154,#31688e,#35b779,#fde725)"></span> '
                    f"10<sup>{lo:.1f}</sup> … 10<sup>{hi:.1f}</sup></div>"
                )
            if scene.show_flights:
                lam_text += (
                    f'<div style="color:#777">grey: {len(traj["mc_r"])} closed-loop flights with k_f, k_m '
                    f"perturbed by up to ±{mc_level * 100:g} %</div>"
                )
            if scene.show_tube:
                lam_text += (
                    f'<div style="color:#777">rings: ‖Π_r‖ × {scene.tube_level * 100:g} %, the first-order '
                    "position deviation</div>"
                )
        legend.content = f'<div style="font-size:0.85em;line-height:1.6">{items}{lam_text}</div>'

    return Panel(
        "layers",
        frozenset({"scene", "selection", "points"}),
        draw,
        {"tube": tube, "level": level, "lambda": lam, "flights": flights, "legend": legend},
    )


def populate_trajectories_panel(server: viser.ViserServer, state: AppState, studio: Studio) -> Panel:
    """One checkbox per trajectory: its curve is drawn and it joins the comparison plots."""
    with server.gui.add_folder("Trajectories") as folder:
        server.gui.add_markdown("Checked: drawn in 3-D and compared in the plots (the selection always is).", order=0)
    boxes: dict[str, viser.GuiCheckboxHandle] = {}

    def draw() -> None:
        s = studio.state
        with s.lock:
            names, shown = s.names(), set(s.shown)
        for n in list(boxes):
            if n not in names:
                boxes.pop(n).remove()
        for n in names:
            if n not in boxes:
                with folder:
                    box = server.gui.add_checkbox(plots.kind_label(n), n in shown, order=1 + len(boxes))

                def on_toggle(event, n=n) -> None:
                    if _user(event):
                        studio.set_shown(n, bool(event.target.value))

                box.on_update(on_toggle)
                boxes[n] = box
            elif boxes[n].value != (n in shown):
                boxes[n].value = n in shown

    return Panel("trajectories", frozenset({"points", "problem", "selection"}), draw, {"boxes": boxes})


# ----------------------------------------------------------------------------------- export
def populate_export_panel(server: viser.ViserServer, state: AppState, studio: Studio) -> Panel:
    """Download the selected trajectory as the sampled CSV or the polynomial CSV."""
    with server.gui.add_folder("Export"):
        fmt = server.gui.add_dropdown("Format", tuple(EXPORT_FORMATS))
        download = server.gui.add_button("Download")
        note = server.gui.add_markdown("")

    @download.on_click
    def _(event) -> None:
        client = event.client
        with studio.state.lock:
            name = studio.state.selected
        if name is None or client is None:
            return
        studio.request_export(
            name,
            EXPORT_FORMATS[fmt.value],
            lambda filename, data: client.send_file_download(filename, data, save_immediately=True),
        )

    def draw() -> None:
        with studio.state.lock:
            sel = studio.state.selected
        note.content = f"Selected: **{plots.kind_label(sel)}**" if sel else "*Nothing selected.*"

    return Panel("export", frozenset({"selection", "problem"}), draw, {"format": fmt, "download": download})


# ----------------------------------------------------------------------------------- plots
def populate_plots_panel(server: viser.ViserServer, state: AppState, studio: Studio) -> Panel:
    """A dockable window with the Pareto scatter, the box plots and the convergence histories."""
    panel = server.gui.add_panel()
    with panel.add_tab("Pareto front"):
        axes = server.gui.add_dropdown("Axes", tuple(PARETO_AXES))
        pareto = server.gui.add_plotly(_empty_figure("No points yet: press Plan."), aspect=1.3)
    with panel.add_tab("Tracking"):
        tracking_note = server.gui.add_markdown("")
        tracking = server.gui.add_plotly(_empty_figure("No evaluation yet."), aspect=1.3)
    with panel.add_tab("Estimation"):
        estimation_note = server.gui.add_markdown("")
        estimation = server.gui.add_plotly(_empty_figure("No evaluation yet."), aspect=1.3)
    with panel.add_tab("Convergence"):
        convergence = server.gui.add_plotly(_empty_figure("No optimisation yet."), aspect=1.3)
    panel.dock_right()
    panel.set_width(560)
    drawn: dict[str, object] = {}

    @axes.on_update
    def _(event) -> None:
        studio.notify("plots")

    def draw() -> None:
        s = studio.state
        with s.lock:
            names = s.names()
            compared = s.compared()
            sel = s.selected
            pts = [
                {
                    "label": plots.kind_label(n),
                    "kind": n,
                    "F": np.asarray(s.result_of(n).F, float),
                    "id": s.result_of(n).point_id,
                }
                for n in names
                if n != "init"
            ]
            utopia = None if s.plan is None else s.plan.utopia
            nadir = None if s.plan is None else s.plan.nadir
            evaluations = {n: s.evaluations[n] for n in compared if n in s.evaluations}
            waiting = [n for n in compared if n not in s.evaluations]
            histories = {n: s.result_of(n).result.history for n in compared}
            key = s.problem_key
        # Pareto scatter (with the selection ringed)
        pareto_key = (
            key,
            tuple((p["kind"], tuple(p["F"])) for p in pts),
            sel,
            axes.value,
            None if utopia is None else tuple(utopia),
        )
        if drawn.get("pareto") != pareto_key and pts:
            fig = plots.pareto_figure(pts, utopia, nadir, axes=PARETO_AXES[axes.value])
            _ring_selection(fig, pts, sel, PARETO_AXES[axes.value])
            pareto.figure = fig
            drawn["pareto"] = pareto_key
        eval_key = (key, tuple((n, id(p)) for n, p in evaluations.items()))
        if drawn.get("evaluations") != eval_key:
            drawn["evaluations"] = eval_key
            if evaluations:
                errors = {
                    n: {float(lv): np.asarray(tr["errors"]) for lv, tr in p["tracking"].items()}
                    for n, p in evaluations.items()
                }
                tracking.figure = plots.tracking_box_figure(errors)
                stds = {n: np.asarray(p["estimation"]["relative_std"]) for n, p in evaluations.items()}
                estimation.figure = plots.estimation_box_figure(stds)
            else:
                tracking.figure = _empty_figure("No evaluation yet.")
                estimation.figure = _empty_figure("No evaluation yet.")
        wait_text = f"Evaluating: {', '.join(map(plots.kind_label, waiting))}…" if waiting else ""
        shown_text = f"Shown: {', '.join(plots.kind_label(n) for n in evaluations)}" if evaluations else ""
        note = "  \n".join(t for t in (shown_text, wait_text) if t)
        tracking_note.content = note + "  \nPositional mean integral error norm over perturbed flights." if note else ""
        estimation_note.content = note + "  \nEKF: final relative std of k_f, k_m." if note else ""
        conv_runs = _convergence_runs(histories)
        conv_key = (key, tuple((n, len(r[0].get("e2log", ()))) for n, r in conv_runs.items()))
        if drawn.get("convergence") != conv_key:
            drawn["convergence"] = conv_key
            convergence.figure = (
                plots.convergence_figure(conv_runs)
                if conv_runs
                else _empty_figure("Compare SIS, E2LOG, COP or a point to see its history.")
            )

    return Panel(
        "plots",
        frozenset({"plots", "points", "selection", "problem"}),
        draw,
        {
            "panel": panel,
            "axes": axes,
            "pareto": pareto,
            "tracking": tracking,
            "estimation": estimation,
            "convergence": convergence,
            "tracking_note": tracking_note,
        },
    )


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


def _ring_selection(fig, pts: list[dict], selected: str | None, axes: tuple[str, str]) -> None:
    index = {"F_Pi": 0, "F_Theta": 1, "F_E2LOG": 2}
    for p in pts:
        if p["kind"] == selected:
            fig.add_scatter(
                x=[p["F"][index[axes[0]]]],
                y=[p["F"][index[axes[1]]]],
                mode="markers",
                name="selected",
                marker={"symbol": "circle-open", "size": 22, "color": "black", "line": {"width": 2}},
                hoverinfo="skip",
            )


_EMPTY: dict[str, object] = {}


def _empty_figure(text: str):
    """A blank figure with a centred note (memoised: building figures is slow)."""
    if text not in _EMPTY:
        import plotly.graph_objects as go

        fig = go.Figure(
            layout={
                "template": "none",
                "height": 260,
                "xaxis": {"visible": False},
                "yaxis": {"visible": False},
                "margin": {"l": 10, "r": 10, "t": 10, "b": 10},
            }
        )
        fig.add_annotation(text=text, showarrow=False, x=0.5, y=0.5, xref="paper", yref="paper", font={"size": 14})
        _EMPTY[text] = fig
    return _EMPTY[text]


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
            points = {n: st.F for n, st in {**s.stages, **s.points}.items() if n != "init" and st.result.ok}
        if drawn["problem"] != key:
            scene.draw_problem(problem)
            drawn["problem"] = key
        scene.draw_curves(trajectories, shown, sel)
        scene.draw_selected(sel if sel in trajectories else None, trajectories.get(sel))
        scene.draw_pareto(
            problem,
            points,
            None if plan is None else plan.utopia,
            None if plan is None else plan.nadir,
            sel,
            studio.select,
        )

    return Panel("scene", frozenset({"scene", "selection", "problem", "points"}), draw, {})
