"""Conventions and physics of the model and the controller against independent oracles."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cop_app.benchmark import reference
from cop_app.core import model
from cop_app.core.bezier import PiecewiseBezier
from cop_app.core.controller import controller_function
from cop_app.core.flight import FlightStructure, _closed_loop


def _random_quats(n, seed=0):
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_rotation_matrix_matches_scipy_scalar_first():
    R_fn = ca.Function("R", [q := ca.SX.sym("q", 4)], [model.rotation_matrix(q)])
    for q in _random_quats(20):
        expected = Rotation.from_quat(q, scalar_first=True).as_matrix()
        np.testing.assert_allclose(np.asarray(R_fn(q)), expected, atol=1e-14)


def test_quaternion_product_matches_scipy_composition():
    qs = _random_quats(10, seed=1)
    for a, b in zip(qs[:5], qs[5:], strict=True):
        prod = np.asarray(model.quat_multiply(ca.DM(a), ca.DM(b))).ravel()
        expected = (Rotation.from_quat(a, scalar_first=True) * Rotation.from_quat(b, scalar_first=True)).as_quat(
            scalar_first=True
        )
        assert np.allclose(prod, expected) or np.allclose(prod, -expected)


def test_q_dot_is_body_rate_by_finite_differences(demo_preset):
    """R(q + h q_dot) ≈ R(q) exp(h [omega]x): q_dot = 1/2 q ⊗ (0, omega_body)."""
    f = model.dynamics_function(demo_preset.vehicle)
    rng = np.random.default_rng(3)
    for q in _random_quats(5, seed=2):
        x = np.zeros(13)
        x[6:10] = q
        x[10:13] = rng.normal(size=3)
        q_dot = np.asarray(f(x, model.hover_input(demo_preset.vehicle), demo_preset.vehicle.p_nominal)).ravel()[6:10]
        h = 1e-6
        R0 = Rotation.from_quat(q, scalar_first=True)
        R1 = Rotation.from_quat(q + h * q_dot, scalar_first=True)
        omega_fd = (R0.inv() * R1).as_rotvec() / h  # body-frame rotation vector per time
        np.testing.assert_allclose(omega_fd, x[10:13], rtol=1e-5, atol=1e-6)


def test_allocation_matches_rotor_geometry(demo_preset):
    """Thrust and roll/pitch torque from r_i x F_i of the '+' layout; yaw from km alternating."""
    v = demo_preset.vehicle
    u = np.array([5000.0, 5200.0, 5400.0, 5100.0])
    S = np.asarray(model.allocation_matrix(ca.DM(v.p_nominal), v.arm_length_m))
    l, kf, km = v.arm_length_m, v.kf, v.km
    positions = np.array([[l, 0, 0], [0, l, 0], [-l, 0, 0], [0, -l, 0]])
    torque = sum(np.cross(r, [0, 0, kf * ui]) for r, ui in zip(positions, u, strict=True))
    wrench = S @ u
    assert wrench[0] == pytest.approx(kf * u.sum())
    np.testing.assert_allclose(wrench[1:3], torque[:2], rtol=1e-12)
    assert wrench[3] == pytest.approx(kf * km * (u[0] - u[1] + u[2] - u[3]))
    S_inv = np.asarray(model.allocation_inverse(ca.DM(v.p_nominal), v.arm_length_m))
    np.testing.assert_allclose(S_inv @ S, np.eye(4), atol=1e-12)


def test_hover_is_an_exact_equilibrium(demo_preset):
    v, gains = demo_preset.vehicle, demo_preset.controller
    for yaw in (0.0, 0.7):
        x = model.hover_state((1.0, -2.0, 0.5), yaw)
        ref = np.array([1.0, -2.0, 0.5, 0, 0, 0, 0, 0, 0, yaw])
        u, xi_dot = controller_function(v, gains)(x, np.zeros(3), ref, v.p_nominal)
        np.testing.assert_allclose(np.asarray(u).ravel(), model.hover_input(v), rtol=1e-14)
        assert np.all(np.asarray(xi_dot) == 0)
        x_dot = model.dynamics_function(v)(x, u, v.p_nominal)
        assert np.max(np.abs(np.asarray(x_dot))) < 1e-12


def test_numpy_reference_matches_casadi_closed_loop(demo_preset):
    """The SciPy baseline's NumPy right-hand side and the CasADi one agree at random states."""
    s = FlightStructure(demo_preset)
    rng = np.random.default_rng(5)
    lo, hi = s.layout.box(*demo_preset.trajectory.box())
    z_dec = np.concatenate([rng.uniform(lo, hi) * 0.5, np.zeros(3)])
    start, target = np.array(demo_preset.trajectory.start), demo_preset.trajectory.resolved_target()
    curve = s.curve(z_dec, start, target)
    p = demo_preset.vehicle.p_nominal * np.array([1.1, 0.9])
    rhs, _ = reference.closed_loop_rhs(demo_preset, curve, p)
    zs, refs = ca.SX.sym("z", 16), ca.SX.sym("ref", 10)
    f_ca = ca.Function(
        "cl", [zs, refs], [_closed_loop(zs, refs, ca.DM(p), ca.DM(demo_preset.vehicle.p_nominal), demo_preset)[0]]
    )
    for t in rng.uniform(0, demo_preset.trajectory.duration_s, 5):
        z = reference.initial_state(start) + 0.1 * rng.normal(size=16)
        z[6:10] /= np.linalg.norm(z[6:10])
        pos, vel, acc = (curve.evaluate([t], k)[0] for k in range(3))
        ref = np.concatenate([pos[:3], vel[:3], acc[:3], pos[3:4]])
        np.testing.assert_allclose(rhs(t, z), np.asarray(f_ca(z, ref)).ravel(), rtol=1e-10, atol=1e-10)
    assert isinstance(curve, PiecewiseBezier)
