"""Pure plot builders ``data -> plotly.graph_objects.Figure`` for COP Studio (paper Sec. IV, Figs. 3-5).

Nothing here touches a server, a file or a thread: every function takes plain numpy / mapping data
and returns a :class:`plotly.graph_objects.Figure` (or, for :func:`figure_to_html`, a string), so
each one is testable on synthetic data. One figure per module:

* :mod:`~cop_app.evaluation.plots.kinds`: display order, colour, label and marker of each trajectory kind;
* :mod:`~cop_app.evaluation.plots.layout`: the shared template and margins, log-axis ticks;
* :mod:`~cop_app.evaluation.plots.convergence`: paper Fig. 3, normalised cost histories;
* :mod:`~cop_app.evaluation.plots.boxes`: paper Figs. 4 and 5, tracking-error and estimation box plots;
* :mod:`~cop_app.evaluation.plots.pareto`: the Pareto scatter in objective space;
* :mod:`~cop_app.evaluation.plots.timeseries`: line plots over time;
* :mod:`~cop_app.evaluation.plots.page`: the self-contained HTML page of the report.

Callers import the package (``from cop_app.evaluation import plots``); every public name is here.
"""

from __future__ import annotations

from cop_app.evaluation.plots.boxes import TRACKING_AXIS_TITLE, estimation_box_figure, tracking_box_figure
from cop_app.evaluation.plots.convergence import (
    COST_COLORS,
    COST_LABELS,
    convergence_aspect,
    convergence_figure,
    convergence_statistics,
    normalise_history,
    pad_histories,
)
from cop_app.evaluation.plots.kinds import (
    KIND_COLORS,
    KIND_LABELS,
    KIND_ORDER,
    KIND_SYMBOLS,
    POINT_PALETTE,
    kind_color,
    kind_label,
    sort_kinds,
)
from cop_app.evaluation.plots.layout import log_ticks
from cop_app.evaluation.plots.page import figure_to_html
from cop_app.evaluation.plots.pareto import AXIS_TITLES, PARETO_SCALES, pareto_figure
from cop_app.evaluation.plots.timeseries import timeseries_figure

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
