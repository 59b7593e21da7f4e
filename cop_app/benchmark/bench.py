"""``cop-app bench``: speed of the compiled core and the pipeline against baselines measured in
the same run (the paper's stack: a NumPy right-hand side integrated by SciPy's Dormand-Prince
``solve_ivp``, optimised by COBYLA).

Each figure is the median of several repetitions (wall clock, one process). Targets are printed
beside the figures; nothing here asserts them: this is a measurement, not a test.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from cop_app import __version__


def _times(fn, repeats: int) -> list[float]:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def _median_time(fn, repeats: int) -> float:
    return statistics.median(_times(fn, repeats))


def _spread(times: list[float]) -> dict:
    """Median, 10th and 90th percentile (s) and the count, for the report's note and JSON."""
    q = statistics.quantiles(times, n=10)
    return {"median": statistics.median(times), "p10": q[0], "p90": q[-1], "repeats": len(times)}


def _spread_note(sp: dict) -> str:
    return f"p10-p90 {_fmt(sp['p10'])} - {_fmt(sp['p90'])} over {sp['repeats']} calls"


class _Report:
    def __init__(self):
        self.rows: list[dict] = []

    def add(self, name: str, seconds: float, target_s: float | None = None, note: str = "", **extra):
        row = {"name": name, "seconds": seconds, "target_s": target_s, "note": note, **extra}
        self.rows.append(row)
        tgt = f"target <= {_fmt(target_s)}" if target_s is not None else ""
        ok = "" if target_s is None else ("  met" if seconds <= target_s else "  NOT met")
        print(f"  {name:58s} {_fmt(seconds):>10s}  {tgt}{ok}  {note}", flush=True)

    def ratio(self, name: str, value: float, target: float | None = None, note: str = ""):
        self.rows.append({"name": name, "ratio": value, "target_ratio": target, "note": note})
        tgt = f"target >= {target:g}x" if target else ""
        ok = "" if target is None else ("  met" if value >= target else "  NOT met")
        print(f"  {name:58s} {value:>9.0f}x  {tgt}{ok}  {note}", flush=True)


def _ends(problem) -> tuple[np.ndarray, np.ndarray]:
    """(start, target) of a problem: (4,) x, y, z [m], yaw [rad] each."""
    return np.asarray(problem.trajectory.start, float), problem.trajectory.resolved_target()


def _fmt(s: float | None) -> str:
    if s is None:
        return ""
    return f"{s * 1e3:.2f} ms" if s < 1 else f"{s:.2f} s"


def run_benchmarks(
    preset: str = "paper", json_path: str | None = None, quick: bool = False, build: bool = False
) -> int:
    """``cop-app bench``: time the compiled core, its baselines and (unless ``quick``) the whole
    pipeline on ``preset``; print a table and, with ``json_path``, write the figures as JSON."""
    from cop_app.config import load_preset
    from cop_app.core.flight import CompiledFlight, cache_dir, get_flight
    from cop_app.planning import pipeline

    rep = _Report()
    base = load_preset(preset)
    problem = pipeline.problem_for(base)
    print(
        f"COP Studio {__version__} benchmark: preset {problem.name}, T = {problem.trajectory.duration_s} s, "
        f"dt = {problem.integrator.dt_s} s, {problem.steps} steps, {os.cpu_count()} cores, {platform.processor() or platform.machine()}"
    )
    if build:
        _time_first_build(rep, problem)
    flight = get_flight(problem)
    print(f"  (libraries: {flight.build.mode} in {flight.build.seconds:.2f} s, cache {cache_dir()})")
    if flight.build.mode != "compiled-built":
        t0 = time.perf_counter()
        CompiledFlight(problem)
        rep.add("load of the cached libraries", time.perf_counter() - t0)

    z, _ = pipeline.initial_guess(problem, flight)
    s = flight.structure
    print(f"  decision vector: {s.layout.size} way-point entries + 3 end offset = {s.n_dec}")
    t_obj = _time_core(rep, problem, flight, z)
    _time_baselines(rep, problem, flight, z, t_obj)
    if not quick:
        _time_pipeline(rep, problem, flight)
    if json_path:
        _write_json(rep, problem, json_path)
    return 0


def _time_first_build(rep: _Report, problem) -> None:
    """First build of the compiled libraries in a fresh cache, then their load from it."""
    from cop_app.core.flight import CompiledFlight

    with tempfile.TemporaryDirectory() as tmp:
        old = os.environ.get("COP_STUDIO_CACHE")
        os.environ["COP_STUDIO_CACHE"] = tmp
        try:
            t0 = time.perf_counter()
            CompiledFlight(problem)
            rep.add("first build of the compiled libraries (generate C + gcc)", time.perf_counter() - t0)
            t0 = time.perf_counter()
            cached = CompiledFlight(problem)
            rep.add("load of the cached libraries", time.perf_counter() - t0, note=cached.build.mode)
        finally:
            if old is None:
                os.environ.pop("COP_STUDIO_CACHE")
            else:
                os.environ["COP_STUDIO_CACHE"] = old


def _time_core(rep: _Report, problem, flight, z) -> float:
    """The fast core over many calls; returns the median time of one flight with all objectives (s)."""
    # the fast core is timed over many calls (about 1 s each): on a shared VM single calls drift by
    # tens of per cent for a few hundred ms at a time; the median and the p10-p90 band are reported
    medians = []
    for name, fn, target_s, repeats, note in _core_cases(problem, flight, z):
        sp = _spread(_times(fn, repeats))
        rep.add(name, sp["median"], target_s, note=note + _spread_note(sp), spread=sp)
        medians.append(sp["median"])
    return medians[0]


def _core_cases(problem, flight, z) -> list[tuple[str, Callable[[], object], float | None, int, str]]:
    """(name, call, target time [s] or None, repeats, note) of each timed core call, one flight first."""
    from cop_app.evaluation import monte_carlo as evaluation

    start, target = _ends(problem)
    s = flight.structure
    fns = flight._fns
    return [
        (
            "one flight with F_Pi, F_Theta, F_E2LOG and constraints",
            lambda: flight.objectives(z, start, target),
            3e-3,
            200,
            "",
        ),
        (
            f"F_Pi, F_Theta and their exact gradients in {s.n_dec} variables (+ every value of the flight)",
            lambda: fns["jac_sens"](z, start, target),
            20e-3,
            50,
            "",
        ),
        (
            "exact gradients of F_E2LOG, the rotor, end and envelope constraints",
            lambda: fns["jac_plain"](z, start, target),
            50e-3,
            50,
            f"eta = {problem.metrics.e2log_order}, {s.n_windows} windows; ",
        ),
        (
            "values and gradients: what one optimiser iterate costs",
            lambda: flight.evaluate_with_jacobian(z, start, target),
            None,
            30,
            "",
        ),
        (
            f"{problem.evaluation.flights} perturbed flights (tracking Monte Carlo, one level)",
            lambda: evaluation.tracking(problem, z, target, problem.evaluation.levels[0]),
            30e-3,
            40,
            "",
        ),
    ]


def _time_baselines(rep: _Report, problem, flight, z, t_obj: float) -> None:
    """The same closed loop on SciPy (and the speed-up against it), and the EKF evaluation."""
    from cop_app.benchmark import reference
    from cop_app.estimation import estimator
    from cop_app.evaluation import monte_carlo as evaluation

    start, target = _ends(problem)
    s = flight.structure
    curve = s.curve(z, start, target)
    t_scipy = _median_time(
        lambda: reference.simulate_scipy(problem, curve, problem.vehicle.p_nominal, rtol=1e-8, atol=1e-10), 1
    )
    rep.add("baseline: same closed loop, NumPy RHS + SciPy DOP853 (rtol 1e-8), states only", t_scipy)
    rep.ratio("speed-up: compiled flight with sensitivities vs SciPy flight", t_scipy / t_obj, 500)

    fl = evaluation.true_flight(problem, z, target)
    opts = problem.estimation
    t_ekf = _median_time(
        lambda: estimator.evaluate_estimation(
            fl["t"], fl["Z"][0:13].T, fl["U"].T, problem.vehicle.p_nominal, problem.vehicle, problem.metrics, opts
        ),
        3,
    )
    rep.add(
        f"EKF evaluation: {opts.runs} runs of a {problem.trajectory.duration_s:g} s flight at {opts.rate_hz:g} Hz",
        t_ekf,
        2.0,
    )


def _time_pipeline(rep: _Report, problem, flight) -> None:
    """The whole pipeline, a new Pareto point, gradient vs COBYLA on COP, and the paper's stack."""
    from cop_app.planning import pipeline

    t0 = time.perf_counter()
    res = pipeline.plan(problem, method="gradient")
    t_plan = time.perf_counter() - t0
    evals = sum(st.result.evaluations for st in res.stages.values())
    rep.add(
        "whole pipeline, gradient method, one process (6 stages)",
        t_plan,
        60.0,
        note=f"{evals} evaluations; COP {'accepted' if res.cop_accepted else 'rejected'}",
    )
    t0 = time.perf_counter()
    point = pipeline.pareto_point(res, (0.5, 0.25, 0.25), 1e-3)
    t_point = time.perf_counter() - t0
    full = pipeline.pareto_point(res, (0.5, 0.25, 0.25), 1e-3, max_evals=problem.planning.max_evals)
    rep.add(
        "new (w, rho) Pareto point from cached utopia/nadir",
        t_point,
        3.0,
        note=f"{point.result.evaluations} evaluations, U = {point.result.U:.5g} "
        f"(U = {full.result.U:.5g} with the full {problem.planning.max_evals}-evaluation budget, "
        f"{full.result.wall_time_s:.1f} s)",
    )
    _compare_optimizers(rep, problem, flight, res)
    _time_paper_stack(rep, problem, flight, res, t_plan / max(evals, 1), evals)


def _compare_optimizers(rep: _Report, problem, flight, res) -> None:
    """COBYLA and the gradient method on the same COP problem and limits, from the same start."""
    from cop_app.planning import pipeline
    from cop_app.planning.optimize import Goal, optimize

    start, target = _ends(problem)

    goal = Goal(
        "tchebycheff",
        weights=pipeline.COP_WEIGHTS,
        utopia=tuple(res.utopia),
        nadir=tuple(res.nadir),
        rho=problem.planning.rho,
        normalised=problem.planning.rho_normalised,
    )
    z_init = res.stages["init"].z
    lim = {"max_evals": problem.planning.max_evals, "max_time_s": problem.planning.max_time_s}
    t0 = time.perf_counter()
    grad = optimize(flight, goal, z_init, start, target, method="gradient", **lim)
    t_g = time.perf_counter() - t0
    t0 = time.perf_counter()
    cob = optimize(flight, goal, z_init, start, target, method="cobyla", **lim)
    t_c = time.perf_counter() - t0
    print(
        f"  COP objective under the same limits ({lim['max_evals']} evaluations): "
        f"gradient U = {grad.U:.6g} ({grad.status}, {t_g:.1f} s), COBYLA U = {cob.U:.6g} ({cob.status}, {t_c:.1f} s)"
    )
    rep.rows.append(
        {
            "name": "COP objective, gradient vs COBYLA",
            "gradient_U": grad.U,
            "cobyla_U": cob.U,
            "gradient_status": grad.status,
            "cobyla_status": cob.status,
            "gradient_s": t_g,
            "cobyla_s": t_c,
            "max_evals": lim["max_evals"],
        }
    )


def _time_paper_stack(rep: _Report, problem, flight, res, per_eval_ours: float, evals: int) -> None:
    """The paper's stack: COBYLA on SciPy flights, F_Pi by central differences, capped budget."""
    import nlopt

    from cop_app.benchmark import reference

    start, target = _ends(problem)
    s = flight.structure
    z_init = res.stages["init"].z

    n_cap = 3
    calls = []

    def paper_objective(x, grad_out):
        t1 = time.perf_counter()
        val = reference.f_pi_scipy(problem, s.curve(x, start, target), rtol=1e-8, atol=1e-10)
        calls.append(time.perf_counter() - t1)
        return val

    opt = nlopt.opt(nlopt.LN_COBYLA, s.n_dec)
    opt.set_min_objective(paper_objective)
    opt.set_maxeval(n_cap)
    try:
        opt.optimize(z_init.copy())
    except nlopt.RoundoffLimited:
        pass
    per_eval = statistics.median(calls)
    rep.add(f"baseline: one COBYLA evaluation on SciPy (F_Pi by differences, {n_cap} evaluations capped)", per_eval)
    rep.ratio("speed-up per pipeline evaluation (incl. gradients) vs paper stack", per_eval / per_eval_ours)
    rep.add(
        "paper stack extrapolated to this pipeline's evaluation count",
        per_eval * evals,
        note=f"{evals} evaluations x {per_eval:.2f} s (the paper reports about 2.4 h)",
    )


def _write_json(rep: _Report, problem, json_path: str) -> None:
    meta = {
        "version": __version__,
        "preset": problem.name,
        "cores": os.cpu_count(),
        "machine": platform.machine(),
        "time": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    Path(json_path).write_text(json.dumps({"meta": meta, "results": rep.rows}, indent=2, default=float))
    print(f"wrote {json_path}")
