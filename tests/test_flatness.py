"""Differential flatness (:mod:`cop_app.core.flatness`) against independent oracles.

* Body rates against central finite differences of the attitude, ``[omega]x = R^T dR/dt`` (SciPy rotations).
* Attitude, body rates and thrust against the *flown* nominal closed loop of the compiled core on a gentle
  trajectory (the Lee controller tracks it closely, so the flight's attitude is the flatness attitude).
* Closed forms: hover, constant-rate yaw, and a steady coordinated acceleration.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cop_app.core import flatness
from cop_app.core.bezier import random_waypoints
from cop_app.core.flight import FlightStructure


def _random_curve(preset, seed):
    structure = FlightStructure(preset)
    low, high = preset.trajectory.box()
    a = random_waypoints(structure.layout, low, high, np.random.default_rng(seed))
    z = np.concatenate([a, np.zeros(3)])
    return structure.curve(z, np.array([0.0, 0.0, 0.0, 0.2]), preset.trajectory.resolved_target())


def _gentle(preset):
    """Interior way-points on the straight line at the average speed, zero acceleration: a gentle flight."""
    structure = FlightStructure(preset)
    start = np.array(preset.trajectory.start, dtype=float)
    target = preset.trajectory.resolved_target()
    n, T = structure.pieces, preset.trajectory.duration_s
    w = np.zeros(structure.layout.waypoint_shape)
    for i in range(n + 1):
        w[i, :, 0] = start + (target - start) * i / n
        if 0 < i < n:
            w[i, :, 1] = (target - start) / T
    w[0, :, 0], w[-1, :, 0] = start, target
    return np.concatenate([structure.layout.pack(w), np.zeros(3)]), start, target


def test_body_rates_are_the_derivative_of_the_attitude(demo_preset):
    curve = _random_curve(demo_preset, 4)
    v = demo_preset.vehicle
    t = np.random.default_rng(0).uniform(0.1, curve.duration_s - 0.1, 40)
    h = 1e-5
    state = flatness.flat_state_of_curve(curve, t, mass_kg=v.mass_kg, gravity_m_s2=v.gravity_m_s2)
    plus = flatness.flat_state_of_curve(curve, t + h, mass_kg=v.mass_kg, gravity_m_s2=v.gravity_m_s2)
    minus = flatness.flat_state_of_curve(curve, t - h, mass_kg=v.mass_kg, gravity_m_s2=v.gravity_m_s2)
    R_dot = (plus.R_world_body - minus.R_world_body) / (2 * h)
    Omega = np.einsum("kji,kjl->kil", state.R_world_body, R_dot)  # R^T R_dot
    omega_fd = np.column_stack([Omega[:, 2, 1], Omega[:, 0, 2], Omega[:, 1, 0]])
    np.testing.assert_allclose(state.omega_body, omega_fd, rtol=0, atol=1e-6)
    # R is a rotation, the quaternion is the same rotation (SciPy), the thrust is m |a + g e3|
    np.testing.assert_allclose(
        np.einsum("kji,kjl->kil", state.R_world_body, state.R_world_body),
        np.tile(np.eye(3), (t.size, 1, 1)),
        atol=1e-12,
    )
    R_q = Rotation.from_quat(state.quat_wxyz, scalar_first=True).as_matrix()
    np.testing.assert_allclose(R_q, state.R_world_body, atol=1e-12)
    acc = curve.evaluate(t, 2)[:, :3] + [0.0, 0.0, v.gravity_m_s2]
    np.testing.assert_allclose(state.thrust_n, v.mass_kg * np.linalg.norm(acc, axis=1), rtol=1e-13)
    # the body z axis points along the thrust, the body x axis along the heading's projection
    np.testing.assert_allclose(state.R_world_body[:, :, 2], acc / np.linalg.norm(acc, axis=1)[:, None], atol=1e-13)
    yaw = curve.evaluate(t, 0)[:, 3]
    b1 = state.R_world_body[:, :, 0]
    assert np.all(np.abs(np.arctan2(b1[:, 1], b1[:, 0]) - (np.mod(yaw + np.pi, 2 * np.pi) - np.pi)) < 0.5)


def test_closed_forms_hover_yaw_spin_and_steady_acceleration():
    g, m = 9.81, 0.5
    # hover with constant yaw rate r: thrust m g, no tilt, omega = (0, 0, r)
    s = flatness.flat_state([[0, 0, 0]], [[0, 0, 0]], [0.4], [0.7], mass_kg=m, gravity_m_s2=g)
    np.testing.assert_allclose(s.omega_body, [[0, 0, 0.7]], atol=1e-15)
    assert s.thrust_n[0] == pytest.approx(m * g) and s.tilt_rad[0] == 0.0
    np.testing.assert_allclose(s.quat_wxyz, [[math.cos(0.2), 0, 0, math.sin(0.2)]], atol=1e-15)
    # steady acceleration a along +x, heading +x: pitch forward by atan(a / g), no rates
    a = 2.0
    s = flatness.flat_state([[a, 0, 0]], [[0, 0, 0]], [0.0], [0.0], mass_kg=m, gravity_m_s2=g)
    assert s.tilt_rad[0] == pytest.approx(math.atan2(a, g), rel=1e-14)
    np.testing.assert_allclose(s.omega_body, [[0, 0, 0]], atol=1e-15)
    pitch = Rotation.from_quat(s.quat_wxyz, scalar_first=True).as_euler("ZYX")[0, 1]
    assert pitch == pytest.approx(math.atan2(a, g), rel=1e-14)
    # jerk j along +y at hover: roll rate -j / g (body y tilts toward +y: rotation about -x)
    s = flatness.flat_state([[0, 0, 0]], [[0, 1.5, 0]], [0.0], [0.0], mass_kg=m, gravity_m_s2=g)
    np.testing.assert_allclose(s.omega_body, [[-1.5 / g, 0, 0]], atol=1e-15)
    # scalar-last order
    np.testing.assert_array_equal(s.quat("xyzw"), s.quat_wxyz[:, [1, 2, 3, 0]])
    with pytest.raises(ValueError, match="quaternion order"):
        s.quat("zyxw")


def test_free_fall_is_flagged_singular():
    s = flatness.flat_state([[0, 0, -9.81], [0, 0, 0]], [[0, 0, 0]] * 2, [0, 0], [0, 0], mass_kg=1.0, gravity_m_s2=9.81)
    assert s.singular.tolist() == [True, False]
    assert np.all(np.isnan(s.quat_wxyz[0])) and np.all(np.isfinite(s.quat_wxyz[1]))


def test_continuous_quaternions_never_flip_sign():
    q = Rotation.from_euler("z", np.linspace(0, 4 * np.pi, 200)[:, None]).as_quat(scalar_first=True)
    c = flatness.continuous_quaternions(q)
    assert np.all(np.sum(c[1:] * c[:-1], axis=1) > 0)
    np.testing.assert_allclose(np.abs(np.sum(c * q, axis=1)), 1.0, atol=1e-12)


def _flight_flat_outputs(preset, Z, U, dt):
    """The flat outputs of a flown trajectory: acceleration from the plant's thrust, jerk by central differences,
    and the yaw whose heading the attitude's b2 axis is perpendicular to (h = b2 x e3)."""
    v = preset.vehicle
    q = Z[6:10].T / np.linalg.norm(Z[6:10].T, axis=1)[:, None]
    R = Rotation.from_quat(q, scalar_first=True).as_matrix()
    acc = (v.kf * U.sum(axis=0) / v.mass_kg)[:, None] * R[:, :, 2] - [0.0, 0.0, v.gravity_m_s2]
    jerk = np.gradient(acc, dt, axis=0, edge_order=2)
    heading = np.cross(R[:, :, 1], [0.0, 0.0, 1.0])
    yaw = np.unwrap(np.arctan2(heading[:, 1], heading[:, 0]))
    return R, acc, jerk, yaw, np.gradient(yaw, dt, edge_order=2)


def test_flatness_inverts_the_flown_closed_loop(demo_preset, demo_flight):
    """Flatness of the *flight's own* flat outputs gives back the flight's attitude and body rates (the plant's
    rigid-body kinematics are the oracle); checked away from the joins, where the flight's jerk is not smooth."""
    z, start, target = _gentle(demo_preset)
    fl = demo_flight.nominal(z, start, target)
    t, Z, U = fl["t"], fl["Z"], fl["U"]
    dt = demo_preset.integrator.dt_s
    R, acc, jerk, yaw, yaw_rate = _flight_flat_outputs(demo_preset, Z, U, dt)
    v = demo_preset.vehicle
    state = flatness.flat_state(acc, jerk, yaw, yaw_rate, mass_kg=v.mass_kg, gravity_m_s2=v.gravity_m_s2)
    knots = np.linspace(0.0, demo_preset.trajectory.duration_s, demo_preset.trajectory.pieces + 1)
    away = np.min(np.abs(t[:, None] - knots[None, :]), axis=1) > 3 * dt
    np.testing.assert_allclose(state.R_world_body, R, atol=1e-9)
    np.testing.assert_allclose(state.omega_body[away], Z[10:13].T[away], rtol=0, atol=2e-3)
    assert np.max(np.abs(Z[10:13])) > 0.1  # the rates are well above that tolerance


def test_reference_flatness_is_what_the_closed_loop_flies_on_gentle_trajectories():
    """The reference's flatness against the flown closed loop (plant + Lee of the Crazyflie, SciPy DOP853) on a
    straight C^3 flight slowed 2x and 4x (T = 16 s, 32 s): the flight lags the reference, so they differ by a
    part of the signal that shrinks as the reference slows (measured: attitude error 18 % -> 3.7 % of the peak
    tilt, body rates 40 % -> 20 % of the peak rate; thrust within 0.1 %)."""
    from scipy.integrate import solve_ivp

    from cop_app.benchmark import reference
    from cop_app.config import load_preset
    from cop_app.io import export

    preset = load_preset("crazyflie").with_changes(trajectory={"n_jc": 4})
    z, start, target = _gentle(preset)
    v = preset.vehicle
    planned = FlightStructure(preset).curve(z, start, target)
    SCALES = (2.0, 4.0)
    relative = {}
    for scale in SCALES:
        curve = export.transformed_curve(planned, np.zeros(3), scale)
        rhs, control = reference.closed_loop_rhs(preset, export.PolynomialCurve(curve), v.p_nominal)
        t = np.linspace(0.0, curve.duration_s, 601)
        sol = solve_ivp(rhs, (0, curve.duration_s), reference.initial_state(start), t_eval=t, rtol=1e-8, atol=1e-10)
        assert sol.status == 0
        Y = sol.y
        state = flatness.flat_state_of_curve(curve, t, mass_kg=v.mass_kg, gravity_m_s2=v.gravity_m_s2)
        angle = Rotation.from_quat(Y[6:10].T, scalar_first=True).inv() * Rotation.from_matrix(state.R_world_body)
        rate_error = np.linalg.norm(Y[10:13].T - state.omega_body, axis=1)
        relative[scale] = (
            np.max(angle.magnitude()) / np.max(state.tilt_rad),
            np.max(rate_error) / np.max(np.linalg.norm(state.omega_body, axis=1)),
        )
        u = np.array([control(tk, yk)[0] for tk, yk in zip(t[::20], Y.T[::20], strict=True)])
        np.testing.assert_allclose(v.kf * u.sum(axis=1), state.thrust_n[::20], rtol=1e-3)
    assert relative[4.0][0] < 0.05 and relative[4.0][1] < 0.25
    assert relative[4.0][0] < 0.3 * relative[2.0][0] and relative[4.0][1] < 0.6 * relative[2.0][1]
