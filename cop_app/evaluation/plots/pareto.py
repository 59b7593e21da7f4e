"""The Pareto scatter: computed trajectories in objective space, with the utopia and nadir points."""

from __future__ import annotations

import html
from collections.abc import Mapping, Sequence

import numpy as np
import plotly.graph_objects as go

from cop_app.evaluation.plots.kinds import KIND_SYMBOLS, POINT_KIND_RE, kind_color, kind_label, sort_kinds
from cop_app.evaluation.plots.layout import compact_layout, log_ticks
from cop_app.planning import tchebycheff as tch

PARETO_SCALES: tuple[str, ...] = ("log", "linear", "normalised")
"""Axis scales of :func:`pareto_figure`: log (F_E2LOG drawn as λ_min = −F_E2LOG), linear, and
normalised by utopia (0) and nadir (1)."""

AXIS_TITLES: dict[str, str] = {
    "F_Pi": "F_Π = ∫‖Π_r‖ dt [m·s]",
    "F_Theta": "F_Θ = ∫‖Θ‖ dt [(rev/s)²·s]",
    "F_E2LOG": "F_E2LOG = −λ_min [–]",
}
"""Axis title of each objective (relative sensitivities, i.e. per unit of p/p_c; docs/DESIGN.md §5)."""

LOG_AXIS_TITLES: dict[str, str] = {
    "F_Pi": "F_Π = ∫‖Π_r‖ dt [m·s], log",
    "F_Theta": "F_Θ = ∫‖Θ‖ dt [(rev/s)²·s], log",
    "F_E2LOG": "λ_min = −F_E2LOG [–], log",
}
"""Axis titles of the log scale: F_E2LOG is negative, so its log axis shows λ_min = −F_E2LOG."""

NORMALISED_AXIS_TITLES: dict[str, str] = {
    "F_Pi": "F_Π normalised (utopia 0, nadir 1) [–]",
    "F_Theta": "F_Θ normalised (utopia 0, nadir 1) [–]",
    "F_E2LOG": "F_E2LOG normalised (utopia 0, nadir 1) [–]",
}

_OBJECTIVE_INDEX: dict[str, int] = {"F_Pi": 0, "F_Theta": 1, "F_E2LOG": 2}


def _fmt_weights(w) -> str:
    return "–" if w is None else "(" + ", ".join(f"{float(v):.2f}" for v in w) + ")"


def _objective_hover(label: str, F: np.ndarray, weights=None, rho: float | None = None) -> str:
    head = f"<b>{html.escape(label)}</b>"
    if weights is not None:
        head += f"<br>w = {_fmt_weights(weights)}"
    if rho is not None:
        head += f", ρ = {float(rho):.2g}"
    return (
        f"{head}<br>F_Π = {F[0]:.4g} m·s<br>F_Θ = {F[1]:.4g} (rev/s)²·s<br>F_E2LOG = {F[2]:.4g} (λ_min = {-F[2]:.4g})"
    )


def _pareto_transform(scale: str, utopia, nadir):
    """``f(F (n, 3)) -> (n, 3)`` drawn coordinates of a scale, NaN where the scale cannot draw a value."""
    if scale == "linear":
        return lambda F: np.asarray(F, dtype=float)
    if scale == "log":

        def to_log(F):
            G = np.asarray(F, dtype=float) * np.array([1.0, 1.0, -1.0])  # λ_min = −F_E2LOG
            return np.where(G > 0, G, np.nan)

        return to_log
    if utopia is None or nadir is None:
        raise ValueError("scale 'normalised' needs the utopia and the nadir")
    u, n = np.asarray(utopia, dtype=float), np.asarray(nadir, dtype=float)
    span = np.where(np.abs(n - u) > 1e-300, n - u, 1.0)
    return lambda F: (np.asarray(F, dtype=float) - u) / span


def pareto_figure(
    points: Sequence[Mapping],
    utopia: np.ndarray | None,
    nadir: np.ndarray | None,
    axes: tuple[str, str] = ("F_Pi", "F_E2LOG"),
    scale: str = "linear",
) -> go.Figure:
    """Scatter of computed trajectories in objective space, with the utopia and nadir points.

    Args:
        points: mappings with ``"label"`` (str), ``"kind"`` (str), ``"F"`` (3,) = (F_Π, F_Θ, F_E2LOG)
            and optionally ``"id"`` (int), ``"weights"`` (3,), ``"rho"`` (float), ``"infeasible"``
            (the reason, str; such a point is drawn grey with an x and is no candidate).
        utopia: (3,) utopia point F^O (best value of each objective on its own; star marker), or None.
        nadir: (3,) nadir point F^N (worst value of each objective over the single-objective
            optima; x marker), or None.
        axes: the two objectives on (x, y), from ``"F_Pi"``, ``"F_Theta"``, ``"F_E2LOG"``.
        scale: ``"linear"``; ``"log"`` (both axes logarithmic, F_E2LOG drawn as λ_min = −F_E2LOG;
            values ≤ 0 cannot be drawn and are counted in a note); ``"normalised"``
            ((F − F^O)/(F^N − F^O): utopia at 0, nadir at 1; needs both).

    Returns:
        A figure with one marker trace per stage kind (display order, symbol :data:`KIND_SYMBOLS`),
        one trace "Pareto points (id)" with every user point (a circle in its own colour, its id
        as text), then the utopia and nadir traces. ``customdata[i]`` is the i-th point's ``id``
        (None without one); hover shows the label, w, ρ and all three objectives with units. A point
        dominated by another point of ``points`` (:func:`cop_app.planning.tchebycheff.dominators`) is drawn
        open and its hover names the dominating points.

    Raises:
        ValueError: an unknown axis name or scale, a point whose ``F`` is not of shape (3,), or
            ``"normalised"`` without utopia and nadir.
    """
    ix, iy = _axis_indices(axes, scale)
    transform = _pareto_transform(scale, utopia, nadir)
    groups = _pareto_groups(points)
    fig = go.Figure()
    hidden = _add_point_traces(fig, points, groups, transform, ix, iy)
    _add_reference_traces(fig, utopia, nadir, transform, ix, iy)
    _style_axes(fig, points, axes, scale, transform, ix, iy)
    if hidden:
        _note_undrawable(fig, hidden)
    compact_layout(fig, height=420)
    fig.update_layout(
        modebar={"orientation": "v"},
        margin={"l": 70, "r": 40, "t": 70, "b": 55},
        legend={"font": {"size": 11}, "itemwidth": 30, "tracegroupgap": 2},
    )
    return fig


def _axis_indices(axes: tuple[str, str], scale: str) -> tuple[int, int]:
    """Objective indices (into F) of the x and y axes; checks the axis names and the scale."""
    for a in axes:
        if a not in _OBJECTIVE_INDEX:
            raise ValueError(f"axes: unknown objective {a!r}, allowed {sorted(_OBJECTIVE_INDEX)}")
    if scale not in PARETO_SCALES:
        raise ValueError(f"scale: unknown {scale!r}, allowed {list(PARETO_SCALES)}")
    return _OBJECTIVE_INDEX[axes[0]], _OBJECTIVE_INDEX[axes[1]]


def _add_point_traces(fig: go.Figure, points, groups: dict[str, list[int]], transform, ix: int, iy: int) -> int:
    """One marker trace per group, stages in display order and then the user points; returns how
    many points the scale cannot draw."""
    # dominated points (by any other point shown, in all three objectives) are drawn hollow
    dominators = tch.dominators([p["F"] for p in points])
    hidden = 0
    order = [k for k in sort_kinds([g for g in groups if g != "points"])] + (["points"] if "points" in groups else [])
    for group in order:
        trace, n_hidden = _pareto_group_trace(group, groups[group], points, dominators, transform, ix, iy)
        fig.add_trace(trace)
        hidden += n_hidden
    return hidden


def _add_reference_traces(fig: go.Figure, utopia, nadir, transform, ix: int, iy: int) -> None:
    """The utopia (star) and nadir (x) markers, each when given."""
    for ref, label, symbol in (
        (utopia, "utopia (best of each objective)", "star"),
        (nadir, "nadir (worst of the single-objective optima)", "x"),
    ):
        if ref is not None:
            fig.add_trace(_reference_trace(np.asarray(ref, dtype=float).ravel(), label, symbol, transform, ix, iy))


def _style_axes(fig: go.Figure, points, axes: tuple[str, str], scale: str, transform, ix: int, iy: int) -> None:
    """Axis titles and types of the scale; on the log scale, decade ticks over the drawn values."""
    titles = {"linear": AXIS_TITLES, "log": LOG_AXIS_TITLES, "normalised": NORMALISED_AXIS_TITLES}[scale]
    axis_type = "log" if scale == "log" else "linear"
    fig.update_xaxes(title_text=titles[axes[0]], type=axis_type, exponentformat="power")
    fig.update_yaxes(title_text=titles[axes[1]], type=axis_type, exponentformat="power")
    if scale == "log":  # plotly's own log ticks label the in-between digits ("2", "5")
        drawn = np.array([transform(np.asarray(p["F"], dtype=float)[None, :])[0] for p in points]).reshape(-1, 3)
        for update, i in ((fig.update_xaxes, ix), (fig.update_yaxes, iy)):
            tickvals, ticktext = log_ticks(drawn[:, i])
            if tickvals:
                update(tickvals=tickvals, ticktext=ticktext)


def _note_undrawable(fig: go.Figure, hidden: int) -> None:
    """A note in the lower-left corner: how many points have a value the log axis cannot draw."""
    fig.add_annotation(
        text=f"{hidden} point(s) with a value ≤ 0 cannot be drawn on a log axis: choose linear",
        showarrow=False,
        xref="paper",
        yref="paper",
        x=0.0,
        y=0.0,
        xanchor="left",
        yanchor="bottom",
        font={"size": 11, "color": "#a33"},
    )


def _pareto_groups(points: Sequence[Mapping]) -> dict[str, list[int]]:
    """Stage kind (or ``"points"`` for every user point) -> indices of its points; checks each ``F``."""
    groups: dict[str, list[int]] = {}
    for i, p in enumerate(points):
        F = np.asarray(p["F"], dtype=float)
        if F.shape != (3,):
            raise ValueError(f"point {p.get('label', '?')!r}: F must have shape (3,), got {F.shape}")
        kind = str(p["kind"])
        groups.setdefault("points" if POINT_KIND_RE.match(kind) else kind, []).append(i)
    return groups


def _pareto_group_trace(group: str, idx: list[int], points, dominators, transform, ix: int, iy: int):
    """(the marker trace of one group of :func:`pareto_figure`, how many of its points cannot be drawn)."""
    pts = [points[i] for i in idx]
    doms = [[str(points[a]["label"]) for a in dominators[i]] for i in idx]
    Fs = np.array([np.asarray(p["F"], dtype=float) for p in pts])
    XY = transform(Fs)[:, [ix, iy]]
    hidden = int(np.sum(~np.all(np.isfinite(XY), axis=1)))
    bad = [p.get("infeasible") for p in pts]
    colours = ["#b0b0b0" if b else kind_color(str(p["kind"])) for p, b in zip(pts, bad, strict=True)]
    base = "circle" if group == "points" else KIND_SYMBOLS.get(group, "circle")
    symbols = ["x-thin-open" if b else (base + "-open" if d else base) for d, b in zip(doms, bad, strict=True)]
    hover = []
    for p, F, d, b in zip(pts, Fs, doms, bad, strict=True):
        h = _objective_hover(str(p["label"]), F, p.get("weights"), p.get("rho"))
        if d:
            h += f"<br><i>dominated by {html.escape(', '.join(d))}</i>"
        if b:
            h += f"<br><b>infeasible:</b> {html.escape(str(b))}"
        hover.append(h)
    is_points = group == "points"
    trace = go.Scatter(
        x=XY[:, 0],
        y=XY[:, 1],
        mode="markers+text" if is_points else "markers",
        name="points (id)" if is_points else kind_label(group),
        text=[str(p.get("id", "")) for p in pts] if is_points else None,
        textposition="top center",
        textfont={"size": 10, "color": colours},
        marker={
            "color": colours,
            "size": 10 if is_points else 13,
            "symbol": symbols,
            "line": {"color": colours, "width": 1.5},
        },
        customdata=[int(p["id"]) if p.get("id") is not None else None for p in pts],
        hovertext=hover,
        hoverinfo="text",
    )
    return trace, hidden


def _reference_trace(F: np.ndarray, label: str, symbol: str, transform, ix: int, iy: int) -> go.Scatter:
    """The utopia or nadir marker of :func:`pareto_figure`."""
    XY = transform(F[None, :])[0]
    return go.Scatter(
        x=[XY[ix]],
        y=[XY[iy]],
        mode="markers",
        name=label.split(" (")[0],
        marker={"symbol": symbol + "-open", "size": 15, "color": "black", "line": {"width": 2}},
        hovertext=[_objective_hover(label, F)],
        hoverinfo="text",
    )
