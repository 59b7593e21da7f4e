r"""The EKF's augmented state and its error-state algebra (multiplicative attitude error, as in an MEKF).

.. math::
    x_a = (r, v, q, \omega, k_f, k_m) \in \mathbb{R}^{15}, \qquad
    \delta x = (\delta r, \delta v, \delta\theta, \delta\omega, \delta k_f, \delta k_m) \in \mathbb{R}^{14},

.. math::
    x_a = \hat x_a \boxplus \delta x, \quad
    q = \hat q \otimes \frac{(1, \delta\theta / 2)}{\|(1, \delta\theta / 2)\|},

all other components additive; :math:`x_a \boxminus \hat x_a` is its inverse with
:math:`\delta\theta = 2\,\mathrm{vec}(\hat q^{-1} \otimes q)` (scalar part positive). See
:mod:`cop_app.estimation.ekf` for the filter.
"""

from __future__ import annotations

import logging

import casadi as ca
import numpy as np

from cop_app.core.model import NX, quat_multiply

log = logging.getLogger(__name__)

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


def boxplus_symbolic(xa, dx):
    """Symbolic x_a ⊞ dx: (15,) ⊞ (14,) -> (15,), unit quaternion."""
    dq = ca.vertcat(1, dx[6:9] / 2)
    q = quat_multiply(xa[6:10], dq / ca.norm_2(dq))
    return ca.vertcat(xa[0:6] + dx[0:6], q, xa[10:15] + dx[9:14])


def boxminus_symbolic(xa, xb):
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


def boxplus(x: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """x ⊞ dx of the module docs (NumPy twin of :func:`boxplus_symbolic`).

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
