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
With :math:`F_{\mathrm{E^2LOG}} = -\lambda_{\min}` (docs/DESIGN.md §5),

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

from cop_app import vocabulary
from cop_app.planning import tchebycheff as tch

__all__ = [
    "AXIS_TITLES",
    "COST_COLORS",
    "COST_LABELS",
    "KIND_COLORS",
    "KIND_LABELS",
    "KIND_ORDER",
    "KIND_SYMBOLS",
    "PARETO_SCALES",
    "TRACKING_AXIS_TITLE",
    "POINT_PALETTE",
    "convergence_aspect",
    "convergence_figure",
    "convergence_statistics",
    "estimation_box_figure",
    "figure_to_html",
    "kind_color",
    "kind_label",
    "log_ticks",
    "normalise_history",
    "pad_histories",
    "pareto_figure",
    "sort_kinds",
    "timeseries_figure",
    "tracking_box_figure",
]

KIND_ORDER: list[str] = list(vocabulary.STAGES)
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

POINT_PALETTE: list[str] = ["#9467bd", "#d62728", "#e377c2", "#8c564b", "#bcbd22", "#17becf", "#393b79", "#ad494a"]
"""Palette of user Pareto points ``"point-<id>"`` (cycled by id): purple, red, pink, brown, olive,
cyan, navy, dark red; none is a stage colour, neighbouring ids differ in hue. In the Pareto scatter
each point also carries its id as text."""

KIND_SYMBOLS: dict[str, str] = {
    "init": "circle",
    "pi": "square",
    "theta": "triangle-up",
    "e2log": "triangle-down",
    "sis": "diamond",
    "cop": "star",
}
"""Marker symbol of each stage in the Pareto scatter; user points are circles labelled with their id."""

PARETO_SCALES: tuple[str, ...] = ("log", "linear", "normalised")
"""Axis scales of :func:`pareto_figure`: log (F_E2LOG drawn as λ_min = −F_E2LOG), linear, and
normalised by utopia (0) and nadir (1)."""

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


def _convergence_traces(kind: str, cost: str, mean: np.ndarray, std: np.ndarray, show_legend: bool):
    """(filled 1σ band, mean line) of one recorded cost of one optimisation in :func:`convergence_figure`."""
    it = np.arange(mean.size, dtype=float)
    color = COST_COLORS[cost]
    # on the log axis a band reaching zero or below is cut at a tenth of the mean
    lower = np.where(mean - std > 0, mean - std, mean / 10.0)
    band = go.Scatter(
        x=np.concatenate([it, it[::-1]]),
        y=np.concatenate([mean + std, lower[::-1]]),
        fill="toself",
        fillcolor=_rgba(color, 0.2),
        line={"width": 0},
        hoverinfo="skip",
        showlegend=False,
        legendgroup=cost,
        name=f"{COST_LABELS[cost]} ±1σ",
    )
    line = go.Scatter(
        x=it,
        y=mean,
        mode="lines",
        line={"color": color, "width": 2},
        name=COST_LABELS[cost],
        legendgroup=cost,
        showlegend=show_legend,
        hovertemplate="iteration %{x}<br>%{y:.3g} × initial<extra>"
        + html.escape(f"{kind_label(kind)}: {COST_LABELS[cost]}")
        + "</extra>",
    )
    return band, line


def convergence_figure(histories: Mapping[str, Sequence[Mapping[str, np.ndarray]]]) -> go.Figure:
    """Paper Fig. 3: normalised cost histories (mean ± 1σ over runs), one subplot per optimisation.

    Args:
        histories: ``histories[kind]`` (kind = the optimisation that produced them, e.g. ``"sis"``,
            ``"e2log"``, ``"cop"``) is a list over runs of mappings with the per-iteration histories
            ``"sis"`` (U_SIS), ``"e2log"`` (F_E2LOG = −λ_min) and optionally ``"cop"`` (U_COP).

    Returns:
        A figure with one subplot per kind (display order) stacked in one column, each with its own
        log y-axis (a cost that falls by 10 % and one that falls by 100× are both readable), and per
        recorded cost a filled 1σ band trace followed by a mean line trace; a dotted line at 1 in
        each subplot. Every curve is "smaller is better" (E2LOG as normalised 1/λ_min, see the
        module docstring). The figure's height grows with the number of subplots
        (:func:`convergence_aspect` gives the width-to-height ratio a viewer should use).
    """
    kinds = [k for k in sort_kinds(list(histories)) if len(histories[k]) > 0]
    nrows = max(len(kinds), 1)
    fig = make_subplots(
        rows=nrows,
        cols=1,
        subplot_titles=[f"{kind_label(k)} optimisation" for k in kinds] or None,
        shared_xaxes=False,
        vertical_spacing=min(0.35 / nrows, 0.12) if nrows > 1 else 0.0,
    )
    shown: set[str] = set()
    for row, kind in enumerate(kinds, start=1):
        runs = histories[kind]
        for cost in _COST_ORDER:
            mean, std = convergence_statistics(runs, cost)
            if mean.size == 0:
                continue
            band, line = _convergence_traces(kind, cost, mean, std, show_legend=cost not in shown)
            fig.add_trace(band, row=row, col=1)
            fig.add_trace(line, row=row, col=1)
            shown.add(cost)
        fig.add_hline(y=1.0, line={"dash": "dot", "color": "black", "width": 1}, row=row, col=1)
        values = [t.y for t in fig.data if t.mode == "lines" and t.xaxis == ("x" if row == 1 else f"x{row}")]
        tickvals, ticktext = log_ticks(np.concatenate([np.asarray(v, float) for v in values] + [[1.0]]))
        fig.update_yaxes(
            type="log",
            title_text="cost / initial [–]",
            tickvals=tickvals or None,
            ticktext=ticktext or None,
            row=row,
            col=1,
        )
    if kinds:
        fig.update_xaxes(title_text="objective evaluation [–]", row=nrows, col=1)
    fig.update_annotations(font={"size": 13}, xanchor="left", x=0.0)  # subplot titles, left-aligned
    _compact_layout(fig, height=max(340, 120 + 200 * nrows))
    fig.update_layout(margin={"l": 70, "r": 20, "t": 70, "b": 50})
    return fig


def convergence_aspect(n_subplots: int) -> float:
    """Height / width of the convergence figure with ``n_subplots`` stacked subplots (for viewers
    that size a figure by its width, like viser's ``add_plotly(aspect=...)``)."""
    return float(min(0.45 + 0.42 * max(int(n_subplots), 1), 2.6))


# --------------------------------------------------------------------------------------------------
# Figs. 4 and 5: box plots
# --------------------------------------------------------------------------------------------------
def _level_title(level: float) -> str:
    return f"±{float(level) * 100:g} %"


TRACKING_AXIS_TITLE = "time-averaged position error (1/T)∫‖r − r_d‖dt [m]"
"""What paper Fig. 4 calls the positional mean integral error norm: the integral over the flight
divided by its duration T, hence metres."""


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
    fig.update_yaxes(title_text=TRACKING_AXIS_TITLE, rangemode="tozero")
    fig.update_xaxes(tickangle=0)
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
                    hovertemplate="σ(" + param + ")/" + param + " = %{y:.3g}<extra>" + kind_label(kind) + "</extra>",
                ),
                row=1,
                col=col,
            )
        values = np.concatenate([np.asarray(stds[k], dtype=float).reshape(-1, 2)[:, col - 1] for k in kinds] or [[]])
        tickvals, ticktext = log_ticks(values)
        fig.update_yaxes(
            type="log",
            title_text=f"final relative std σ({param})/{param} [–]",
            tickvals=tickvals or None,
            ticktext=ticktext or None,
            row=1,
            col=col,
        )
    return _compact_layout(fig, height=400)


_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def _sci(value: float) -> str:
    """``4.6×10⁻⁴``: two significant digits; plain for 0.01 ≤ |value| < 1000."""
    if value == 0 or not np.isfinite(value):
        return f"{value:g}"
    if 1e-2 <= abs(value) < 1e3:
        return f"{value:.2g}"
    exponent = int(np.floor(np.log10(abs(value))))
    mantissa = value / 10.0**exponent
    if round(mantissa, 1) >= 10:
        mantissa, exponent = mantissa / 10, exponent + 1
    head = "" if abs(mantissa - 1.0) < 0.05 else f"{mantissa:.2g}×"
    return f"{head}10{str(exponent).translate(_SUPERSCRIPT)}"


def log_ticks(values: np.ndarray, n: int = 5) -> tuple[list[float], list[str]]:
    """Tick positions and labels of a log axis over the positive finite ``values``.

    Spanning a decade or more: one tick per decade (``10⁻³``); less: ``n`` geometrically spaced
    values rounded to two significant digits (``4.6×10⁻⁴``). Plotly's own log ticks label the
    in-between digits ("2", "5") and use SI prefixes ("455μ"), which read badly for a ratio.

    Returns:
        ``(tickvals, ticktext)``; both empty when no value is positive.
    """
    v = np.asarray(values, dtype=float).ravel()
    v = v[np.isfinite(v) & (v > 0)]
    if v.size == 0:
        return [], []
    lo, hi = float(np.log10(v.min())), float(np.log10(v.max()))
    if hi - lo >= 1.0:
        decades = range(int(np.floor(lo)), int(np.ceil(hi)) + 1)
        step = max(1, int(np.ceil(len(decades) / 7)))
        vals = [10.0**d for d in decades][::step]
    else:
        pad = max(0.02, 0.05 * (hi - lo))
        raw = np.logspace(lo - pad, hi + pad, n) if hi > lo else np.array([10.0**lo])
        vals = sorted({float(f"{x:.2g}") for x in raw})
    return vals, [_sci(x) for x in vals]


# --------------------------------------------------------------------------------------------------
# Pareto scatter and time series
# --------------------------------------------------------------------------------------------------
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
    for a in axes:
        if a not in _OBJECTIVE_INDEX:
            raise ValueError(f"axes: unknown objective {a!r}, allowed {sorted(_OBJECTIVE_INDEX)}")
    if scale not in PARETO_SCALES:
        raise ValueError(f"scale: unknown {scale!r}, allowed {list(PARETO_SCALES)}")
    ix, iy = _OBJECTIVE_INDEX[axes[0]], _OBJECTIVE_INDEX[axes[1]]
    transform = _pareto_transform(scale, utopia, nadir)
    groups = _pareto_groups(points)
    fig = go.Figure()
    # dominated points (by any other point shown, in all three objectives) are drawn hollow
    dominators = tch.dominators([p["F"] for p in points])
    hidden = 0
    order = [k for k in sort_kinds([g for g in groups if g != "points"])] + (["points"] if "points" in groups else [])
    for group in order:
        trace, n_hidden = _pareto_group_trace(group, groups[group], points, dominators, transform, ix, iy)
        fig.add_trace(trace)
        hidden += n_hidden
    for ref, label, symbol in (
        (utopia, "utopia (best of each objective)", "star"),
        (nadir, "nadir (worst of the single-objective optima)", "x"),
    ):
        if ref is not None:
            fig.add_trace(_reference_trace(np.asarray(ref, dtype=float).ravel(), label, symbol, transform, ix, iy))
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
    if hidden:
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
    _compact_layout(fig, height=420)
    fig.update_layout(
        modebar={"orientation": "v"},
        margin={"l": 70, "r": 40, "t": 70, "b": 55},
        legend={"font": {"size": 11}, "itemwidth": 30, "tracegroupgap": 2},
    )
    return fig


def _pareto_groups(points: Sequence[Mapping]) -> dict[str, list[int]]:
    """Stage kind (or ``"points"`` for every user point) -> indices of its points; checks each ``F``."""
    groups: dict[str, list[int]] = {}
    for i, p in enumerate(points):
        F = np.asarray(p["F"], dtype=float)
        if F.shape != (3,):
            raise ValueError(f"point {p.get('label', '?')!r}: F must have shape (3,), got {F.shape}")
        kind = str(p["kind"])
        groups.setdefault("points" if _POINT_RE.match(kind) else kind, []).append(i)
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
