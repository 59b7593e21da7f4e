r"""Tests of the COP planning pipeline (:mod:`cop_app.planning.pipeline`, paper Sec. III-C) and of
:func:`cop_app.planning.optimize.optimize`, on the demo preset.

One whole demo plan runs once per test session (fixture ``planned``) and every property is checked
on it with values recomputed independently: objectives from the compiled flight at each returned
point (``flight.objectives``), the nominal closed loop (``flight.nominal``: states ``Z`` (16, N+1),
inputs ``U`` (4, N+1) in (rev/s)^2) against the target and against the rotor limits of
:class:`cop_app.config.VehicleParams`, and the posterior filter's two inequalities from the
Tchebycheff utility of :mod:`cop_app.planning.tchebycheff`.
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

from cop_app.config import load_preset
from cop_app.core import envelope
from cop_app.core.flight import get_flight
from cop_app.io.store import ResultStore
from cop_app.planning import pipeline
from cop_app.planning import tchebycheff as tch
from cop_app.planning.optimize import STATUS_OK, Goal, optimize

SWEEP_WEIGHTS = ((0.6, 0.2, 0.2), (0.2, 0.6, 0.2), (0.2, 0.2, 0.6), (0.45, 0.45, 0.1))
"""Four (w_Pi, w_Theta, w_E2LOG) for the Pareto sweep."""
NON_DOMINATED_TOL = 0.01
"""A sweep point dominates another only if better somewhere by over 1 % of |F^N - F^O|."""
END_SLACK = 1e-3
"""Relative excess over ``end_tolerance_m`` the optimiser's feasibility test admits
(``optimize._Evaluator._record``: ``end <= tol * (1 + 1e-3)``); measured: SIS ends 10.0008 mm from the
target for a 10 mm tolerance. Not documented in :mod:`cop_app.planning.optimize` (reported)."""


# ---------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="session")
def store_path(tmp_path_factory):
    return tmp_path_factory.mktemp("pipeline-store") / "results.sqlite"


@pytest.fixture(scope="session")
def planned(demo_preset, store_path):
    """The one whole demo plan of the session, written to a fresh store."""
    with ResultStore(store_path) as store:
        return pipeline.plan(demo_preset, store=store)


@pytest.fixture(scope="session")
def flight(planned):
    return get_flight(planned.preset)


@pytest.fixture(scope="session")
def sweep(planned, tmp_path_factory):
    """Pareto points for SWEEP_WEIGHTS from the plan's utopia and nadir, one after the other into a
    store of their own, as the dashboard computes them: each point may warm-start from the ones
    before it. Interactive budget (``planning.point_max_evals``)."""
    with ResultStore(tmp_path_factory.mktemp("sweep") / "points.sqlite") as store:
        return [pipeline.pareto_point(planned, w, store=store) for w in SWEEP_WEIGHTS]


def _recomputed_F(flight, planned, z) -> np.ndarray:
    F, _ = flight.objectives(z, planned.start, planned.target)
    return F


def _all_points(planned, sweep):
    return [(name, st) for name, st in planned.stages.items()] + [
        (f"point w={w}", st) for w, st in zip(SWEEP_WEIGHTS, sweep, strict=True)
    ]


# ------------------------------------------------------------------------------------------ the plan itself
def test_plan_runs_every_stage(planned, demo_preset):
    assert tuple(planned.stages) == pipeline.STAGES
    assert planned.from_store == [], "a fresh store answers nothing"
    for name, st in planned.stages.items():
        assert st.result.status in STATUS_OK, f"{name}: {st.result.status} ({st.result.message})"
        assert st.result.evaluations >= 1
    assert planned.problem_key == pipeline.problem_for(demo_preset).problem_key()
    np.testing.assert_array_equal(planned.target, demo_preset.trajectory.target)
    assert planned.stages["sis"].weights == pipeline.SIS_WEIGHTS and planned.stages["sis"].rho == 1e-4
    assert planned.stages["cop"].weights == pipeline.COP_WEIGHTS and planned.stages["cop"].rho == 1e-4


def test_stage_values_are_the_objectives_at_the_returned_points(planned, flight):
    """Each stage's F is what the flight gives at its z (the history is not mixed up with the result)."""
    for name, st in planned.stages.items():
        np.testing.assert_allclose(_recomputed_F(flight, planned, st.z), st.F, rtol=1e-12, err_msg=name)


def test_payoff_utopia_and_nadir_follow_their_definitions(planned, flight):
    # payoff row j = F at a_j^O, recomputed; utopia F_i^O = F_i(a_i^O); nadir F_i^N = max_j F_i(a_j^O)
    payoff = np.array([_recomputed_F(flight, planned, planned.stages[n].z) for n in pipeline.SINGLE_STAGES])
    np.testing.assert_allclose(planned.payoff, payoff, rtol=1e-12)
    np.testing.assert_allclose(planned.utopia, np.diag(payoff), rtol=1e-12)
    np.testing.assert_allclose(planned.nadir, payoff.max(axis=0), rtol=1e-12)


def test_utopia_is_not_beaten_by_any_other_stage(planned):
    """F_i^O is the minimum of objective i alone: no stage may reach a lower F_i.

    A failure means a single-objective run stopped at a point that another run (started from the
    same a_INIT) improved on, i.e. the utopia is not the minimum and λ, U_SIS and the COP point rest
    on a wrong normalisation.
    """
    beaten = []
    for name, st in planned.stages.items():
        for i, objective in enumerate(("F_Pi", "F_Theta", "F_E2LOG")):
            if st.F[i] < planned.utopia[i]:
                gap = planned.utopia[i] - st.F[i]
                span = abs(planned.nadir[i] - planned.utopia[i])
                beaten.append(
                    f"{name} beats utopia {objective}: {st.F[i]:.10g} < {planned.utopia[i]:.10g} "
                    f"(by {gap:.3g}, {gap / span:.2%} of |F^N - F^O|)"
                )
    assert not beaten, "; ".join(beaten)


def test_nadir_is_not_below_utopia(planned):
    assert np.all(planned.nadir >= planned.utopia), (planned.utopia, planned.nadir)
    # and the three single-objective optima disagree: the objectives conflict (paper F1)
    assert np.all(planned.nadir - planned.utopia > 0)


# --------------------------------------------------------------------------------------- the constraints
def test_init_nominal_flight_ends_on_the_target(planned, flight, demo_preset):
    nominal = flight.nominal(planned.stages["init"].z, planned.start, planned.target)
    end_error = float(np.linalg.norm(nominal["Z"][0:3, -1] - planned.target[0:3]))
    tol = demo_preset.trajectory.end_tolerance_m
    assert end_error <= tol * (1 + END_SLACK), (
        f"INIT ends {end_error * 1e3:.4f} mm from the target (tolerance {tol * 1e3} mm)"
    )
    assert nominal["t"][-1] == pytest.approx(demo_preset.trajectory.duration_s)


def test_every_returned_trajectory_ends_on_the_target(planned, sweep, flight):
    tol = planned.preset.trajectory.end_tolerance_m
    for name, st in _all_points(planned, sweep):
        Z = flight.nominal(st.z, planned.start, planned.target)["Z"]
        end_error = float(np.linalg.norm(Z[0:3, -1] - planned.target[0:3]))
        assert end_error <= tol * (1 + END_SLACK), f"{name}: ends {end_error * 1e3:.4f} mm from the target"


def test_every_returned_trajectory_respects_the_rotor_limits(planned, sweep, flight):
    v = planned.preset.vehicle
    u_min, u_max = v.rotor_speed_min_rev_s**2, v.rotor_speed_max_rev_s**2  # (rev/s)^2, not via the properties
    for name, st in _all_points(planned, sweep):
        U = flight.nominal(st.z, planned.start, planned.target)["U"]
        assert U.shape == (4, planned.preset.steps + 1)
        assert U.min() >= u_min and U.max() <= u_max, (
            f"{name}: rotor inputs in [{U.min():.1f}, {U.max():.1f}] (rev/s)^2, limits [{u_min}, {u_max:.1f}]"
        )


# ------------------------------------------------------------------------------------------ posterior filter
def _u_sis(planned, F) -> float:
    return tch.tchebycheff(
        F, planned.utopia, planned.nadir, (0.5, 0.5, 0.0), 1e-4, planned.preset.planning.rho_normalised
    )


def test_posterior_filter_keeps_only_points_that_improve_both_on_init(planned, flight):
    init, cop = planned.stages["init"], planned.stages["cop"]
    delta = planned.preset.planning.filter_min_improvement
    F_init = _recomputed_F(flight, planned, init.z)
    u_cap, e_cap = (1 - delta) * _u_sis(planned, F_init), F_init[2] - delta * abs(F_init[2])
    assert planned.cop_accepted == cop.accepted
    if cop.accepted:
        F_cop = _recomputed_F(flight, planned, cop.z)
        assert _u_sis(planned, F_cop) < u_cap
        assert F_cop[2] < e_cap
        return
    # rejected: no feasible iterate of the COP run may improve both by delta
    h = cop.result.history
    tol = planned.preset.trajectory.end_tolerance_m
    improving = []
    for k, z in enumerate(h["z"]):
        F, g = flight.objectives(z, planned.start, planned.target)
        feasible = g[0] <= 1e-6 and np.linalg.norm(g[1:4]) <= tol * (1 + END_SLACK)
        if feasible and _u_sis(planned, F) < u_cap and F[2] < e_cap:
            improving.append(k)
    assert not improving, f"COP rejected, yet iterates {improving} are feasible and improve both on INIT"
    assert "posterior filter" in cop.result.message


def test_the_filter_runs_on_an_unfiltered_stage_whatever_its_message(planned, demo_preset, tmp_path):
    """Whether the filter ran is the stage's ``filtered`` field, not its message: a stored COP run
    whose solver message happens to start with "posterior filter" is still filtered (once)."""
    cop = planned.stages["cop"]
    raw = dataclasses.replace(cop.result, message="posterior filter look-alike from the solver")
    with ResultStore(tmp_path / "store.sqlite") as store:
        store.put_problem(planned.problem_key, planned.preset.to_dict())
        for name, st in planned.stages.items():
            store.put_stage(planned.problem_key, name, st.to_payload())
        store.put_stage(planned.problem_key, "cop", pipeline.StageResult("cop", raw).to_payload())
        again = pipeline.plan(demo_preset, store=store)
        stored = pipeline.StageResult.from_payload(store.get_stage(planned.problem_key, "cop"))
    assert again.stages["cop"].filtered and stored.filtered
    assert again.stages["cop"].result.message.startswith("posterior filter: ")
    assert again.stages["cop"].result.message.count("posterior filter") == 2  # its own text kept once, behind
    assert again.cop_accepted == planned.cop_accepted
    np.testing.assert_array_equal(again.stages["cop"].z, cop.z)


def _synthetic_cop(planned, rows) -> pipeline.StageResult:
    """A COP stage whose history holds the objective rows ``rows`` (all feasible, at INIT's z)."""
    F = np.asarray(rows, float).reshape(-1, 3)
    z = np.tile(planned.stages["init"].z, (len(F), 1))
    hist = {"F_Pi": F[:, 0], "F_Theta": F[:, 1], "F_E2LOG": F[:, 2], "U": np.arange(len(F), 0, -1.0)}
    hist.update(feasible=np.ones(len(F), bool), z=z, g_rotor=np.zeros(len(F)), end_error_m=np.zeros(len(F)))
    res = dataclasses.replace(planned.stages["cop"].result, history=hist, status="max_evals", message="synthetic")
    return pipeline.StageResult("cop", res)


def _point_with(planned, u_target: float, e_target: float) -> np.ndarray:
    """Objective values with U_SIS = u_target and F_E2LOG = e_target (F_Pi, F_Theta on the ray from the
    utopia through INIT's, where U_SIS is affine in the ray parameter)."""
    O, F0 = planned.utopia, planned.stages["init"].F
    lo = np.array([O[0], O[1], e_target])
    hi = np.array([F0[0], F0[1], e_target])
    u_lo, u_hi = _u_sis(planned, lo), _u_sis(planned, hi)
    t = (u_target - u_lo) / (u_hi - u_lo)
    F = lo + t * (hi - lo)
    assert _u_sis(planned, F) == pytest.approx(u_target, rel=1e-9)
    return F


@pytest.mark.parametrize("delta", [0.0, 0.01, 0.1])
def test_filter_minimum_improvement_just_below_and_just_above(planned, delta):
    result = dataclasses.replace(
        planned, preset=planned.preset.with_changes(planning={"filter_min_improvement": delta})
    )
    F0 = planned.stages["init"].F
    u0, e0 = _u_sis(planned, F0), F0[2]
    u_cap, e_cap = (1 - delta) * u0, e0 - delta * abs(e0)
    eps = 1e-6
    inside = _point_with(planned, u_cap * (1 - eps), e_cap - eps * abs(e0))
    short_u = _point_with(planned, u_cap * (1 + eps), e_cap - eps * abs(e0))  # U_SIS improves by just under delta
    short_e = _point_with(planned, u_cap * (1 - eps), e_cap + eps * abs(e0))  # F_E2LOG improves by just under delta
    for rows, accepted in (([short_u, short_e], False), ([short_u, inside, short_e], True)):
        stage = pipeline.posterior_filter(result, _synthetic_cop(planned, rows))
        assert stage.accepted is accepted, (delta, len(rows))
        assert pipeline.improves_on_init(result, inside) and not pipeline.improves_on_init(result, short_u)
        if accepted:
            assert "iterate 2 of 3" in stage.result.message
        else:
            assert f"by {delta:.3g}" in stage.result.message and "no iterate improves" in stage.result.message


def test_cap_jacobian_matches_finite_differences():
    rng = np.random.default_rng(5)
    F0, A = np.array([2.0, 3.0, -5.0]), rng.normal(size=(3, 4))
    goal = Goal("tchebycheff", utopia=(1.0, 1.0, -9.0), nadir=(4.0, 5.0, -1.0), normalised=True, caps=(0.4, -5.5))
    x = rng.normal(size=4) * 0.1
    J = goal.cap_jacobian(F0 + A @ x, A)
    h = 1e-6
    fd = np.column_stack(
        [(goal.cap_excess(F0 + A @ (x + h * e)) - goal.cap_excess(F0 + A @ (x - h * e))) / (2 * h) for e in np.eye(4)]
    )
    np.testing.assert_allclose(J, fd, rtol=1e-6, atol=1e-9)
    # the capped U_SIS is the Tchebycheff utility: met iff both max-terms plus the rho-sum are below the cap
    F = F0 + A @ x
    assert goal.caps_met(F) == bool(
        tch.tchebycheff(F, goal.utopia, goal.nadir, (0.5, 0.5, 0.0), 1e-4, True) < 0.4 and F[2] < -5.5
    )
    assert (np.max(goal.cap_excess(F)[:2]) < 0) == (goal.u_sis(F) < 0.4)


class _DictStore:
    """The three store methods plan() uses, holding stage payloads in a dict."""

    def __init__(self, stages):
        self.stages = dict(stages)

    def put_problem(self, key, preset):
        pass

    def get_stage(self, key, name):
        return self.stages.get(name)

    def put_stage(self, key, name, payload):
        self.stages[name] = payload


@pytest.mark.parametrize("method", ["gradient", "cobyla"])
def test_constrained_cop_returns_a_point_better_than_init_on_both_or_says_why_not(planned, flight, method):
    problem = planned.preset.with_changes(planning={"cop_mode": "constrained", "optimizer": method, "max_evals": 60})
    known = {n: planned.stages[n].to_payload() for n in ("init", "pi", "theta", "e2log", "sis")}
    result = pipeline.plan(problem, store=_DictStore(known))
    assert result.from_store == ["init", "pi", "theta", "e2log", "sis"]  # only COP was optimised
    cop = result.stages["cop"]
    delta = problem.planning.filter_min_improvement
    F_init = _recomputed_F(flight, planned, planned.stages["init"].z)
    if cop.accepted:
        assert cop.result.ok
        F = _recomputed_F(flight, planned, cop.z)  # independent of the optimiser's bookkeeping
        assert _u_sis(planned, F) < (1 - delta) * _u_sis(planned, F_init)
        assert F[2] < F_init[2] - delta * abs(F_init[2])
        _, g = flight.objectives(cop.z, planned.start, planned.target)
        assert g[0] <= 1e-6 and np.linalg.norm(g[1:4]) <= problem.trajectory.end_tolerance_m * (1 + END_SLACK)
    else:
        assert cop.result.status == "infeasible"
        assert "constrained COP found no feasible point" in cop.result.message


def test_constrained_cop_with_unreachable_caps_is_infeasible_with_the_reason(planned, flight):
    init = planned.stages["init"]
    goal = Goal(
        "tchebycheff",
        weights=pipeline.COP_WEIGHTS,
        utopia=tuple(planned.utopia),
        nadir=tuple(planned.nadir),
        normalised=True,
        caps=(0.0, float(init.F[2])),  # U_SIS >= 0 everywhere: U_SIS < 0 cannot be met
    )
    res = optimize(flight, goal, init.z, planned.start, planned.target, max_evals=15)
    assert res.status == "infeasible" and "no feasible point" in res.message
    assert not res.history["feasible"].any()
    stage = pipeline.posterior_filter(
        dataclasses.replace(planned, preset=planned.preset.with_changes(planning={"cop_mode": "constrained"})),
        pipeline.StageResult("cop", res),
    )
    assert not stage.accepted and "constrained COP found no feasible point" in stage.result.message


def test_the_filter_measure_is_the_sis_utility(planned):
    F = planned.stages["cop"].F
    assert planned.u_sis(F) == pytest.approx(_u_sis(planned, F), rel=1e-15)


# --------------------------------------------------------------------------------------------- Pareto sweep
def test_no_sweep_point_is_dominated_by_a_point_known_when_it_was_computed(planned, sweep):
    """A dominates B when A is nowhere worse than B and somewhere better by more than ``tol``
    (1 % of |F^N - F^O| per objective: smaller gains are within the optimiser's noise).

    With ρ > 0 a point that dominates B has a strictly lower utility for B's weights, and a new
    point starts from the known point best for its own utility, keeping its best feasible iterate;
    so no point is dominated by the plan's stages or by an earlier point. A *later* point can
    dominate an earlier one: the optimiser is local and the problem non-convex (seen on the demo:
    with independent starts, w = (0.45, 0.45, 0.1) dominated w = (0.2, 0.6, 0.2) at the full
    150-evaluation budget); the dashboard marks such points as dominated.
    """
    for w, st in zip(SWEEP_WEIGHTS, sweep, strict=True):
        assert st.result.status in STATUS_OK, (w, st.result.status, st.result.message)
        assert st.weights == w
    tol = NON_DOMINATED_TOL * np.abs(planned.nadir - planned.utopia)
    known = [(name, st.F) for name, st in planned.stages.items() if st.result.ok]
    for w, st in zip(SWEEP_WEIGHTS, sweep, strict=True):
        for name, F_a in known:
            dominates = np.all(F_a <= st.F) and np.any(F_a < st.F - tol)
            assert not dominates, f"{name} (F={F_a}) dominates w={w} (F={st.F}) beyond {tol}"
        known.append((f"w={w}", st.F))


def test_sweep_weights_move_the_point_the_right_way(planned, sweep):
    """More weight on E2LOG gives a lower F_E2LOG than more weight on Pi or Theta."""
    F = np.array([st.F for st in sweep])
    assert F[2, 2] < F[0, 2] and F[2, 2] < F[1, 2], F


def test_a_new_point_is_never_worse_than_the_points_already_computed(planned):
    """At the interactive budget a point is approximate, but it starts from the computed point that
    is best for its own utility and keeps the best feasible iterate: its U is at most the smallest
    U of every point the plan already has (evaluated here from their stored F)."""
    w, rho = (0.3, 0.3, 0.4), 1e-3
    norm = planned.preset.planning.rho_normalised
    known = [
        tch.tchebycheff(p.F, planned.utopia, planned.nadir, w, rho, norm) for p in pipeline.computed_points(planned)
    ]
    point = pipeline.pareto_point(planned, w, rho)
    assert point.result.ok, (point.result.status, point.result.message)
    assert point.result.evaluations <= planned.preset.planning.point_max_evals
    U = tch.tchebycheff(point.F, planned.utopia, planned.nadir, w, rho, norm)
    assert U <= min(known) * (1 + 1e-12), (U, sorted(known))


# ---------------------------------------------------------------------------------------------- the store
def test_second_identical_plan_is_answered_from_the_store(planned, demo_preset, store_path):
    calls = []
    with ResultStore(store_path) as store:
        again = pipeline.plan(demo_preset, store=store, progress=lambda *a: calls.append(a))
    assert again.from_store == list(pipeline.STAGES)
    assert calls == [], "no stage was recomputed"
    assert again.problem_key == planned.problem_key
    for name in pipeline.STAGES:
        np.testing.assert_array_equal(again.stages[name].F, planned.stages[name].F, err_msg=name)
        np.testing.assert_array_equal(again.stages[name].z, planned.stages[name].z, err_msg=name)
        assert again.stages[name].accepted == planned.stages[name].accepted
    assert again.stages["cop"].filtered and planned.stages["cop"].filtered
    np.testing.assert_array_equal(again.utopia, planned.utopia)
    np.testing.assert_array_equal(again.nadir, planned.nadir)
    assert again.cop_accepted == planned.cop_accepted


# ------------------------------------------------------------------------------------------------ executor
def test_executor_gives_the_sequential_single_objective_results(planned, demo_preset):
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=2, mp_context=ctx) as executor:
        parallel = pipeline.plan(demo_preset, executor=executor, stages=("init", *pipeline.SINGLE_STAGES))
    assert set(parallel.stages) == {"init", *pipeline.SINGLE_STAGES}
    for name in ("init", *pipeline.SINGLE_STAGES):
        a, b = parallel.stages[name].result, planned.stages[name].result
        assert a.status == b.status, name
        np.testing.assert_allclose(a.F, b.F, rtol=1e-9, err_msg=name)
        np.testing.assert_allclose(a.z, b.z, rtol=1e-9, atol=1e-12, err_msg=name)
    np.testing.assert_allclose(parallel.utopia, planned.utopia, rtol=1e-9)
    np.testing.assert_allclose(parallel.nadir, planned.nadir, rtol=1e-9)


# ---------------------------------------------------------------------------------------------- cancelling
def test_cancelled_plan_returns_cancelled_stages_quickly(planned, demo_preset, tmp_path):
    """cancel() turns True after a few evaluations: the plan returns (no exception) with status
    "cancelled", does little more work, and stores no cancelled stage (a later plan must redo it)."""
    calls = {"n": 0}
    allowed = 6

    def cancel() -> bool:
        calls["n"] += 1
        return calls["n"] > allowed

    t0 = time.perf_counter()
    with ResultStore(tmp_path / "cancel.sqlite") as store:
        result = pipeline.plan(demo_preset, store=store, cancel=cancel)
        elapsed = time.perf_counter() - t0
        statuses = {name: st.result.status for name, st in result.stages.items()}
        assert "cancelled" in statuses.values(), statuses
        first = list(statuses.values()).index("cancelled")
        assert all(s == "cancelled" for s in list(statuses.values())[first:]), statuses
        evaluations = sum(st.result.evaluations for st in result.stages.values())
        assert evaluations <= allowed + 2 * len(pipeline.STAGES), (evaluations, statuses)
        for name, status in statuses.items():
            stored = store.get_stage(result.problem_key, name)
            assert status != "cancelled" or stored is None or stored["result"]["status"] != "cancelled", (
                f"cancelled stage {name} was written to the store"
            )
    full = sum(st.result.wall_time_s for st in planned.stages.values())
    assert elapsed < max(2.0, 0.5 * full), f"cancelled plan took {elapsed:.2f} s (a whole plan {full:.2f} s)"


# ------------------------------------------------------------------------------------------------ optimize
def test_optimize_reports_an_unreachable_target_as_infeasible(demo_preset, flight):
    r"""A target 1000 m away in T = 6 s cannot be reached within the rotor limits.

    Thrust is at most f_max = 4 kf u_max = 24.0 N, so the horizontal acceleration is at most
    sqrt((f_max/m)^2 - g^2) = 32.1 m/s^2; from rest the vehicle covers at most a T^2 / 2 = 577 m < 1000 m.
    The admissible box is widened so the target is admissible and the flight envelope is off, so
    that the rotor limits alone decide (the box and the envelope are part of the compiled structure:
    this problem builds its own library).
    """
    v = demo_preset.vehicle
    a_max = math.sqrt((4 * v.kf * v.u_max / v.mass_kg) ** 2 - v.gravity_m_s2**2)
    assert a_max * demo_preset.trajectory.duration_s**2 / 2 < 1000.0
    far = demo_preset.with_changes(
        trajectory={"box_position_high": [1100.0, 3.0, 2.0, 3.14159], "target": [1000.0, 0.0, 0.5, 0.0]},
        envelope={k: False for k in envelope.LIMIT_KEY.values()},
    )
    flight = get_flight(far)
    z0, _ = pipeline.initial_guess(far, flight)
    start = np.asarray(far.trajectory.start, float)
    result = optimize(flight, Goal("single", index=0), z0, start, far.trajectory.resolved_target(), max_evals=20)
    assert result.status == "infeasible", (result.status, result.message)
    assert not result.ok and result.max_violation > 0
    assert "no feasible point" in result.message


@pytest.mark.slow
def test_optimize_reports_rotor_limits_below_hover_margin_as_infeasible(demo_preset):
    """rotor_speed_max barely above hover: hover alone breaks the margin-tightened limit.

    At t = 0 the reference is at rest, so the controller commands hover, u_i = m g / (4 kf) = 5203
    (rev/s)^2, whatever the way-points. With rotor_speed_max = 72.5 rev/s, u_max = 5256 and the
    constraint u <= u_max - margin (u_max - u_min) = 5151 fails at that sample: no a is feasible.
    (A new vehicle is a new compiled structure: this test builds a library, hence slow.)
    """
    p = demo_preset.with_changes(vehicle={"rotor_speed_max_rev_s": 72.5}, planning={"max_evals": 15})
    v, margin = p.vehicle, p.planning.rotor_margin
    hover_u = v.mass_kg * v.gravity_m_s2 / (4 * v.kf)
    assert v.u_min < hover_u < v.u_max, "the preset itself is valid"
    assert hover_u > v.u_max - margin * (v.u_max - v.u_min)
    fl = get_flight(p)
    z0, _ = pipeline.initial_guess(p, fl)
    start, target = np.asarray(p.trajectory.start, float), p.trajectory.resolved_target()
    np.testing.assert_allclose(fl.nominal(z0, start, target)["U"][:, 0], hover_u, rtol=1e-6)
    result = optimize(fl, Goal("single", index=0), z0, start, target, max_evals=15)
    assert result.status == "infeasible", (result.status, result.message)
    stage = pipeline.precondition(p)
    assert stage.result.status == "infeasible"


def test_cobyla_returns_a_feasible_single_objective_result(planned, flight):
    init = planned.stages["init"]
    result = optimize(
        flight, Goal("single", index=0), init.z, planned.start, planned.target, method="cobyla", max_evals=40
    )
    assert result.optimizer == "cobyla"
    assert result.status in STATUS_OK, (result.status, result.message)
    assert result.gradient_evaluations == 0, "COBYLA is derivative-free"
    assert 1 < result.evaluations <= 40
    # feasible, checked on the nominal flight itself
    nominal = flight.nominal(result.z, planned.start, planned.target)
    v = planned.preset.vehicle
    assert nominal["U"].min() >= v.u_min and nominal["U"].max() <= v.u_max
    end_error = np.linalg.norm(nominal["Z"][0:3, -1] - planned.target[0:3])
    assert end_error <= planned.preset.trajectory.end_tolerance_m * (1 + END_SLACK)
    # the best feasible point is never worse than the feasible start
    F = _recomputed_F(flight, planned, result.z)
    np.testing.assert_allclose(F, result.F, rtol=1e-12)
    assert F[0] <= init.F[0]


def test_unknown_optimizer_is_a_value_error_naming_the_field(planned, flight):
    with pytest.raises(ValueError, match="optimizer"):
        optimize(flight, Goal("single"), planned.stages["init"].z, planned.start, planned.target, method="bfgs")


def test_pareto_point_validates_weights_and_rho(planned):
    from cop_app.config import PresetError

    with pytest.raises(PresetError, match="weights"):
        pipeline.pareto_point(planned, (0.5, 0.6, 0.0))
    with pytest.raises(PresetError, match=r"rho.*\[0\.0001, 0\.01\]"):
        pipeline.pareto_point(planned, (0.5, 0.5, 0.0), rho=0.1)


def test_problem_for_rejects_a_target_outside_the_box(demo_preset):
    from cop_app.config import PresetError

    with pytest.raises(PresetError, match=r"target: x = 9 is outside the admissible box \[-1, 3\]"):
        pipeline.problem_for(demo_preset, [9.0, 0.0, 0.0])
    assert pipeline.problem_for(demo_preset, [1.0, 1.0, 0.5]).trajectory.target == (1.0, 1.0, 0.5, 0.0)


def test_demo_preset_loads_the_same_every_time(demo_preset):
    assert load_preset("demo") == demo_preset
