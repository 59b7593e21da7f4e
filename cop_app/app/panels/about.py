"""The *About / how to read this* folder."""

from __future__ import annotations

import viser

from cop_app.app.controller import Studio
from cop_app.app.panels.common import (
    Panel,
)
from cop_app.app.state import AppState

PAPER_URL = "https://arxiv.org/abs/2203.06982"
PAPER_CITATION = (
    "C. Böhm, P. Brault, Q. Delamare, P. Robuffo Giordano, S. Weiss, "
    "“COP: Control & Observability-aware Planning”, IEEE ICRA 2022"
)


ABOUT_MARKDOWN = f"""
**What COP Studio does.** It plans a quadrotor trajectory from the start to the target that trades
off three objectives, each to be *minimised*:

* **F_Π** [m·s]: ∫‖Π_r‖ dt, how much the closed-loop *position* moves when the thrust and drag
  coefficients k_f, k_m are wrong (per unit relative error). Low F_Π: it flies as planned.
* **F_Θ** [(rev/s)²·s]: ∫‖Θ‖ dt, the same for the *rotor speeds* the controller commands.
* **F_E2LOG** [–]: −λ_min of the observability Gramian of k_f, k_m over short windows. Low
  F_E2LOG (high λ_min): the flight excites the parameters, an estimator learns them fast.

**Weights w = (w_Π, w_Θ, w_E2LOG)** (sum 1) choose the trade-off. A point minimises the
augmented Tchebycheff utility **U** = maxᵢ wᵢ·(Fᵢ − utopiaᵢ)/(nadirᵢ − utopiaᵢ) + **ρ**·Σⱼ
(Fⱼ − utopiaⱼ)/(nadirⱼ − utopiaⱼ) [–]: the worst weighted objective on a 0 (utopia, each objective
at its own optimum) … 1 (nadir, its worst among those optima) scale, plus a small sum (ρ = 1e-4 …
1e-2) that stops the optimiser at a point where another objective could still improve for free.
SIS is w = (½, ½, 0), COP w = (⅓, ⅓, ⅓).

**✓ / ✗ (posterior filter, paper Sec. III-C):** a COP-type point is accepted (✓) only if it beats
INIT both in U_SIS (tracking) *and* in F_E2LOG (observability); ✗ means INIT is as good in one of
them: the trajectory is valid and can be flown, it just does not improve on the start.

**⊘ (dominated):** another computed point is at least as good in all three objectives. The
optimiser is local, so a later point can beat an earlier one; hover ⊘ for which.

**⚠ (infeasible):** the nominal flight violates a flight-envelope limit of the preset (box,
tracking error, speed, tilt, rates); it is greyed and never exported.

**3-D view:** the blue wireframe is the admissible box; the selection is coloured by **λ_min**
per E2LOG window (viridis, log scale: dark poorly, yellow well observable); the **rings** are the
sensitivity tube ‖Π_r D‖_F·σ [m], the first-order position error if k_f, k_m are off by σ (red:
capped). Beside the box the **Pareto inset** shows every point at (F − utopia)/(nadir − utopia);
click a sphere to select it (hollow: dominated, grey: infeasible).

**Keys:** space plays / pauses. Every figure: PNG or SVG buttons above it; hover for values.

Paper: {PAPER_CITATION}. [arXiv:2203.06982]({PAPER_URL}).
"""


def populate_about_panel(server: viser.ViserServer, state: AppState, studio: Studio) -> Panel:
    """How to read the dashboard: objectives, weights, ρ, U, ✗, ⊘, ⚠, tube, colouring, the paper."""
    with server.gui.add_folder("About / how to read this"):
        text = server.gui.add_markdown(ABOUT_MARKDOWN)
    return Panel("about", frozenset(), lambda: None, {"text": text})
