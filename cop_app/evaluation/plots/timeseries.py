"""A generic line plot of several series over a common time axis (rotor speeds, errors, estimates)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import plotly.graph_objects as go

from cop_app.evaluation.plots.kinds import KIND_COLORS, POINT_KIND_RE, kind_color, kind_label
from cop_app.evaluation.plots.layout import compact_layout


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
        is_kind = name in KIND_COLORS or POINT_KIND_RE.match(name) is not None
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
    return compact_layout(fig, height=360, title=title)
