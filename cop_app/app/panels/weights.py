"""The *Weights* folder: weights on the simplex, ρ, Auto-compute, Compute point."""

from __future__ import annotations

import viser

from cop_app.app.controller import Studio
from cop_app.app.panels.common import (
    Panel,
    _user,
    on_user_values,
)
from cop_app.app.state import RHO_LOG10_RANGE, AppState

WEIGHT_LABELS = ("w_Π", "w_Θ", "w_E2LOG")
WEIGHT_HINTS = (
    "weight of F_Π, the tracking sensitivity to k_f, k_m (lower F_Π: flies as planned despite "
    "model errors); the other two weights rescale so that the three sum to 1",
    "weight of F_Θ, the rotor-speed sensitivity (lower: the input the controller needs varies less "
    "with the parameters); the other two rescale",
    "weight of F_E2LOG = −λ_min of the observability Gramian (lower: k_f, k_m better observable, "
    "the estimator converges faster); the other two rescale",
)


def populate_weights_panel(server: viser.ViserServer, state: AppState, studio: Studio) -> Panel:
    """Weights on the simplex, ρ on a log scale, Compute point."""
    h = _weights_controls(server, state)
    _wire_weights_controls(h, studio)
    return Panel("weights", frozenset({"weights"}), _WeightsDraw(h, studio), h)


def _weights_controls(server: viser.ViserServer, state: AppState) -> dict:
    """The controls by name: ``weights`` (three sliders), ``rho``, ``summary``, ``auto``, ``compute``."""
    with server.gui.add_folder("Weights"):
        sliders = [
            server.gui.add_slider(label, min=0.0, max=1.0, step=0.01, initial_value=round(float(w), 2), hint=hint)
            for label, w, hint in zip(WEIGHT_LABELS, state.weights, WEIGHT_HINTS, strict=True)
        ]
        lo, hi = RHO_LOG10_RANGE
        rho = server.gui.add_slider(
            "log₁₀ ρ",
            min=lo,
            max=hi,
            step=0.05,
            initial_value=float(state.log10_rho),
            marks=((lo, "1e-4"), (-3.0, "1e-3"), (hi, "1e-2")),
            hint="Augmentation ρ of the Tchebycheff utility, 1e-4 … 1e-2 [–]: a small sum of all objectives "
            "added to the weighted maximum, so that the optimum is not weakly dominated",
        )
        summary = server.gui.add_markdown("")
        auto = server.gui.add_checkbox(
            "Auto-compute",
            state.auto_compute,
            hint="Compute a point once the sliders rest for 1 s (a drag starts one computation; the latest wins)",
        )
        compute = server.gui.add_button(
            "Compute point", hint="Minimise the utility with these w and ρ, from the nearest computed point"
        )
    return {"weights": sliders, "rho": rho, "summary": summary, "auto": auto, "compute": compute}


def _wire_weights_controls(h: dict, studio: Studio) -> None:
    """A weight slider moves one weight (the others rescale), ρ, Auto-compute, Compute point."""
    on_user_values(h["weights"], lambda index, value: studio.set_weight(index, value))  # looked up per call

    @h["rho"].on_update
    def _(event) -> None:
        if _user(event):
            studio.set_log10_rho(float(event.target.value))

    @h["auto"].on_update
    def _(event) -> None:
        if _user(event):
            studio.set_auto_compute(bool(event.target.value))

    @h["compute"].on_click
    def _(event) -> None:
        studio.request_point()


class _WeightsDraw:
    """Redraws the *Weights* folder: the sliders follow the state's weights and ρ (a slider within
    half a step of its value is left alone, so a drag is not fought), the summary line."""

    def __init__(self, h: dict, studio: Studio):
        self.h, self.studio = h, studio

    def __call__(self) -> None:
        h, s = self.h, self.studio.state
        with s.lock:
            weights, log_rho, rho_value, on = s.weights, s.log10_rho, s.rho, s.auto_compute
        for slider, w in zip(h["weights"], weights, strict=True):
            if abs(float(slider.value) - w) > 0.005:
                slider.value = round(w, 2)
        if abs(float(h["rho"].value) - log_rho) > 1e-9:
            h["rho"].value = log_rho
        if h["auto"].value != on:
            h["auto"].value = on
        h[
            "summary"
        ].content = (
            f"w = ({weights[0]:.3f}, {weights[1]:.3f}, {weights[2]:.3f}) [–], Σw = 1 · **ρ = {rho_value:.2e}** [–]"
        )
