"""Paper Figs. 4 and 5: box plots of the Monte-Carlo tracking error and of the EKF's final relative std."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from cop_app.evaluation.plots.kinds import kind_color, kind_label, sort_kinds
from cop_app.evaluation.plots.layout import compact_layout, log_ticks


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
    return compact_layout(fig, height=400)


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
    return compact_layout(fig, height=400)
