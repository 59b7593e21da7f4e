"""The 3-D view: trajectories, markers, sensitivity tube, observability colouring, the flying quadrotor.

Drawing only: every method takes results that the workers computed
(:class:`cop_app.app.messages.Trajectory`) and turns them into viser scene nodes. Frames:
world z up (docs/DESIGN.md §1); the quadrotor mesh (``static/quadrotor.glb``, body frame x forward,
z up) is posed by the flown state, position ``r`` [m] and quaternion ``q_wxyz`` body→world, which
is also viser's convention.

* Curve per trajectory: the nominal closed-loop position, coloured by kind
  (:func:`cop_app.evaluation.plots.kind_color`).
* Sensitivity tube around the selected trajectory: rings of radius ``‖Π_r D‖_F · σ`` [m] (the
  position deviation to first order when each parameter is off by the relative level σ).
* Observability: the selected curve drawn again with one colour per E2LOG window from
  ``log10 λ_min`` (viridis; dark = poorly observable, yellow = well observable).
* Monte-Carlo overlay: a few closed-loop flights with perturbed (k_f, k_m), thin grey.
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np
import viser

from cop_app.app.messages import Trajectory
from cop_app.config import data_dir
from cop_app.evaluation.plots import kind_color, kind_label
from cop_app.planning import tchebycheff as tch

log = logging.getLogger(__name__)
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


def tube_segments(
    r: np.ndarray,
    radius: np.ndarray,
    rings: int = TUBE_RINGS,
    sides: int = RING_SIDES,
    max_radius: float = math.inf,
    return_capped: bool = False,
):
    """Rings of ``radius`` [m] normal to the path ``r`` (M, 3), plus four lines joining them: (S, 2, 3).

    A ring wider than ``max_radius`` [m] is drawn at ``max_radius``; with ``return_capped`` the
    result is ``(segments, capped (S,) bool)``, which marks the segments of such rings.
    """
    m = len(r)
    idx = np.unique(np.linspace(0, m - 1, rings).round().astype(int))
    radius = np.asarray(radius, float)
    over = radius > max_radius
    radius = np.minimum(radius, max_radius)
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
    out = np.concatenate([ring_segs, long_segs]).astype(np.float32)
    if not return_capped:
        return out
    ring_capped = np.repeat(over[idx], sides)
    long_capped = np.repeat(over[idx][:-1] | over[idx][1:], len(quarter))
    return out, np.concatenate([ring_capped, long_capped])


PARETO_SIZE = 2.0
"""Edge of the Pareto inset cube, m (scene units)."""
PARETO_GAP_M = 1.0
"""Gap between the admissible box (+x side) and the Pareto inset, m."""
TUBE_MAX_RADIUS_M = 0.3
"""Rings of the sensitivity tube wider than this are drawn at this radius, in red (a first-order
deviation of metres says "very sensitive" and would hide the scene)."""
DEFAULT_TUBE_LEVEL = 0.01
"""Default σ of the tube: ±1 %, the paper's smaller perturbation level."""
CAMERA_DIRECTION = np.array([-0.55, -1.0, 0.62])
"""Direction from the scene centre to the camera (world frame, z up): from the front left, above."""
DEFAULT_FOV_RAD = math.radians(50.0)
INITIAL_ASPECT = 0.54
"""Width / height of the 3-D view that a new tab's camera is fitted for: 1280×800 with both panels
docked (the narrowest layout; a wider window shows the same scene with room to spare). *Fit all in
view* fits the clicking tab's own size."""


def pareto_origin(problem) -> np.ndarray:
    """World position [m] of the Pareto inset's (0, 0, 0) corner: beside the admissible box on +x."""
    t = problem.trajectory
    return np.array([t.box_position_high[0] + PARETO_GAP_M, t.box_position_low[1], t.box_position_low[2]])


def scene_bounds(problem, with_pareto: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(3,), (3,) lower and upper corner [m] of everything drawn: box, start, target, Pareto inset."""
    t = problem.trajectory
    lo = np.minimum(np.asarray(t.box_position_low[:3], float), np.asarray(t.start[:3], float))
    hi = np.maximum(np.asarray(t.box_position_high[:3], float), np.asarray(t.start[:3], float))
    if with_pareto:
        o = pareto_origin(problem)
        lo, hi = np.minimum(lo, o), np.maximum(hi, o + PARETO_SIZE * 1.15)
    return lo, hi


def fit_camera(lo: np.ndarray, hi: np.ndarray, fov_rad: float, aspect: float, margin: float = 1.15):
    """Camera ``(position, look_at)`` [m] that keeps the box ``lo``..``hi`` in view.

    The bounding sphere of the box must fit the narrower of the vertical field of view ``fov_rad``
    and the horizontal one ``2 atan(tan(fov/2) · aspect)`` (aspect = width / height); the camera
    looks at the box centre from :data:`CAMERA_DIRECTION`.
    """
    centre = (np.asarray(lo, float) + np.asarray(hi, float)) / 2
    radius = float(np.linalg.norm(np.asarray(hi, float) - np.asarray(lo, float)) / 2) * margin
    half = min(fov_rad / 2, math.atan(math.tan(fov_rad / 2) * max(aspect, 0.2)))
    distance = radius / math.sin(max(half, 1e-3))
    direction = CAMERA_DIRECTION / np.linalg.norm(CAMERA_DIRECTION)
    return centre + direction * distance, centre


class SceneView:
    """The shared 3-D scene of every client, and the animation of the selected trajectory."""

    def __init__(self, server: viser.ViserServer):
        self.server = server
        self.curves: dict[str, viser.LineSegmentsHandle] = {}
        """Curve handle per trajectory name, for those shown at least once (what is drawn, for tests)."""
        self._drawn: dict[str, tuple[int, float]] = {}
        """(trajectory serial, line width) each curve was drawn with."""
        self.selected: str | None = None
        """The trajectory whose overlays (tube, λ_min colour, flights) are drawn."""
        self._selected_key: tuple | None = None
        self.show_tube = True
        self.show_lambda = True
        self.show_flights = False  # optional overlay: a few perturbed closed-loop flights
        self.tube_level = DEFAULT_TUBE_LEVEL
        self.tube_capped = 0
        """Samples of the selected trajectory whose tube radius exceeds TUBE_MAX_RADIUS_M."""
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
        """What the inset was drawn for, but the selection (:attr:`_pareto_selected`)."""
        self._pareto_selected: str | None = None
        self._pareto_inputs: dict = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.docked_width_px = 0
        """Width of the panels docked beside the 3-D view, px (the camera fit leaves them out)."""
        self._bounds: tuple[np.ndarray, np.ndarray] | None = None
        self._curve_bounds: tuple[np.ndarray, np.ndarray] | None = None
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
            (90, 110, 200),
            thickness=2.0,
            thickness_units="screen",
        )
        scene.add_label(
            "/box/label",
            f"admissible box x∈[{lo[0]:g}, {hi[0]:g}], y∈[{lo[1]:g}, {hi[1]:g}], z∈[{lo[2]:g}, {hi[2]:g}] m",
            position=(float(lo[0]), float(lo[1]), float(hi[2]) + 0.05),
            anchor="bottom-left",
            font_screen_scale=0.8,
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
        self._bounds = scene_bounds(problem)
        self._curve_bounds = None
        self.server.initial_camera.up = (0.0, 0.0, 1.0)
        self.server.initial_camera.fov = DEFAULT_FOV_RAD
        self._set_initial_camera()
        self.fit_all()

    def view_bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Lower and upper corner [m] of what the camera should show: box, markers, inset, curves."""
        if self._bounds is None:
            return None
        lo, hi = self._bounds
        if self._curve_bounds is not None:
            lo, hi = np.minimum(lo, self._curve_bounds[0]), np.maximum(hi, self._curve_bounds[1])
        return lo, hi

    def _set_initial_camera(self) -> None:
        """The pose of a new tab and of viser's Reset View: the whole scene at a 4:3 aspect."""
        position, look_at = fit_camera(*self.view_bounds(), DEFAULT_FOV_RAD, aspect=INITIAL_ASPECT)
        self.server.initial_camera.position = tuple(position)
        self.server.initial_camera.look_at = tuple(look_at)

    def canvas_aspect(self, window_width_px: int, window_height_px: int) -> float:
        """Width / height of the 3-D view in a window of that size: viser reports the window's size,
        the docked panels (:attr:`docked_width_px`) take their share of the width."""
        if window_width_px <= 0 or window_height_px <= 0:
            return 0.75
        width = (
            window_width_px - self.docked_width_px if window_width_px > 2 * self.docked_width_px else window_width_px
        )
        return max(width, 200) / window_height_px

    def fit_all(self, clients=None) -> None:
        """Point each client's camera (default: every connected one) at the whole scene, for its own
        aspect ratio and field of view."""
        bounds = self.view_bounds()
        if bounds is None:
            return
        for client in clients if clients is not None else list(self.server.get_clients().values()):
            try:
                cam = client.camera
                aspect = self.canvas_aspect(int(cam.image_width or 0), int(cam.image_height or 0))
                position, look_at = fit_camera(*bounds, float(cam.fov or DEFAULT_FOV_RAD), aspect)
                with client.atomic():
                    cam.up_direction = (0.0, 0.0, 1.0)
                    cam.position = tuple(position)
                    cam.look_at = tuple(look_at)
            except Exception:  # noqa: BLE001 - a client that just left
                log.debug("fitting the camera of client %s failed", getattr(client, "client_id", "?"), exc_info=True)
                continue

    # ------------------------------------------------------------------ Pareto inset
    def draw_pareto(
        self,
        problem,
        points: dict[str, np.ndarray],
        utopia,
        nadir,
        selected: str | None,
        on_select,
        infeasible: frozenset[str] | set[str] = frozenset(),
    ) -> None:
        """A clickable 3-D Pareto scatter beside the admissible box: a sphere per computed point.

        Axes are the objectives normalised by utopia (0) and nadir (1): (F - F^O) / (F^N - F^O) for
        F_Pi (x), F_Theta (y), F_E2LOG (z), drawn in a PARETO_SIZE cube at :func:`pareto_origin`;
        a point dominated by another one is a wireframe sphere, an infeasible one (``infeasible``)
        grey, the selected one larger and labelled. Clicking a sphere calls ``on_select(name)``
        (viser's plotly element reports no clicks). Lines are in screen pixels.
        """
        if utopia is None or nadir is None or not points:
            for h in self.pareto.values():
                h.remove()
            self.pareto.clear()
            self.pareto_callbacks.clear()
            self._pareto_key = None
            return
        origin = pareto_origin(problem)
        span = np.where(
            np.abs(np.asarray(nadir) - np.asarray(utopia)) > 1e-12, np.asarray(nadir) - np.asarray(utopia), 1.0
        )
        key = (
            tuple(origin),
            tuple(np.round(utopia, 9)),
            tuple(np.round(nadir, 9)),
            tuple(sorted((n, tuple(np.round(F, 9))) for n, F in points.items())),
            tuple(sorted(infeasible)),
        )
        if key == self._pareto_key:
            if selected != self._pareto_selected:  # only the selection moved: two spheres and the label
                previous, self._pareto_selected = self._pareto_selected, selected
                with self.server.atomic():
                    for name in {previous, selected} & set(points):
                        self._pareto_sphere(name)
                    self._pareto_label()
            return
        self._pareto_key, self._pareto_selected = key, selected
        for h in self.pareto.values():
            h.remove()
        self.pareto.clear()
        self.pareto_callbacks.clear()
        self._pareto_inputs = {
            "origin": origin,
            "utopia": np.asarray(utopia, float),
            "span": span,
            "points": dict(points),
            "dominated": dict(zip(points, tch.dominators(list(points.values())), strict=True)),
            "infeasible": frozenset(infeasible),
            "on_select": on_select,
        }
        with self.server.atomic():
            self._pareto_frame(origin)
            for name in points:
                self._pareto_sphere(name)
            self._pareto_label()

    def _pareto_frame(self, origin: np.ndarray) -> None:
        """The inset's axes from utopia, the fainter unit cube, the axis labels and the title."""
        scene = self.server.scene
        e = np.eye(3) * PARETO_SIZE
        axes = np.stack([np.zeros((3, 3)), e], axis=1) + origin  # the three axes from utopia
        far = [  # the other edges of the unit cube, fainter
            (e[0], e[0] + e[1]),
            (e[1], e[0] + e[1]),
            (e[0], e[0] + e[2]),
            (e[1], e[1] + e[2]),
            (e[2], e[0] + e[2]),
            (e[2], e[1] + e[2]),
            (e[0] + e[1], e[0] + e[1] + e[2]),
            (e[0] + e[2], e[0] + e[1] + e[2]),
            (e[1] + e[2], e[0] + e[1] + e[2]),
        ]
        self.pareto["_axes"] = scene.add_line_segments(
            "/pareto/axes", axes.astype(np.float32), (60, 60, 60), thickness=2.5, thickness_units="screen"
        )
        self.pareto["_cube"] = scene.add_line_segments(
            "/pareto/cube",
            (np.array(far) + origin).astype(np.float32),
            (200, 200, 205),
            thickness=1.0,
            thickness_units="screen",
        )
        for i, text in enumerate(("F_Π", "F_Θ", "F_E2LOG")):
            pos = origin + 1.12 * e[i]
            self.pareto[f"_label{i}"] = scene.add_label(
                f"/pareto/axis{i}", text, position=tuple(pos), font_screen_scale=0.8
            )
        self.pareto["_title"] = scene.add_label(
            "/pareto/title",
            "Pareto (utopia 0, nadir 1): click",
            position=tuple(origin - np.array([0.0, 0.0, 0.12])),
            anchor="top-left",
            font_screen_scale=0.8,
        )

    def _pareto_position(self, name: str) -> np.ndarray:
        """World position [m] of point ``name`` in the inset."""
        p = self._pareto_inputs
        u = np.clip((np.asarray(p["points"][name]) - p["utopia"]) / p["span"], -0.1, 1.5)
        return p["origin"] + PARETO_SIZE * u

    def _pareto_sphere(self, name: str) -> None:
        """The clickable sphere of point ``name`` (larger when selected; replaces the old one)."""
        p = self._pareto_inputs
        colour = (170, 170, 170) if name in p["infeasible"] else hex_rgb(kind_color(name))
        h = self.server.scene.add_icosphere(
            f"/pareto/{name}",
            radius=PARETO_SIZE * (0.075 if name == self._pareto_selected else 0.05),
            color=colour,
            subdivisions=2,
            wireframe=bool(p["dominated"][name]),  # dominated by another point: hollow, as in the scatter
            position=tuple(self._pareto_position(name)),
            cast_shadow=False,
            receive_shadow=False,
        )

        def select(_event=None, name=name):
            p["on_select"](name)

        h.on_click(select)
        self.pareto[name] = h
        self.pareto_callbacks[name] = select

    def _pareto_label(self) -> None:
        """The selected point's name above its sphere (removed when it is not in the inset)."""
        selected = self._pareto_selected
        if selected not in self._pareto_inputs["points"]:
            old = self.pareto.pop("_selected", None)
            if old is not None:
                old.remove()
            return
        self.pareto["_selected"] = self.server.scene.add_label(
            "/pareto/selected-label",
            kind_label(selected),
            position=tuple(self._pareto_position(selected) + np.array([0.0, 0.0, PARETO_SIZE * 0.09])),
            anchor="bottom-center",
            font_screen_scale=0.85,
        )

    # ------------------------------------------------------------------ curves
    def draw_curves(self, trajectories: dict[str, Trajectory], shown: set[str], selected: str | None) -> None:
        """One curve per trajectory, visible if shown or selected; created when first visible (a
        hundred hidden curves cost every new tab megabytes). Unknown curves are removed.

        The camera's framing (:meth:`view_bounds`) grows to include every curve drawn."""
        for name in list(self.curves):
            if name not in trajectories:
                self.curves.pop(name).remove()
                self._drawn.pop(name, None)
        for name, traj in trajectories.items():
            # the selected trajectory is drawn by its λ_min overlay when that is on (one wide line, not two)
            visible = (name in shown or name == selected) and not (name == selected and self.show_lambda)
            if not visible and name not in self.curves:
                continue  # never shown yet: no scene node (a new tab would download every hidden curve)
            width = 3.5 if name == selected else 2.0
            key = traj.serial, width
            if self._drawn.get(name) != key:
                r = np.asarray(traj.r)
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
        if trajectories:
            rs = np.concatenate([np.asarray(t.r, float) for t in trajectories.values()])
            bounds = rs.min(axis=0), rs.max(axis=0)
            old = self._curve_bounds
            if old is None or np.any(bounds[0] < old[0] - 1e-9) or np.any(bounds[1] > old[1] + 1e-9):
                self._curve_bounds = (
                    bounds if old is None else (np.minimum(old[0], bounds[0]), np.maximum(old[1], bounds[1]))
                )
                if self._bounds is not None:
                    self._set_initial_camera()

    def draw_selected(self, name: str | None, traj: Trajectory | None) -> None:
        """Overlays of the selected trajectory and the quadrotor flying it."""
        key = (
            name,
            None if traj is None else traj.serial,
            self.show_tube,
            self.show_lambda,
            self.show_flights,
            self.tube_level,
        )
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
        r = np.asarray(traj.r, float)
        t = np.asarray(traj.t, float)
        idx = _decimate(len(r))
        # observability colour per E2LOG window, sampled at each segment's start time
        norm, _, _ = lambda_scale(traj.lambda_min)
        tw = np.asarray(traj.t_windows, float)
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
        radius = np.asarray(traj.pi_norm, float) * self.tube_level
        tube_rgb = np.array(_lighten(hex_rgb(kind_color(name)), 0.45), np.uint8)
        segs, capped = tube_segments(r, radius, max_radius=TUBE_MAX_RADIUS_M, return_capped=True)
        self.tube_capped = int(np.sum(radius > TUBE_MAX_RADIUS_M))
        colours = np.where(capped[:, None, None], np.array([215, 40, 40], np.uint8), tube_rgb)
        scene.add_line_segments(
            "/selected/tube",
            segs,
            np.broadcast_to(colours, segs.shape).astype(np.uint8),
            thickness=1.0,
            thickness_units="screen",
            visible=self.show_tube,
        )
        mc = np.asarray(traj.mc_r, float)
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
            self._anim = {"t": t, "r": r, "q": np.asarray(traj.q_wxyz, float)}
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
                    log.debug("the animation tick callback failed", exc_info=True)
