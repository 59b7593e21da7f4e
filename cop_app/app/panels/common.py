"""What every panel shares: :class:`Panel`, number formats, the blank figure, the layout widths."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cop_app.evaluation import plots


@dataclass
class Panel:
    """A populated GUI folder: which state parts it shows, and how to redraw it."""

    name: str
    parts: frozenset[str]
    draw: Callable[[], None]
    handles: dict = field(default_factory=dict)
    """Its GUI handles by role (tests and the measurement script read them)."""


def _user(event) -> bool:
    """Whether an update came from a browser (not from the server setting the value)."""
    return event.client is not None


def _fmt(x: float | None) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.4g}"


def _short(x) -> str:
    """Three significant digits, compact exponent: 6.38e4, -483, 0.0812."""
    if x is None or not np.isfinite(x):
        return "–"
    return f"{x:.3g}".replace("e+0", "e").replace("e-0", "e-").replace("e+", "e")


def _elapsed(started_at: float) -> str:
    seconds = max(0.0, time.monotonic() - started_at) if started_at else 0.0
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


def trajectory_option(name: str) -> str:
    """The dropdown text of a trajectory name ("COP", "Point 3")."""
    return plots.kind_label(name)


PLOTS_WIDTH_PX = 470
"""Width of the plots window: at 1280 px the 3-D view keeps ~440 px between it and the controls."""
CONTROLS_WIDTH_PX = 370


_EMPTY: dict[str, object] = {}


def _empty_figure(text: str):
    """A blank figure with a centred note (memoised: building figures is slow; copy before tagging)."""
    import plotly.graph_objects as go

    if text not in _EMPTY:
        fig = go.Figure(
            layout={
                "template": "none",
                "height": 260,
                "xaxis": {"visible": False},
                "yaxis": {"visible": False},
                "margin": {"l": 10, "r": 10, "t": 10, "b": 10},
            }
        )
        fig.add_annotation(text=text, showarrow=False, x=0.5, y=0.5, xref="paper", yref="paper", font={"size": 14})
        _EMPTY[text] = fig
    return go.Figure(_EMPTY[text])


def on_user_values(handles, action: Callable[[int, float], None]) -> None:
    """Call ``action(index, value)`` when the browser moves ``handles[index]`` (a slider)."""
    for index, handle in enumerate(handles):

        def on_update(event, index=index) -> None:
            if _user(event):
                action(index, float(event.target.value))

        handle.on_update(on_update)
