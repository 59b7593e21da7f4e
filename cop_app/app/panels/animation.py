"""The *Animation* folder: play/pause, time, speed, fit-all camera."""

from __future__ import annotations

import viser

from cop_app.app.controller import Studio
from cop_app.app.panels.common import (
    Panel,
    _user,
)
from cop_app.app.scene import SceneView
from cop_app.app.state import AppState

SPEEDS = {"0.25×": 0.25, "0.5×": 0.5, "1×": 1.0, "2×": 2.0}
CLOCK_STEP_S = 0.1
"""While playing, the time slider and the clock follow the flight in steps of this much flight time
(10 Hz is plenty for them)."""


def populate_animation_panel(
    server: viser.ViserServer, state: AppState, studio: Studio, scene: SceneView, play_folder=None
) -> Panel:
    """Play/pause (also the space bar; in ``play_folder`` if given, e.g. the always visible status
    folder, so that the key finds it whatever tab is open), time scrubber, speed, fit-all camera."""
    h = _animation_controls(server, state, play_folder)
    _wire_animation_controls(h, scene)
    return Panel(
        "animation",
        frozenset({"problem"}),
        _AnimationDraw(h, studio),
        {"play": h["play"], "time": h["time"], "clock": h["clock"], "fit": h["fit"]},
    )


def _animation_controls(server: viser.ViserServer, state: AppState, play_folder) -> dict:
    """The controls by name: ``play`` (in ``play_folder`` if given), ``time``, ``speed``, ``clock``, ``fit``."""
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
    return {"play": play, "time": time_slider, "speed": speed, "clock": clock, "fit": fit}


def _wire_animation_controls(h: dict, scene: SceneView) -> None:
    """Play/pause, scrubbing (pauses), speed and fit-all drive the scene; the playing flight moves
    the time slider and the clock."""
    animation = scene.animation

    @h["play"].on_click
    def _(event) -> None:
        animation.playing = not animation.playing
        h["play"].label = "Pause" if animation.playing else "Play"

    @h["time"].on_update
    def _(event) -> None:
        if not _user(event):
            return
        animation.playing = False
        h["play"].label = "Play"
        animation.set_time(float(event.target.value))
        h["clock"].content = f"t = {animation.time_s:.2f} s"

    @h["speed"].on_update
    def _(event) -> None:
        animation.speed = SPEEDS.get(event.target.value, 1.0)

    @h["fit"].on_click
    def _(event) -> None:
        if event.client is not None:
            scene.fit_all([event.client])

    last = {"shown": -1.0}

    def on_tick(t_s: float) -> None:
        if abs(t_s - last["shown"]) >= CLOCK_STEP_S:
            last["shown"] = t_s
            h["time"].value = round(t_s, 2)
            h["clock"].content = f"t = {t_s:.2f} s"

    animation.on_tick = on_tick


class _AnimationDraw:
    """Redraws the *Animation* folder: the time slider spans the problem's trajectory duration."""

    def __init__(self, h: dict, studio: Studio):
        self.h, self.studio = h, studio

    def __call__(self) -> None:
        with self.studio.state.lock:
            duration = float(self.studio.state.problem.trajectory.duration_s)
        if float(self.h["time"].max) != duration:
            self.h["time"].max = duration
