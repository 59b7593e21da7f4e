"""One entry point: an export's files, metadata and feasibility report (:func:`export_bundle`)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from numpy.typing import ArrayLike

from cop_app.config import Preset
from cop_app.core.bezier import POLY_CSV_DEGREE, POLY_CSV_HEADER, polynomial_rows
from cop_app.core.flight import FlightStructure
from cop_app.io.export.feasibility import FeasibilityReport, feasibility_of
from cop_app.io.export.options import FORMATS, ExportError, ExportOptions, _check_inputs, _numbers, _options, _safe_name
from cop_app.io.export.polynomial import _poly_curve
from cop_app.io.export.sampled import _csv_text, _measured_envelope, _metadata, _sampled_rows
from cop_app.io.export.trajectory import exported_trajectory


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
