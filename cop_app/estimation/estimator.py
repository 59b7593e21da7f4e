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

import functools
import hashlib
import json
import logging
import math
import os
import shutil
import subprocess
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np
import platformdirs
from scipy.stats import chi2

from cop_app.config import MODEL_VERSION, EstimationOptions, MetricOptions, VehicleParams
from cop_app.core.flight import DEFAULT_CFLAGS, _compile_one, _library_intact
from cop_app.core.model import NU, NX, dynamics, quat_multiply, specific_force_body

NXA = NX + 2
"""Augmented state (r, v, q wxyz, omega, kf, km): 15."""
NE = NXA - 1
"""Error state (dr, dv, dtheta, domega, dkf, dkm): 14."""
NZ = 9
"""Measurement: position (3) m, accelerometer (3) m/s^2, gyroscope (3) rad/s."""
IDX_KF = 13
"""Index of kf in the augmented state (and IDX_KF - 1 = 12 in the error state)."""
IDX_KM = 14
"""Index of km in the augmented state (and IDX_KM - 1 = 13 in the error state)."""
ERR_PARAMS = slice(12, 14)
"""Slice of (kf, km) in the error state / covariance."""

PARAM_RANDOM_WALK_REL = 1e-6
"""Default parameter random walk, relative to p per sqrt(s): Q_p = diag((1e-6 p)^2) per second
(keeps the parameter covariance from collapsing numerically; negligible over 20 s)."""
INITIAL_STATE_STD = (1e-3, 1e-3, 1e-3, 1e-3)
"""Default initial std of (r [m], v [m/s], theta [rad], omega [rad/s]) in
:func:`evaluate_estimation`, where the initial state itself is the true one."""
MIN_PARAM_STD_REL = 1e-6
"""Floor of the initial relative parameter std (keeps P0 invertible when initial_spread = 0)."""
DIVERGENCE_FACTOR = 10.0
"""A run has diverged (status 'diverged') when kf or km leaves (0, factor * p_ref) or a diagonal entry of P
is not positive; NaN or inf anywhere gives status 'nan'. Large but finite errors are not failures: they
show in the estimates."""

_ESTIMATOR_VERSION = "cop-ekf-1"
"""Bumped whenever the generated EKF functions change; part of the compiled-library key."""

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- results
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


# ----------------------------------------------------------------------------- error-state algebra
def _boxplus(xa, dx):
    """Symbolic x_a ⊞ dx: (15,) ⊞ (14,) -> (15,), unit quaternion."""
    dq = ca.vertcat(1, dx[6:9] / 2)
    q = quat_multiply(xa[6:10], dq / ca.norm_2(dq))
    return ca.vertcat(xa[0:6] + dx[0:6], q, xa[10:15] + dx[9:14])


def _boxminus(xa, xb):
    """Symbolic x_a ⊟ x_b (14,), for x_a close to x_b (scalar part of q_b^-1 ⊗ q_a positive)."""
    qb_inv = ca.vertcat(xb[6], -xb[7:10])
    dq = quat_multiply(qb_inv, xa[6:10])
    return ca.vertcat(xa[0:6] - xb[0:6], 2 * dq[1:4], xa[10:15] - xb[10:15])


def state_error(x_true: np.ndarray, x_hat: np.ndarray) -> np.ndarray:
    """Error state e = x_true ⊟ x_hat.

    Args:
        x_true: (..., 15) augmented true state (r, v, q wxyz, omega, kf, km).
        x_hat: (..., 15) estimate, broadcastable against ``x_true``.
    Returns:
        (..., 14) (dr m, dv m/s, dtheta rad (body frame), domega rad/s, dkf, dkm).
    """
    x_true, x_hat = np.broadcast_arrays(np.asarray(x_true, float), np.asarray(x_hat, float))
    qh, qt = x_hat[..., 6:10], x_true[..., 6:10]
    w1, v1 = qh[..., :1], -qh[..., 1:]
    w2, v2 = qt[..., :1], qt[..., 1:]
    w = w1 * w2 - np.sum(v1 * v2, axis=-1, keepdims=True)
    vec = w1 * v2 + w2 * v1 + np.cross(v1, v2)
    dtheta = 2 * np.where(w < 0, -vec, vec)
    return np.concatenate([x_true[..., 0:6] - x_hat[..., 0:6], dtheta, x_true[..., 10:15] - x_hat[..., 10:15]], axis=-1)


# ----------------------------------------------------------------------------- CasADi functions
def _augmented_rhs(xa, u, p_ref: np.ndarray, vehicle: VehicleParams):
    """x_a_dot (15,) with scaled parameters theta = p / p_ref in x_a[13:15]."""
    p = xa[13:15] * ca.DM(p_ref)
    return ca.vertcat(dynamics(xa[0:NX], u, p, vehicle=vehicle), ca.DM.zeros(2, 1))


def _rk4(xa, u, h: float, p_ref: np.ndarray, vehicle: VehicleParams):
    k1 = _augmented_rhs(xa, u, p_ref, vehicle)
    k2 = _augmented_rhs(xa + h / 2 * k1, u, p_ref, vehicle)
    k3 = _augmented_rhs(xa + h / 2 * k2, u, p_ref, vehicle)
    k4 = _augmented_rhs(xa + h * k3, u, p_ref, vehicle)
    return xa + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def _symbolic_functions(vehicle: VehicleParams, dt_s: float, substeps: int, p_ref: tuple[float, float]):
    """Step ``(xa[15], U[4M]) -> (xa_next[15] (q normalised), F[14,14], G[14,4M])`` and measurement
    ``(xa[15], dx[14], u[4]) -> (h[9], H[9,14], D[9,4])``, both with scaled parameters, dense outputs."""
    pr = np.asarray(p_ref)
    xa, U = ca.SX.sym("xa", NXA), ca.SX.sym("U", NU * substeps)
    dx, dU = ca.SX.sym("dx", NE), ca.SX.sym("dU", NU * substeps)

    def propagate(x0, inputs):
        x = x0
        for k in range(substeps):
            x = _rk4(x, inputs[NU * k : NU * (k + 1)], dt_s, pr, vehicle)
        return x

    x_nom = propagate(xa, U)
    err = _boxminus(propagate(_boxplus(xa, dx), U + dU), x_nom)
    zero = ca.DM.zeros(NE + NU * substeps, 1)
    jac = ca.densify(ca.substitute(ca.jacobian(err, ca.vertcat(dx, dU)), ca.vertcat(dx, dU), zero))
    x_next = ca.vertcat(x_nom[0:6], x_nom[6:10] / ca.norm_2(x_nom[6:10]), x_nom[10:15])
    step = ca.Function("ekf_step", [xa, U], [x_next, jac[:, :NE], jac[:, NE:]], ["xa", "U"], ["xa_next", "F", "G"])

    u = ca.SX.sym("u", NU)
    xp = _boxplus(xa, dx)
    h = ca.vertcat(xp[0:3], specific_force_body(u, xp[13:15] * ca.DM(pr), vehicle=vehicle), xp[10:13])
    H, D = ca.densify(ca.jacobian(h, dx)), ca.densify(ca.jacobian(h, u))
    meas = ca.Function("ekf_meas", [xa, dx, u], [h, H, D], ["xa", "dx", "u"], ["h", "H", "D"])
    return step, meas


def cache_dir() -> Path:
    """Compiled-library cache, shared with :mod:`cop_app.core.flight`: ``$COP_STUDIO_CACHE`` or the user cache."""
    env = os.environ.get("COP_STUDIO_CACHE")
    return Path(env) if env else platformdirs.user_cache_path("cop-studio") / "casadi"


def _source_hash() -> str:
    """Hash of the modules that shape the EKF's expression graph: an edit never reuses a stale library."""
    from cop_app.core import model

    h = hashlib.sha256()
    for path in (Path(__file__), Path(model.__file__)):
        h.update(path.resolve().read_bytes())
    return h.hexdigest()[:16]


def _library_key(vehicle: VehicleParams, dt_s: float, substeps: int, p_ref: tuple[float, float]) -> str:
    """Cache key of the compiled EKF: model and estimator versions, their source, the compiler flags
    (``COP_STUDIO_CFLAGS``, as for the flight libraries), the vehicle and the time step."""
    flags = os.environ.get("COP_STUDIO_CFLAGS", DEFAULT_CFLAGS)
    blob = json.dumps(
        [MODEL_VERSION, _ESTIMATOR_VERSION, _source_hash(), flags, asdict(vehicle), dt_s, substeps, p_ref],
        default=float,
    )
    return "ekf" + hashlib.sha256(blob.encode()).hexdigest()[:16]


@functools.lru_cache(maxsize=16)
def _functions(vehicle: VehicleParams, dt_s: float, substeps: int, p_ref: tuple[float, float], compiled: bool):
    """(step, meas, mode): compiled C from the on-disk cache (built once, about 1 s) when ``compiled``
    and a C compiler exist, else CasADi's virtual machine (the whole filter about 2x slower).

    The libraries are built, checksummed and verified exactly like the flight libraries
    (:mod:`cop_app.core.flight`: same compiler flags, a SHA-256 sidecar checked before ``dlopen``, so a
    truncated file is rebuilt instead of killing the process with SIGBUS)."""
    if compiled:
        key = _library_key(vehicle, dt_s, substeps, p_ref)
        directory = cache_dir()
        libs = {n: directory / f"cop_{key}_{n}.so" for n in ("ekf_step", "ekf_meas")}
        for attempt in ("cached", "built"):
            try:
                if attempt == "built":
                    if shutil.which(os.environ.get("CC", "cc")) is None:
                        break
                    directory.mkdir(parents=True, exist_ok=True)
                    for fn in _symbolic_functions(vehicle, dt_s, substeps, p_ref):
                        _compile_one(fn, key, directory)
                if all(_library_intact(lib) for lib in libs.values()):
                    step = ca.external("ekf_step", str(libs["ekf_step"]))
                    meas = ca.external("ekf_meas", str(libs["ekf_meas"]))
                    return step, meas, f"compiled-{attempt}"
            except (subprocess.SubprocessError, OSError, RuntimeError) as exc:
                log.warning("EKF library %s unusable (%s)", libs["ekf_step"], exc)
    step, meas = _symbolic_functions(vehicle, dt_s, substeps, p_ref)
    return step, meas, "virtual-machine"


class _Mapped:
    """A CasADi function mapped over ``runs``, evaluated in place on C-ordered NumPy buffers.

    A (runs, n) C-ordered array is CasADi's column-major (n, runs) input; a matrix output (r, c)
    per run lands as its transpose in a (runs, c, r) array.
    """

    def __init__(self, fn: ca.Function, runs: int):
        mapped = fn.map(runs)
        self.args = [np.zeros((runs, fn.size1_in(i) * fn.size2_in(i))) for i in range(fn.n_in())]
        self.res = [np.zeros((runs, fn.size2_out(i), fn.size1_out(i))) for i in range(fn.n_out())]
        self._buf, self._eval = mapped.buffer()
        for i, a in enumerate(self.args):
            self._buf.set_arg(i, memoryview(a))
        for i, r in enumerate(self.res):
            self._buf.set_res(i, memoryview(r))

    def __call__(self, *inputs: np.ndarray) -> list[np.ndarray]:
        for a, x in zip(self.args, inputs, strict=True):
            a[...] = x
        self._eval()
        return self.res


# ----------------------------------------------------------------------------- measurements
def _flight_step(t: np.ndarray) -> float:
    dt = np.diff(np.asarray(t, float))
    if dt.size == 0 or np.any(dt <= 0) or not np.allclose(dt, dt[0], rtol=1e-9, atol=1e-12):
        raise ValueError("t: expected increasing sample times with a constant step")
    return float(dt[0])


def _substeps(dt_s: float, rate_hz: float) -> int:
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
    t = np.asarray(t, float)
    x_true, u_true, p_true = np.asarray(x_true, float), np.asarray(u_true, float), np.asarray(p_true, float)
    n = t.size - 1
    if x_true.shape != (n + 1, NX) or u_true.shape not in ((n, NU), (n + 1, NU)) or p_true.shape != (2,):
        raise ValueError(
            f"expected x_true (N+1, 13), u_true (N, 4) or (N+1, 4), p_true (2,) with N = {n}; got "
            f"{x_true.shape}, {u_true.shape}, {p_true.shape}"
        )
    dt = _flight_step(t)
    m = _substeps(dt, options.rate_hz)
    k = n // m
    if k < 1:
        raise ValueError(f"t: the flight ({n} steps) is shorter than one estimation sample ({m} steps)")
    idx = np.arange(k + 1) * m
    u_at = np.vstack([u_true[: k * m], u_true[min(k * m, u_true.shape[0] - 1)]])  # (K*M+1, 4)
    u_at = np.clip(u_at, 0.0, None)
    thrust_acc = p_true[0] * u_at[idx].sum(axis=1) / vehicle.mass_kg
    f_body = np.zeros((k + 1, 3))
    f_body[:, 2] = thrust_acc
    shape = () if runs is None else (runs,)

    def noisy(value, std):
        return value + std * rng.standard_normal(shape + value.shape)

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


# ----------------------------------------------------------------------------- filter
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
    shapes = [meas.runs, np.shape(x0_guess)[0] if np.ndim(x0_guess) == 2 else None]
    shapes.append(np.shape(P0)[0] if np.ndim(P0) == 3 else None)
    if x_true is not None and np.ndim(x_true) == 3:
        shapes.append(np.shape(x_true)[0])
    batched = any(n is not None for n in shapes)
    runs = next((n for n in shapes if n is not None), 1)
    pr = np.asarray(vehicle.p_nominal if p_ref is None else p_ref, float)
    scale = np.concatenate([np.ones(NE - 2), pr])  # error state: physical = scale * internal
    n_samples, m = meas.t.size, meas.substeps

    def per_run(a, tail):
        return np.broadcast_to(np.asarray(a, float), (runs, *tail)).copy()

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
    R = np.diag(np.repeat([metrics.position_noise_m, metrics.accel_noise_m_s2, metrics.gyro_noise_rad_s], 3) ** 2)
    Qp = np.zeros((NE, NE))
    Qp[ERR_PARAMS, ERR_PARAMS] = np.eye(2) * PARAM_RANDOM_WALK_REL**2 * m * meas.flight_dt_s
    step_fn, meas_fn, backend = _functions(vehicle, meas.flight_dt_s, m, (float(pr[0]), float(pr[1])), compiled)
    step, measure = _Mapped(step_fn, runs), _Mapped(meas_fn, runs)
    eye = np.eye(NE)

    x_hist = np.full((runs, n_samples, NXA), np.nan)
    pd_hist = np.full((runs, n_samples, NE), np.nan)
    nees = np.full((runs, n_samples), np.nan)
    nis = np.full((runs, n_samples), np.nan)
    status = np.full(runs, "ok", dtype="<U8")
    failed_at = np.full(runs, -1)
    alive = np.ones(runs, bool)
    x_safe, P_safe = x.copy(), P.copy()
    P_final = np.full((runs, NE, NE), np.nan)
    cross = np.zeros((runs, NE, NU))  # M_j = E[e+_j du_jM^T]

    for j in range(n_samples):
        if j > 0:  # propagation over M flight steps
            U = u_tilde[:, (j - 1) * m : j * m].reshape(runs, NU * m)
            VU = var_u[:, (j - 1) * m : j * m].reshape(runs, NU * m)
            xn, Ft, Gt = step(x, U)
            x = xn[:, 0].copy()
            F, G = Ft.transpose(0, 2, 1), Gt.transpose(0, 2, 1)
            FMG = F @ cross @ Gt[:, :NU]
            P = F @ P @ Ft + (G * VU[:, None, :]) @ Gt + Qp - FMG - FMG.transpose(0, 2, 1)
        # update: Gauss-Newton passes in the chart at the prior, noise model at the prior
        u_now, var_now = u_tilde[:, j * m], var_u[:, j * m]
        delta = np.zeros((runs, NE))
        for it in range(options.iterations):
            h, Ht, Dt = measure(x, delta, u_now)
            H = Ht.transpose(0, 2, 1)
            if it == 0:
                DS = Dt.transpose(0, 2, 1) * var_now[:, None, :]  # D Sigma_u, (B, 9, 4)
                Rbar = R + DS @ Dt
            y = z[:, j] - h[:, 0]
            PHt = P @ Ht
            S = H @ PHt + Rbar
            K = np.linalg.solve(S, PHt.transpose(0, 2, 1)).transpose(0, 2, 1)
            if it == 0:
                nis[:, j] = np.einsum("bi,bi->b", y, np.linalg.solve(S, y[..., None])[..., 0])
            delta = np.einsum("bij,bj->bi", K, y + np.einsum("bij,bj->bi", H, delta))
        A = eye - K @ H
        P = A @ P @ A.transpose(0, 2, 1) + K @ Rbar @ K.transpose(0, 2, 1)
        P = 0.5 * (P + P.transpose(0, 2, 1))
        cross = K @ DS
        x = boxplus(x, delta)

        # failures: the run is frozen on a safe dummy state and its history stays NaN
        diag = np.diagonal(P, axis1=1, axis2=2)
        with np.errstate(invalid="ignore"):
            finite = np.isfinite(x).all(axis=1) & np.isfinite(P).all(axis=(1, 2))
            theta = x[:, 13:15]
            sane = ((theta > 0) & (theta < DIVERGENCE_FACTOR)).all(axis=1) & (diag > 0).all(axis=1)
        for bad, name in ((alive & ~finite, "nan"), (alive & finite & ~sane, "diverged")):
            status[bad], failed_at[bad] = name, j
        alive &= finite & sane
        if not alive.all():
            dead = ~alive
            x[dead], P[dead], cross[dead] = x_safe[dead], P_safe[dead], 0.0
            diag = np.diagonal(P, axis1=1, axis2=2)
            nis[dead, j] = np.nan
        x_hist[alive, j] = x[alive]
        pd_hist[alive, j] = diag[alive]
        P_final[alive] = P[alive]
        if truth is not None:
            e = state_error(truth[:, j], x)  # internal (scaled) units, like P
            nees[alive, j] = np.einsum("bi,bi->b", e, np.linalg.solve(P, e[..., None])[..., 0])[alive]

    x_hist[..., 13:15] *= pr
    out = {
        "x_hat": x_hist,
        "P_diag": pd_hist * scale**2,
        "P": P_final * np.outer(scale, scale),
        "nees": nees,
        "nis": nis,
        "status": status,
        "failed_at": failed_at,
    }
    if not batched:
        out = {k: v[0] for k, v in out.items()}
    return EstimateHistory(
        t=meas.t, iterations=options.iterations, backend=backend, wall_time_s=time.perf_counter() - start, **out
    )


def boxplus(x: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """x ⊞ dx of the module docs (NumPy twin of the symbolic ``_boxplus``).

    Args:
        x: (B, 15) augmented states (r, v, q wxyz, omega, kf, km).
        dx: (B, 14) error states (dr m, dv m/s, dtheta rad body frame, domega rad/s, dkf, dkm).
    Returns:
        (B, 15) with a unit quaternion.
    """
    out = x.copy()
    out[:, 0:6] += dx[:, 0:6]
    out[:, 10:15] += dx[:, 9:14]
    dq = np.concatenate([np.ones((x.shape[0], 1)), dx[:, 6:9] / 2], axis=1)
    q, p = x[:, 6:10], dq
    w = q[:, 0] * p[:, 0] - np.sum(q[:, 1:] * p[:, 1:], axis=1)
    v = q[:, :1] * p[:, 1:] + p[:, :1] * q[:, 1:] + np.cross(q[:, 1:], p[:, 1:])
    qn = np.concatenate([w[:, None], v], axis=1)
    out[:, 6:10] = qn / np.linalg.norm(qn, axis=1, keepdims=True)
    return out


def augmented_truth(meas: Measurements, x_true: np.ndarray, p_true: np.ndarray) -> np.ndarray:
    """(K+1, 15) true augmented state at the samples of ``meas`` (for NEES and error plots)."""
    xs = np.asarray(x_true, float)[meas.sample_index]
    return np.concatenate([xs, np.broadcast_to(np.asarray(p_true, float), (xs.shape[0], 2))], axis=1)


def nees_bounds(dof: int = NE, confidence: float = 0.95, runs: int = 1) -> tuple[float, float]:
    """Two-sided chi-square bounds of the (run-averaged) NEES: chi2.ppf((1 -+ c)/2, runs dof) / runs."""
    a = (1 - confidence) / 2
    return float(chi2.ppf(a, runs * dof) / runs), float(chi2.ppf(1 - a, runs * dof) / runs)


# ----------------------------------------------------------------------------- evaluation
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
    p_true = np.asarray(p_true, float)
    x_true = np.asarray(x_true, float)
    rng = np.random.default_rng(options.seed)
    s, runs = options.initial_spread, options.runs
    guess_rel = rng.uniform(-s, s, size=(runs, 2))
    meas = synthesize_measurements(t, x_true, u_true, p_true, vehicle, metrics, options, rng, runs=runs)
    x0 = np.tile(np.concatenate([x_true[0], p_true]), (runs, 1))
    x0[:, 13:15] = p_true * (1 + guess_rel)
    hist = run_ekf(meas, x0, initial_covariance(p_true, s), vehicle, metrics, options)
    rel_std = hist.p_std[:, -1] / p_true
    rel_err = (hist.p_hat[:, -1] - p_true) / p_true
    ok = hist.ok
    with np.errstate(invalid="ignore"):
        mean_p = hist.p_hat[ok].mean(axis=0) if ok.any() else np.full((meas.t.size, 2), np.nan)
        mean_std = (hist.p_std[ok] / p_true).mean(axis=0) if ok.any() else np.full((meas.t.size, 2), np.nan)
    status = "ok" if ok.all() else ("failed" if not ok.any() else "partial")
    return EstimationResult(
        relative_std=rel_std,
        relative_error=rel_err,
        initial_relative_error=guess_rel,
        t=meas.t,
        kf_mean=mean_p[:, 0],
        km_mean=mean_p[:, 1],
        kf_rel_std_mean=mean_std[:, 0],
        km_rel_std_mean=mean_std[:, 1],
        status=status,
        run_status=hist.status,
        history=hist,
        options=options,
        wall_time_s=time.perf_counter() - start,
    )


def benchmark_estimation(
    t: np.ndarray,
    x_true: np.ndarray,
    u_true: np.ndarray,
    p_true: np.ndarray,
    vehicle: VehicleParams,
    metrics: MetricOptions,
    options: EstimationOptions,
    *,
    repeats: int = 3,
) -> float:
    """Best wall time (s) of :func:`evaluate_estimation` over ``repeats`` calls, after one warm-up
    call that builds (and caches) the CasADi functions."""
    evaluate_estimation(t, x_true, u_true, p_true, vehicle, metrics, options)
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        evaluate_estimation(t, x_true, u_true, p_true, vehicle, metrics, options)
        best = min(best, time.perf_counter() - t0)
    return best
