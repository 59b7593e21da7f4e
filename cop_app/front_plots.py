"""Pure plotly figures of the computed Pareto front: ``points -> go.Figure`` (no server, no state).

:func:`parallel_coordinates_figure` draws every computed point as a line over F_Π, F_Θ, F_E2LOG
and, when evaluated, the median tracking error and the median EKF relative standard deviations.
Feasible points are coloured by their F_E2LOG; infeasible ones are grey (never offered as results);
the selected point is drawn in red on top. Points that were not evaluated sit on an ``n/a`` tick
below each median axis.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import plotly.graph_objects as go

from cop_app.front import FrontPoint

OBJECTIVE_AXES = (("F_Π [m s]", 0), ("F_Θ [(rev/s)² s]", 1), ("F_E2LOG [-]", 2))
SELECTED_COLOR = "#d62728"
INFEASIBLE_COLOR = "#b0b0b0"


def _median_label(key: str) -> str:
    if key.startswith("tracking_median_m@"):
        level = float(key.split("@", 1)[1])
        return f"tracking median [mm] ±{level * 100:g} %"
    return {"kf_rel_std_median": "σ_kf/kf median", "km_rel_std_median": "σ_km/km median"}.get(key, key)


def _dimension(label: str, values: np.ndarray, scale: float = 1.0) -> dict:
    """A parcoords dimension; NaN values go to an ``n/a`` tick below the range."""
    v = np.asarray(values, float) * scale
    ok = np.isfinite(v)
    if not ok.any():
        return {"label": label, "values": np.zeros_like(v), "tickvals": [0.0], "ticktext": ["n/a"]}
    lo, hi = float(v[ok].min()), float(v[ok].max())
    span = hi - lo if hi > lo else max(abs(hi), 1.0) * 0.1
    if ok.all():
        return {"label": label, "values": v, "range": [lo - 0.02 * span, hi + 0.02 * span]}
    na = lo - 0.25 * span
    ticks = list(np.linspace(lo, hi, 4))
    return {
        "label": label,
        "values": np.where(ok, v, na),
        "range": [na - 0.02 * span, hi + 0.02 * span],
        "tickvals": [na, *ticks],
        "ticktext": ["n/a", *[f"{t:.3g}" for t in ticks]],
    }


def parallel_coordinates_figure(
    points: Sequence[FrontPoint], selected: str | None = None, title: str = "Computed front"
) -> go.Figure:
    """Parallel coordinates of ``points`` (objectives, then evaluation medians when any point has them).

    Args:
        points: the computed front (:func:`cop_app.app.front_sweep.computed_front`).
        selected: the name of the selected point (drawn red).
    """
    pts = list(points)
    fig = go.Figure()
    if not pts:
        fig.update_layout(title=title + ": no points yet", height=360)
        return fig
    F = np.asarray([p.F for p in pts], float)
    dims = [_dimension(label, F[:, i]) for label, i in OBJECTIVE_AXES]
    median_keys = sorted({k for p in pts for k, v in p.medians.items() if math.isfinite(v)})
    for k in median_keys:
        vals = np.asarray([p.medians.get(k, math.nan) for p in pts], float)
        dims.append(_dimension(_median_label(k), vals, 1e3 if k.startswith("tracking") else 1.0))
    feasible = np.asarray([p.feasible for p in pts])
    sel = np.asarray([p.name == selected for p in pts])
    # colour value: 0 = infeasible (grey), 1 = selected (red), else F_E2LOG rank in (0.1, 0.9)
    e = F[:, 2]
    rank = np.zeros(len(pts))
    if feasible.any():
        order = np.argsort(np.argsort(np.where(feasible, e, np.inf)))
        n_ok = int(feasible.sum())
        rank = 0.15 + 0.7 * order / max(n_ok - 1, 1)
    colour = np.where(feasible, rank, 0.0)
    colour = np.where(sel, 1.0, colour)
    colorscale = [
        [0.0, INFEASIBLE_COLOR],
        [0.1, INFEASIBLE_COLOR],
        [0.15, "#440154"],
        [0.5, "#21918c"],
        [0.85, "#fde725"],
        [0.9, SELECTED_COLOR],
        [1.0, SELECTED_COLOR],
    ]
    fig.add_trace(
        go.Parcoords(
            line={"color": colour, "colorscale": colorscale, "cmin": 0.0, "cmax": 1.0},
            dimensions=dims,
            labelangle=-20,
            labelfont={"size": 11},
            tickfont={"size": 9},
        )
    )
    n_bad = int((~feasible).sum())
    sub = (
        f"{len(pts)} points"
        + (f", {n_bad} infeasible (grey)" if n_bad else "")
        + ("; selected in red" if sel.any() else "")
    )
    fig.update_layout(
        title={"text": f"{title} ({sub})", "font": {"size": 13}},
        height=380,
        margin={"l": 60, "r": 40, "t": 80, "b": 30},
    )
    return fig


def hypervolume_figure(history: Sequence[tuple[int, float]]) -> go.Figure:
    """The hypervolume of the computed set against the number of feasible points (as the sweep went)."""
    fig = go.Figure()
    if history:
        n, hv = zip(*history, strict=True)
        fig.add_trace(go.Scatter(x=list(n), y=list(hv), mode="lines+markers", name="hypervolume"))
    fig.update_layout(
        xaxis_title="feasible points",
        yaxis_title="hypervolume (normalised, ref 1.1)",
        height=220,
        margin={"l": 60, "r": 20, "t": 20, "b": 40},
    )
    return fig
