r"""Differential flatness of the quadrotor: attitude, body rates and collective thrust of a reference.

The flat outputs :math:`\sigma = (x, y, z, \psi)` and their derivatives fix the state and the input of a
quadrotor that follows the reference exactly (Mellinger & Kumar, ICRA 2011, Sec. III). This module uses the
desired attitude of this code's Lee controller (:mod:`cop_app.core.controller`, docs/DESIGN.md §3) at zero tracking error,
so the attitude here is the one the controller aims for:

.. math::
    F = \ddot r_d + g e_3, \quad f = m \|F\|, \quad b_3 = F / \|F\|, \quad
    h = (\cos\psi, \sin\psi, 0), \quad b_2 = \frac{b_3 \times h}{\|b_3 \times h\|}, \quad b_1 = b_2 \times b_3,

:math:`R_d = [b_1\; b_2\; b_3]` (body to world). Its time derivative follows from the jerk :math:`\dddot r_d`
and the yaw rate :math:`\dot\psi` by the chain rule (:math:`\dot{\hat n} = (\dot n - \hat n (\hat n \cdot
\dot n)) / \|n\|` for a normalised vector :math:`\hat n = n / \|n\|`):

.. math::
    \dot b_3 = \frac{\dddot r_d - b_3 (b_3 \cdot \dddot r_d)}{\|F\|}, \quad
    \dot c = \dot b_3 \times h + b_3 \times \dot h, \quad
    \dot b_2 = \frac{\dot c - b_2 (b_2 \cdot \dot c)}{\|c\|}, \quad
    \dot b_1 = \dot b_2 \times b_3 + b_2 \times \dot b_3

with :math:`c = b_3 \times h`, and the body rates are :math:`[\omega]_\times = R_d^\top \dot R_d`:

.. math::
    \omega_x = b_3 \cdot \dot b_2, \qquad \omega_y = b_1 \cdot \dot b_3, \qquad \omega_z = b_2 \cdot \dot b_1 .

The thrust is collective (N) and per unit mass (m/s^2); the tilt is the angle between :math:`b_3` and
:math:`e_3`. The construction is singular where :math:`F = 0` (free fall) or :math:`b_3 \parallel h`
(body z horizontal along the heading); those samples come back as NaN and ``singular`` is set.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

_EPS = 1e-9


@dataclass(frozen=True)
class FlatState:
    """Attitude, body rates and thrust along a reference; every array has M rows (one per sample).

    Attributes:
        R_world_body: (M, 3, 3) desired attitude (v_world = R v_body).
        quat_wxyz: (M, 4) the same attitude, Hamilton, scalar first, sign-continuous from sample to sample.
        omega_body: (M, 3) body rates [rad/s] in the body frame.
        thrust_n: (M,) collective thrust f = m |a_d + g e3| [N].
        thrust_per_mass_m_s2: (M,) f / m [m/s^2].
        tilt_rad: (M,) angle between body z and world z [rad].
        singular: (M,) True where the construction is undefined (the other entries are NaN there).
    """

    R_world_body: np.ndarray
    quat_wxyz: np.ndarray
    omega_body: np.ndarray
    thrust_n: np.ndarray
    thrust_per_mass_m_s2: np.ndarray
    tilt_rad: np.ndarray
    singular: np.ndarray

    def quat(self, order: str = "wxyz") -> np.ndarray:
        """(M, 4) quaternion, ``"wxyz"`` (scalar first) or ``"xyzw"`` (scalar last, ROS)."""
        if order == "wxyz":
            return self.quat_wxyz
        if order == "xyzw":
            return self.quat_wxyz[:, [1, 2, 3, 0]]
        raise ValueError(f"quaternion order: {order!r} is not allowed; expected 'wxyz' or 'xyzw'")


def _unit(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    norm = np.linalg.norm(n, axis=1)
    return n / np.where(norm > _EPS, norm, np.nan)[:, None], norm


def _unit_rate(unit: np.ndarray, norm: np.ndarray, rate: np.ndarray) -> np.ndarray:
    """d/dt (n / |n|) from n_dot."""
    return (rate - unit * np.sum(unit * rate, axis=1, keepdims=True)) / norm[:, None]


def continuous_quaternions(quat_wxyz: ArrayLike) -> np.ndarray:
    """(M, 4) quaternions with signs flipped so that consecutive ones have a non-negative dot product (first: qw >= 0)."""
    q = np.array(quat_wxyz, dtype=float, copy=True)
    if q.shape[0] and q[0, 0] < 0:
        q[0] = -q[0]
    for k in range(1, q.shape[0]):
        if np.dot(q[k], q[k - 1]) < 0:
            q[k] = -q[k]
    return q


def flat_state(
    acceleration_m_s2: ArrayLike,
    jerk_m_s3: ArrayLike,
    yaw_rad: ArrayLike,
    yaw_rate_rad_s: ArrayLike,
    *,
    mass_kg: float,
    gravity_m_s2: float,
) -> FlatState:
    """Attitude, body rates and thrust of a reference (module docstring).

    Args:
        acceleration_m_s2: (M, 3) reference acceleration in the world frame.
        jerk_m_s3: (M, 3) its time derivative.
        yaw_rad: (M,) reference yaw.
        yaw_rate_rad_s: (M,) its time derivative.
        mass_kg: vehicle mass (for the thrust in N).
        gravity_m_s2: g (gravity along -z).

    Returns:
        :class:`FlatState`.
    """
    acc = np.atleast_2d(np.asarray(acceleration_m_s2, dtype=float))
    jerk = np.atleast_2d(np.asarray(jerk_m_s3, dtype=float))
    yaw = np.atleast_1d(np.asarray(yaw_rad, dtype=float)).ravel()
    yaw_rate = np.atleast_1d(np.asarray(yaw_rate_rad_s, dtype=float)).ravel()
    if acc.shape[1] != 3 or jerk.shape != acc.shape or yaw.shape != (acc.shape[0],) or yaw_rate.shape != yaw.shape:
        raise ValueError("flat_state: expected acceleration and jerk (M, 3), yaw and yaw rate (M,)")
    with np.errstate(divide="ignore", invalid="ignore"):
        return _flat_state(acc, jerk, yaw, yaw_rate, mass_kg, gravity_m_s2)


def _flat_state(acc, jerk, yaw, yaw_rate, mass_kg: float, gravity_m_s2: float) -> FlatState:
    F = acc + np.array([0.0, 0.0, gravity_m_s2])
    b3, F_norm = _unit(F)
    heading = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)])
    heading_dot = yaw_rate[:, None] * np.column_stack([-np.sin(yaw), np.cos(yaw), np.zeros_like(yaw)])
    c = np.cross(b3, heading)
    b2, c_norm = _unit(c)
    b1 = np.cross(b2, b3)
    b3_dot = _unit_rate(b3, F_norm, jerk)
    c_dot = np.cross(b3_dot, heading) + np.cross(b3, heading_dot)
    b2_dot = _unit_rate(b2, c_norm, c_dot)
    b1_dot = np.cross(b2_dot, b3) + np.cross(b2, b3_dot)
    omega = np.column_stack([np.sum(b3 * b2_dot, axis=1), np.sum(b1 * b3_dot, axis=1), np.sum(b2 * b1_dot, axis=1)])
    R = np.stack([b1, b2, b3], axis=2)  # columns b1, b2, b3
    singular = ~np.all(np.isfinite(R.reshape(len(R), -1)), axis=1) | ~np.all(np.isfinite(omega), axis=1)
    quat = np.full((len(R), 4), np.nan)
    if np.any(~singular):
        quat[~singular] = continuous_quaternions(Rotation.from_matrix(R[~singular]).as_quat(scalar_first=True))
    tilt = np.arccos(np.clip(b3[:, 2], -1.0, 1.0))
    return FlatState(
        R_world_body=R,
        quat_wxyz=quat,
        omega_body=omega,
        thrust_n=mass_kg * F_norm,
        thrust_per_mass_m_s2=F_norm,
        tilt_rad=tilt,
        singular=singular,
    )


def flat_state_of_curve(curve, t: ArrayLike, *, mass_kg: float, gravity_m_s2: float) -> FlatState:
    """:func:`flat_state` of a :class:`cop_app.core.bezier.PiecewiseBezier` (or anything with ``evaluate(t, order)``
    returning (M, 4) derivatives of x, y, z, yaw) at times t (M,) [s]."""
    d1, d2, d3 = (curve.evaluate(t, order) for order in (1, 2, 3))
    d0 = curve.evaluate(t, 0)
    return flat_state(d2[:, :3], d3[:, :3], d0[:, 3], d1[:, 3], mass_kg=mass_kg, gravity_m_s2=gravity_m_s2)
