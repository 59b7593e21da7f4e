r"""Constrained trajectory optimisation over NLopt (paper Eq. ``fmincon``; docs/DESIGN.md §6-7).

Problem, in the optimiser vector :math:`z = (a, \delta)` (interior way-points, end offset):

.. math::
    \min_z U(z) \quad \text{s.t.} \quad z \in \mathcal{A}, \quad
    g_\text{rotor}(z) \le 0, \quad \|r(T) - P_T\|^2 \le \epsilon^2, \quad g_\text{env}(z) \le 0

``g_rotor`` is the Kreisselmeier-Steinhauser aggregate of the squared-rotor-speed limits along the
nominal closed loop (:mod:`cop_app.core.flight`); ε is ``trajectory.end_tolerance_m``; ``g_env`` the KS
aggregate of the flight-envelope limits on the flight and its reference (:mod:`cop_app.core.envelope`).
Feasibility is judged at the true limits: the rotor aggregate (an upper bound of the largest term),
the end distance and each envelope family's largest term (not its smooth aggregate).

Two methods:

* ``gradient``: NLopt ``LD_SLSQP`` on the exact gradients of the compiled graph (one reverse
  sweep with several seed rows per iterate). Tchebycheff utilities use the smooth epigraph form
  with an extra variable α.
* ``cobyla``: NLopt ``LN_COBYLA`` on values only, the paper's method.

Variables are scaled to [0, 1] over the admissible box so the solvers see unit-free steps.
Every call returns an :class:`OptimizationResult` (status, best point, objective values, worst
constraint violation, evaluations, wall time, the full cost history); expected failures
(infeasible, diverged, limits reached) are statuses, never exceptions.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import nlopt
import numpy as np

from cop_app.core import envelope
from cop_app.core.flight import CompiledFlight
from cop_app.planning import tchebycheff as tch
from cop_app.vocabulary import OK_STATUSES, Status

FIRST_STEP = 0.05
"""Length of SLSQP's first step in scaled [0, 1] variables (sets the objective scale)."""
SOLVER_BACKOFF = (2e-3, 0.9)
"""What the solver is asked for, against what counts as feasible: the rotor and envelope aggregates
must be below -2e-3 (feasible: <= 0) and the end within 0.9 end_tolerance_m (feasible: within it). SQP iterates
approach an active constraint from outside; without the back-off most of them missed the true
limits by a few per cent (the end at 10.2-10.8 mm for 10 mm), so a run kept an early feasible
iterate as its best for dozens of evaluations."""
CAP_WEIGHTS = (0.5, 0.5, 0.0)
"""Weights of the capped U_SIS (the SIS stage's, :data:`cop_app.planning.pipeline.SIS_WEIGHTS`)."""
CAP_RHO = 1e-4
"""ρ of the capped U_SIS (the posterior filter's measure, :meth:`cop_app.planning.pipeline.PlanResult.u_sis`)."""
CAP_BACKOFF = 1e-3
"""The solver is asked for each capped value below cap − 1e-3·|cap| (feasible: below the cap)."""
STATUS_OK = OK_STATUSES
"""Statuses of a usable (feasible) result (:data:`cop_app.vocabulary.OK_STATUSES`)."""


@dataclass(frozen=True)
class Goal:
    """What to minimise: one objective, a Tchebycheff utility, or the distance to an anchor point.

    ``kind``: ``"single"`` (``index`` of F), ``"tchebycheff"`` (``weights``, ``utopia``, ``nadir``,
    ``rho``, ``normalised``), ``"achievement"`` (the same with the aspiration levels ``reference`` in
    place of the utopia and signed differences: :func:`cop_app.planning.front.achievement`), ``"feasibility"`` (squared scaled distance to ``anchor``: used by
    preconditioning to project a random trajectory onto the constraints).

    ``caps`` (constrained COP, a deviation from the paper): ``(U_SIS cap, F_E2LOG cap)``; a point
    is feasible only if U_SIS(F) < U_SIS cap and F_E2LOG < F_E2LOG cap, where U_SIS is the
    Tchebycheff utility with weights :data:`CAP_WEIGHTS`, ρ = :data:`CAP_RHO` and this goal's
    utopia, nadir and ``normalised``. Both are evaluated from F, their gradients from dF.
    """

    kind: str
    index: int = 0
    weights: tuple[float, ...] = (1 / 3, 1 / 3, 1 / 3)
    utopia: tuple[float, ...] = (0.0, 0.0, 0.0)
    nadir: tuple[float, ...] = (1.0, 1.0, 1.0)
    rho: float = 1e-4
    normalised: bool = False
    anchor: tuple[float, ...] | None = None
    reference: tuple[float, ...] | None = None
    caps: tuple[float, float] | None = None

    def u_sis(self, F: np.ndarray) -> float:
        """U_SIS of F with this goal's utopia and nadir (the capped measure)."""
        return tch.tchebycheff(F, self.utopia, self.nadir, CAP_WEIGHTS, CAP_RHO, self.normalised)

    def cap_excess(self, F: np.ndarray) -> np.ndarray:
        """(3,) relative excess over the caps, <= 0 where met: the two max-terms of U_SIS (each plus
        the ρ-sum) over the U_SIS cap, then F_E2LOG over its cap; each divided by |cap|."""
        F = np.asarray(F, float)
        assert self.caps is not None, "cap_excess needs caps"
        cu, ce = self.caps
        O = np.asarray(self.utopia)
        lam = tch.scales(CAP_WEIGHTS, self.utopia, self.nadir)
        aug = CAP_RHO * tch.augmentation(self.utopia, self.nadir, self.normalised)
        d = np.abs(F - O)
        ru = (lam[:2] * d[:2] + aug @ d - cu) / max(abs(cu), 1e-12)
        re = (F[2] - ce) / max(abs(ce), 1e-12)
        return np.array([ru[0], ru[1], re])

    def cap_jacobian(self, F: np.ndarray, dF: np.ndarray) -> np.ndarray:
        """(3, n) gradient of :meth:`cap_excess` from dF/dx (3, n)."""
        assert self.caps is not None, "cap_jacobian needs caps"
        cu, ce = self.caps
        O = np.asarray(self.utopia)
        lam = tch.scales(CAP_WEIGHTS, self.utopia, self.nadir)
        aug = CAP_RHO * tch.augmentation(self.utopia, self.nadir, self.normalised)
        dd = np.sign(np.asarray(F, float) - O)[:, None] * dF  # d|F - O|/dx
        common = aug @ dd
        return np.vstack(
            [
                (lam[0] * dd[0] + common) / max(abs(cu), 1e-12),
                (lam[1] * dd[1] + common) / max(abs(cu), 1e-12),
                dF[2] / max(abs(ce), 1e-12),
            ]
        )

    def caps_met(self, F: np.ndarray) -> bool:
        """Both caps strictly met (always True without caps)."""
        if self.caps is None:
            return True
        return bool(self.u_sis(F) < self.caps[0] and float(F[2]) < self.caps[1])

    def value(self, F: np.ndarray, x: np.ndarray | None = None) -> float:
        """U at objective values F (and scaled variables x for the feasibility goal)."""
        if self.kind == "single":
            return float(F[self.index])
        if self.kind == "tchebycheff":
            return tch.tchebycheff(F, self.utopia, self.nadir, self.weights, self.rho, self.normalised)
        if self.kind == "achievement":
            from cop_app.planning.front import achievement

            return achievement(F, self.reference, self.utopia, self.nadir, self.weights, self.rho, self.normalised)
        assert self.anchor is not None and x is not None, "the feasibility goal needs an anchor and x"
        return float(np.sum((x[: len(self.anchor)] - np.asarray(self.anchor)) ** 2))


@dataclass
class OptimizationResult:
    """Outcome of one optimisation (mav_trajectory_generation's OptimizationInfo, in spirit)."""

    status: str
    z: np.ndarray
    F: np.ndarray
    g: np.ndarray
    U: float
    max_violation: float
    evaluations: int
    gradient_evaluations: int
    wall_time_s: float
    optimizer: str
    message: str = ""
    history: dict[str, np.ndarray] = field(default_factory=dict)
    envelope: dict[str, float] = field(default_factory=dict)
    """Measured envelope of the best point's nominal flight (:func:`cop_app.core.envelope.measure`)."""

    @property
    def ok(self) -> bool:
        return self.status in STATUS_OK

    def to_payload(self) -> dict:
        return {
            "status": self.status,
            "z": self.z,
            "F": self.F,
            "g": self.g,
            "U": self.U,
            "max_violation": self.max_violation,
            "evaluations": self.evaluations,
            "gradient_evaluations": self.gradient_evaluations,
            "wall_time_s": self.wall_time_s,
            "optimizer": self.optimizer,
            "message": self.message,
            "history": dict(self.history),
            "envelope": dict(self.envelope),
        }

    @classmethod
    def from_payload(cls, d: dict) -> OptimizationResult:
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


class Cancelled(Exception):
    """Raised inside callbacks to stop NLopt when the caller cancels."""


def decision_bounds(flight: CompiledFlight) -> tuple[np.ndarray, np.ndarray]:
    """Box of the optimiser vector z: admissible way-point box A, then ±end_offset_bound (m)."""
    s, t = flight.structure, flight.preset.trajectory
    lo_a, hi_a = s.layout.box(*t.box())
    b = t.end_offset_bound_m
    return np.concatenate([lo_a, [-b] * 3]), np.concatenate([hi_a, [b] * 3])


class _Evaluator:
    """Memoised values and seed-row gradients of one iterate, with the evaluation history."""

    def __init__(self, flight, start, target, goal, lo, hi, cancel, progress, label):
        self.flight, self.start, self.target, self.goal = flight, start, target, goal
        self.lo, self.hi, self.span = lo, hi, hi - lo
        self.tol2 = flight.preset.trajectory.end_tolerance_m**2
        self.solver_tol2 = (SOLVER_BACKOFF[1] * flight.preset.trajectory.end_tolerance_m) ** 2
        self.cancel, self.progress, self.label = cancel, progress, label
        self.rows: dict[str, list] = {
            k: [] for k in ("U", "F_Pi", "F_Theta", "F_E2LOG", "g_rotor", "end_error_m", "g_envelope", "feasible", "z")
        }
        self.callback_error: BaseException | None = None
        self.evaluations = self.gradient_evaluations = 0
        self.best: tuple | None = None  # (feasible, -violation, -U) ordering via key
        self._key_vals = self._key_grad = None

    def z_of(self, x):
        return self.lo + self.span * x

    def values(self, x):
        key = x.tobytes()
        if self._key_vals != key:
            self._check_cancel()
            self._new_values(x, key, *self.flight.evaluate(self.z_of(x), self.start, self.target))
        return self._vals

    def gradients(self, x):
        """(F, g, dF/dx (3, n), d g_rotor/dx (n,), d ||e||^2/dx (n,), d g_env/dx (n,)), scaled variables.

        One call gives the values too (the same numbers as :meth:`values`), so an iterate whose
        gradient the solver asks for first costs no separate evaluation.
        """
        key = x.tobytes()
        if self._key_grad != key:
            if self._key_vals == key:
                F, g = self._vals
                _, _, J = self.flight.jacobian(self.z_of(x), self.start, self.target)
            else:
                self._check_cancel()
                F, g, env, J = self.flight.evaluate_with_jacobian(self.z_of(x), self.start, self.target)
                self._new_values(x, key, F, g, env)
            J = J * self.span  # chain rule to the scaled variables (rows: flight.GRADIENT_ROWS)
            self._grads = (F, g, J[0:3], J[3], J[4], J[5])
            self._key_grad = key
            self.gradient_evaluations += 1
        return self._grads

    def _check_cancel(self):
        # the first point (x0) is always evaluated, so even a cancelled run has a best point
        if self.cancel is not None and self.evaluations and self.cancel():
            raise Cancelled()

    def _new_values(self, x, key, F, g, env):
        self._vals = (F, g)
        self._key_vals = key
        self._record(x, F, g, env)

    def constraint_values(self, g):
        """Scaled constraints (rotor KS, end, envelope KS) <= 0 as the solver sees them
        (:data:`SOLVER_BACKOFF`)."""
        end = float(np.dot(g[1:4], g[1:4])) / self.solver_tol2 - 1.0
        return np.array([g[0] + SOLVER_BACKOFF[0], end, g[4] + SOLVER_BACKOFF[0]])

    def _record(self, x, F, g, env):
        self.evaluations += 1
        finite = bool(np.all(np.isfinite(F)) and np.all(np.isfinite(g)) and np.all(np.isfinite(env)))
        U = self.goal.value(F, x) if finite else math.inf
        end = float(np.linalg.norm(g[1:4])) if finite else math.inf
        tol = math.sqrt(self.tol2)
        env_worst = float(np.max(env)) if finite else math.inf
        violation = max(0.0, float(g[0]), end - tol, env_worst) if finite else math.inf
        # feasible: rotor KS <= 0, the end within tolerance and every envelope family's largest term
        # <= 0; up to the solver's constraint tolerance (1e-6 on the KS value and the normalised
        # envelope terms, 0.1 % of end_tolerance_m), documented in the README
        feasible = bool(finite and g[0] <= 1e-6 and end <= tol * (1 + 1e-3) and env_worst <= envelope.FEASIBILITY_TOL)
        if finite and self.goal.caps is not None:  # constrained COP: strictly below both caps
            violation = max(violation, float(np.max(self.goal.cap_excess(F))))
            feasible = feasible and self.goal.caps_met(F)
        for k, v in zip(self.rows, (U, *F, g[0], end, g[4] if finite else math.inf), strict=False):
            self.rows[k].append(float(v))
        self.rows["feasible"].append(feasible)
        self.rows["z"].append(self.z_of(x))
        rank = (feasible, -violation if not feasible else 0.0, -U)
        if self.best is None or rank > self.best[0]:
            self.best = (rank, x.copy(), F.copy(), g.copy(), U, violation)
        if self.progress is not None:
            self.progress(self.label, self.evaluations, U)


def optimize(
    flight: CompiledFlight,
    goal: Goal,
    z0: np.ndarray,
    start: np.ndarray,
    target: np.ndarray,
    *,
    method: str = "gradient",
    max_evals: int = 200,
    max_time_s: float = 60.0,
    xtol_rel: float = 1e-6,
    ftol_rel: float = 1e-7,
    cancel: Callable[[], bool] | None = None,
    progress: Callable[[str, int, float], None] | None = None,
    label: str = "",
) -> OptimizationResult:
    """Minimise ``goal`` from ``z0`` under the rotor-limit and end-on-target constraints."""
    t0 = time.perf_counter()
    if method not in ("gradient", "cobyla"):
        raise ValueError(f"optimizer: {method!r} is not allowed; expected 'gradient' or 'cobyla'")
    lo, hi = decision_bounds(flight)
    start, target = np.asarray(start, float), np.asarray(target, float)
    x0 = np.clip((np.asarray(z0, float) - lo) / (hi - lo), 0.0, 1.0)
    ev = _Evaluator(flight, start, target, goal, lo, hi, cancel, progress, label)
    F0, _ = ev.values(x0)
    if not np.all(np.isfinite(F0)):
        return _result(ev, Status.DIVERGED, "the initial trajectory's closed loop diverged", method, t0, x0)
    problem = _NloptProblem(ev, goal, method, x0, F0)
    opt, xs = problem.solver(max_evals, max_time_s, xtol_rel, ftol_rel)
    status, message = _run(opt, xs, ev)
    return _result(ev, status, message, method, t0, x0)


class _NloptProblem:
    """The NLopt callbacks of one optimisation: the objective (or the Tchebycheff epigraph), the
    rotor / end / envelope constraints and, for constrained COP, the caps."""

    def __init__(self, ev: _Evaluator, goal: Goal, method: str, x0: np.ndarray, F0: np.ndarray):
        self.ev, self.goal, self.method, self.x0, self.F0 = ev, goal, method, x0, F0
        self.n = x0.size
        self.epigraph = method == "gradient" and goal.kind in ("tchebycheff", "achievement")
        self.lam = tch.scales(goal.weights, goal.utopia, goal.nadir)
        self.aug = goal.rho * tch.augmentation(goal.utopia, goal.nadir, goal.normalised)
        self.O = np.asarray(goal.reference if goal.kind == "achievement" else goal.utopia)  # signed: the epigraph form
        self.obj_scale = 1.0
        if method == "gradient" and goal.kind != "feasibility":
            self._scale_first_step()

    def _scale_first_step(self):
        """SLSQP's first quasi-Newton step is the scaled gradient itself (identity Hessian): scale
        the objective so that this step is FIRST_STEP of the box, not a leap far outside the
        constraints (F_E2LOG grows without bound with aggressive flight)."""
        goal = self.goal
        _, _, dF0, _, _, _ = self.ev.gradients(self.x0)
        if goal.kind == "single":
            slope = np.linalg.norm(dF0[goal.index])
        else:
            slope = np.max(np.linalg.norm(self.lam[:, None] * dF0, axis=1))
        self.obj_scale = FIRST_STEP / max(float(slope), 1e-12)
        if self.epigraph:  # scale the utility, i.e. alpha and the epigraph constraints together
            self.lam, self.aug = self.lam * self.obj_scale, self.aug * self.obj_scale

    def solver(self, max_evals, max_time_s, xtol_rel, ftol_rel) -> tuple[nlopt.opt, np.ndarray]:
        """The configured NLopt solver and its starting vector."""
        ev, n = self.ev, self.n
        algorithm = nlopt.LD_SLSQP if self.method == "gradient" else nlopt.LN_COBYLA
        opt = nlopt.opt(algorithm, n + (1 if self.epigraph else 0))
        lower, upper, xs = np.zeros(n), np.ones(n), self.x0
        if self.epigraph:
            alpha0 = float(np.max(self.lam * (self.F0 - self.O))) + 1e-3
            lower, upper = np.append(lower, -1e3), np.append(upper, 1e3)
            xs = np.append(self.x0, alpha0)
            opt.add_inequality_mconstraint(_guarded(ev, self.tcheb_constraints), np.full(3, 1e-8))
        opt.set_lower_bounds(lower)
        opt.set_upper_bounds(upper)
        opt.set_min_objective(_guarded(ev, self.objective))
        opt.add_inequality_mconstraint(_guarded(ev, self.constraints), np.full(3, 1e-7))
        if self.goal.caps is not None:
            opt.add_inequality_mconstraint(_guarded(ev, self.cap_constraints), np.full(3, 1e-8))
        opt.set_maxeval(max_evals)
        opt.set_maxtime(max_time_s)
        opt.set_xtol_rel(xtol_rel)
        opt.set_ftol_rel(ftol_rel)
        if self.method == "cobyla":
            opt.set_initial_step(np.append(np.full(n, 0.05), [0.05] if self.epigraph else []))
        return opt, xs

    def objective(self, xe, grad):
        ev, goal, x = self.ev, self.goal, xe[: self.n]
        if self.epigraph:
            if grad.size:
                F, _, dF, _, _, _ = ev.gradients(x)
                grad[: self.n] = self.aug @ dF
                grad[self.n] = 1.0
            else:
                F, _ = ev.values(x)
            return float(xe[self.n] + self.aug @ (F - self.O)) if np.all(np.isfinite(F)) else 1e30
        if goal.kind == "feasibility":
            a = np.asarray(goal.anchor)
            if grad.size:
                grad[:] = 0.0
                grad[: a.size] = 2.0 * (x[: a.size] - a)
            ev.values(x)
            return float(np.sum((x[: a.size] - a) ** 2))
        if grad.size:
            F, _, dF, _, _, _ = ev.gradients(x)
            grad[:] = dF[goal.index] * self.obj_scale
        else:
            F, _ = ev.values(x)
        val = F[goal.index] if goal.kind == "single" else goal.value(F, x)
        return float(val * self.obj_scale) if math.isfinite(val) else 1e30

    def constraints(self, result, xe, grad):
        ev, x = self.ev, xe[: self.n]
        if grad.size:
            _, g, _, dg_rotor, dend, dg_env = ev.gradients(x)
            grad[:] = 0.0
            grad[0, : self.n] = dg_rotor
            grad[1, : self.n] = dend / ev.solver_tol2
            grad[2, : self.n] = dg_env
        else:
            _, g = ev.values(x)
        c = ev.constraint_values(g)
        result[:] = np.where(np.isfinite(c), c, 1e30)

    def tcheb_constraints(self, result, xe, grad):
        ev, x, alpha = self.ev, xe[: self.n], xe[self.n]
        if grad.size:
            F, _, dF, _, _, _ = ev.gradients(x)
            grad[:] = 0.0
            grad[:, : self.n] = self.lam[:, None] * dF
            grad[:, self.n] = -1.0
        else:
            F, _ = ev.values(x)
        r = self.lam * (F - self.O) - alpha
        result[:] = np.where(np.isfinite(r), r, 1e30)

    def cap_constraints(self, result, xe, grad):
        ev, goal, x = self.ev, self.goal, xe[: self.n]
        if grad.size:
            F, _, dF, *_ = ev.gradients(x)
            grad[:] = 0.0
            grad[:, : self.n] = goal.cap_jacobian(F, dF)
        else:
            F, _ = ev.values(x)
        c = goal.cap_excess(F) + CAP_BACKOFF
        result[:] = np.where(np.isfinite(c), c, 1e30)


_NLOPT_MESSAGES = {
    1: "success",
    2: "stopval reached",
    3: "ftol reached",
    4: "xtol reached",
    5: "evaluation limit reached",
    6: "time limit reached",
}


def _run(opt: nlopt.opt, xs: np.ndarray, ev: _Evaluator) -> tuple[Status, str]:
    """Run NLopt; its outcome as a status and message (a callback's own error is re-raised)."""
    try:
        opt.optimize(xs)
    except Cancelled:
        return Status.CANCELLED, "cancelled by the caller"
    except nlopt.RoundoffLimited:
        return Status.ROUNDOFF_LIMITED, "stopped: roundoff-limited (best point kept)"
    except BaseException as exc:
        if ev.callback_error is not None:  # a defect in our own callbacks: surface it, never a status
            raise ev.callback_error from None
        if not isinstance(exc, RuntimeError):
            raise
        return Status.FAILED, f"NLopt failed: {exc}"  # its generic failure, e.g. a singular SLSQP step
    code = opt.last_optimize_result()
    status = {nlopt.MAXEVAL_REACHED: Status.MAX_EVALS, nlopt.MAXTIME_REACHED: Status.MAX_TIME}.get(
        code, Status.CONVERGED
    )
    return status, _NLOPT_MESSAGES.get(code, f"NLopt code {code}")


def _guarded(ev: _Evaluator, callback):
    """A callback that records any exception other than :class:`Cancelled` before NLopt sees it.

    NLopt turns an exception raised in a callback into a forced stop and re-raises a generic error;
    keeping the original lets :func:`optimize` re-raise it, so a programming error in a callback is
    never reported as a converged or failed optimisation.
    """

    def wrapped(*args):
        try:
            return callback(*args)
        except Cancelled:
            raise
        except BaseException as exc:
            ev.callback_error = exc
            raise

    return wrapped


def _result(ev: _Evaluator, status, message, method, t0, x0) -> OptimizationResult:
    assert ev.best is not None, "optimize evaluates x0 before it can end"
    (feasible, _, _), x, F, g, U, violation = ev.best
    measured: dict[str, float] = {}
    if np.all(np.isfinite(F)):
        measured = ev.flight.envelope(ev.z_of(x), ev.start, ev.target)
    if status not in (Status.CANCELLED, Status.DIVERGED) and not feasible:
        status = Status.INFEASIBLE
        broken = envelope.violations(ev.flight.preset, measured)
        if g[0] > 1e-6:
            broken.insert(0, f"rotor limits: KS aggregate {g[0]:.3g} > 0")
        detail = "; ".join(broken) if broken else f"violation {violation:.3g}"
        message = (message + "; " if message else "") + f"no feasible point found ({detail})"
    return OptimizationResult(
        status=status,
        z=ev.z_of(x),
        F=F,
        g=g,
        U=float(U),
        max_violation=float(violation),
        evaluations=ev.evaluations,
        gradient_evaluations=ev.gradient_evaluations,
        wall_time_s=time.perf_counter() - t0,
        optimizer=method,
        message=message,
        history={k: np.asarray(v) for k, v in ev.rows.items()},  # per evaluation; "z": (evals, n_dec)
        envelope=measured,
    )
