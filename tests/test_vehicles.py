"""Vehicles as data: the vehicle files, their selection in presets, the "x" allocation and the Crazyflie's loop.

Oracles: the wrench of every rotor summed as r_i x F_i from positions written out here (not the module's
geometry table), closed-form hover inputs, and SciPy DOP853 flights of the NumPy closed loop of
:mod:`cop_app.benchmark.reference` for the step responses.
"""

from __future__ import annotations

import dataclasses
import math

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from cop_app import config
from cop_app.benchmark import reference
from cop_app.config import (
    ControllerGains,
    PresetError,
    VehicleParams,
    available_vehicles,
    load_preset,
    load_vehicle,
    preset_from_dict,
)
from cop_app.core import model
from cop_app.core.bezier import PiecewiseBezier
from cop_app.core.controller import controller_function
from cop_app.core.flight import FlightStructure, _closed_loop

A = 0.046 / math.sqrt(2.0)
CRAZYFLIE_ROTORS = np.array([[A, -A, 0.0], [-A, -A, 0.0], [-A, A, 0.0], [A, A, 0.0]])
"""Crazyflie firmware motor order: M1 front-right, M2 back-right, M3 back-left, M4 front-left."""
CRAZYFLIE_YAW_SIGN = np.array([-1.0, 1.0, -1.0, 1.0])
"""M1 and M3 spin counter-clockwise seen from above (reaction torque -z), M2 and M4 clockwise."""


@pytest.fixture(scope="module")
def crazyflie():
    return load_preset("crazyflie")


# ------------------------------------------------------------------------------------------------ vehicle files
def test_shipped_vehicles_are_hummingbird_and_crazyflie():
    assert {"hummingbird", "crazyflie"} <= set(available_vehicles())


@pytest.mark.parametrize("name", available_vehicles())
def test_every_number_of_a_vehicle_file_is_given_and_has_a_source(name):
    vf = load_vehicle(name)
    raw = config.tomllib.loads(vf.path.read_text())
    wanted = {f"vehicle.{f.name}" for f in dataclasses.fields(VehicleParams) if f.name != "airframe"}
    wanted |= {f"controller.{f.name}" for f in dataclasses.fields(ControllerGains)}
    given = {f"vehicle.{k}" for k in raw["vehicle"]} | {f"controller.{k}" for k in raw["controller"]}
    assert given == wanted, f"{name}: every value is written in the file (no silent Hummingbird default)"
    assert set(vf.sources) == wanted
    assert all(len(text) > 10 for text in vf.sources.values())
    assert vf.vehicle.airframe == name and vf.description


def test_the_hummingbird_file_is_the_documented_defaults_and_the_paper_flies_it(paper_preset):
    vf = load_vehicle("hummingbird")
    assert dataclasses.replace(vf.vehicle, airframe="hummingbird") == VehicleParams()
    assert vf.controller == ControllerGains()
    assert paper_preset.vehicle == VehicleParams() and paper_preset.vehicle.layout == "+"
    assert paper_preset.controller == ControllerGains()


def test_crazyflie_numbers_in_this_code_units(crazyflie):
    v = crazyflie.vehicle
    assert v.airframe == "crazyflie" and v.layout == "x"
    # Förster's C_T = 3.1582e-10 N/rpm^2 -> N/(rev/s)^2; thrust-to-torque 0.005964552 m
    assert v.kf == pytest.approx(3.1582e-10 * 60.0**2, rel=1e-12)
    assert v.km == 0.005964552
    hover_rev_s = math.sqrt(v.mass_kg * v.gravity_m_s2 / (4 * v.kf))
    assert hover_rev_s * 60 == pytest.approx(14480, rel=2e-3)  # ~14 500 rpm at 27 g
    assert 4 * v.kf * v.rotor_speed_max_rev_s**2 / (v.mass_kg * v.gravity_m_s2) == pytest.approx(2.24, abs=0.01)
    # the preset takes the vehicle file's gains
    assert crazyflie.controller == load_vehicle("crazyflie").controller


def test_vehicle_selection_forms_and_overrides(tmp_path):
    by_name = preset_from_dict({"vehicle": "crazyflie"})
    by_table = preset_from_dict({"vehicle": {"airframe": "crazyflie", "mass_kg": 0.032}, "controller": {"k_r": 0.2}})
    assert by_name.vehicle == load_vehicle("crazyflie").vehicle
    assert by_table.vehicle.mass_kg == 0.032 and by_table.vehicle.layout == "x"
    assert by_table.controller.k_r == 0.2 and by_table.controller.k_v == load_vehicle("crazyflie").controller.k_v
    # a path
    path = tmp_path / "mine.toml"
    path.write_text(load_vehicle("crazyflie").path.read_text().replace("mass_kg = 0.027", "mass_kg = 0.030"))
    mine = preset_from_dict({"vehicle": str(path)})
    assert mine.vehicle.mass_kg == 0.030 and mine.vehicle.airframe == str(path)
    # round trips through to_dict / with_changes keep every value
    assert by_table.with_changes(planning={"seed": 3}).vehicle == by_table.vehicle
    assert by_table.with_changes(planning={"seed": 3}).controller == by_table.controller
    assert by_name.problem_key() != preset_from_dict({}).problem_key()


@pytest.mark.parametrize(
    ("data", "key", "allowed"),
    [
        ({"vehicle": "blimp"}, "vehicle", "crazyflie"),
        ({"vehicle": {"airframe": "crazyflie", "layout": "h"}}, "vehicle.layout", "'+', 'x'"),
        ({"vehicle": {"airframe": "crazyflie", "mass_kg": 0.001}}, "vehicle.mass_kg", "[0.005, 50] kg"),
        ({"vehicle": {"airframe": 3}}, "vehicle.airframe", "crazyflie"),
    ],
)
def test_bad_vehicle_selection_names_the_key_and_the_allowed_values(data, key, allowed):
    with pytest.raises(PresetError) as info:
        preset_from_dict(data)
    assert key in str(info.value) and allowed in str(info.value)


# ------------------------------------------------------------------------------------------------- allocation
def _wrench_oracle(u, kf, km, rotors, yaw_sign):
    forces = kf * np.asarray(u)
    torque = sum(np.cross(r, [0.0, 0.0, f]) for r, f in zip(rotors, forces, strict=True))
    return np.array([forces.sum(), torque[0], torque[1], km * np.dot(yaw_sign, forces)])


def test_x_allocation_matches_r_cross_f_in_the_crazyflie_motor_order(crazyflie):
    v = crazyflie.vehicle
    rng = np.random.default_rng(0)
    S = np.asarray(model.allocation_matrix(ca.DM(v.p_nominal), v.arm_length_m, "x"))
    for u in rng.uniform(3e4, 9e4, size=(5, 4)):
        np.testing.assert_allclose(
            S @ u, _wrench_oracle(u, v.kf, v.km, CRAZYFLIE_ROTORS, CRAZYFLIE_YAW_SIGN), rtol=1e-12
        )
    S_inv = np.asarray(model.allocation_inverse(ca.DM(v.p_nominal), v.arm_length_m, "x"))
    np.testing.assert_allclose(S_inv @ S, np.eye(4), atol=1e-12)
    # a pure roll torque (+x) speeds up the left rotors (M3, M4: +y) and slows the right ones
    du = S_inv @ np.array([0.0, 1e-4, 0.0, 0.0])
    assert du[2] > 0 and du[3] > 0 and du[0] < 0 and du[1] < 0


@pytest.mark.parametrize("layout", model.LAYOUTS)
def test_rotor_geometry_table_reproduces_each_allocation(layout):
    arm, kf, km = 0.1, 2e-6, 0.01
    rotors, spin = model.rotor_geometry(layout, arm)
    S = np.asarray(model.allocation_matrix(ca.DM([kf, km]), arm, layout))
    for u in np.random.default_rng(1).uniform(0, 1e4, size=(3, 4)):
        np.testing.assert_allclose(S @ u, _wrench_oracle(u, kf, km, rotors, spin), rtol=1e-12, atol=1e-18)
    assert np.allclose(np.linalg.norm(rotors, axis=1), arm)


def test_unknown_layout_is_refused():
    with pytest.raises(ValueError, match="layout"):
        model.allocation_matrix(ca.DM([1e-6, 0.01]), 0.1, "h")


# ----------------------------------------------------------------------------------------- Crazyflie in flight
def test_crazyflie_hover_is_an_exact_equilibrium(crazyflie):
    v, gains = crazyflie.vehicle, crazyflie.controller
    for yaw in (0.0, 0.6):
        x = model.hover_state((0.3, -0.2, 1.0), yaw)
        ref = np.array([0.3, -0.2, 1.0, 0, 0, 0, 0, 0, 0, yaw])
        u, xi_dot = controller_function(v, gains)(x, np.zeros(3), ref, v.p_nominal)
        u = np.asarray(u).ravel()
        np.testing.assert_allclose(u, v.mass_kg * v.gravity_m_s2 / (4 * v.kf), rtol=1e-14)
        assert np.all(np.asarray(xi_dot) == 0)
        assert np.max(np.abs(np.asarray(model.dynamics_function(v)(x, u, v.p_nominal)))) < 1e-12


def test_numpy_reference_matches_casadi_closed_loop_for_the_x_layout(crazyflie):
    """The independent NumPy closed loop (geometry solved, not the closed form) agrees with the CasADi one."""
    s = FlightStructure(crazyflie)
    rng = np.random.default_rng(5)
    lo, hi = s.layout.box(*crazyflie.trajectory.box())
    z_dec = np.concatenate([rng.uniform(lo, hi) * 0.5, np.zeros(3)])
    start, target = np.array(crazyflie.trajectory.start), crazyflie.trajectory.resolved_target()
    curve = s.curve(z_dec, start, target)
    p = crazyflie.vehicle.p_nominal * np.array([1.05, 0.9])
    rhs, _ = reference.closed_loop_rhs(crazyflie, curve, p)
    zs, refs = ca.SX.sym("z", 16), ca.SX.sym("ref", 10)
    f_ca = ca.Function(
        "cl", [zs, refs], [_closed_loop(zs, refs, ca.DM(p), ca.DM(crazyflie.vehicle.p_nominal), crazyflie)[0]]
    )
    for t in rng.uniform(0, crazyflie.trajectory.duration_s, 5):
        z = reference.initial_state(start) + 0.05 * rng.normal(size=16)
        z[6:10] /= np.linalg.norm(z[6:10])
        pos, vel, acc = (curve.evaluate([t], k)[0] for k in range(3))
        ref = np.concatenate([pos[:3], vel[:3], acc[:3], pos[3:4]])
        np.testing.assert_allclose(rhs(t, z), np.asarray(f_ca(z, ref)).ravel(), rtol=1e-9, atol=1e-9)


def _hold(position, yaw, duration_s):
    """A constant reference (every control point at the hover point)."""
    cp = np.tile(np.array([*position, yaw]), (1, 6, 1))
    return PiecewiseBezier(cp, duration_s)


def step_response(preset, step_m: float = 0.3, duration_s: float = 12.0):
    """(t, x, z, u) of the closed loop started 0.3 m from a hold point in x and z (SciPy DOP853)."""
    v = preset.vehicle
    curve = _hold((step_m, 0.0, 1.0 + step_m), 0.0, duration_s)
    rhs, control = reference.closed_loop_rhs(preset, curve, v.p_nominal)
    t = np.linspace(0.0, duration_s, 1201)
    z0 = reference.initial_state(np.array([0.0, 0.0, 1.0, 0.0]))
    sol = solve_ivp(rhs, (0, duration_s), z0, t_eval=t, rtol=1e-9, atol=1e-11)
    assert sol.status == 0
    u = np.array([control(tk, yk)[0] for tk, yk in zip(t, sol.y.T, strict=True)])
    return t, sol.y[0] / step_m, (sol.y[2] - 1.0) / step_m, u


def _settling_time(t, response, band):
    outside = np.nonzero(np.abs(response - 1.0) > band)[0]
    return t[outside[-1] + 1] if outside.size and outside[-1] + 1 < t.size else (0.0 if not outside.size else np.inf)


def test_crazyflie_position_step_settles_at_least_as_well_as_the_paper_prototype(crazyflie):
    """A 0.3 m step in x and z. Measured: Crazyflie overshoot 13.6 % (x) / 10.2 % (z), inside 5 % after 4.9 s,
    2 % after 10.7 s; the paper's Hummingbird gains (docs/DESIGN.md §3, "stable, well-damped"): 9.6 %, 7.5 s, > 12 s.
    The overshoot is the position integrator's; after the peak it never swings more than 2 % below the target."""
    t, x, z, u = step_response(crazyflie)
    t_h, x_h, z_h, _ = step_response(load_preset("paper"))
    for response, paper in ((x, x_h), (z, z_h)):
        assert np.max(response) <= 1.15
        assert _settling_time(t, response, 0.05) <= min(5.0, _settling_time(t_h, paper, 0.05))
        assert _settling_time(t, response, 0.02) <= 11.0
        tail = response[t >= t[np.argmax(response)]]
        assert np.min(tail) >= 0.98, "no second oscillation of more than 2 % after the peak"
    v = crazyflie.vehicle
    assert np.all(u > v.u_min) and np.all(u < v.u_max)


def test_crazyflie_linearised_loop_is_stable_and_rk4_stable_at_its_step(crazyflie):
    """Eigenvalues of the CasADi closed loop at hover: all in the left half plane (but the quaternion-norm
    direction, which the dynamics keep constant), and |lambda| dt inside RK4's stability interval (2.78)."""
    v = crazyflie.vehicle
    zs = ca.SX.sym("z", 16)
    ref = ca.DM([0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0])
    f = _closed_loop(zs, ref, ca.DM(v.p_nominal), ca.DM(v.p_nominal), crazyflie)[0]
    A_fn = ca.Function("A", [zs], [ca.jacobian(f, zs)])
    z0 = reference.initial_state(np.array([0.0, 0.0, 1.0, 0.0]))
    eig = np.linalg.eigvals(np.asarray(A_fn(z0)))
    nonzero = eig[np.abs(eig) > 1e-9]
    assert len(nonzero) == 15
    assert np.all(nonzero.real < 0)
    assert np.max(np.abs(eig)) * crazyflie.integrator.dt_s < 2.78
    # the vertical loop is exactly s^3 + 4 s^2 + 7 s + 1 (firmware gains per unit mass, k_i / m = 1)
    for root in np.roots([1, 4, 7, 1]):
        assert np.min(np.abs(eig - root)) < 1e-6
    # and the yaw loop exactly J_z s^2 + k_omega_z s + k_q_z (firmware KR, Komega): -4.3 and -64.1 1/s
    gains = crazyflie.controller
    for root in np.roots([v.inertia_kg_m2[2], gains.k_omega[2], gains.k_q[2]]):
        assert np.min(np.abs(eig - root)) < 1e-6 * abs(root)
