r"""Chosen trajectories as files a robotics user can fly or replay, and whether a vehicle can fly them.

Two formats, both plain CSV text, each with a JSON sidecar of metadata (``<file>.json``):

**Sampled CSV** (``fmt="csv"``): the reference, its differential-flatness attitude, body rates and thrust, and the
nominal closed-loop flight on one uniform time grid :math:`t_k = k / f_s`, :math:`k = 0, \dots, \lfloor T' f_s
\rfloor`. One column-header line (:func:`sampled_columns`, units in the names), then one row per sample, every
number written with Python's shortest round-trip ``repr`` (lossless). No comment lines by default, so
``pandas.read_csv``, ``numpy.genfromtxt(names=True, delimiter=",")``, ``numpy.loadtxt(skiprows=1)`` and
``csv.DictReader`` read it with their default arguments; ``metadata="comments"`` puts the metadata back as
``# key: value`` lines above the header instead (:func:`read_sampled_csv` reads both).

* Reference columns: the flat outputs :math:`\sigma = (x, y, z, \psi)` of the piecewise Bézier curve (paper
  Sec. II-C) and their time derivatives :math:`\sigma^{(k)}(t_k)`, :math:`k = 0..2` for all four and :math:`k = 3`
  (jerk) for the positions, evaluated exactly at any rate.
* Flatness columns (:mod:`cop_app.core.flatness`): the attitude the Lee controller aims for at zero tracking error
  (quaternion ``q*_d``), the body rates ``w*_d_rad_s`` it implies and the collective thrust ``thrust_d_n`` =
  :math:`m \|\ddot r_d + g e_3\|`: what ``cmdFullState`` and other full-state set-points take.
* Flight columns: the nominal closed loop (plant and Lee controller at the nominal :math:`(k_f, k_m)`,
  docs/DESIGN.md §3 and §5) integrated by the fixed-step RK4 of :mod:`cop_app.core.flight` (step :math:`\Delta t`), resampled by
  linear interpolation between RK4 samples,

  .. math::
      z(t) = (1 - w)\, z_j + w\, z_{j+1}, \qquad j = \lfloor t / \Delta t \rfloor, \quad w = t/\Delta t - j,

  so at :math:`f_s = 1 / \Delta t` the rows *are* the stored RK4 states. The quaternion takes the direction of that
  interpolation and the interpolated length of its two RK4 samples,

  .. math::
      q(t) = \frac{(1 - w)\, q_j + w\, q_{j+1}}{\|(1 - w)\, q_j + w\, q_{j+1}\|}
             \big((1 - w) \|q_j\| + w \|q_{j+1}\|\big),

  so the RK4 samples are reproduced exactly. Rotor speeds are :math:`\omega_i = \operatorname{sign}(u_i)
  \sqrt{|u_i|}` [rev/s] of the interpolated squared speeds :math:`u_i`. With a time scale other than 1 the
  closed loop is flown again on the scaled reference by :func:`cop_app.benchmark.reference.simulate_scipy`'s NumPy
  closed loop and SciPy's DOP853 (rtol 1e-9), since a slower or faster reference is a different flight.

**Polynomial CSV** (``fmt="poly"``): the piecewise-polynomial format of Crazyswarm's ``uav_trajectory.py``,
crazyswarm2 and ``uav_trajectories``: header :data:`cop_app.core.bezier.POLY_CSV_HEADER`, one row per Bézier piece
with its duration and the power-basis coefficients in local time :math:`\tau = t - t_i \in [0, h]`,
:math:`\sigma_d(t) = \sum_{j=0}^{7} c_{i,d,j}\, \tau^j`, no comment lines. A one-piece curve is split exactly
at its middle into two pieces (Crazyswarm's loader reads a one-row file as a 1-D array and fails), or refused
with ``single_piece="refuse"``.

**Export options** (:class:`ExportOptions`): an offset (or the point the file starts at) added to every position,
a time scale :math:`s` (:math:`t' = s t`, so speeds scale by :math:`1/s`, accelerations by :math:`1/s^2`, jerk
by :math:`1/s^3`, body rates by :math:`1/s`), yaw unwrapped (continuous, as planned) or wrapped to
:math:`(-\pi, \pi]` (sampled CSV only: a polynomial's yaw must stay continuous), the quaternion order
(``wxyz`` scalar first, or ``xyzw`` scalar last as ROS), and metadata in a sidecar or in comment lines.
Translation leaves the closed loop unchanged (the controller sees only errors), so the flight is shifted, not
flown again.

Frames: world frame z up (gravity along :math:`-e_3`); quaternions Hamilton, rotating body vectors into the
world frame (:math:`v_\text{world} = R(q)\, v_\text{body}`); body rates in the body frame; rotors numbered as in
the vehicle's layout (:mod:`cop_app.core.model`).

**Feasibility** (:func:`feasibility_report`): speed, acceleration, collective thrust, rotor speeds, tilt, body
rates and the lowest z of the exported reference (flatness) *and* its nominal flight, against the preset's
``[envelope]`` limits and the vehicle's rotor limits; each with value, limit, margin and where it peaks.

This module is application code: it reads the compiled flight through :func:`cop_app.core.flight.get_flight` and the
curve through :class:`cop_app.core.flight.FlightStructure`, and writes nothing to disk itself.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from cop_app.config import MODEL_VERSION, InputError, Preset
from cop_app.core.bezier import N_DIM, POLY_CSV_DEGREE, POLY_CSV_HEADER, PiecewiseBezier, polynomial_rows
from cop_app.core.flatness import FlatState, flat_state_of_curve
from cop_app.core.flight import FlightStructure, get_flight


class ExportError(InputError):
    """An export option or a file to read is invalid (the message names the option or the line)."""


SAMPLED_FORMAT = "cop-sampled-trajectory/2"
"""Value of the ``format`` metadata entry of the sampled CSV; bumped when its columns or meaning change."""

RATE_RANGE_HZ: tuple[float, float] = (1.0, 1000.0)
"""Allowed sample rates of the sampled CSV [Hz], inclusive."""

TIMESCALE_RANGE: tuple[float, float] = (0.1, 10.0)
"""Allowed time scales s (t' = s t), inclusive."""

FORMATS: tuple[str, ...] = ("csv", "poly")
"""Formats of :func:`export_trajectory`: the sampled CSV and the Crazyswarm piecewise-polynomial CSV."""

YAW_MODES: tuple[str, ...] = ("unwrapped", "wrapped")
QUATERNION_ORDERS: tuple[str, ...] = ("wxyz", "xyzw")
METADATA_MODES: tuple[str, ...] = ("sidecar", "comments")
SINGLE_PIECE_MODES: tuple[str, ...] = ("split", "refuse")

REFERENCE_COLUMNS: tuple[str, ...] = (
    "x_d_m",
    "y_d_m",
    "z_d_m",
    "yaw_d_rad",
    "vx_d_m_s",
    "vy_d_m_s",
    "vz_d_m_s",
    "yaw_rate_d_rad_s",
    "ax_d_m_s2",
    "ay_d_m_s2",
    "az_d_m_s2",
    "yaw_acc_d_rad_s2",
    "jx_d_m_s3",
    "jy_d_m_s3",
    "jz_d_m_s3",
)
"""Reference columns: derivative orders 0, 1, 2 of (x, y, z, yaw), then order 3 of (x, y, z)."""

_FLAT_QUAT = {"wxyz": ("qw_d", "qx_d", "qy_d", "qz_d"), "xyzw": ("qx_d", "qy_d", "qz_d", "qw_d")}
_FLIGHT_QUAT = {"wxyz": ("qw", "qx", "qy", "qz"), "xyzw": ("qx", "qy", "qz", "qw")}
_FLAT_REST = ("wx_d_rad_s", "wy_d_rad_s", "wz_d_rad_s", "thrust_d_n")
_FLIGHT_REST = (
    "vx_m_s",
    "vy_m_s",
    "vz_m_s",
    "wx_rad_s",
    "wy_rad_s",
    "wz_rad_s",
    "rotor1_rev_s",
    "rotor2_rev_s",
    "rotor3_rev_s",
    "rotor4_rev_s",
)


def sampled_columns(quaternion: str = "wxyz") -> tuple[str, ...]:
    """Columns of the sampled CSV in file order for a quaternion order (``"wxyz"`` or ``"xyzw"``)."""
    if quaternion not in QUATERNION_ORDERS:
        raise ExportError(f"quaternion: {quaternion!r} is not allowed; expected one of 'wxyz', 'xyzw'")
    flat = (*_FLAT_QUAT[quaternion], *_FLAT_REST)
    flight = ("x_m", "y_m", "z_m", *_FLIGHT_QUAT[quaternion], *_FLIGHT_REST)
    return ("t_s", *REFERENCE_COLUMNS, *flat, *flight)


SAMPLED_COLUMNS: tuple[str, ...] = sampled_columns("wxyz")
"""All columns of the sampled CSV with the default scalar-first quaternions, in file order (41)."""

_FLIGHT_STATE_ROWS = np.r_[0:3, 6:10, 3:6, 10:13]
"""Rows of the closed-loop state Z (r 0:3, v 3:6, q 6:10, omega 10:13): position, quaternion, velocity, rates."""

_POLY_COEFFS = POLY_CSV_DEGREE + 1


# ---------------------------------------------------------------------------------------------------- options
@dataclass(frozen=True)
class ExportOptions:
    """How a trajectory is written (module docstring, "Export options").

    Attributes:
        rate_hz: sample rate of the sampled CSV [Hz] in [1, 1000].
        offset_m: (3,) added to every position [m] (e.g. ``(0, 0, 1)`` after a 1 m takeoff).
        start_at_m: (3,) or None: the file starts here [m] (offset = start_at - planned start); overrides offset.
        timescale: s in [0.1, 10]: t' = s t (2: twice as slow).
        yaw: ``"unwrapped"`` (continuous, as planned) or ``"wrapped"`` to (-pi, pi] (sampled CSV only).
        quaternion: ``"wxyz"`` (scalar first) or ``"xyzw"`` (scalar last, ROS).
        metadata: ``"sidecar"`` (JSON file beside the CSV) or ``"comments"`` (``# key: value`` lines in the CSV).
        single_piece: a one-piece polynomial is ``"split"`` exactly into two pieces, or ``"refuse"``-d.
        floor_z_m: lowest z a flight may reach [m], or None: the admissible box's low z plus the offset.
    """

    rate_hz: float = 100.0
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_at_m: tuple[float, float, float] | None = None
    timescale: float = 1.0
    yaw: str = "unwrapped"
    quaternion: str = "wxyz"
    metadata: str = "sidecar"
    single_piece: str = "split"
    floor_z_m: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "rate_hz", _check_rate(self.rate_hz))
        lo, hi = TIMESCALE_RANGE
        if not _is_number(self.timescale) or not lo <= self.timescale <= hi:
            raise ExportError(f"timescale: {self.timescale!r} is outside the allowed range [{lo:g}, {hi:g}]")
        object.__setattr__(self, "timescale", float(self.timescale))
        for name in ("offset_m", "start_at_m"):
            value = getattr(self, name)
            if value is None:
                continue
            vec = np.asarray(value, dtype=float).ravel() if _all_numbers(value) else np.array([])
            if vec.shape != (3,) or not np.all(np.isfinite(vec)):
                raise ExportError(f"{name}: expected 3 finite numbers X Y Z [m], got {value!r}")
            object.__setattr__(self, name, tuple(float(v) for v in vec))
        for name, allowed in (
            ("yaw", YAW_MODES),
            ("quaternion", QUATERNION_ORDERS),
            ("metadata", METADATA_MODES),
            ("single_piece", SINGLE_PIECE_MODES),
        ):
            if getattr(self, name) not in allowed:
                raise ExportError(
                    f"{name}: {getattr(self, name)!r} is not allowed; expected one of {', '.join(map(repr, allowed))}"
                )
        if self.floor_z_m is not None:
            if not _is_number(self.floor_z_m) or not math.isfinite(self.floor_z_m):
                raise ExportError(f"floor_z_m: expected a finite number [m], got {self.floor_z_m!r}")
            object.__setattr__(self, "floor_z_m", float(self.floor_z_m))

    def offset_for(self, start: ArrayLike) -> np.ndarray:
        """(3,) position offset [m] for a plan that starts at ``start`` (x, y, z[, yaw])."""
        if self.start_at_m is not None:
            return np.asarray(self.start_at_m) - np.asarray(start, dtype=float)[:3]
        return np.asarray(self.offset_m, dtype=float)


# ----------------------------------------------------------------------------------------------------- checks
def _is_number(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, int | float | np.integer | np.floating)


def _all_numbers(value: Any) -> bool:
    try:
        return all(_is_number(v) for v in value)
    except TypeError:
        return False


def _check_rate(rate_hz: float) -> float:
    lo, hi = RATE_RANGE_HZ
    if not _is_number(rate_hz):
        raise ExportError(f"rate_hz: expected a number in [{lo:g}, {hi:g}] Hz, got {rate_hz!r}")
    if not math.isfinite(rate_hz) or not lo <= rate_hz <= hi:
        raise ExportError(f"rate_hz: {rate_hz!r} is outside the allowed range [{lo:g}, {hi:g}] Hz")
    return float(rate_hz)


def _check_inputs(structure: FlightStructure, z: ArrayLike, start: ArrayLike, target: ArrayLike):
    z = np.asarray(z, dtype=float).ravel()
    if z.size != structure.n_dec:
        raise ExportError(f"z: expected {structure.n_dec} entries (interior way-points + end offset), got {z.size}")
    start = np.asarray(start, dtype=float).ravel()
    target = np.asarray(target, dtype=float).ravel()
    for name, v in (("start", start), ("target", target)):
        if v.shape != (N_DIM,) or not np.all(np.isfinite(v)):
            raise ExportError(f"{name}: expected 4 finite numbers x, y, z [m], yaw [rad], got shape {v.shape}")
    return z, start, target


def _options(options: ExportOptions | None, rate_hz: float | None) -> ExportOptions:
    options = options or ExportOptions()
    if rate_hz is not None:
        options = dataclasses.replace(options, rate_hz=rate_hz)
    return options


def _numbers(values: ArrayLike) -> str:
    """Comma-separated shortest round-trip decimal form of floats."""
    return ",".join(map(repr, np.asarray(values, dtype=float).ravel().tolist()))


def _safe_name(text: str) -> str:
    """A file-name fragment: runs of characters other than letters, digits, '-' and '_' become '-'."""
    out = re.sub(r"[^A-Za-z0-9_-]+", "-", str(text)).strip("-")
    return out or "unnamed"


def wrap_angle(angle_rad: ArrayLike) -> np.ndarray:
    """Angles wrapped to (-pi, pi] [rad]."""
    a = np.asarray(angle_rad, dtype=float)
    out = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    return out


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


# ----------------------------------------------------------------------------------------------- feasibility
@dataclass(frozen=True)
class LimitCheck:
    """One limit of the feasibility report.

    Attributes:
        name: the limit's key (``speed_max_m_s``, ``thrust_max_n``, ``z_min_m``, ...).
        value: the worst value over the reference and the nominal flight (max for an upper, min for a lower limit).
        limit: the limit, or None when it is off (then ``ok`` is True).
        kind: ``"max"`` (value must not exceed the limit) or ``"min"`` (must not fall below).
        unit: the unit of value and limit.
        t_s: time of the worst value [s] (exported time axis).
        where: ``"reference"`` or ``"flight"``: which of the two reaches the worst value.
    """

    name: str
    value: float
    limit: float | None
    kind: str
    unit: str
    t_s: float
    where: str

    @property
    def margin(self) -> float | None:
        """Distance to the limit in its unit, positive inside (None when the limit is off)."""
        if self.limit is None:
            return None
        return self.limit - self.value if self.kind == "max" else self.value - self.limit

    @property
    def ok(self) -> bool:
        return self.margin is None or self.margin >= 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "value": self.value,
            "limit": self.limit,
            "kind": self.kind,
            "unit": self.unit,
            "margin": self.margin,
            "ok": self.ok,
            "t_s": self.t_s,
            "where": self.where,
        }


@dataclass(frozen=True)
class FeasibilityReport:
    """Whether a vehicle can fly an exported trajectory: one :class:`LimitCheck` per limit.

    Attributes:
        checks: the limits in a fixed order (speed, acceleration, thrust max/min, rotor speed max/min, tilt,
            body rates xy and z, lowest z).
        vehicle: the airframe's name.
        timescale: the time scale the trajectory was checked at; offset_m: (3,) its offset [m].
    """

    checks: tuple[LimitCheck, ...]
    vehicle: str
    timescale: float = 1.0
    offset_m: tuple[float, ...] = (0.0, 0.0, 0.0)
    notes: tuple[str, ...] = field(default=())

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    @property
    def status(self) -> str:
        """``"feasible"`` or ``"infeasible"``."""
        return "feasible" if self.ok else "infeasible"

    @property
    def violations(self) -> list[str]:
        """One line per violated limit, e.g. ``"speed_max_m_s: 2.31 m/s > 1.5 m/s at t = 3.20 s (reference)"``."""
        out = []
        for c in self.checks:
            if not c.ok:
                sign = ">" if c.kind == "max" else "<"
                out.append(
                    f"{c.name}: {c.value:.4g} {c.unit} {sign} {c.limit:.4g} {c.unit} at t = {c.t_s:.2f} s ({c.where})"
                )
        return out

    def check(self, name: str) -> LimitCheck:
        """The check of one limit by name."""
        for c in self.checks:
            if c.name == name:
                return c
        raise KeyError(name)

    def to_dict(self) -> dict[str, Any]:
        return {
            "status": self.status,
            "vehicle": self.vehicle,
            "timescale": self.timescale,
            "offset_m": list(self.offset_m),
            "checks": [c.to_dict() for c in self.checks],
            "notes": list(self.notes),
        }

    def to_text(self) -> str:
        """A fixed-width table: limit, value, limit, margin, ok, where."""
        rows = [("limit", "value", "allowed", "margin", "ok", "worst at")]
        for c in self.checks:
            bound = "off" if c.limit is None else ("<= " if c.kind == "max" else ">= ") + f"{c.limit:.4g}"
            margin = "" if c.margin is None else f"{c.margin:+.4g}"
            rows.append(
                (
                    c.name,
                    f"{c.value:.4g} {c.unit}",
                    bound,
                    margin,
                    "yes" if c.ok else "NO",
                    f"t = {c.t_s:.2f} s {c.where}",
                )
            )
        widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
        lines = ["  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip() for r in rows]
        lines.insert(1, "  ".join("-" * w for w in widths))
        head = (
            f"feasibility for {self.vehicle} (timescale {self.timescale:g}, offset "
            f"{', '.join(f'{v:g}' for v in self.offset_m)} m): {self.status.upper()}"
        )
        return "\n".join([head, *lines, *self.notes])


def _worst(kind: str, t: np.ndarray, **series: np.ndarray) -> tuple[float, float, str]:
    best = None
    for where, values in series.items():
        values = np.asarray(values, dtype=float)
        finite = np.where(np.isfinite(values), values, np.inf if kind == "max" else -np.inf)
        k = int(np.argmax(finite) if kind == "max" else np.argmin(finite))
        value = float(values[k])
        if not np.isfinite(value):  # a singular flatness sample (free fall): infinitely bad
            value = math.inf if kind == "max" else -math.inf
        if best is None or (value > best[0] if kind == "max" else value < best[0]):
            best = (value, float(t[k]), where)
    return best


def feasibility_of(preset: Preset, traj: ExportedTrajectory, floor_z_m: float | None = None) -> FeasibilityReport:
    """:func:`feasibility_report` of already computed samples (see there)."""
    env, v = preset.envelope, preset.vehicle
    t, ref, flat, X = traj.t_s, traj.reference, traj.flat, traj.flight_states
    speed_ref = np.linalg.norm(ref[:, 4:7], axis=1)
    speed_fl = np.linalg.norm(X[:, 7:10], axis=1)
    acc_ref = np.linalg.norm(ref[:, 8:11], axis=1)
    rotor = traj.rotor_speed_rev_s
    thrust_fl = v.kf * np.sum(np.sign(rotor) * rotor**2, axis=1)
    q = X[:, 3:7] / np.linalg.norm(X[:, 3:7], axis=1)[:, None]
    qw, qx, qy, qz = q.T
    Re3 = np.column_stack([2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx**2 + qy**2)])
    acc_fl = np.linalg.norm((thrust_fl / v.mass_kg)[:, None] * Re3 - [0.0, 0.0, v.gravity_m_s2], axis=1)
    cos_tilt_fl = Re3[:, 2]
    tilt_fl = np.degrees(np.arccos(np.clip(cos_tilt_fl, -1.0, 1.0)))
    tilt_ref = np.degrees(flat.tilt_rad)
    if floor_z_m is None:
        floor_z_m = preset.trajectory.box_position_low[2] + float(traj.offset_m[2])
    thrust_max = 4.0 * v.kf * v.rotor_speed_max_rev_s**2
    thrust_min = 4.0 * v.kf * v.rotor_speed_min_rev_s**2
    rows = [
        ("speed_max_m_s", "max", env.speed_max_m_s, "m/s", {"reference": speed_ref, "flight": speed_fl}),
        ("acceleration_max_m_s2", "max", env.acceleration_max_m_s2, "m/s^2", {"reference": acc_ref, "flight": acc_fl}),
        ("thrust_max_n", "max", thrust_max, "N", {"reference": flat.thrust_n, "flight": thrust_fl}),
        ("thrust_min_n", "min", thrust_min, "N", {"reference": flat.thrust_n, "flight": thrust_fl}),
        ("rotor_speed_max_rev_s", "max", v.rotor_speed_max_rev_s, "rev/s", {"flight": np.max(rotor, axis=1)}),
        ("rotor_speed_min_rev_s", "min", v.rotor_speed_min_rev_s, "rev/s", {"flight": np.min(rotor, axis=1)}),
        ("tilt_max_deg", "max", env.tilt_max_deg, "deg", {"reference": tilt_ref, "flight": tilt_fl}),
        (
            "body_rate_xy_max_rad_s",
            "max",
            env.body_rate_xy_max_rad_s,
            "rad/s",
            {
                "reference": np.linalg.norm(flat.omega_body[:, :2], axis=1),
                "flight": np.linalg.norm(X[:, 10:12], axis=1),
            },
        ),
        (
            "yaw_rate_max_rad_s",
            "max",
            env.yaw_rate_max_rad_s,
            "rad/s",
            {"reference": np.abs(flat.omega_body[:, 2]), "flight": np.abs(X[:, 12])},
        ),
        ("z_min_m", "min", floor_z_m, "m", {"reference": ref[:, 2], "flight": X[:, 2]}),
    ]
    checks = []
    for name, kind, limit, unit, series in rows:
        value, t_worst, where = _worst(kind, t, **series)
        checks.append(LimitCheck(name, value, None if limit is None else float(limit), kind, unit, t_worst, where))
    notes = []
    if np.any(flat.singular):
        notes.append(f"note: the reference is in free fall (zero thrust) at {int(np.sum(flat.singular))} samples")
    return FeasibilityReport(
        checks=tuple(checks),
        vehicle=v.airframe,
        timescale=traj.timescale,
        offset_m=tuple(float(x) for x in traj.offset_m),
        notes=tuple(notes),
    )


def feasibility_report(
    preset: Preset,
    z: ArrayLike,
    start: ArrayLike,
    target: ArrayLike,
    *,
    options: ExportOptions | None = None,
) -> FeasibilityReport:
    r"""Whether the preset's vehicle can fly the exported trajectory (a pure function of its inputs).

    Checks the exported reference (exact curve and its flatness attitude, body rates and thrust) and its nominal
    closed-loop flight at every sample of ``options.rate_hz``, after the offset and time scale of ``options``:

    * ``speed_max_m_s``, ``acceleration_max_m_s2``, ``tilt_max_deg``, ``body_rate_xy_max_rad_s`` (norm of the
      roll and pitch rates), ``yaw_rate_max_rad_s``: the preset's ``[envelope]`` (a limit switched off there is
      reported with ``limit = None``);
    * ``thrust_max_n`` / ``thrust_min_n``: collective thrust against :math:`4 k_f \omega_{max}^2` and
      :math:`4 k_f \omega_{min}^2`; ``rotor_speed_max_rev_s`` / ``rotor_speed_min_rev_s``: the flight's rotors;
    * ``z_min_m``: the lowest z against ``options.floor_z_m`` (default: the box's low z plus the offset).

    Returns:
        :class:`FeasibilityReport` (``status``, ``checks`` with value / limit / margin / ok, ``to_text()``).
    """
    options = options or ExportOptions()
    traj = exported_trajectory(preset, z, start, target, options)
    return feasibility_of(preset, traj, options.floor_z_m)


# ---------------------------------------------------------------------------------------------- sampled CSV
def _measured_envelope(preset: Preset, z, start, target) -> dict[str, float]:
    """The measured envelope of the plan's nominal flight and its reference (:func:`cop_app.core.envelope.measure`)."""
    from cop_app.core import envelope

    nominal = get_flight(preset).nominal(z, start, target)
    curve = FlightStructure(preset).curve(z, start, target)
    return {k: float(v) for k, v in envelope.measure(preset, nominal, curve).items()}


def _metadata(
    preset: Preset,
    z: np.ndarray,
    start: np.ndarray,
    target: np.ndarray,
    traj: ExportedTrajectory,
    options: ExportOptions,
    fmt: str,
    report: FeasibilityReport,
    envelope: Mapping[str, float] | None,
    columns: tuple[str, ...] | None,
    pieces_note: str | None,
) -> dict[str, Any]:
    v = preset.vehicle
    yaw = traj.reference[:, 3]
    yaw_text = (
        f"unwrapped (continuous as planned; spans [{np.min(yaw):.4f}, {np.max(yaw):.4f}] rad)"
        if options.yaw == "unwrapped" or fmt == "poly"
        else "wrapped to (-pi, pi] in yaw_d_rad (the rate and acceleration columns are the continuous curve's)"
    )
    quat_text = {
        "wxyz": "qw qx qy qz, Hamilton, scalar first, body->world (v_world = R(q) v_body)",
        "xyzw": "qx qy qz qw, Hamilton, scalar last (ROS order), body->world (v_world = R(q) v_body)",
    }[options.quaternion]
    tracking = np.linalg.norm(traj.flight_states[:, 0:3] - traj.reference[:, 0:3], axis=1)
    meta: dict[str, Any] = {
        "format": SAMPLED_FORMAT if fmt == "csv" else "crazyswarm-piecewise-polynomial (uav_trajectories)",
        "generator": f"COP Studio ({MODEL_VERSION})",
        "preset": preset.name,
        "problem_key": preset.problem_key(),
        "vehicle": {
            "airframe": v.airframe,
            "layout": v.layout,
            "mass_kg": v.mass_kg,
            "kf_N_per_rev_s2": v.kf,
            "km_m": v.km,
            "rotor_speed_max_rev_s": v.rotor_speed_max_rev_s,
        },
        "start": [float(x) for x in start],
        "target": [float(x) for x in target],
        "offset_m": [float(x) for x in traj.offset_m],
        "timescale": traj.timescale,
        "planned_duration_s": float(preset.trajectory.duration_s),
        "duration_s": float(traj.curve.duration_s),
        "pieces": int(traj.curve.pieces),
        "degree": int(traj.curve.degree),
        "continuity": f"C^{preset.trajectory.n_jc - 1} at the joins (n_jc = {preset.trajectory.n_jc})",
        "yaw": yaw_text,
        "frame": "world, z up, gravity along -z; velocities in the world frame",
        "reference": (
            f"piecewise Bezier, {traj.curve.pieces} pieces of degree {traj.curve.degree}, exact at every sample; "
            "the closed loop does not fly it exactly: the nominal flight lags it by up to "
            f"{float(np.max(tracking)):.4f} m (max over the samples)"
        ),
        "envelope_limits": {k: float(x) if not isinstance(x, bool) else x for k, x in preset.envelope.active.items()},
        "measured_envelope": dict(envelope) if envelope else None,
        "feasibility": report.to_dict(),
    }
    if fmt == "csv":
        meta.update(
            {
                "rate_hz": options.rate_hz,
                "samples": int(traj.t_s.size),
                "columns": list(columns or ()),
                "flight": traj.flight_source,
                "flatness": (
                    "q*_d, w*_d_rad_s, thrust_d_n: attitude, body rates and collective thrust of the reference by "
                    "differential flatness (the Lee controller's desired attitude at zero error)"
                ),
                "quaternion": f"{quat_text}; flight: max | |q| - 1 | = {traj.quat_norm_error:.1e}",
                "angular_velocity": "w* in the body frame, rad/s",
                "rotors": f"rotor speeds in rev/s, sign(u) sqrt(|u|) of the squared speeds u; layout {_layout_text(v.layout)}",
                "units": "s, m, m/s, m/s^2, m/s^3, rad, rad/s, rad/s^2, N, rev/s (suffixes of the column names)",
            }
        )
    else:
        meta.update(
            {
                "columns": list(POLY_CSV_HEADER),
                "coefficients": "per piece: duration [s], then x, y, z, yaw coefficients of tau^0..tau^7 in local time",
                "pieces_note": pieces_note or "",
            }
        )
    return meta


def _layout_text(layout: str) -> str:
    if layout == "x":
        return "'x': 1 front-right, 2 back-right, 3 back-left, 4 front-left (Crazyflie order)"
    return "'+': 1 front +x, 2 left +y, 3 back -x, 4 right -y"


def _sampled_rows(traj: ExportedTrajectory, options: ExportOptions) -> tuple[np.ndarray, tuple[str, ...]]:
    reference = traj.reference.copy()
    if options.yaw == "wrapped":
        reference[:, 3] = wrap_angle(reference[:, 3])
    order = [1, 2, 3, 0] if options.quaternion == "xyzw" else [0, 1, 2, 3]
    flat = np.column_stack([traj.flat.quat_wxyz[:, order], traj.flat.omega_body, traj.flat.thrust_n])
    X = traj.flight_states
    flight = np.column_stack([X[:, 0:3], X[:, 3:7][:, order], X[:, 7:13], traj.rotor_speed_rev_s])
    return np.column_stack([traj.t_s, reference, flat, flight]), sampled_columns(options.quaternion)


def sampled_table(
    preset: Preset,
    z: ArrayLike,
    start: ArrayLike,
    target: ArrayLike,
    *,
    rate_hz: float | None = None,
    options: ExportOptions | None = None,
    envelope: Mapping[str, float] | None = None,
) -> tuple[np.ndarray, dict[str, Any]]:
    """The numbers and metadata of :func:`sampled_csv`, before formatting.

    Args:
        preset: the problem (vehicle, gains, T, pieces, dt).
        z: (n_dec,) optimiser vector (interior way-points, then the 3-vector end offset [m]).
        start: (4,) start hover x, y, z [m], yaw [rad].
        target: (4,) target x, y, z [m], yaw [rad].
        rate_hz: sample rate [Hz] in [1, 1000] (overrides ``options.rate_hz``).
        options: offset, time scale, yaw and quaternion conventions.
        envelope: the result's measured envelope (``OptimizationResult.envelope``) for the metadata; measured
            here when omitted and :mod:`cop_app.core.envelope` exists.

    Returns:
        ``(table (M, 41) in sampled_columns(options.quaternion) order, metadata {key: JSON value})``.

    Raises:
        ValueError: naming ``rate_hz``, ``timescale``, ``offset_m``, ``z``, ``start`` or ``target`` when out of
            range or mis-shaped.
    """
    options = _options(options, rate_hz)
    structure = FlightStructure(preset)
    z, start, target = _check_inputs(structure, z, start, target)
    traj = exported_trajectory(preset, z, start, target, options)
    table, columns = _sampled_rows(traj, options)
    report = feasibility_of(preset, traj, options.floor_z_m)
    if envelope is None:
        envelope = _measured_envelope(preset, z, start, target)
    meta = _metadata(preset, z, start, target, traj, options, "csv", report, envelope, columns, None)
    return table, meta


def _meta_line(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value)


def _csv_text(table: np.ndarray, columns: tuple[str, ...], meta: Mapping[str, Any] | None) -> str:
    out = io.StringIO()
    if meta is not None:
        for key, value in meta.items():
            out.write(f"# {key}: {_meta_line(value)}\n")
    out.write(",".join(columns) + "\n")
    for row in table.tolist():
        out.write(",".join(map(repr, row)) + "\n")
    return out.getvalue()


def sampled_csv(
    preset: Preset,
    z: ArrayLike,
    start: ArrayLike,
    target: ArrayLike,
    *,
    rate_hz: float | None = None,
    options: ExportOptions | None = None,
    envelope: Mapping[str, float] | None = None,
) -> str:
    """The sampled CSV of the reference, its flatness and the nominal closed-loop flight (module docstring).

    Args:
        preset, z, start, target: the plan (see :func:`sampled_table`).
        rate_hz: sample rate [Hz] in [1, 1000]; any rate, independent of the RK4 step.
        options: export options; ``options.metadata == "comments"`` writes the metadata as ``# key: value`` lines
            above the header, else the CSV has the header line and rows only (metadata: :func:`sampled_metadata`).
        envelope: the result's measured envelope, for the metadata.

    Returns:
        The file's text with ``\\n`` line ends.

    Raises:
        ValueError: naming ``rate_hz`` (and the range) for a rate outside [1, 1000] Hz, or another bad option.
    """
    options = _options(options, rate_hz)
    table, meta = sampled_table(preset, z, start, target, options=options, envelope=envelope)
    columns = sampled_columns(options.quaternion)
    return _csv_text(table, columns, meta if options.metadata == "comments" else None)


def read_sampled_csv(text: str) -> dict[str, Any]:
    """Parse a sampled CSV back (with or without ``# key: value`` comment lines).

    Args:
        text: the file's text. Comment lines ``# key: value`` may appear only before the column-header line.

    Returns:
        ``{column name: (M,) float array for every column, "meta": {key: value string}}``.

    Raises:
        ValueError: if there is no column-header line, a column name repeats, or a row has the wrong number of
            fields or a non-number (naming the line).
    """
    meta: dict[str, str] = {}
    lines = text.splitlines()
    i = 0
    while i < len(lines) and (lines[i].startswith("#") or not lines[i].strip()):
        body = lines[i][1:].strip()
        if body:
            key, sep, value = body.partition(":")
            meta[key.strip()] = value.strip() if sep else ""
        i += 1
    if i == len(lines):
        raise ExportError("sampled CSV: no column-header line")
    names = [name.strip() for name in lines[i].split(",")]
    if len(set(names)) != len(names):
        raise ExportError(f"sampled CSV line {i + 1}: repeated column names")
    rows = []
    for number, line in enumerate(lines[i + 1 :], start=i + 2):
        if not line.strip():
            continue
        fields = line.split(",")
        if len(fields) != len(names):
            raise ExportError(f"sampled CSV line {number}: expected {len(names)} fields, got {len(fields)}")
        try:
            rows.append([float(f) for f in fields])
        except ValueError:
            raise ExportError(f"sampled CSV line {number}: not a number in {line[:80]!r}") from None
    data = np.array(rows, dtype=float).reshape(len(rows), len(names))
    out: dict[str, Any] = {name: data[:, k].copy() for k, name in enumerate(names)}
    out["meta"] = meta
    return out


# ------------------------------------------------------------------------------------------- polynomial CSV
def _poly_curve(curve: PiecewiseBezier, options: ExportOptions) -> tuple[PiecewiseBezier, str | None]:
    if options.yaw == "wrapped":
        raise ExportError(
            "yaw: 'wrapped' applies to the sampled CSV only; a polynomial's yaw must stay continuous "
            "(use yaw='unwrapped' for fmt='poly')"
        )
    if curve.pieces > 1:
        return curve, None
    if options.single_piece == "refuse":
        raise ExportError(
            "single_piece: a one-piece trajectory gives a one-row polynomial file, which Crazyswarm's loader "
            "(numpy.loadtxt without ndmin=2) cannot read; use single_piece='split' or more trajectory.pieces"
        )
    return split_pieces(curve), "the one-piece curve was split exactly at its middle into two pieces"


def polynomial_csv(
    preset: Preset, z: ArrayLike, start: ArrayLike, target: ArrayLike, *, options: ExportOptions | None = None
) -> str:
    """The Crazyswarm / uav_trajectories piecewise-polynomial CSV of the reference curve.

    Args:
        preset: the problem.
        z: (n_dec,) optimiser vector.
        start: (4,) start x, y, z [m], yaw [rad].
        target: (4,) target x, y, z [m], yaw [rad].
        options: offset and time scale (applied to the coefficients exactly); ``single_piece`` for one-piece curves.

    Returns:
        Header :data:`cop_app.core.bezier.POLY_CSV_HEADER`, then one row per piece: ``duration [s], x^0..x^7,
        y^0..y^7, z^0..z^7, yaw^0..yaw^7`` (coefficient of :math:`\\tau^j` in m/s^j or rad/s^j). No comments.

    Raises:
        ValueError: for ``yaw="wrapped"``, or a one-piece curve with ``single_piece="refuse"``.
    """
    options = options or ExportOptions()
    structure = FlightStructure(preset)
    z, start, target = _check_inputs(structure, z, start, target)
    curve = transformed_curve(structure.curve(z, start, target), options.offset_for(start), options.timescale)
    curve, _ = _poly_curve(curve, options)
    rows = polynomial_rows(curve, POLY_CSV_DEGREE)
    return ",".join(POLY_CSV_HEADER) + "\n" + "".join(_numbers(row) + "\n" for row in rows)


def _header_names(line: str) -> list[str]:
    """Column names of a polynomial CSV header: a leading '#' (numpy.savetxt's header) and case are ignored."""
    body = line.strip()
    if body.startswith("#"):
        body = body[1:]
    names = [f.strip().lower() for f in body.split(",")]
    while names and not names[-1]:
        names.pop()
    return names


def read_polynomial_csv(text: str) -> list[tuple[float, np.ndarray]]:
    """Parse a piecewise-polynomial CSV: this module's, Crazyswarm's, crazyswarm2's or uav_trajectories'.

    Accepted header variants (the first 33 names, case-insensitive): ``duration,x^0,...,yaw^7`` (this module,
    crazyswarm2's ``single_piece.csv``), ``Duration,x^0,...`` (Crazyswarm's ``takeoff.csv``, crazyswarm2's
    ``traj0.csv``), ``# duration,x^0,...`` (uav_trajectories' ``savecsv``, numpy.savetxt's header); a trailing
    comma, spaces around the fields and CRLF line ends. Other ``#`` lines before the header are skipped.

    Args:
        text: the file's text.

    Returns:
        ``[(duration [s], coeffs (4, 8))]`` per piece; ``coeffs[d, j]`` multiplies :math:`\\tau^j` for flat
        output d = x, y, z, yaw.

    Raises:
        ValueError: for a different header, a short row, a non-number or a non-positive duration (naming the line).
    """
    lines = [(n, line) for n, line in enumerate(text.splitlines(), start=1) if line.strip()]
    width = len(POLY_CSV_HEADER)
    expected = [name.lower() for name in POLY_CSV_HEADER]
    header_at = None
    for k, (_, line) in enumerate(lines):
        if _header_names(line)[:width] == expected:
            header_at = k
            break
        if not line.lstrip().startswith("#"):
            break
    if header_at is None:
        raise ExportError(
            "polynomial CSV: the header must start with duration,x^0,...,yaw^7 (or Duration, or '# duration')"
        )

    def fields(line: str) -> list[str]:
        parts = [f.strip() for f in line.split(",")]
        while parts and not parts[-1]:
            parts.pop()
        return parts

    pieces = []
    for number, line in lines[header_at + 1 :]:
        if line.lstrip().startswith("#"):
            continue
        parts = fields(line)
        if len(parts) < width:
            raise ExportError(f"polynomial CSV line {number}: expected {width} fields, got {len(parts)}")
        try:
            values = np.array([float(f) for f in parts[:width]])
        except ValueError:
            raise ExportError(f"polynomial CSV line {number}: not a number in {line[:80]!r}") from None
        if not values[0] > 0.0:
            raise ExportError(f"polynomial CSV line {number}: duration must be > 0, got {values[0]!r}")
        pieces.append((float(values[0]), values[1:].reshape(N_DIM, _POLY_COEFFS)))
    return pieces


def evaluate_polynomial_csv(rows: list[tuple[float, np.ndarray]], t: ArrayLike, order: int = 0) -> np.ndarray:
    """Positions and yaw (or their ``order``-th time derivative) of a piecewise-polynomial trajectory.

    Args:
        rows: ``[(duration [s], coeffs (4, n_coeffs))]`` as :func:`read_polynomial_csv` returns; pieces follow
            each other from t = 0.
        t: (M,) or scalar times [s], clipped to [0, total duration]. On a join the later piece is used.
        order: derivative order >= 0.

    Returns:
        (M, 4) x, y, z [m], yaw [rad] (per s^order).
    """
    if not rows:
        raise ExportError("rows: expected at least one piece")
    durations = np.array([d for d, _ in rows], dtype=float)
    coeffs = np.stack([np.asarray(c, dtype=float) for _, c in rows])  # (n, 4, K)
    for _ in range(order):
        K = coeffs.shape[2]
        coeffs = coeffs[:, :, 1:] * np.arange(1, K, dtype=float) if K > 1 else np.zeros_like(coeffs)
    starts = np.concatenate([[0.0], np.cumsum(durations)])
    times = np.clip(np.atleast_1d(np.asarray(t, dtype=float)).ravel(), 0.0, starts[-1])
    index = np.clip(np.searchsorted(starts, times, side="right") - 1, 0, len(rows) - 1)
    tau = times - starts[index]
    c = coeffs[index]  # (M, 4, K)
    out = c[:, :, -1].copy()
    for j in range(c.shape[2] - 2, -1, -1):  # Horner
        out = out * tau[:, None] + c[:, :, j]
    return out


# ------------------------------------------------------------------------------------------------ one entry
@dataclass(frozen=True)
class ExportBundle:
    """The files of one export and the feasibility report they carry.

    Attributes:
        files: ``{file name: UTF-8 bytes}``: the CSV first, then its JSON sidecar (with ``metadata="sidecar"``).
        report: the feasibility of the exported trajectory for the preset's vehicle.
        metadata: the sidecar's content.
    """

    files: dict[str, bytes]
    report: FeasibilityReport
    metadata: dict[str, Any]

    @property
    def main(self) -> tuple[str, bytes]:
        """(name, bytes) of the CSV."""
        name = next(iter(self.files))
        return name, self.files[name]


def export_bundle(
    preset: Preset,
    z: ArrayLike,
    start: ArrayLike,
    target: ArrayLike,
    *,
    fmt: str,
    options: ExportOptions | None = None,
    label: str = "trajectory",
    envelope: Mapping[str, float] | None = None,
) -> ExportBundle:
    """A trajectory as files: the CSV (``fmt`` ``"csv"`` or ``"poly"``) and its JSON sidecar, with the
    feasibility report.

    Names: ``cop_<preset>_<label>.csv`` / ``cop_<preset>_<label>_poly.csv`` and ``<that>.json``, with characters
    other than letters, digits, ``-`` and ``_`` replaced by ``-``.

    Raises:
        ValueError: naming ``format`` and the allowed values for another ``fmt``, or the bad option.
    """
    if fmt not in FORMATS:
        raise ExportError(f"format: {fmt!r} is not allowed; expected one of {', '.join(map(repr, FORMATS))}")
    options = options or ExportOptions()
    structure = FlightStructure(preset)
    z, start, target = _check_inputs(structure, z, start, target)
    stem = f"cop_{_safe_name(preset.name)}_{_safe_name(label)}"
    traj = exported_trajectory(preset, z, start, target, options)
    report = feasibility_of(preset, traj, options.floor_z_m)
    if envelope is None:
        envelope = _measured_envelope(preset, z, start, target)
    if fmt == "csv":
        table, columns = _sampled_rows(traj, options)
        meta = _metadata(preset, z, start, target, traj, options, "csv", report, envelope, columns, None)
        name = f"{stem}.csv"
        text = _csv_text(table, columns, meta if options.metadata == "comments" else None)
    else:
        curve, note = _poly_curve(traj.curve, options)
        meta = _metadata(preset, z, start, target, traj, options, "poly", report, envelope, None, note)
        meta["pieces"] = int(curve.pieces)  # after a split of a one-piece curve
        name = f"{stem}_poly.csv"
        rows = polynomial_rows(curve, POLY_CSV_DEGREE)
        text = ",".join(POLY_CSV_HEADER) + "\n" + "".join(_numbers(row) + "\n" for row in rows)
    files = {name: text.encode("utf-8")}
    if options.metadata == "sidecar" or fmt == "poly":
        files[f"{name}.json"] = (json.dumps(meta, indent=2, default=float) + "\n").encode("utf-8")
    return ExportBundle(files=files, report=report, metadata=meta)


def export_trajectory(
    preset: Preset,
    z: ArrayLike,
    start: ArrayLike,
    target: ArrayLike,
    *,
    fmt: str,
    rate_hz: float | None = None,
    label: str = "trajectory",
    options: ExportOptions | None = None,
) -> tuple[str, bytes]:
    """The CSV of :func:`export_bundle` alone (one downloadable file).

    Without ``options`` the sampled CSV carries its metadata as ``# key: value`` lines (one file has no sidecar);
    pass ``ExportOptions(metadata="sidecar")`` for the plain CSV (and use :func:`export_bundle` for the sidecar).

    Args:
        preset: the problem.
        z: (n_dec,) optimiser vector.
        start: (4,) start x, y, z [m], yaw [rad].
        target: (4,) target x, y, z [m], yaw [rad].
        fmt: ``"csv"`` (sampled reference + nominal flight) or ``"poly"`` (Crazyswarm piecewise polynomial).
        rate_hz: sample rate of ``"csv"`` [Hz] in [1, 1000] (overrides ``options.rate_hz``); ignored by ``"poly"``.
        label: what the trajectory is (a kind such as ``"cop"`` or a point label); goes into the file name.
        options: export options (offset, time scale, yaw, quaternion order, metadata placement).

    Returns:
        ``(file name, UTF-8 bytes)``.

    Raises:
        ValueError: naming ``format`` and the allowed values for another ``fmt``; naming ``rate_hz`` for a bad rate.
    """
    if fmt not in FORMATS:
        raise ExportError(f"format: {fmt!r} is not allowed; expected one of {', '.join(map(repr, FORMATS))}")
    options = _options(options or ExportOptions(metadata="comments"), rate_hz)
    return export_bundle(preset, z, start, target, fmt=fmt, options=options, label=label).main
