"""The sampled CSV: metadata, table, text, and its reader."""

from __future__ import annotations

import io
import json
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from cop_app.config import MODEL_VERSION, Preset, VehicleParams
from cop_app.core.bezier import POLY_CSV_HEADER
from cop_app.core.flight import FlightStructure, get_flight
from cop_app.io.export.feasibility import FeasibilityReport, feasibility_of
from cop_app.io.export.options import (
    SAMPLED_FORMAT,
    ExportError,
    ExportOptions,
    _check_inputs,
    _options,
    sampled_columns,
    wrap_angle,
)
from cop_app.io.export.trajectory import ExportedTrajectory, exported_trajectory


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
    meta: dict[str, Any] = {
        "format": SAMPLED_FORMAT if fmt == "csv" else "crazyswarm-piecewise-polynomial (uav_trajectories)",
        "generator": f"COP Studio ({MODEL_VERSION})",
        "preset": preset.name,
        "problem_key": preset.problem_key(),
        "vehicle": _vehicle_metadata(preset.vehicle),
        "start": [float(x) for x in start],
        "target": [float(x) for x in target],
        "offset_m": [float(x) for x in traj.offset_m],
        "timescale": traj.timescale,
        **_curve_metadata(preset, traj, options, fmt),
        "envelope_limits": {k: float(x) if not isinstance(x, bool) else x for k, x in preset.envelope.active.items()},
        "measured_envelope": dict(envelope) if envelope else None,
        "feasibility": report.to_dict(),
    }
    layout = preset.vehicle.layout
    meta.update(_csv_metadata(traj, options, columns, layout) if fmt == "csv" else _poly_metadata(pieces_note))
    return meta


def _vehicle_metadata(v: VehicleParams) -> dict[str, Any]:
    """The airframe the file was planned for: layout, mass, rotor constants and speed limit."""
    return {
        "airframe": v.airframe,
        "layout": v.layout,
        "mass_kg": v.mass_kg,
        "kf_N_per_rev_s2": v.kf,
        "km_m": v.km,
        "rotor_speed_max_rev_s": v.rotor_speed_max_rev_s,
    }


def _curve_metadata(preset: Preset, traj: ExportedTrajectory, options: ExportOptions, fmt: str) -> dict[str, Any]:
    """The exported curve: durations, pieces, degree, continuity, the yaw convention, the frame, and how
    far the nominal flight lags the reference."""
    yaw = traj.reference[:, 3]
    yaw_text = (
        f"unwrapped (continuous as planned; spans [{np.min(yaw):.4f}, {np.max(yaw):.4f}] rad)"
        if options.yaw == "unwrapped" or fmt == "poly"
        else "wrapped to (-pi, pi] in yaw_d_rad (the rate and acceleration columns are the continuous curve's)"
    )
    tracking = np.linalg.norm(traj.flight_states[:, 0:3] - traj.reference[:, 0:3], axis=1)
    return {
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
    }


def _csv_metadata(
    traj: ExportedTrajectory, options: ExportOptions, columns: tuple[str, ...] | None, layout: str
) -> dict:
    """The sampled CSV's own metadata entries: rate, columns, flight source, conventions and units."""
    quat_text = {
        "wxyz": "qw qx qy qz, Hamilton, scalar first, body->world (v_world = R(q) v_body)",
        "xyzw": "qx qy qz qw, Hamilton, scalar last (ROS order), body->world (v_world = R(q) v_body)",
    }[options.quaternion]
    return {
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
        "rotors": f"rotor speeds in rev/s, sign(u) sqrt(|u|) of the squared speeds u; layout {_layout_text(layout)}",
        "units": "s, m, m/s, m/s^2, m/s^3, rad, rad/s, rad/s^2, N, rev/s (suffixes of the column names)",
    }


def _poly_metadata(pieces_note: str | None) -> dict:
    """The polynomial CSV's own metadata entries: columns and coefficient layout."""
    return {
        "columns": list(POLY_CSV_HEADER),
        "coefficients": "per piece: duration [s], then x, y, z, yaw coefficients of tau^0..tau^7 in local time",
        "pieces_note": pieces_note or "",
    }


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
