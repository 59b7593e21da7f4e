"""The exported curve (offset, time scale, pieces) and its nominal closed-loop flight on the export grid."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from cop_app.config import Preset
from cop_app.core.bezier import PiecewiseBezier
from cop_app.core.flatness import FlatState, flat_state_of_curve
from cop_app.core.flight import FlightStructure, get_flight
from cop_app.io.export.options import _FLIGHT_STATE_ROWS, ExportError, ExportOptions, _check_inputs, _check_rate


# ------------------------------------------------------------------------------------------- the exported curve
def transformed_curve(curve: PiecewiseBezier, offset_m: ArrayLike, timescale: float) -> PiecewiseBezier:
    """The curve shifted by ``offset_m`` (3,) [m] and slowed by ``timescale`` s (t' = s t): exact (a Bézier curve
    is affine-invariant in its control points; its time derivatives scale by 1/s^k with the duration)."""
    cp = np.array(curve.control_points, dtype=float)
    cp[:, :, :3] += np.asarray(offset_m, dtype=float)
    return PiecewiseBezier(cp, curve.duration_s * float(timescale))


def split_pieces(curve: PiecewiseBezier) -> PiecewiseBezier:
    """Every piece split exactly at its middle (de Casteljau at s = 1/2): 2n pieces of duration h / 2."""
    cp = np.asarray(curve.control_points, dtype=float)
    d = curve.degree
    out = []
    for piece in cp:
        rows = [piece]
        for _ in range(d):
            rows.append(0.5 * (rows[-1][:-1] + rows[-1][1:]))
        left = np.array([r[0] for r in rows])
        right = np.array([r[-1] for r in reversed(rows)])
        out.extend([left, right])
    return PiecewiseBezier(np.array(out), curve.duration_s)


@dataclass(frozen=True)
class ExportedTrajectory:
    """Everything a file is written from: the exported (shifted, scaled) reference, its flatness and the flight.

    Attributes:
        t_s: (M,) sample times [s] on the exported time axis.
        curve: the exported reference (offset and time scale applied).
        reference: (M, 15) REFERENCE_COLUMNS (yaw unwrapped).
        flat: flatness of the exported reference at t_s.
        flight_states: (M, 13) position, quaternion wxyz, velocity, body rates of the nominal flight (offset).
        rotor_speed_rev_s: (M, 4) sign(u) sqrt(|u|) of the flight's squared rotor speeds.
        offset_m: (3,) offset applied [m]; timescale: s; flight_source: how the flight was computed.
    """

    t_s: np.ndarray
    curve: PiecewiseBezier
    reference: np.ndarray
    flat: FlatState
    flight_states: np.ndarray
    rotor_speed_rev_s: np.ndarray
    offset_m: np.ndarray
    timescale: float
    flight_source: str
    quat_norm_error: float


def sample_times(duration_s: float, rate_hz: float) -> np.ndarray:
    """Uniform grid ``k / rate_hz`` [s], k = 0 .. floor(T rate_hz) (the last sample is at or just before T).

    Args:
        duration_s: T [s] > 0.
        rate_hz: sample rate [Hz] in :data:`RATE_RANGE_HZ`.

    Returns:
        (M,) times [s], ``M = floor(T rate_hz) + 1``.
    """
    rate_hz = _check_rate(rate_hz)
    count = int(math.floor(duration_s * rate_hz + 1e-9)) + 1
    return np.arange(count) / rate_hz


def _interpolate(values: np.ndarray, dt_s: float, t: np.ndarray) -> np.ndarray:
    """Linear interpolation of (n, N + 1) samples on the grid ``j dt_s`` at times t (M,): (n, M)."""
    last = values.shape[1] - 1
    pos = np.clip(t / dt_s, 0.0, float(last))
    j = np.minimum(np.floor(pos).astype(int), last - 1)
    w = pos - j
    return values[:, j] * (1.0 - w) + values[:, j + 1] * w


def _flight_rk4(preset: Preset, structure: FlightStructure, z, start, target, t: np.ndarray):
    nominal = get_flight(preset).nominal(z, start, target)
    Z = nominal["Z"]
    states = _interpolate(Z[_FLIGHT_STATE_ROWS], structure.dt, t).T  # (M, 13)
    quat_len = _interpolate(np.linalg.norm(Z[6:10], axis=0)[None, :], structure.dt, t)[0]
    states[:, 3:7] *= (quat_len / np.linalg.norm(states[:, 3:7], axis=1))[:, None]
    u = _interpolate(nominal["U"], structure.dt, t).T  # (M, 4) (rev/s)^2
    v = preset.vehicle
    source = (
        f"nominal closed loop (plant and Lee controller at kf = {v.kf!r}, km = {v.km!r}), fixed-step RK4 "
        f"dt = {structure.dt!r} s, linearly interpolated to the rate; integrator state starts at 0"
    )
    return states, u, source


class PolynomialCurve:
    """A :class:`~cop_app.core.bezier.PiecewiseBezier` as a SciPy ``PPoly`` (same values; evaluated ~100x faster per
    call, for ODE right-hand sides). Duck-types ``evaluate(t, order) -> (M, 4)``."""

    def __init__(self, curve: PiecewiseBezier):
        from scipy.interpolate import PPoly

        from cop_app.core.bezier import to_power_basis

        coeffs = to_power_basis(curve)  # (n, d + 1, 4), tau^j
        self.duration_s = curve.duration_s
        self._pp = PPoly(np.transpose(coeffs[:, ::-1, :], (1, 0, 2)), curve.knots)
        self._derivatives = [self._pp.derivative(k) if k else self._pp for k in range(4)]

    def evaluate(self, t: ArrayLike, order: int = 0) -> np.ndarray:
        times = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), 0.0, self.duration_s)
        if order < len(self._derivatives):
            return self._derivatives[order](times)
        return self._pp.derivative(order)(times)


def _flight_scipy(preset: Preset, curve: PiecewiseBezier, start: np.ndarray, t: np.ndarray):
    """The nominal closed loop on a (time-scaled) curve, flown by the NumPy closed loop and DOP853."""
    from scipy.integrate import solve_ivp

    from cop_app.benchmark import reference

    rhs, control = reference.closed_loop_rhs(preset, PolynomialCurve(curve), preset.vehicle.p_nominal)
    sol = solve_ivp(
        rhs,
        (0.0, curve.duration_s),
        reference.initial_state(start),
        method="DOP853",
        rtol=1e-9,
        atol=1e-11,
        t_eval=np.clip(t, 0.0, curve.duration_s),
    )
    if sol.status != 0:
        raise ExportError(
            f"timescale: the closed loop on the time-scaled reference failed to integrate ({sol.message})"
        )
    y = sol.y.T
    u = np.array([control(tk, yk)[0] for tk, yk in zip(t, y, strict=True)])
    states = y[:, _FLIGHT_STATE_ROWS]
    v = preset.vehicle
    source = (
        f"nominal closed loop (plant and Lee controller at kf = {v.kf!r}, km = {v.km!r}) on the time-scaled "
        "reference, NumPy closed loop of cop_app.benchmark.reference integrated by SciPy DOP853 (rtol 1e-9, atol 1e-11)"
    )
    return states, u, source


def exported_trajectory(
    preset: Preset, z: ArrayLike, start: ArrayLike, target: ArrayLike, options: ExportOptions | None = None
) -> ExportedTrajectory:
    """The numbers every export and the feasibility report are computed from.

    Args:
        preset: the problem (vehicle, gains, T, pieces, dt).
        z: (n_dec,) optimiser vector (interior way-points, then the 3-vector end offset [m]).
        start: (4,) start hover x, y, z [m], yaw [rad] of the plan.
        target: (4,) target x, y, z [m], yaw [rad].
        options: offset, time scale and rate (defaults: none, 1, 100 Hz).
    """
    options = options or ExportOptions()
    structure = FlightStructure(preset)
    z, start, target = _check_inputs(structure, z, start, target)
    offset = options.offset_for(start)
    s = options.timescale
    planned = structure.curve(z, start, target)
    curve = transformed_curve(planned, offset, s)
    t = sample_times(curve.duration_s, options.rate_hz)
    derivs = [curve.evaluate(t, order) for order in range(4)]
    reference = np.hstack([derivs[0], derivs[1], derivs[2], derivs[3][:, :3]])
    v = preset.vehicle
    flat = flat_state_of_curve(curve, t, mass_kg=v.mass_kg, gravity_m_s2=v.gravity_m_s2)
    if s == 1.0:
        states, u, source = _flight_rk4(preset, structure, z, start, target, t)
    else:
        states, u, source = _flight_scipy(preset, transformed_curve(planned, np.zeros(3), s), start, t)
    states = states.copy()
    states[:, 0:3] += offset
    quat_norm_error = float(np.max(np.abs(np.linalg.norm(states[:, 3:7], axis=1) - 1.0)))
    return ExportedTrajectory(
        t_s=t,
        curve=curve,
        reference=reference,
        flat=flat,
        flight_states=states,
        rotor_speed_rev_s=np.sign(u) * np.sqrt(np.abs(u)),
        offset_m=offset,
        timescale=s,
        flight_source=source,
        quat_norm_error=quat_norm_error,
    )
