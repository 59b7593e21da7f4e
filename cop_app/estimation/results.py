"""Result objects of the estimation layer: measurements, the filter's history, a Monte-Carlo evaluation."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from cop_app.config import EstimationOptions
from cop_app.estimation.error_state import ERR_PARAMS, IDX_KF, IDX_KM

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Measurements:
    """Synthetic sensor data of one flight; arrays may carry a leading run axis ``B``.

    Attributes:
        t: (K+1,) s sample times (every ``substeps``-th flight instant).
        position_m: (..., K+1, 3) m position sensor, world frame.
        accel_body_m_s2: (..., K+1, 3) m/s^2 accelerometer specific force, body frame.
        gyro_rad_s: (..., K+1, 3) rad/s gyroscope, body frame.
        rotor_speed_rev_s: (..., K*substeps+1, 4) rev/s measured rotor speeds at every flight
            instant; row k measures the input applied from t_k on (the last row the final input).
        flight_dt_s: s flight (and RK4) step.
        substeps: flight steps per sample, ``1 / (rate_hz * flight_dt_s)``.
        sample_index: (K+1,) indices of the samples into the flight arrays.
    """

    t: np.ndarray
    position_m: np.ndarray
    accel_body_m_s2: np.ndarray
    gyro_rad_s: np.ndarray
    rotor_speed_rev_s: np.ndarray
    flight_dt_s: float
    substeps: int
    sample_index: np.ndarray

    @property
    def runs(self) -> int | None:
        """Number of runs on the leading axis, or None for a single run."""
        return self.position_m.shape[0] if self.position_m.ndim == 3 else None

    @property
    def u_meas(self) -> np.ndarray:
        """(..., K*substeps+1, 4) (rev/s)^2 squared measured rotor speeds (biased by +sigma_s^2)."""
        return self.rotor_speed_rev_s**2

    def select(self, run: int) -> Measurements:
        """The measurements of one run of a batch, without the run axis."""
        if self.runs is None:
            raise ValueError("select: these measurements have no run axis")
        return Measurements(
            t=self.t,
            position_m=self.position_m[run],
            accel_body_m_s2=self.accel_body_m_s2[run],
            gyro_rad_s=self.gyro_rad_s[run],
            rotor_speed_rev_s=self.rotor_speed_rev_s[run],
            flight_dt_s=self.flight_dt_s,
            substeps=self.substeps,
            sample_index=self.sample_index,
        )

    def z(self) -> np.ndarray:
        """(..., K+1, 9) stacked measurement vectors (position, accelerometer, gyroscope)."""
        return np.concatenate([self.position_m, self.accel_body_m_s2, self.gyro_rad_s], axis=-1)


@dataclass(frozen=True, eq=False)
class EstimateHistory:
    """EKF output; arrays carry a leading run axis ``B`` when the input did.

    Attributes:
        t: (K+1,) s sample times.
        x_hat: (..., K+1, 15) posterior augmented state (r, v, q wxyz, omega, kf, km), physical units.
        P_diag: (..., K+1, 14) diagonal of the posterior error-state covariance, physical units
            (m^2, (m/s)^2, rad^2, (rad/s)^2, kf^2, km^2).
        P: (..., 14, 14) final posterior error-state covariance, physical units.
        nees: (..., K+1) NEES against the truth (chi^2 with 14 dof), NaN when no truth was given.
        nis: (..., K+1) normalised innovation squared of the first update pass (chi^2 with 9 dof).
        status: (...,) 'ok', 'nan' or 'diverged' per run.
        failed_at: (...,) first sample index of the failure, -1 when ok.
        iterations: update passes per sample (1: EKF).
        backend: how the CasADi functions ran ('compiled-cached', 'compiled-built', 'virtual-machine').
        wall_time_s: s.
    """

    t: np.ndarray
    x_hat: np.ndarray
    P_diag: np.ndarray
    P: np.ndarray
    nees: np.ndarray
    nis: np.ndarray
    status: np.ndarray
    failed_at: np.ndarray
    iterations: int
    backend: str
    wall_time_s: float

    @property
    def p_hat(self) -> np.ndarray:
        """(..., K+1, 2) estimates of (kf, km)."""
        return self.x_hat[..., IDX_KF : IDX_KM + 1]

    @property
    def p_std(self) -> np.ndarray:
        """(..., K+1, 2) posterior std of (kf, km), physical units."""
        return np.sqrt(self.P_diag[..., ERR_PARAMS])

    @property
    def ok(self) -> np.ndarray:
        """(...,) bool, run finished without failure."""
        return self.status == "ok"


@dataclass(frozen=True, eq=False)
class EstimationResult:
    """Monte-Carlo EKF evaluation of one flight (paper Fig. ``estimation``).

    Attributes:
        relative_std: (runs, 2) final sqrt(P) / p_true of (kf, km) (the paper's metric).
        relative_error: (runs, 2) final signed (p_hat - p_true) / p_true.
        initial_relative_error: (runs, 2) signed initial guess error (p_0 - p_true) / p_true.
        t: (K+1,) s sample times.
        kf_mean, km_mean: (K+1,) mean estimates over the successful runs (NaN if none).
        kf_rel_std_mean, km_rel_std_mean: (K+1,) mean relative std over the successful runs.
        status: 'ok' (all runs ok), 'partial' (some failed) or 'failed' (all failed).
        run_status: (runs,) per-run status, see :class:`EstimateHistory`.
        history: the full batched :class:`EstimateHistory`.
        options: the options used.
        wall_time_s: s, measurement synthesis plus filtering.
    """

    relative_std: np.ndarray
    relative_error: np.ndarray
    initial_relative_error: np.ndarray
    t: np.ndarray
    kf_mean: np.ndarray
    km_mean: np.ndarray
    kf_rel_std_mean: np.ndarray
    km_rel_std_mean: np.ndarray
    status: str
    run_status: np.ndarray
    history: EstimateHistory
    options: EstimationOptions = field(repr=False)
    wall_time_s: float

    @property
    def median_relative_std(self) -> np.ndarray:
        """(2,) median over the successful runs of the final relative std of (kf, km)."""
        ok = self.run_status == "ok"
        return np.median(self.relative_std[ok], axis=0) if ok.any() else np.full(2, np.nan)
