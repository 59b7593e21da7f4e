"""The *Status* folder: status line, progress bar, the selected trajectory, Cancel."""

from __future__ import annotations

import html

import numpy as np
import viser

from cop_app.app.controller import Studio
from cop_app.app.panels.common import (
    Panel,
    _elapsed,
    _fmt,
    _short,
    _user,
    trajectory_option,
)
from cop_app.app.state import AppState, infeasible_reason
from cop_app.evaluation import plots
from cop_app.planning.pipeline import STAGES
from cop_app.vocabulary import JobState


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
        if js is None or not (js.state.active or js.state in (JobState.QUEUED, JobState.FAILED)):
            continue
        if js.state == JobState.QUEUED:
            jobs.append(f"{title}: waiting for a worker")
            continue
        if js.state == JobState.FAILED:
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
    h = _status_controls(server)
    _wire_status_controls(h, studio)
    return Panel(
        "status",
        frozenset({"status", "progress", "points", "selection", "problem", "error"}),
        _StatusDraw(h, studio),
        h,
    )


def _status_controls(server: viser.ViserServer) -> dict:
    """The controls by name: ``status``, ``progress``, ``trajectory`` (the selection), ``cancel``, ``folder``."""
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
    return {"status": status, "progress": bar, "trajectory": selected, "cancel": cancel, "folder": folder}


def _wire_status_controls(h: dict, studio: Studio) -> None:
    """Choosing a trajectory selects it; Cancel cancels the running jobs."""

    @h["trajectory"].on_update
    def _(event) -> None:
        if not _user(event):
            return
        with studio.state.lock:
            by_label = {trajectory_option(n): n for n in studio.state.names()}
        if event.target.value in by_label:
            studio.select(by_label[event.target.value])

    @h["cancel"].on_click
    def _(event) -> None:
        studio.cancel()


class _StatusDraw:
    """Redraws the *Status* folder: the status line, the progress bar (animated while a job runs or
    waits), the trajectory options and the selection, Cancel enabled only while busy."""

    def __init__(self, h: dict, studio: Studio):
        self.h, self.studio = h, studio

    def __call__(self) -> None:
        h, s = self.h, self.studio.state
        with s.lock:
            text = status_markdown(s)
            names = s.names()
            sel = s.selected
            options = [trajectory_option(n) for n in names] or ["(none)"]
            value = trajectory_option(sel) if sel in names else options[0]
            progress = _progress_fraction(s)
            busy = any(js.state.active or js.state == JobState.QUEUED for js in s.jobs.values())
        h["status"].content = text
        h["progress"].value = float(np.clip(progress * 100.0, 0.0, 100.0))
        h["progress"].animated = busy
        selected, cancel = h["trajectory"], h["cancel"]
        if tuple(selected.options) != tuple(options):
            selected.options = options
        if selected.value != value:
            selected.value = value
        if cancel.disabled == busy:
            cancel.disabled = not busy


def _progress_fraction(s: AppState) -> float:
    """Plan progress in [0, 1] (finished stages plus the running one's share), else the point's."""
    running = s.jobs.get("plan")
    max_evals = max(s.problem.planning.max_evals, 1)
    if running is not None and running.state.active:
        if s.compiling:
            return 0.02
        done = sum(1 for n in STAGES if n in s.progress and s.progress[n].done)
        current = [n for n in STAGES if n in s.progress and not s.progress[n].done]
        partial = s.progress[current[-1]].evaluations / max_evals if current else 0.0
        return min(1.0, (done + min(partial, 1.0)) / len(STAGES))
    point = s.jobs.get("point")
    if point is not None and point.state.active and "point" in s.progress:
        return min(1.0, s.progress["point"].evaluations / max_evals)
    return 1.0 if s.plan is not None else 0.0
