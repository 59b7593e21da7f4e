"""``cop-app export``: write a planned trajectory (a stage or a stored point) as CSV or Crazyswarm polynomial."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from cop_app.cli.common import (
    KINDS,
    POINT_ID_MAX,
    Progress,
    add_common_options,
    check_out_file,
    open_store,
    preset_from_args,
    write_file,
)
from cop_app.config import PresetError


def add_export(sub) -> None:
    p = sub.add_parser("export", help="write a planned trajectory as CSV")
    add_common_options(p)
    p.add_argument("--kind", default="cop", help="init|pi|theta|e2log|sis|cop|point-ID")
    p.add_argument("--format", default="csv", help="csv (sampled) or poly (Crazyswarm piecewise polynomial)")
    p.add_argument("--rate", type=float, default=100.0, help="sampling rate of the csv format, Hz")
    p.add_argument("--optimizer", choices=("gradient", "cobyla"))
    p.add_argument("--out", help="output file (default: a descriptive name in the current folder)")
    p.add_argument("--offset", type=float, nargs=3, metavar=("X", "Y", "Z"), help="add this to every position (m)")
    p.add_argument(
        "--start-at", type=float, nargs=3, metavar=("X", "Y", "Z"), help="shift the file so it starts here (m)"
    )
    p.add_argument("--timescale", type=float, default=1.0, help="t' = s t: 2 flies twice as slow (range 0.1-10)")
    p.add_argument("--yaw", choices=("unwrapped", "wrapped"), default="unwrapped", help="yaw column convention")
    p.add_argument("--quaternion", choices=("wxyz", "xyzw"), default="wxyz", help="scalar first, or scalar last (ROS)")
    p.add_argument(
        "--metadata",
        choices=("sidecar", "comments"),
        default="sidecar",
        help="metadata in FILE.json (default; plain CSV for pandas/numpy) or as '# key: value' lines",
    )
    p.add_argument("--single-piece", choices=("split", "refuse"), default="split", help="one-piece polynomial files")
    p.add_argument(
        "--floor", type=float, help="lowest z allowed by the feasibility report (default: box low z + offset)"
    )
    p.add_argument("--n-jc", type=int, choices=(3, 4), help="joining conditions: 4 plans C^3 curves (jerk continuous)")
    p.add_argument("--strict", action="store_true", help="exit status 1 when the feasibility report fails")
    p.add_argument("--force", action="store_true", help="also write a result that is not usable (e.g. infeasible)")
    p.set_defaults(func=cmd_export)


def cmd_export(args) -> int:
    from cop_app.io import export
    from cop_app.planning import pipeline

    preset, target = preset_from_args(args)
    if args.n_jc is not None:
        preset = preset.with_changes(trajectory={"n_jc": args.n_jc})
    options = _export_options(args)  # the output options before planning (a plan may take minutes)
    kind, point_id = _export_kind(args)
    out = check_out_file(args.out) if args.out else None
    problem = pipeline.problem_for(preset, target)
    stage = _export_stage(args, problem, kind, point_id)
    envelope = getattr(stage.result, "envelope", None) or None
    bundle = export.export_bundle(
        problem,
        stage.z,
        np.asarray(problem.trajectory.start),
        problem.trajectory.resolved_target(),
        fmt=args.format,
        options=options,
        label=kind,
        envelope=envelope,
    )
    _write_bundle(bundle, out, args.format)
    print(bundle.report.to_text())
    if not bundle.report.ok:
        print(
            f"warning: the trajectory exceeds {len(bundle.report.violations)} limit(s) of {preset.vehicle.airframe}",
            file=sys.stderr,
        )
        return 1 if args.strict else 0
    return 0


def _export_options(args):
    """The :class:`~cop_app.io.export.ExportOptions` of ``cop-app export``, every option checked."""
    from cop_app.io import export

    if args.format not in export.FORMATS:
        raise PresetError(
            f"--format: {args.format!r} is not allowed; expected one of {', '.join(map(repr, export.FORMATS))}"
        )
    lo, hi = export.RATE_RANGE_HZ
    if not lo <= args.rate <= hi:
        raise PresetError(f"--rate: {args.rate:g} is outside the allowed range [{lo:g}, {hi:g}] Hz")
    lo, hi = export.TIMESCALE_RANGE
    if not lo <= args.timescale <= hi:
        raise PresetError(f"--timescale: {args.timescale:g} is outside the allowed range [{lo:g}, {hi:g}]")
    if args.offset is not None and args.start_at is not None:
        raise PresetError("--offset and --start-at: give one of them")
    options = export.ExportOptions(
        rate_hz=args.rate,
        offset_m=tuple(args.offset) if args.offset is not None else (0.0, 0.0, 0.0),
        start_at_m=tuple(args.start_at) if args.start_at is not None else None,
        timescale=args.timescale,
        yaw=args.yaw,
        quaternion=args.quaternion,
        metadata=args.metadata,
        single_piece=args.single_piece,
        floor_z_m=args.floor,
    )
    if args.format == "poly" and args.yaw == "wrapped":
        raise PresetError("--yaw: 'wrapped' applies to --format csv only (a polynomial's yaw stays continuous)")
    return options


def _export_kind(args) -> tuple[str, int | None]:
    """(``--kind``, the stored point's id for ``point-ID`` or None), checked."""
    kind, point_id = args.kind, None
    if kind.startswith("point-") and kind[6:].isdigit():
        point_id = int(kind[6:])
        if not 1 <= point_id <= POINT_ID_MAX:
            raise PresetError(f"--kind: point id {kind[6:16]}... is outside [1, {POINT_ID_MAX}]")
        if args.no_store:
            raise PresetError("--kind point-ID needs the store (drop --no-store)")
    elif kind not in KINDS:
        raise PresetError(f"--kind: {kind[:40]!r} is not allowed; expected one of {', '.join(KINDS)} or point-ID")
    return kind, point_id


def _export_stage(args, problem, kind: str, point_id: int | None):
    """The stage to export: planned (or loaded) ``kind``, or the stored point ``point_id``."""
    from cop_app.planning import pipeline

    store = open_store(args)
    if point_id is None:
        result = pipeline.plan(problem, store=store, progress=Progress())
        stage = result.stages[kind]
    else:
        payload = store.get_point(point_id)
        if payload is None:
            raise PresetError(f"--kind: no stored point {point_id}")
        stage = pipeline.StageResult.from_payload(payload, point_id=point_id)
    if not stage.result.ok and not args.force:
        raise PresetError(
            f"--kind: the {kind} result is {stage.result.status} ({stage.result.message}); it is not a plan to fly "
            "(--force writes it anyway)"
        )
    if not stage.accepted:
        print(f"warning: the {kind} result was rejected by the posterior filter: not a COP trajectory", file=sys.stderr)
    return stage


def _write_bundle(bundle, out: Path | None, fmt: str) -> None:
    """The export's main file (``out`` or its own name) and its companion files beside it."""
    (name, data), *extra = bundle.files.items()
    out = out if out is not None else check_out_file(name)
    write_file(out, data)
    print(f"wrote {out} ({len(data)} bytes, {fmt})")
    for extra_name, extra_data in extra:
        path = check_out_file(out.with_name(out.name + extra_name[len(name) :]))
        write_file(path, extra_data)
        print(f"wrote {path} ({len(extra_data)} bytes, metadata)")
    note = bundle.metadata.get("pieces_note")
    if note:
        print(f"note: {note}")
