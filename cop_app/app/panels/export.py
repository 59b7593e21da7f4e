"""The *Export* folder: the selected trajectory as sampled or polynomial CSV."""

from __future__ import annotations

import html

import viser

from cop_app.app.controller import Studio
from cop_app.app.panels.common import (
    Panel,
)
from cop_app.app.state import AppState, infeasible_reason
from cop_app.evaluation import plots

EXPORT_FORMATS = {"Sampled CSV (reference + flight)": "csv", "Polynomial CSV (Crazyswarm)": "poly"}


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
