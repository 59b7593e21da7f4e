r"""Lee geometric tracking controller with a position integrator (paper Eqs. controlerror,
desiredthrust, desiredtorque; Lee et al. 2010 in the z-up form of docs/DESIGN.md §3).

With :math:`e_r = r - r_d`, :math:`e_v = v - v_d` and the integrator :math:`\dot\xi = e_r`:

.. math::
    F_d = -k_r e_r - k_v e_v - k_i \xi + m (g e_3 + \ddot r_d), \qquad f = F_d \cdot R(q) e_3

.. math::
    b_{3d} = \frac{F_d}{\|F_d\|}, \quad
    b_{2d} = \frac{b_{3d} \times (\cos\psi_d, \sin\psi_d, 0)}{\|\cdot\|}, \quad
    b_{1d} = b_{2d} \times b_{3d}, \quad R_d = [b_{1d}\; b_{2d}\; b_{3d}]

.. math::
    e_q = \tfrac12 (R_d^\top R - R^\top R_d)^\vee, \quad e_\omega = \omega, \quad
    \tau = -k_q e_q - k_\omega e_\omega, \quad u = S(p_c)^{-1} [f, \tau]

The controller uses the *nominal* parameters ``p_c``; the plant applies ``S(p)`` at the true ones.
The integrator state is an explicit input and its derivative an explicit output.
"""

from __future__ import annotations

import casadi as ca

from cop_app.config import ControllerGains, VehicleParams
from cop_app.core.model import allocation_inverse, rotation_matrix

NREF = 10
"""Reference sample: r_d (3) m, v_d (3) m/s, a_d (3) m/s^2, yaw_d (1) rad."""


def vee(M):
    """(3,) vector of a skew-symmetric (3, 3) matrix."""
    return ca.vertcat(M[2, 1], M[0, 2], M[1, 0])


def lee_control(x, xi, ref, p_c, *, vehicle: VehicleParams, gains: ControllerGains):
    """Squared rotor speeds and integrator derivative.

    Args:
        x: (13,) state (r, v, q wxyz body->world, omega_body).
        xi: (3,) position integrator, m s.
        ref: (10,) reference r_d, v_d, a_d, yaw_d (see :data:`NREF`).
        p_c: (2,) nominal (kf, km) used for the allocation inverse.
    Returns:
        u: (4,) (rev/s)^2, xi_dot: (3,) m.
    """
    r, v, q, omega = x[0:3], x[3:6], x[6:10], x[10:13]
    r_d, v_d, a_d, yaw_d = ref[0:3], ref[3:6], ref[6:9], ref[9]
    e3 = ca.DM([0, 0, 1])
    e_r, e_v = r - r_d, v - v_d
    F_d = -gains.k_r * e_r - gains.k_v * e_v - gains.k_i * xi + vehicle.mass_kg * (vehicle.gravity_m_s2 * e3 + a_d)
    R = rotation_matrix(q)
    thrust = ca.dot(F_d, R @ e3)
    b3d = F_d / ca.norm_2(F_d)
    heading = ca.vertcat(ca.cos(yaw_d), ca.sin(yaw_d), 0)
    b2d = ca.cross(b3d, heading)
    b2d = b2d / ca.norm_2(b2d)
    b1d = ca.cross(b2d, b3d)
    R_d = ca.horzcat(b1d, b2d, b3d)
    e_q = 0.5 * vee(R_d.T @ R - R.T @ R_d)
    torque = -ca.DM(gains.k_q) * e_q - ca.DM(gains.k_omega) * omega
    u = allocation_inverse(p_c, vehicle.arm_length_m, vehicle.layout) @ ca.vertcat(thrust, torque)
    return u, e_r


def controller_function(vehicle: VehicleParams, gains: ControllerGains) -> ca.Function:
    """CasADi function ``c(x[13], xi[3], ref[10], p_c[2]) -> (u[4], xi_dot[3])``."""
    x, xi, ref, p_c = ca.SX.sym("x", 13), ca.SX.sym("xi", 3), ca.SX.sym("ref", NREF), ca.SX.sym("p_c", 2)
    u, xi_dot = lee_control(x, xi, ref, p_c, vehicle=vehicle, gains=gains)
    return ca.Function("lee", [x, xi, ref, p_c], [u, xi_dot], ["x", "xi", "ref", "p_c"], ["u", "xi_dot"])
