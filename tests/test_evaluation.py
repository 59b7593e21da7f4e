"""Tracking and estimation evaluation against independent computations."""

from __future__ import annotations

import numpy as np
import pytest

from cop_app.core.flight import FlightStructure
from cop_app.evaluation import monte_carlo as evaluation
from cop_app.planning import pipeline


@pytest.fixture(scope="module")
def demo_problem(demo_preset):
    return pipeline.problem_for(demo_preset)


def _straight_line(problem, speed_scale=1.0):
    """z of a trajectory along the straight line to the target (moderate, smooth)."""
    s = FlightStructure(problem)
    start, target = np.asarray(problem.trajectory.start), problem.trajectory.resolved_target()
    n, n_jc = s.pieces, problem.trajectory.n_jc
    W = np.zeros((n - 1, 4, n_jc))
    for i in range(1, n):
        W[i - 1, :, 0] = start + (target - start) * i / n
    W[:, :, 1] = speed_scale * (target - start) / problem.trajectory.duration_s
    return np.concatenate([W.ravel(), np.zeros(3)])


def test_zero_perturbation_equals_nominal_error(demo_problem, demo_flight):
    """Level 0: every Monte-Carlo flight is the nominal one; its error is recomputed from nominal()."""
    z = _straight_line(demo_problem)
    start, target = np.asarray(demo_problem.trajectory.start), demo_problem.trajectory.resolved_target()
    res = evaluation.tracking(demo_problem, z, target, 0.0)
    nom = demo_flight.nominal(z, start, target)
    err = np.linalg.norm(nom["Z"][0:3] - nom["REF"][0:3], axis=0)
    expected = np.trapezoid(err, nom["t"]) / demo_problem.trajectory.duration_s
    np.testing.assert_allclose(res.errors, expected, rtol=1e-9)
    assert res.status == "ok" and res.diverged == 0


def test_error_grows_with_perturbation(demo_problem):
    z = _straight_line(demo_problem)
    target = demo_problem.trajectory.resolved_target()
    e1 = evaluation.tracking(demo_problem, z, target, 0.01).errors
    e5 = evaluation.tracking(demo_problem, z, target, 0.05).errors
    assert np.median(e5) > np.median(e1)
    assert e1.size == demo_problem.evaluation.flights


def test_perturbations_seeded_and_in_range(demo_problem):
    a = evaluation.perturbations(demo_problem, 0.05)
    b = evaluation.perturbations(demo_problem, 0.05)
    np.testing.assert_array_equal(a, b)
    assert np.all(np.abs(a) <= 0.05) and a.shape == (demo_problem.evaluation.flights, 2)
    n = evaluation.perturbations(demo_problem, 0.05, distribution="normal")
    assert np.abs(n).max() > 0.05  # 30 x 2 normal draws exceed 1 sigma somewhere
    with pytest.raises(ValueError, match="evaluation.distribution"):
        evaluation.perturbations(demo_problem, 0.05, distribution="cauchy")


def test_diverging_flight_is_a_status(demo_problem):
    """Parameters far off make flights diverge; that is counted, not raised."""
    z = _straight_line(demo_problem)
    target = demo_problem.trajectory.resolved_target()
    bad = demo_problem.with_changes(evaluation={"levels": [0.5]})
    res = evaluation.tracking(bad, z, target, 0.5)
    assert res.status in ("ok", "partial", "failed")
    assert res.diverged == int(np.isnan(res.errors).sum())


def test_exciting_flight_is_more_observable_and_estimates_better(demo_problem, demo_flight):
    """Direction agreement of the two observability measures (issue: observability).

    A hover-like flight (target at the start, nothing moves) against an exciting one (yaw and
    lateral motion): the exciting one has the larger E2LOG lambda_min AND the smaller final EKF std
    of km (kf is read almost directly by the accelerometer, so its std barely depends on the path).
    """
    start = np.asarray(demo_problem.trajectory.start, float)
    hover_problem = demo_problem.with_changes(trajectory={"target": [0.0, 0.0, 0.0, 0.0]})
    s = FlightStructure(hover_problem)
    z_hover = np.zeros(s.n_dec)
    layout = s.layout
    W = np.zeros((s.pieces - 1, 4, demo_problem.trajectory.n_jc))
    W[:, 0, 0] = [0.8, -0.8][: s.pieces - 1] if s.pieces == 3 else 0.5
    W[:, 3, 0] = [1.5, -1.5][: s.pieces - 1] if s.pieces == 3 else 1.0  # yaw swings
    W[:, 3, 1] = 0.8
    z_exc = np.concatenate([W.ravel(), np.zeros(3)])
    assert z_exc.size == layout.size + 3
    target = np.zeros(4)
    F_hover, _ = demo_flight.objectives(z_hover, start, target)
    F_exc, _ = demo_flight.objectives(z_exc, start, target)
    lam_hover, lam_exc = -F_hover[2], -F_exc[2]
    assert lam_exc > 10 * max(lam_hover, 1e-12)
    est_hover = evaluation.estimation(hover_problem, z_hover, target)
    est_exc = evaluation.estimation(hover_problem, z_exc, target)
    std_hover = np.nanmedian(est_hover.relative_std, axis=0)
    std_exc = np.nanmedian(est_exc.relative_std, axis=0)
    assert std_exc[1] < std_hover[1]
    assert std_exc[0] <= 1.05 * std_hover[0]
