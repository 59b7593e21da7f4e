"""``cop-app plan``: run the COP pipeline (and optionally one Pareto point) and print every stage."""

from __future__ import annotations

import math
import sys
import time

import numpy as np

from cop_app.cli.common import Progress, add_common_options, open_store, preset_from_args, process_pool
from cop_app.config import PresetError


def add_plan(sub) -> None:
    p = sub.add_parser("plan", help="run the COP pipeline and print every stage")
    add_common_options(p)
    p.add_argument(
        "--weights", type=float, nargs=3, metavar="W", help="also compute this (w_Pi, w_Theta, w_E2LOG) point"
    )
    p.add_argument("--rho", type=float, help="augmentation rho in [1e-4, 1e-2]")
    p.add_argument("--optimizer", choices=("gradient", "cobyla"))
    p.add_argument("--workers", type=int, default=1, help="processes for the independent stages")
    p.set_defaults(func=cmd_plan)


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
    """Check the options, plan every stage (and the ``--weights`` point), print the table and summary."""
    from cop_app.core.flight import get_flight
    from cop_app.planning import pipeline

    preset, target = preset_from_args(args)
    preset, weights = _checked_weights(args, preset)
    problem = pipeline.problem_for(preset, target)
    store = open_store(args)  # every argument is valid: only now is the store opened (or created)
    print(
        f"preset {preset.name}: target {np.round(problem.trajectory.resolved_target(), 3).tolist()}, "
        f"T = {preset.trajectory.duration_s} s, {preset.trajectory.pieces} pieces, optimizer {preset.planning.optimizer}"
    )
    t0 = time.perf_counter()
    build = get_flight(problem).build
    print(f"compiled functions: {build.mode} in {build.seconds:.1f} s")
    progress = Progress()
    result = _plan_on_pool(problem, args.workers, store, progress)
    extra = []
    if weights is not None:
        point = pipeline.pareto_point(result, weights, args.rho, store=store, progress=progress)
        label = f"point-{point.point_id}" if point.point_id is not None else "point"
        extra.append((label, point))
    answered = list(result.from_store) + [label for label, p in extra if getattr(p, "from_store", False)]
    if answered:
        print(f"answered from the store: {', '.join(answered)}")
    print(_format_table(result, extra))
    return _print_summary(problem, result, store, t0)


def _checked_weights(args, preset):
    """(the preset with ``--rho`` applied when no point is asked for, the checked ``--weights`` or None)."""
    from cop_app.planning.tchebycheff import validate_rho, validate_weights

    weights = None
    if args.weights is not None:
        if not all(math.isfinite(w) and 0.0 <= w <= 1.0 for w in args.weights):
            raise PresetError(f"--weights: each weight must be in [0, 1], got {args.weights}")
        weights = validate_weights(args.weights, "--weights")
        validate_rho(args.rho if args.rho is not None else preset.planning.rho, "--rho")
    elif args.rho is not None:
        validate_rho(args.rho, "--rho")
        preset = preset.with_changes(planning={"rho": args.rho})
    return preset, weights


def _plan_on_pool(problem, workers: int, store, progress):
    """The pipeline's stages, the independent ones on ``workers`` processes (none for 1)."""
    from cop_app.planning import pipeline

    executor = process_pool(workers)
    try:
        return pipeline.plan(problem, executor=executor, store=store, progress=progress)
    finally:
        if executor is not None:
            executor.shutdown()


def _print_summary(problem, result, store, t0: float) -> int:
    """The envelope, utopia, nadir, the posterior filter's verdict and the wall time; the exit status."""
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
