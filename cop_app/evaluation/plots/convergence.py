r"""Paper Fig. 3 (Sec. IV-B-1): normalised cost histories, mean ± 1σ over runs, one subplot per optimisation.

Each run ``k`` is divided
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
import warnings
from collections.abc import Mapping, Sequence

import numpy as np
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from cop_app.evaluation.plots.kinds import KIND_COLORS, kind_label, sort_kinds
from cop_app.evaluation.plots.layout import compact_layout, log_ticks, rgba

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

_COST_ORDER: list[str] = ["sis", "e2log", "cop", "U"]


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
        fillcolor=rgba(color, 0.2),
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
    fig = _subplot_column(kinds, nrows)
    shown: set[str] = set()  # costs already in the legend
    for row, kind in enumerate(kinds, start=1):
        _draw_optimisation(fig, row, kind, histories[kind], shown)
        _log_cost_axis(fig, row)
    if kinds:
        fig.update_xaxes(title_text="objective evaluation [–]", row=nrows, col=1)
    fig.update_annotations(font={"size": 13}, xanchor="left", x=0.0)  # subplot titles, left-aligned
    compact_layout(fig, height=max(340, 120 + 200 * nrows))
    fig.update_layout(margin={"l": 70, "r": 20, "t": 70, "b": 50})
    return fig


def _subplot_column(kinds: list[str], nrows: int) -> go.Figure:
    """One titled subplot per optimisation, stacked in one column with independent x-axes."""
    return make_subplots(
        rows=nrows,
        cols=1,
        subplot_titles=[f"{kind_label(k)} optimisation" for k in kinds] or None,
        shared_xaxes=False,
        vertical_spacing=min(0.35 / nrows, 0.12) if nrows > 1 else 0.0,
    )


def _draw_optimisation(fig: go.Figure, row: int, kind: str, runs, shown: set[str]) -> None:
    """Subplot ``row``: band and mean of every cost the runs record (each cost in the legend once,
    ``shown`` is updated), and the dotted line at 1."""
    for cost in _COST_ORDER:
        mean, std = convergence_statistics(runs, cost)
        if mean.size == 0:
            continue
        band, line = _convergence_traces(kind, cost, mean, std, show_legend=cost not in shown)
        fig.add_trace(band, row=row, col=1)
        fig.add_trace(line, row=row, col=1)
        shown.add(cost)
    fig.add_hline(y=1.0, line={"dash": "dot", "color": "black", "width": 1}, row=row, col=1)


def _log_cost_axis(fig: go.Figure, row: int) -> None:
    """Subplot ``row``'s y-axis: logarithmic, ticked (:func:`log_ticks`) over its mean lines and 1."""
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


def convergence_aspect(n_subplots: int) -> float:
    """Height / width of the convergence figure with ``n_subplots`` stacked subplots (for viewers
    that size a figure by its width, like viser's ``add_plotly(aspect=...)``)."""
    return float(min(0.45 + 0.42 * max(int(n_subplots), 1), 2.6))
