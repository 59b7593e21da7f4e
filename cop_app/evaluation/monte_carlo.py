r"""Evaluation of planned trajectories (paper Sec. IV-B; docs/DESIGN.md §8).

* **Tracking** (paper Fig. 4): per trajectory and perturbation level σ, ``evaluation.flights``
  closed-loop flights with the plant at :math:`p = p_c (1 + \delta)`, :math:`\delta \sim U(-\sigma,
  \sigma)` per component (or :math:`N(0, \sigma)`), controller at :math:`p_c`; metric: the
  positional mean integral error norm :math:`\frac1T \int_0^T \|r(t) - r_d(t)\| dt`.
  All flights of one level are one call of the compiled, batched function.
* **Estimation** (paper Fig. 5): a closed-loop flight at the true parameters, then
  ``estimation.runs`` EKF runs (:mod:`cop_app.estimation.estimator`) with initial guesses
  :math:`p (1 + U(-0.3, 0.3))`; metric: final relative standard deviation of kf and km.

Results are plain dataclasses with a status; a diverging flight is counted and reported, not
raised.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from cop_app.config import Preset
from cop_app.core.flight import get_flight
from cop_app.estimation import estimator

DIVERGED_ERROR_M = 10.0
"""A flight whose position error exceeds this (or is not finite) counts as diverged."""


@dataclass
class TrackingResult:
    """Monte-Carlo tracking errors of one trajectory at one perturbation level."""

    level: float
    distribution: str
    errors: np.ndarray
    """(M,) m: positional mean integral error norm per flight (NaN where diverged)."""
    max_errors: np.ndarray
    """(M,) m: largest position error per flight."""
    perturbations: np.ndarray
    """(M, 2): relative perturbation delta of (kf, km)."""
    diverged: int
    status: str
    wall_time_s: float

    def to_payload(self) -> dict:
        return dict(self.__dict__)


def perturbations(preset: Preset, level: float, *, seed: int | None = None, distribution: str | None = None):
    """(M, 2) seeded relative perturbations δ of (kf, km) for one level."""
    ev = preset.evaluation
    dist = distribution or ev.distribution
    # one independent, reproducible stream per (seed, level)
    rng = np.random.default_rng([ev.seed if seed is None else seed, int(round(level * 1e6))])
    shape = (ev.flights, 2)
    if dist == "uniform":
        return rng.uniform(-level, level, shape)
    if dist == "normal":
        return rng.normal(0.0, level, shape)
    raise ValueError(f"evaluation.distribution: {dist!r} is not allowed; expected 'uniform' or 'normal'")


def tracking(preset: Preset, z, target, level: float, *, seed=None, distribution=None) -> TrackingResult:
    """Tracking errors of trajectory z at perturbation level σ (fraction, e.g. 0.01)."""
    t0 = time.perf_counter()
    flight = get_flight(preset)
    delta = perturbations(preset, level, seed=seed, distribution=distribution)
    P = (preset.vehicle.p_nominal[None, :] * (1.0 + delta)).T
    out = flight.perturbed(
        np.asarray(z, float), np.asarray(preset.trajectory.start, float), np.asarray(target, float), P
    )
    bad = ~np.isfinite(out["mean_error"]) | ~(out["max_error"] < DIVERGED_ERROR_M)
    errors = np.where(bad, np.nan, out["mean_error"])
    n_bad = int(bad.sum())
    status = "ok" if n_bad == 0 else ("failed" if n_bad == errors.size else "partial")
    return TrackingResult(
        level=float(level),
        distribution=distribution or preset.evaluation.distribution,
        errors=errors,
        max_errors=out["max_error"],
        perturbations=delta,
        diverged=n_bad,
        status=status,
        wall_time_s=time.perf_counter() - t0,
    )


def true_flight(preset: Preset, z, target, p_true=None) -> dict[str, np.ndarray]:
    """One closed-loop flight at the true parameters (default: nominal), full states."""
    flight = get_flight(preset)
    p = preset.vehicle.p_nominal if p_true is None else np.asarray(p_true, float)
    return flight.flight(np.asarray(z, float), np.asarray(preset.trajectory.start, float), np.asarray(target, float), p)


def estimation(preset: Preset, z, target, p_true=None) -> estimator.EstimationResult:
    """EKF evaluation of trajectory z: ``estimation.runs`` runs on the flight at ``p_true``."""
    p = preset.vehicle.p_nominal if p_true is None else np.asarray(p_true, float)
    fl = true_flight(preset, z, target, p)
    x_true = fl["Z"][0:13].T
    u_true = fl["U"].T
    return estimator.evaluate_estimation(fl["t"], x_true, u_true, p, preset.vehicle, preset.metrics, preset.estimation)


def summary(preset: Preset, z, target) -> dict:
    """Tracking at every preset level and estimation, as one storable payload."""
    out: dict = {"tracking": {}, "estimation": None}
    for level in preset.evaluation.levels:
        out["tracking"][f"{level:g}"] = tracking(preset, z, target, level).to_payload()
    est = estimation(preset, z, target)
    out["estimation"] = {
        "relative_std": est.relative_std,
        "relative_error": est.relative_error,
        "status": est.status,
        "run_status": np.asarray(est.run_status, dtype=str),
        "t": est.t,
        "kf_mean": est.kf_mean,
        "km_mean": est.km_mean,
        "kf_rel_std_mean": est.kf_rel_std_mean,
        "km_rel_std_mean": est.km_rel_std_mean,
        "wall_time_s": est.wall_time_s,
    }
    return out
