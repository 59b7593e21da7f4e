"""The *Layers* folder: tube, λ_min colour, perturbed flights, the legend."""

from __future__ import annotations

import html

import numpy as np
import viser

from cop_app.app.controller import Studio
from cop_app.app.panels.common import (
    Panel,
)
from cop_app.app.scene import TUBE_MAX_RADIUS_M, SceneView
from cop_app.app.scene_geometry import lambda_scale
from cop_app.app.state import AppState
from cop_app.evaluation import plots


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
        legend.content = legend_html(names, traj, scene)

    return Panel(
        "layers",
        frozenset({"scene", "selection", "points"}),
        draw,
        {"tube": tube, "level": level, "lambda": lam, "flights": flights, "legend": legend},
    )


def legend_html(names: list[str], traj, scene: SceneView) -> str:
    """The legend: a colour swatch per shown trajectory, then (for the selection ``traj``) the
    λ_min colour scale, the perturbed flights and the tube, each when drawn."""
    items = "".join(
        f'<span style="display:inline-block;margin-right:10px;white-space:nowrap">'
        f'<span style="display:inline-block;width:18px;height:4px;vertical-align:middle;background:{plots.kind_color(n)}">'
        f"</span> {html.escape(plots.kind_label(n))}</span>"
        for n in names
    )
    notes = "" if traj is None else _lambda_note(traj) + _overlay_notes(traj, scene)
    return f'<div style="font-size:0.85em;line-height:1.6">{items}{notes}</div>'


def _lambda_note(traj) -> str:
    _, lo, hi = lambda_scale(traj.lambda_min)
    if not np.isfinite(lo):
        return ""
    return (
        '<div style="margin-top:6px">λ_min per window [–]: '
        f'<span style="display:inline-block;width:90px;height:8px;vertical-align:middle;'
        'background:linear-gradient(90deg,#440154,#31688e,#35b779,#fde725)"></span> '
        f"10<sup>{lo:.1f}</sup> … 10<sup>{hi:.1f}</sup> (dark: poorly, yellow: well observable)</div>"
    )


def _overlay_notes(traj, scene: SceneView) -> str:
    text = ""
    if scene.show_flights:
        text += (
            f'<div style="color:#777">grey: {len(traj.mc_r)} closed-loop flights with k_f, k_m '
            f"perturbed by up to ±{float(traj.mc_level) * 100:g} %</div>"
        )
    if scene.show_tube:
        capped = (
            f"; {scene.tube_capped} sample(s) wider than {TUBE_MAX_RADIUS_M:g} m, drawn red at that radius"
            if scene.tube_capped
            else ""
        )
        text += (
            f'<div style="color:#777">rings: ‖Π_r‖ × {scene.tube_level * 100:g} %, the first-order '
            f"position deviation [m]{capped}</div>"
        )
    return text
