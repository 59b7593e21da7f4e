"""Flight-envelope constraints (``cop_app.core.envelope`` in the compiled graph of ``cop_app.core.flight``).

Oracles: central differences of each family's symbolic terms; the NumPy :func:`envelope.measure`
(Bézier evaluation, rotation matrices, flatness) against the graph's per-family maxima; plans of
the project before the envelope existed (``tests/golden/literal_demo.json``, written by the code at
commit 5dc7e59) for the paper-literal mode.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from cop_app.config import PresetError, load_preset
from cop_app.core import envelope
from cop_app.core.flight import get_flight
from cop_app.planning import pipeline
from cop_app.planning.optimize import Goal, optimize

LITERAL_GOLDEN = Path(__file__).resolve().parent / "golden" / "literal_demo.json"
OFF = {k: False for k in envelope.LIMIT_KEY.values()}


@pytest.fixture(scope="module")
def demo():
    preset = pipeline.problem_for(load_preset("demo"))
    return preset, get_flight(preset)


def _ends(preset):
    return np.asarray(preset.trajectory.start, float), preset.trajectory.resolved_target()


@pytest.mark.parametrize("family", envelope.FAMILIES)
def test_each_family_gradient_matches_central_differences(family):
    """d(term)/d(inputs) of each family by CasADi's exact derivative against central differences,
    at random states, inputs and reference derivatives (M = 5 samples)."""
    preset = load_preset("demo")
    M = 5
    Z, U = ca.SX.sym("Z", 16, M), ca.SX.sym("U", 4, M)
    refs = [ca.SX.sym(f"r{k}", 4, M) for k in range(4)]
    terms = envelope.symbolic_terms(preset, Z, U, *refs)[family]
    x = ca.vertcat(ca.vec(Z), ca.vec(U), *[ca.vec(r) for r in refs])
    f = ca.Function("f", [x], [ca.vertcat(*[ca.vec(t) for t in terms])])
    J = ca.Function("J", [x], [ca.jacobian(f(x), x)])
    rng = np.random.default_rng(3)
    Zn = rng.normal(size=(16, M))
    Zn[6:10] /= np.linalg.norm(Zn[6:10], axis=0)
    Un = rng.uniform(3e3, 8e3, size=(4, M))
    rn = [rng.normal(size=(4, M)) for _ in range(4)]
    x0 = np.concatenate([Zn.ravel("F"), Un.ravel("F"), *[r.ravel("F") for r in rn]])
    Jx = np.asarray(J(x0))
    assert np.linalg.norm(Jx) > 0
    h = 1e-6 * np.maximum(1.0, np.abs(x0))
    fd = np.column_stack(
        [
            (np.asarray(f(x0 + h[i] * e)) - np.asarray(f(x0 - h[i] * e))).ravel() / (2 * h[i])
            for i, e in enumerate(np.eye(x0.size))
        ]
    )
    np.testing.assert_allclose(Jx, fd, rtol=1e-5, atol=1e-6 * np.abs(Jx).max())


def test_reference_yaw_rate_term_is_the_flatness_body_yaw_rate():
    """The reference's yaw-rate term is omega_z of the flatness attitude (cop_app.core.flatness, built
    from rotation-matrix derivatives), which is what the export's feasibility check reads, not the
    yaw angle's rate: at 40 degrees of tilt they differ by more than 10 %."""
    from cop_app.core.flatness import flat_state

    preset = load_preset("demo")
    limit = preset.envelope.yaw_rate_max_rad_s
    rng = np.random.default_rng(11)
    M = 40
    refs = [rng.normal(size=(4, M)) * s for s in (1.0, 1.0, 4.0, 6.0)]
    refs[0][3] = rng.uniform(-np.pi, np.pi, M)
    Z, U = np.zeros((16, M)), np.full((4, M), 5e3)
    Z[6] = 1.0
    term = envelope.symbolic_terms(preset, Z, U, *refs)["yaw_rate"][1]
    flat = flat_state(
        refs[2][:3].T, refs[3][:3].T, refs[0][3], refs[1][3], mass_kg=1.0, gravity_m_s2=preset.vehicle.gravity_m_s2
    )
    np.testing.assert_allclose(term, (flat.omega_body[:, 2] / limit) ** 2 - 1.0, rtol=1e-10, atol=1e-12)
    assert np.max(np.abs(np.abs(flat.omega_body[:, 2]) - np.abs(refs[1][3])) / np.abs(refs[1][3])) > 0.1


def test_graph_maxima_agree_with_the_numpy_measure(demo):
    """The compiled per-family maxima are the normalised NumPy measurements of the same flight."""
    preset, flight = demo
    start, target = _ends(preset)
    z = pipeline.initial_guess(preset.with_changes(planning={"init_spread": 0.8, "seed": 4}), flight)[0]
    _, _, env = flight.evaluate(z, start, target)
    m = flight.envelope(z, start, target)
    e = preset.envelope
    expected = {
        "box": -m["box_margin_m"],
        "tracking_error": (m["tracking_error_max_m"] / e.tracking_error_max_m) ** 2 - 1,
        "speed": (m["speed_max_m_s"] / e.speed_max_m_s) ** 2 - 1,
        "acceleration": (m["acceleration_max_m_s2"] / e.acceleration_max_m_s2) ** 2 - 1,
        "tilt": (1 - math.cos(math.radians(m["tilt_max_deg"]))) / (1 - math.cos(math.radians(e.tilt_max_deg))) - 1,
        "body_rate_xy": (m["body_rate_xy_max_rad_s"] / e.body_rate_xy_max_rad_s) ** 2 - 1,
        "yaw_rate": (m["yaw_rate_max_rad_s"] / e.yaw_rate_max_rad_s) ** 2 - 1,
    }
    for k, family in enumerate(envelope.FAMILIES):
        assert env[k] == pytest.approx(expected[family], rel=1e-8, abs=1e-10), family


def _single_evaluation(flight, z, preset):
    start, target = _ends(preset)
    return optimize(flight, Goal("single", index=0), z, start, target, max_evals=1)


def test_a_flight_leaving_the_box_is_infeasible_and_one_inside_is_feasible(demo):
    preset, flight = demo
    s = flight.structure
    inside = pipeline.straight_line(preset, flight)
    res = _single_evaluation(flight, inside, preset)
    assert res.status != "infeasible", res.message
    assert res.envelope["box_margin_m"] > 0.5
    # way-point 1 at z = -0.98 m heading down at 1 m/s: the curve dips below the box floor (-1 m)
    W = s.waypoints(inside, *_ends(preset))
    W[1, 2, 0], W[1, 2, 1], W[1, 2, 2] = -0.98, -1.0, 0.0
    outside = np.concatenate([s.layout.pack(W), np.zeros(3)])
    res = _single_evaluation(flight, outside, preset)
    assert res.envelope["box_margin_m"] < 0
    assert res.status == "infeasible"
    assert "flight_in_box" in res.message


def test_a_flight_lagging_more_than_e_max_is_infeasible_and_named(demo):
    preset, _ = demo
    strict = preset.with_changes(envelope={"tracking_error_max_m": 0.005})
    flight = get_flight(strict)
    res = _single_evaluation(flight, pipeline.straight_line(strict, flight), strict)
    assert res.envelope["tracking_error_max_m"] > 0.005
    assert res.status == "infeasible"
    assert "tracking_error_max_m" in res.message


def test_preconditioning_a_wild_random_init_ends_feasible(demo):
    """Way-points anywhere in the box (init_spread 1, the paper's setting) are far outside the
    envelope; the projection from the straight line ends inside every limit."""
    preset, flight = demo
    for seed in (0, 5):
        wild = preset.with_changes(planning={"init_spread": 1.0, "seed": seed})
        start, target = _ends(wild)
        z_rand, _ = pipeline.initial_guess(wild, flight)
        assert envelope.violations(wild, flight.envelope(z_rand, start, target)), "the random INIT should be wild"
        init = pipeline.precondition(wild)
        assert init.result.ok, init.result.message
        assert envelope.violations(wild, init.result.envelope) == []


def test_an_impossible_limit_ends_with_a_status_naming_it(demo, tmp_path):
    from cop_app.io.store import ResultStore

    preset, _ = demo
    impossible = preset.with_changes(envelope={"tracking_error_max_m": 0.001}, planning={"precondition_max_evals": 8})
    store = ResultStore(tmp_path / "s.sqlite")
    result = pipeline.plan(impossible, store=store)
    assert list(result.stages) == ["init"] and not result.ok
    assert result.stages["init"].result.status == "infeasible"
    assert "tracking_error_max_m" in result.stages["init"].result.message
    assert store.get_stage(result.problem_key, "init") is None  # nothing half-written


def test_envelope_keys_are_validated():
    p = load_preset("demo")
    with pytest.raises(PresetError, match=r"envelope.tracking_error_max_m: .*\[0.001, 100\] m"):
        p.with_changes(envelope={"tracking_error_max_m": 0.0})
    with pytest.raises(PresetError, match="envelope.tilt_max_deg"):
        p.with_changes(envelope={"tilt_max_deg": "steep"})
    assert p.with_changes(envelope=OFF).envelope.active == {}


def test_paper_literal_mode_reproduces_the_plans_before_the_envelope():
    """Envelope off, preconditioning from the random way-points with the stages' optimizer: the
    same plans, to the bit here, as the code before the envelope (golden file from commit 5dc7e59;
    COBYLA's preconditioning budget is now 4 n, which leaves its result unchanged)."""
    golden = json.loads(LITERAL_GOLDEN.read_text())
    for method, stages in golden.items():
        p = load_preset("demo").with_changes(
            planning={
                "max_evals": 25,
                "precondition_max_evals": 15,
                "optimizer": method,
                "precondition_start": "random",
                "precondition_method": "same",
            },
            envelope=OFF,
        )
        result = pipeline.plan(p)
        for name, want in stages.items():
            st = result.stages[name]
            assert st.result.status == want["status"], (method, name)
            np.testing.assert_allclose(st.F, want["F"], rtol=1e-9, err_msg=f"{method} {name}")


def test_paper_literal_preset_switches_every_limit_off():
    p = load_preset("paper-literal")
    assert p.envelope.active == {}
    assert p.planning.precondition_start == "random" and p.planning.precondition_method == "same"


def _check_exported_stages(preset_name: str, **planning) -> None:
    """Every stage of a plan, exported as a sampled CSV (100 Hz): the flight inside the box to 1 cm and
    within e_max (+ 0.1 %) of its reference, at every row of the file."""
    from cop_app.io import export

    preset = load_preset(preset_name)
    if planning:
        preset = preset.with_changes(planning=planning)
    result = pipeline.plan(preset)
    assert result.stages["init"].result.ok, result.stages["init"].result.message
    lo = np.asarray(preset.trajectory.box_position_low[:3])
    hi = np.asarray(preset.trajectory.box_position_high[:3])
    e_max = preset.envelope.tracking_error_max_m
    cols = export.SAMPLED_COLUMNS
    flight_xyz = [cols.index(c) for c in ("x_m", "y_m", "z_m")]
    ref_xyz = [cols.index(c) for c in ("x_d_m", "y_d_m", "z_d_m")]
    for name, st in result.stages.items():
        assert st.result.ok, (name, st.result.message)
        table, _ = export.sampled_table(result.preset, st.z, result.start, result.target)
        r, r_d = table[:, flight_xyz], table[:, ref_xyz]
        assert np.all(r >= lo - 0.01) and np.all(r <= hi + 0.01), f"{preset_name} {name}: flight leaves the box"
        assert np.all(r_d >= lo - 0.01) and np.all(r_d <= hi + 0.01), f"{preset_name} {name}: reference leaves the box"
        lag = np.linalg.norm(r - r_d, axis=1).max()
        assert lag <= e_max * 1.001, f"{preset_name} {name}: lags its reference by {lag:.3f} m > {e_max} m"
        # what the planner accepted, the export's own feasibility check (flatness attitude) accepts
        report = export.feasibility_report(result.preset, st.z, result.start, result.target)
        tolerated = [v for v in report.violations if not _within_solver_tolerance(report, v)]
        assert not tolerated, f"{preset_name} {name}: {tolerated}"


def _within_solver_tolerance(report, violation: str) -> bool:
    """A violated export limit within the planner's tolerance (0.1 % of the limit, as
    :func:`envelope.violations`)."""
    check = report.check(violation.split(":")[0])
    return abs(check.margin) <= 1e-3 * abs(check.limit)


def test_every_demo_stage_exports_a_flight_inside_the_box_and_near_its_reference():
    _check_exported_stages("demo", max_evals=40)


@pytest.mark.slow
@pytest.mark.parametrize("preset_name", ["aggressive", "paper"])
def test_every_stage_exports_a_flight_inside_the_box_and_near_its_reference(preset_name):
    _check_exported_stages(preset_name, max_evals=40)


def test_an_error_in_an_optimiser_callback_surfaces_instead_of_a_status(demo, monkeypatch):
    """A programming error inside an NLopt callback must not end as 'converged' (or any status)."""
    preset, flight = demo
    start, target = _ends(preset)
    z0 = pipeline.straight_line(preset, flight)
    calls = {"n": 0}
    real = flight.evaluate_with_jacobian

    def broken(*args):
        calls["n"] += 1
        if calls["n"] > 2:
            raise ValueError("a defect in a callback")
        return real(*args)

    monkeypatch.setattr(flight, "evaluate_with_jacobian", broken)
    with pytest.raises(ValueError, match="a defect in a callback"):
        optimize(flight, Goal("single", index=0), z0, start, target, max_evals=20)


def test_a_singular_reference_attitude_violates_the_yaw_rate_limit():
    """Thrust along the heading (90 degrees of tilt towards yaw): the flatness body yaw rate is
    undefined; measure() reports it as unbounded, never as a NaN that passes the limit."""

    class Curve:
        def __init__(self, derivs):
            self.derivs = derivs

        def evaluate(self, t, order):
            return self.derivs[order]

    preset = load_preset("demo")
    M = 3
    pos, vel, acc, jerk = (np.zeros((M, 4)) for _ in range(4))
    g = preset.vehicle.gravity_m_s2
    acc[1, :3] = [g, 0.0, -g]  # at t_1 the thrust points along the heading x (yaw 0)
    vel[:, 3] = 0.1
    Z, U = np.zeros((16, M)), np.full((4, M), 5e3)
    Z[6] = 1.0
    m = envelope.measure(preset, {"Z": Z, "U": U, "t": np.arange(M) * 0.1}, Curve([pos, vel, acc, jerk]))
    assert m["yaw_rate_max_rad_s"] == math.inf
    assert any(v.startswith("yaw_rate_max_rad_s") for v in envelope.violations(preset, m))
