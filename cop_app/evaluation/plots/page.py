"""The report's HTML page: figures and tables in one self-contained document, plotly.js inlined once."""

from __future__ import annotations

import html
from collections.abc import Sequence

import plotly.graph_objects as go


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
