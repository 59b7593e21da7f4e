"""The dashboard's GUI: one ``populate_*_panel(server, state, studio)`` function per GUI folder, one module each.

Every element lives on ``server.gui`` (shared by all tabs and reloads). A panel function adds its
elements, wires their callbacks to :class:`~cop_app.app.controller.Studio` actions, and returns a
:class:`Panel` whose ``draw()`` refreshes the elements from the state; the drawing thread calls it
when one of the panel's ``parts`` changed. Callbacks caused by the server itself setting a value
(``event.client is None``) are ignored, so drawing never triggers actions. Every control carries a
tooltip (``hint=``) and every number its unit.

Nothing here computes: tables and figures are built from results with :mod:`cop_app.evaluation.plots`.

* :mod:`.common`: :class:`Panel`, number formats, the blank figure, layout widths;
* :mod:`.page`: scripts run in the browser (tab title, space bar, figure download, deferred plotly.js);
* :mod:`.status`, :mod:`.problem`, :mod:`.stages` (Plan tab), :mod:`.weights`, :mod:`.points`
  (Pareto tab), :mod:`.animation`, :mod:`.layers`, :mod:`.trajectories` (View tab),
  :mod:`.export`, :mod:`.about`: the control panel's folders;
* :mod:`.figures`: the plots window; :mod:`.scene_view`: the 3-D scene as a drawing-thread panel.
"""

from cop_app.app.panels.about import ABOUT_MARKDOWN, PAPER_CITATION, PAPER_URL, populate_about_panel
from cop_app.app.panels.animation import SPEEDS, populate_animation_panel
from cop_app.app.panels.common import (
    CONTROLS_WIDTH_PX,
    PLOTS_WIDTH_PX,
    Panel,
    _empty_figure,
    _fmt,
    _short,
    _user,
    on_user_values,
    trajectory_option,
)
from cop_app.app.panels.export import EXPORT_FORMATS, populate_export_panel
from cop_app.app.panels.figures import FIGURES, PARETO_AXES, PARETO_SCALES, pareto_points, populate_plots_panel
from cop_app.app.panels.layers import populate_layers_panel
from cop_app.app.panels.page import (
    PAGE_SCRIPT,
    PLOTLY_LOADER,
    figure_download_script,
    install_deferred_plotly,
    install_page_scripts,
    run_javascript,
)
from cop_app.app.panels.points import (
    ENVELOPE_COLUMNS,
    HEADERS,
    OK_STATUSES,
    TABLE_STYLE,
    filter_note,
    points_csv,
    points_html,
    points_rows,
    populate_points_panel,
)
from cop_app.app.panels.problem import populate_problem_panel
from cop_app.app.panels.scene_view import populate_scene
from cop_app.app.panels.stages import OBJECTIVES, STAGE_OBJECTIVE, payoff_markdown, populate_pipeline_panel
from cop_app.app.panels.status import populate_status_panel, status_markdown
from cop_app.app.panels.trajectories import populate_trajectories_panel
from cop_app.app.panels.weights import WEIGHT_HINTS, WEIGHT_LABELS, populate_weights_panel

__all__ = [
    "ABOUT_MARKDOWN",
    "CONTROLS_WIDTH_PX",
    "ENVELOPE_COLUMNS",
    "EXPORT_FORMATS",
    "FIGURES",
    "HEADERS",
    "OBJECTIVES",
    "OK_STATUSES",
    "PAGE_SCRIPT",
    "PAPER_CITATION",
    "PAPER_URL",
    "PARETO_AXES",
    "PARETO_SCALES",
    "PLOTLY_LOADER",
    "PLOTS_WIDTH_PX",
    "SPEEDS",
    "STAGE_OBJECTIVE",
    "TABLE_STYLE",
    "WEIGHT_HINTS",
    "WEIGHT_LABELS",
    "Panel",
    "_empty_figure",
    "_fmt",
    "_short",
    "_user",
    "figure_download_script",
    "filter_note",
    "install_deferred_plotly",
    "install_page_scripts",
    "on_user_values",
    "pareto_points",
    "payoff_markdown",
    "points_csv",
    "points_html",
    "points_rows",
    "populate_about_panel",
    "populate_animation_panel",
    "populate_export_panel",
    "populate_layers_panel",
    "populate_pipeline_panel",
    "populate_plots_panel",
    "populate_points_panel",
    "populate_problem_panel",
    "populate_scene",
    "populate_status_panel",
    "populate_trajectories_panel",
    "populate_weights_panel",
    "run_javascript",
    "status_markdown",
    "trajectory_option",
]
