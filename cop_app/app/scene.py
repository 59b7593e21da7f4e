"""The 3-D view: trajectories, markers, sensitivity tube, observability colouring, the flying quadrotor.

Drawing only: every method takes results that the workers computed
(:func:`cop_app.app.workers.trajectory_payload`) and turns them into viser scene nodes. Frames:
world z up (brief Sec. 1); the quadrotor mesh (``static/quadrotor.glb``, body frame x forward,
z up) is posed by the flown state, position ``r`` [m] and quaternion ``q_wxyz`` body→world, which
is also viser's convention.

* Curve per trajectory: the nominal closed-loop position, coloured by kind
  (:func:`cop_app.plots.kind_color`).
* Sensitivity tube around the selected trajectory: rings of radius ``‖Π_r D‖_F · σ`` [m] (the
  position deviation to first order when each parameter is off by the relative level σ).
* Observability: the selected curve drawn again with one colour per E2LOG window from
  ``log10 λ_min`` (viridis; dark = poorly observable, yellow = well observable).
* Monte-Carlo overlay: a few closed-loop flights with perturbed (k_f, k_m), thin grey.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import viser

from cop_app import tchebycheff as tch
from cop_app.config import data_dir
from cop_app.plots import kind_color

GLB_PATH = data_dir("static") / "quadrotor.glb"
ANIMATION_HZ = 25.0
MAX_SEGMENTS = 150
"""Curves are decimated to at most this many segments (the animation uses every sample): wide lines
are what a software-rendered browser spends its frames on."""
FLIGHT_SEGMENTS = 80
"""Segments per perturbed flight."""
TUBE_RINGS = 24
RING_SIDES = 12
VIRIDIS = ("#440154", "#482878", "#3e4989", "#31688e", "#26828e", "#1f9e89", "#35b779", "#6ece58", "#b5de2b", "#fde725")


def hex_rgb(color: str) -> tuple[int, int, int]:
    h = color.lstrip("#")
    return int(h[0:2], 16), int(h[2:4], 16), int(h[4:6], 16)


def _lighten(rgb, amount: float) -> tuple[int, int, int]:
    return tuple(int(round(c + (255 - c) * amount)) for c in rgb)


def viridis(values: np.ndarray) -> np.ndarray:
    """(M,) values in [0, 1] -> (M, 3) uint8 colours."""
    anchors = np.array([hex_rgb(c) for c in VIRIDIS], dtype=float)
    x = np.linspace(0.0, 1.0, len(VIRIDIS))
    v = np.clip(np.nan_to_num(np.asarray(values, float), nan=0.0), 0.0, 1.0)
    return np.stack([np.interp(v, x, anchors[:, k]) for k in range(3)], axis=-1).astype(np.uint8)


def lambda_scale(lambda_min: np.ndarray) -> tuple[np.ndarray, float, float]:
    """log10 λ_min per window mapped to [0, 1] over its 5th percentile .. maximum.

    Returns ``(normalised (W,), lo, hi)`` with lo, hi in log10 units. Non-positive λ map to 0.
    """
    lam = np.asarray(lambda_min, float)
    positive = lam[np.isfinite(lam) & (lam > 0)]
    if positive.size == 0:
        return np.zeros_like(lam), math.nan, math.nan
    logs = np.log10(positive)
    lo, hi = float(np.percentile(logs, 5)), float(logs.max())
    with np.errstate(divide="ignore", invalid="ignore"):
        value = np.where(lam > 0, (np.log10(np.where(lam > 0, lam, 1.0)) - lo) / max(hi - lo, 1e-12), 0.0)
    return np.clip(value, 0.0, 1.0), lo, hi


def _decimate(n_samples: int, max_segments: int = MAX_SEGMENTS) -> np.ndarray:
    step = max(1, int(math.ceil((n_samples - 1) / max_segments)))
    idx = np.arange(0, n_samples, step)
    if idx[-1] != n_samples - 1:
        idx = np.append(idx, n_samples - 1)
    return idx


def segments(points: np.ndarray) -> np.ndarray:
    """(M, 3) polyline -> (M-1, 2, 3) line segments."""
    p = np.asarray(points, dtype=np.float32)
    return np.stack([p[:-1], p[1:]], axis=1)


def tube_segments(r: np.ndarray, radius: np.ndarray, rings: int = TUBE_RINGS, sides: int = RING_SIDES) -> np.ndarray:
    """Rings of ``radius`` [m] normal to the path ``r`` (M, 3), plus four lines joining them: (S, 2, 3)."""
    m = len(r)
    idx = np.unique(np.linspace(0, m - 1, rings).round().astype(int))
    tangent = np.gradient(r, axis=0)
    theta = np.linspace(0.0, 2 * np.pi, sides + 1)
    circles = []
    for k in idx:
        t = tangent[k]
        norm = np.linalg.norm(t)
        t = t / norm if norm > 1e-9 else np.array([1.0, 0.0, 0.0])
        helper = np.array([0.0, 0.0, 1.0]) if abs(t[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        u = np.cross(t, helper)
        u /= np.linalg.norm(u)
        v = np.cross(t, u)
        circles.append(r[k] + radius[k] * (np.cos(theta)[:, None] * u + np.sin(theta)[:, None] * v))
    circles = np.asarray(circles)  # (K, sides+1, 3)
    ring_segs = np.stack([circles[:, :-1], circles[:, 1:]], axis=2).reshape(-1, 2, 3)
    quarter = [0, sides // 4, sides // 2, 3 * sides // 4]
    long_segs = np.stack([circles[:-1, quarter], circles[1:, quarter]], axis=2).reshape(-1, 2, 3)
    return np.concatenate([ring_segs, long_segs]).astype(np.float32)


PARETO_SIZE = 1.5
"""Edge of the Pareto inset cube, m (scene units)."""


class SceneView:
    """The shared 3-D scene of every client, and the animation of the selected trajectory."""

    def __init__(self, server: viser.ViserServer):
        self.server = server
        self.curves: dict[str, viser.LineSegmentsHandle] = {}
        """Curve handle per trajectory name (what is drawn, for tests)."""
        self._drawn: dict[str, int] = {}
        self.selected: str | None = None
        """The trajectory whose overlays (tube, λ_min colour, flights) are drawn."""
        self._selected_key: tuple | None = None
        self.show_tube = True
        self.show_lambda = True
        self.show_flights = False  # optional overlay: a few perturbed closed-loop flights
        self.tube_level = 0.05
        self._lock = threading.RLock()
        self._anim: dict | None = None
        self.time_s = 0.0
        self.playing = True
        self.speed = 1.0
        self.on_tick = None
        """Called with the animation time [s] at every frame while playing (the time slider)."""
        self.pareto: dict[str, object] = {}
        """Handles of the Pareto inset: a sphere per point (by name) plus the frame and labels."""
        self.pareto_callbacks: dict[str, object] = {}
        """The click callback of each Pareto sphere (what a click on it runs; for tests)."""
        self._pareto_key: tuple | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        server.scene.set_up_direction("+z")
        server.scene.configure_default_lights(cast_shadow=False)  # shadow maps triple a software frame's cost
        self.quad = server.scene.add_glb(
            "/quadrotor", GLB_PATH.read_bytes(), visible=False, cast_shadow=False, receive_shadow=False
        )

    # ------------------------------------------------------------------ problem
    def draw_problem(self, problem) -> None:
        """Grid, admissible box outline, start and target markers; camera framing the box."""
        t = problem.trajectory
        start = np.asarray(t.start, float)
        target = t.resolved_target()
        lo, hi = np.asarray(t.box_position_low[:3], float), np.asarray(t.box_position_high[:3], float)
        scene = self.server.scene
        size = float(max(hi[0] - lo[0], hi[1] - lo[1])) + 1.0
        centre = (lo + hi) / 2
        scene.add_grid(
            "/grid",
            width=size,
            height=size,
            position=(centre[0], centre[1], lo[2]),
            cell_size=0.25,
            section_size=1.0,
            shadow_opacity=0.0,
        )
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        edges = [(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1]
        scene.add_line_segments(
            "/box",
            corners[np.array(edges)].astype(np.float32),
            (170, 170, 180),
            thickness=1.0,
            thickness_units="screen",
        )
        scene.add_icosphere(
            "/markers/start",
            radius=0.05,
            color=(60, 170, 60),
            position=tuple(start[:3]),
            cast_shadow=False,
            receive_shadow=False,
        )
        scene.add_label("/markers/start/label", "start", position=(0.0, 0.0, 0.08), anchor="bottom-center")
        scene.add_icosphere(
            "/markers/target",
            radius=0.05,
            color=(215, 50, 40),
            position=tuple(target[:3]),
            cast_shadow=False,
            receive_shadow=False,
        )
        yaw = float(target[3])
        scene.add_frame(
            "/markers/target/yaw",
            axes_length=0.2,
            axes_radius=0.008,
            wxyz=(math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)),
        )
        scene.add_label("/markers/target/label", "target", position=(0.0, 0.0, 0.08), anchor="bottom-center")
        mid = (start[:3] + target[:3]) / 2
        span = max(float(np.linalg.norm(target[:3] - start[:3])), 1.0)
        self.server.initial_camera.look_at = tuple(mid)
        self.server.initial_camera.position = tuple(mid + np.array([-0.9, -1.6, 1.1]) * span * 1.3)

    # ------------------------------------------------------------------ Pareto inset
    def draw_pareto(
        self, problem, points: dict[str, np.ndarray], utopia, nadir, selected: str | None, on_select
    ) -> None:
        """A clickable 3-D Pareto scatter beside the admissible box: a sphere per computed point.

        Axes are the objectives normalised by utopia (0) and nadir (1): (F - F^O) / (F^N - F^O) for
        F_Pi (x), F_Theta (y), F_E2LOG (z), drawn in a PARETO_SIZE cube; a point dominated by another
        one is a wireframe sphere. Clicking a sphere calls
        ``on_select(name)`` (the plotly scatter of the plots window cannot report clicks in viser).
        """
        if utopia is None or nadir is None or not points:
            for h in self.pareto.values():
                h.remove()
            self.pareto.clear()
            return
        t = problem.trajectory
        origin = np.array([t.box_position_high[0] + 1.0, t.box_position_low[1], 0.0])
        span = np.maximum(np.abs(np.asarray(nadir) - np.asarray(utopia)), 1e-12)
        key = (
            tuple(origin),
            tuple(np.round(utopia, 9)),
            tuple(np.round(nadir, 9)),
            selected,
            tuple(sorted((n, tuple(np.round(F, 9))) for n, F in points.items())),
        )
        if key == self._pareto_key:
            return
        self._pareto_key = key
        for h in self.pareto.values():
            h.remove()
        self.pareto.clear()
        self.pareto_callbacks.clear()
        frame = self.server.scene.add_line_segments(
            "/pareto/frame",
            segments(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 0], [0, 0, 1]])) * PARETO_SIZE
            + origin,
            (120, 120, 120),
            thickness=1.5,
        )
        self.pareto["_frame"] = frame
        for i, text in enumerate(("F_Π", "F_Θ", "F_E2LOG")):
            pos = origin + PARETO_SIZE * 1.08 * np.eye(3)[i]
            self.pareto[f"_label{i}"] = self.server.scene.add_label(f"/pareto/axis{i}", text, position=tuple(pos))
        self.pareto["_title"] = self.server.scene.add_label(
            "/pareto/title", "Pareto (utopia 0, nadir 1): click a point", position=tuple(origin + [0, 0, -0.25])
        )
        dominated = dict(zip(points, tch.dominators(list(points.values())), strict=True))
        for name, F in points.items():
            u = np.clip((np.asarray(F) - np.asarray(utopia)) / span, -0.1, 1.5)
            radius = 0.09 if name == selected else 0.06
            h = self.server.scene.add_icosphere(
                f"/pareto/{name}",
                radius=radius,
                color=hex_rgb(kind_color(name)),
                subdivisions=2,
                wireframe=bool(dominated[name]),  # dominated by another point: hollow, as in the scatter
                position=tuple(origin + PARETO_SIZE * u),
            )

            def select(_event=None, name=name):
                on_select(name)

            h.on_click(select)
            self.pareto[name] = h
            self.pareto_callbacks[name] = select

    # ------------------------------------------------------------------ curves
    def draw_curves(self, trajectories: dict[str, dict], shown: set[str], selected: str | None) -> None:
        """One curve per trajectory; visible if shown or selected. Unknown curves are removed."""
        for name in list(self.curves):
            if name not in trajectories:
                self.curves.pop(name).remove()
                self._drawn.pop(name, None)
        for name, traj in trajectories.items():
            # the selected trajectory is drawn by its λ_min overlay when that is on (one wide line, not two)
            visible = (name in shown or name == selected) and not (name == selected and self.show_lambda)
            width = 3.5 if name == selected else 2.0
            key = id(traj), width
            if self._drawn.get(name) != key:
                r = np.asarray(traj["r"])
                self.curves[name] = self.server.scene.add_line_segments(
                    f"/trajectories/{name}",
                    segments(r[_decimate(len(r))]),
                    hex_rgb(kind_color(name)),
                    thickness=width,
                    thickness_units="screen",
                    visible=visible,
                )
                self._drawn[name] = key
            elif self.curves[name].visible != visible:
                self.curves[name].visible = visible

    def draw_selected(self, name: str | None, traj: dict | None) -> None:
        """Overlays of the selected trajectory and the quadrotor flying it."""
        key = (name, id(traj), self.show_tube, self.show_lambda, self.show_flights, self.tube_level)
        if key == self._selected_key:
            return
        self._selected_key = key
        scene = self.server.scene
        self.selected = name
        if traj is None:
            for node in ("/selected/lambda", "/selected/tube", "/selected/flights"):
                scene.add_line_segments(node, np.zeros((1, 2, 3), np.float32), (0, 0, 0), visible=False)
            with self._lock:
                self._anim = None
            self.quad.visible = False
            return
        r = np.asarray(traj["r"], float)
        t = np.asarray(traj["t"], float)
        idx = _decimate(len(r))
        # observability colour per E2LOG window, sampled at each segment's start time
        norm, _, _ = lambda_scale(traj["lambda_min"])
        tw = np.asarray(traj["t_windows"], float)
        window = np.clip(np.searchsorted(tw, t[idx[:-1]], side="right") - 1, 0, max(len(tw) - 1, 0))
        colours = viridis(norm[window] if len(norm) else np.zeros(len(window)))
        scene.add_line_segments(
            "/selected/lambda",
            segments(r[idx]) + np.float32([0, 0, 0.002]),
            np.repeat(colours[:, None, :], 2, axis=1),
            thickness=5.0,
            thickness_units="screen",
            visible=self.show_lambda,
        )
        radius = np.asarray(traj["pi_norm"], float) * self.tube_level
        tube_rgb = _lighten(hex_rgb(kind_color(name)), 0.45)
        scene.add_line_segments(
            "/selected/tube",
            tube_segments(r, radius),
            tube_rgb,
            thickness=1.0,
            thickness_units="screen",
            visible=self.show_tube,
        )
        mc = np.asarray(traj["mc_r"], float)
        coarse = _decimate(len(r), FLIGHT_SEGMENTS)
        flights = [segments(f[coarse]) for f in mc] or [np.zeros((1, 2, 3), np.float32)]
        scene.add_line_segments(
            "/selected/flights",
            np.concatenate(flights),
            (120, 120, 120),
            thickness=1.0,
            thickness_units="screen",
            visible=self.show_flights and len(mc) > 0,
        )
        with self._lock:
            self._anim = {"t": t, "r": r, "q": np.asarray(traj["q_wxyz"], float)}
            self.time_s = min(self.time_s, float(t[-1]))
        self._pose(self.time_s)
        self.quad.visible = True

    # ------------------------------------------------------------------ animation
    @property
    def duration_s(self) -> float:
        with self._lock:
            return float(self._anim["t"][-1]) if self._anim else 0.0

    def set_time(self, t_s: float) -> None:
        """Show the quadrotor at time ``t_s`` [s] of the selected trajectory."""
        with self._lock:
            self.time_s = float(min(max(t_s, 0.0), self._anim["t"][-1] if self._anim else 0.0))
        self._pose(self.time_s)

    def _pose(self, t_s: float) -> None:
        with self._lock:
            anim = self._anim
        if anim is None:
            return
        t = anim["t"]
        k = int(np.clip(np.searchsorted(t, t_s, side="right") - 1, 0, len(t) - 2))
        w = float(np.clip((t_s - t[k]) / max(t[k + 1] - t[k], 1e-12), 0.0, 1.0))
        r = (1 - w) * anim["r"][k] + w * anim["r"][k + 1]
        q = (1 - w) * anim["q"][k] + w * anim["q"][k + 1]
        q = q / np.linalg.norm(q)
        with self.server.atomic():
            self.quad.position = tuple(r)
            self.quad.wxyz = tuple(q)

    def start(self) -> None:
        """Start the animation thread (ANIMATION_HZ)."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="cop-animation", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)

    def _run(self) -> None:
        period = 1.0 / ANIMATION_HZ
        last = time.monotonic()
        while not self._stop.wait(period):
            now = time.monotonic()
            dt, last = now - last, now
            if not self.playing or self.duration_s <= 0:
                continue
            with self._lock:
                self.time_s = (self.time_s + dt * self.speed) % max(self.duration_s, 1e-9)
                t_s = self.time_s
            self._pose(t_s)
            if self.on_tick is not None:
                try:
                    self.on_tick(t_s)
                except Exception:  # noqa: BLE001 - a closed client must not stop the animation
                    pass
