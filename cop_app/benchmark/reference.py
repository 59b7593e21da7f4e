"""A plain-NumPy closed loop integrated by SciPy: the paper's stack (NumPy right-hand side,
``solve_ivp`` from the Dormand-Prince family) and an independent oracle for the CasADi core.

It re-implements the model (:mod:`cop_app.core.model`) and the Lee controller
(:mod:`cop_app.core.controller`) line by line in NumPy, so a test that compares both catches a slip
in either. Sensitivities here are by finite differences of whole flights (as a gradient-free
planner over this stack would need).
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

from cop_app.config import Preset
from cop_app.core.bezier import PiecewiseBezier
from cop_app.core.model import rotor_geometry


def quat_to_rotation(q: np.ndarray) -> np.ndarray:
    """R_world_body (3, 3) of a scalar-first Hamilton quaternion."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def closed_loop_rhs(preset: Preset, curve: PiecewiseBezier, p: np.ndarray):
    """Right-hand side ``f(t, z)`` of plant (at p) + Lee controller (at nominal p_c), and u(t, z)."""
    v, gains = preset.vehicle, preset.controller
    m, g, arm = v.mass_kg, v.gravity_m_s2, v.arm_length_m
    J = np.asarray(v.inertia_kg_m2)
    kf_c, km_c = v.kf, v.km
    kf, km = p
    e3 = np.array([0.0, 0.0, 1.0])
    positions, spin = rotor_geometry(v.layout, arm)

    def wrench_matrix(kf_: float, km_: float) -> np.ndarray:
        """(4, 4) [f, tau] per u: thrust sum, r_i x (0, 0, kf u_i), yaw spin_i km kf u_i."""
        torque = np.cross(positions, [0.0, 0.0, 1.0])  # r_i x e3, per unit thrust
        return kf_ * np.vstack([np.ones(4), torque[:, 0], torque[:, 1], km_ * spin])

    def control(t, z):
        r, vel, q, om, xi = z[0:3], z[3:6], z[6:10], z[10:13], z[13:16]
        pos, vel_d, acc_d = (curve.evaluate([t], k)[0] for k in range(3))
        e_r, e_v = r - pos[:3], vel - vel_d[:3]
        F_d = -gains.k_r * e_r - gains.k_v * e_v - gains.k_i * xi + m * (g * e3 + acc_d[:3])
        R = quat_to_rotation(q)
        f = F_d @ R[:, 2]
        b3 = F_d / np.linalg.norm(F_d)
        b2 = np.cross(b3, [np.cos(pos[3]), np.sin(pos[3]), 0.0])
        b2 /= np.linalg.norm(b2)
        b1 = np.cross(b2, b3)
        Rd = np.column_stack([b1, b2, b3])
        E = Rd.T @ R - R.T @ Rd
        e_q = 0.5 * np.array([E[2, 1], E[0, 2], E[1, 0]])
        tau = -np.asarray(gains.k_q) * e_q - np.asarray(gains.k_omega) * om
        if v.layout != "+":  # any other layout: S(p_c) from r_i x F_i and the spin signs, solved
            return np.linalg.solve(wrench_matrix(kf_c, km_c), np.array([f, *tau])), e_r
        # u = S(p_c)^-1 [f, tau] for the "+" layout
        u = np.array(
            [
                f / (4 * kf_c) - tau[1] / (2 * kf_c * arm) + tau[2] / (4 * kf_c * km_c),
                f / (4 * kf_c) + tau[0] / (2 * kf_c * arm) - tau[2] / (4 * kf_c * km_c),
                f / (4 * kf_c) + tau[1] / (2 * kf_c * arm) + tau[2] / (4 * kf_c * km_c),
                f / (4 * kf_c) - tau[0] / (2 * kf_c * arm) - tau[2] / (4 * kf_c * km_c),
            ]
        )
        return u, e_r

    def rhs(t, z):
        u, e_r = control(t, z)
        vel, q, om = z[3:6], z[6:10], z[10:13]
        thrust = kf * u.sum()
        if v.layout == "+":
            tau = kf * np.array([arm * (u[1] - u[3]), arm * (u[2] - u[0]), km * (u[0] - u[1] + u[2] - u[3])])
        else:
            tau = (wrench_matrix(kf, km) @ u)[1:]
        acc = -g * e3 + thrust / m * quat_to_rotation(q)[:, 2]
        w, x, y, zq = q
        ox, oy, oz = om
        q_dot = 0.5 * np.array(
            [-x * ox - y * oy - zq * oz, w * ox + y * oz - zq * oy, w * oy - x * oz + zq * ox, w * oz + x * oy - y * ox]
        )
        om_dot = (tau - np.cross(om, J * om)) / J
        return np.concatenate([vel, acc, q_dot, om_dot, e_r])

    return rhs, control


def initial_state(start: np.ndarray) -> np.ndarray:
    """(16,) hover at the start way-point with zero integrator."""
    z = np.zeros(16)
    z[0:3] = start[:3]
    z[6], z[9] = np.cos(start[3] / 2), np.sin(start[3] / 2)
    return z


def simulate_scipy(
    preset: Preset,
    curve: PiecewiseBezier,
    p: np.ndarray,
    *,
    method: str = "DOP853",
    rtol: float = 1e-10,
    atol: float = 1e-12,
    t_eval: np.ndarray | None = None,
    start: np.ndarray | None = None,
):
    """Integrate the closed loop with SciPy; returns the ``solve_ivp`` solution (16 states)."""
    start = np.asarray(preset.trajectory.start if start is None else start, float)
    rhs, _ = closed_loop_rhs(preset, curve, np.asarray(p, float))
    T = preset.trajectory.duration_s
    return solve_ivp(rhs, (0.0, T), initial_state(start), method=method, rtol=rtol, atol=atol, t_eval=t_eval)


def f_pi_scipy(preset: Preset, curve: PiecewiseBezier, *, rel_step: float = 1e-4, **kw) -> float:
    """F_Pi of the paper's stack: Pi_r by central differences of SciPy flights (relative scaling)."""
    p_c = preset.vehicle.p_nominal
    t = np.linspace(0.0, preset.trajectory.duration_s, preset.steps + 1)
    cols = []
    for j in range(2):
        dp = np.zeros(2)
        dp[j] = rel_step * p_c[j]
        plus = simulate_scipy(preset, curve, p_c + dp, t_eval=t, **kw).y[0:3]
        minus = simulate_scipy(preset, curve, p_c - dp, t_eval=t, **kw).y[0:3]
        d = (plus - minus) / (2 * dp[j])
        cols.append(d * (p_c[j] if preset.metrics.sensitivity_scaling == "relative" else 1.0))
    norms = np.sqrt((cols[0] ** 2 + cols[1] ** 2).sum(axis=0))
    return float(np.trapezoid(norms, t))
