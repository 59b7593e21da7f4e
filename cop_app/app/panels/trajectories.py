"""The *Trajectories* folder: one checkbox per trajectory (drawn and compared)."""

from __future__ import annotations

import viser

from cop_app.app.controller import Studio
from cop_app.app.panels.common import (
    Panel,
    _user,
)
from cop_app.app.state import AppState
from cop_app.evaluation import plots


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
