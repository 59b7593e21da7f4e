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
