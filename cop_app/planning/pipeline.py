r"""The COP planning pipeline (paper Sec. III-C, Fig. 1; docs/DESIGN.md §7).

1. **Preconditioning** (``init``): seeded random interior way-points in the admissible box A,
   projected onto the constraints (rotor-speed limits along the nominal closed loop; nominal flight
   ends on the target, by moving the final way-point: the tracking lag is compensated) → a_INIT.
2. **Single objectives** (``pi``, ``theta``, ``e2log``): minimise F_Π, F_Θ, F_E2LOG each from
   a_INIT → utopia :math:`F_i^O = F_i(a_i^O)`, payoff table :math:`F_i(a_j^O)`, nadir
   :math:`F_i^N = \max_j F_i(a_j^O)`.
3. **SIS**: Tchebycheff with w = (1/2, 1/2, 0), ρ = 1e-4, from a_INIT.
4. **COP**: w = (1/3, 1/3, 1/3), ρ = 1e-4, from a_INIT.
5. **Posterior filter**: a_COP is accepted only if it improves on a_INIT in both measures by at
   least δ = ``planning.filter_min_improvement`` (default 1 %):
   U_SIS(a_COP) < (1 − δ) U_SIS(a_INIT) and F_E2LOG(a_COP) < F_E2LOG(a_INIT) − δ |F_E2LOG(a_INIT)|
   (the paper: δ = 0). With ``planning.cop_mode = "constrained"`` (a deviation) the two conditions
   are constraints of the COP run itself (:attr:`cop_app.planning.optimize.Goal.caps`), so the run's
   optimum is a point better than INIT on both, or its status says that none was found.

Any further (w, ρ) Pareto point reuses the utopia and nadir and is warm-started from the computed
point whose weights are nearest. Independent stages (step 2) run through an executor passed in
(``concurrent.futures.Executor``); the pipeline never creates processes itself. A store, when
given, answers stages computed before (keyed by the problem's content hash) and receives each new
stage as soon as it finishes, so an interrupted run loses only the stage in flight.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass, field

import numpy as np

from cop_app.config import Preset, PresetError, check_target, preset_from_dict
from cop_app.core.flight import CompiledFlight, get_flight
from cop_app.planning import tchebycheff as tch
from cop_app.planning.optimize import Goal, OptimizationResult, decision_bounds, optimize
from cop_app.vocabulary import SINGLE_STAGES, STAGE_LABELS, STAGES, Stage  # noqa: F401 (re-exported)

SIS_WEIGHTS = (0.5, 0.5, 0.0)
"""Tchebycheff weights of SIS (Π and Θ, no observability)."""
COP_WEIGHTS = (1 / 3, 1 / 3, 1 / 3)
"""Tchebycheff weights of COP."""
FILTER_RHO = 1e-4
"""ρ of U_SIS as the posterior filter measures it (w = :data:`SIS_WEIGHTS`)."""

Progress = Callable[[str, int, float], None]
"""progress(stage, evaluation, cost): called after every objective evaluation."""


@dataclass
class StageResult:
    """One stage's optimisation and what it was asked to do."""

    name: str
    result: OptimizationResult
    weights: tuple[float, ...] | None = None
    rho: float | None = None
    accepted: bool = True
    """False when the posterior filter rejected the run (COP only)."""
    filtered: bool = False
    """True once :func:`posterior_filter` has judged this stage (COP only; stored with it)."""
    point_id: int | None = None
    from_store: bool = False
    """True when an identical stored point answered the request (nothing was optimised)."""

    @property
    def F(self) -> np.ndarray:
        return self.result.F

    @property
    def z(self) -> np.ndarray:
        return self.result.z

    def to_payload(self) -> dict:
        return {
            "name": self.name,
            "result": self.result.to_payload(),
            "weights": None if self.weights is None else list(self.weights),
            "rho": self.rho,
            "accepted": self.accepted,
            "filtered": self.filtered,
        }

    @classmethod
    def from_payload(cls, d: dict, point_id: int | None = None) -> StageResult:
        w = d.get("weights")
        return cls(
            name=d["name"],
            result=OptimizationResult.from_payload(d["result"]),
            weights=None if w is None else tuple(w),
            rho=d.get("rho"),
            accepted=bool(d.get("accepted", True)),
            filtered=bool(d.get("filtered", False)),
            point_id=point_id,
        )


@dataclass
class PlanResult:
    """Everything a planning run produced."""

    preset: Preset
    problem_key: str
    target: np.ndarray
    stages: dict[str, StageResult]
    utopia: np.ndarray
    nadir: np.ndarray
    payoff: np.ndarray
    """(3, 3): row j = stage a_j^O (pi, theta, e2log), column i = F_i."""
    cop_accepted: bool
    wall_time_s: float
    from_store: list[str] = field(default_factory=list)

    @property
    def start(self) -> np.ndarray:
        return np.asarray(self.preset.trajectory.start, float)

    @property
    def ok(self) -> bool:
        return all(s.result.ok for s in self.stages.values())

    def u_sis(self, F) -> float:
        """U_SIS of objective values F (the posterior filter's measure)."""
        return tch.tchebycheff(F, self.utopia, self.nadir, SIS_WEIGHTS, FILTER_RHO, self.preset.planning.rho_normalised)


def improvement_caps(init_F, utopia, nadir, normalised: bool, delta: float) -> tuple[float, float]:
    """(U_SIS cap, F_E2LOG cap) a point must stay strictly below to improve on INIT by δ in both:
    ((1 − δ) U_SIS(INIT), F_E2LOG(INIT) − δ |F_E2LOG(INIT)|)."""
    u0 = tch.tchebycheff(init_F, utopia, nadir, SIS_WEIGHTS, FILTER_RHO, normalised)
    e0 = float(init_F[2])
    return (1.0 - delta) * u0, e0 - delta * abs(e0)


def improves_on_init(result: PlanResult, F) -> bool:
    """F lowers both U_SIS and F_E2LOG below INIT's by ``planning.filter_min_improvement``."""
    init = result.stages["init"]
    cu, ce = improvement_caps(
        init.F,
        result.utopia,
        result.nadir,
        result.preset.planning.rho_normalised,
        result.preset.planning.filter_min_improvement,
    )
    return bool(np.all(np.isfinite(F)) and result.u_sis(F) < cu and float(F[2]) < ce)


def problem_for(preset: Preset, target=None) -> Preset:
    """The preset with its target fixed (validated against the admissible box)."""
    tgt = preset.trajectory.resolved_target() if target is None else np.asarray(target, float)
    if tgt.shape == (3,):
        tgt = np.append(tgt, 0.0)
    check_target(preset, tgt, name="target")
    d = preset.to_dict()
    d["trajectory"]["target"] = [float(v) for v in tgt]
    return preset_from_dict(d)


def initial_guess(preset: Preset, flight: CompiledFlight) -> tuple[np.ndarray, np.ndarray]:
    """Seeded random interior way-points (and zero end offset): (z, x in scaled [0, 1] units).

    Way-points are drawn uniformly in the part of the box A that lies within ``init_spread`` of
    the straight line from start to target (1 = the whole box, the paper's literal setting).
    """
    lo, hi = decision_bounds(flight)
    x_line = (straight_line(preset, flight) - lo) / (hi - lo)  # in [0, 1]: straight_line clips to the box
    rng = np.random.default_rng(preset.planning.seed)
    x = x_line + preset.planning.init_spread * (rng.uniform(0, 1, lo.size) - x_line)
    x[-3:] = 0.5  # no end offset
    return lo + (hi - lo) * x, x


def _limits(preset: Preset, method: str | None) -> dict:
    p = preset.planning
    return {
        "method": method or p.optimizer,
        "max_evals": p.max_evals,
        "max_time_s": p.max_time_s,
        "xtol_rel": p.xtol_rel,
        "ftol_rel": p.ftol_rel,
    }


def run_stage(
    preset_dict: dict,
    name: str,
    goal: Goal,
    z0: np.ndarray,
    limits: dict,
    progress: Progress | None = None,
    cancel: Callable[[], bool] | None = None,
) -> StageResult:
    """Run one stage; top-level and picklable so that an executor's worker can run it."""
    preset = preset_from_dict(preset_dict)
    flight = get_flight(preset)
    start, target = np.asarray(preset.trajectory.start, float), preset.trajectory.resolved_target()
    res = optimize(flight, goal, z0, start, target, cancel=cancel, progress=progress, label=name, **limits)
    return StageResult(
        name=name,
        result=res,
        weights=goal.weights if goal.kind == "tchebycheff" else None,
        rho=goal.rho if goal.kind == "tchebycheff" else None,
    )


def straight_line(preset: Preset, flight: CompiledFlight) -> np.ndarray:
    """Optimiser vector of the straight line from start to target at constant speed (zero offset).

    Interior way-points on the line, velocity (target - start) / T, higher derivatives zero: a
    slow, smooth reference that the closed loop tracks closely, so it satisfies the flight envelope
    of any sensible preset (the starting point of preconditioning).
    """
    s, t = flight.structure, preset.trajectory
    start, target = np.asarray(t.start, float), t.resolved_target()
    lo, hi = decision_bounds(flight)
    line = np.zeros((s.pieces - 1, 4, t.n_jc))
    for i in range(1, s.pieces):
        line[i - 1, :, 0] = start + (target - start) * i / s.pieces
    line[:, :, 1] = (target - start) / t.duration_s
    return np.clip(np.append(line.ravel(), np.zeros(3)), lo, hi)


def precondition(preset: Preset, *, method: str | None = None, progress=None, cancel=None) -> StageResult:
    """Stage 1: the seeded random way-points projected onto every constraint (paper Sec. III-C).

    The projection minimises the scaled distance to the random way-points subject to the rotor
    limits, the end-on-target condition and the flight envelope, starting from the straight line
    (:func:`straight_line`, feasible for sensible presets) rather than from the random point
    (``planning.precondition_start = "line"``, default): a wild random trajectory (way-points
    anywhere in the box) is far outside the envelope, and SQP from a feasible start stays feasible
    while it moves toward it. ``"random"`` starts from the random point (the paper's path). The result is a_INIT, or an
    ``infeasible`` status whose message names the violated constraint and its margin.

    ``planning.precondition_method = "gradient"`` (default) uses SLSQP whatever ``planning.optimizer``
    the later stages use; ``"same"`` uses that optimizer, and COBYLA then gets at least 4 n
    evaluations (its starting simplex alone takes n + 1).
    """
    flight = get_flight(preset)
    z_rand, x_rand = initial_guess(preset, flight)
    limits = _limits(preset, method)
    p = preset.planning
    limits["max_evals"] = p.precondition_max_evals
    if p.precondition_method == "gradient":
        limits["method"] = "gradient"
    elif limits["method"] == "cobyla":
        limits["max_evals"] = max(p.precondition_max_evals, 4 * flight.n_dec)
    goal = Goal("feasibility", anchor=tuple(x_rand[:-3]))
    z0 = straight_line(preset, flight) if p.precondition_start == "line" else z_rand
    return run_stage(preset.to_dict(), "init", goal, z0, limits, progress, cancel)


def plan(
    preset: Preset,
    *,
    target=None,
    method: str | None = None,
    executor: Executor | None = None,
    store=None,
    progress: Progress | None = None,
    cancel: Callable[[], bool] | None = None,
    stages: tuple[str, ...] = STAGES,
) -> PlanResult:
    """Run (or load from ``store``) the whole pipeline for one target."""
    t0 = time.perf_counter()
    problem = problem_for(preset, target)
    if method is not None:
        problem = problem.with_changes(planning={"optimizer": method})
    key = problem.problem_key()
    get_flight(problem)  # build or load the library here once, before executor workers need it
    pd = problem.to_dict()
    limits = _limits(problem, None)
    done, from_store = _stored_stages(store, key, pd, stages)
    finish = _stage_recorder(done, store, key, progress)
    if "init" not in done:
        finish(precondition(problem, progress=progress, cancel=cancel))
    init = done["init"]
    z_init = init.z
    if not init.result.ok:  # nothing to optimise from: report why, store nothing
        nan = np.full(3, np.nan)
        return _plan_result(problem, key, done, nan, nan, np.full((3, 3), np.nan), t0, from_store)

    _single_objective_stages(pd, z_init, limits, done, finish, executor, progress, cancel)
    payoff = np.array([done[n].F for n in SINGLE_STAGES])  # row j: F at a_j^O
    utopia = np.diag(payoff).copy()
    nadir = payoff.max(axis=0)
    for name, weights in (("sis", SIS_WEIGHTS), ("cop", COP_WEIGHTS)):
        if name in stages and name not in done:
            goal = _utility_goal(problem, name, weights, init.F, utopia, nadir)
            finish(run_stage(pd, name, goal, z_init, limits, progress, cancel))

    result = _plan_result(problem, key, done, utopia, nadir, payoff, t0, from_store)
    if "cop" in done:
        result.cop_accepted = _filtered_cop(result, done, store, key).accepted
    return result


def _stage_recorder(
    done: dict[str, StageResult], store, key: str, progress: Progress | None
) -> Callable[[StageResult], StageResult]:
    """``finish(stage)``: records a finished stage in ``done``, keeps it in ``store`` and reports it."""

    def finish(stage: StageResult) -> StageResult:
        done[stage.name] = stage
        # a cancelled stage is redone next time; an infeasible a_INIT ends the run and is not kept
        keep = stage.result.status != "cancelled" and (stage.name != "init" or stage.result.ok)
        if store is not None and keep:
            store.put_stage(key, stage.name, stage.to_payload())
        if progress is not None:
            progress(stage.name, -1, stage.result.U)  # -1: stage finished
        return stage

    return finish


def _single_objective_stages(
    pd: dict,
    z_init: np.ndarray,
    limits: dict,
    done: dict[str, StageResult],
    finish: Callable[[StageResult], StageResult],
    executor: Executor | None,
    progress: Progress | None,
    cancel: Callable[[], bool] | None,
) -> None:
    """The Π, Θ and E2LOG optima not yet in ``done``, from a_INIT: on ``executor`` when more than one
    is left (finished in stage order), else here."""
    todo = [n for n in SINGLE_STAGES if n not in done]
    goals = {n: Goal("single", index=i) for i, n in enumerate(SINGLE_STAGES)}
    if executor is not None and len(todo) > 1:
        futures = {n: executor.submit(run_stage, pd, n, goals[n], z_init, limits) for n in todo}
        for n in todo:
            finish(futures[n].result())
    else:
        for n in todo:
            finish(run_stage(pd, n, goals[n], z_init, limits, progress, cancel))


def _filtered_cop(result: PlanResult, done: dict[str, StageResult], store, key: str) -> StageResult:
    """The COP stage after the posterior filter (applied once, then stored with its verdict)."""
    cop = done["cop"]
    if not cop.filtered:
        cop = posterior_filter(result, cop)
        done["cop"] = cop
        if store is not None and cop.result.status != "cancelled":
            store.put_stage(key, "cop", cop.to_payload())
    return cop


def _stored_stages(store, key: str, pd: dict, stages: tuple[str, ...]) -> tuple[dict[str, StageResult], list[str]]:
    """(stages already in ``store`` (cancelled ones are redone), their names); registers the problem."""
    done: dict[str, StageResult] = {}
    from_store: list[str] = []
    if store is not None:
        store.put_problem(key, pd)
        for name in stages:
            payload = store.get_stage(key, name)
            if payload is not None and payload["result"]["status"] != "cancelled":
                done[name] = StageResult.from_payload(payload)
                from_store.append(name)
    return done, from_store


def _utility_goal(problem: Preset, name: str, weights, init_F, utopia, nadir) -> Goal:
    """The Tchebycheff goal of SIS or COP (``constrained`` COP: the filter's conditions as caps)."""
    planning = problem.planning
    caps = None
    if name == "cop" and planning.cop_mode == "constrained":
        cu, ce = improvement_caps(init_F, utopia, nadir, planning.rho_normalised, planning.filter_min_improvement)
        caps = (float(cu), float(ce))
    return Goal(
        "tchebycheff",
        weights=weights,
        utopia=tuple(utopia),
        nadir=tuple(nadir),
        rho=planning.rho,
        normalised=planning.rho_normalised,
        caps=caps,
    )


def _plan_result(problem: Preset, key: str, done, utopia, nadir, payoff, t0: float, from_store) -> PlanResult:
    return PlanResult(
        preset=problem,
        problem_key=key,
        target=problem.trajectory.resolved_target(),
        stages=done,
        utopia=utopia,
        nadir=nadir,
        payoff=payoff,
        cop_accepted=False,
        wall_time_s=time.perf_counter() - t0,
        from_store=from_store,
    )


def posterior_filter(result: PlanResult, stage: StageResult) -> StageResult:
    """The paper's posterior preference on a COP run's cost history (Sec. III-C).

    Among the run's feasible iterates, keep those that improve on a_INIT by δ =
    ``planning.filter_min_improvement`` in both measures (:func:`improves_on_init`); a_COP is the
    one of them with the lowest COP utility. If none qualifies, the run's optimum is kept and marked
    rejected (``accepted = False``). In ``constrained`` mode the run's feasible iterates meet the
    two conditions already, so the filter returns the run's optimum (or rejects an infeasible run).
    """
    init, h = result.stages["init"], stage.result.history
    planning = result.preset.planning
    cu, ce = improvement_caps(
        init.F, result.utopia, result.nadir, planning.rho_normalised, planning.filter_min_improvement
    )
    F_hist = np.column_stack([h["F_Pi"], h["F_Theta"], h["F_E2LOG"]])
    u_sis = np.array([result.u_sis(F) for F in F_hist])
    ok = h["feasible"].astype(bool) & (u_sis < cu) & (F_hist[:, 2] < ce)
    res = stage.result
    if not ok.any() or not res.ok:
        why = (
            f"no iterate improves both U_SIS and F_E2LOG on INIT by {planning.filter_min_improvement:.3g} "
            f"(U_SIS < {cu:.6g}, F_E2LOG < {ce:.6g})"
        )
        if planning.cop_mode == "constrained":
            why = "constrained COP found no feasible point: " + why
        res = dataclasses.replace(res, message=f"posterior filter: {why}; " + res.message)
        return dataclasses.replace(stage, result=res, accepted=False, filtered=True)
    k = int(np.flatnonzero(ok)[np.argmin(h["U"][ok])])
    flight = get_flight(result.preset)
    z = h["z"][k]
    F, g = flight.objectives(z, result.start, result.target)
    res = dataclasses.replace(
        res,
        z=z,
        F=F,
        g=g,
        envelope=flight.envelope(z, result.start, result.target),
        U=float(h["U"][k]),
        message=f"posterior filter: iterate {k + 1} of {len(h['U'])} (run stopped: {res.message})",
    )
    return dataclasses.replace(stage, result=res, accepted=True, filtered=True)


def computed_points(result: PlanResult, store=None) -> list[StageResult]:
    """All stages with weights (single stages count as unit weights) plus stored user points."""
    pts = []
    for i, n in enumerate(SINGLE_STAGES):
        if n in result.stages:
            st = result.stages[n]
            pts.append(StageResult(n, st.result, tuple(np.eye(3)[i]), None, st.accepted))
    for name in (Stage.SIS, Stage.COP):
        if name in result.stages:
            pts.append(result.stages[name])
    if store is not None:
        for payload in store.list_points(result.problem_key):
            pts.append(StageResult.from_payload(payload, point_id=payload["id"]))
    return pts


def _warm_start(result: PlanResult, store, w: np.ndarray, rho: float, normalised: bool) -> np.ndarray:
    """Start of a new point: the computed point with the lowest utility U_w,ρ at its own F.

    The objective values of every computed point are known, so ranking them costs no flight; a
    tie goes to the nearest weights (a_INIT ranks with equal weights). With no usable point, a_INIT.
    """
    init = result.stages["init"]
    candidates = [p for p in computed_points(result, store) if p.weights is not None and p.result.ok]
    if init.result.ok:
        candidates.append(StageResult("init", init.result, (1 / 3, 1 / 3, 1 / 3), None, init.accepted))
    if not candidates:
        return init.z

    def rank(p: StageResult) -> tuple[float, float]:
        u = tch.tchebycheff(p.F, result.utopia, result.nadir, w, rho, normalised)
        return u, float(np.linalg.norm(np.asarray(p.weights) - w))

    return min(candidates, key=rank).z


def pareto_point(
    result: PlanResult,
    weights,
    rho: float | None = None,
    *,
    method: str | None = None,
    store=None,
    progress: Progress | None = None,
    cancel: Callable[[], bool] | None = None,
    normalised: bool | None = None,
    max_evals: int | None = None,
) -> StageResult:
    """A new (w, ρ) Pareto point from the cached utopia and nadir, warm-started.

    Its budget is ``planning.point_max_evals`` (default 40) unless ``max_evals`` is given: a point
    starts from the computed point that is best for its own utility (:func:`_warm_start`), so it
    needs fewer evaluations than a stage that starts from a_INIT (``cop-app bench`` prints the
    utility reached against the full stage budget).
    """
    w = tch.validate_weights(weights)
    rho = tch.validate_rho(result.preset.planning.rho if rho is None else rho)
    if result.utopia is None or len(result.utopia) != 3:
        raise PresetError("pareto point: the plan has no utopia/nadir points yet")
    problem = result.preset
    if method is not None:
        problem = problem.with_changes(planning={"optimizer": method})
    norm = problem.planning.rho_normalised if normalised is None else normalised
    if store is not None and method is None and normalised is None and max_evals is None:
        stored = _stored_point(store, result.problem_key, w, rho)
        if stored is not None:
            return stored
    z0 = _warm_start(result, store, w, rho, norm)
    goal = Goal(
        "tchebycheff",
        weights=tuple(w),
        utopia=tuple(result.utopia),
        nadir=tuple(result.nadir),
        rho=rho,
        normalised=norm,
    )
    limits = _limits(problem, None)
    limits["max_evals"] = problem.planning.point_max_evals if max_evals is None else max_evals
    stage = run_stage(problem.to_dict(), "point", goal, z0, limits, progress, cancel)
    stage.accepted = bool(stage.result.ok and improves_on_init(result, stage.F))
    if store is not None:
        stage.point_id = store.add_point(result.problem_key, stage.to_payload())
    return stage


def _stored_point(store, problem_key: str, w: np.ndarray, rho: float) -> StageResult | None:
    """The stored point of the same weights and ρ (not a cancelled one), marked ``from_store``.

    The problem key fixes the optimiser, the ρ normalisation and the point budget, so a point with
    the same weights and ρ answers, as a repeated plan is answered by its stages."""
    for payload in store.list_points(problem_key):
        same_w = payload.get("weights") is not None and np.array_equal(np.asarray(payload["weights"]), w)
        if same_w and payload.get("rho") == rho and payload["result"].get("status") != "cancelled":
            stage = StageResult.from_payload(payload, point_id=payload.get("id"))
            stage.from_store = True
            return stage
    return None
