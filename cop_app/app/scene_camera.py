"""Framing the 3-D scene: what a camera must show, and where it must stand to show it.

:func:`scene_bounds` is the box of everything drawn for a problem (admissible box, start, target,
the Pareto inset); :func:`fit_camera` places a camera looking at a box from
:data:`CAMERA_DIRECTION` so that the box's bounding sphere fits the narrower of the vertical and
horizontal fields of view. World frame, z up (docs/DESIGN.md §1); lengths in m.
"""

from __future__ import annotations

import math

import numpy as np

from cop_app.app.scene_pareto import PARETO_SIZE, pareto_origin

CAMERA_DIRECTION = np.array([-0.55, -1.0, 0.62])
"""Direction from the scene centre to the camera (world frame, z up): from the front left, above."""
DEFAULT_FOV_RAD = math.radians(50.0)
INITIAL_ASPECT = 0.54
"""Width / height of the 3-D view that a new tab's camera is fitted for: 1280×800 with both panels
docked (the narrowest layout; a wider window shows the same scene with room to spare). *Fit all in
view* fits the clicking tab's own size."""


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
