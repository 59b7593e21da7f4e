"""The *Problem* folder: preset and custom target (validated as typed)."""

from __future__ import annotations

import html

import viser

from cop_app.app.controller import Studio
from cop_app.app.panels.common import (
    Panel,
    _user,
)
from cop_app.app.state import AppState
from cop_app.app.target import TARGET_FIELDS, TARGET_UNITS
from cop_app.config import available_presets


def populate_problem_panel(server: viser.ViserServer, state: AppState, studio: Studio) -> Panel:
    """Preset and custom target (each field validated as typed; Apply only with valid fields)."""
    h = _problem_controls(server, state)
    _wire_problem_controls(h, studio)
    return Panel("problem", frozenset({"problem", "error"}), _ProblemDraw(h, studio), h)


def _problem_controls(server: viser.ViserServer, state: AppState) -> dict:
    """The controls of the *Problem* folder, by name (``target``: the x, y, z fields)."""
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
    return {
        "preset": preset,
        "description": description,
        "target": inputs,
        "apply": apply,
        "reset": reset,
        "error": error,
    }


def _wire_problem_controls(h: dict, studio: Studio) -> None:
    """A preset switch loads its problem; each target field is checked as typed; Apply and reset."""

    @h["preset"].on_update
    def _(event) -> None:
        if _user(event):
            studio.load_problem(event.target.value)

    def texts() -> list[str]:
        return [str(field.value) for field in h["target"]]

    def on_text(event) -> None:
        if _user(event):
            studio.check_target_texts(texts())

    for field in h["target"]:
        field.on_update(on_text)

    @h["apply"].on_click
    def _(event) -> None:
        studio.apply_target_texts(texts())

    @h["reset"].on_click
    def _(event) -> None:
        with studio.state.lock:
            name = studio.state.preset_name
        studio.load_problem(name)


class _ProblemDraw:
    """Redraws the *Problem* folder: preset, description with the admissible box, target, error."""

    def __init__(self, h: dict, studio: Studio):
        self.h, self.studio = h, studio
        self.shown_key: str | None = None  # the problem whose target the fields show

    def __call__(self) -> None:
        h, s = self.h, self.studio.state
        with s.lock:
            name, desc, target, err, key = (
                s.preset_name,
                s.preset.description,
                s.target.copy(),
                s.target_error,
                s.problem_key,
            )
            lo, hi = s.preset.trajectory.box_position_low, s.preset.trajectory.box_position_high
        if h["preset"].value != name:
            h["preset"].value = name
        box = ", ".join(
            f"{a} ∈ [{lo[i]:g}, {hi[i]:g}] {u}"
            for i, (a, u) in enumerate(zip(TARGET_FIELDS, TARGET_UNITS, strict=True))
        )
        text = f"{html.escape(desc)}  \nAdmissible target: {box}  \n<small>problem key {key}</small>"
        h["description"].content = text
        if self.shown_key != key:  # a new problem: the fields show its target
            self.shown_key = key
            for field, v in zip(h["target"], target, strict=True):
                field.value = f"{float(v):g}"
        h["error"].content = f"⚠️ **Invalid target:** {html.escape(err)}" if err else ""
        if h["apply"].disabled != bool(err):
            h["apply"].disabled = bool(err)
