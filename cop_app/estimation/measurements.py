r"""Synthetic sensor data of a flight: rotor speeds, position, accelerometer and gyroscope with white noise."""

from __future__ import annotations

import logging

import numpy as np

from cop_app.config import EstimationOptions, MetricOptions, VehicleParams
from cop_app.core.model import NU, NX
from cop_app.estimation.results import Measurements

log = logging.getLogger(__name__)


def flight_step(t: np.ndarray) -> float:
    dt = np.diff(np.asarray(t, float))
    if dt.size == 0 or np.any(dt <= 0) or not np.allclose(dt, dt[0], rtol=1e-9, atol=1e-12):
        raise ValueError("t: expected increasing sample times with a constant step")
    return float(dt[0])


def substeps_per_sample(dt_s: float, rate_hz: float) -> int:
    ratio = 1.0 / (rate_hz * dt_s)
    m = round(ratio)
    if m < 1 or abs(ratio - m) > 1e-6 * max(1.0, ratio):
        raise ValueError(
            f"estimation.rate_hz: {rate_hz:g} Hz needs the flight step {dt_s:g} s to divide 1/rate; "
            f"1/(rate*dt) = {ratio:g} is not a positive integer"
        )
    return m


def synthesize_measurements(
    t: np.ndarray,
    x_true: np.ndarray,
    u_true: np.ndarray,
    p_true: np.ndarray,
    vehicle: VehicleParams,
    metrics: MetricOptions,
    options: EstimationOptions,
    rng: np.random.Generator,
    *,
    runs: int | None = None,
) -> Measurements:
    """Noisy rotor-speed, position, accelerometer and gyroscope data of a flight.

    The accelerometer reads the body-frame specific force :math:`(k_f \\sum u_i / m)\\, e_3` of the
    input applied at that instant (``u_true[k]``; at the final instant ``u_true[N]`` when given,
    else the last applied input), the gyroscope :math:`\\omega_B`, the position sensor ``r``; each
    with white Gaussian noise of :class:`MetricOptions` std. Rotor speeds
    ``sqrt(u) + N(0, rotor_noise_rev_s^2)`` are recorded at every flight instant.

    Args:
        t: (N+1,) s flight times, constant step dt with ``1/(rate_hz dt)`` an integer ``M``.
        x_true: (N+1, 13) true states (r, v, q wxyz, omega).
        u_true: (N, 4) or (N+1, 4) (rev/s)^2 inputs, zero-order hold over each step.
        p_true: (2,) true (kf, km).
        vehicle: vehicle (mass).
        metrics: sensor noise std (position_noise_m, accel_noise_m_s2, gyro_noise_rad_s).
        options: rate_hz, rotor_noise_rev_s.
        rng: random generator (consumed).
        runs: draw ``runs`` independent noise realisations along a leading axis (None: one, no axis).
    Returns:
        :class:`Measurements` with K = N // M samples after the first (a tail shorter than M is dropped).
        Negative inputs (outside any rotor's range) are clipped to 0 before the sensors see them.
    """
    t, x_true, u_true, p_true = _checked_arrays(t, x_true, u_true, p_true)
    dt, m, idx = _sample_grid(t, options.rate_hz)
    u_at = _applied_inputs(u_true, idx)
    f_body = _specific_force_body(p_true, u_at[idx], vehicle.mass_kg)
    noisy = _white_noise(rng, runs)  # drawn in this order: position, accelerometer, gyroscope, rotor speeds
    return Measurements(
        t=t[idx],
        position_m=noisy(x_true[idx, 0:3], metrics.position_noise_m),
        accel_body_m_s2=noisy(f_body, metrics.accel_noise_m_s2),
        gyro_rad_s=noisy(x_true[idx, 10:13], metrics.gyro_noise_rad_s),
        rotor_speed_rev_s=noisy(np.sqrt(u_at), options.rotor_noise_rev_s),
        flight_dt_s=dt,
        substeps=m,
        sample_index=idx,
    )


def _checked_arrays(t, x_true, u_true, p_true) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t, x_true, u_true, p_true) as float arrays of the shapes :func:`synthesize_measurements` takes."""
    t = np.asarray(t, float)
    x_true, u_true, p_true = np.asarray(x_true, float), np.asarray(u_true, float), np.asarray(p_true, float)
    n = t.size - 1
    if x_true.shape != (n + 1, NX) or u_true.shape not in ((n, NU), (n + 1, NU)) or p_true.shape != (2,):
        raise ValueError(
            f"expected x_true (N+1, 13), u_true (N, 4) or (N+1, 4), p_true (2,) with N = {n}; got "
            f"{x_true.shape}, {u_true.shape}, {p_true.shape}"
        )
    return t, x_true, u_true, p_true


def _white_noise(rng: np.random.Generator, runs: int | None):
    """``noisy(value, std)``: ``value`` plus N(0, std^2) noise, one realisation per run on a leading
    axis (none when ``runs`` is None), drawn from ``rng`` at each call."""
    shape = () if runs is None else (runs,)

    def noisy(value, std):
        return value + std * rng.standard_normal(shape + value.shape)

    return noisy


def _sample_grid(t: np.ndarray, rate_hz: float) -> tuple[float, int, np.ndarray]:
    """(flight step dt [s], flight steps per sample M, (K+1,) flight indices of the samples 0, M, ..., K M)."""
    n = t.size - 1
    dt = flight_step(t)
    m = substeps_per_sample(dt, rate_hz)
    k = n // m
    if k < 1:
        raise ValueError(f"t: the flight ({n} steps) is shorter than one estimation sample ({m} steps)")
    return dt, m, np.arange(k + 1) * m


def _applied_inputs(u_true: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(K M + 1, 4) (rev/s)^2 input applied at each flight instant up to the last sample, clipped at 0;
    the final instant's is ``u_true[K M]`` when given, else the last applied input."""
    km = int(idx[-1])
    u_at = np.vstack([u_true[:km], u_true[min(km, u_true.shape[0] - 1)]])
    return np.clip(u_at, 0.0, None)


def _specific_force_body(p_true: np.ndarray, u: np.ndarray, mass_kg: float) -> np.ndarray:
    """(K+1, 3) m/s^2 body-frame specific force (0, 0, k_f sum(u) / m) of the inputs ``u`` (K+1, 4)."""
    f_body = np.zeros((u.shape[0], 3))
    f_body[:, 2] = p_true[0] * u.sum(axis=1) / mass_kg
    return f_body


def augmented_truth(meas: Measurements, x_true: np.ndarray, p_true: np.ndarray) -> np.ndarray:
    """(K+1, 15) true augmented state at the samples of ``meas`` (for NEES and error plots)."""
    xs = np.asarray(x_true, float)[meas.sample_index]
    return np.concatenate([xs, np.broadcast_to(np.asarray(p_true, float), (xs.shape[0], 2))], axis=1)
