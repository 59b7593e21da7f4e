"""Monte-Carlo EKF evaluation of one flight (paper Sec. IV-B): seeded runs from perturbed parameter guesses."""

from __future__ import annotations

import logging
import time

import numpy as np

from cop_app.config import EstimationOptions, MetricOptions, VehicleParams
from cop_app.estimation.ekf import run_ekf
from cop_app.estimation.measurements import synthesize_measurements
from cop_app.estimation.results import EstimateHistory, EstimationResult

log = logging.getLogger(__name__)

INITIAL_STATE_STD = (1e-3, 1e-3, 1e-3, 1e-3)
"""Default initial std of (r [m], v [m/s], theta [rad], omega [rad/s]) in
:func:`evaluate_estimation`, where the initial state itself is the true one."""
MIN_PARAM_STD_REL = 1e-6
"""Floor of the initial relative parameter std (keeps P0 invertible when initial_spread = 0)."""


def initial_covariance(p_true: np.ndarray, spread: float) -> np.ndarray:
    """(14, 14) diagonal P0 of :func:`evaluate_estimation`: :data:`INITIAL_STATE_STD` on the states
    and std ``spread * p_true`` (floored at :data:`MIN_PARAM_STD_REL`) on (kf, km)."""
    std = np.concatenate(
        [np.repeat(INITIAL_STATE_STD, 3), max(spread, MIN_PARAM_STD_REL) * np.abs(np.asarray(p_true, float))]
    )
    return np.diag(std**2)


def evaluate_estimation(
    t: np.ndarray,
    x_true: np.ndarray,
    u_true: np.ndarray,
    p_true: np.ndarray,
    vehicle: VehicleParams,
    metrics: MetricOptions,
    options: EstimationOptions,
) -> EstimationResult:
    """``options.runs`` seeded EKF runs on one flight (paper Sec. IV-B; docs/DESIGN.md §8).

    Each run starts at the true initial state with the parameter guess
    ``p_true * (1 + U(-s, s))``, ``s = options.initial_spread``, and P0 of
    :func:`initial_covariance`; each run gets its own measurement noise. The generator
    ``numpy.random.default_rng(options.seed)`` draws the guesses first, then the noise.

    Args:
        t: (N+1,) s flight times (constant step).
        x_true: (N+1, 13) true states.
        u_true: (N, 4) or (N+1, 4) (rev/s)^2 true inputs (zero-order hold).
        p_true: (2,) true (kf, km) of the flight.
        vehicle, metrics, options: see :func:`run_ekf`.
    Returns:
        :class:`EstimationResult` (failed runs are NaN rows with their status).
    """
    start = time.perf_counter()
    p_true, x_true = np.asarray(p_true, float), np.asarray(x_true, float)
    rng = np.random.default_rng(options.seed)
    s, runs = options.initial_spread, options.runs
    guess_rel = rng.uniform(-s, s, size=(runs, 2))  # drawn before the noise
    meas = synthesize_measurements(t, x_true, u_true, p_true, vehicle, metrics, options, rng, runs=runs)
    x0 = _initial_guesses(x_true[0], p_true, guess_rel)
    hist = run_ekf(meas, x0, initial_covariance(p_true, s), vehicle, metrics, options)
    mean_p, mean_std = _mean_over_good_runs(hist, p_true, meas.t.size)
    ok = hist.ok
    return EstimationResult(
        relative_std=hist.p_std[:, -1] / p_true,
        relative_error=(hist.p_hat[:, -1] - p_true) / p_true,
        initial_relative_error=guess_rel,
        t=meas.t,
        kf_mean=mean_p[:, 0],
        km_mean=mean_p[:, 1],
        kf_rel_std_mean=mean_std[:, 0],
        km_rel_std_mean=mean_std[:, 1],
        status="ok" if ok.all() else ("failed" if not ok.any() else "partial"),
        run_status=hist.status,
        history=hist,
        options=options,
        wall_time_s=time.perf_counter() - start,
    )


def _initial_guesses(x0_true: np.ndarray, p_true: np.ndarray, guess_rel: np.ndarray) -> np.ndarray:
    """(runs, 15) priors: the true initial state (13,) and the parameters ``p_true * (1 + guess_rel)``."""
    x0 = np.tile(np.concatenate([x0_true, p_true]), (guess_rel.shape[0], 1))
    x0[:, 13:15] = p_true * (1 + guess_rel)
    return x0


def _mean_over_good_runs(hist: EstimateHistory, p_true: np.ndarray, n_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """((K+1, 2) mean estimate of (kf, km), (K+1, 2) mean relative std) over the runs that did not fail
    (NaN when all failed)."""
    ok = hist.ok
    with np.errstate(invalid="ignore"):
        mean_p = hist.p_hat[ok].mean(axis=0) if ok.any() else np.full((n_samples, 2), np.nan)
        mean_std = (hist.p_std[ok] / p_true).mean(axis=0) if ok.any() else np.full((n_samples, 2), np.nan)
    return mean_p, mean_std
