"""Speed of the live Pareto front: ``python scripts/bench_front.py [--preset paper demo] [--workers 2]``.

For each preset:

1. the plan, from a persistent benchmark store (``.cache/bench-front.sqlite``; computed the first
   time, untimed);
2. a fresh store holding only the plan's stages, and a worker pool whose workers have loaded the
   compiled flight (as the dashboard's warm-up does at start);
3. **sweep**: the default 15-point sweep (step 1/4, ρ = the preset's) on that pool, timed from its
   start to its last point in the store (SIS answers one grid point; 14 are computed);
4. **nearest point**: ``Studio.set_weight`` on the swept store (the slider callback: simplex
   rescale, the nearest computed point looked up and selected, the listeners told), 30 moves
   0.3 s apart (closer moves are coalesced by ``NEAREST_INTERVAL_S``); the first includes reading
   the points' details from the store.

Workers run at ``jobs.WORKER_NICE``: on a machine shared with other work they get a smaller
share of the cores than the server (the figures print the 1-minute load average).

Prints one line per figure and, with ``--json FILE``, writes them.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path


def bench_preset(name: str, workers: int, bench_store: Path) -> dict:
    from cop_app.app.controller import Studio
    from cop_app.app.front_sweep import FrontSweep
    from cop_app.app.jobs import JobManager, JobSpec
    from cop_app.app.workers import warmup
    from cop_app.config import load_preset
    from cop_app.io.store import ResultStore
    from cop_app.planning import pipeline
    from cop_app.planning.front import FEASIBLE_STATUSES

    preset = load_preset(name)
    with ResultStore(bench_store) as store:
        t0 = time.perf_counter()
        plan = pipeline.plan(preset, store=store)
        plan_s = time.perf_counter() - t0
    tmp = Path(tempfile.mkdtemp(prefix="bench-front-")) / "store.sqlite"
    fresh = ResultStore(tmp)
    fresh.put_problem(plan.problem_key, plan.preset.to_dict())
    for stage_name, stage in plan.stages.items():
        fresh.put_stage(plan.problem_key, stage_name, stage.to_payload())
    jobs = JobManager(workers)
    try:
        for _ in range(workers):  # one warm-up per worker process, as the dashboard does at start
            jobs.run(JobSpec(warmup, (plan.preset.to_dict(),)), "warm-up")
            time.sleep(0.5)
        jobs.wait_idle(300)
        sweep = FrontSweep(jobs, fresh)
        t0 = time.perf_counter()
        status = sweep.start(plan, step=0.25)
        jobs.wait_idle(900)
        sweep_s = time.perf_counter() - t0
    finally:
        jobs.shutdown()
    points = [p for p in fresh.list_points(plan.problem_key) if (p.get("front") or {}).get("origin") == "sweep"]
    point_s = [p["result"]["wall_time_s"] for p in points]
    fresh.close()

    studio = Studio(name, workers=1, store=str(tmp), warm_up=False, front_sweep=False)
    try:
        studio.set_auto_compute(False)
        lookups = []
        for k in range(30):  # 0.3 s apart: each move looks up and selects (no throttling)
            value = 0.05 + 0.9 * ((k * 0.37) % 1.0)
            t0 = time.perf_counter()
            studio.set_weight(k % 3, value)
            lookups.append(time.perf_counter() - t0)
            time.sleep(0.3)
        n_known = len(studio.front.points())
    finally:
        studio.close()
    return {
        "preset": name,
        "workers": workers,
        "plan_s": plan_s,  # computed the first time, then answered from the store
        "sweep_s": sweep_s,
        "grid_points": status.total,
        "delivered": len(status.delivered),
        "computed": len(points),
        "feasible": sum(p["result"]["status"] in FEASIBLE_STATUSES for p in points),
        "point_wall_s_median": statistics.median(point_s) if point_s else float("nan"),
        "point_wall_s_max": max(point_s) if point_s else float("nan"),
        "slider_nearest_s_median": statistics.median(lookups),
        "slider_nearest_s_max": max(lookups),
        "known_points": n_known,
        "load_1min": os.getloadavg()[0],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", nargs="+", default=["paper", "demo"])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--store", default=".cache/bench-front.sqlite", help="persistent store of the plans")
    ap.add_argument("--json", help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    Path(args.store).parent.mkdir(parents=True, exist_ok=True)
    out = []
    for name in args.preset:
        r = bench_preset(name, args.workers, Path(args.store))
        out.append(r)
        print(
            f"{name}: 15-point sweep {r['sweep_s']:.1f} s on {r['workers']} warm workers "
            f"({r['computed']} computed, {r['feasible']} feasible, {r['delivered']}/{r['grid_points']} grid points; "
            f"per point median {r['point_wall_s_median']:.2f} s, max {r['point_wall_s_max']:.2f} s); "
            f"slider -> nearest computed point median {1e3 * r['slider_nearest_s_median']:.1f} ms, "
            f"max {1e3 * r['slider_nearest_s_max']:.1f} ms over {r['known_points']} points; load {r['load_1min']:.1f}"
        )
        sys.stdout.flush()
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
