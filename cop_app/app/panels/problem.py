"""The *Problem* folder: preset and custom target (validated as typed)."""

from __future__ import annotations

import html

import viser

from cop_app.app.controller import TARGET_FIELDS, TARGET_UNITS, Studio
from cop_app.app.panels.common import (
    Panel,
    _user,
)
from cop_app.app.state import AppState
from cop_app.config import available_presets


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
