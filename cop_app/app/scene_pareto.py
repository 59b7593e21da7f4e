"""The Pareto inset of the 3-D scene: a clickable scatter of the computed points beside the box.

Axes are the objectives normalised by utopia (0) and nadir (1), (F - F^O) / (F^N - F^O), for
F_Pi (x), F_Theta (y), F_E2LOG (z), drawn in a :data:`PARETO_SIZE` cube at :func:`pareto_origin`
(beside the admissible box on +x). A point dominated by another one is a wireframe sphere
(:func:`cop_app.planning.tchebycheff.dominators`), an infeasible one grey, the selected one larger
and labelled. Clicking a sphere selects its point (viser's plotly element reports no clicks).
Lines are in screen pixels.
"""

from __future__ import annotations

import numpy as np
import viser

from cop_app.app.scene_geometry import hex_rgb
from cop_app.evaluation.plots import kind_color, kind_label
from cop_app.planning import tchebycheff as tch

PARETO_SIZE = 2.0
"""Edge of the Pareto inset cube, m (scene units)."""
PARETO_GAP_M = 1.0
"""Gap between the admissible box (+x side) and the Pareto inset, m."""


def pareto_origin(problem) -> np.ndarray:
    """World position [m] of the Pareto inset's (0, 0, 0) corner: beside the admissible box on +x."""
    t = problem.trajectory
    return np.array([t.box_position_high[0] + PARETO_GAP_M, t.box_position_low[1], t.box_position_low[2]])


class ParetoInset:
    """The inset's scene nodes, redrawn only when what they show changed.

    Attributes:
        handles: a sphere per point (by name) plus the frame and labels (names starting ``_``).
        callbacks: the click callback of each sphere (what a click on it runs; for tests).
    """

    def __init__(self, server: viser.ViserServer):
        self.server = server
        self.handles: dict[str, object] = {}
        self.callbacks: dict[str, object] = {}
        self._key: tuple | None = None
        """What the inset was drawn for, but the selection (:attr:`_selected`)."""
        self._selected: str | None = None
        self._inputs: dict = {}

    def draw(
        self,
        problem,
        points: dict[str, np.ndarray],
        utopia,
        nadir,
        selected: str | None,
        on_select,
        infeasible: frozenset[str] | set[str] = frozenset(),
    ) -> None:
        """A sphere per computed point (``points``: name -> (3,) F); a click calls ``on_select(name)``.

        No utopia, nadir or points (a new problem): the inset is cleared. When only the selection
        moved, only the two spheres concerned and the label are redrawn.
        """
        if utopia is None or nadir is None or not points:
            self._clear()
            self._key = None
            return
        origin = pareto_origin(problem)
        key = (
            tuple(origin),
            tuple(np.round(utopia, 9)),
            tuple(np.round(nadir, 9)),
            tuple(sorted((n, tuple(np.round(F, 9))) for n, F in points.items())),
            tuple(sorted(infeasible)),
        )
        if key == self._key:
            if selected != self._selected:  # only the selection moved: two spheres and the label
                previous, self._selected = self._selected, selected
                with self.server.atomic():
                    for name in {previous, selected} & set(points):
                        self._sphere(name)
                    self._label()
            return
        self._key, self._selected = key, selected
        self._clear()
        self._inputs = _inputs(origin, points, utopia, nadir, infeasible, on_select)
        with self.server.atomic():
            self._frame(origin)
            for name in points:
                self._sphere(name)
            self._label()

    def _clear(self) -> None:
        for h in self.handles.values():
            h.remove()
        self.handles.clear()
        self.callbacks.clear()

    def _frame(self, origin: np.ndarray) -> None:
        """The inset's axes from utopia, the fainter unit cube, the axis labels and the title."""
        scene = self.server.scene
        e = np.eye(3) * PARETO_SIZE
        axes = np.stack([np.zeros((3, 3)), e], axis=1) + origin  # the three axes from utopia
        far = [  # the other edges of the unit cube, fainter
            (e[0], e[0] + e[1]),
            (e[1], e[0] + e[1]),
            (e[0], e[0] + e[2]),
            (e[1], e[1] + e[2]),
            (e[2], e[0] + e[2]),
            (e[2], e[1] + e[2]),
            (e[0] + e[1], e[0] + e[1] + e[2]),
            (e[0] + e[2], e[0] + e[1] + e[2]),
            (e[1] + e[2], e[0] + e[1] + e[2]),
        ]
        self.handles["_axes"] = scene.add_line_segments(
            "/pareto/axes", axes.astype(np.float32), (60, 60, 60), thickness=2.5, thickness_units="screen"
        )
        self.handles["_cube"] = scene.add_line_segments(
            "/pareto/cube",
            (np.array(far) + origin).astype(np.float32),
            (200, 200, 205),
            thickness=1.0,
            thickness_units="screen",
        )
        for i, text in enumerate(("F_Π", "F_Θ", "F_E2LOG")):
            pos = origin + 1.12 * e[i]
            self.handles[f"_label{i}"] = scene.add_label(
                f"/pareto/axis{i}", text, position=tuple(pos), font_screen_scale=0.8
            )
        self.handles["_title"] = scene.add_label(
            "/pareto/title",
            "Pareto (utopia 0, nadir 1): click",
            position=tuple(origin - np.array([0.0, 0.0, 0.12])),
            anchor="top-left",
            font_screen_scale=0.8,
        )

    def _position(self, name: str) -> np.ndarray:
        """World position [m] of point ``name`` in the inset."""
        p = self._inputs
        u = np.clip((np.asarray(p["points"][name]) - p["utopia"]) / p["span"], -0.1, 1.5)
        return p["origin"] + PARETO_SIZE * u

    def _sphere(self, name: str) -> None:
        """The clickable sphere of point ``name`` (larger when selected; replaces the old one)."""
        p = self._inputs
        colour = (170, 170, 170) if name in p["infeasible"] else hex_rgb(kind_color(name))
        h = self.server.scene.add_icosphere(
            f"/pareto/{name}",
            radius=PARETO_SIZE * (0.075 if name == self._selected else 0.05),
            color=colour,
            subdivisions=2,
            wireframe=bool(p["dominated"][name]),  # dominated by another point: hollow, as in the scatter
            position=tuple(self._position(name)),
            cast_shadow=False,
            receive_shadow=False,
        )

        def select(_event=None, name=name):
            p["on_select"](name)

        h.on_click(select)
        self.handles[name] = h
        self.callbacks[name] = select

    def _label(self) -> None:
        """The selected point's name above its sphere (removed when it is not in the inset)."""
        selected = self._selected
        if selected not in self._inputs["points"]:
            old = self.handles.pop("_selected", None)
            if old is not None:
                old.remove()
            return
        self.handles["_selected"] = self.server.scene.add_label(
            "/pareto/selected-label",
            kind_label(selected),
            position=tuple(self._position(selected) + np.array([0.0, 0.0, PARETO_SIZE * 0.09])),
            anchor="bottom-center",
            font_screen_scale=0.85,
        )


def _inputs(origin: np.ndarray, points: dict, utopia, nadir, infeasible, on_select) -> dict:
    """What the spheres are drawn from: the normalisation (utopia, span), dominance, feasibility."""
    span = np.where(np.abs(np.asarray(nadir) - np.asarray(utopia)) > 1e-12, np.asarray(nadir) - np.asarray(utopia), 1.0)
    return {
        "origin": origin,
        "utopia": np.asarray(utopia, float),
        "span": span,
        "points": dict(points),
        "dominated": dict(zip(points, tch.dominators(list(points.values())), strict=True)),
        "infeasible": frozenset(infeasible),
        "on_select": on_select,
    }
