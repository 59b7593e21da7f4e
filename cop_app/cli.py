"""Command-line interface: ``cop-app serve | plan | export | campaign | bench | presets``.

Every expected failure (a malformed preset, weights off the simplex, ρ out of range, a target
outside the box, a corrupt store) ends in a one-line ``error: ...`` naming the field and the
allowed range, and exit status 2; never a traceback.
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from cop_app.config import PresetError, available_presets, load_preset

KINDS = ("init", "pi", "theta", "e2log", "sis", "cop")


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
    preset = load_preset(args.preset)
    if getattr(args, "seed", None) is not None:
        preset = preset.with_changes(trajectory={"target_seed": args.seed}, planning={"seed": args.seed})
    if getattr(args, "optimizer", None):
        preset = preset.with_changes(planning={"optimizer": args.optimizer})
    target = None
    if getattr(args, "target", None):
        if len(args.target) not in (3, 4):
            raise PresetError("--target: expected X Y Z [YAW]")
        target = np.array(args.target + ([0.0] if len(args.target) == 3 else []), dtype=float)
    return preset, target


def _store(args):
    from cop_app.store import ResultStore

    if getattr(args, "no_store", False):
        return None
    return ResultStore(args.store)


def _executor(workers: int):
    if workers <= 1:
        return None
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))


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
    from cop_app import pipeline

    preset, target = _preset_from_args(args)
    store = _store(args)
    weights = None
    if args.weights is not None:
        from cop_app.tchebycheff import validate_rho, validate_weights

        weights = validate_weights(args.weights, "--weights")
        validate_rho(args.rho if args.rho is not None else preset.planning.rho, "--rho")
    elif args.rho is not None:
        from cop_app.tchebycheff import validate_rho

        validate_rho(args.rho, "--rho")
        preset = preset.with_changes(planning={"rho": args.rho})
    problem = pipeline.problem_for(preset, target)
    print(
        f"preset {preset.name}: target {np.round(problem.trajectory.resolved_target(), 3).tolist()}, "
        f"T = {preset.trajectory.duration_s} s, {preset.trajectory.pieces} pieces, optimizer {preset.planning.optimizer}"
    )
    from cop_app.flight import get_flight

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
    if result.from_store:
        print(f"answered from the store: {', '.join(result.from_store)}")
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


def cmd_export(args) -> int:
    from cop_app import export, pipeline

    preset, target = _preset_from_args(args)
    # validate the output options before planning (a plan may take minutes)
    if args.format not in export.FORMATS:
        raise PresetError(
            f"--format: {args.format!r} is not allowed; expected one of {', '.join(map(repr, export.FORMATS))}"
        )
    lo, hi = export.RATE_RANGE_HZ
    if not lo <= args.rate <= hi:
        raise PresetError(f"--rate: {args.rate:g} is outside the allowed range [{lo:g}, {hi:g}] Hz")
    store = _store(args)
    problem = pipeline.problem_for(preset, target)
    kind = args.kind
    if kind in KINDS:
        result = pipeline.plan(problem, store=store, progress=_Progress())
        stage = result.stages[kind]
    elif kind.startswith("point-") and kind[6:].isdigit():
        if store is None:
            raise PresetError("--kind point-ID needs the store (drop --no-store)")
        payload = store.get_point(int(kind[6:]))
        if payload is None:
            raise PresetError(f"--kind: no stored point {kind[6:]}")
        stage = pipeline.StageResult.from_payload(payload, point_id=int(kind[6:]))
    else:
        raise PresetError(f"--kind: {kind!r} is not allowed; expected one of {', '.join(KINDS)} or point-ID")
    name, data = export.export_trajectory(
        problem,
        stage.z,
        np.asarray(problem.trajectory.start),
        problem.trajectory.resolved_target(),
        fmt=args.format,
        rate_hz=args.rate,
        label=kind,
    )
    out = Path(args.out) if args.out else Path(name)
    out.write_bytes(data)
    print(f"wrote {out} ({len(data)} bytes, {args.format})")
    return 0


def cmd_serve(args) -> int:
    from cop_app.app.server import serve

    load_preset(args.preset)  # validate before starting anything
    serve(preset=args.preset, host=args.host, port=args.port, workers=args.workers, store=args.store)
    return 0


def cmd_campaign(args) -> int:
    from cop_app.campaign import run_campaign_cli

    preset, _ = _preset_from_args(args)
    return run_campaign_cli(
        preset,
        args.targets,
        args.workers,
        args.scheduler,
        Path(args.out),
        _store(args),
        args.seed if args.seed is not None else 0,
        cop_mode=args.cop_mode,
        per_target_init=not args.shared_init,
    )


def cmd_bench(args) -> int:
    from cop_app.bench import run_benchmarks

    return run_benchmarks(preset=args.preset, json_path=args.json, quick=args.quick, build=args.build)


def cmd_presets(args) -> int:
    for name in available_presets():
        p = load_preset(name)
        print(f"{name:12s} {p.description}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="cop-app", description=__doc__.splitlines()[0])
    ap.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = ap.add_subparsers(dest="command", required=True)

    def common(p, store=True):
        p.add_argument("--preset", default="demo", help="preset name in presets/ or a TOML path (default: demo)")
        p.add_argument("--seed", type=int, help="seed of the random target and of the initial way-points")
        p.add_argument("--target", type=float, nargs="+", metavar="V", help="target X Y Z [YAW] (m, rad)")
        if store:
            p.add_argument("--store", help="result store path (default: $COP_STUDIO_STORE or the user data dir)")
            p.add_argument("--no-store", action="store_true", help="do not read or write the result store")

    p = sub.add_parser("serve", help="the dashboard in the browser")
    p.add_argument("--preset", default="demo")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1, loopback only)")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--store")
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("plan", help="run the COP pipeline and print every stage")
    common(p)
    p.add_argument(
        "--weights", type=float, nargs=3, metavar="W", help="also compute this (w_Pi, w_Theta, w_E2LOG) point"
    )
    p.add_argument("--rho", type=float, help="augmentation rho in [1e-4, 1e-2]")
    p.add_argument("--optimizer", choices=("gradient", "cobyla"))
    p.add_argument("--workers", type=int, default=1, help="processes for the independent stages")
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("export", help="write a planned trajectory as CSV")
    common(p)
    p.add_argument("--kind", default="cop", help="init|pi|theta|e2log|sis|cop|point-ID")
    p.add_argument("--format", default="csv", help="csv (sampled) or poly (Crazyswarm piecewise polynomial)")
    p.add_argument("--rate", type=float, default=100.0, help="sampling rate of the csv format, Hz")
    p.add_argument("--optimizer", choices=("gradient", "cobyla"))
    p.add_argument("--out", help="output file (default: a descriptive name in the current folder)")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("campaign", help="the paper's evaluation campaign with an HTML report")
    common(p)
    p.add_argument("--targets", type=int, default=20)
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

    p = sub.add_parser("bench", help="measure speed against the SciPy baseline")
    p.add_argument("--preset", default="paper")
    p.add_argument("--json", help="also write the figures to this JSON file")
    p.add_argument("--quick", action="store_true", help="skip the whole-pipeline benchmarks")
    p.add_argument("--build", action="store_true", help="also time a first build in a fresh cache")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("presets", help="list the shipped presets")
    p.set_defaults(func=cmd_presets)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    from cop_app.store import StoreError

    try:
        return args.func(args)
    except (PresetError, StoreError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: finished stages are in the store", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
