"""Tests of ``cop_app.estimation.estimator`` (EKF on the augmented state, paper Sec. IV-B).

Oracles: central finite differences of the RK4 step (through ⊞/⊟) for the Jacobians F and G, an
independent NumPy RK4 of :func:`cop_app.core.model.dynamics_function`, the model's own
``specific_force_body``, chi-square bounds of the NEES (``scipy.stats.chi2``) on Monte-Carlo runs whose
initial errors are drawn from P0, and batched-equals-looped.

Flights: a closed-loop Lissajous flight of the Lee controller (:mod:`cop_app.core.controller`) with
zero-order-hold inputs (the "exciting" flight, x/y/z and yaw excited), and an exact hover with
constant hover input (the "hover-like" flight, where km is unobservable).
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2

from cop_app.benchmark.estimation import benchmark_estimation
from cop_app.config import ControllerGains, EstimationOptions, MetricOptions, VehicleParams
from cop_app.core.controller import controller_function
from cop_app.core.model import dynamics_function, hover_input, hover_state, specific_force_body
from cop_app.estimation import estimator as est
from cop_app.estimation.functions import ekf_functions

VEHICLE = VehicleParams()
METRICS = MetricOptions()
OPTIONS = EstimationOptions()
P_TRUE = VEHICLE.p_nominal
NEES_LO, NEES_HI = chi2.ppf(0.025, est.NE), chi2.ppf(0.975, est.NE)


# ----------------------------------------------------------------------------- flights
def _rk4_numpy(f: ca.Function, x: np.ndarray, u: np.ndarray, p: np.ndarray, dt: float) -> np.ndarray:
    def rhs(z):
        return np.asarray(f(z, u, p)).ravel()

    k1 = rhs(x)
    k2 = rhs(x + dt / 2 * k1)
    k3 = rhs(x + dt / 2 * k2)
    k4 = rhs(x + dt * k3)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def lissajous_flight(duration_s: float, dt_s: float = 0.01, yaw_amplitude: float = 0.6):
    """Closed-loop Lee flight along r_d = A (1 - cos w t) (starts at rest), yaw likewise; inputs held
    over each step (zero-order hold) and clipped to the rotor limits. Returns (t, x, u, p)."""
    x_s, u_s, p_s = ca.SX.sym("x", 13), ca.SX.sym("u", 4), ca.SX.sym("p", 2)
    f = dynamics_function(VEHICLE)
    k1 = f(x_s, u_s, p_s)
    k2 = f(x_s + dt_s / 2 * k1, u_s, p_s)
    k3 = f(x_s + dt_s / 2 * k2, u_s, p_s)
    k4 = f(x_s + dt_s * k3, u_s, p_s)
    step = ca.Function("rk4", [x_s, u_s, p_s], [x_s + dt_s / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
    ctrl = controller_function(VEHICLE, ControllerGains())
    amp = np.array([1.0, 0.8, 0.3, yaw_amplitude])
    w = 2 * np.pi * np.array([0.13, 0.21, 0.17, 0.11])
    n = int(round(duration_s / dt_s))
    t = np.arange(n + 1) * dt_s
    x = np.zeros((n + 1, 13))
    x[0] = hover_state()
    u = np.zeros((n, 4))
    xi = np.zeros(3)
    for k in range(n):
        s, c = np.sin(w * t[k]), np.cos(w * t[k])
        ref = np.concatenate([(amp * (1 - c))[:3], (amp * w * s)[:3], (amp * w**2 * c)[:3], [amp[3] * (1 - c[3])]])
        uk, xi_dot = ctrl(x[k], xi, ref, P_TRUE)
        u[k] = np.clip(np.asarray(uk).ravel(), VEHICLE.u_min, VEHICLE.u_max)
        xi = xi + dt_s * np.asarray(xi_dot).ravel()
        x[k + 1] = np.asarray(step(x[k], u[k], P_TRUE)).ravel()
    return t, x, u, P_TRUE


def hover_flight(duration_s: float, dt_s: float = 0.01):
    n = int(round(duration_s / dt_s))
    return np.arange(n + 1) * dt_s, np.tile(hover_state(), (n + 1, 1)), np.tile(hover_input(VEHICLE), (n, 1)), P_TRUE


@pytest.fixture(scope="module")
def exciting5():
    return lissajous_flight(5.0)


@pytest.fixture(scope="module")
def exciting20():
    return lissajous_flight(20.0)


def _monte_carlo(flight, runs: int, spread: float, seed: int, options: EstimationOptions = OPTIONS):
    """Runs whose initial estimate is the truth ⊞ a draw from P0 (the textbook NEES set-up)."""
    t, x, u, p = flight
    rng = np.random.default_rng(seed)
    meas = est.synthesize_measurements(t, x, u, p, VEHICLE, METRICS, options, rng, runs=runs)
    truth = est.augmented_truth(meas, x, p)
    P0 = est.initial_covariance(p, spread)
    x0 = est.boxplus(np.tile(truth[0], (runs, 1)), rng.standard_normal((runs, est.NE)) * np.sqrt(np.diag(P0)))
    return est.run_ekf(meas, x0, P0, VEHICLE, METRICS, options, x_true=truth), truth


# ----------------------------------------------------------------------------- building blocks
def test_flight_fixture_is_exciting_and_within_limits(exciting5):
    t, x, u, _ = exciting5
    assert np.all(u > VEHICLE.u_min) and np.all(u < VEHICLE.u_max)  # no clipping: inputs are the plant's
    assert np.ptp(x[:, 10:13], axis=0).min() > 0.05  # roll, pitch and yaw rates all move (rad/s)
    assert np.abs(x[:, 0:3]).max() < 3.0  # m, follows r_d (at most 2 A)


def test_measurements_shapes_and_accelerometer_oracle(exciting5):
    t, x, u, p = exciting5
    meas = est.synthesize_measurements(t, x, u, p, VEHICLE, METRICS, OPTIONS, np.random.default_rng(0))
    n = t.size - 1
    assert meas.substeps == 1 and meas.t.shape == (n + 1,) and meas.z().shape == (n + 1, 9)
    assert meas.rotor_speed_rev_s.shape == (n + 1, 4) and meas.runs is None
    clean = est.synthesize_measurements(
        t,
        x,
        u,
        p,
        VEHICLE,
        MetricOptions(position_noise_m=1e-6, accel_noise_m_s2=1e-6, gyro_noise_rad_s=1e-6),
        EstimationOptions(rotor_noise_rev_s=0.0),
        np.random.default_rng(0),
    )
    u_at = np.vstack([u, u[-1]])
    sf = ca.Function("sf", [s := ca.SX.sym("u", 4)], [specific_force_body(s, ca.DM(p), vehicle=VEHICLE)])
    oracle = np.asarray(sf.map(n + 1)(u_at.T)).T
    np.testing.assert_allclose(clean.accel_body_m_s2, oracle, atol=1e-5)
    np.testing.assert_allclose(clean.gyro_rad_s, x[:, 10:13], atol=1e-5)
    np.testing.assert_allclose(clean.rotor_speed_rev_s**2, u_at, rtol=1e-12)
    batch = est.synthesize_measurements(t, x, u, p, VEHICLE, METRICS, OPTIONS, np.random.default_rng(0), runs=3)
    assert batch.runs == 3 and batch.position_m.shape == (3, n + 1, 3)


def test_rate_subsampling_and_invalid_rate():
    t, x, u, p = lissajous_flight(1.0, dt_s=0.005)
    meas = est.synthesize_measurements(t, x, u, p, VEHICLE, METRICS, OPTIONS, np.random.default_rng(0))
    assert meas.substeps == 2 and meas.t.size == 101
    np.testing.assert_allclose(np.diff(meas.t), 0.01)
    with pytest.raises(ValueError, match="rate_hz"):
        est.synthesize_measurements(
            t, x, u, p, VEHICLE, METRICS, EstimationOptions(rate_hz=30.0), np.random.default_rng(0)
        )


@pytest.mark.parametrize("substeps", [1, 2])
def test_step_matches_numpy_rk4_and_jacobians_match_finite_differences(substeps):
    dt = 0.01
    step, _, _ = ekf_functions(VEHICLE, dt, substeps, tuple(P_TRUE), False)
    rng = np.random.default_rng(4)
    q = rng.normal(size=4)
    xa = np.concatenate([rng.normal(size=6), q / np.linalg.norm(q), rng.normal(size=3), [1.1, 0.9]])
    U = hover_input(VEHICLE)[None].repeat(substeps, 0).ravel() * (1 + 0.2 * rng.uniform(-1, 1, 4 * substeps))
    x_next, F, G = (np.asarray(o) for o in step(xa, U))
    # independent oracle: NumPy RK4 of the model with physical parameters
    x = xa[:13].copy()
    for k in range(substeps):
        x = _rk4_numpy(dynamics_function(VEHICLE), x, U[4 * k : 4 * k + 4], xa[13:] * P_TRUE, dt)
    np.testing.assert_allclose(x_next.ravel()[:13], np.r_[x[:6], x[6:10] / np.linalg.norm(x[6:10]), x[10:]], atol=1e-12)

    def phi(xa_in, U_in):
        return np.asarray(step(xa_in, U_in)[0]).ravel()

    base = phi(xa, U)
    h = 1e-6
    F_fd = np.column_stack(
        [
            (
                est.state_error(phi(est.boxplus(xa[None], h * e[None])[0], U), base)
                - est.state_error(phi(est.boxplus(xa[None], -h * e[None])[0], U), base)
            )
            / (2 * h)
            for e in np.eye(est.NE)
        ]
    )
    np.testing.assert_allclose(F, F_fd, atol=1e-6 * np.abs(F).max())
    hu = 1e-2  # (rev/s)^2
    G_fd = np.column_stack(
        [
            (est.state_error(phi(xa, U + hu * e), base) - est.state_error(phi(xa, U - hu * e), base)) / (2 * hu)
            for e in np.eye(4 * substeps)
        ]
    )
    np.testing.assert_allclose(G, G_fd, atol=1e-6 * np.abs(G).max())


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-0.05, 0.05), min_size=14, max_size=14), st.integers(0, 2**16))
def test_boxplus_boxminus_round_trip(delta, seed):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    xa = np.concatenate([rng.normal(size=6), q / np.linalg.norm(q), rng.normal(size=5)])
    d = np.asarray(delta)
    x2 = est.boxplus(xa[None], d[None])[0]
    assert abs(np.linalg.norm(x2[6:10]) - 1) < 1e-12
    e = est.state_error(x2, xa)
    np.testing.assert_allclose(e[[*range(6), *range(9, 14)]], d[[*range(6), *range(9, 14)]], atol=1e-12)
    # 2 vec(dq) with dq = (1, d/2)/|.|: equal to d up to the normalisation (second order)
    np.testing.assert_allclose(e[6:9], d[6:9] / np.sqrt(1 + np.sum(d[6:9] ** 2) / 4), atol=1e-12)


# ----------------------------------------------------------------------------- filter behaviour
def test_nees_consistency_exciting_flight(exciting5):
    """Parameters start at (essentially) the truth: initial errors are draws from P0 (1 % parameter std)."""
    hist, _ = _monte_carlo(exciting5, runs=20, spread=0.01, seed=11)
    assert np.all(hist.ok)
    inside = (hist.nees > NEES_LO) & (hist.nees < NEES_HI)
    assert inside.mean() >= 0.8
    # run-averaged NEES inside the bounds of chi2(runs * 14) / runs at most steps
    lo, hi = est.nees_bounds(runs=20)
    mean_nees = hist.nees.mean(axis=0)
    assert np.mean((mean_nees > lo) & (mean_nees < hi)) >= 0.8
    assert 0.8 * est.NE < hist.nees.mean() < 1.2 * est.NE
    assert 0.8 * est.NZ < hist.nis.mean() < 1.2 * est.NZ


def test_nees_consistency_hover():
    hist, _ = _monte_carlo(hover_flight(5.0), runs=20, spread=0.01, seed=12)
    assert np.all(hist.ok)
    assert np.mean((hist.nees > NEES_LO) & (hist.nees < NEES_HI)) >= 0.8


def test_state_error_bounded_with_parameters_at_truth(exciting5):
    t, x, u, p = exciting5
    meas = est.synthesize_measurements(t, x, u, p, VEHICLE, METRICS, OPTIONS, np.random.default_rng(2), runs=5)
    truth = est.augmented_truth(meas, x, p)
    hist = est.run_ekf(meas, truth[0], est.initial_covariance(p, 0.01), VEHICLE, METRICS, OPTIONS, x_true=truth)
    err = est.state_error(truth[None], hist.x_hat)  # (5, K+1, 14)
    assert np.abs(err[..., 0:3]).max() < 5 * METRICS.position_noise_m  # m
    assert np.abs(err[..., 3:6]).max() < 0.1  # m/s
    assert np.abs(err[..., 6:9]).max() < 0.02  # rad
    assert np.abs(err[..., 9:12]).max() < 5 * METRICS.gyro_noise_rad_s  # rad/s
    assert np.mean(np.abs(err) < 4 * np.sqrt(hist.P_diag)) > 0.99
    np.testing.assert_allclose(np.linalg.norm(hist.x_hat[..., 6:10], axis=-1), 1.0, atol=1e-12)


def test_parameters_converge_on_exciting_flight(exciting5):
    res = est.evaluate_estimation(*exciting5, VEHICLE, METRICS, OPTIONS)
    assert res.status == "ok" and res.relative_std.shape == (OPTIONS.runs, 2)
    improved = np.abs(res.relative_error) < np.abs(res.initial_relative_error)
    assert improved.mean(axis=0).min() >= 0.8  # kf and km each, most runs
    assert np.all(res.relative_std < OPTIONS.initial_spread)
    assert np.all(np.abs(res.relative_error) < 4 * res.relative_std + 1e-3)
    assert res.kf_mean.shape == res.t.shape and np.isfinite(res.km_mean).all()


def test_direction_exciting_beats_hover(exciting5):
    """km: strictly and by a wide margin. kf: the accelerometer measures kf sum(u) / m directly, so its
    std barely depends on the trajectory; only 'not worse' is asserted (see module docs)."""
    exc = est.evaluate_estimation(*exciting5, VEHICLE, METRICS, OPTIONS)
    hov = est.evaluate_estimation(*hover_flight(5.0), VEHICLE, METRICS, OPTIONS)
    assert exc.status == "ok"
    ok = hov.run_status == "ok"
    assert ok.any()
    std_exc, std_hov = np.median(exc.relative_std, axis=0), np.median(hov.relative_std[ok], axis=0)
    assert std_exc[1] < 0.5 * std_hov[1]
    assert std_exc[0] < 1.02 * std_hov[0]


def test_iterated_ekf_runs_and_is_at_least_as_consistent(exciting5):
    h1, truth = _monte_carlo(exciting5, runs=8, spread=0.01, seed=21)
    h3, _ = _monte_carlo(exciting5, runs=8, spread=0.01, seed=21, options=EstimationOptions(iterations=3))
    assert h3.iterations == 3 and np.all(h3.ok)

    def frac(h):
        return np.mean((h.nees > NEES_LO) & (h.nees < NEES_HI))

    assert frac(h3) >= frac(h1) - 0.01
    # the measurement model is linear in the error state: Gauss-Newton reproduces the EKF update
    np.testing.assert_allclose(h3.x_hat, h1.x_hat, rtol=0, atol=1e-9)


def test_seeded_runs_reproduce_exactly(exciting5):
    a = est.evaluate_estimation(*exciting5, VEHICLE, METRICS, OPTIONS)
    b = est.evaluate_estimation(*exciting5, VEHICLE, METRICS, OPTIONS)
    np.testing.assert_array_equal(a.relative_std, b.relative_std)
    np.testing.assert_array_equal(a.history.x_hat, b.history.x_hat)
    c = est.evaluate_estimation(*exciting5, VEHICLE, METRICS, EstimationOptions(seed=OPTIONS.seed + 1))
    assert not np.array_equal(a.relative_std, c.relative_std)


def test_batched_equals_looped_and_backends_agree(exciting5):
    t, x, u, p = exciting5
    n = 201
    flight = (t[:n], x[:n], u[: n - 1], p)
    meas = est.synthesize_measurements(*flight, VEHICLE, METRICS, OPTIONS, np.random.default_rng(5), runs=3)
    x0 = np.tile(np.concatenate([x[0], p]), (3, 1))
    x0[:, 13:15] *= [[1.2, 0.8], [0.9, 1.1], [1.0, 1.25]]
    P0 = est.initial_covariance(p, 0.3)
    batch = est.run_ekf(meas, x0, P0, VEHICLE, METRICS, OPTIONS)
    for b in range(3):
        single = meas.select(b)
        one = est.run_ekf(single, x0[b], P0, VEHICLE, METRICS, OPTIONS)
        assert one.x_hat.shape == (n, 15) and one.P.shape == (14, 14)
        np.testing.assert_allclose(one.x_hat, batch.x_hat[b], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(one.P_diag, batch.P_diag[b], rtol=1e-10, atol=1e-30)
    vm = est.run_ekf(meas, x0, P0, VEHICLE, METRICS, OPTIONS, compiled=False)
    assert vm.backend == "virtual-machine"
    np.testing.assert_allclose(vm.x_hat, batch.x_hat, rtol=1e-9, atol=1e-12)


def test_failures_are_statuses_not_exceptions(exciting5):
    t, x, u, p = exciting5
    meas = est.synthesize_measurements(t, x, u, p, VEHICLE, METRICS, OPTIONS, np.random.default_rng(6), runs=3)
    meas.gyro_rad_s[1, 40] = np.nan
    x0 = np.tile(np.concatenate([x[0], p]), (3, 1))
    x0[2, 14] = -p[1]  # non-positive km: diverged from the start
    hist = est.run_ekf(meas, x0, est.initial_covariance(p, 0.3), VEHICLE, METRICS, OPTIONS)
    assert list(hist.status) == ["ok", "nan", "diverged"]
    assert list(hist.failed_at) == [-1, 40, 0]
    assert np.isfinite(hist.x_hat[0]).all() and np.isnan(hist.x_hat[1, 40:]).all()
    assert np.isfinite(hist.x_hat[1, :40]).all()


def test_speed_ten_runs_twenty_seconds(exciting20):
    """Target: 10 runs x 20 s at 100 Hz in <= 2 s on this machine (bound loosened for shared cores)."""
    seconds = benchmark_estimation(*exciting20, VEHICLE, METRICS, OPTIONS, repeats=1)
    assert seconds < 5.0
    res = est.evaluate_estimation(*exciting20, VEHICLE, METRICS, OPTIONS)
    assert res.status == "ok" and res.history.x_hat.shape == (10, 2001, 15)


@pytest.mark.slow
def test_speed_virtual_machine_backend(exciting20):
    t, x, u, p = exciting20
    meas = est.synthesize_measurements(t, x, u, p, VEHICLE, METRICS, OPTIONS, np.random.default_rng(0), runs=10)
    start = time.perf_counter()
    hist = est.run_ekf(
        meas,
        np.tile(np.r_[x[0], p], (10, 1)),
        est.initial_covariance(p, 0.3),
        VEHICLE,
        METRICS,
        OPTIONS,
        compiled=False,
    )
    assert hist.backend == "virtual-machine" and np.all(hist.ok)
    assert time.perf_counter() - start < 10.0
