"""E2LOG window Gramian (cop_app.core.observability) against independent oracles.

Oracles: a linear system's exact Gramian (Van Loan's block exponential, cross-checked by
``scipy.integrate.quad_vec``), quadrature of the Taylor kernel, the Taylor series of the measured
flow (``scipy.integrate.solve_ivp``), central finite differences, ``numpy.linalg.eigvalsh`` and
closed-form information values at hover.
"""

from __future__ import annotations

import dataclasses
import math

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import quad_vec, solve_ivp
from scipy.linalg import expm

from cop_app.config import MetricOptions, VehicleParams
from cop_app.core import observability as ob
from cop_app.core.model import NP, NU, NX, dynamics_function, hover_input, hover_state

VEH = VehicleParams()
MET = MetricOptions()
SCHUR = dataclasses.replace(MET, e2log_variant="schur")
RAW = dataclasses.replace(MET, e2log_scaling="raw")
P_C = VEH.p_nominal


def _metrics(**changes) -> MetricOptions:
    return dataclasses.replace(MET, **changes)


def _random_state(rng: np.random.Generator) -> np.ndarray:
    """A tilted, moving, spinning state (13,)."""
    q = rng.normal(size=4)
    q[0] = abs(q[0]) + 1.0  # moderate tilt
    q /= np.linalg.norm(q)
    return np.concatenate([rng.normal(size=3), rng.normal(size=3), q, rng.uniform(-1.0, 1.0, 3)])


def _excited_input(rng: np.random.Generator) -> np.ndarray:
    return hover_input(VEH) * (1.0 + rng.uniform(-0.2, 0.2, NU))


def _gramian(x, u, p=P_C, metrics=MET) -> np.ndarray:
    return np.array(ob.window_gramian_function(VEH, metrics)(x, u, p))


def _lie_gradients(x, u, p, order: int) -> list[np.ndarray]:
    """Numeric (9, 15) gradients of the quadrotor Lie derivatives L^0..L^order."""
    xs, us, ps = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("p", NP)
    x_a = ca.vertcat(xs, ps)
    f_a = ob.augmented_dynamics(xs, us, ps, vehicle=VEH)
    h = ob.measurement_model(xs, us, ps, vehicle=VEH)
    L = ob.lie_derivatives(f_a, h, x_a, order)
    fun = ca.Function("G", [xs, us, ps], [ca.jacobian(La, x_a) for La in L])
    return [np.array(G) for G in fun(x, u, p)]


# --------------------------------------------------------------------------- coefficients


def test_window_coefficients_are_integrals_of_taylor_monomials():
    H, eta = 0.37, 5
    c = ob.window_coefficients(H, eta)
    for a in range(eta + 1):
        for b in range(eta + 1):
            exact = H ** (a + b + 1) / ((a + b + 1) * math.factorial(a) * math.factorial(b))
            assert c[a, b] == pytest.approx(exact, rel=1e-14)
    # the factor used internally reproduces them
    U = ob._upper_factor(H, eta)
    assert np.allclose(np.triu(U), U)
    np.testing.assert_allclose(U @ U.T, c, rtol=1e-13)


# --------------------------------------------------------------------------- linear oracle


def _linear_system(seed: int = 3):
    rng = np.random.default_rng(seed)
    n, m, k = 4, 2, 2
    A = rng.normal(size=(n, n))
    A -= 0.3 * np.eye(n)  # mixed stable / oscillatory modes, spectral radius about 2
    B = rng.normal(size=(n, m))
    C = rng.normal(size=(k, n))
    R_inv = np.diag([4.0, 0.25])
    return A, B, C, R_inv


def _exact_linear_gramian(A, C, R_inv, H):
    r"""Van Loan: expm([[-A^T, Q], [0, A]] H) = [[., F12], [0, F22]], W = F22^T F12."""
    n = A.shape[0]
    Q = C.T @ R_inv @ C
    M = np.block([[-A.T, Q], [np.zeros((n, n)), A]]) * H
    E = expm(M)
    return E[n:, n:].T @ E[:n, n:]


def test_exact_linear_gramian_oracle_agrees_with_quadrature():
    A, _, C, R_inv = _linear_system()
    H = 0.3
    quad, _ = quad_vec(lambda t: expm(A.T * t) @ C.T @ R_inv @ C @ expm(A * t), 0.0, H, epsabs=1e-14, epsrel=1e-13)
    W = _exact_linear_gramian(A, C, R_inv, H)
    np.testing.assert_allclose(W, quad, rtol=1e-11, atol=1e-13 * np.abs(quad).max())


def test_linear_system_e2log_converges_to_exact_gramian():
    A, B, C, R_inv = _linear_system()
    H = 0.1  # |A| H is about 0.46
    n, m = B.shape
    x, u = ca.SX.sym("x", n), ca.SX.sym("u", m)
    f_a, h = ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), u), ca.mtimes(ca.DM(C), x)
    exact = _exact_linear_gramian(A, C, R_inv, H)
    rng = np.random.default_rng(0)
    errors = []
    for eta in range(9):
        W_fun = ob.generic_window_gramian(f_a, h, x, u, H, eta, R_inv)
        W = np.array(W_fun(rng.normal(size=n), rng.normal(size=m)))  # independent of x and u
        errors.append(np.linalg.norm(W - exact) / np.linalg.norm(exact))
    errors = np.array(errors)
    # Truncation error of K(tau) is O((|A| H)^(eta+1) / (eta+1)!): it falls by a large factor per order.
    assert np.all(np.diff(errors[:7]) < 0), errors
    assert np.all(errors[1:7] < 0.5 * errors[:6]), errors
    assert errors[8] < 1e-10, errors
    assert errors[0] > 1e-2  # order 0 alone is far off: the test can fail


# --------------------------------------------------------------------------- quadrotor


def test_quadrotor_window_sum_equals_quadrature_of_taylor_kernel():
    rng = np.random.default_rng(1)
    x, u = _random_state(rng), _excited_input(rng)
    H, eta = 0.5, 4  # a long window, so that the high-order cross terms matter
    metrics = _metrics(e2log_window_s=H, e2log_order=eta)
    G = _lie_gradients(x, u, P_C, eta)
    R_inv = ob.measurement_noise_inverse(metrics)

    def integrand(t):
        K = sum(t**a / math.factorial(a) * G[a] for a in range(eta + 1))
        return K.T @ R_inv @ K

    quad, _ = quad_vec(integrand, 0.0, H, epsabs=0.0, epsrel=1e-13)
    W = _gramian(x, u, metrics=metrics)
    np.testing.assert_allclose(W, quad, rtol=1e-9, atol=1e-12 * np.abs(quad).max())
    # The cross terms a != b are not negligible here: dropping them changes the Gramian.
    c = ob.window_coefficients(H, eta)
    diagonal_only = sum(c[a, a] * G[a].T @ R_inv @ G[a] for a in range(eta + 1))
    assert np.linalg.norm(diagonal_only - quad) > 1e-6 * np.linalg.norm(quad)


@pytest.mark.parametrize("eta", [2, 3])
def test_lie_derivatives_are_the_taylor_series_of_the_measured_flow(eta):
    rng = np.random.default_rng(2)
    x0, u = _random_state(rng), _excited_input(rng)
    f = dynamics_function(VEH)
    sol = solve_ivp(
        lambda t, x: np.array(f(x, u, P_C)).ravel(),
        (0.0, 0.2),
        x0,
        method="DOP853",
        rtol=1e-13,
        atol=1e-13,
        dense_output=True,
    )
    xs, us, ps = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("p", NP)
    h = ob.measurement_model(xs, us, ps, vehicle=VEH)
    L = ob.lie_derivatives(ob.augmented_dynamics(xs, us, ps, vehicle=VEH), h, ca.vertcat(xs, ps), eta)
    L0 = [np.array(v).ravel() for v in ca.Function("L", [xs, us, ps], L)(x0, u, P_C)]
    h_fun = ca.Function("h", [xs, us, ps], [h])

    def taylor_error(t):
        measured = np.array(h_fun(sol.sol(t), u, P_C)).ravel()
        return np.linalg.norm(measured - sum(t**a / math.factorial(a) * L0[a] for a in range(eta + 1)))

    e1, e2 = taylor_error(0.1), taylor_error(0.05)
    assert e1 > 1e-9  # the truncation error dominates the integration error
    assert 2 ** (eta + 1) / 1.6 < e1 / e2 < 2 ** (eta + 1) * 1.6, (e1, e2)


def test_window_gramian_is_symmetric_positive_semidefinite():
    rng = np.random.default_rng(4)
    for _ in range(3):
        W = _gramian(_random_state(rng), _excited_input(rng))
        assert W.shape == (15, 15)
        np.testing.assert_array_equal(W, W.T)
        assert np.linalg.eigvalsh(W).min() > -1e-12 * np.abs(W).max()


def _cost_function(metrics: MetricOptions) -> ca.Function:
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    W = ob.window_gramian_function(VEH, metrics)(x, u, P_C)
    cost = ob.e2log_cost(W, P_C, metrics)
    z = ca.vertcat(x, u)
    return ca.Function("c", [z], [cost, ca.gradient(cost, z)])


@pytest.mark.parametrize("metrics", [MET, SCHUR, RAW], ids=["block", "schur", "raw"])
def test_e2log_cost_gradient_matches_central_differences(metrics):
    rng = np.random.default_rng(5)
    z0 = np.concatenate([_random_state(rng), _excited_input(rng)])
    fun = _cost_function(metrics)
    value, grad = fun(z0)
    grad = np.array(grad).ravel()
    assert float(value) < 0
    fd = np.empty_like(z0)
    for i in range(z0.size):
        step = 1e-5 * max(1.0, abs(z0[i]))
        zp, zm = z0.copy(), z0.copy()
        zp[i] += step
        zm[i] -= step
        fd[i] = (float(fun(zp)[0]) - float(fun(zm)[0])) / (2 * step)
    # compare componentwise in the units of each variable (rotor inputs are ~5e3 (rev/s)^2)
    scale = np.maximum(1.0, np.abs(z0))
    np.testing.assert_allclose(grad * scale, fd * scale, rtol=1e-5, atol=1e-6 * np.abs(grad * scale).max())


def test_lambda_min_sym2_matches_eigvalsh():
    rng = np.random.default_rng(6)
    A = rng.normal(size=(50, 2, 2)) * 10.0 ** rng.uniform(-3, 3, (50, 1, 1))
    psd = A @ np.swapaxes(A, -1, -2)
    indefinite = A + np.swapaxes(A, -1, -2)
    for M in (psd, indefinite):
        expected = np.linalg.eigvalsh(M)[:, 0]
        scale = np.abs(M).max(axis=(1, 2))
        assert np.all(np.abs(ob.lambda_min_sym2(M) - expected) <= 1e-14 * scale)
    # no cancellation when one eigenvalue dwarfs the other (kf vs km in raw units)
    M = np.array([[3e10, 20.0], [20.0, 1.0]])
    assert ob.lambda_min_sym2(M) == pytest.approx(1.0 - 400.0 / (3e10 - 1.0), rel=1e-14)
    # single matrices: numpy -> float, DM -> DM, for a PSD and an indefinite matrix
    for N in (np.array([[1.0, 3.0], [3.0, -2.0]]), np.array([[2.0, -1.0], [-1.0, 4.0]])):
        expected = np.linalg.eigvalsh(N)[0]
        assert isinstance(ob.lambda_min_sym2(N), float)
        assert ob.lambda_min_sym2(N) == pytest.approx(expected, rel=1e-14)
        assert float(ob.lambda_min_sym2(ca.DM(N))) == pytest.approx(expected, rel=1e-14)
    # differentiable at a repeated eigenvalue and at zero (the epsilon under the square root)
    S = ca.SX.sym("S", 2, 2)
    grad = ca.Function("g", [S], [ca.gradient(ob.lambda_min_sym2(S), S)])
    for N in (np.eye(2) * 3.0, np.zeros((2, 2))):
        assert np.all(np.isfinite(np.array(grad(N))))
    # the analytic gradient is the eigenvector outer product v v^T
    N = np.array([[2.0, -1.0], [-1.0, 4.0]])
    v = np.linalg.eigh(N)[1][:, 0]
    np.testing.assert_allclose(np.array(grad(N)), np.outer(v, v), atol=1e-12)


def test_schur_variant_never_exceeds_block_variant():
    rng = np.random.default_rng(7)
    W_fun = ob.window_gramian_function(VEH, MET)
    W_O = sum(np.array(W_fun(_random_state(rng), _excited_input(rng), P_C)) for _ in range(5))
    for metrics in (MET, RAW):
        schur_metrics = dataclasses.replace(metrics, e2log_variant="schur")
        block = ob.parameter_information(W_O, P_C, metrics)
        schur = ob.parameter_information(W_O, P_C, schur_metrics)
        lost = np.linalg.eigvalsh(block - schur)  # marginalising can only lose information
        assert lost.min() > -1e-9 * np.abs(block).max()
        assert ob.lambda_min_sym2(schur) <= ob.lambda_min_sym2(block)
        assert ob.lambda_min_sym2(schur) > 0
        assert ob.e2log_cost(W_O, P_C, schur_metrics) >= ob.e2log_cost(W_O, P_C, metrics)
    # relative scaling is the raw information of (ln kf, ln km)
    np.testing.assert_allclose(
        ob.parameter_information(W_O, P_C, MET), ob.parameter_information(W_O, P_C, RAW) * np.outer(P_C, P_C)
    )


def test_symbolic_and_numeric_paths_agree():
    """The planner calls the functions inside SX/MX graphs; they must match the numpy path."""
    rng = np.random.default_rng(8)
    x0, u0 = _random_state(rng), _excited_input(rng)
    W_num = _gramian(x0, u0)
    W_fun = ob.window_gramian_function(VEH, MET)
    assert ob.window_gramian_function(VEH, MET) is W_fun  # cached
    for T in (ca.SX, ca.MX):
        x, u, p = T.sym("x", NX), T.sym("u", NU), T.sym("p", NP)
        W = W_fun(x, u, p)
        for metrics in (MET, SCHUR, RAW):
            fun = ca.Function(
                "f", [x, u, p], [ob.parameter_information(W, p, metrics), ob.window_lambda_min(W, p, metrics)]
            )
            info, lam = fun(x0, u0, P_C)
            np.testing.assert_allclose(np.array(info), ob.parameter_information(W_num, P_C, metrics), rtol=1e-8)
            assert float(lam) == pytest.approx(ob.window_lambda_min(W_num, P_C, metrics), rel=1e-8)
    # numpy batches (colouring a path by window) equal the loop
    batch = np.stack([W_num, 2.0 * W_num, _gramian(hover_state(), hover_input(VEH))])
    for metrics in (MET, SCHUR):
        np.testing.assert_allclose(
            ob.window_lambda_min(batch, P_C, metrics),
            [ob.window_lambda_min(W, P_C, metrics) for W in batch],
            rtol=1e-12,
        )


# --------------------------------------------------------------------------- physics


def _relative_information(x, u, metrics=MET) -> np.ndarray:
    return ob.parameter_information(_gramian(x, u, metrics=metrics), P_C, metrics)


def test_hover_information_is_known_in_closed_form():
    r"""At hover only the accelerometer (order 0) and the position rows' L^2 (order 2) see kf.

    In relative units :math:`\partial L^0_{acc,z} / \partial \ln k_f = k_f \Sigma u / m = g` and
    :math:`\partial L^2_r / \partial \ln k_f = g e_3`; the higher position terms carry
    :math:`\dot q` or :math:`\dot\omega`, both zero at hover. Hence
    :math:`W_{k_f k_f} = H g^2 / \sigma_a^2 + H^5 / 20 \cdot g^2 / \sigma_r^2` and
    :math:`W_{k_m k_m} = 0`.
    """
    H, g = MET.e2log_window_s, VEH.gravity_m_s2
    info = _relative_information(hover_state(), hover_input(VEH))
    expected = H * g**2 / MET.accel_noise_m_s2**2 + H**5 / 20 * g**2 / MET.position_noise_m**2
    assert info[0, 0] == pytest.approx(expected, rel=1e-12)
    assert info[1, 1] == 0.0 and info[0, 1] == 0.0
    assert ob.window_lambda_min(_gramian(hover_state(), hover_input(VEH)), P_C, MET) == pytest.approx(0.0, abs=1e-12)


def test_km_information_at_order_one_is_the_yaw_torque():
    r"""Order 1 with unequal rotors: :math:`\partial \dot\omega_z / \partial \ln k_m = \tau_z / J_z`
    (:math:`(\omega \times J\omega)_z = 0` since :math:`J_x = J_y`), so
    :math:`W_{k_m k_m} = H^3/3 \cdot (\tau_z / J_z)^2 / \sigma_\omega^2`.
    """
    metrics = _metrics(e2log_order=1)
    u = hover_input(VEH) * np.array([1.1, 0.95, 1.05, 0.9])
    tau_z = VEH.kf * VEH.km * (u[0] - u[1] + u[2] - u[3])
    H = metrics.e2log_window_s
    info = _relative_information(hover_state(), u, metrics)
    expected = H**3 / 3 * (tau_z / VEH.inertia_kg_m2[2]) ** 2 / metrics.gyro_noise_rad_s**2
    assert info[1, 1] == pytest.approx(expected, rel=1e-12)


def test_km_information_vanishes_without_yaw_torque_input():
    """What is true (checked here), and why:

    * order 0: h = (r, kf sum(u)/m e3, omega) does not contain km at all, so km's column of
      grad L^0 is zero at *every* state and input, not only at hover;
    * any order, with u1 - u2 + u3 - u4 = 0 (e.g. all rotor speeds equal): km enters f_a only
      through tau_z = kf km (u1 - u2 + u3 - u4), which is then identically zero in x_a, so no
      Lie derivative depends on km, whatever omega (yaw rate included) and the attitude;
    * with a yaw-torque input (unequal rotors) and order >= 1, km is seen through omega_dot_z.
    """
    rng = np.random.default_rng(9)
    spinning = _random_state(rng)
    spinning[10:13] = [0.4, -0.3, 2.0]
    equal = np.full(NU, 1.2 * hover_input(VEH)[0])
    balanced = hover_input(VEH) * np.array([1.2, 0.9, 0.8, 1.1])  # u1 + u3 = u2 + u4, with roll/pitch torque
    excited = hover_input(VEH) * np.array([1.15, 0.9, 1.1, 0.85])
    order0 = _metrics(e2log_order=0)
    for u in (equal, balanced, excited):
        assert _relative_information(spinning, u, order0)[1, 1] == 0.0
    for u in (equal, balanced):
        assert _relative_information(spinning, u)[1, 1] == 0.0
    assert _relative_information(spinning, excited)[1, 1] > 1.0


def test_yaw_dynamics_and_rotor_differences_make_parameters_observable():
    hover_lam = ob.window_lambda_min(_gramian(hover_state(), hover_input(VEH)), P_C, MET)
    x = hover_state()
    x[6:10] = [np.cos(0.2), np.sin(0.2), 0.0, 0.0]  # 23 deg roll
    x[10:13] = [0.2, -0.1, 1.5]  # large yaw rate
    u = hover_input(VEH) * np.array([1.15, 0.9, 1.1, 0.85])
    lam = ob.window_lambda_min(_gramian(x, u), P_C, MET)
    assert lam > 1.0 and lam > 1e6 * abs(hover_lam)
    assert ob.e2log_cost(_gramian(x, u), P_C, MET) < ob.e2log_cost(_gramian(hover_state(), hover_input(VEH)), P_C, MET)


def test_state_block_is_singular_at_hover():
    """At hover the quaternion's norm direction (and the heading) move no measurement.

    Away from level flight the norm direction does leak into the predicted acceleration,
    because ``model.rotation_matrix`` is not homogeneous in q; that is why the Schur variant
    regularises W_xx instead of assuming a fixed null space.
    """
    W = _gramian(hover_state(), hover_input(VEH))
    W_xx = W[:NX, :NX]
    norm_dir, yaw_dir = np.zeros(NX), np.zeros(NX)
    norm_dir[6], yaw_dir[9] = 1.0, 1.0
    for d in (norm_dir, yaw_dir):
        assert np.linalg.norm(W_xx @ d) < 1e-12 * np.linalg.norm(W_xx)
    tilted = hover_state()
    tilted[6:10] = [np.cos(0.25), np.sin(0.25), 0.0, 0.0]
    tilted[10:13] = [0.3, -0.2, 0.5]
    q = tilted[6:10]
    d = np.zeros(NX)
    d[6:10] = q
    W_xx = _gramian(tilted, hover_input(VEH))[:NX, :NX]
    assert d @ W_xx @ d > 1e-3


def test_window_function_size_and_input_checks():
    # speed budget of the planner: 200 windows per flight, inside a compiled graph
    assert ob.window_gramian_function(VEH, MET).n_instructions() < 4000
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f_a, h = ca.vertcat(x[1], u), x[0]
    with pytest.raises(ValueError, match="R_inv"):
        ob.generic_window_gramian(f_a, h, x, u, 0.1, 2, np.eye(2))
    with pytest.raises(ValueError, match="window_s"):
        ob.generic_window_gramian(f_a, h, x, u, 0.0, 2, np.eye(1))
    with pytest.raises(ValueError, match="order"):
        ob.generic_window_gramian(f_a, h, x, u, 0.1, -1, np.eye(1))
    # double integrator with a position sensor: [[H, H^2/2], [H^2/2, H^3/3]] / sigma^2 exactly at order 1
    W = np.array(ob.generic_window_gramian(f_a, h, x, u, 0.5, 1, np.eye(1) * 4.0)(np.zeros(2), 0.0))
    np.testing.assert_allclose(W, 4.0 * np.array([[0.5, 0.125], [0.125, 0.5**3 / 3]]), rtol=1e-14)
    with pytest.raises(ValueError, match="e2log_variant"):
        ob.parameter_information(np.eye(15), P_C, dataclasses.replace(MET, e2log_variant="full"))
