"""The project's vocabulary: stages and trajectory kinds, objectives, optimisation statuses.

One definition of each name set, imported by every layer (core excepted: it knows none of them).
The members are ``StrEnum``/``IntEnum``, so they compare equal to the plain strings and integers
stored in result files and sent between processes: ``Stage.COP == "cop"``, ``Objective.E2LOG == 2``.
"""

from __future__ import annotations

from enum import IntEnum, StrEnum


class Stage(StrEnum):
    """The six stages of the COP pipeline (paper Sec. III-C, Fig. 1), which are also the kinds of
    trajectory a plan offers."""

    INIT = "init"
    PI = "pi"
    THETA = "theta"
    E2LOG = "e2log"
    SIS = "sis"
    COP = "cop"

    @property
    def label(self) -> str:
        """Display label: ``INIT``, ``min F_Pi``, ..., ``COP``."""
        return _STAGE_LABELS[self]


_STAGE_LABELS = {
    Stage.INIT: "INIT",
    Stage.PI: "min F_Pi",
    Stage.THETA: "min F_Theta",
    Stage.E2LOG: "min F_E2LOG",
    Stage.SIS: "SIS",
    Stage.COP: "COP",
}

STAGES: tuple[Stage, ...] = tuple(Stage)
"""Every stage, in pipeline order."""
SINGLE_STAGES: tuple[Stage, ...] = (Stage.PI, Stage.THETA, Stage.E2LOG)
"""The single-objective stages, in objective order (row j of the payoff table is stage j)."""
PAPER_KINDS: tuple[Stage, ...] = (Stage.INIT, Stage.SIS, Stage.E2LOG, Stage.COP)
"""The four trajectory kinds the paper's evaluation compares (paper Sec. IV)."""
STAGE_LABELS: dict[str, str] = {s.value: s.label for s in Stage}
"""Display label of every stage, keyed by its plain name."""


class Objective(IntEnum):
    """The three objectives, by their index in F (paper Eqs. ``u_pi``, ``u_theta``, ``u_e2log``)."""

    PI = 0
    THETA = 1
    E2LOG = 2

    @property
    def key(self) -> str:
        """Plain name, as in cost histories: ``F_Pi``, ``F_Theta``, ``F_E2LOG``."""
        return ("F_Pi", "F_Theta", "F_E2LOG")[self]

    @property
    def symbol(self) -> str:
        """Display symbol: ``F_Π``, ``F_Θ``, ``F_E2LOG``."""
        return ("F_Π", "F_Θ", "F_E2LOG")[self]

    @property
    def stage(self) -> Stage:
        """The single-objective stage that minimises this objective."""
        return SINGLE_STAGES[self]


OBJECTIVE_KEYS: tuple[str, ...] = tuple(o.key for o in Objective)


class Status(StrEnum):
    """How an optimisation ended (:class:`cop_app.planning.optimize.OptimizationResult.status`)."""

    CONVERGED = "converged"
    MAX_EVALS = "max_evals"
    MAX_TIME = "max_time"
    ROUNDOFF_LIMITED = "roundoff_limited"
    INFEASIBLE = "infeasible"
    DIVERGED = "diverged"
    FAILED = "failed"
    CANCELLED = "cancelled"

    @property
    def ok(self) -> bool:
        """A usable result: a feasible best point (see :data:`OK_STATUSES`)."""
        return self in OK_STATUSES

    @property
    def meaning(self) -> str:
        """One sentence for users (tables, tooltips)."""
        return _STATUS_MEANING[self]


OK_STATUSES: frozenset[Status] = frozenset(
    {Status.CONVERGED, Status.MAX_EVALS, Status.MAX_TIME, Status.ROUNDOFF_LIMITED}
)
"""Statuses of a usable result; the others have no feasible point (or were stopped before one)."""

_STATUS_MEANING = {
    Status.CONVERGED: "the optimiser met its tolerance",
    Status.MAX_EVALS: "the evaluation budget ran out; the best feasible point is kept",
    Status.MAX_TIME: "the time limit was reached; the best feasible point is kept",
    Status.ROUNDOFF_LIMITED: "the optimiser stopped on round-off; the best feasible point is kept",
    Status.INFEASIBLE: "no point met every constraint; the message names the violated one",
    Status.DIVERGED: "the closed loop diverged at the start point",
    Status.FAILED: "the optimiser failed (NLopt's generic error)",
    Status.CANCELLED: "cancelled by the user",
}


class JobState(StrEnum):
    """The state of one dashboard job kind (:mod:`cop_app.app.jobs` events,
    :class:`cop_app.app.state.JobStatus`)."""

    IDLE = "idle"
    """Nothing requested yet."""
    QUEUED = "queued"
    """Requested, waiting for its kind's slot or its debounce."""
    STARTED = "started"
    """Submitted to a worker."""
    RUNNING = "running"
    """Started, and the worker said which item it works on (the status shows it)."""
    DONE = "done"
    FAILED = "failed"
    """An exception in the worker, or a worker process that died."""
    CANCELLED = "cancelled"
    """Stopped by Cancel (a running job) or dropped (a waiting request)."""
    SUPERSEDED = "superseded"
    """A waiting request replaced by a newer one of its kind."""
    POOL_REPLACED = "pool-replaced"
    """The worker pool was restarted after a crash (kind ``"pool"``)."""
    PREEMPTED = "preempted"
    """The background sweep yielded to a foreground request (kind ``"sweep"``)."""
    REQUEUED = "requeued"
    """A sweep item went back to the queue (pre-empted, or its worker died)."""

    @property
    def active(self) -> bool:
        """A worker is on it (started or running)."""
        return self in ACTIVE_JOB_STATES

    @property
    def ended(self) -> bool:
        """The job is over (done, failed or cancelled)."""
        return self in ENDED_JOB_STATES


ACTIVE_JOB_STATES: frozenset[JobState] = frozenset({JobState.STARTED, JobState.RUNNING})
ENDED_JOB_STATES: frozenset[JobState] = frozenset({JobState.DONE, JobState.FAILED, JobState.CANCELLED})
