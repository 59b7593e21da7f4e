"""``cop-app front``: sweep the Pareto front on the worker pool and write it as CSV."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from cop_app.cli.common import Progress, add_common_options, open_store, preset_from_args
from cop_app.config import PresetError


def add_front(sub) -> None:
    p = sub.add_parser("front", help="sweep the Pareto front on the worker pool and write it as CSV")
    add_common_options(p)
    p.add_argument("--step", type=float, default=0.25, help="weight grid step 1/m (default 0.25: 15 points)")
    p.add_argument("--rho", type=float, help="augmentation rho in [1e-4, 1e-2] (default: the preset's)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--evaluate", action="store_true", help="also evaluate every point (tracking, EKF medians)")
    p.add_argument("--out", default="front.csv", help="output CSV (default front.csv)")
    p.set_defaults(func=cmd_front)


def cmd_front(args) -> int:
    """The Pareto front's sweep on a worker pool (``app.front_sweep.run_headless``), then its CSV."""
    from cop_app.app.front_sweep import run_headless
    from cop_app.planning import front, pipeline
    from cop_app.planning.tchebycheff import validate_rho

    preset, target = preset_from_args(args)
    front.divisions(args.step, "--step")
    rho = validate_rho(args.rho if args.rho is not None else preset.planning.rho, "--rho")
    if args.workers < 1:
        raise PresetError(f"--workers: expected at least 1, got {args.workers}")
    store = open_store(args)
    if store is None:
        raise PresetError("--no-store: the front sweep needs the result store (it resumes from it)")
    problem = pipeline.problem_for(preset, target)
    result = pipeline.plan(problem, store=store, progress=Progress())  # answered from the store when planned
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
