r"""Flight envelope: the limits a plan must respect beyond the paper's rotor speeds (a deviation,
README "Where COP Studio deviates from the paper", item 11).

The paper calls the preconditioned trajectory "dynamically feasible" and :math:`\mathcal A` the
admissible set, but constrains only the rotor speeds along the nominal closed loop. With exact
gradients that is not enough: the optimiser finds references the closed loop lags by metres and
flights far outside :math:`\mathcal A` (F_E2LOG grows without bound with aggressive flight). Every
optimisation therefore also keeps, at every integration sample :math:`t_k = k\,\Delta t`,
:math:`k = 0..N`, of the nominal flight :math:`x(t_k)` *and* of its reference
:math:`(r_d, \psi_d)(t_k)` (:class:`cop_app.config.EnvelopeLimits`, each limit switchable off):

.. math::
    \underline{b} \le r, r_d \le \overline{b}, \quad \|r - r_d\| \le e_\max, \quad
    \|v\|, \|\dot r_d\| \le v_\max, \quad \|a\|, \|\ddot r_d\| \le a_\max, \\
    \theta, \theta_d \le \theta_\max, \quad \|\omega_{xy}\|, \|\dot b_{3,d}\| \le \omega_{xy,\max}, \quad
    |\omega_z|, |\dot\psi_d| \le \omega_{z,\max}

with the flight's acceleration :math:`a = (k_f \sum u / m) R e_3 - g e_3`, tilt
:math:`\cos\theta = e_3^\top R e_3`, and by differential flatness (Mellinger & Kumar 2011) the
reference's thrust direction :math:`b_{3,d} = t/\|t\|`, :math:`t = \ddot r_d + g e_3`, tilt
:math:`\cos\theta_d = t_z / \|t\|` and roll/pitch rate magnitude
:math:`\|\dot b_{3,d}\| = \sqrt{\|\dddot r_d\|^2 - (b_{3,d}^\top \dddot r_d)^2} / \|t\|` (exact: the
body x-y rate of the reference attitude), and its body yaw rate, for the heading convention of
:mod:`cop_app.core.flatness` (:math:`b_{2,d} \parallel b_{3,d} \times h`, :math:`h = (\cos\psi_d,
\sin\psi_d, 0)`),

.. math::
    \omega_{z,d} = \frac{\dot\psi_d\, t_z \|t\|^2 - (h^\top t)\,(t \times h)^\top \dddot r_d}
                        {\|t\| \left(\|t\|^2 - (h^\top t)^2\right)}

(exact; :math:`\dot\psi_d` at zero tilt). It is the quantity the export's feasibility check reads
(:mod:`cop_app.io.export.feasibility`), so a plan the planner accepts is one the export accepts.

:func:`symbolic_terms` writes these as normalised terms :math:`c \le 0` (squared ratios minus one;
the box in metres) for the compiled graph, where they are aggregated by one smooth maximum with an
exact gradient (:mod:`cop_app.core.flight`). :func:`measure` computes the same quantities in NumPy from a
nominal flight and its Bézier curve, independently of the graph; it is what reports, exports and the
dashboard show, and the tests' oracle for the graph.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from cop_app.config import EnvelopeLimits, Preset
from cop_app.core.flatness import flat_state

FAMILIES = ("box", "tracking_error", "speed", "acceleration", "tilt", "body_rate_xy", "yaw_rate")
"""Constraint families, in the order of the compiled ``envelope`` output (true max of each family's
normalised terms, -1 when the family is off)."""

LIMIT_KEY = {
    "box": "flight_in_box",
    "tracking_error": "tracking_error_max_m",
    "speed": "speed_max_m_s",
    "acceleration": "acceleration_max_m_s2",
    "tilt": "tilt_max_deg",
    "body_rate_xy": "body_rate_xy_max_rad_s",
    "yaw_rate": "yaw_rate_max_rad_s",
}
"""The :class:`EnvelopeLimits` key of each family."""

MEASURE_KEY = {**LIMIT_KEY, "box": "box_margin_m"}
"""The key of each family in :func:`measure`'s dict."""

UNITS = {
    "box_margin_m": "m",
    "tracking_error_max_m": "m",
    "speed_max_m_s": "m/s",
    "acceleration_max_m_s2": "m/s^2",
    "tilt_max_deg": "deg",
    "body_rate_xy_max_rad_s": "rad/s",
    "yaw_rate_max_rad_s": "rad/s",
    "end_error_m": "m",
}

FEASIBILITY_TOL = 1e-6
"""A family counts as satisfied when its largest normalised term is at most this (the solver's
constraint tolerance; for the box 1e-6 m)."""


def enabled(env: EnvelopeLimits, family: str) -> bool:
    value = getattr(env, LIMIT_KEY[family])
    return value is not None and value is not False


def _limit(env: EnvelopeLimits, family: str) -> float:
    """The numeric limit of an enabled family."""
    return float(getattr(env, LIMIT_KEY[family]))


def symbolic_terms(preset: Preset, Z, U, ref_pos, ref_vel, ref_acc, ref_jerk) -> dict:
    """Normalised constraint terms (each ``<= 0`` when satisfied), by family, for enabled families.

    Works on CasADi symbols (``MX``/``SX``) or NumPy arrays alike (arithmetic, ``** 0.5``, cos, sin).

    Args:
        Z: (>= 13, M) closed-loop states at the samples (r, v, q wxyz body->world, omega_body, ...).
        U: (4, M) squared rotor speeds, (rev/s)^2.
        ref_pos, ref_vel, ref_acc, ref_jerk: (4, M) reference x, y, z [m], yaw [rad] and their
            first three time derivatives at the same samples.
    Returns:
        ``{family: [rows (1, M)]}`` in :data:`FAMILIES` order; the box in metres, the tilt as
        ``(1 - cos theta) / (1 - cos theta_max) - 1``, every other term a squared ratio minus one.
    """
    s = _Samples(preset, Z, U, (ref_pos, ref_vel, ref_acc, ref_jerk))
    env = preset.envelope
    return {f: _TERMS[f](s, env) for f in FAMILIES if enabled(env, f)}


def _sq(M):
    """Column-wise squared norm."""
    return sum(M[i, :] * M[i, :] for i in range(M.shape[0]))


class _Samples:
    """The flight's and the reference's quantities the families share, each built once (one graph
    node per quantity in CasADi)."""

    def __init__(self, preset: Preset, Z, U, refs):
        v = preset.vehicle
        self.preset, self.g, self.U = preset, v.gravity_m_s2, U
        self.r, self.vel, self.w = Z[0:3, :], Z[3:6, :], Z[10:13, :]
        self.ref_pos, self.ref_vel, self.ref_acc, self.ref_jerk = refs
        qw, qx, qy, qz = Z[6, :], Z[7, :], Z[8, :], Z[9, :]
        self.thrust_dir = [2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx * qx + qy * qy)]  # R e3
        acc = self.ref_acc
        self.t_ref = [acc[0, :], acc[1, :], acc[2, :] + self.g]  # reference thrust vector / m
        t = self.t_ref
        self.t2 = t[0] * t[0] + t[1] * t[1] + t[2] * t[2]


def _box_terms(s: _Samples, env: EnvelopeLimits) -> list:
    rows = []
    box = s.preset.trajectory
    for i in range(3):
        lo, hi = box.box_position_low[i], box.box_position_high[i]
        for P in (s.r, s.ref_pos):
            rows += [P[i, :] - hi, lo - P[i, :]]
    return rows


def _tracking_error_terms(s: _Samples, env: EnvelopeLimits) -> list:
    return [_sq(s.r - s.ref_pos[0:3, :]) / _limit(env, "tracking_error") ** 2 - 1.0]


def _speed_terms(s: _Samples, env: EnvelopeLimits) -> list:
    vmax2 = _limit(env, "speed") ** 2
    return [_sq(s.vel) / vmax2 - 1.0, _sq(s.ref_vel[0:3, :]) / vmax2 - 1.0]


def _acceleration_terms(s: _Samples, env: EnvelopeLimits) -> list:
    v, U, d = s.preset.vehicle, s.U, s.thrust_dir
    spec = v.kf * (U[0, :] + U[1, :] + U[2, :] + U[3, :]) / v.mass_kg  # specific thrust, m/s^2
    acc = [spec * d[0], spec * d[1], spec * d[2] - s.g]
    a2 = acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2]
    amax2 = _limit(env, "acceleration") ** 2
    return [a2 / amax2 - 1.0, _sq(s.ref_acc[0:3, :]) / amax2 - 1.0]


def _tilt_terms(s: _Samples, env: EnvelopeLimits) -> list:
    c_max = math.cos(math.radians(_limit(env, "tilt")))
    # (1 - cos theta) / (1 - cos theta_max) - 1: monotone in theta on [0, pi]; |t| > 0 whenever
    # the reference does not ask for free fall
    c_ref = s.t_ref[2] / s.t2**0.5
    return [(1.0 - s.thrust_dir[2]) / (1.0 - c_max) - 1.0, (1.0 - c_ref) / (1.0 - c_max) - 1.0]


def _body_rate_xy_terms(s: _Samples, env: EnvelopeLimits) -> list:
    wmax2 = _limit(env, "body_rate_xy") ** 2
    j, t, w = s.ref_jerk[0:3, :], s.t_ref, s.w
    tj = t[0] * j[0, :] + t[1] * j[1, :] + t[2] * j[2, :]
    b3dot2 = (_sq(j) - tj * tj / s.t2) / s.t2
    return [(w[0, :] * w[0, :] + w[1, :] * w[1, :]) / wmax2 - 1.0, b3dot2 / wmax2 - 1.0]


def _yaw_rate_terms(s: _Samples, env: EnvelopeLimits) -> list:
    ymax2 = _limit(env, "yaw_rate") ** 2
    return [
        s.w[2, :] * s.w[2, :] / ymax2 - 1.0,
        _reference_yaw_rate_sq(s.t_ref, s.t2, s.ref_pos, s.ref_vel, s.ref_jerk) / ymax2 - 1.0,
    ]


_TERMS = {
    "box": _box_terms,
    "tracking_error": _tracking_error_terms,
    "speed": _speed_terms,
    "acceleration": _acceleration_terms,
    "tilt": _tilt_terms,
    "body_rate_xy": _body_rate_xy_terms,
    "yaw_rate": _yaw_rate_terms,
}
"""Each family's terms from the shared samples."""


def _reference_yaw_rate_sq(t_ref, t2, ref_pos, ref_vel, ref_jerk):
    """omega_z,d^2 of the reference attitude (module docstring), without a square root."""
    yaw = ref_pos[3, :]
    cos, sin = (np.cos, np.sin) if isinstance(yaw, np.ndarray) else (ca.cos, ca.sin)
    hx, hy = cos(yaw), sin(yaw)
    tx, ty, tz = t_ref
    jx, jy, jz = ref_jerk[0, :], ref_jerk[1, :], ref_jerk[2, :]
    ht = hx * tx + hy * ty  # h . t
    tjh = -tz * hy * jx + tz * hx * jy + (tx * hy - ty * hx) * jz  # (t x h) . jerk
    num = ref_vel[3, :] * tz * t2 - ht * tjh
    den = t2 - ht * ht  # |t|^2 |b3 x h|^2 > 0 below 90 degrees of tilt
    return num * num / (t2 * den * den)


def reference_samples(curve, times: np.ndarray) -> tuple[np.ndarray, ...]:
    """(4, M) reference x, y, z, yaw and its first three derivatives at ``times`` (s)."""
    return tuple(curve.evaluate(times, k).T for k in range(4))


def measure(preset: Preset, nominal: dict, curve) -> dict[str, float]:
    """The envelope of a nominal flight and its reference, in physical units (NumPy, independent of
    the compiled graph).

    Args:
        nominal: :meth:`cop_app.core.flight.CompiledFlight.nominal` output (``Z`` (16, N+1), ``U``
            (4, N+1), ``t`` (N+1,) s).
        curve: the reference :class:`cop_app.core.bezier.PiecewiseBezier`.
    Returns:
        ``box_margin_m`` (smallest distance inside the box over flight and reference, negative =
        outside), ``tracking_error_max_m``, ``speed_max_m_s``, ``acceleration_max_m_s2``,
        ``tilt_max_deg``, ``body_rate_xy_max_rad_s``, ``yaw_rate_max_rad_s`` (each the max over the
        flight and its reference) and ``end_error_m`` (distance of r(T) from the target).
    """
    v, t = preset.vehicle, preset.trajectory
    Z, U, times = np.asarray(nominal["Z"]), np.asarray(nominal["U"]), np.asarray(nominal["t"])
    pos, vel, acc, jerk = reference_samples(curve, times)
    r, vf, q, w = Z[0:3], Z[3:6], Z[6:10], Z[10:13]
    lo, hi = np.asarray(t.box_position_low[:3])[:, None], np.asarray(t.box_position_high[:3])[:, None]
    margin = min(np.min(np.minimum(P - lo, hi - P)) for P in (r, pos[0:3]))
    qw, qx, qy, qz = q
    Re3 = np.array([2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx**2 + qy**2)])
    a_flight = v.kf * U.sum(axis=0) / v.mass_kg * Re3 - np.array([[0.0], [0.0], [v.gravity_m_s2]])
    thrust = acc[0:3] + np.array([[0.0], [0.0], [v.gravity_m_s2]])
    tilt_ref = np.arccos(np.clip(thrust[2] / np.linalg.norm(thrust, axis=0), -1, 1))
    tilt_flight = np.arccos(np.clip(Re3[2], -1, 1))
    b3 = thrust / np.linalg.norm(thrust, axis=0)
    j = jerk[0:3]
    b3dot = (j - b3 * np.sum(b3 * j, axis=0)) / np.linalg.norm(thrust, axis=0)
    ref_flat = flat_state(acc[0:3].T, jerk[0:3].T, pos[3], vel[3], mass_kg=v.mass_kg, gravity_m_s2=v.gravity_m_s2)
    # a singular attitude (thrust along the heading, or free fall) counts as an unbounded rate, not as
    # NaN, which every comparison with the limit would pass
    ref_yaw_rate = np.where(ref_flat.singular, np.inf, ref_flat.omega_body[:, 2])
    target = t.resolved_target()
    return {
        "box_margin_m": float(margin),
        "tracking_error_max_m": float(np.max(np.linalg.norm(r - pos[0:3], axis=0))),
        "speed_max_m_s": float(max(np.max(np.linalg.norm(vf, axis=0)), np.max(np.linalg.norm(vel[0:3], axis=0)))),
        "acceleration_max_m_s2": float(
            max(np.max(np.linalg.norm(a_flight, axis=0)), np.max(np.linalg.norm(acc[0:3], axis=0)))
        ),
        "tilt_max_deg": float(np.degrees(max(tilt_flight.max(), tilt_ref.max()))),
        "body_rate_xy_max_rad_s": float(
            max(np.max(np.linalg.norm(w[0:2], axis=0)), np.max(np.linalg.norm(b3dot, axis=0)))
        ),
        "yaw_rate_max_rad_s": float(max(np.max(np.abs(w[2])), np.max(np.abs(ref_yaw_rate)))),
        "end_error_m": float(np.linalg.norm(r[:, -1] - target[:3])),
    }


def violations(preset: Preset, measured: dict[str, float], rel_tol: float = 1e-3) -> list[str]:
    """Active limits a measured envelope violates, each as ``"key: value > limit"``.

    ``rel_tol`` forgives the solver's constraint tolerance (0.1 % of the limit; 1 mm for the box).
    """
    env = preset.envelope
    out: list[str] = []
    if not measured:
        return out
    for family in FAMILIES:
        if not enabled(env, family):
            continue
        key, limit = MEASURE_KEY[family], getattr(env, LIMIT_KEY[family])
        value = measured[key]
        if family == "box":
            if value < -1e-3:
                out.append(f"flight_in_box: leaves the box by {-value:.3g} m")
        elif value > limit * (1 + rel_tol):
            out.append(f"{LIMIT_KEY[family]}: {value:.4g} {UNITS[key]} > {limit:.4g} {UNITS[key]}")
    tol = preset.trajectory.end_tolerance_m
    if measured.get("end_error_m", 0.0) > tol * (1 + rel_tol):
        out.append(f"end_tolerance_m: ends {measured['end_error_m']:.4g} m from the target > {tol:.4g} m")
    return out


def describe(measured: dict[str, float]) -> str:
    """One line: max tracking error, box margin, peak speed, tilt (what ``cop-app plan`` prints)."""
    if not measured:
        return "envelope not measured"
    return (
        f"lag {measured['tracking_error_max_m'] * 1e3:.0f} mm, box margin {measured['box_margin_m']:.2f} m, "
        f"speed {measured['speed_max_m_s']:.2f} m/s, tilt {measured['tilt_max_deg']:.0f} deg"
    )
