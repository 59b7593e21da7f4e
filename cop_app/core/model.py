r"""Quadrotor rigid-body model (paper Eq. ``quadrotordq``; docs/DESIGN.md §1-2).

State :math:`x = (r, v, q, \omega) \in \mathbb{R}^{13}`: position ``r`` [m] and velocity ``v`` [m/s]
in the world frame (z up), Hamilton unit quaternion ``q`` scalar first ``(qw, qx, qy, qz)``
rotating body vectors to world vectors, and body angular velocity ``omega_body`` [rad/s].

.. math::
    \dot r = v, \quad
    \dot v = -g e_3 + \tfrac{f}{m} R(q) e_3, \quad
    \dot q = \tfrac12 q \otimes (0, \omega), \quad
    \dot\omega = J^{-1}(\tau - \omega \times J\omega)

The input is ``u_i = omega_i^2`` in (rev/s)^2 and :math:`[f, \tau] = S(p) u`. Rotor :math:`i` sits at
:math:`r_i` in the body plane, pushes :math:`f_i = k_f u_i` along body z and turns the body about z with
:math:`s_i k_m f_i` (:math:`s_i = +1` for a clockwise rotor seen from above, -1 counter-clockwise), so

.. math::
    f = \sum_i f_i, \qquad \tau = \sum_i r_i \times (0, 0, f_i) + (0, 0, k_m \textstyle\sum_i s_i f_i).

Two layouts (:data:`LAYOUTS`, :func:`rotor_geometry`). The "+" layout of the paper's removed
Eq. ``allocmatrix`` (rotor 1 front +x CW, 2 left +y CCW, 3 back -x CW, 4 right -y CCW):

.. math::
    S_+ = k_f \begin{bmatrix} 1 & 1 & 1 & 1 \\ 0 & \ell & 0 & -\ell \\
    -\ell & 0 & \ell & 0 \\ k_m & -k_m & k_m & -k_m \end{bmatrix}

and the "x" layout in the Crazyflie firmware's motor order (1 front-right CCW, 2 back-right CW,
3 back-left CCW, 4 front-left CW; rotors at :math:`\ell (\pm 1, \pm 1)/\sqrt 2`), with
:math:`a = \ell / \sqrt 2`:

.. math::
    S_\times = k_f \begin{bmatrix} 1 & 1 & 1 & 1 \\ -a & -a & a & a \\
    -a & a & a & -a \\ -k_m & k_m & -k_m & k_m \end{bmatrix}

Both have orthogonal rows, so :math:`S^{-1} = S^\top \operatorname{diag}(1/\|S_{j,:}\|^2)` in closed form.
The uncertain parameters are ``p = (kf, km)``. Every function here is written for CasADi
symbols (``SX``/``MX``) and also evaluates on numbers through the ``*_function`` factories.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from cop_app.config import VehicleParams

NX = 13
"""State dimension (r, v, q, omega)."""
NU = 4
"""Input dimension (squared rotor speeds)."""
NP = 2
"""Uncertain parameters (kf, km)."""


def quat_multiply(q, r):
    """Hamilton product ``q ⊗ r`` of two (4,) scalar-first quaternions."""
    w1, x1, y1, z1 = q[0], q[1], q[2], q[3]
    w2, x2, y2, z2 = r[0], r[1], r[2], r[3]
    return ca.vertcat(
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    )


def rotation_matrix(quat_wxyz):
    """R_world_body (3, 3) of a unit quaternion (qw, qx, qy, qz): v_world = R v_body."""
    w, x, y, z = quat_wxyz[0], quat_wxyz[1], quat_wxyz[2], quat_wxyz[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


LAYOUTS: tuple[str, ...] = ("+", "x")
"""Rotor layouts of :func:`allocation_matrix` (``VehicleParams.layout``)."""


def rotor_geometry(layout: str, arm_length_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotor positions (4, 3) m in the body frame and spin signs (4,) (+1 clockwise seen from above).

    The yaw reaction torque of rotor i is ``spin[i] * km * f_i``; its roll/pitch torque is ``r_i x (0, 0, f_i)``.
    """
    if layout == "+":
        unit = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
        spin = np.array([1.0, -1.0, 1.0, -1.0])
    elif layout == "x":
        unit = np.array([[1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0], [1.0, 1.0]]) / np.sqrt(2.0)
        spin = np.array([-1.0, 1.0, -1.0, 1.0])
    else:
        raise ValueError(f"layout: {layout!r} is not allowed; expected one of {', '.join(map(repr, LAYOUTS))}")
    return np.column_stack([arm_length_m * unit, np.zeros(4)]), spin


def allocation_matrix(p, arm_length_m: float, layout: str = "+"):
    """S(p) (4, 4): [f (N), tau (N m)] = S u with u in (rev/s)^2, p = (kf, km) and the rotor layout."""
    kf, km, arm = p[0], p[1], arm_length_m
    if layout == "+":
        return kf * ca.vertcat(
            ca.horzcat(1, 1, 1, 1),
            ca.horzcat(0, arm, 0, -arm),
            ca.horzcat(-arm, 0, arm, 0),
            ca.horzcat(km, -km, km, -km),
        )
    if layout == "x":
        a = arm / np.sqrt(2.0)
        return kf * ca.vertcat(
            ca.horzcat(1, 1, 1, 1),
            ca.horzcat(-a, -a, a, a),
            ca.horzcat(-a, a, a, -a),
            ca.horzcat(-km, km, -km, km),
        )
    raise ValueError(f"layout: {layout!r} is not allowed; expected one of {', '.join(map(repr, LAYOUTS))}")


def allocation_inverse(p, arm_length_m: float, layout: str = "+"):
    """S(p)^-1 (4, 4) in closed form: u = S^-1 [f, tau]."""
    kf, km, arm = p[0], p[1], arm_length_m
    if layout == "+":
        a, b, c = 1 / (4 * kf), 1 / (2 * kf * arm), 1 / (4 * kf * km)
        return ca.vertcat(
            ca.horzcat(a, 0, -b, c),
            ca.horzcat(a, b, 0, -c),
            ca.horzcat(a, 0, b, c),
            ca.horzcat(a, -b, 0, -c),
        )
    if layout == "x":
        a, b, c = 1 / (4 * kf), np.sqrt(2.0) / (4 * kf * arm), 1 / (4 * kf * km)
        return ca.vertcat(
            ca.horzcat(a, -b, -b, -c),
            ca.horzcat(a, -b, b, c),
            ca.horzcat(a, b, b, -c),
            ca.horzcat(a, b, -b, c),
        )
    raise ValueError(f"layout: {layout!r} is not allowed; expected one of {', '.join(map(repr, LAYOUTS))}")


def dynamics(x, u, p, *, vehicle: VehicleParams):
    """x_dot (13,) of state x (13,), input u (4,) (rev/s)^2 and parameters p = (kf, km)."""
    v, q, omega = x[3:6], x[6:10], x[10:13]
    wrench = allocation_matrix(p, vehicle.arm_length_m, vehicle.layout) @ u
    thrust, torque = wrench[0], wrench[1:4]
    J = ca.diag(ca.DM(vehicle.inertia_kg_m2))
    J_inv = ca.diag(ca.DM(1.0 / np.asarray(vehicle.inertia_kg_m2)))
    e3 = ca.DM([0, 0, 1])
    R = rotation_matrix(q)
    v_dot = -vehicle.gravity_m_s2 * e3 + thrust / vehicle.mass_kg * (R @ e3)
    q_dot = 0.5 * quat_multiply(q, ca.vertcat(0, omega))
    omega_dot = J_inv @ (torque - ca.cross(omega, J @ omega))
    return ca.vertcat(v, v_dot, q_dot, omega_dot)


def specific_force_body(u, p, *, vehicle: VehicleParams):
    """Accelerometer reading (3,) m/s^2 in the body frame: (kf sum(u) / m) e3 (no drag model)."""
    return ca.vertcat(0, 0, p[0] * ca.sum1(u) / vehicle.mass_kg)


def dynamics_function(vehicle: VehicleParams) -> ca.Function:
    """CasADi function ``f(x[13], u[4], p[2]) -> x_dot[13]``."""
    x, u, p = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("p", NP)
    return ca.Function("f", [x, u, p], [dynamics(x, u, p, vehicle=vehicle)], ["x", "u", "p"], ["x_dot"])


def hover_state(position=(0.0, 0.0, 0.0), yaw_rad: float = 0.0) -> np.ndarray:
    """(13,) hover state at a position with a yaw angle, zero velocities."""
    x = np.zeros(NX)
    x[0:3] = position
    x[6] = np.cos(yaw_rad / 2)
    x[9] = np.sin(yaw_rad / 2)
    return x


def hover_input(vehicle: VehicleParams) -> np.ndarray:
    """(4,) squared rotor speeds (rev/s)^2 that balance gravity at nominal kf."""
    return np.full(NU, vehicle.mass_kg * vehicle.gravity_m_s2 / (4 * vehicle.kf))
