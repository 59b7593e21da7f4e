r"""Extended Kalman filter on the augmented quadrotor state (paper Sec. IV-B "Estimation Error";
docs/DESIGN.md §8).

The paper evaluates each trajectory with the iterated EKF of Böhm et al. (2021) on the rotor
coefficients ``p = (kf, km)``; its noise values are not published, so the defaults below (and in
:class:`~cop_app.config.MetricOptions`, :class:`~cop_app.config.EstimationOptions`) are ours.

**State.** The augmented state :math:`x_a = (r, v, q, \omega, k_f, k_m) \in \mathbb{R}^{15}` has
the dynamics of :func:`cop_app.core.model.dynamics` and constant parameters,
:math:`\dot x_a = f_a(x_a, u) = (f(x, u, p), 0, 0)`. The covariance lives on the 14-dimensional
*error state* (multiplicative attitude error, as in an MEKF)

.. math::
    \delta x = (\delta r, \delta v, \delta\theta, \delta\omega, \delta k_f, \delta k_m), \qquad
    x_a = \hat x_a \boxplus \delta x, \quad
    q = \hat q \otimes \frac{(1, \delta\theta / 2)}{\|(1, \delta\theta / 2)\|}

(all other components additive; :math:`\delta\theta` is the body-frame rotation error, rad), and
:math:`x_a \boxminus \hat x_a` is its inverse with :math:`\delta\theta = 2\,\mathrm{vec}(\hat q^{-1}
\otimes q)` (sign chosen so the scalar part is positive). The quaternion stays a unit quaternion
(renormalised after every propagation and update), and the covariance has no singular norm
direction, so NEES has :math:`\chi^2_{14}` statistics.

**Inputs.** Rotor speeds are measured, :math:`\tilde s = \sqrt{u} + n_s`,
:math:`n_s \sim N(0, \sigma_s^2)` (rev/s). The filter uses the unbiased squares
:math:`\tilde u = \tilde s^2 - \sigma_s^2` (:math:`E[\tilde s^2] = u + \sigma_s^2`), held constant
over each flight step (zero-order hold), with per-rotor variance
:math:`\Sigma_u = \mathrm{diag}(4 \tilde u \sigma_s^2 + 2 \sigma_s^4)`.

**Propagation** from sample :math:`j` to :math:`j + 1` (``M`` flight steps of RK4, inputs
:math:`\tilde U = (\tilde u_{jM}, \dots, \tilde u_{jM+M-1})`):

.. math::
    \hat x^-_{j+1} = \Phi(\hat x^+_j, \tilde U), \quad
    F = \frac{\partial\, \Phi(\hat x \boxplus \delta x, \tilde U) \boxminus \Phi(\hat x, \tilde U)}
             {\partial \delta x}\Big|_0, \quad
    G = \frac{\partial\, \Phi(\hat x, \tilde U + \delta U) \boxminus \Phi(\hat x, \tilde U)}
             {\partial \delta U}\Big|_0

.. math::
    P^-_{j+1} = F P^+_j F^\top + G \Sigma_U G^\top + Q_p\,\Delta t
                - F M_j G_1^\top - G_1 M_j^\top F^\top

(exact Jacobians of the discrete RK4 step by CasADi ``jacobian``). :math:`Q_p` is a tiny
random walk on the parameters (:data:`PARAM_RANDOM_WALK_REL`). :math:`M_j = K_j D_j \Sigma_{u,jM}`
is the cross-covariance between the posterior error at :math:`j` and the noise of the rotor
sample :math:`\tilde u_{jM}`, which the accelerometer model at :math:`j` *and* the first
propagation substep (Jacobian block :math:`G_1`) share; it is exact to first order, not a tuning
term.

**Update** at every sample with :math:`z = (r, a_B, \omega_B) + n \in \mathbb{R}^9`,
:math:`n \sim N(0, R)`, :math:`R = \mathrm{diag}(\sigma_r^2 I_3, \sigma_a^2 I_3, \sigma_g^2 I_3)`
and the model :math:`h(x_a, u) = (r, (k_f \sum u_i / m)\, e_3, \omega)` (docs/DESIGN.md §5). With
:math:`H = \partial h(\hat x^- \boxplus \delta)/\partial\delta`, :math:`D = \partial h / \partial u`
and :math:`\bar R = R + D \Sigma_u D^\top` (the rotor-speed noise seen through the accelerometer
model), the iterated EKF (Gauss-Newton on the update, ``options.iterations`` passes; one pass is
the EKF) is

.. math::
    K_i = P^- H_i^\top (H_i P^- H_i^\top + \bar R)^{-1}, \quad
    \delta_{i+1} = K_i \big(z - h(\hat x^- \boxplus \delta_i) + H_i \delta_i\big), \quad
    \delta_0 = 0,

.. math::
    \hat x^+ = \hat x^- \boxplus \delta, \qquad
    P^+ = (I - K H) P^- (I - K H)^\top + K \bar R K^\top \quad \text{(Joseph form)}.

:math:`D` (and so :math:`\bar R`) is evaluated at the prior. The attitude-chart reset after an
update (:math:`I - [\delta\theta/2]_\times`) is second order and omitted. Note that this
measurement model is *linear* in the error state, so the iterated update reproduces the EKF
update to round-off; the relinearisation is kept for other sensor sets and for the paper's IEKF.

**Consistency.** With :math:`e = x_a \boxminus \hat x_a`, the normalised estimation error squared
:math:`\epsilon = e^\top P^{-1} e` follows :math:`\chi^2_{14}` for a consistent filter.

**Sample timing.** The accelerometer sample at :math:`t_k` uses the input applied from :math:`t_k`
on (:math:`u_k`; at the final instant the last applied input, or :math:`u_N` when given) and the
rotor-speed sample :math:`\tilde u_k` of the same instant, which is also the input of the next
propagation step. That shared noise is the origin of :math:`M_j`.

**What to expect (measured, see ``tests/test_estimator.py``).**

* The accelerometer measures :math:`k_f \sum u_i / m` directly, so the final std of kf is set by
  the sensor and rotor noise and the mean thrust, and depends little on the trajectory (the
  exciting and the hover test flights differ by about 1 %). km is seen only through the yaw
  dynamics and depends strongly on the yaw excitation.
* Errors in variables: the noisy rotor speeds enter both the Jacobian :math:`F` (as regressor of km
  in the yaw dynamics) and the process noise, a correlation the EKF does not model (it is inherent
  to propagating with measured inputs). km is therefore biased toward zero, roughly by the factor
  :math:`\sigma_{\Delta u}^2 / \overline{\Delta u^2}` of yaw-input noise to yaw-input excitation. On
  the 20 s Lissajous test flight the mean final km error over 20 runs is -0.8 sigma (-0.5 %) when
  the runs start 1 % off and -1.0 sigma (-0.8 %) when they start 30 % off. With constant hover input and a 30 % initial
  spread km crosses zero within seconds in many runs (status ``diverged``); with a 1 % spread the
  filter stays consistent even in hover. kf is not affected measurably.
* A flight integrated with the controller inside the RK4 stages (not zero-order hold) is a small
  model mismatch; on the paper preset's flight (dt = 10 ms) the NEES stays consistent.

Internally the parameters are scaled by the vehicle's nominal values (so the covariance entries
are O(1) relative quantities); every input and output is in physical units. Every sample is
processed, including the first one (prior ``x0_guess`` at :math:`t_0`, then the update). All runs
of a Monte-Carlo batch advance together: one mapped CasADi call per time step for the RK4 step and
its Jacobians, one per update pass, and batched NumPy linear algebra.
"""

from __future__ import annotations

import logging
import time

import numpy as np
from scipy.stats import chi2

from cop_app.config import EstimationOptions, MetricOptions, VehicleParams
from cop_app.core.model import NU
from cop_app.estimation.error_state import ERR_PARAMS, NE, NXA, NZ, boxplus, state_error
from cop_app.estimation.functions import Mapped, ekf_functions
from cop_app.estimation.results import EstimateHistory, Measurements

log = logging.getLogger(__name__)

PARAM_RANDOM_WALK_REL = 1e-6
"""Default parameter random walk, relative to p per sqrt(s): Q_p = diag((1e-6 p)^2) per second
(keeps the parameter covariance from collapsing numerically; negligible over 20 s)."""

DIVERGENCE_FACTOR = 10.0
"""A run has diverged (status 'diverged') when kf or km leaves (0, factor * p_ref) or a diagonal entry of P
is not positive; NaN or inf anywhere gives status 'nan'. Large but finite errors are not failures: they
show in the estimates."""


def run_ekf(
    meas: Measurements,
    x0_guess: np.ndarray,
    P0: np.ndarray,
    vehicle: VehicleParams,
    metrics: MetricOptions,
    options: EstimationOptions,
    *,
    x_true: np.ndarray | None = None,
    p_ref: np.ndarray | None = None,
    compiled: bool = True,
) -> EstimateHistory:
    """(Iterated) EKF over all samples of ``meas``; runs on a leading axis advance together.

    Args:
        meas: measurements, optionally with a leading run axis B.
        x0_guess: (15,) or (B, 15) prior at t_0 (r m, v m/s, q wxyz, omega rad/s, kf, km).
        P0: (14, 14) or (B, 14, 14) prior error-state covariance, physical units (see module doc).
        vehicle: model constants (mass, inertia, arm).
        metrics: sensor noise std (R).
        options: rotor_noise_rev_s (input noise), iterations (1: EKF, >1: iterated EKF).
        x_true: optional (K+1, 15) or (B, K+1, 15) augmented truth at the samples, for the NEES
            (see :func:`augmented_truth`).
        p_ref: (2,) parameter scale used internally (default: the vehicle's nominal kf, km).
        compiled: use generated, compiled C (cached on disk) when a C compiler exists.
    Returns:
        :class:`EstimateHistory`; failures (NaN, divergence) are per-run statuses.
    """
    start = time.perf_counter()
    runs, batched = _batch_size(meas, x0_guess, P0, x_true)
    pr = np.asarray(vehicle.p_nominal if p_ref is None else p_ref, float)
    scale = np.concatenate([np.ones(NE - 2), pr])  # error state: physical = scale * internal
    n_samples, m = meas.t.size, meas.substeps
    z, x, P, truth, u_tilde, var_u = _internal_inputs(meas, x0_guess, P0, x_true, runs, pr, scale, options)
    R, Qp = _noise_covariances(metrics, m, meas.flight_dt_s)
    step_fn, meas_fn, backend = ekf_functions(vehicle, meas.flight_dt_s, m, (float(pr[0]), float(pr[1])), compiled)
    step, measure = Mapped(step_fn, runs), Mapped(meas_fn, runs)
    out = _History(runs, n_samples)
    x_safe, P_safe = x.copy(), P.copy()
    cross = np.zeros((runs, NE, NU))  # M_j = E[e+_j du_jM^T]

    for j in range(n_samples):
        if j > 0:  # propagation over M flight steps
            U = u_tilde[:, (j - 1) * m : j * m].reshape(runs, NU * m)
            VU = var_u[:, (j - 1) * m : j * m].reshape(runs, NU * m)
            x, P = _propagate(step, x, P, cross, U, VU, Qp)
        x, P, cross, out.nis[:, j] = _update(measure, x, P, z[:, j], u_tilde[:, j * m], var_u[:, j * m], R, options)
        x, P, cross = out.record(j, x, P, cross, x_safe, P_safe, None if truth is None else truth[:, j])

    return out.history(meas.t, pr, scale, batched, options.iterations, backend, time.perf_counter() - start)


def _noise_covariances(metrics: MetricOptions, substeps: int, flight_dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(R (9, 9): position, accelerometer, gyroscope noise variances; Qp (14, 14): the parameters'
    random walk over one sample interval of ``substeps`` flight steps, in the internal (scaled) units)."""
    R = np.diag(np.repeat([metrics.position_noise_m, metrics.accel_noise_m_s2, metrics.gyro_noise_rad_s], 3) ** 2)
    Qp = np.zeros((NE, NE))
    Qp[ERR_PARAMS, ERR_PARAMS] = np.eye(2) * PARAM_RANDOM_WALK_REL**2 * substeps * flight_dt_s
    return R, Qp


def _batch_size(meas: Measurements, x0_guess, P0, x_true) -> tuple[int, bool]:
    """(runs, batched): the run axis of whichever input has one (1, False when none does)."""
    shapes = [meas.runs, np.shape(x0_guess)[0] if np.ndim(x0_guess) == 2 else None]
    shapes.append(np.shape(P0)[0] if np.ndim(P0) == 3 else None)
    if x_true is not None and np.ndim(x_true) == 3:
        shapes.append(np.shape(x_true)[0])
    batched = any(n is not None for n in shapes)
    return next((n for n in shapes if n is not None), 1), batched


def _internal_inputs(meas, x0_guess, P0, x_true, runs: int, pr: np.ndarray, scale: np.ndarray, options):
    """Per-run arrays in the filter's internal units (parameters scaled by ``pr``): measurements z,
    prior x and P, the truth (or None), the unbiased squared rotor speeds and their variance."""

    def per_run(a, tail):
        return np.broadcast_to(np.asarray(a, float), (runs, *tail)).copy()

    n_samples = meas.t.size
    z = per_run(meas.z(), (n_samples, NZ))
    speeds = per_run(meas.rotor_speed_rev_s, meas.rotor_speed_rev_s.shape[-2:])
    x = per_run(x0_guess, (NXA,))
    x[:, 6:10] /= np.linalg.norm(x[:, 6:10], axis=1, keepdims=True)
    x[:, 13:15] /= pr
    P = per_run(P0, (NE, NE)) / np.outer(scale, scale)
    truth = None
    if x_true is not None:
        truth = per_run(x_true, (n_samples, NXA))
        truth[..., 13:15] /= pr
    # rotor-speed inputs: unbiased squares and their variance (module doc, "Inputs")
    sig_s = options.rotor_noise_rev_s
    u_tilde = np.clip(speeds**2 - sig_s**2, 0.0, None)  # (B, K*M+1, 4)
    var_u = 4 * u_tilde * sig_s**2 + 2 * sig_s**4
    return z, x, P, truth, u_tilde, var_u


def _propagate(step: Mapped, x, P, cross, U, VU, Qp) -> tuple[np.ndarray, np.ndarray]:
    """Prior (x, P) at the next sample (module doc, "Propagation")."""
    xn, Ft, Gt = step(x, U)
    x = xn[:, 0].copy()
    F, G = Ft.transpose(0, 2, 1), Gt.transpose(0, 2, 1)
    FMG = F @ cross @ Gt[:, :NU]
    return x, F @ P @ Ft + (G * VU[:, None, :]) @ Gt + Qp - FMG - FMG.transpose(0, 2, 1)


def _update(measure: Mapped, x, P, z_j, u_now, var_now, R, options: EstimationOptions):
    """Posterior (x, P), the cross-covariance M_j and the NIS of the first pass (module doc, "Update"):
    Gauss-Newton passes in the chart at the prior, noise model at the prior, Joseph form."""
    runs = x.shape[0]
    delta = np.zeros((runs, NE))
    for it in range(options.iterations):
        h, Ht, Dt = measure(x, delta, u_now)
        H = Ht.transpose(0, 2, 1)
        if it == 0:
            DS = Dt.transpose(0, 2, 1) * var_now[:, None, :]  # D Sigma_u, (B, 9, 4)
            Rbar = R + DS @ Dt
        y = z_j - h[:, 0]
        PHt = P @ Ht
        S = H @ PHt + Rbar
        K = np.linalg.solve(S, PHt.transpose(0, 2, 1)).transpose(0, 2, 1)
        if it == 0:
            nis = np.einsum("bi,bi->b", y, np.linalg.solve(S, y[..., None])[..., 0])
        delta = np.einsum("bij,bj->bi", K, y + np.einsum("bij,bj->bi", H, delta))
    A = np.eye(NE) - K @ H
    P = A @ P @ A.transpose(0, 2, 1) + K @ Rbar @ K.transpose(0, 2, 1)
    P = 0.5 * (P + P.transpose(0, 2, 1))
    return boxplus(x, delta), P, K @ DS, nis


class _History:
    """The filter's per-sample record; failed runs are frozen on a safe dummy state and stay NaN."""

    def __init__(self, runs: int, n_samples: int):
        self.x = np.full((runs, n_samples, NXA), np.nan)
        self.P_diag = np.full((runs, n_samples, NE), np.nan)
        self.nees = np.full((runs, n_samples), np.nan)
        self.nis = np.full((runs, n_samples), np.nan)
        self.status = np.full(runs, "ok", dtype="<U8")
        self.failed_at = np.full(runs, -1)
        self.alive = np.ones(runs, bool)
        self.P_final = np.full((runs, NE, NE), np.nan)

    def record(self, j: int, x, P, cross, x_safe, P_safe, truth_j):
        """Check sample ``j``'s posterior for failures (NaN, divergence), record the live runs; returns
        (x, P, cross) with the failed runs reset to the safe state."""
        alive = self.alive
        diag = np.diagonal(P, axis1=1, axis2=2)
        with np.errstate(invalid="ignore"):
            finite = np.isfinite(x).all(axis=1) & np.isfinite(P).all(axis=(1, 2))
            theta = x[:, 13:15]
            sane = ((theta > 0) & (theta < DIVERGENCE_FACTOR)).all(axis=1) & (diag > 0).all(axis=1)
        for bad, name in ((alive & ~finite, "nan"), (alive & finite & ~sane, "diverged")):
            self.status[bad], self.failed_at[bad] = name, j
        alive &= finite & sane
        if not alive.all():
            dead = ~alive
            x[dead], P[dead], cross[dead] = x_safe[dead], P_safe[dead], 0.0
            diag = np.diagonal(P, axis1=1, axis2=2)
            self.nis[dead, j] = np.nan
        self.x[alive, j] = x[alive]
        self.P_diag[alive, j] = diag[alive]
        self.P_final[alive] = P[alive]
        if truth_j is not None:
            e = state_error(truth_j, x)  # internal (scaled) units, like P
            self.nees[alive, j] = np.einsum("bi,bi->b", e, np.linalg.solve(P, e[..., None])[..., 0])[alive]
        return x, P, cross

    def history(self, t, pr, scale, batched: bool, iterations: int, backend: str, wall_time_s: float):
        """The :class:`EstimateHistory` in physical units (without the run axis unless ``batched``)."""
        self.x[..., 13:15] *= pr
        out = {
            "x_hat": self.x,
            "P_diag": self.P_diag * scale**2,
            "P": self.P_final * np.outer(scale, scale),
            "nees": self.nees,
            "nis": self.nis,
            "status": self.status,
            "failed_at": self.failed_at,
        }
        if not batched:
            out = {k: v[0] for k, v in out.items()}
        return EstimateHistory(t=t, iterations=iterations, backend=backend, wall_time_s=wall_time_s, **out)


def nees_bounds(dof: int = NE, confidence: float = 0.95, runs: int = 1) -> tuple[float, float]:
    """Two-sided chi-square bounds of the (run-averaged) NEES: chi2.ppf((1 -+ c)/2, runs dof) / runs."""
    a = (1 - confidence) / 2
    return float(chi2.ppf(a, runs * dof) / runs), float(chi2.ppf(1 - a, runs * dof) / runs)
