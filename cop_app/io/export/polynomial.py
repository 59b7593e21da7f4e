"""The Crazyswarm piecewise-polynomial CSV, its reader and its evaluation."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from cop_app.config import Preset
from cop_app.core.bezier import N_DIM, POLY_CSV_DEGREE, POLY_CSV_HEADER, PiecewiseBezier, polynomial_rows
from cop_app.core.flight import FlightStructure
from cop_app.io.export.options import _POLY_COEFFS, ExportError, ExportOptions, _check_inputs, _numbers
from cop_app.io.export.trajectory import split_pieces, transformed_curve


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
    header_at = _header_line(lines)
    pieces = []
    for number, line in lines[header_at + 1 :]:
        if not line.lstrip().startswith("#"):
            pieces.append(_piece(number, line))
    return pieces


def _header_line(lines: list[tuple[int, str]]) -> int:
    """Index in ``lines`` of the header: the first line, after ``#`` comment lines, naming the columns."""
    width = len(POLY_CSV_HEADER)
    expected = [name.lower() for name in POLY_CSV_HEADER]
    for k, (_, line) in enumerate(lines):
        if _header_names(line)[:width] == expected:
            return k
        if not line.lstrip().startswith("#"):
            break
    raise ExportError(
        "polynomial CSV: the header must start with duration,x^0,...,yaw^7 (or Duration, or '# duration')"
    )


def _fields(line: str) -> list[str]:
    """The comma-separated fields of a line, stripped, without trailing empty ones (a trailing comma)."""
    parts = [f.strip() for f in line.split(",")]
    while parts and not parts[-1]:
        parts.pop()
    return parts


def _piece(number: int, line: str) -> tuple[float, np.ndarray]:
    """(duration [s], coeffs (4, 8)) of data line ``number``, checked."""
    width = len(POLY_CSV_HEADER)
    parts = _fields(line)
    if len(parts) < width:
        raise ExportError(f"polynomial CSV line {number}: expected {width} fields, got {len(parts)}")
    try:
        values = np.array([float(f) for f in parts[:width]])
    except ValueError:
        raise ExportError(f"polynomial CSV line {number}: not a number in {line[:80]!r}") from None
    if not values[0] > 0.0:
        raise ExportError(f"polynomial CSV line {number}: duration must be > 0, got {values[0]!r}")
    return float(values[0]), values[1:].reshape(N_DIM, _POLY_COEFFS)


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
