"""Layout shared by every figure: the template and compact margins, translucent colours, log-axis ticks."""

from __future__ import annotations

import numpy as np
import plotly.graph_objects as go

_TEMPLATE = "plotly_white"


def rgba(hex_color: str, alpha: float) -> str:
    """``"#1f77b4"`` with opacity ``alpha`` in [0, 1] as a CSS ``rgba(...)`` string (a translucent band)."""
    h = hex_color.lstrip("#")
    r, g, b = (int(h[i : i + 2], 16) for i in (0, 2, 4))
    return f"rgba({r},{g},{b},{alpha})"


def compact_layout(fig: go.Figure, height: int, title: str | None = None) -> go.Figure:
    """The shared look: white template, ``height`` [px], small margins, a horizontal legend on top."""
    fig.update_layout(
        template=_TEMPLATE,
        height=height,
        margin={"l": 60, "r": 20, "t": 60 if title else 40, "b": 50},
        legend={"orientation": "h", "yanchor": "bottom", "y": 1.06, "xanchor": "left", "x": 0.0},
        title={"text": title, "x": 0.01, "y": 0.98} if title else None,
    )
    return fig


_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def _sci(value: float) -> str:
    """``4.6×10⁻⁴``: two significant digits; plain for 0.01 ≤ |value| < 1000."""
    if value == 0 or not np.isfinite(value):
        return f"{value:g}"
    if 1e-2 <= abs(value) < 1e3:
        return f"{float(f'{value:.2g}'):g}"  # "100", "120", not "1e+02"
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
