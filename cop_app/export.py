r"""Chosen trajectories as files a robotics user can fly or replay.

Two formats, both plain CSV text:

**Sampled CSV** (``fmt="csv"``): the reference and the nominal closed-loop flight on one uniform time grid
:math:`t_k = k / f_s`, :math:`k = 0, \dots, \lfloor T f_s \rfloor` (:math:`f_s` = ``rate_hz``). A block of
``# key: value`` comment lines (preset, problem key, target, duration, rate, units and frames), one column-header
line (:data:`SAMPLED_COLUMNS`, units in the names), then one row per sample, every number written with Python's
shortest round-trip ``repr`` (lossless).

* Reference columns: the flat outputs :math:`\sigma = (x, y, z, \psi)` of the piecewise Bézier curve (paper
  Sec. II-C) and their time derivatives :math:`\sigma^{(k)}(t_k)`, :math:`k = 0..2` for all four and :math:`k = 3`
  (jerk) for the positions, evaluated exactly at any rate (the curve is continuous).
* Flight columns: the nominal closed loop (plant and Lee controller at the nominal :math:`(k_f, k_m)`, brief
  Sec. 3 and 5) integrated by the fixed-step RK4 of :mod:`cop_app.flight` (step :math:`\Delta t`), resampled by
  linear interpolation between RK4 samples,

  .. math::
      z(t) = (1 - w)\, z_j + w\, z_{j+1}, \qquad j = \lfloor t / \Delta t \rfloor, \quad w = t/\Delta t - j,

  so at :math:`f_s = 1 / \Delta t` the rows *are* the stored RK4 states. The quaternion takes the direction of that
  interpolation and the interpolated length of its two RK4 samples,

  .. math::
      q(t) = \frac{(1 - w)\, q_j + w\, q_{j+1}}{\|(1 - w)\, q_j + w\, q_{j+1}\|}
             \big((1 - w) \|q_j\| + w \|q_{j+1}\|\big),

  so it stays as close to unit length as RK4 keeps it (its small drift is kept, not hidden, and the header states
  the largest :math:`|\|q\| - 1|` of the file) and the RK4 samples are reproduced exactly. Rotor speeds are :math:`\omega_i = \operatorname{sign}(u_i)\sqrt{|u_i|}` [rev/s]
  of the interpolated squared speeds :math:`u_i` [(rev/s)^2]; a negative value marks a commanded negative
  :math:`u_i`, which no real rotor delivers.

Frames: world frame z up (ENU-like, gravity along :math:`-e_3`); quaternion ``(qw, qx, qy, qz)`` Hamilton, scalar
first, rotating body vectors into the world frame (:math:`v_\text{world} = R(q)\, v_\text{body}`); body rates
``omega_body`` in the body frame; rotors in the "+" layout of :mod:`cop_app.model` (1 front +x, 2 left +y,
3 back -x, 4 right -y).

**Polynomial CSV** (``fmt="poly"``): the piecewise-polynomial format of Crazyswarm's ``uav_trajectory.py`` and
``uav_trajectories``: header :data:`cop_app.bezier.POLY_CSV_HEADER`, one row per Bézier piece with its duration
and the power-basis coefficients in local time :math:`\tau = t - t_i \in [0, h]`,

.. math::
    \sigma_d(t) = \sum_{j=0}^{7} c_{i,d,j}\, \tau^j ,

written without comment lines (that format's readers expect none).

This module is application code: it reads the compiled flight through :func:`cop_app.flight.get_flight` and the
curve through :class:`cop_app.flight.FlightStructure`, and writes nothing to disk itself.
"""

from __future__ import annotations

import io
import math
import re
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from cop_app.bezier import N_DIM, POLY_CSV_DEGREE, POLY_CSV_HEADER, polynomial_rows
from cop_app.config import MODEL_VERSION, Preset
from cop_app.flight import FlightStructure, get_flight

SAMPLED_FORMAT = "cop-sampled-trajectory/1"
"""Value of the ``format`` header line of the sampled CSV; bumped when its columns or meaning change."""

RATE_RANGE_HZ: tuple[float, float] = (1.0, 1000.0)
"""Allowed sample rates of the sampled CSV [Hz], inclusive."""

FORMATS: tuple[str, ...] = ("csv", "poly")
"""Formats of :func:`export_trajectory`: the sampled CSV and the Crazyswarm piecewise-polynomial CSV."""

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

FLIGHT_COLUMNS: tuple[str, ...] = (
    "x_m",
    "y_m",
    "z_m",
    "qw",
    "qx",
    "qy",
    "qz",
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
"""Nominal-flight columns: position, quaternion wxyz body->world, velocity (world), body rates, rotor speeds."""

SAMPLED_COLUMNS: tuple[str, ...] = ("t_s", *REFERENCE_COLUMNS, *FLIGHT_COLUMNS)
"""All columns of the sampled CSV, in file order (33)."""

_FLIGHT_STATE_ROWS = np.r_[0:3, 6:10, 3:6, 10:13]
"""Rows of the closed-loop state Z (r 0:3, v 3:6, q 6:10, omega 10:13) in the order of FLIGHT_COLUMNS."""

_POLY_COEFFS = POLY_CSV_DEGREE + 1


# ----------------------------------------------------------------------------------------------------- checks
def _check_rate(rate_hz: float) -> float:
    lo, hi = RATE_RANGE_HZ
    if isinstance(rate_hz, bool) or not isinstance(rate_hz, int | float | np.integer | np.floating):
        raise ValueError(f"rate_hz: expected a number in [{lo:g}, {hi:g}] Hz, got {rate_hz!r}")
    if not math.isfinite(rate_hz) or not lo <= rate_hz <= hi:
        raise ValueError(f"rate_hz: {rate_hz!r} is outside the allowed range [{lo:g}, {hi:g}] Hz")
    return float(rate_hz)


def _check_inputs(structure: FlightStructure, z: ArrayLike, start: ArrayLike, target: ArrayLike):
    z = np.asarray(z, dtype=float).ravel()
    if z.size != structure.n_dec:
        raise ValueError(f"z: expected {structure.n_dec} entries (interior way-points + end offset), got {z.size}")
    start = np.asarray(start, dtype=float).ravel()
    target = np.asarray(target, dtype=float).ravel()
    for name, v in (("start", start), ("target", target)):
        if v.shape != (N_DIM,) or not np.all(np.isfinite(v)):
            raise ValueError(f"{name}: expected 4 finite numbers x, y, z [m], yaw [rad], got shape {v.shape}")
    return z, start, target


def _numbers(values: ArrayLike) -> str:
    """Comma-separated shortest round-trip decimal form of floats."""
    return ",".join(map(repr, np.asarray(values, dtype=float).ravel().tolist()))


def _safe_name(text: str) -> str:
    """A file-name fragment: runs of characters other than letters, digits, '-' and '_' become '-'."""
    out = re.sub(r"[^A-Za-z0-9_-]+", "-", str(text)).strip("-")
    return out or "unnamed"


# ---------------------------------------------------------------------------------------------- sampled CSV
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


def sampled_table(
    preset: Preset, z: ArrayLike, start: ArrayLike, target: ArrayLike, *, rate_hz: float = 100.0
) -> tuple[np.ndarray, dict[str, str]]:
    """The numbers and header lines of :func:`sampled_csv`, before formatting.

    Args:
        preset: the problem (vehicle, gains, T, pieces, dt).
        z: (n_dec,) optimiser vector (interior way-points, then the 3-vector end offset [m]).
        start: (4,) start hover x, y, z [m], yaw [rad].
        target: (4,) target x, y, z [m], yaw [rad].
        rate_hz: sample rate [Hz] in [1, 1000].

    Returns:
        ``(table (M, 33) in SAMPLED_COLUMNS order, meta {key: value} of the header lines)``.

    Raises:
        ValueError: naming ``rate_hz``, ``z``, ``start`` or ``target`` when out of range or mis-shaped.
    """
    rate_hz = _check_rate(rate_hz)
    structure = FlightStructure(preset)
    z, start, target = _check_inputs(structure, z, start, target)
    duration = preset.trajectory.duration_s
    t = sample_times(duration, rate_hz)

    curve = structure.curve(z, start, target)
    derivs = [curve.evaluate(t, order) for order in range(4)]  # each (M, 4)
    reference = np.hstack([derivs[0], derivs[1], derivs[2], derivs[3][:, :3]])

    nominal = get_flight(preset).nominal(z, start, target)
    Z = nominal["Z"]
    states = _interpolate(Z[_FLIGHT_STATE_ROWS], structure.dt, t).T  # (M, 13)
    # quaternion: direction of the linear interpolation, length interpolated from the RK4 samples' lengths
    quat_len = _interpolate(np.linalg.norm(Z[6:10], axis=0)[None, :], structure.dt, t)[0]
    states[:, 3:7] *= (quat_len / np.linalg.norm(states[:, 3:7], axis=1))[:, None]
    u = _interpolate(nominal["U"], structure.dt, t).T  # (M, 4) (rev/s)^2
    rotor_speed_rev_s = np.sign(u) * np.sqrt(np.abs(u))
    table = np.column_stack([t, reference, states, rotor_speed_rev_s])

    quat_norm_error = float(np.max(np.abs(np.linalg.norm(states[:, 3:7], axis=1) - 1.0)))
    v = preset.vehicle
    meta = {
        "format": SAMPLED_FORMAT,
        "generator": f"COP Studio ({MODEL_VERSION})",
        "preset": preset.name,
        "problem_key": preset.problem_key(),
        "start": _numbers(start),
        "target": _numbers(target),
        "duration_s": repr(float(duration)),
        "rate_hz": repr(rate_hz),
        "samples": str(t.size),
        "flight": (
            f"nominal closed loop (plant and Lee controller at kf = {v.kf!r}, km = {v.km!r}), fixed-step RK4 "
            f"dt = {structure.dt!r} s, linearly interpolated to the rate; integrator state starts at 0"
        ),
        "reference": f"piecewise Bezier, {curve.pieces} pieces of degree {curve.degree}, exact at every sample",
        "frame": "world, z up, gravity along -z; velocities in the world frame",
        "quaternion": (
            "qw qx qy qz, Hamilton, scalar first, body->world (v_world = R(q) v_body); normalised linear "
            f"interpolation scaled to the RK4 samples' length: max | |q| - 1 | = {quat_norm_error:.1e}"
        ),
        "angular_velocity": "wx wy wz in the body frame, rad/s",
        "rotors": (
            "rotor speeds in rev/s, sign(u) sqrt(|u|) of the squared speeds u; '+' layout: 1 front +x, 2 left +y, "
            "3 back -x, 4 right -y"
        ),
        "units": "s, m, m/s, m/s^2, m/s^3, rad, rad/s, rad/s^2, rev/s (suffixes of the column names)",
    }
    return table, meta


def sampled_csv(preset: Preset, z: ArrayLike, start: ArrayLike, target: ArrayLike, *, rate_hz: float = 100.0) -> str:
    """The sampled CSV of the reference and the nominal closed-loop flight (see the module docstring).

    Args:
        preset: the problem.
        z: (n_dec,) optimiser vector.
        start: (4,) start x, y, z [m], yaw [rad].
        target: (4,) target x, y, z [m], yaw [rad].
        rate_hz: sample rate [Hz] in [1, 1000]; any rate, independent of the RK4 step.

    Returns:
        The file's text: ``# key: value`` lines, the column-header line (:data:`SAMPLED_COLUMNS`), one row per
        sample; ``\\n`` line ends.

    Raises:
        ValueError: naming ``rate_hz`` (and the range) for a rate outside [1, 1000] Hz.
    """
    table, meta = sampled_table(preset, z, start, target, rate_hz=rate_hz)
    out = io.StringIO()
    for key, value in meta.items():
        out.write(f"# {key}: {value}\n")
    out.write(",".join(SAMPLED_COLUMNS) + "\n")
    for row in table.tolist():
        out.write(",".join(map(repr, row)) + "\n")
    return out.getvalue()


def read_sampled_csv(text: str) -> dict[str, Any]:
    """Parse a sampled CSV back.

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
        raise ValueError("sampled CSV: no column-header line")
    names = [name.strip() for name in lines[i].split(",")]
    if len(set(names)) != len(names):
        raise ValueError(f"sampled CSV line {i + 1}: repeated column names")
    rows = []
    for number, line in enumerate(lines[i + 1 :], start=i + 2):
        if not line.strip():
            continue
        fields = line.split(",")
        if len(fields) != len(names):
            raise ValueError(f"sampled CSV line {number}: expected {len(names)} fields, got {len(fields)}")
        try:
            rows.append([float(f) for f in fields])
        except ValueError:
            raise ValueError(f"sampled CSV line {number}: not a number in {line[:80]!r}") from None
    data = np.array(rows, dtype=float).reshape(len(rows), len(names))
    out: dict[str, Any] = {name: data[:, k].copy() for k, name in enumerate(names)}
    out["meta"] = meta
    return out


# ------------------------------------------------------------------------------------------- polynomial CSV
def polynomial_csv(preset: Preset, z: ArrayLike, start: ArrayLike, target: ArrayLike) -> str:
    """The Crazyswarm / uav_trajectories piecewise-polynomial CSV of the reference curve.

    Args:
        preset: the problem.
        z: (n_dec,) optimiser vector.
        start: (4,) start x, y, z [m], yaw [rad].
        target: (4,) target x, y, z [m], yaw [rad].

    Returns:
        Header :data:`cop_app.bezier.POLY_CSV_HEADER`, then one row per piece: ``duration [s], x^0..x^7,
        y^0..y^7, z^0..z^7, yaw^0..yaw^7`` (coefficient of :math:`\\tau^j` in m/s^j or rad/s^j). No comments.
    """
    structure = FlightStructure(preset)
    z, start, target = _check_inputs(structure, z, start, target)
    rows = polynomial_rows(structure.curve(z, start, target), POLY_CSV_DEGREE)
    return ",".join(POLY_CSV_HEADER) + "\n" + "".join(_numbers(row) + "\n" for row in rows)


def read_polynomial_csv(text: str) -> list[tuple[float, np.ndarray]]:
    """Parse a piecewise-polynomial CSV (this module's, Crazyswarm's or uav_trajectories').

    Args:
        text: header line whose first 33 names are :data:`cop_app.bezier.POLY_CSV_HEADER`, then one row per
            piece. Trailing empty fields (a trailing comma) are ignored.

    Returns:
        ``[(duration [s], coeffs (4, 8))]`` per piece; ``coeffs[d, j]`` multiplies :math:`\\tau^j` for flat
        output d = x, y, z, yaw.

    Raises:
        ValueError: for a different header, a short row, a non-number or a non-positive duration (naming the line).
    """
    lines = [line for line in text.splitlines() if line.strip()]
    width = len(POLY_CSV_HEADER)

    def fields(line: str) -> list[str]:
        parts = [f.strip() for f in line.split(",")]
        while parts and not parts[-1]:
            parts.pop()
        return parts

    if not lines or fields(lines[0])[:width] != POLY_CSV_HEADER:
        raise ValueError(f"polynomial CSV: the header must start with {','.join(POLY_CSV_HEADER[:3])},...,yaw^7")
    pieces = []
    for number, line in enumerate(lines[1:], start=2):
        parts = fields(line)
        if len(parts) < width:
            raise ValueError(f"polynomial CSV line {number}: expected {width} fields, got {len(parts)}")
        try:
            values = np.array([float(f) for f in parts[:width]])
        except ValueError:
            raise ValueError(f"polynomial CSV line {number}: not a number in {line[:80]!r}") from None
        if not values[0] > 0.0:
            raise ValueError(f"polynomial CSV line {number}: duration must be > 0, got {values[0]!r}")
        pieces.append((float(values[0]), values[1:].reshape(N_DIM, _POLY_COEFFS)))
    return pieces


def evaluate_polynomial_csv(rows: list[tuple[float, np.ndarray]], t: ArrayLike) -> np.ndarray:
    """Positions and yaw of a piecewise-polynomial trajectory (as :func:`read_polynomial_csv` returns it).

    Args:
        rows: ``[(duration [s], coeffs (4, n_coeffs))]``; pieces follow each other from t = 0.
        t: (M,) or scalar times [s], clipped to [0, total duration]. On a join the later piece is used.

    Returns:
        (M, 4) x, y, z [m], yaw [rad].
    """
    if not rows:
        raise ValueError("rows: expected at least one piece")
    durations = np.array([d for d, _ in rows], dtype=float)
    coeffs = np.stack([np.asarray(c, dtype=float) for _, c in rows])  # (n, 4, K)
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
def export_trajectory(
    preset: Preset,
    z: ArrayLike,
    start: ArrayLike,
    target: ArrayLike,
    *,
    fmt: str,
    rate_hz: float = 100.0,
    label: str = "trajectory",
) -> tuple[str, bytes]:
    """A trajectory as a downloadable file.

    Args:
        preset: the problem.
        z: (n_dec,) optimiser vector.
        start: (4,) start x, y, z [m], yaw [rad].
        target: (4,) target x, y, z [m], yaw [rad].
        fmt: ``"csv"`` (sampled reference + nominal flight) or ``"poly"`` (Crazyswarm piecewise polynomial).
        rate_hz: sample rate of ``"csv"`` [Hz] in [1, 1000]; ignored by ``"poly"``.
        label: what the trajectory is (a kind such as ``"cop"`` or a point label); goes into the file name.

    Returns:
        ``(file name, UTF-8 bytes)``; names ``cop_<preset>_<label>.csv`` and ``cop_<preset>_<label>_poly.csv``,
        with characters other than letters, digits, ``-`` and ``_`` replaced by ``-``.

    Raises:
        ValueError: naming ``format`` and the allowed values for another ``fmt``; naming ``rate_hz`` for a bad rate.
    """
    if fmt not in FORMATS:
        raise ValueError(f"format: {fmt!r} is not allowed; expected one of {', '.join(map(repr, FORMATS))}")
    stem = f"cop_{_safe_name(preset.name)}_{_safe_name(label)}"
    if fmt == "csv":
        return f"{stem}.csv", sampled_csv(preset, z, start, target, rate_hz=rate_hz).encode("utf-8")
    return f"{stem}_poly.csv", polynomial_csv(preset, z, start, target).encode("utf-8")
