"""Tests of ``cop_app.core.bezier`` against independent oracles.

Oracles: ``scipy.interpolate.BPoly`` (Bernstein piecewise polynomial with its own derivative), the way-point
conditions themselves, ``numpy.polynomial.polynomial.polyval`` for the power basis, and the closed-form
minimum-jerk quintic.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.polynomial import polynomial as npoly
from scipy.interpolate import BPoly

from cop_app.core.bezier import (
    POLY_CSV_HEADER,
    DecisionLayout,
    PiecewiseBezier,
    control_points_from_waypoints,
    polynomial_rows,
    random_waypoints,
    to_power_basis,
    waypoint_sample_operator,
)

RTOL = 1e-9


def _random_waypoints(rng: np.random.Generator, pieces: int, n_jc: int) -> np.ndarray:
    return rng.normal(size=(pieces + 1, 4, n_jc))


def _bpoly(curve: PiecewiseBezier) -> BPoly:
    """SciPy oracle of the whole curve: coefficients (d + 1, n, 4), breakpoints t_0..t_n."""
    return BPoly(np.transpose(curve.control_points, (1, 0, 2)), curve.knots)


def _piece_bpoly(curve: PiecewiseBezier, i: int) -> BPoly:
    """SciPy oracle of piece i alone, so both sides of a join can be evaluated exactly at the knot."""
    return BPoly(curve.control_points[i][:, None, :], curve.knots[i : i + 2])


def _close(actual: np.ndarray, expected: np.ndarray) -> None:
    scale = max(1.0, float(np.max(np.abs(expected))))
    np.testing.assert_allclose(actual, expected, rtol=RTOL, atol=RTOL * scale)


@pytest.mark.parametrize("n_jc", [2, 3, 4])
def test_waypoint_conditions_exact_on_both_sides(n_jc: int) -> None:
    rng = np.random.default_rng(10 + n_jc)
    pieces, duration = 5, 7.5
    w = _random_waypoints(rng, pieces, n_jc)
    curve = PiecewiseBezier.from_waypoints(w, duration)
    assert curve.degree == 2 * n_jc - 1
    assert curve.control_points.shape == (pieces, 2 * n_jc, 4)
    for i in range(pieces):
        oracle = _piece_bpoly(curve, i)
        for k in range(n_jc):
            deriv = oracle.derivative(k) if k else oracle
            _close(deriv(curve.knots[i]), w[i, :, k])  # piece i starts on way-point i
            _close(deriv(curve.knots[i + 1]), w[i + 1, :, k])  # and ends on way-point i + 1
    for i, t in enumerate(curve.knots):  # evaluate() itself, whichever piece it picks at a join
        for k in range(n_jc):
            _close(curve.evaluate(t, order=k)[0], w[i, :, k])


@pytest.mark.parametrize("n_jc", [1, 2, 3, 4])
def test_continuity_at_joins(n_jc: int) -> None:
    rng = np.random.default_rng(20 + n_jc)
    pieces, duration = 4, 6.0
    curve = PiecewiseBezier.from_waypoints(_random_waypoints(rng, pieces, n_jc), duration)
    jumps = []
    for i in range(1, pieces):
        left, right = _piece_bpoly(curve, i - 1), _piece_bpoly(curve, i)
        t = curve.knots[i]
        for k in range(n_jc):
            lk = left.derivative(k) if k else left
            rk = right.derivative(k) if k else right
            _close(lk(t), rk(t))
        jumps.append(np.abs(left.derivative(n_jc)(t) - right.derivative(n_jc)(t)).max())
        # just left / right of the join through evaluate(): first n_jc - 1 derivatives continuous
        eps = 1e-7
        for k in range(n_jc):
            a, b = curve.evaluate([t - eps, t + eps], order=k)
            np.testing.assert_allclose(a, b, atol=1e-4 * max(1.0, np.abs(a).max()))
    # the construction is C^{n_jc - 1} and no more: order n_jc jumps for generic way-points
    assert max(jumps) > 1e-3


@pytest.mark.parametrize("n_jc", [1, 2, 3, 4])
def test_matches_scipy_bpoly(n_jc: int) -> None:
    rng = np.random.default_rng(30 + n_jc)
    pieces, duration = 5, 20.0
    w = _random_waypoints(rng, pieces, n_jc)
    curve = PiecewiseBezier.from_waypoints(w, duration)
    oracle = _bpoly(curve)
    t = np.concatenate([rng.uniform(0.0, duration, 200), curve.knots[[0, -1]]])
    d = curve.degree
    for order in range(d + 1):
        expected = oracle.derivative(order)(t) if order else oracle(t)
        _close(curve.evaluate(t, order=order), expected)
    for order in (d + 1, d + 3):
        np.testing.assert_array_equal(curve.evaluate(t, order=order), np.zeros((t.size, 4)))
    # clipping to [0, T]
    _close(curve.evaluate([-1.0, duration + 1.0]), oracle(np.array([0.0, duration])))


def test_properties_and_shapes() -> None:
    w = _random_waypoints(np.random.default_rng(1), 5, 3)
    curve = PiecewiseBezier.from_waypoints(w, 20.0)
    assert (curve.pieces, curve.degree, curve.piece_duration_s) == (5, 5, 4.0)
    np.testing.assert_allclose(curve.knots, [0, 4, 8, 12, 16, 20])
    assert curve.evaluate(3.0).shape == (1, 4)
    assert curve.evaluate(np.linspace(0, 20, 11), order=2).shape == (11, 4)
    np.testing.assert_array_equal(curve.control_points, control_points_from_waypoints(w, 20.0))
    with pytest.raises(ValueError):
        curve.control_points[0, 0, 0] = 1.0  # read-only
    with pytest.raises(ValueError):
        curve.evaluate(1.0, order=-1)
    with pytest.raises(ValueError):
        PiecewiseBezier.from_waypoints(w, 0.0)
    with pytest.raises(ValueError):
        control_points_from_waypoints(w[:, :3], 1.0)


@settings(max_examples=20, deadline=None)
@given(
    pieces=st.integers(1, 6),
    n_jc=st.integers(1, 4),
    order_offset=st.integers(0, 5),
    duration=st.floats(0.5, 30.0),
    seed=st.integers(0, 2**32 - 1),
)
def test_sample_operator_equals_evaluate(pieces: int, n_jc: int, order_offset: int, duration: float, seed: int) -> None:
    order = order_offset % (2 * n_jc + 1)  # 0..d + 1
    rng = np.random.default_rng(seed)
    w = _random_waypoints(rng, pieces, n_jc)
    knots = np.linspace(0.0, duration, pieces + 1)
    times = np.concatenate([rng.uniform(-0.1 * duration, 1.1 * duration, 40), knots])
    op = waypoint_sample_operator(pieces, n_jc, duration, times, order)
    assert op.shape == (times.size * 4, (pieces + 1) * 4 * n_jc)
    expected = PiecewiseBezier.from_waypoints(w, duration).evaluate(times, order=order).ravel()
    _close(op @ w.ravel(), expected)


def test_sample_operator_8000_samples_local_support() -> None:
    pieces, n_jc, duration = 5, 3, 20.0
    times = np.linspace(0.0, duration, 8000)
    op = waypoint_sample_operator(pieces, n_jc, duration, times, 2)
    assert op.shape == (32000, 72)
    assert np.count_nonzero(op) <= 32000 * 2 * n_jc  # each sample depends on its two way-points only
    w = _random_waypoints(np.random.default_rng(5), pieces, n_jc)
    _close(op @ w.ravel(), PiecewiseBezier.from_waypoints(w, duration).evaluate(times, order=2).ravel())


@pytest.mark.parametrize("n_jc", [1, 2, 3, 4])
def test_power_basis_and_csv_rows(n_jc: int) -> None:
    rng = np.random.default_rng(40 + n_jc)
    pieces, duration = 5, 10.0
    curve = PiecewiseBezier.from_waypoints(_random_waypoints(rng, pieces, n_jc), duration)
    coeffs = to_power_basis(curve)
    assert coeffs.shape == (pieces, curve.degree + 1, 4)
    rows = polynomial_rows(curve)
    assert rows.shape == (pieces, len(POLY_CSV_HEADER)) == (pieces, 33)
    np.testing.assert_allclose(rows[:, 0], curve.piece_duration_s)
    h = curve.piece_duration_s
    for i in range(pieces):
        tau = np.linspace(0.0, h, 13)
        oracle = _piece_bpoly(curve, i)  # piece i on its closed interval, both ends included
        expected = oracle(curve.knots[i] + tau)
        expected_vel = oracle.derivative(1)(curve.knots[i] + tau)
        for dim in range(4):
            _close(npoly.polyval(tau, coeffs[i, :, dim]), expected[:, dim])
            _close(npoly.polyval(tau, npoly.polyder(coeffs[i, :, dim])), expected_vel[:, dim])
            row_coeffs = rows[i, 1 + 8 * dim : 1 + 8 * (dim + 1)]
            _close(npoly.polyval(tau, row_coeffs), expected[:, dim])
            np.testing.assert_array_equal(row_coeffs[curve.degree + 1 :], 0.0)


def test_csv_header_and_degree_limit() -> None:
    assert POLY_CSV_HEADER[:3] == ["duration", "x^0", "x^1"]
    assert POLY_CSV_HEADER[-1] == "yaw^7" and len(POLY_CSV_HEADER) == 33
    assert POLY_CSV_HEADER[1 + 8 * 3] == "yaw^0"
    curve = PiecewiseBezier.from_waypoints(_random_waypoints(np.random.default_rng(2), 2, 5), 4.0)  # degree 9
    with pytest.raises(ValueError):
        polynomial_rows(curve)
    assert polynomial_rows(curve, degree=9).shape == (2, 41)


@pytest.mark.parametrize("pieces", [1, 2, 5])
def test_decision_layout_round_trip_and_operator(pieces: int) -> None:
    n_jc = 3
    layout = DecisionLayout(pieces, n_jc)
    assert layout.size == (pieces - 1) * 4 * n_jc
    rng = np.random.default_rng(50 + pieces)
    a = rng.normal(size=layout.size)
    start, final = rng.normal(size=4), rng.normal(size=4)
    w = layout.unpack(a, start, final)
    assert w.shape == (pieces + 1, 4, n_jc)
    np.testing.assert_array_equal(w[0, :, 0], start)
    np.testing.assert_array_equal(w[-1, :, 0], final)
    np.testing.assert_array_equal(w[0, :, 1:], 0.0)
    np.testing.assert_array_equal(w[-1, :, 1:], 0.0)
    np.testing.assert_array_equal(layout.pack(w), a)
    np.testing.assert_array_equal(w[1:pieces].ravel(), a)
    a_int, a_start, a_final = layout.waypoint_operator()
    np.testing.assert_array_equal(a_int @ a + a_start @ start + a_final @ final, w.ravel())


def test_paper_layout_box_and_random() -> None:
    layout = DecisionLayout(5, 3)
    assert layout.size == 48
    low = -np.arange(1.0, 13.0).reshape(4, 3)
    high = -low
    lo, hi = layout.box(low, high)
    assert lo.shape == hi.shape == (48,)
    w_lo = layout.unpack(lo, np.zeros(4), np.zeros(4))
    for i in range(1, 5):
        np.testing.assert_array_equal(w_lo[i], low)  # the per-way-point box lands on every interior way-point
    a = random_waypoints(layout, low, high, np.random.default_rng(0))
    assert a.shape == (48,) and np.all(a >= lo) and np.all(a <= hi)
    np.testing.assert_array_equal(a, random_waypoints(layout, low, high, np.random.default_rng(0)))
    with pytest.raises(ValueError):
        layout.box(high, low)
    with pytest.raises(ValueError):
        layout.unpack(np.zeros(47), np.zeros(4), np.zeros(4))


def test_rest_to_rest_quintic_is_minimum_jerk() -> None:
    duration = 3.0
    start = np.array([0.5, -1.0, 2.0, 0.3])
    final = np.array([4.0, 2.0, -0.5, -1.2])
    w = DecisionLayout(1, 3).unpack(np.zeros(0), start, final)
    curve = PiecewiseBezier.from_waypoints(w, duration)
    t = np.linspace(0.0, duration, 41)
    s = t / duration
    delta = final - start
    shape = [10 * s**3 - 15 * s**4 + 6 * s**5, 30 * s**2 - 60 * s**3 + 30 * s**4, 60 * s - 180 * s**2 + 120 * s**3]
    _close(curve.evaluate(t), start + shape[0][:, None] * delta)
    _close(curve.evaluate(t, order=1), shape[1][:, None] * delta / duration)
    _close(curve.evaluate(t, order=2), shape[2][:, None] * delta / duration**2)
