"""Command-line interface: ``cop-app serve | plan | front | export | campaign | bench | presets | store``.

Every expected failure (a malformed preset, weights off the simplex, ρ out of range, a target
outside the box, an unusable output path, a damaged store, a bad host or a busy port) ends in a
one-line ``error: ...`` naming the field and the allowed range, and exit status 2 (with ``-v``, the
traceback before it). Any other exception is a bug: it propagates with its traceback (exit status 1). Every argument is checked before the result store is opened, so a refused command
leaves no file behind; a path that is not a COP Studio store is never written, moved or created.
"""

from __future__ import annotations

import argparse
import logging
import math
import multiprocessing
import os
import sys
import tempfile
import time
import traceback
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from cop_app.config import InputError, PresetError, available_presets, check_campaign_targets, load_preset
from cop_app.vocabulary import STAGES

KINDS = STAGES
SEED_RANGE = (0, 2**31 - 1)
WORKERS_RANGE = (1, 64)
POINT_ID_MAX = 2**63 - 1
"""SQLite integer ids are signed 64-bit."""


class CliError(InputError):
    """A command-line argument is invalid (one-line message naming the option)."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``error: cop-app plan: argument --workers: ...``), exit 2."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"error: {self.prog}: {message} (see {self.prog} --help)\n")


def _check_int(value, name: str, lo: int, hi: int) -> int:
    if not lo <= value <= hi:
        raise CliError(f"{name}: {value} is outside the allowed range [{lo}, {hi}]")
    return value


def _check_out_file(path: str | Path, name: str = "--out") -> Path:
    """An output file we can create or replace: its folder exists and is writable, it is not a folder.

    Checked before any work (a plan may take minutes); a temporary file is created and removed.
    """
    out = Path(path).expanduser()
    if out.is_dir():
        raise CliError(f"{name}: {out} is a folder; give a file name")
    if out.exists() and not out.is_file():
        raise CliError(f"{name}: {out} is not a regular file")
    parent = out.parent
    if not parent.exists():
        raise CliError(f"{name}: the folder {parent} does not exist")
    if not parent.is_dir():
        raise CliError(f"{name}: {parent} is a file, not a folder")
    try:
        with tempfile.NamedTemporaryFile(dir=parent, prefix=f".{out.name}.", delete=True):
            pass
    except OSError as exc:
        raise CliError(f"{name}: cannot write in {parent}: {exc.strerror or exc}") from None
    return out


def _write_file(out: Path, data: bytes, name: str = "--out") -> None:
    """Write ``data`` atomically (a temporary file in the same folder, then a rename)."""
    tmp = None
    try:
        with tempfile.NamedTemporaryFile(dir=out.parent, prefix=f".{out.name}.", delete=False) as f:
            tmp = Path(f.name)
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, out)
    except OSError as exc:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
        raise CliError(f"{name}: cannot write {out}: {exc.strerror or exc}") from None


class _Progress:
    """One status line on stderr: stage, evaluation, cost."""

    def __init__(self, stream=sys.stderr):
        self.stream = stream
        self.last = 0.0
        self.interactive = stream.isatty()

    def __call__(self, stage: str, evaluation: int, cost: float) -> None:
        if evaluation < 0:
            self.stream.write(f"\r  {stage:6s} done (cost {cost:.6g})".ljust(60) + "\n")
            self.stream.flush()
            return
        now = time.monotonic()
        if self.interactive and now - self.last > 0.1:
            self.stream.write(f"\r  {stage:6s} evaluation {evaluation:4d}  cost {cost:.6g}".ljust(60))
            self.stream.flush()
            self.last = now


def _preset_from_args(args) -> tuple:
    if getattr(args, "seed", None) is not None:
        _check_int(args.seed, "--seed", *SEED_RANGE)
    if getattr(args, "workers", None) is not None:
        _check_int(args.workers, "--workers", *(0 if args.command == "campaign" else 1, WORKERS_RANGE[1]))
    preset = load_preset(args.preset)
    if getattr(args, "seed", None) is not None:
        preset = preset.with_changes(trajectory={"target_seed": args.seed}, planning={"seed": args.seed})
    if getattr(args, "optimizer", None):
        preset = preset.with_changes(planning={"optimizer": args.optimizer})
    target = None
    if getattr(args, "target", None):
        if len(args.target) not in (3, 4):
            raise PresetError("--target: expected X Y Z [YAW]")
        if not all(math.isfinite(v) for v in args.target):
            raise PresetError(f"--target: expected finite numbers, got {args.target}")
        target = np.array(args.target + ([0.0] if len(args.target) == 3 else []), dtype=float)
    return preset, target


def _store(args):
    from cop_app.io.store import ResultStore

    if getattr(args, "no_store", False):
        return None
    return ResultStore(args.store)


def _executor(workers: int):
    from cop_app.lifetime import die_with_parent

    if workers <= 1:
        return None
    return ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=die_with_parent,  # no worker outlives a killed cop-app
        initargs=(os.getpid(),),
    )


def _format_table(result, extra=()) -> str:
    rows = [
        (
            "stage",
            "status",
            "F_Pi",
            "F_Theta",
            "F_E2LOG",
            "U_SIS",
            "lag mm",
            "box margin m",
            "speed m/s",
            "tilt deg",
            "evals",
            "time s",
        )
    ]
    for name, st in list(result.stages.items()) + list(extra):
        r, env = st.result, st.result.envelope

        def measured(key, fmt, scale=1.0, env=env):
            return fmt.format(env[key] * scale) if key in env else "-"

        rows.append(
            (
                name,
                r.status + ("" if st.accepted else " (rejected)"),
                f"{r.F[0]:.5g}",
                f"{r.F[1]:.5g}",
                f"{r.F[2]:.5g}",
                f"{result.u_sis(r.F):.4g}",
                measured("tracking_error_max_m", "{:.1f}", 1e3),
                measured("box_margin_m", "{:.3f}"),
                measured("speed_max_m_s", "{:.2f}"),
                measured("tilt_max_deg", "{:.1f}"),
                str(r.evaluations),
                f"{r.wall_time_s:.2f}",
            )
        )
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def cmd_plan(args) -> int:
    from cop_app.planning import pipeline
    from cop_app.planning.tchebycheff import validate_rho, validate_weights

    preset, target = _preset_from_args(args)
    weights = None
    if args.weights is not None:
        if not all(math.isfinite(w) and 0.0 <= w <= 1.0 for w in args.weights):
            raise PresetError(f"--weights: each weight must be in [0, 1], got {args.weights}")
        weights = validate_weights(args.weights, "--weights")
        validate_rho(args.rho if args.rho is not None else preset.planning.rho, "--rho")
    elif args.rho is not None:
        validate_rho(args.rho, "--rho")
        preset = preset.with_changes(planning={"rho": args.rho})
    problem = pipeline.problem_for(preset, target)
    store = _store(args)  # every argument is valid: only now is the store opened (or created)
    print(
        f"preset {preset.name}: target {np.round(problem.trajectory.resolved_target(), 3).tolist()}, "
        f"T = {preset.trajectory.duration_s} s, {preset.trajectory.pieces} pieces, optimizer {preset.planning.optimizer}"
    )
    from cop_app.core.flight import get_flight

    t0 = time.perf_counter()
    build = get_flight(problem).build
    print(f"compiled functions: {build.mode} in {build.seconds:.1f} s")
    progress = _Progress()
    executor = _executor(args.workers)
    try:
        result = pipeline.plan(problem, executor=executor, store=store, progress=progress)
    finally:
        if executor is not None:
            executor.shutdown()
    extra = []
    if weights is not None:
        point = pipeline.pareto_point(result, weights, args.rho, store=store, progress=progress)
        label = f"point-{point.point_id}" if point.point_id is not None else "point"
        extra.append((label, point))
    answered = list(result.from_store) + [label for label, p in extra if getattr(p, "from_store", False)]
    if answered:
        print(f"answered from the store: {', '.join(answered)}")
    print(_format_table(result, extra))
    active = problem.envelope.active
    limits = ", ".join(k if v is True else f"{k} = {v:g}" for k, v in active.items())
    print("flight envelope: " + (limits if active else "off (paper-literal)"))
    init = result.stages["init"].result
    if not init.ok:
        print(f"error: no feasible initial trajectory: {init.message}", file=sys.stderr)
        return 1
    print(f"utopia F^O = {np.array2string(result.utopia, precision=5)}")
    print(f"nadir  F^N = {np.array2string(result.nadir, precision=5)}")
    print(
        f"COP posterior filter: {'accepted' if result.cop_accepted else 'rejected'} "
        f"(needs U_SIS and F_E2LOG below INIT's)"
    )
    print(
        f"problem key {result.problem_key}; wall time {time.perf_counter() - t0:.1f} s"
        + (f"; stored in {store.path}" if store is not None else "")
    )
    return 0 if result.ok else 1


def cmd_front(args) -> int:
    """The Pareto front's sweep on a worker pool (``app.front_sweep.run_headless``), then its CSV."""
    from cop_app.app.front_sweep import run_headless
    from cop_app.planning import front, pipeline
    from cop_app.planning.tchebycheff import validate_rho

    preset, target = _preset_from_args(args)
    front.divisions(args.step, "--step")
    rho = validate_rho(args.rho if args.rho is not None else preset.planning.rho, "--rho")
    if args.workers < 1:
        raise PresetError(f"--workers: expected at least 1, got {args.workers}")
    store = _store(args)
    if store is None:
        raise PresetError("--no-store: the front sweep needs the result store (it resumes from it)")
    problem = pipeline.problem_for(preset, target)
    result = pipeline.plan(problem, store=store, progress=_Progress())  # answered from the store when planned
    out = Path(args.out)
    interactive, last = sys.stderr.isatty(), [None]

    def progress(status, hv) -> None:
        done, total = len(status.delivered), status.total
        bar = "#" * round(24 * done / max(total, 1))
        hv_text = f"  HV {hv:.4f}" if np.isfinite(hv) else ""
        line = f"  {status.label[:40]:40s} [{bar:24s}] {done:3d}/{total}{hv_text}"
        if line != last[0]:
            sys.stderr.write(("\r" + line) if interactive else line + "\n")
            sys.stderr.flush()
            last[0] = line

    t0 = time.perf_counter()
    points, status = run_headless(
        result, store, step=args.step, rho=rho, workers=args.workers, evaluate=args.evaluate, progress=progress
    )
    if interactive:
        sys.stderr.write("\n")
    out.write_text(
        front.write_front_csv(points, problem_key=result.problem_key, utopia=result.utopia, nadir=result.nadir)
    )
    feasible = [p for p in points if p.feasible]
    hv = front.front_hypervolume(points, result.utopia, result.nadir)
    print(
        f"front of {problem.name}: {len(points)} points ({len(feasible)} feasible), hypervolume {hv:.4f} "
        f"(normalised, reference {front.HV_REFERENCE}); sweep {status.state}, {len(status.lost)} lost; "
        f"{time.perf_counter() - t0:.1f} s; wrote {out}"
    )
    return 0 if status.state == "done" and not status.lost else 1


def cmd_export(args) -> int:
    from cop_app.io import export
    from cop_app.planning import pipeline

    preset, target = _preset_from_args(args)
    if args.n_jc is not None:
        preset = preset.with_changes(trajectory={"n_jc": args.n_jc})
    options = _export_options(args)  # the output options before planning (a plan may take minutes)
    kind, point_id = _export_kind(args)
    out = _check_out_file(args.out) if args.out else None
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

    store = _store(args)
    if point_id is None:
        result = pipeline.plan(problem, store=store, progress=_Progress())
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
    out = out if out is not None else _check_out_file(name)
    _write_file(out, data)
    print(f"wrote {out} ({len(data)} bytes, {fmt})")
    for extra_name, extra_data in extra:
        path = _check_out_file(out.with_name(out.name + extra_name[len(name) :]))
        _write_file(path, extra_data)
        print(f"wrote {path} ({len(extra_data)} bytes, metadata)")
    note = bundle.metadata.get("pieces_note")
    if note:
        print(f"note: {note}")


def cmd_serve(args) -> int:
    from cop_app.app.access import check_bind  # light: the address is checked before viser is imported
    from cop_app.io.store import check_store_path, default_store_path

    _check_int(args.workers, "--workers", *WORKERS_RANGE)
    check_bind(args.host, args.port, port_auto=args.port_auto)  # fails fast: nothing is started
    load_preset(args.preset)  # validate before starting anything
    check_store_path(Path(args.store).expanduser() if args.store else default_store_path())
    from cop_app.app.server import serve

    serve(
        preset=args.preset,
        host=args.host,
        port=args.port,
        workers=args.workers,
        store=args.store,
        token=args.token,
        port_auto=args.port_auto,
    )
    return 0


def cmd_campaign(args) -> int:
    from cop_app.evaluation.campaign import run_campaign_cli

    preset, _ = _preset_from_args(args)
    targets = check_campaign_targets(args.targets, "--targets")
    out = Path(args.out).expanduser()
    if out.exists() and not out.is_dir():
        raise CliError(f"--out: {out} is a file; the campaign writes a folder (report.html, results.json, ...)")
    if not out.exists() and out.parent.exists() and not os.access(out.parent, os.W_OK | os.X_OK):
        raise CliError(f"--out: cannot create {out}: {out.parent} is not writable")
    if out.is_dir() and not os.access(out, os.W_OK | os.X_OK):
        raise CliError(f"--out: {out} is not writable")
    return run_campaign_cli(
        preset,
        targets,
        args.workers,
        args.scheduler,
        out,
        _store(args),
        args.seed if args.seed is not None else 0,
        cop_mode=args.cop_mode,
        per_target_init=not args.shared_init,
    )


def cmd_bench(args) -> int:
    from cop_app.benchmark.bench import run_benchmarks

    return run_benchmarks(preset=args.preset, json_path=args.json, quick=args.quick, build=args.build)


def cmd_store(args) -> int:
    from cop_app.io.store import check_store, default_store_path, export_store, repair_store

    path = Path(args.store).expanduser() if args.store else default_store_path()
    if args.action == "export":
        if not args.out:
            raise CliError("--out: store export needs an output file (JSON)")
        report = export_store(path, _check_out_file(args.out))
    elif args.action == "repair":
        report = repair_store(path)
    else:
        report = check_store(path)
    rows = ", ".join(f"{n} {t}" for t, n in report["rows"].items())
    print(
        f"{report['path']}: {'ok' if report['ok'] else 'DAMAGED'} (integrity: {report['integrity']}); readable: {rows}"
    )
    for table, problems in report["damaged"].items():
        for text in problems:
            print(f"  damaged {table}: {text}")
    if args.action == "repair":
        print(f"repaired: the readable rows are in {report['path']}; the damaged file is now {report['moved_to']}")
        return 0
    if args.action == "export":
        print(f"exported the readable rows to {report['out']}")
        return 0
    return 0 if report["ok"] else 1


def cmd_presets(args) -> int:
    for name in available_presets():
        p = load_preset(name)
        print(f"{name:12s} {p.description}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The ``cop-app`` argument parser: one sub-command each, built by ``_add_<command>``."""
    ap = _Parser(prog="cop-app", description=__doc__.splitlines()[0])
    ap.add_argument("-v", "--verbose", action="store_true", help="log debug messages; tracebacks with errors")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)
    _add_serve(sub)
    _add_plan(sub)
    _add_export(sub)
    _add_front(sub)
    _add_campaign(sub)
    _add_bench(sub)
    _add_store(sub)
    _add_presets(sub)
    return ap


def _common(p, store: bool = True) -> None:
    """The options every planning command takes: preset, seed, target and (``store``) the store."""
    p.add_argument("--preset", default="demo", help="preset name in presets/ or a TOML path (default: demo)")
    p.add_argument("--seed", type=int, help="seed of the random target and of the initial way-points")
    p.add_argument("--target", type=float, nargs="+", metavar="V", help="target X Y Z [YAW] (m, rad)")
    if store:
        p.add_argument("--store", help="result store path (default: $COP_STUDIO_STORE or the user data dir)")
        p.add_argument("--no-store", action="store_true", help="do not read or write the result store")


def _add_serve(sub) -> None:
    p = sub.add_parser("serve", help="the dashboard in the browser")
    p.add_argument("--preset", default="demo")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1, loopback only)")
    p.add_argument("--port", type=int, default=8080, help="TCP port in [1, 65535] (default 8080); refused if in use")
    p.add_argument("--port-auto", action="store_true", help="if --port is in use, take the next free port")
    p.add_argument(
        "--token", action="store_true", help="require a random per-run token, printed in the URL (shared machines)"
    )
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--store")
    p.set_defaults(func=cmd_serve)


def _add_plan(sub) -> None:
    p = sub.add_parser("plan", help="run the COP pipeline and print every stage")
    _common(p)
    p.add_argument(
        "--weights", type=float, nargs=3, metavar="W", help="also compute this (w_Pi, w_Theta, w_E2LOG) point"
    )
    p.add_argument("--rho", type=float, help="augmentation rho in [1e-4, 1e-2]")
    p.add_argument("--optimizer", choices=("gradient", "cobyla"))
    p.add_argument("--workers", type=int, default=1, help="processes for the independent stages")
    p.set_defaults(func=cmd_plan)


def _add_export(sub) -> None:
    p = sub.add_parser("export", help="write a planned trajectory as CSV")
    _common(p)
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


def _add_front(sub) -> None:
    p = sub.add_parser("front", help="sweep the Pareto front on the worker pool and write it as CSV")
    _common(p)
    p.add_argument("--step", type=float, default=0.25, help="weight grid step 1/m (default 0.25: 15 points)")
    p.add_argument("--rho", type=float, help="augmentation rho in [1e-4, 1e-2] (default: the preset's)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--evaluate", action="store_true", help="also evaluate every point (tracking, EKF medians)")
    p.add_argument("--out", default="front.csv", help="output CSV (default front.csv)")
    p.set_defaults(func=cmd_front)


def _add_campaign(sub) -> None:
    p = sub.add_parser("campaign", help="the paper's evaluation campaign with an HTML report")
    _common(p)
    p.add_argument("--targets", type=int, default=20, help="number of seeded targets (paper: 20; at most 1000)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--scheduler", help="Dask scheduler address tcp://HOST:PORT (default: local processes)")
    p.add_argument("--optimizer", choices=("gradient", "cobyla"))
    p.add_argument(
        "--cop-mode",
        choices=("paper", "constrained"),
        help="COP stage: paper (run, then the posterior filter) or constrained (the filter's conditions as constraints)",
    )
    p.add_argument(
        "--shared-init",
        action="store_true",
        help="one initial trajectory seed (planning.seed) for every target (default: one per target)",
    )
    p.add_argument("--out", default="campaign-out")
    p.set_defaults(func=cmd_campaign)


def _add_bench(sub) -> None:
    p = sub.add_parser("bench", help="measure speed against the SciPy baseline")
    p.add_argument("--preset", default="paper")
    p.add_argument("--json", help="also write the figures to this JSON file")
    p.add_argument("--quick", action="store_true", help="skip the whole-pipeline benchmarks")
    p.add_argument("--build", action="store_true", help="also time a first build in a fresh cache")
    p.set_defaults(func=cmd_bench)


def _add_store(sub) -> None:
    p = sub.add_parser("store", help="check, repair or export a result store")
    p.add_argument("action", choices=("check", "repair", "export"))
    p.add_argument("store", nargs="?", help="store path (default: $COP_STUDIO_STORE or the user data dir)")
    p.add_argument("--out", help="export: the JSON file to write")
    p.set_defaults(func=cmd_store)


def _add_presets(sub) -> None:
    p = sub.add_parser("presets", help="list the shipped presets")
    p.set_defaults(func=cmd_presets)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    from cop_app.io.store import StoreError

    try:
        return args.func(args)
    except (InputError, StoreError, OSError) as exc:  # what the user gave, or the machine: one line
        if args.verbose:
            traceback.print_exc()
        text = " ".join(str(exc).split()) or type(exc).__name__
        print(f"error: {text}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: finished stages are in the store", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
