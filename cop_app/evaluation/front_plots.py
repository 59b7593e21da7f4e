"""Pure plotly figures of the computed Pareto front: ``points -> go.Figure`` (no server, no state).

:func:`parallel_coordinates_figure` draws every computed point as a line over F_Π, F_Θ, F_E2LOG
and, when evaluated, the median tracking error and the median EKF relative standard deviations.
Feasible points are coloured by their F_E2LOG; infeasible ones are grey (never offered as results);
the selected point is drawn in red on top. Points that were not evaluated sit at ``n/a`` below
each median axis. :func:`hypervolume_figure` plots the hypervolume history.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import plotly.graph_objects as go

from cop_app.planning.front import FrontPoint

OBJECTIVE_AXES = (("F_Π [m s]", 0), ("F_Θ [(rev/s)² s]", 1), ("F_E2LOG [-]", 2))
SELECTED_COLOR = "#d62728"
INFEASIBLE_COLOR = "#b0b0b0"


def _median_label(key: str) -> str:
    if key.startswith("tracking_median_m@"):
        level = float(key.split("@", 1)[1])
        return f"tracking median [mm] ±{level * 100:g} %"
    return {"kf_rel_std_median": "σ_kf/kf median", "km_rel_std_median": "σ_km/km median"}.get(key, key)


NA_LEVEL = -0.12
"""Height (axis units: 0 = the axis minimum, 1 = its maximum) of a value that was not evaluated."""


def _axis(values: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Values scaled to [0, 1] over their finite range (NaN -> :data:`NA_LEVEL`), and the range."""
    v = np.asarray(values, float)
    ok = np.isfinite(v)
    if not ok.any():
        return np.full(v.shape, NA_LEVEL), math.nan, math.nan
    lo, hi = float(v[ok].min()), float(v[ok].max())
    span = hi - lo if hi > lo else 1.0
    y = np.where(ok, (v - lo) / span, NA_LEVEL)
    if hi == lo:
        y = np.where(ok, 0.5, NA_LEVEL)
    return y, lo, hi


_PALETTE = ("#440154", "#3b528b", "#21918c", "#5ec962", "#fde725")
"""Colours of the feasible points from low to high F_E2LOG (viridis stops)."""


def _columns(pts: Sequence[FrontPoint], F: np.ndarray) -> list[tuple[str, np.ndarray, float]]:
    """(label, values, display scale) of each axis: the objectives, then every finite median."""
    columns = [(label, F[:, i], 1.0) for label, i in OBJECTIVE_AXES]
    median_keys = sorted({k for p in pts for k, v in p.medians.items() if math.isfinite(v)})
    for k in median_keys:
        vals = np.asarray([p.medians.get(k, math.nan) for p in pts], float)
        columns.append((_median_label(k), vals, 1e3 if k.startswith("tracking") else 1.0))
    return columns


def _line_style(selected: bool, feasible: bool, rank: float) -> dict:
    """A polyline's style: the selection red and thick, infeasible grey dotted, else by ``rank`` in [0, 1]."""
    if selected:
        return {"color": SELECTED_COLOR, "width": 4}
    if not feasible:
        return {"color": INFEASIBLE_COLOR, "width": 1.5, "dash": "dot"}
    return {"color": _PALETTE[min(int(rank * (len(_PALETTE) - 1) + 0.5), len(_PALETTE) - 1)], "width": 2}


def _axis_marks(fig: go.Figure, axes) -> None:
    """A vertical line per axis with its smallest and largest value at its ends."""
    for k, (_, lo, hi) in enumerate(axes):
        fig.add_shape(type="line", x0=k, x1=k, y0=0, y1=1, line={"color": "#444", "width": 1})
        for y, value in ((0.0, lo), (1.0, hi)):
            if math.isfinite(value):
                fig.add_annotation(
                    x=k, y=y, text=f"{value:.4g}", showarrow=False, xshift=-4, xanchor="right", font={"size": 9}
                )


def parallel_coordinates_figure(
    points: Sequence[FrontPoint], selected: str | None = None, title: str = "Computed front"
) -> go.Figure:
    """Parallel coordinates of ``points``: one polyline per point over the objectives, then the
    evaluation medians when any point has them.

    Each axis runs from the smallest (bottom) to the largest (top) value over the points, labelled
    in its own units; a point without that value sits at ``n/a`` below the axis. Drawn with plain
    SVG line traces (no WebGL: the dashboard also runs on software rendering). Feasible points are
    coloured by F_E2LOG (dark = low), infeasible ones grey and dashed, the selection red and thick.

    Args:
        points: the computed front (:func:`cop_app.app.front_points.computed_front`).
        selected: the name of the selected point.
    """
    pts = list(points)
    fig = go.Figure()
    if not pts:
        fig.update_layout(title=title + ": no points yet", height=360)
        return fig
    F = np.asarray([p.F for p in pts], float)
    columns = _columns(pts, F)
    axes = [_axis(values * scale) for _, values, scale in columns]
    Y = np.column_stack([a[0] for a in axes])
    feasible = np.asarray([p.feasible for p in pts])
    shade = _e2log_shade(F[:, 2], feasible)
    for i in _draw_order(pts, feasible, selected):
        fig.add_trace(_polyline(pts[i], i, columns, Y[i], bool(feasible[i]), pts[i].name == selected, shade[i]))
    _axis_marks(fig, axes)
    if np.any(Y == NA_LEVEL):
        fig.add_annotation(x=-0.35, y=NA_LEVEL, text="n/a", showarrow=False, font={"size": 9, "color": "#888"})
    _layout(fig, [c[0] for c in columns], f"{title} ({_summary(pts, feasible, selected)})")
    return fig


def _summary(pts: list[FrontPoint], feasible: np.ndarray, selected: str | None) -> str:
    """``"12 points, 2 infeasible (grey); selected in red"`` for the title."""
    n_bad = int((~feasible).sum())
    sel = any(p.name == selected for p in pts)
    return (
        f"{len(pts)} points" + (f", {n_bad} infeasible (grey)" if n_bad else "") + ("; selected in red" if sel else "")
    )


def _layout(fig: go.Figure, labels: list[str], title: str) -> None:
    """One labelled x position per axis, no y axis (each axis has its own scale), a white background."""
    x = list(range(len(labels)))
    fig.update_layout(
        title={"text": title, "font": {"size": 13}},
        height=400,
        margin={"l": 40, "r": 20, "t": 60, "b": 90},
        xaxis={
            "tickvals": x,
            "ticktext": labels,
            "tickangle": -25,
            "range": [-0.6, len(x) - 0.4],
            "showgrid": False,
        },
        yaxis={"visible": False, "range": [NA_LEVEL - 0.08, 1.08]},
        plot_bgcolor="white",
    )


def _draw_order(pts: list[FrontPoint], feasible: np.ndarray, selected: str | None) -> list[int]:
    """Point indices in drawing order: infeasible first, the selected point last (on top)."""
    return sorted(range(len(pts)), key=lambda i: (pts[i].name == selected, feasible[i]))


def _e2log_shade(e: np.ndarray, feasible: np.ndarray) -> np.ndarray:
    """(n,) colour position in [0, 1] of each point: its rank by F_E2LOG among the feasible points."""
    order = np.argsort(np.argsort(np.where(feasible, e, np.inf)))
    n_ok = max(int(feasible.sum()) - 1, 1)
    return order / n_ok


def _polyline(p: FrontPoint, i: int, columns, y: np.ndarray, feasible: bool, selected: bool, shade: float):
    """Point ``p`` (row ``i`` of the ``columns``) as a line over the axes at the drawn heights ``y``,
    with its values in the hover."""
    line = _line_style(selected, feasible, shade)
    hover = [
        f"{p.name}<br>{label}: {'n/a' if not math.isfinite(v * scale) else f'{v * scale:.4g}'}"
        for (label, values, scale), v in zip(columns, [c[1][i] for c in columns], strict=True)
    ]
    return go.Scatter(
        x=list(range(len(columns))),
        y=y,
        mode="lines+markers",
        line=line,
        marker={"size": 5},
        name=p.name if feasible else f"{p.name} (infeasible)",
        hovertext=hover,
        hoverinfo="text",
        showlegend=False,
    )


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
