r"""Pure plot builders ``data -> plotly.graph_objects.Figure`` for COP Studio (paper Sec. IV, Figs. 3-5).

Nothing here touches a server, a file or a thread: every function takes plain numpy / mapping data
and returns a :class:`plotly.graph_objects.Figure` (or, for :func:`figure_to_html`, a string), so
each one is testable on synthetic data.

Trajectory kinds are drawn in the fixed order :data:`KIND_ORDER` with the fixed colours
:data:`KIND_COLORS`; user-defined Pareto points ``"point-<id>"`` take a purple palette
(:func:`kind_color`).

Cost normalisation of the convergence plot (paper Fig. 3, Sec. IV-B-1). Each run ``k`` is divided
by its initial value so runs of different magnitude average meaningfully:

.. math::
    \hat U_{\mathrm{SIS},k}(i) = \frac{U_{\mathrm{SIS},k}(i)}{U_{\mathrm{SIS},k}(0)}, \qquad
    \hat U_{\mathrm{COP},k}(i) = \frac{U_{\mathrm{COP},k}(i)}{U_{\mathrm{COP},k}(0)}.

For E2LOG the paper plots the *inverse* (the Gramian's smallest eigenvalue can grow unbounded).
With :math:`F_{\mathrm{E^2LOG}} = -\lambda_{\min}` (brief Sec. 5),

.. math::
    \hat F_{\mathrm{E^2LOG},k}(i) = \frac{F_{\mathrm{E^2LOG},k}(0)}{F_{\mathrm{E^2LOG},k}(i)}
    = \frac{1/\lambda_{\min,k}(i)}{1/\lambda_{\min,k}(0)},

the normalised :math:`1/\lambda_{\min}`. All three curves therefore share one convention: they start
at 1 and **smaller is better** (a value below the dotted line at 1 is an improvement). A
non-positive ``λ_min`` (``F_E2LOG >= 0``) or a zero initial cost has no meaningful ratio and is
drawn as a gap (NaN). Runs of different length are padded with their last value; the band is the
mean ± 1 population standard deviation (``ddof=0``) over runs at each iteration.
"""

from __future__ import annotations

import html
import re
import warnings
from collections.abc import Mapping, Sequence

import numpy as np
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from cop_app import tchebycheff as tch

__all__ = [
    "AXIS_TITLES",
    "COST_COLORS",
    "COST_LABELS",
    "KIND_COLORS",
    "KIND_LABELS",
    "KIND_ORDER",
    "POINT_PALETTE",
    "convergence_figure",
    "convergence_statistics",
    "estimation_box_figure",
    "figure_to_html",
    "kind_color",
    "kind_label",
    "normalise_history",
    "pad_histories",
    "pareto_figure",
    "sort_kinds",
    "timeseries_figure",
    "tracking_box_figure",
]

KIND_ORDER: list[str] = ["init", "pi", "theta", "e2log", "sis", "cop"]
"""Display order of the trajectory kinds; user points ``"point-<id>"`` follow, sorted by id."""

KIND_COLORS: dict[str, str] = {
    "init": "#7f7f7f",  # grey
    "pi": "#8ecae6",  # light blue
    "theta": "#17a2a0",  # teal
    "e2log": "#ff7f0e",  # orange
    "sis": "#1f77b4",  # blue
    "cop": "#2ca02c",  # green
}
"""Fixed colour of each trajectory kind (hex RGB)."""

KIND_LABELS: dict[str, str] = {
    "init": "INIT",
    "pi": "Π-optimal",
    "theta": "Θ-optimal",
    "e2log": "E2LOG",
    "sis": "SIS",
    "cop": "COP",
}
"""Display label of each trajectory kind."""

POINT_PALETTE: list[str] = ["#9467bd", "#c39bd3", "#6a3d9a", "#b279a2", "#8e6bbf", "#d4a6e8", "#5e3c99", "#a05195"]
"""Purple-ish palette for user Pareto points ``"point-<id>"`` (cycled by id)."""

COST_COLORS: dict[str, str] = {
    "sis": KIND_COLORS["sis"],
    "e2log": KIND_COLORS["e2log"],
    "cop": KIND_COLORS["cop"],
    "U": "#9467bd",
}
"""Cost-history colours of Fig. 3: SIS cost blue, E2LOG cost orange, COP cost green; a user point's
own Tchebycheff utility purple."""

COST_LABELS: dict[str, str] = {
    "sis": "U_SIS / U_SIS(0)",
    "e2log": "λ_min(0) / λ_min  (inverse E2LOG)",
    "cop": "U_COP / U_COP(0)",
    "U": "U_w / U_w(0)  (the point's own utility)",
}
"""Legend label of each normalised cost history."""

AXIS_TITLES: dict[str, str] = {
    "F_Pi": "F_Π = ∫‖Π_r‖ dt [m·s]",
    "F_Theta": "F_Θ = ∫‖Θ‖ dt [(rev/s)²·s]",
    "F_E2LOG": "F_E2LOG = −λ_min [–]",
}
"""Axis title of each objective (relative sensitivities, i.e. per unit of p/p_c; brief Sec. 5)."""

_OBJECTIVE_INDEX: dict[str, int] = {"F_Pi": 0, "F_Theta": 1, "F_E2LOG": 2}
_COST_ORDER: list[str] = ["sis", "e2log", "cop", "U"]
_POINT_RE = re.compile(r"^point-(\d+)$")
_TEMPLATE = "plotly_white"
_FALLBACK_COLORS: list[str] = ["#8c564b", "#e377c2", "#bcbd22", "#17becf", "#d62728"]


# --------------------------------------------------------------------------------------------------
# Kinds: order, colour, label
# --------------------------------------------------------------------------------------------------
def _kind_rank(kind: str) -> tuple[int, int, str]:
    if kind in KIND_ORDER:
        return (0, KIND_ORDER.index(kind), kind)
    m = _POINT_RE.match(kind)
    if m:
        return (1, int(m.group(1)), kind)
    return (2, 0, kind)


def sort_kinds(kinds: Sequence[str]) -> list[str]:
    """Kinds in display order: :data:`KIND_ORDER`, then ``point-<id>`` by id, then others by name."""
    return sorted(dict.fromkeys(kinds), key=_kind_rank)


def kind_color(kind: str) -> str:
    """Hex colour of a kind: fixed for :data:`KIND_ORDER`, purple palette for ``point-<id>``."""
    if kind in KIND_COLORS:
        return KIND_COLORS[kind]
    m = _POINT_RE.match(kind)
    if m:
        return POINT_PALETTE[int(m.group(1)) % len(POINT_PALETTE)]
    # Unknown kinds: a stable (hash-seed independent) pick from a neutral fallback palette.
    return _FALLBACK_COLORS[sum(kind.encode()) % len(_FALLBACK_COLORS)]


def kind_label(kind: str) -> str:
    """Display label of a kind (:data:`KIND_LABELS`; ``point-7`` becomes ``"Point 7"``)."""
    if kind in KIND_LABELS:
        return KIND_LABELS[kind]
    m = _POINT_RE.match(kind)
    if m:
        return f"Point {m.group(1)}"
    return kind


def _rgba(hex_color: str, alpha: float) -> str:
    h = hex_color.lstrip("#")
    r, g, b = (int(h[i : i + 2], 16) for i in (0, 2, 4))
    return f"rgba({r},{g},{b},{alpha})"


def _compact_layout(fig: go.Figure, height: int, title: str | None = None) -> go.Figure:
    fig.update_layout(
        template=_TEMPLATE,
        height=height,
        margin={"l": 60, "r": 20, "t": 60 if title else 40, "b": 50},
        legend={"orientation": "h", "yanchor": "bottom", "y": 1.06, "xanchor": "left", "x": 0.0},
        title={"text": title, "x": 0.01, "y": 0.98} if title else None,
    )
    return fig


# --------------------------------------------------------------------------------------------------
# Fig. 3: convergence
# --------------------------------------------------------------------------------------------------
def normalise_history(history: np.ndarray, cost: str) -> np.ndarray:
    """Normalise one cost history by its initial value (module docstring).

    Args:
        history: (n_iter,) cost per iteration; for ``cost="e2log"`` the values of F_E2LOG = −λ_min.
        cost: ``"sis"``, ``"cop"`` (ratio ``h / h[0]``) or ``"e2log"`` (inverse ``h[0] / h``, i.e.
            normalised 1/λ_min; smaller is better).

    Returns:
        (n_iter,) float array starting at 1; NaN where the ratio is undefined (zero initial cost,
        or λ_min <= 0 for E2LOG).
    """
    h = np.asarray(history, dtype=float).ravel()
    if h.size == 0:
        return h
    with np.errstate(divide="ignore", invalid="ignore"):
        if cost == "e2log":
            out = h[0] / h
            # Only λ_min > 0 (F_E2LOG < 0) at both ends gives a meaningful inverse.
            out[(h >= 0) | (h[0] >= 0)] = np.nan
        else:
            out = h / h[0]
    out[~np.isfinite(out)] = np.nan
    return out


def pad_histories(histories: Sequence[np.ndarray]) -> np.ndarray:
    """Stack histories of different length into (n_runs, n_max), padding each with its last value.

    Empty histories are dropped. Returns shape (0, 0) when nothing is left.
    """
    rows = [np.asarray(h, dtype=float).ravel() for h in histories]
    rows = [r for r in rows if r.size > 0]
    if not rows:
        return np.zeros((0, 0))
    n = max(r.size for r in rows)
    return np.stack([np.pad(r, (0, n - r.size), mode="edge") for r in rows])


def convergence_statistics(runs: Sequence[Mapping[str, np.ndarray]], cost: str) -> tuple[np.ndarray, np.ndarray]:
    """Mean and 1σ (``ddof=0``) of the normalised ``cost`` history over the runs that record it.

    Args:
        runs: one mapping per run (target) with cost histories under ``"sis"``, ``"e2log"``, ``"cop"``.
        cost: which history to reduce; see :func:`normalise_history`.

    Returns:
        ``(mean, std)``, each (n_iter,) with n_iter the longest run; NaN-aware over runs. Both are
        empty when no run has the cost.
    """
    normed = [normalise_history(r[cost], cost) for r in runs if cost in r and r[cost] is not None]
    stack = pad_histories(normed)
    if stack.size == 0:
        return np.zeros(0), np.zeros(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", category=RuntimeWarning)  # all-NaN iterations stay NaN
        return np.nanmean(stack, axis=0), np.nanstd(stack, axis=0)


def convergence_figure(histories: Mapping[str, Sequence[Mapping[str, np.ndarray]]]) -> go.Figure:
    """Paper Fig. 3: normalised cost histories (mean ± 1σ over runs), one subplot per optimisation.

    Args:
        histories: ``histories[kind]`` (kind = the optimisation that produced them, e.g. ``"sis"``,
            ``"e2log"``, ``"cop"``) is a list over runs of mappings with the per-iteration histories
            ``"sis"`` (U_SIS), ``"e2log"`` (F_E2LOG = −λ_min) and optionally ``"cop"`` (U_COP).

    Returns:
        A figure with one subplot per kind (display order), and per recorded cost a filled 1σ band
        trace followed by a mean line trace; a dotted line at 1 in each subplot. Every curve is
        "smaller is better" (E2LOG as normalised 1/λ_min, see the module docstring).
    """
    kinds = [k for k in sort_kinds(list(histories)) if len(histories[k]) > 0]
    ncols = max(len(kinds), 1)
    fig = make_subplots(
        rows=1,
        cols=ncols,
        subplot_titles=[f"{kind_label(k)} optimisation" for k in kinds] or None,
        shared_yaxes=False,
        horizontal_spacing=0.06 if ncols > 1 else 0.0,
    )
    shown: set[str] = set()
    for col, kind in enumerate(kinds, start=1):
        runs = histories[kind]
        for cost in _COST_ORDER:
            mean, std = convergence_statistics(runs, cost)
            if mean.size == 0:
                continue
            it = np.arange(mean.size, dtype=float)
            color = COST_COLORS[cost]
            fig.add_trace(
                go.Scatter(
                    x=np.concatenate([it, it[::-1]]),
                    y=np.concatenate([mean + std, (mean - std)[::-1]]),
                    fill="toself",
                    fillcolor=_rgba(color, 0.2),
                    line={"width": 0},
                    hoverinfo="skip",
                    showlegend=False,
                    legendgroup=cost,
                    name=f"{COST_LABELS[cost]} ±1σ",
                ),
                row=1,
                col=col,
            )
            fig.add_trace(
                go.Scatter(
                    x=it,
                    y=mean,
                    mode="lines",
                    line={"color": color, "width": 2},
                    name=COST_LABELS[cost],
                    legendgroup=cost,
                    showlegend=cost not in shown,
                    hovertemplate="iteration %{x}<br>mean %{y:.3f}<extra>" + kind_label(kind) + "</extra>",
                ),
                row=1,
                col=col,
            )
            shown.add(cost)
        fig.add_hline(y=1.0, line={"dash": "dot", "color": "black", "width": 1}, row=1, col=col)
        fig.update_xaxes(title_text="iteration [–]", row=1, col=col)
    fig.update_yaxes(title_text="normalised cost [–] (smaller is better)", row=1, col=1)
    return _compact_layout(fig, height=380)


# --------------------------------------------------------------------------------------------------
# Figs. 4 and 5: box plots
# --------------------------------------------------------------------------------------------------
def _level_title(level: float) -> str:
    return f"±{float(level) * 100:g} %"


def tracking_box_figure(errors: Mapping[str, Mapping[float, np.ndarray]]) -> go.Figure:
    """Paper Fig. 4: positional mean integral error norm per kind, one subplot per perturbation level.

    Args:
        errors: ``errors[kind][level]`` is a (n_flights,) array of ``(1/T) ∫ ||r − r_d|| dt`` [m], one
            entry per closed-loop flight. ``level`` is the perturbation amplitude as a fraction
            (0.01 is titled "±1 %").

    Returns:
        A figure with one subplot per level (ascending) and one box trace per kind present at that
        level (display order); y values are stored as float32 to halve the JSON size.
    """
    levels = sorted({float(lv) for per_kind in errors.values() for lv in per_kind})
    kinds = sort_kinds(list(errors))
    ncols = max(len(levels), 1)
    fig = make_subplots(
        rows=1, cols=ncols, subplot_titles=[_level_title(lv) for lv in levels] or None, horizontal_spacing=0.08
    )  # independent y-axes: the ±1 % boxes would be squashed on the ±5 % scale
    shown: set[str] = set()
    for col, level in enumerate(levels, start=1):
        for kind in kinds:
            by_level = {float(k): v for k, v in errors[kind].items()}
            if level not in by_level:
                continue
            y = np.asarray(by_level[level], dtype=np.float32).ravel()
            fig.add_trace(
                go.Box(
                    y=y,
                    name=kind_label(kind),
                    marker={"color": kind_color(kind), "size": 3},
                    line={"width": 1.5},
                    boxpoints="outliers",
                    legendgroup=kind,
                    showlegend=kind not in shown,
                    hovertemplate="%{y:.4f} m<extra>" + kind_label(kind) + "</extra>",
                ),
                row=1,
                col=col,
            )
            shown.add(kind)
    fig.update_yaxes(title_text="mean integral error norm [m]", rangemode="tozero")
    return _compact_layout(fig, height=400)


def estimation_box_figure(stds: Mapping[str, np.ndarray]) -> go.Figure:
    """Paper Fig. 5: final relative standard deviation of kf and km per kind (log y-axis).

    Args:
        stds: ``stds[kind]`` is (n_runs, 2): the EKF's standard deviation at T of (kf, km), each
            divided by its true value [–].

    Returns:
        A figure with two subplots (kf, km) and one float32 box trace per kind in each.
    """
    kinds = sort_kinds(list(stds))
    fig = make_subplots(rows=1, cols=2, subplot_titles=["k_f", "k_m"], horizontal_spacing=0.1)
    for col, param in enumerate(("k_f", "k_m"), start=1):
        for kind in kinds:
            arr = np.asarray(stds[kind], dtype=np.float32).reshape(-1, 2)
            fig.add_trace(
                go.Box(
                    y=arr[:, col - 1],
                    name=kind_label(kind),
                    marker={"color": kind_color(kind), "size": 3},
                    line={"width": 1.5},
                    boxpoints="outliers",
                    legendgroup=kind,
                    showlegend=col == 1,
                    hovertemplate="σ/" + param + " = %{y:.3g}<extra>" + kind_label(kind) + "</extra>",
                ),
                row=1,
                col=col,
            )
        fig.update_yaxes(type="log", title_text=f"final relative std σ({param})/{param} [–]", row=1, col=col)
    return _compact_layout(fig, height=400)


# --------------------------------------------------------------------------------------------------
# Pareto scatter and time series
# --------------------------------------------------------------------------------------------------
def _objective_hover(label: str, F: np.ndarray) -> str:
    return f"<b>{html.escape(label)}</b><br>F_Π = {F[0]:.4g}<br>F_Θ = {F[1]:.4g}<br>F_E2LOG = {F[2]:.4g}"


def pareto_figure(
    points: Sequence[Mapping],
    utopia: np.ndarray | None,
    nadir: np.ndarray | None,
    axes: tuple[str, str] = ("F_Pi", "F_E2LOG"),
) -> go.Figure:
    """Scatter of computed trajectories in objective space, with the utopia and nadir points.

    Args:
        points: mappings with ``"label"`` (str), ``"kind"`` (str), ``"F"`` (3,) = (F_Π, F_Θ, F_E2LOG)
            and optionally ``"id"`` (int).
        utopia: (3,) utopia point F^O (star marker), or None.
        nadir: (3,) nadir point F^N (x marker), or None.
        axes: the two objectives on (x, y), from ``"F_Pi"``, ``"F_Theta"``, ``"F_E2LOG"``.

    Returns:
        A figure with one marker trace per kind (display order), then the utopia and nadir traces.
        In a kind's trace, ``customdata[i]`` is the i-th point's ``id`` (None without one), for click
        selection; hover shows the label and all three objectives. A point dominated by another
        point of ``points`` (:func:`cop_app.tchebycheff.dominators`) is drawn as an open circle and
        its hover names the dominating points.

    Raises:
        ValueError: an unknown axis name or a point whose ``F`` is not of shape (3,).
    """
    for a in axes:
        if a not in _OBJECTIVE_INDEX:
            raise ValueError(f"axes: unknown objective {a!r}, allowed {sorted(_OBJECTIVE_INDEX)}")
    ix, iy = _OBJECTIVE_INDEX[axes[0]], _OBJECTIVE_INDEX[axes[1]]
    groups: dict[str, list[int]] = {}  # kind -> indices into points
    for i, p in enumerate(points):
        F = np.asarray(p["F"], dtype=float)
        if F.shape != (3,):
            raise ValueError(f"point {p.get('label', '?')!r}: F must have shape (3,), got {F.shape}")
        groups.setdefault(str(p["kind"]), []).append(i)

    fig = go.Figure()
    # dominated points (by any other point shown, in all three objectives) are drawn hollow
    dominators = tch.dominators([p["F"] for p in points])
    for kind in sort_kinds(list(groups)):
        pts = [points[i] for i in groups[kind]]
        doms = [[str(points[a]["label"]) for a in dominators[i]] for i in groups[kind]]
        Fs = np.array([np.asarray(p["F"], dtype=float) for p in pts])
        name = kind_label(kind) if kind in KIND_LABELS or len(pts) != 1 else str(pts[0]["label"])
        hover = [_objective_hover(str(p["label"]), F) for p, F in zip(pts, Fs, strict=True)]
        hover = [
            h + (f"<br><i>dominated by {html.escape(', '.join(d))}</i>" if d else "")
            for h, d in zip(hover, doms, strict=True)
        ]
        fig.add_trace(
            go.Scatter(
                x=Fs[:, ix],
                y=Fs[:, iy],
                mode="markers",
                name=name,
                marker={
                    "color": kind_color(kind),
                    "size": 11,
                    "symbol": ["circle-open" if d else "circle" for d in doms],
                    "line": {"color": [kind_color(kind) if d else "white" for d in doms], "width": 1},
                },
                customdata=[int(p["id"]) if p.get("id") is not None else None for p in pts],
                hovertext=hover,
                hoverinfo="text",
            )
        )
    for ref, label, symbol in ((utopia, "utopia F^O", "star"), (nadir, "nadir F^N", "x")):
        if ref is None:
            continue
        F = np.asarray(ref, dtype=float).ravel()
        fig.add_trace(
            go.Scatter(
                x=[F[ix]],
                y=[F[iy]],
                mode="markers",
                name=label,
                marker={"symbol": symbol, "size": 15, "color": "black"},
                hovertext=[_objective_hover(label, F)],
                hoverinfo="text",
            )
        )
    fig.update_xaxes(title_text=AXIS_TITLES[axes[0]])
    fig.update_yaxes(title_text=AXIS_TITLES[axes[1]])
    return _compact_layout(fig, height=420)


def timeseries_figure(t: np.ndarray, series: Mapping[str, np.ndarray], title: str, yaxis: str) -> go.Figure:
    """Generic line plot of several series over a common time axis.

    Args:
        t: (N,) time [s].
        series: name -> (N,) values. A name that is a trajectory kind (``"sis"``, ``"point-3"``) takes
            that kind's colour and label; other names keep plotly's default colours.
        title: figure title.
        yaxis: y-axis title including its unit, e.g. ``"rotor speed [rev/s]"``.

    Raises:
        ValueError: a series whose length differs from ``t``.
    """
    tt = np.asarray(t, dtype=float).ravel()
    fig = go.Figure()
    for name, values in series.items():
        y = np.asarray(values, dtype=float).ravel()
        if y.shape != tt.shape:
            raise ValueError(f"series {name!r}: shape {y.shape} does not match t {tt.shape}")
        is_kind = name in KIND_COLORS or _POINT_RE.match(name) is not None
        fig.add_trace(
            go.Scatter(
                x=tt,
                y=y,
                mode="lines",
                name=kind_label(name) if is_kind else name,
                line={"color": kind_color(name), "width": 1.8} if is_kind else {"width": 1.8},
            )
        )
    fig.update_xaxes(title_text="time [s]")
    fig.update_yaxes(title_text=yaxis)
    return _compact_layout(fig, height=360, title=title)


# --------------------------------------------------------------------------------------------------
# HTML report
# --------------------------------------------------------------------------------------------------
def figure_to_html(figs: Sequence[tuple[str, go.Figure]], title: str, tables_html: str = "") -> str:
    """One self-contained HTML page: a heading and a div per figure, plotly.js inlined exactly once.

    Args:
        figs: ``(heading, figure)`` pairs in page order; figure ``i`` is rendered into the div with id
            ``"cop-fig-<i>"``.
        title: page title and top heading (escaped).
        tables_html: trusted extra HTML (e.g. summary tables), inserted below the top heading and
            before the figures, not escaped.

    Returns:
        The complete HTML document as a string. It needs no network access (plotly.js is inline in the
        first figure's block; later figures reuse it).
    """
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en">',
        "<head>",
        '<meta charset="utf-8">',
        f"<title>{html.escape(title)}</title>",
        "<style>body{font-family:system-ui,sans-serif;margin:1.5em auto;max-width:1100px;color:#222}"
        "h2{margin-top:1.6em;font-size:1.15em}table{border-collapse:collapse}"
        "td,th{border:1px solid #ccc;padding:2px 8px}</style>",
        "</head>",
        "<body>",
        f"<h1>{html.escape(title)}</h1>",
    ]
    if tables_html:
        parts.append(tables_html)
    for i, (heading, fig) in enumerate(figs):
        parts.append(f"<h2>{html.escape(heading)}</h2>")
        parts.append(
            fig.to_html(
                full_html=False,
                include_plotlyjs=(i == 0),
                div_id=f"cop-fig-{i}",
                config={"displaylogo": False, "responsive": True},
            )
        )
    parts += ["</body>", "</html>", ""]
    return "\n".join(parts)
