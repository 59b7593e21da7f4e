"""Colours and line geometry of the 3-D scene: pure functions, arrays in, arrays out.

* :func:`viridis` and :func:`lambda_scale`: the observability colour of an E2LOG window, from
  ``log10 λ_min`` scaled over its 5th percentile .. maximum (dark = poorly observable, yellow =
  well observable);
* :func:`decimate` and :func:`segments`: a polyline as at most :data:`MAX_SEGMENTS` line
  segments (wide lines are what a software-rendered browser spends its frames on);
* :func:`tube_segments`: the sensitivity tube, rings of a given radius [m] normal to the path,
  joined by four lines, capped at a maximum radius.
"""

from __future__ import annotations

import math

import numpy as np

MAX_SEGMENTS = 150
"""Curves are decimated to at most this many segments (the animation uses every sample): wide lines
are what a software-rendered browser spends its frames on."""
FLIGHT_SEGMENTS = 80
"""Segments per perturbed flight."""
TUBE_RINGS = 24
RING_SIDES = 12
VIRIDIS = ("#440154", "#482878", "#3e4989", "#31688e", "#26828e", "#1f9e89", "#35b779", "#6ece58", "#b5de2b", "#fde725")


def hex_rgb(color: str) -> tuple[int, int, int]:
    """``"#rrggbb"`` -> (r, g, b) in 0..255."""
    h = color.lstrip("#")
    return int(h[0:2], 16), int(h[2:4], 16), int(h[4:6], 16)


def lighten(rgb, amount: float) -> tuple[int, int, int]:
    """``rgb`` moved towards white by ``amount`` in [0, 1]."""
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


def decimate(n_samples: int, max_segments: int = MAX_SEGMENTS) -> np.ndarray:
    """Indices of at most ``max_segments + 1`` of ``n_samples`` samples, evenly spaced, first and last kept."""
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
