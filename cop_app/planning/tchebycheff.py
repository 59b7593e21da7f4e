r"""Augmented Weighted Tchebycheff scalarisation (paper Eq. ``cop_problem``; Steuer & Choo 1983).

.. math::
    U(a) = \max_i \lambda_i |F_i(a) - F_i^O| + \rho \sum_j c_j |F_j(a) - F_j^O|, \qquad
    \lambda_i = \frac{w_i}{|F_i^N - F_i^O|}

with utopia :math:`F^O` (each objective minimised alone), nadir :math:`F_i^N = \max_j F_i(a_j^O)`,
weights on the simplex and :math:`\rho \in [10^{-4}, 10^{-2}]`. The paper's augmentation is not
normalised (:math:`c_j = 1`, ``normalised=False``). COP Studio's default is ``normalised=True``,
:math:`c_j = 1 / |F_j^N - F_j^O|`: in raw units F_Θ (~1e4-1e5 (rev/s)^2 s) and F_E2LOG (~1e3) make
the ρ-sum larger than the max term even at ρ = 1e-4, and the weights stop mattering (measured on the
demo preset: the SIS run, w_E2LOG = 0, stayed at a_INIT with a 33 mm median tracking error, against
5.4 mm with the normalised sum; README, deviation 4).

Gradient solvers use the equivalent smooth epigraph form (docs/DESIGN.md §6):

.. math::
    \min_{a, \alpha}\ \alpha + \rho \sum_j c_j (F_j - F_j^O) \quad \text{s.t.} \quad
    \lambda_i (F_i - F_i^O) \le \alpha
"""

from __future__ import annotations

import math

import numpy as np

from cop_app.config import PresetError

RHO_RANGE = (1e-4, 1e-2)
"""Allowed augmentation coefficients (Steuer & Choo 1983, as cited by the paper)."""


def validate_weights(weights, name: str = "weights") -> np.ndarray:
    """(3,) weights: non-negative, finite, summing to one (within 1e-6); else :class:`PresetError`."""
    try:
        w = np.asarray(weights, dtype=float).ravel()
    except (TypeError, ValueError):
        raise PresetError(f"{name}: expected 3 numbers, got {weights!r}") from None
    if w.shape != (3,):
        raise PresetError(f"{name}: expected 3 numbers (w_Pi, w_Theta, w_E2LOG), got {w.size}")
    if not np.all(np.isfinite(w)) or np.any(w < 0) or np.any(w > 1):  # > 1 first: a sum of 1e308s overflows
        raise PresetError(f"{name}: each weight must be in [0, 1], got {w.tolist()}")
    if abs(w.sum() - 1.0) > 1e-6:
        raise PresetError(f"{name}: weights must sum to 1 (the simplex), got sum {w.sum():.6g}")
    return w


def validate_rho(rho, name: str = "rho") -> float:
    """ρ in :data:`RHO_RANGE`, else :class:`PresetError`."""
    lo, hi = RHO_RANGE
    if isinstance(rho, bool) or not isinstance(rho, int | float) or not math.isfinite(rho) or not lo <= rho <= hi:
        raise PresetError(f"{name}: {rho!r} is outside the allowed range [{lo:g}, {hi:g}]")
    return float(rho)


def objective_ranges(utopia: np.ndarray, nadir: np.ndarray) -> np.ndarray:
    """|F^N - F^O| (3,), floored so that an objective that cannot move does not divide by zero."""
    span = np.abs(np.asarray(nadir, float) - np.asarray(utopia, float))
    floor = 1e-9 * np.maximum(1.0, np.abs(np.asarray(utopia, float)))
    return np.maximum(span, floor)


def scales(weights, utopia, nadir) -> np.ndarray:
    """λ_i = w_i / |F_i^N - F_i^O| (3,)."""
    return np.asarray(weights, float) / objective_ranges(utopia, nadir)


def augmentation(utopia, nadir, normalised: bool) -> np.ndarray:
    """c_j (3,) of the ρ-sum: ones (paper) or 1/|F^N - F^O| (normalised)."""
    return 1.0 / objective_ranges(utopia, nadir) if normalised else np.ones(3)


def tchebycheff(F, utopia, nadir, weights, rho: float, normalised: bool = False) -> float:
    """The utility U of objective values F (3,) (paper Eq. cop_problem)."""
    d = np.abs(np.asarray(F, float) - np.asarray(utopia, float))
    lam = scales(weights, utopia, nadir)
    return float(np.max(lam * d) + rho * np.sum(augmentation(utopia, nadir, normalised) * d))


def weighted_sum(F, utopia, nadir, weights) -> float:
    """Linear scalarisation Σ λ_i (F_i - F_i^O) (the paper's LSP baseline)."""
    lam = scales(weights, utopia, nadir)
    return float(np.sum(lam * (np.asarray(F, float) - np.asarray(utopia, float))))


def dominators(F) -> list[list[int]]:
    """For each row of F (n, 3), the indices of the rows that dominate it.

    Row a dominates row b when it is nowhere worse and somewhere strictly better (minimisation).
    Rows with a non-finite entry neither dominate nor are dominated. The optimiser is local, so a
    point computed later can dominate an earlier one; the dashboard marks such points.
    """
    F = np.asarray(F, dtype=float).reshape(-1, 3)
    ok = np.all(np.isfinite(F), axis=1)
    out: list[list[int]] = []
    for b in range(len(F)):
        if not ok[b]:
            out.append([])
            continue
        no_worse = np.all(F <= F[b], axis=1) & ok
        better = np.any(F < F[b], axis=1)
        out.append([int(a) for a in np.flatnonzero(no_worse & better)])
    return out
