"""The 3-D view: trajectories, markers, sensitivity tube, observability colouring, the flying quadrotor.

Drawing only: every method takes results that the workers computed
(:class:`cop_app.app.messages.Trajectory`) and turns them into viser scene nodes. Frames:
world z up (docs/DESIGN.md §1).

* Problem: grid, admissible box, start and target markers; the camera frames them
  (:mod:`cop_app.app.scene_camera`).
* Curve per trajectory: the nominal closed-loop position, coloured by kind
  (:func:`cop_app.evaluation.plots.kind_color`).
* Sensitivity tube around the selected trajectory: rings of radius ``‖Π_r D‖_F · σ`` [m] (the
  position deviation to first order when each parameter is off by the relative level σ).
* Observability: the selected curve drawn again with one colour per E2LOG window from
  ``log10 λ_min`` (viridis; dark = poorly observable, yellow = well observable).
* Monte-Carlo overlay: a few closed-loop flights with perturbed (k_f, k_m), thin grey.
* The Pareto inset (:attr:`SceneView.pareto`, :mod:`cop_app.app.scene_pareto`) and the quadrotor
  flying the selection (:attr:`SceneView.animation`, :mod:`cop_app.app.scene_animation`).

Colours and segment geometry are pure functions in :mod:`cop_app.app.scene_geometry`.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import viser

from cop_app.app.messages import Trajectory
from cop_app.app.scene_animation import FlightAnimation
from cop_app.app.scene_camera import DEFAULT_FOV_RAD, INITIAL_ASPECT, fit_camera, scene_bounds
from cop_app.app.scene_geometry import (
    FLIGHT_SEGMENTS,
    decimate,
    hex_rgb,
    lambda_scale,
    lighten,
    segments,
    tube_segments,
    viridis,
)
from cop_app.app.scene_pareto import ParetoInset
from cop_app.evaluation.plots import kind_color

log = logging.getLogger(__name__)
TUBE_MAX_RADIUS_M = 0.3
"""Rings of the sensitivity tube wider than this are drawn at this radius, in red (a first-order
deviation of metres says "very sensitive" and would hide the scene)."""
DEFAULT_TUBE_LEVEL = 0.01
"""Default σ of the tube: ±1 %, the paper's smaller perturbation level."""
SELECTED_NODES = ("/selected/lambda", "/selected/tube", "/selected/flights")


class SceneView:
    """The shared 3-D scene of every client: problem, curves, the selection's overlays, the Pareto
    inset (:attr:`pareto`) and the quadrotor flying the selection (:attr:`animation`)."""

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
        self.pareto = ParetoInset(server)
        self.docked_width_px = 0
        """Width of the panels docked beside the 3-D view, px (the camera fit leaves them out)."""
        self._bounds: tuple[np.ndarray, np.ndarray] | None = None
        self._curve_bounds: tuple[np.ndarray, np.ndarray] | None = None
        server.scene.set_up_direction("+z")
        server.scene.configure_default_lights(cast_shadow=False)  # shadow maps triple a software frame's cost
        self.animation = FlightAnimation(server)

    # ------------------------------------------------------------------ problem
    def draw_problem(self, problem) -> None:
        """Grid, admissible box outline, start and target markers; camera framing the box."""
        t = problem.trajectory
        lo, hi = np.asarray(t.box_position_low[:3], float), np.asarray(t.box_position_high[:3], float)
        scene = self.server.scene
        _add_ground(scene, lo, hi)
        _add_box(scene, lo, hi)
        _add_markers(scene, np.asarray(t.start, float), t.resolved_target())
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
                    segments(r[decimate(len(r))]),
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
        self.selected = name
        if traj is None:
            for node in SELECTED_NODES:
                self.server.scene.add_line_segments(node, np.zeros((1, 2, 3), np.float32), (0, 0, 0), visible=False)
            self.animation.clear()
            return
        r = np.asarray(traj.r, float)
        self._draw_lambda(traj, r)
        self._draw_tube(name, traj, r)
        self._draw_flights(traj, r)
        self.animation.fly(np.asarray(traj.t, float), r, np.asarray(traj.q_wxyz, float))

    def _draw_lambda(self, traj: Trajectory, r: np.ndarray) -> None:
        """The selected curve coloured by the observability of each E2LOG window, sampled at each
        segment's start time (viridis of :func:`lambda_scale`)."""
        t = np.asarray(traj.t, float)
        idx = decimate(len(r))
        norm, _, _ = lambda_scale(traj.lambda_min)
        tw = np.asarray(traj.t_windows, float)
        window = np.clip(np.searchsorted(tw, t[idx[:-1]], side="right") - 1, 0, max(len(tw) - 1, 0))
        colours = viridis(norm[window] if len(norm) else np.zeros(len(window)))
        self.server.scene.add_line_segments(
            "/selected/lambda",
            segments(r[idx]) + np.float32([0, 0, 0.002]),
            np.repeat(colours[:, None, :], 2, axis=1),
            thickness=5.0,
            thickness_units="screen",
            visible=self.show_lambda,
        )

    def _draw_tube(self, name: str, traj: Trajectory, r: np.ndarray) -> None:
        """The sensitivity tube at level σ = :attr:`tube_level`; rings wider than
        :data:`TUBE_MAX_RADIUS_M` are drawn at that radius, in red (counted in :attr:`tube_capped`)."""
        radius = np.asarray(traj.pi_norm, float) * self.tube_level
        tube_rgb = np.array(lighten(hex_rgb(kind_color(name)), 0.45), np.uint8)
        segs, capped = tube_segments(r, radius, max_radius=TUBE_MAX_RADIUS_M, return_capped=True)
        self.tube_capped = int(np.sum(radius > TUBE_MAX_RADIUS_M))
        colours = np.where(capped[:, None, None], np.array([215, 40, 40], np.uint8), tube_rgb)
        self.server.scene.add_line_segments(
            "/selected/tube",
            segs,
            np.broadcast_to(colours, segs.shape).astype(np.uint8),
            thickness=1.0,
            thickness_units="screen",
            visible=self.show_tube,
        )

    def _draw_flights(self, traj: Trajectory, r: np.ndarray) -> None:
        """The perturbed Monte-Carlo flights around the selection, thin grey (when shown)."""
        mc = np.asarray(traj.mc_r, float)
        coarse = decimate(len(r), FLIGHT_SEGMENTS)
        flights = [segments(f[coarse]) for f in mc] or [np.zeros((1, 2, 3), np.float32)]
        self.server.scene.add_line_segments(
            "/selected/flights",
            np.concatenate(flights),
            (120, 120, 120),
            thickness=1.0,
            thickness_units="screen",
            visible=self.show_flights and len(mc) > 0,
        )

    # ------------------------------------------------------------------ animation
    def start(self) -> None:
        """Start the animation of the quadrotor (:meth:`FlightAnimation.start`)."""
        self.animation.start()

    def stop(self) -> None:
        self.animation.stop()


def _add_ground(scene, lo: np.ndarray, hi: np.ndarray) -> None:
    """A grid under the admissible box ``lo``..``hi`` [m], 1 m wider than it."""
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


def _add_box(scene, lo: np.ndarray, hi: np.ndarray) -> None:
    """The admissible box's twelve edges and its extent as a label."""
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


def _add_markers(scene, start: np.ndarray, target: np.ndarray) -> None:
    """The start (green) and target (red, with its yaw as a frame) markers, labelled."""
    _add_marker(scene, "start", (60, 170, 60), start)
    _add_marker(scene, "target", (215, 50, 40), target)
    yaw = float(target[3])
    scene.add_frame(
        "/markers/target/yaw",
        axes_length=0.2,
        axes_radius=0.008,
        wxyz=(math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)),
    )


def _add_marker(scene, name: str, colour: tuple[int, int, int], position: np.ndarray) -> None:
    """A small sphere at ``position[:3]`` [m] with its name above it."""
    scene.add_icosphere(
        f"/markers/{name}",
        radius=0.05,
        color=colour,
        position=tuple(position[:3]),
        cast_shadow=False,
        receive_shadow=False,
    )
    scene.add_label(f"/markers/{name}/label", name, position=(0.0, 0.0, 0.08), anchor="bottom-center")
