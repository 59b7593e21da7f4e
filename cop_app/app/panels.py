"""The dashboard's GUI: one ``populate_*_panel(server, state, studio)`` function per GUI folder.

Every element lives on ``server.gui`` (shared by all tabs and reloads). A panel function adds its
elements, wires their callbacks to :class:`~cop_app.app.controller.Studio` actions, and returns a
:class:`Panel` whose ``draw()`` refreshes the elements from the state; the drawing thread calls it
when one of the panel's ``parts`` changed. Callbacks caused by the server itself setting a value
(``event.client is None``) are ignored, so drawing never triggers actions. Every control carries a
tooltip (``hint=``) and every number its unit.

Nothing here computes: tables and figures are built from results with :mod:`cop_app.evaluation.plots`.
"""

from __future__ import annotations

import csv
import html
import io
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import viser
from viser import _messages

from cop_app.app.controller import TARGET_FIELDS, TARGET_UNITS, Studio, infeasible_reason
from cop_app.app.scene import TUBE_MAX_RADIUS_M, SceneView, lambda_scale
from cop_app.app.state import RHO_LOG10_RANGE, AppState
from cop_app.config import available_presets
from cop_app.evaluation import plots
from cop_app.planning import tchebycheff as tch
from cop_app.planning.optimize import STATUS_OK
from cop_app.planning.pipeline import SINGLE_STAGES, STAGES

OBJECTIVES = ("F_Π [m·s]", "F_Θ [(rev/s)²·s]", "F_E2LOG [–]")
WEIGHT_LABELS = ("w_Π", "w_Θ", "w_E2LOG")
WEIGHT_HINTS = (
    "weight of F_Π, the tracking sensitivity to k_f, k_m (lower F_Π: flies as planned despite "
    "model errors); the other two weights rescale so that the three sum to 1",
    "weight of F_Θ, the rotor-speed sensitivity (lower: the input the controller needs varies less "
    "with the parameters); the other two rescale",
    "weight of F_E2LOG = −λ_min of the observability Gramian (lower: k_f, k_m better observable, "
    "the estimator converges faster); the other two rescale",
)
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
EXPORT_FORMATS = {"Sampled CSV (reference + flight)": "csv", "Polynomial CSV (Crazyswarm)": "poly"}
SPEEDS = {"0.25×": 0.25, "0.5×": 0.5, "1×": 1.0, "2×": 2.0}
STAGE_OBJECTIVE = {"pi": 0, "theta": 1, "e2log": 2}
ENVELOPE_COLUMNS = (
    (
        "tracking_error_max_m",
        "track. err. [m]",
        "largest distance between the nominal closed-loop flight and its reference",
    ),
    ("box_margin_m", "box margin [m]", "smallest distance inside the admissible box (negative: outside)"),
    ("speed_max_m_s", "speed [m/s]", "peak speed of flight and reference"),
    ("tilt_max_deg", "tilt [°]", "peak tilt of the body z axis from vertical"),
)
PAPER_URL = "https://arxiv.org/abs/2203.06982"
PAPER_CITATION = (
    "C. Böhm, P. Brault, Q. Delamare, P. Robuffo Giordano, S. Weiss, "
    "“COP: Control & Observability-aware Planning”, IEEE ICRA 2022"
)
FIGURES = {
    "pareto": "cop-pareto",
    "tracking": "cop-tracking",
    "estimation": "cop-estimation",
    "convergence": "cop-convergence",
}
"""Figure key -> ``layout.meta`` tag and download file stem (the browser finds the figure by it)."""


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


def _fmt(x: float | None) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.4g}"


def _short(x) -> str:
    """Three significant digits, compact exponent: 6.38e4, -483, 0.0812."""
    if x is None or not np.isfinite(x):
        return "–"
    return f"{x:.3g}".replace("e+0", "e").replace("e-0", "e-").replace("e+", "e")


def _elapsed(started_at: float) -> str:
    seconds = max(0.0, time.monotonic() - started_at) if started_at else 0.0
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


def trajectory_option(name: str) -> str:
    """The dropdown text of a trajectory name ("COP", "Point 3")."""
    return plots.kind_label(name)


def run_javascript(target, source: str) -> None:
    """Run ``source`` in the browser: ``target`` is ``server.gui`` (every tab, also later ones) or a
    ``viser.ClientHandle`` (that tab only). Viser 1.1 has no public call for it; its own plotly
    set-up uses this message."""
    message = _messages.RunJavascriptMessage(source=source)
    if isinstance(target, viser.ClientHandle):
        target._websock_connection.queue_message(message)
    else:
        target._websock_interface.queue_message(message)


PAGE_SCRIPT = """
(() => {
  document.title = "COP Studio";
  if (window.__copStudio) return;
  window.__copStudio = true;
  new MutationObserver(() => { if (document.title !== "COP Studio") document.title = "COP Studio"; })
    .observe(document.querySelector("title") || document.head, {childList: true, subtree: true, characterData: true});
  document.addEventListener("keydown", (e) => {
    if (e.code !== "Space" || e.repeat || e.ctrlKey || e.metaKey || e.altKey) return;
    const t = e.target;
    if (t && (t.tagName === "INPUT" || t.tagName === "TEXTAREA" || t.tagName === "SELECT" || t.isContentEditable)) return;
    const button = [...document.querySelectorAll("button")].find((b) => /^(Play|Pause)( \\(space\\))?$/.test(b.textContent.trim()));
    if (button) { e.preventDefault(); button.click(); }
  }, true);
})();
"""
"""Runs in every tab: the browser tab's title, and the space bar clicking Play/Pause (not while typing)."""


def figure_download_script(tag: str, fmt: str, filename: str) -> str:
    """JavaScript saving the visible plotly figure whose ``layout.meta`` is ``tag`` as PNG or SVG."""
    args = json.dumps({"format": fmt, "filename": filename, "scale": 2 if fmt == "png" else 1})
    return (
        "(() => { const d = [...document.querySelectorAll('.js-plotly-plot')].find("
        f"(e) => e.layout && e.layout.meta === {json.dumps(tag)}); "
        f"if (d && window.Plotly) window.Plotly.downloadImage(d, {args}); }})();"
    )


def install_page_scripts(server: viser.ViserServer) -> None:
    """The tab title and the keyboard shortcut (see :data:`PAGE_SCRIPT`), in every tab once it is
    connected (a script queued before a tab connects was not run by viser 1.1.1's client)."""
    server.on_client_connect(lambda client: run_javascript(client, PAGE_SCRIPT))


# ----------------------------------------------------------------------------------- status
def _envelope_text(envelope: dict) -> str:
    if not envelope:
        return ""
    parts = []
    for key, label, fmt in (
        ("tracking_error_max_m", "tracking error ≤", "{:.3g} m"),
        ("box_margin_m", "box margin", "{:.3g} m"),
        ("speed_max_m_s", "speed ≤", "{:.3g} m/s"),
        ("tilt_max_deg", "tilt ≤", "{:.3g}°"),
    ):
        if key in envelope and envelope[key] is not None and np.isfinite(envelope[key]):
            parts.append(f"{label} {fmt.format(float(envelope[key]))}")
    return ", ".join(parts)


def _job_lines(s: AppState) -> list[str]:
    """One line per running or queued job, with its detail and elapsed time."""
    jobs = []
    for kind, title in (("plan", "Plan"), ("point", "Point"), ("evaluation", "Evaluating"), ("trajectory", "Flights")):
        js = s.jobs.get(kind)
        if js is None or js.state not in ("queued", "started", "running", "failed"):
            continue
        if js.state == "queued":
            jobs.append(f"{title}: waiting for a worker")
            continue
        if js.state == "failed":
            continue  # the error line says it
        elapsed = _elapsed(js.started_at)
        detail = ""
        if kind == "plan":
            running = [n for n in STAGES if n in s.progress and not s.progress[n].done]
            done = sum(1 for n in STAGES if n in s.progress and s.progress[n].done)
            if s.compiling:
                detail = " compiling this preset's C code (first plan of a preset only, 15–120 s)"
            elif running:
                pg = s.progress[running[-1]]
                detail = f" {plots.kind_label(running[-1])}, {pg.evaluations} evaluations ({done} of {len(STAGES)} stages done)"
            else:
                detail = " starting"
        elif kind == "point":
            prog = s.progress.get("point")
            detail = f" {prog.evaluations} evaluations, U = {_fmt(prog.cost)}" if prog is not None else " starting"
        else:
            text = js.message
            for prefix in ("evaluation: ", "trajectory: ", "evaluation", "trajectory"):
                if text.startswith(prefix):
                    text = text[len(prefix) :]
                    break
            detail = f" {html.escape(text)}" if text else ""
            if kind == "evaluation":
                detail += " (perturbed flights and EKF runs)"
        jobs.append(f"{title}:{detail} · {elapsed}")
    return jobs


def status_markdown(s: AppState) -> str:
    """The status line (markdown): problem, running jobs, the selection, the last message and error."""
    t = s.target
    lines = [f"**{html.escape(s.preset_name)}** · target ({t[0]:g}, {t[1]:g}, {t[2]:g}) m, yaw {t[3]:g} rad"]
    lines += _job_lines(s)
    chosen = s.result_of(s.selected) if s.selected else None
    if chosen is not None:
        F = chosen.F
        line = (
            f"Selected **{plots.kind_label(s.selected)}**: F_Π {_short(F[0])} m·s, F_Θ {_short(F[1])} (rev/s)²·s, "
            f"F_E2LOG {_short(F[2])}"
        )
        if s.selected == "cop" or s.selected.startswith("point-"):
            line += " · filter " + ("✓" if chosen.accepted else "✗")
        env = _envelope_text(getattr(chosen.result, "envelope", None) or {})
        if env:
            line += f"  \nEnvelope: {env}"
        reason = infeasible_reason(chosen)
        if reason:
            line += f"  \n⚠ **Not a usable plan:** {html.escape(reason)}"
        lines.append(line)
    if s.message:
        lines.append(f"ℹ️ {html.escape(s.message)}")
    if s.error:
        lines.append(f"⚠️ **Error:** {html.escape(s.error)}")
    return "  \n".join(lines)


def populate_status_panel(server: viser.ViserServer, state: AppState, studio: Studio) -> Panel:
    """Top of the control panel: status line, progress bar, the selected trajectory, Cancel."""
    with server.gui.add_folder("Status", order=0) as folder:
        status = server.gui.add_markdown("Starting…")
        bar = server.gui.add_progress_bar(0.0, animated=False)
        selected = server.gui.add_dropdown(
            "Trajectory",
            ("(none)",),
            hint="The selected trajectory: flown by the quadrotor, drawn with its tube and λ_min colour, "
            "exported, and always in the comparison plots",
        )
        cancel = server.gui.add_button(
            "Cancel", color="red", hint="Stop the running plan, point and evaluations (finished stages are kept)"
        )

    @selected.on_update
    def _(event) -> None:
        if not _user(event):
            return
        with studio.state.lock:
            by_label = {trajectory_option(n): n for n in studio.state.names()}
        if event.target.value in by_label:
            studio.select(by_label[event.target.value])

    @cancel.on_click
    def _(event) -> None:
        studio.cancel()

    def draw() -> None:
        s = studio.state
        with s.lock:
            text = status_markdown(s)
            names = s.names()
            sel = s.selected
            options = [trajectory_option(n) for n in names] or ["(none)"]
            value = trajectory_option(sel) if sel in names else options[0]
            progress = _progress_fraction(s)
            busy = any(js.state in ("queued", "started", "running") for js in s.jobs.values())
        status.content = text
        bar.value = float(np.clip(progress * 100.0, 0.0, 100.0))
        bar.animated = busy
        if tuple(selected.options) != tuple(options):
            selected.options = options
        if selected.value != value:
            selected.value = value
        if cancel.disabled == busy:
            cancel.disabled = not busy

    return Panel(
        "status",
        frozenset({"status", "progress", "points", "selection", "problem", "error"}),
        draw,
        {"status": status, "progress": bar, "trajectory": selected, "cancel": cancel, "folder": folder},
    )


def _progress_fraction(s: AppState) -> float:
    """Plan progress in [0, 1] (finished stages plus the running one's share), else the point's."""
    running = s.jobs.get("plan")
    max_evals = max(s.problem.planning.max_evals, 1)
    if running is not None and running.state in ("started", "running"):
        if s.compiling:
            return 0.02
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
    """Preset and custom target (each field validated as typed; Apply only with valid fields)."""
    presets = available_presets()
    t0 = state.preset.trajectory
    with server.gui.add_folder("Problem"):
        preset = server.gui.add_dropdown(
            "Preset",
            presets,
            initial_value=state.preset_name if state.preset_name in presets else presets[0],
            hint="The problem (vehicle, trajectory length, admissible box, numerics) from presets/*.toml; "
            "what was computed for it before is loaded from the store",
        )
        description = server.gui.add_markdown("")
        inputs = [
            server.gui.add_text(
                f"Target {axis} [{unit}]",
                f"{float(v):g}",
                hint=f"Final {axis} of the trajectory, {unit}; allowed "
                f"[{t0.box_position_low[i]:g}, {t0.box_position_high[i]:g}] (the admissible box). Apply to plan for it",
            )
            for i, (axis, unit, v) in enumerate(zip(TARGET_FIELDS, TARGET_UNITS, state.target, strict=True))
        ]
        apply = server.gui.add_button(
            "Apply target", hint="Load the problem with this target (only if every field is valid)"
        )
        reset = server.gui.add_button("Preset target", color="gray", hint="Back to the preset's own target")
        error = server.gui.add_markdown("")

    @preset.on_update
    def _(event) -> None:
        if _user(event):
            studio.load_problem(event.target.value)

    def texts() -> list[str]:
        return [str(h.value) for h in inputs]

    for h in inputs:

        def on_text(event) -> None:
            if _user(event):
                studio.check_target_texts(texts())

        h.on_update(on_text)

    @apply.on_click
    def _(event) -> None:
        studio.apply_target_texts(texts())

    @reset.on_click
    def _(event) -> None:
        with studio.state.lock:
            name = studio.state.preset_name
        studio.load_problem(name)

    shown = {"key": None}

    def draw() -> None:
        s = studio.state
        with s.lock:
            name, desc, target, err, key = (
                s.preset_name,
                s.preset.description,
                s.target.copy(),
                s.target_error,
                s.problem_key,
            )
            lo, hi = s.preset.trajectory.box_position_low, s.preset.trajectory.box_position_high
        if preset.value != name:
            preset.value = name
        box = ", ".join(
            f"{a} ∈ [{lo[i]:g}, {hi[i]:g}] {u}"
            for i, (a, u) in enumerate(zip(TARGET_FIELDS, TARGET_UNITS, strict=True))
        )
        description.content = f"{html.escape(desc)}  \nAdmissible target: {box}  \n<small>problem key {key}</small>"
        if shown["key"] != key:  # a new problem: the fields show its target
            shown["key"] = key
            for h, v in zip(inputs, target, strict=True):
                h.value = f"{float(v):g}"
        error.content = f"⚠️ **Invalid target:** {html.escape(err)}" if err else ""
        if apply.disabled != bool(err):
            apply.disabled = bool(err)

    return Panel(
        "problem",
        frozenset({"problem", "error"}),
        draw,
        {"preset": preset, "target": inputs, "apply": apply, "error": error},
    )


# ----------------------------------------------------------------------------------- pipeline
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


# ----------------------------------------------------------------------------------- weights
def populate_weights_panel(server: viser.ViserServer, state: AppState, studio: Studio) -> Panel:
    """Weights on the simplex, ρ on a log scale, Compute point."""
    with server.gui.add_folder("Weights"):
        sliders = [
            server.gui.add_slider(label, min=0.0, max=1.0, step=0.01, initial_value=round(float(w), 2), hint=hint)
            for label, w, hint in zip(WEIGHT_LABELS, state.weights, WEIGHT_HINTS, strict=True)
        ]
        lo, hi = RHO_LOG10_RANGE
        rho = server.gui.add_slider(
            "log₁₀ ρ",
            min=lo,
            max=hi,
            step=0.05,
            initial_value=float(state.log10_rho),
            marks=((lo, "1e-4"), (-3.0, "1e-3"), (hi, "1e-2")),
            hint="Augmentation ρ of the Tchebycheff utility, 1e-4 … 1e-2 [–]: a small sum of all objectives "
            "added to the weighted maximum, so that the optimum is not weakly dominated",
        )
        summary = server.gui.add_markdown("")
        auto = server.gui.add_checkbox(
            "Auto-compute",
            state.auto_compute,
            hint="Compute a point once the sliders rest for 1 s (a drag starts one computation; the latest wins)",
        )
        compute = server.gui.add_button(
            "Compute point", hint="Minimise the utility with these w and ρ, from the nearest computed point"
        )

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
            f"w = ({weights[0]:.3f}, {weights[1]:.3f}, {weights[2]:.3f}) [–], Σw = 1 · **ρ = {rho_value:.2e}** [–]"
        )

    return Panel(
        "weights",
        frozenset({"weights"}),
        draw,
        {"weights": sliders, "rho": rho, "summary": summary, "auto": auto, "compute": compute},
    )


# ----------------------------------------------------------------------------------- points
def points_rows(s: AppState) -> list[dict]:
    """One row per known trajectory: name, weights, ρ, F, posterior filter, status, envelope, why unusable."""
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
                "id": st.point_id,
                "weights": w,
                "rho": st.rho,
                "F": st.F,
                "accepted": st.accepted if (n == "cop" or n.startswith("point-")) else None,
                "status": st.result.status,
                "envelope": dict(getattr(st.result, "envelope", None) or {}),
                "infeasible": infeasible_reason(st),
            }
        )
    return rows


OK_STATUSES = STATUS_OK
"""Statuses of a usable result (the optimiser's own list)."""

TABLE_STYLE = (
    "<style>.cop-points{border-collapse:collapse;font-size:0.7em;width:100%}"
    ".cop-points th,.cop-points td{padding:2px 3px;border-bottom:1px solid #e3e3e3;text-align:right;white-space:nowrap}"
    ".cop-points th{font-weight:600;vertical-align:bottom;white-space:normal}"
    ".cop-points th:nth-child(2),.cop-points td:nth-child(2){text-align:left}"
    ".cop-points tr.sel td{background:#eaf3fb;font-weight:600}"
    ".cop-points tr.bad td{color:#999}.cop-wrap{overflow-x:auto}</style>"
)
HEADERS = (
    ("", ""),
    ("trajectory", "stage or user point (id)"),
    ("w", "weights w_Π/w_Θ/w_E2LOG of the utility [–]"),
    ("ρ", "augmentation of the utility [–]"),
    ("F_Π [m·s]", "tracking sensitivity"),
    ("F_Θ [(rev/s)²·s]", "input sensitivity"),
    ("F_E2LOG [–]", "−λ_min of the observability Gramian"),
    ("filter", "posterior filter: ✓ better than INIT in U_SIS and F_E2LOG, ✗ not"),
)


def points_html(s: AppState) -> str:
    """The computed points as a compact HTML table (selected row highlighted, ▶)."""
    rows = points_rows(s)
    if not rows:
        return "<i>No trajectories yet: press Plan.</i>"
    has_env = any(r["envelope"] for r in rows)
    headers = list(HEADERS) + ([(label, hint) for _, label, hint in ENVELOPE_COLUMNS] if has_env else [])
    head = "".join(f'<th title="{html.escape(hint)}">{html.escape(h)}</th>' for h, hint in headers)
    body = []
    usable = [i for i, r in enumerate(rows) if r["status"] in OK_STATUSES and not r["infeasible"]]
    doms = dict(zip(usable, tch.dominators([rows[i]["F"] for i in usable]), strict=True))
    for i, r in enumerate(rows):
        w = "–" if r["weights"] is None else "/".join(f"{v:.2f}" for v in r["weights"])
        rho = "–" if r["rho"] is None else _short(r["rho"])
        filt = "–" if r["accepted"] is None else ("✓" if r["accepted"] else "✗")
        selected = r["name"] == s.selected
        label = html.escape(r["label"])
        warn = ""
        if r["infeasible"]:
            warn = f' <span class="bad" title="{html.escape(r["infeasible"])}">⚠ {html.escape(r["status"])}</span>'
        elif r["status"] not in OK_STATUSES:
            warn = f' <span title="{html.escape(r["status"])}">⚠ {html.escape(r["status"])}</span>'
        if doms.get(i):
            by = ", ".join(rows[usable[a]]["label"] for a in doms[i])
            warn += f' <span class="dom" title="dominated by {html.escape(by)}">⊘</span>'
        colour = plots.kind_color(r["name"])
        cells = [w, rho, *(_short(v) for v in r["F"]), filt]
        if has_env:
            cells += [_short(r["envelope"].get(key)) for key, _, _ in ENVELOPE_COLUMNS]
        tds = (
            f"<td>{'▶' if selected else ''}</td>"
            f'<td style="border-left:4px solid {colour}">{label}{warn}</td>' + "".join(f"<td>{c}</td>" for c in cells)
        )
        cls = " ".join(c for c in ("sel" if selected else "", "bad" if r["infeasible"] else "") if c)
        body.append(f'<tr class="{cls}">{tds}</tr>')
    notes = [html.escape(f"{r['label']}: {r['infeasible']}") for r in rows if r["infeasible"]]
    note = ("<div style='font-size:0.75em;color:#a33'>⚠ not usable: " + "; ".join(notes) + "</div>") if notes else ""
    return (
        f'{TABLE_STYLE}<div class="cop-wrap"><table class="cop-points"><thead><tr>{head}</tr></thead>'
        f"<tbody>{''.join(body)}</tbody></table></div>{note}"
    )


def points_csv(s: AppState) -> str:
    """The points table as CSV: one row per trajectory, objectives and envelope with units in the header."""
    rows = points_rows(s)
    env_keys = sorted({k for r in rows for k in r["envelope"]})
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(
        [
            "name",
            "label",
            "point_id",
            "w_pi",
            "w_theta",
            "w_e2log",
            "rho",
            "F_pi_m_s",
            "F_theta_rev2_s",
            "F_e2log",
            "filter_accepted",
            "dominated_by",
            "status",
            "unusable_reason",
            *env_keys,
        ]
    )
    usable = [i for i, r in enumerate(rows) if r["status"] in OK_STATUSES and not r["infeasible"]]
    doms = dict(zip(usable, tch.dominators([rows[i]["F"] for i in usable]), strict=True))
    for i, r in enumerate(rows):
        w = r["weights"] if r["weights"] is not None else (None, None, None)
        writer.writerow(
            [
                r["name"],
                r["label"],
                "" if r["id"] is None else r["id"],
                *("" if v is None else repr(float(v)) for v in w),
                "" if r["rho"] is None else repr(float(r["rho"])),
                *(repr(float(v)) for v in r["F"]),
                "" if r["accepted"] is None else int(bool(r["accepted"])),
                ";".join(rows[usable[a]]["name"] for a in doms.get(i, [])),
                r["status"],
                r["infeasible"],
                *("" if r["envelope"].get(k) is None else repr(float(r["envelope"][k])) for k in env_keys),
            ]
        )
    return buf.getvalue()


def filter_note(s: AppState) -> str:
    """What the ✗ and ⊘ marks of the current points mean, and what to do when every point has them."""
    rows = [r for r in points_rows(s) if r["accepted"] is not None]
    if not rows:
        return ""
    rejected = [r for r in rows if not r["accepted"]]
    if len(rejected) < len(rows):
        return ""
    return (
        "ℹ️ Every COP-type point here is **✗**: none beats INIT in both U_SIS (tracking sensitivity) "
        "*and* F_E2LOG (observability). The trajectories still exist and can be flown and compared; the "
        "filter only says that INIT is as good on one of the two. Try weights nearer the corners "
        "(e.g. w_E2LOG 0.6), a longer flight (the paper preset), or another target."
    )


def populate_points_panel(server: viser.ViserServer, state: AppState, studio: Studio) -> Panel:
    """The computed points (w, ρ, objectives, posterior filter, envelope) as a table; delete, CSV."""
    with server.gui.add_folder("Computed points"):
        server.gui.add_markdown(
            "Select with **Trajectory** (top) or a click on a sphere of the 3-D Pareto inset. "
            "**✗**: rejected by the posterior filter; **⊘**: another point is better in all three objectives "
            "(hover it); **⚠**: infeasible, never exported. Hover a header for its meaning; About explains more."
        )
        table = server.gui.add_html("")
        note = server.gui.add_markdown("")
        delete = server.gui.add_button(
            "Delete selected point", color="red", hint="Remove the selected user point from the store (stages stay)"
        )
        download = server.gui.add_button("Download points CSV", hint="The table above as a CSV file (full precision)")

    @delete.on_click
    def _(event) -> None:
        with studio.state.lock:
            name = studio.state.selected
        if name and name.startswith("point-"):
            studio.delete_point(name)

    @download.on_click
    def _(event) -> None:
        client = event.client
        if client is None:
            return
        with studio.state.lock:
            text, name = points_csv(studio.state), studio.state.preset_name
        client.send_file_download(f"cop-points-{name}.csv", text.encode(), save_immediately=True)

    def draw() -> None:
        with studio.state.lock:
            text = points_html(studio.state)
            extra = filter_note(studio.state)
            can_delete = bool(studio.state.selected and studio.state.selected.startswith("point-"))
        table.content = text
        note.content = extra
        if delete.disabled == can_delete:
            delete.disabled = not can_delete

    return Panel(
        "points",
        frozenset({"points", "selection", "problem"}),
        draw,
        {"table": table, "note": note, "delete": delete, "download": download},
    )


# ----------------------------------------------------------------------------------- view
def populate_animation_panel(
    server: viser.ViserServer, state: AppState, studio: Studio, scene: SceneView, play_folder=None
) -> Panel:
    """Play/pause (also the space bar; in ``play_folder`` if given, e.g. the always visible status
    folder, so that the key finds it whatever tab is open), time scrubber, speed, fit-all camera."""
    with play_folder if play_folder is not None else server.gui.add_folder("Animation"):
        play = server.gui.add_button(
            "Pause", color="gray", hint="Play or pause the quadrotor flying the selection (space bar)"
        )
    with server.gui.add_folder("Animation"):
        duration = float(state.problem.trajectory.duration_s)
        time_slider = server.gui.add_slider(
            "Time [s]", min=0.0, max=duration, step=0.02, initial_value=0.0, hint="Flight time shown, s (pauses)"
        )
        speed = server.gui.add_dropdown(
            "Speed", tuple(SPEEDS), initial_value="1×", hint="Playback speed over real time"
        )
        clock = server.gui.add_markdown("t = 0.00 s")
        fit = server.gui.add_button(
            "Fit all in view", color="gray", hint="Point this tab's camera at the box, the curves and the Pareto inset"
        )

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

    @fit.on_click
    def _(event) -> None:
        if event.client is not None:
            scene.fit_all([event.client])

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

    return Panel(
        "animation", frozenset({"problem"}), draw, {"play": play, "time": time_slider, "clock": clock, "fit": fit}
    )


def populate_layers_panel(server: viser.ViserServer, state: AppState, studio: Studio, scene: SceneView) -> Panel:
    """Overlays of the selected trajectory: sensitivity tube, λ_min colour, perturbed flights; the legend."""
    with server.gui.add_folder("Layers"):
        tube = server.gui.add_checkbox(
            "Sensitivity tube",
            scene.show_tube,
            hint="Rings of radius ‖Π_r D‖_F × σ around the selection: how far it moves, to first order, "
            "when k_f and k_m are off by σ",
        )
        level = server.gui.add_slider(
            "Tube σ [%]",
            min=0.5,
            max=10.0,
            step=0.5,
            initial_value=scene.tube_level * 100,
            hint=f"Relative parameter error σ of the tube, %; rings wider than {TUBE_MAX_RADIUS_M:g} m are drawn "
            "at that radius in red",
        )
        lam = server.gui.add_checkbox(
            "Colour by λ_min",
            scene.show_lambda,
            hint="Colour the selection by λ_min of each E2LOG window (log scale; yellow: well observable)",
        )
        flights = server.gui.add_checkbox(
            "Perturbed flights", scene.show_flights, hint="Closed-loop flights with k_f, k_m perturbed (thin grey)"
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
                    '<div style="margin-top:6px">λ_min per window [–]: '
                    f'<span style="display:inline-block;width:90px;height:8px;vertical-align:middle;'
                    'background:linear-gradient(90deg,#440154,#31688e,#35b779,#fde725)"></span> '
                    f"10<sup>{lo:.1f}</sup> … 10<sup>{hi:.1f}</sup> (dark: poorly, yellow: well observable)</div>"
                )
            if scene.show_flights:
                lam_text += (
                    f'<div style="color:#777">grey: {len(traj["mc_r"])} closed-loop flights with k_f, k_m '
                    f"perturbed by up to ±{mc_level * 100:g} %</div>"
                )
            if scene.show_tube:
                capped = (
                    f"; {scene.tube_capped} sample(s) wider than {TUBE_MAX_RADIUS_M:g} m, drawn red at that radius"
                    if scene.tube_capped
                    else ""
                )
                lam_text += (
                    f'<div style="color:#777">rings: ‖Π_r‖ × {scene.tube_level * 100:g} %, the first-order '
                    f"position deviation [m]{capped}</div>"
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
                    box = server.gui.add_checkbox(
                        plots.kind_label(n),
                        n in shown,
                        order=1 + len(boxes),
                        hint=f"Draw {plots.kind_label(n)} in 3-D and add it to the box plots and convergence",
                    )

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
    """Download the selected trajectory as the sampled CSV or the polynomial CSV (feasible ones only)."""
    with server.gui.add_folder("Export"):
        fmt = server.gui.add_dropdown(
            "Format",
            tuple(EXPORT_FORMATS),
            hint="Sampled: reference and nominal flight at every integrator step; polynomial: the Bézier pieces "
            "as Crazyswarm polynomials",
        )
        download = server.gui.add_button("Download", hint="Save the selected trajectory as a plan file")
        note = server.gui.add_markdown("")
        report = server.gui.add_markdown("")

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
            result = studio.state.result_of(sel) if sel else None
            reason = infeasible_reason(result) if result is not None else ""
        if not sel:
            note.content = "*Nothing selected.*"
        elif reason:
            note.content = f"Selected: **{plots.kind_label(sel)}**: ⚠ not exportable ({html.escape(reason)})"
        else:
            note.content = f"Selected: **{plots.kind_label(sel)}**"
        if download.disabled != bool(reason):
            download.disabled = bool(reason)
        with studio.state.lock:
            text = studio.state.export_report
        shown = f"Feasibility for the vehicle (last export):\n\n```\n{text}\n```" if text else ""
        if report.content != shown:
            report.content = shown

    return Panel(
        "export", frozenset({"selection", "problem", "points", "export"}), draw, {"format": fmt, "download": download}
    )


# ----------------------------------------------------------------------------------- about
ABOUT_MARKDOWN = f"""
**What COP Studio does.** It plans a quadrotor trajectory from the start to the target that trades
off three objectives, each to be *minimised*:

* **F_Π** [m·s]: ∫‖Π_r‖ dt, how much the closed-loop *position* moves when the thrust and drag
  coefficients k_f, k_m are wrong (per unit relative error). Low F_Π: it flies as planned.
* **F_Θ** [(rev/s)²·s]: ∫‖Θ‖ dt, the same for the *rotor speeds* the controller commands.
* **F_E2LOG** [–]: −λ_min of the observability Gramian of k_f, k_m over short windows. Low
  F_E2LOG (high λ_min): the flight excites the parameters, an estimator learns them fast.

**Weights w = (w_Π, w_Θ, w_E2LOG)** (sum 1) choose the trade-off. A point minimises the
augmented Tchebycheff utility **U** = maxᵢ wᵢ·(Fᵢ − utopiaᵢ)/(nadirᵢ − utopiaᵢ) + **ρ**·Σⱼ
(Fⱼ − utopiaⱼ)/(nadirⱼ − utopiaⱼ) [–]: the worst weighted objective on a 0 (utopia, each objective
at its own optimum) … 1 (nadir, its worst among those optima) scale, plus a small sum (ρ = 1e-4 …
1e-2) that stops the optimiser at a point where another objective could still improve for free.
SIS is w = (½, ½, 0), COP w = (⅓, ⅓, ⅓).

**✓ / ✗ (posterior filter, paper Sec. III-C):** a COP-type point is accepted (✓) only if it beats
INIT both in U_SIS (tracking) *and* in F_E2LOG (observability); ✗ means INIT is as good in one of
them: the trajectory is valid and can be flown, it just does not improve on the start.

**⊘ (dominated):** another computed point is at least as good in all three objectives. The
optimiser is local, so a later point can beat an earlier one; hover ⊘ for which.

**⚠ (infeasible):** the nominal flight violates a flight-envelope limit of the preset (box,
tracking error, speed, tilt, rates); it is greyed and never exported.

**3-D view:** the blue wireframe is the admissible box; the selection is coloured by **λ_min**
per E2LOG window (viridis, log scale: dark poorly, yellow well observable); the **rings** are the
sensitivity tube ‖Π_r D‖_F·σ [m], the first-order position error if k_f, k_m are off by σ (red:
capped). Beside the box the **Pareto inset** shows every point at (F − utopia)/(nadir − utopia);
click a sphere to select it (hollow: dominated, grey: infeasible).

**Keys:** space plays / pauses. Every figure: PNG or SVG buttons above it; hover for values.

Paper: {PAPER_CITATION}. [arXiv:2203.06982]({PAPER_URL}).
"""


def populate_about_panel(server: viser.ViserServer, state: AppState, studio: Studio) -> Panel:
    """How to read the dashboard: objectives, weights, ρ, U, ✗, ⊘, ⚠, tube, colouring, the paper."""
    with server.gui.add_folder("About / how to read this"):
        text = server.gui.add_markdown(ABOUT_MARKDOWN)
    return Panel("about", frozenset(), lambda: None, {"text": text})


# ----------------------------------------------------------------------------------- plots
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


def populate_plots_panel(server: viser.ViserServer, state: AppState, studio: Studio) -> Panel:
    """A dockable window with the Pareto scatter, the box plots and the convergence histories."""
    panel = server.gui.add_panel()
    handles: dict = {"panel": panel}
    with panel.add_tab("Pareto front"):
        axes = server.gui.add_dropdown(
            "Axes",
            tuple(PARETO_AXES),
            hint="The two objectives on x and y (the third is in the hover and the 3-D inset)",
        )
        scale = server.gui.add_dropdown(
            "Scale",
            tuple(PARETO_SCALES),
            hint="log: both axes logarithmic (E2LOG as λ_min = −F_E2LOG); linear; normalised: utopia 0, nadir 1",
        )
        pareto = server.gui.add_plotly(_empty_figure("No points yet: press Plan."), aspect=0.85)
        handles.update(_export_buttons(server, "pareto"))
    with panel.add_tab("Tracking"):
        tracking_note = server.gui.add_markdown("")
        tracking = server.gui.add_plotly(_empty_figure("No evaluation yet."), aspect=0.8)
        handles.update(_export_buttons(server, "tracking"))
    with panel.add_tab("Estimation"):
        estimation_note = server.gui.add_markdown("")
        estimation = server.gui.add_plotly(_empty_figure("No evaluation yet."), aspect=0.8)
        handles.update(_export_buttons(server, "estimation"))
    with panel.add_tab("Convergence"):
        convergence_note = server.gui.add_markdown(
            "Each optimisation's costs divided by their first value, log scale, smaller is better; "
            "E2LOG as λ_min(0)/λ_min."
        )
        convergence = server.gui.add_plotly(_empty_figure("No optimisation yet."), aspect=0.8)
        handles.update(_export_buttons(server, "convergence"))
    panel.dock_right()
    panel.set_width(PLOTS_WIDTH_PX)
    drawn: dict[str, object] = {}

    @axes.on_update
    def _(event) -> None:
        studio.notify("plots")

    @scale.on_update
    def _(event) -> None:
        studio.notify("plots")

    def draw() -> None:
        s = studio.state
        with s.lock:
            compared = s.compared()
            sel = s.selected
            pts = pareto_points(s)
            utopia = None if s.plan is None else s.plan.utopia
            nadir = None if s.plan is None else s.plan.nadir
            evaluations = {n: s.evaluations[n] for n in compared if n in s.evaluations}
            waiting = [n for n in compared if n not in s.evaluations]
            histories = {n: s.result_of(n).result.history for n in compared}
            key = s.problem_key
        # Pareto scatter (with the selection ringed); an empty problem clears it
        chosen_scale = PARETO_SCALES[scale.value]
        if chosen_scale == "normalised" and utopia is None:
            chosen_scale = "linear"
        pareto_key = (
            key,
            tuple((p["kind"], tuple(p["F"]), p["infeasible"]) for p in pts),
            sel,
            axes.value,
            chosen_scale,
            None if utopia is None else tuple(utopia),
        )
        if drawn.get("pareto") != pareto_key:
            if pts:
                fig = plots.pareto_figure(pts, utopia, nadir, axes=PARETO_AXES[axes.value], scale=chosen_scale)
                _ring_selection(fig, pts, sel, PARETO_AXES[axes.value], chosen_scale, utopia, nadir)
            else:
                fig = _empty_figure("No points for this problem yet: press Plan (Plan tab).")
            pareto.figure = _tag(fig, "pareto")
            drawn["pareto"] = pareto_key
        eval_key = (key, tuple((n, id(p)) for n, p in evaluations.items()))
        if drawn.get("evaluations") != eval_key:
            drawn["evaluations"] = eval_key
            if evaluations:
                errors = {
                    n: {float(lv): np.asarray(tr["errors"]) for lv, tr in p["tracking"].items()}
                    for n, p in evaluations.items()
                }
                tracking.figure = _tag(plots.tracking_box_figure(errors), "tracking")
                stds = {n: np.asarray(p["estimation"]["relative_std"]) for n, p in evaluations.items()}
                estimation.figure = _tag(plots.estimation_box_figure(stds), "estimation")
            else:
                tracking.figure = _tag(_empty_figure("No evaluation yet."), "tracking")
                estimation.figure = _tag(_empty_figure("No evaluation yet."), "estimation")
        wait_text = f"Evaluating: {', '.join(map(plots.kind_label, waiting))}…" if waiting else ""
        shown_text = f"Shown: {', '.join(plots.kind_label(n) for n in evaluations)}" if evaluations else ""
        note = "  \n".join(t for t in (shown_text, wait_text) if t)
        tracking_note.content = (
            note + "  \nTime-averaged position error of closed-loop flights with k_f, k_m perturbed (paper Fig. 4)."
            if note
            else ""
        )
        estimation_note.content = (
            note + "  \nFinal relative standard deviation of the EKF's k_f, k_m estimates (paper Fig. 5)."
            if note
            else ""
        )
        conv_runs = _convergence_runs(histories)
        conv_key = (key, tuple((n, len(r[0].get("e2log", ()))) for n, r in conv_runs.items()))
        if drawn.get("convergence") != conv_key:
            drawn["convergence"] = conv_key
            if conv_runs:
                convergence.aspect = plots.convergence_aspect(len(conv_runs))
                convergence.figure = _tag(plots.convergence_figure(conv_runs), "convergence")
            else:
                convergence.aspect = 0.8
                convergence.figure = _tag(
                    _empty_figure("Compare SIS, E2LOG, COP or a point to see its history."), "convergence"
                )

    handles.update(
        {
            "axes": axes,
            "scale": scale,
            "pareto": pareto,
            "tracking": tracking,
            "estimation": estimation,
            "convergence": convergence,
            "tracking_note": tracking_note,
            "convergence_note": convergence_note,
        }
    )
    return Panel("plots", frozenset({"plots", "points", "selection", "problem"}), draw, handles)


PLOTS_WIDTH_PX = 470
"""Width of the plots window: at 1280 px the 3-D view keeps ~440 px between it and the controls."""
CONTROLS_WIDTH_PX = 370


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


_EMPTY: dict[str, object] = {}


def _empty_figure(text: str):
    """A blank figure with a centred note (memoised: building figures is slow; copy before tagging)."""
    import plotly.graph_objects as go

    if text not in _EMPTY:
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
    return go.Figure(_EMPTY[text])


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
        scene.draw_pareto(
            problem,
            points,
            None if plan is None else plan.utopia,
            None if plan is None else plan.nadir,
            sel,
            studio.select,
            infeasible,
        )

    return Panel("scene", frozenset({"scene", "selection", "problem", "points"}), draw, {})
