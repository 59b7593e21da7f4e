"""Export options, the sampled CSV's columns and format constants, and the checks of what a user gives."""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from cop_app.config import InputError
from cop_app.core.bezier import N_DIM, POLY_CSV_DEGREE
from cop_app.core.flight import FlightStructure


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
