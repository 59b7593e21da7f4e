"""The front's headless core (cop_app.planning.front): grid, nearest-first order, nearest point, the achievement
function against closed forms on concave fronts, hypervolume, the front CSV."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import optimize as sopt

from cop_app.config import PresetError
from cop_app.evaluation.front_plots import hypervolume_figure, parallel_coordinates_figure
from cop_app.planning import front
from cop_app.planning.optimize import Goal


# ------------------------------------------------------------------------------- grid and order
@pytest.mark.parametrize("step, count", [(1.0, 3), (0.5, 6), (1 / 3, 10), (0.25, 15), (0.2, 21), (0.1, 66)])
def test_simplex_grid_is_the_whole_lattice(step, count):
    grid = front.simplex_grid(step)
    m = round(1 / step)
    assert grid.shape == (count, 3) == ((m + 1) * (m + 2) // 2, 3)
    np.testing.assert_allclose(grid.sum(axis=1), 1.0, atol=1e-15)
    assert np.all(grid >= 0)
    # independent oracle: every integer triple summing to m, once
    expected = {(i, j, m - i - j) for i in range(m + 1) for j in range(m + 1 - i)}
    assert {tuple(int(round(v * m)) for v in row) for row in grid} == expected


@pytest.mark.parametrize("bad", [0.3, 0.0, -0.25, 1.5, float("nan"), 0.01, "0.25", True])
def test_bad_step_is_a_one_line_error(bad):
    with pytest.raises(PresetError, match="step"):
        front.simplex_grid(bad)


def test_nearest_first_orders_by_distance_and_visits_every_point_once():
    grid = front.simplex_grid(0.25)
    w = np.array([0.6, 0.1, 0.3])
    order = front.nearest_first(grid, w)
    assert sorted(order) == list(range(len(grid)))
    d = np.linalg.norm(grid[order] - w, axis=1)
    assert np.all(np.diff(d) >= -1e-12)
    np.testing.assert_allclose(grid[order[0]], (0.75, 0.0, 0.25))  # |(0.15, 0.1, 0.05)| = 0.187 is the least


# ------------------------------------------------------------------------------- nearest point
def _pt(name, w, F=(1.0, 1.0, 1.0), status="converged", rho=1e-4, ref=None):
    return front.FrontPoint(name, None if w is None else tuple(w), rho, tuple(F), 0.1, status, reference=ref)


def test_nearest_point_matches_brute_force_and_skips_infeasible():
    rng = np.random.default_rng(3)
    W = rng.dirichlet(np.ones(3), 40)
    status = ["infeasible" if i % 5 == 0 else "converged" for i in range(40)]
    pts = [_pt(f"point-{i}", W[i], status=status[i]) for i in range(40)] + [_pt("init", None)]
    for q in rng.dirichlet(np.ones(3), 25):
        got = front.nearest_point(pts, q)
        ok = [i for i in range(40) if status[i] == "converged"]
        want = ok[int(np.argmin(np.linalg.norm(W[ok] - q, axis=1)))]
        assert got.name == f"point-{want}"
        assert got.feasible
    assert front.nearest_point([_pt("a", (1, 0, 0), status="infeasible")], (1, 0, 0)) is None


def test_covered_matches_weights_and_rho_only():
    pts = [_pt("sis", (0.5, 0.5, 0.0), rho=1e-4), _pt("x", (0.25, 0.25, 0.5), status="cancelled")]
    assert front.covered(pts, (0.5, 0.5, 0.0), 1e-4)
    assert not front.covered(pts, (0.5, 0.5, 0.0), 1e-3)
    assert not front.covered(pts, (0.25, 0.25, 0.5), 1e-4)  # a cancelled run is redone


# ------------------------------------------------------------------------------- achievement
def test_achievement_goal_value_is_the_documented_formula():
    O, N = np.array([1.0, 100.0, -50.0]), np.array([3.0, 300.0, -10.0])
    q = np.array([2.0, 150.0, -40.0])
    w, rho = np.array([0.2, 0.3, 0.5]), 1e-3
    F = np.array([2.5, 120.0, -45.0])
    lam = w / (N - O)
    expected = np.max(lam * (F - q)) + rho * np.sum((F - q) / (N - O))
    assert front.achievement(F, q, O, N, w, rho) == pytest.approx(expected, rel=1e-12)
    goal = front.reference_goal(q, O, N, rho, True, w)
    assert goal.kind == "achievement" and isinstance(goal, Goal)
    assert goal.value(F) == pytest.approx(expected, rel=1e-12)
    # signed: better than the aspiration in every objective scores negative
    assert front.achievement(q - 0.1 * (N - O), q, O, N, w, rho) < 0


def _ray_on_concave_2d(q):
    """Closed form: the front f2 = 1 - f1^2 meets the ray q + t (1, 1) where
    t^2 + (2 q1 + 1) t + q1^2 + q2 - 1 = 0 (positive root for q below the front)."""
    b, c = 2 * q[0] + 1, q[0] ** 2 + q[1] - 1
    t = (-b + math.sqrt(b * b - 4 * c)) / 2
    return np.array([q[0] + t, q[1] + t])


@pytest.mark.parametrize("q", [(0.1, 0.2), (0.5, 0.1), (0.0, 0.0), (0.7, 0.6), (0.2, 0.9)])
def test_reference_point_on_a_concave_front_lands_on_the_closed_form_2d(q):
    O, N = np.zeros(2), np.ones(2)

    def s(f1):
        return front.achievement((f1, 1 - f1**2), q, O, N, (0.5, 0.5), rho=1e-7)

    grid = np.linspace(0, 1, 20001)
    f1 = grid[int(np.argmin([s(x) for x in grid]))]
    res = sopt.minimize_scalar(
        s, bounds=(max(0, f1 - 1e-3), min(1, f1 + 1e-3)), method="bounded", options={"xatol": 1e-12}
    )
    want = _ray_on_concave_2d(np.asarray(q))
    np.testing.assert_allclose([res.x, 1 - res.x**2], want, atol=2e-5)


@pytest.mark.parametrize("q", [(0.1, 0.2, 0.3), (0.0, 0.0, 0.0), (0.5, 0.2, 0.1), (0.3, 0.3, 0.8)])
def test_reference_point_on_the_dtlz2_sphere_lands_on_the_closed_form_3d(q):
    """DTLZ2's concave front ||F|| = 1, F >= 0: the ray q + t (1,1,1) meets it where
    3 t^2 + 2 t sum(q) + |q|^2 - 1 = 0. The achievement minimum over the sphere must be there."""
    q = np.asarray(q, float)
    O, N = np.zeros(3), np.ones(3)
    t = (-2 * q.sum() + math.sqrt(4 * q.sum() ** 2 - 12 * (q @ q - 1))) / 6
    want = q + t

    def sphere(a):
        a1, a2 = a
        return np.array([math.cos(a1) * math.cos(a2), math.cos(a1) * math.sin(a2), math.sin(a1)])

    def s(a):
        return front.achievement(sphere(np.clip(a, 0, math.pi / 2)), q, O, N, rho=1e-8)

    best = min(
        (
            sopt.minimize(s, x0, method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-14, "maxiter": 4000})
            for x0 in itertools.product(np.linspace(0.1, 1.4, 4), repeat=2)
        ),
        key=lambda r: r.fun,
    )
    np.testing.assert_allclose(sphere(np.clip(best.x, 0, math.pi / 2)), want, atol=1e-4)


def test_validate_reference_names_the_objective():
    with pytest.raises(PresetError, match="F_Theta"):
        front.validate_reference((1.0, 1e9, 0.0), (0.0, 0.0, -1.0), (2.0, 2.0, 1.0))
    with pytest.raises(PresetError, match="3 finite"):
        front.validate_reference((1.0, float("nan"), 0.0), (0, 0, 0), (1, 1, 1))


# ------------------------------------------------------------------------------- hypervolume
def test_hypervolume_of_boxes_by_inclusion_exclusion():
    O, N = np.zeros(3), np.ones(3)
    a, b = np.array([0.2, 0.5, 0.3]), np.array([0.6, 0.1, 0.4])
    r = front.HV_REFERENCE
    vol = lambda p: float(np.prod(r - p))
    assert front.hypervolume([a], O, N) == pytest.approx(vol(a), rel=1e-12)
    both = vol(a) + vol(b) - vol(np.maximum(a, b))
    assert front.hypervolume([a, b], O, N) == pytest.approx(both, rel=1e-12)
    # units: scaling the objectives with utopia/nadir gives the same value
    O2, N2 = np.array([1.0, 1e4, -7e3]), np.array([3.0, 5e4, -1e3])
    F2 = O2 + np.array([a, b]) * (N2 - O2)
    assert front.hypervolume(F2, O2, N2) == pytest.approx(both, rel=1e-9)
    assert front.hypervolume(np.zeros((0, 3)), O, N) == 0.0
    assert front.hypervolume([[1.2, 0.1, 0.1]], O, N) == 0.0  # beyond the reference


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(*[st.floats(-0.2, 1.3)] * 3), min_size=1, max_size=25))
def test_hypervolume_never_decreases_as_points_are_added(rows):
    O, N = np.zeros(3), np.ones(3)
    hv = [front.hypervolume(np.asarray(rows[: k + 1]), O, N) for k in range(len(rows))]
    assert np.all(np.diff(hv) >= -1e-12)


def test_infeasible_points_do_not_count_in_the_hypervolume():
    O, N = np.zeros(3), np.ones(3)
    good = _pt("a", (1, 0, 0), F=(0.5, 0.5, 0.5))
    bad = _pt("b", (0, 1, 0), F=(0.0, 0.0, 0.0), status="infeasible")
    assert front.front_hypervolume([good, bad], O, N) == pytest.approx(0.6**3)


# ------------------------------------------------------------------------------- CSV
def test_front_csv_round_trips():
    pts = [
        front.FrontPoint("sis", (0.5, 0.5, 0.0), 1e-4, (4.1, 6.2e4, -900.5), 0.0123, "converged", origin="stage"),
        front.FrontPoint(
            "point-7",
            (0.25, 0.25, 0.5),
            3.2e-3,
            (4.3, 5.9e4, -1200.125),
            0.3,
            "infeasible",
            point_id=7,
            origin="sweep",
            message="tilt_max_deg: 51.2 deg > 45 deg, with a comma",
            medians={"tracking_median_m@0.01": 0.0054, "kf_rel_std_median": 0.012, "km_rel_std_median": math.nan},
            envelope={"tilt_max_deg": 51.2, "box_margin_m": -0.01},
        ),
        front.FrontPoint(
            "point-9",
            (1 / 3, 1 / 3, 1 / 3),
            1e-4,
            (4.2, 6e4, -1000.0),
            -0.05,
            "converged",
            9,
            "reference",
            (4.0, 5e4, -1100.0),
        ),
    ]
    O, N = np.array([4.0, 5e4, -1300.0]), np.array([4.5, 7e4, -800.0])
    text = front.write_front_csv(pts, problem_key="abc123", utopia=O, nadir=N)
    back = front.read_front_csv(text)
    assert back.problem_key == "abc123"
    np.testing.assert_array_equal(back.utopia, O)
    np.testing.assert_array_equal(back.nadir, N)
    assert len(back.points) == 3
    for a, b in zip(pts, back.points, strict=True):
        assert (a.name, a.weights, a.rho, a.F, a.U, a.status, a.point_id, a.origin, a.reference, a.message) == (
            b.name,
            b.weights,
            b.rho,
            b.F,
            b.U,
            b.status,
            b.point_id,
            b.origin,
            b.reference,
            b.message,
        )
        assert a.feasible == b.feasible
        assert a.envelope == b.envelope
        for k, v in a.medians.items():
            assert (math.isnan(v) and math.isnan(b.medians[k])) or v == b.medians[k]
    assert "feasible" in text.splitlines()[4] and ",0," in text.splitlines()[6]  # infeasible marked 0
    with pytest.raises(ValueError, match="missing columns"):
        front.read_front_csv("a,b\n1,2\n")


# ------------------------------------------------------------------------------- figures
def test_parallel_coordinates_figure_greys_infeasible_and_marks_the_selection():
    pts = [
        _pt("point-1", (1, 0, 0), F=(1.0, 2.0, -3.0)),
        _pt("point-2", (0, 1, 0), F=(2.0, 1.0, -2.0), status="infeasible"),
        front.FrontPoint(
            "point-3", (0, 0, 1), 1e-4, (3.0, 3.0, -4.0), 0.1, "converged", medians={"tracking_median_m@0.01": 0.004}
        ),
    ]
    fig = parallel_coordinates_figure(pts, selected="point-3")
    assert list(fig.layout.xaxis.ticktext) == [
        "F_Π [m s]",
        "F_Θ [(rev/s)² s]",
        "F_E2LOG [-]",
        "tracking median [mm] ±1 %",
    ]
    by_name = {t.name: t for t in fig.data}
    assert set(by_name) == {"point-1", "point-2 (infeasible)", "point-3"}
    assert fig.data[-1].name == "point-3" and by_name["point-3"].line.color == "#d62728"  # selection on top
    assert by_name["point-2 (infeasible)"].line.color == "#b0b0b0"
    # each axis spans its own range: point-1 has the smallest F_Pi (bottom), point-3 the largest (top)
    np.testing.assert_allclose(by_name["point-1"].y[:3], [0.0, 0.5, 0.5])
    np.testing.assert_allclose(by_name["point-3"].y[:3], [1.0, 1.0, 0.0])
    assert by_name["point-1"].y[3] < 0 and by_name["point-3"].y[3] == 0.5  # not evaluated: n/a; one value
    assert all(t.type == "scatter" for t in fig.data)  # SVG, no WebGL
    assert len(hypervolume_figure([(1, 0.1), (2, 0.3)]).data[0].x) == 2
