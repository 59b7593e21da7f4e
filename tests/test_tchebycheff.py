r"""Tests of the Augmented Weighted Tchebycheff scalarisation (:mod:`cop_app.planning.tchebycheff`).

The oracle front is concave, where the paper says the linear scalarisation (LSP) fails (Sec. III-B):

Take the quarter circle of radius 1 centred at the origin,

.. math::
    (f_1, f_2) = (\cos\theta, \sin\theta), \quad \theta \in [0, \pi/2]
    \quad\Longleftrightarrow\quad f_2 = \sqrt{1 - f_1^2}, \; f_1 \in [0, 1].

Minimising both objectives, every point is non-dominated (f_1 falls exactly when f_2 rises), the
utopia is :math:`F^O = (0, 0)` (f_1 = 0 at θ = π/2, f_2 = 0 at θ = 0) and the nadir is
:math:`F^N = (1, 1)`, so λ = w. The front bulges *away* from the utopia (it is concave seen from
:math:`F^O`: the chord between the extremes, f_1 + f_2 = 1, lies between the utopia and the front).

* Weighted sum: :math:`S(\theta) = w_1\cos\theta + w_2\sin\theta` has
  :math:`S'' = -S < 0`: a concave function of θ on an interval attains its minimum at an end,
  θ = 0 or θ = π/2. Whatever the weights, LSP finds only the two extremes (1, 0) and (0, 1).
* Tchebycheff: :math:`\max(w_1\cos\theta, w_2\sin\theta)` is minimal where the two terms are
  equal (the first falls, the second rises with θ), :math:`\tan\theta^* = w_1 / w_2`, an interior
  point; for w = (1/2, 1/2), θ* = π/4 and :math:`F^* = (\sqrt2/2, \sqrt2/2)`. The augmentation
  :math:`\rho(\cos\theta + \sin\theta)` has slope :math:`\rho(\cos\theta^* - \sin\theta^*)`, of
  size at most ρ, far below the kink's one-sided slopes :math:`w_1 \sin\theta^*` and
  :math:`w_2\cos\theta^*` for ρ = 1e-4, so the minimiser stays at the kink.

The library scalarises three objectives; the front is padded with a constant third objective
(F_3 = 3 with utopia 2, nadir 4, weight 0): it adds nothing to the max term (λ_3 = 0) and a
constant to the ρ-sum, which moves no minimiser.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cop_app.config import PresetError
from cop_app.planning import tchebycheff as tch

THETA = np.linspace(0.0, math.pi / 2, 2001)  # grid step 7.9e-4 rad
FRONT = np.column_stack([np.cos(THETA), np.sin(THETA), np.full(THETA.size, 3.0)])
UTOPIA = np.array([0.0, 0.0, 2.0])
NADIR = np.array([1.0, 1.0, 4.0])
EXTREMES = (0, THETA.size - 1)


def _argmin(fn) -> int:
    return int(np.argmin([fn(F) for F in FRONT]))


def test_the_padded_front_has_the_stated_utopia_and_nadir():
    """Utopia and nadir of the first two objectives, as the pipeline computes them (payoff table)."""
    payoff = np.array([FRONT[np.argmin(FRONT[:, i])] for i in range(2)])  # a_j^O = minimiser of objective j
    np.testing.assert_allclose(np.diag(payoff), UTOPIA[:2], atol=1e-12)
    np.testing.assert_allclose(payoff.max(axis=0)[:2], NADIR[:2], atol=1e-12)
    # every grid point is non-dominated: f1 strictly falls where f2 strictly rises
    assert np.all(np.diff(FRONT[:, 0]) < 0) and np.all(np.diff(FRONT[:, 1]) > 0)


@pytest.mark.parametrize("w1", [0.05, 0.2, 0.35, 0.5, 0.65, 0.8, 0.95])
def test_weighted_sum_finds_only_the_extremes_of_a_concave_front(w1):
    w = (w1, 1.0 - w1, 0.0)
    k = _argmin(lambda F: tch.weighted_sum(F, UTOPIA, NADIR, w))
    assert k in EXTREMES, f"LSP found an interior point theta = {THETA[k]:.4f} for w = {w}"
    # and the extreme it finds is the one the weights favour (w1 cos 0 = w1 vs w2 sin(pi/2) = w2)
    if w1 != 0.5:
        assert k == (EXTREMES[1] if w1 > 0.5 else EXTREMES[0])


@pytest.mark.parametrize("normalised", [False, True])
@pytest.mark.parametrize("rho", [1e-4, 1e-2])
@pytest.mark.parametrize("w1", [0.5, 0.2, 0.35, 0.65, 0.8])
def test_tchebycheff_finds_the_analytic_interior_point(w1, rho, normalised):
    w = (w1, 1.0 - w1, 0.0)
    k = _argmin(lambda F: tch.tchebycheff(F, UTOPIA, NADIR, w, rho, normalised))
    theta_star = math.atan2(w[0], w[1])
    assert k not in EXTREMES
    assert THETA[k] == pytest.approx(theta_star, abs=2 * (THETA[1] - THETA[0]))
    if w1 == 0.5:
        np.testing.assert_allclose(FRONT[k, :2], [math.sqrt(0.5), math.sqrt(0.5)], atol=1e-3)


def test_with_middle_weights_lsp_and_tchebycheff_disagree():
    """The paper's argument for Tchebycheff (Sec. III-B), on one weight vector."""
    w = (0.5, 0.5, 0.0)
    k_lsp = _argmin(lambda F: tch.weighted_sum(F, UTOPIA, NADIR, w))
    k_tch = _argmin(lambda F: tch.tchebycheff(F, UTOPIA, NADIR, w, 1e-4))
    assert k_lsp in EXTREMES and k_tch not in EXTREMES
    # the Tchebycheff point's utility: 0.5 * sqrt(2)/2 + rho (sqrt(2) + |3 - 2|) (literal sum)
    U = tch.tchebycheff(FRONT[k_tch], UTOPIA, NADIR, w, 1e-4, normalised=False)
    assert U == pytest.approx(0.5 * math.sqrt(0.5) + 1e-4 * (math.sqrt(2) + 1.0), abs=1e-6)


def test_epigraph_form_has_the_same_minimiser():
    """The smooth form min alpha + rho sum c_j (F_j - F_j^O) s.t. lambda_i (F_i - F_i^O) <= alpha (docs/DESIGN.md §6)."""
    w, rho = (0.3, 0.7, 0.0), 1e-3
    lam = tch.scales(w, UTOPIA, NADIR)
    c = tch.augmentation(UTOPIA, NADIR, normalised=True)
    alpha = np.max(lam * (FRONT - UTOPIA), axis=1)  # the smallest feasible alpha of each point
    epi = alpha + rho * (FRONT - UTOPIA) @ c
    direct = np.array([tch.tchebycheff(F, UTOPIA, NADIR, w, rho, normalised=True) for F in FRONT])
    np.testing.assert_allclose(epi, direct, rtol=1e-14, atol=1e-15)  # F >= F^O on the front
    assert int(np.argmin(epi)) == int(np.argmin(direct))


# ------------------------------------------------------------------------------------------ hand examples
# O = (1, 10, -5), N = (3, 30, -1): ranges (2, 20, 4); w = (0.2, 0.3, 0.5): lambda = (0.1, 0.015, 0.125).
# F = (2, 25, -4): |F - O| = (1, 15, 1), lambda |F - O| = (0.1, 0.225, 0.125), max 0.225.
O3, N3, W3, F3 = (1.0, 10.0, -5.0), (3.0, 30.0, -1.0), (0.2, 0.3, 0.5), (2.0, 25.0, -4.0)


def test_lambda_is_the_weight_over_the_nadir_utopia_range():
    np.testing.assert_allclose(tch.scales(W3, O3, N3), [0.1, 0.015, 0.125], rtol=1e-15)
    np.testing.assert_allclose(tch.objective_ranges(O3, N3), [2.0, 20.0, 4.0], rtol=1e-15)
    # |F^N - F^O|: the order of the two does not matter
    np.testing.assert_allclose(tch.scales(W3, N3, O3), [0.1, 0.015, 0.125], rtol=1e-15)
    # an objective that cannot move (nadir = utopia) is floored, not divided by zero
    lam = tch.scales((0.5, 0.5, 0.0), (1.0, 2.0, 5.0), (1.0, 4.0, 5.0))
    assert np.all(np.isfinite(lam)) and lam[0] == pytest.approx(0.5 / 1e-9) and lam[2] == 0.0


def test_literal_rho_sum_by_hand():
    # rho-sum (paper, c_j = 1): 0.01 * (1 + 15 + 1) = 0.17; U = 0.225 + 0.17 = 0.395
    assert tch.tchebycheff(F3, O3, N3, W3, 0.01, normalised=False) == pytest.approx(0.395, rel=1e-14)
    np.testing.assert_array_equal(tch.augmentation(O3, N3, normalised=False), np.ones(3))


def test_normalised_rho_sum_by_hand():
    # rho-sum (normalised, c_j = 1 / range): 0.01 * (1/2 + 15/20 + 1/4) = 0.015; U = 0.24
    assert tch.tchebycheff(F3, O3, N3, W3, 0.01, normalised=True) == pytest.approx(0.24, rel=1e-14)
    np.testing.assert_allclose(tch.augmentation(O3, N3, normalised=True), [0.5, 0.05, 0.25], rtol=1e-15)


def test_rho_sum_on_the_padded_front_by_hand():
    """θ = π/4, w = (1/2, 1/2, 0), ρ = 1e-2: max term sqrt(2)/4, |F - O| = (sqrt(2)/2, sqrt(2)/2, 1)."""
    F = (math.sqrt(0.5), math.sqrt(0.5), 3.0)
    w = (0.5, 0.5, 0.0)
    # literal: 0.01 (sqrt(2) + 1); normalised (ranges 1, 1, 2): 0.01 (sqrt(2) + 1/2)
    literal = math.sqrt(2) / 4 + 0.01 * (math.sqrt(2) + 1.0)
    normalised = math.sqrt(2) / 4 + 0.01 * (math.sqrt(2) + 0.5)
    assert tch.tchebycheff(F, UTOPIA, NADIR, w, 0.01, normalised=False) == pytest.approx(literal, rel=1e-14)
    assert tch.tchebycheff(F, UTOPIA, NADIR, w, 0.01, normalised=True) == pytest.approx(normalised, rel=1e-14)


def test_weighted_sum_by_hand_and_signed():
    # sum lambda_i (F_i - O_i) = 0.1 + 0.225 + 0.125
    assert tch.weighted_sum(F3, O3, N3, W3) == pytest.approx(0.45, rel=1e-14)
    # below the utopia the linear sum goes negative, the Tchebycheff distance does not
    below = (0.0, 10.0, -5.0)
    assert tch.weighted_sum(below, O3, N3, W3) == pytest.approx(-0.1, rel=1e-14)
    assert tch.tchebycheff(below, O3, N3, W3, 1e-4) == pytest.approx(0.1 + 1e-4, rel=1e-14)


def test_utility_is_zero_at_the_utopia_and_the_max_term_is_at_most_one_inside_the_box():
    assert tch.tchebycheff(O3, O3, N3, W3, 1e-2, normalised=True) == 0.0
    rng = np.random.default_rng(0)
    for _ in range(100):
        F = np.asarray(O3) + rng.uniform(0, 1, 3) * (np.asarray(N3) - np.asarray(O3))
        w = rng.dirichlet(np.ones(3))
        # paper: the division by |F^N - F^O| normalises the Tchebycheff function to [0, 1]
        assert 0.0 <= tch.tchebycheff(F, O3, N3, w, 1e-4, normalised=True) <= 1.0 + 3e-4


# ------------------------------------------------------------------------------------------------ validation
@pytest.mark.parametrize(
    "weights, fragment",
    [
        ((-0.1, 0.6, 0.5), "[0, 1]"),
        ((0.5, 0.5, 0.5), "sum to 1"),
        ((0.2, 0.2, 0.2), "sum to 1"),
        ((0.5, 0.5), "3 numbers"),
        ((0.25, 0.25, 0.25, 0.25), "3 numbers"),
        ((math.nan, 0.5, 0.5), "[0, 1]"),
        ((math.inf, 0.0, 0.0), "[0, 1]"),
        ("abc", "3 numbers"),
    ],
)
def test_validate_weights_names_the_field_and_the_rule(weights, fragment):
    with pytest.raises(PresetError) as info:
        tch.validate_weights(weights, "--weights")
    message = str(info.value)
    assert message.startswith("--weights:"), message
    assert fragment in message, message


def test_validate_weights_accepts_the_simplex():
    np.testing.assert_array_equal(tch.validate_weights([0.5, 0.5, 0.0]), [0.5, 0.5, 0.0])
    np.testing.assert_allclose(tch.validate_weights((1 / 3, 1 / 3, 1 / 3)), [1 / 3] * 3)
    tch.validate_weights((1.0, 0.0, 0.0))
    tch.validate_weights((0.3333333, 0.3333333, 0.3333334))
    with pytest.raises(PresetError, match=r"^weights:"):  # the default field name
        tch.validate_weights((1.0, 1.0, 1.0))


@pytest.mark.parametrize("rho", [0.0, 5e-5, 0.011, 1.0, -1e-3, math.nan, math.inf, True, "0.001", None])
def test_validate_rho_names_the_field_and_the_range(rho):
    with pytest.raises(PresetError) as info:
        tch.validate_rho(rho, "--rho")
    message = str(info.value)
    assert message.startswith("--rho:") and "[0.0001, 0.01]" in message, message


@pytest.mark.parametrize("rho", [1e-4, 1e-3, 1e-2, 0.005])
def test_validate_rho_accepts_the_steuer_choo_range(rho):
    assert tch.validate_rho(rho) == rho
    assert tch.RHO_RANGE == (1e-4, 1e-2)


# ------------------------------------------------------------------------------------------ dominance
def test_dominators_by_hand():
    F = np.array(
        [
            [1.0, 2.0, -3.0],  # 0: dominates 2 and 3
            [0.5, 3.0, -3.0],  # 1: a trade-off with 0
            [2.0, 2.5, -2.0],  # 2: dominated by 0 (and not by 1: F_Theta 3.0 > 2.5)
            [1.0, 2.0, -3.0],  # 3: equal to 0: neither dominates the other
            [np.nan, 0.0, -9.0],  # 4: diverged: out of the comparison
        ]
    )
    assert tch.dominators(F) == [[], [], [0, 3], [], []]
    assert tch.dominators(np.empty((0, 3))) == []


def test_a_dominated_point_has_a_higher_augmented_utility_for_every_weight():
    """The reason the dashboard can trust the warm start: with rho > 0, dominance implies a strictly
    larger Tchebycheff utility for any weights, normalised or not."""
    rng = np.random.default_rng(3)
    F = rng.uniform(0.0, 1.0, size=(60, 3))
    doms = tch.dominators(F)
    assert sum(map(len, doms)) > 0
    utopia, nadir = np.zeros(3), np.ones(3)
    for _ in range(20):
        w = rng.dirichlet(np.ones(3))
        rho, norm = rng.uniform(1e-4, 1e-2), bool(rng.integers(2))
        U = [tch.tchebycheff(f, utopia, nadir, w, rho, norm) for f in F]
        for b, ds in enumerate(doms):
            assert all(U[a] < U[b] for a in ds)
            # brute force of the definition
            brute = [a for a in range(len(F)) if np.all(F[a] <= F[b]) and np.any(F[a] < F[b])]
            assert ds == brute
