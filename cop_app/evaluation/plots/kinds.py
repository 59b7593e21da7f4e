"""How each trajectory kind is drawn in every figure: display order, colour, label, marker symbol.

Trajectory kinds are drawn in the fixed order :data:`KIND_ORDER` with the fixed colours
:data:`KIND_COLORS`; user-defined Pareto points ``"point-<id>"`` take a purple palette
(:func:`kind_color`).
"""

from __future__ import annotations

import re
from collections.abc import Sequence

from cop_app import vocabulary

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

POINT_KIND_RE = re.compile(r"^point-(\d+)$")
"""A user Pareto point's kind, ``"point-<id>"`` (group 1: the id)."""
_FALLBACK_COLORS: list[str] = ["#8c564b", "#e377c2", "#bcbd22", "#17becf", "#d62728"]


def _kind_rank(kind: str) -> tuple[int, int, str]:
    if kind in KIND_ORDER:
        return (0, KIND_ORDER.index(kind), kind)
    m = POINT_KIND_RE.match(kind)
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
    m = POINT_KIND_RE.match(kind)
    if m:
        return POINT_PALETTE[int(m.group(1)) % len(POINT_PALETTE)]
    # Unknown kinds: a stable (hash-seed independent) pick from a neutral fallback palette.
    return _FALLBACK_COLORS[sum(kind.encode()) % len(_FALLBACK_COLORS)]


def kind_label(kind: str) -> str:
    """Display label of a kind (:data:`KIND_LABELS`; ``point-7`` becomes ``"Point 7"``)."""
    if kind in KIND_LABELS:
        return KIND_LABELS[kind]
    m = POINT_KIND_RE.match(kind)
    if m:
        return f"Point {m.group(1)}"
    return kind
