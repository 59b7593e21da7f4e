"""Server-wide dashboard state: one :class:`AppState` shared by every browser tab, guarded by a lock.

The state holds *results* (stage and point results, trajectories, evaluations, as the store and the
workers deliver them) and the user's *choices* (preset, target, weights, ρ, selection); it computes
nothing. Everything that changes it goes through :class:`cop_app.app.controller.Studio`, which
takes :attr:`AppState.lock` and tells the drawing thread which parts to redraw.

Names of trajectories follow :mod:`cop_app.evaluation.plots`: the pipeline stages ``init``, ``pi``,
``theta``, ``e2log``, ``sis``, ``cop`` and user Pareto points ``point-<id>`` (the store's id).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field

import numpy as np

from cop_app.app.messages import Trajectory, next_serial
from cop_app.config import Preset
from cop_app.evaluation.plots import sort_kinds
from cop_app.planning.pipeline import COP_WEIGHTS, STAGES, PlanResult, StageResult
from cop_app.vocabulary import JobState

RHO_LOG10_RANGE = (-4.0, -2.0)
"""ρ slider range in log10 units: ρ ∈ [1e-4, 1e-2] (docs/DESIGN.md §6)."""

DEFAULT_SHOWN = ("init", "e2log", "sis", "cop")
"""Trajectories drawn and compared by default: the paper's four kinds (Sec. IV)."""


PARTS = ("problem", "status", "progress", "points", "selection", "scene", "plots", "weights", "error")
"""Parts of the page a change can concern (the drawing thread redraws only the panels of those)."""


def point_name(point_id: int) -> str:
    """Trajectory name of a stored user point."""
    return f"point-{int(point_id)}"


def simplex_rescale(weights, index: int, value: float) -> tuple[float, float, float]:
    """Set weight ``index`` to ``value`` and rescale the other two proportionally onto the simplex.

    Args:
        weights: (3,) current weights (w_Π, w_Θ, w_E2LOG), non-negative, summing to 1.
        index: which weight the user moved (0, 1, 2).
        value: its new value, clipped to [0, 1].

    Returns:
        (3,) weights summing to 1: ``w[index] = value`` and the others keep their ratio; if both
        others were zero they share the remainder equally.
    """
    w = np.clip(np.asarray(weights, dtype=float), 0.0, None)
    v = float(min(max(value, 0.0), 1.0))
    others = [i for i in range(3) if i != index]
    rest = float(w[others].sum())
    out = np.zeros(3)
    out[index] = v
    if rest <= 1e-12:
        out[others] = (1.0 - v) / 2.0
    else:
        out[others] = w[others] * (1.0 - v) / rest
    out = np.clip(out, 0.0, 1.0)
    out[others[-1]] = max(0.0, 1.0 - out[index] - out[others[0]])  # exact sum despite rounding
    return float(out[0]), float(out[1]), float(out[2])


def infeasible_reason(stage: StageResult) -> str:
    """Why a result is no candidate ("" if it is one): status infeasible (the violated envelope
    limits, from the optimiser's message) or another unusable status."""
    res = stage.result
    if res.status == "infeasible":
        return res.message or "infeasible: a flight-envelope limit is violated"
    if not res.ok:
        return f"{res.status}: {res.message}" if res.message else res.status
    return ""


@dataclass
class StageProgress:
    """Progress of one optimisation as relayed from its worker."""

    evaluations: int = 0
    cost: float = math.nan
    done: bool = False


@dataclass
class JobStatus:
    """What the job manager reported last for one job kind."""

    state: JobState = JobState.IDLE
    """What :mod:`cop_app.app.jobs` reported last (queued, started, done, failed, cancelled,
    superseded), or running once the worker said which item it works on (``message``)."""
    message: str = ""
    started_at: float = 0.0
    """``time.monotonic()`` when the job kind last started (the status shows the elapsed time)."""

    def __post_init__(self) -> None:
        self.state = JobState(self.state)


@dataclass
class AppState:
    """Everything the dashboard shows, for the problem currently loaded (one preset and target).

    Attributes are read and written under :attr:`lock` only.
    """

    preset_name: str
    preset: Preset
    """The preset as loaded (its own target)."""
    problem: Preset
    """The preset with the target in use fixed (``pipeline.problem_for``)."""
    problem_key: str
    target: np.ndarray
    """(4,) target x, y, z [m], yaw [rad]."""
    lock: threading.RLock = field(default_factory=threading.RLock, repr=False)

    plan: PlanResult | None = None
    """The whole plan once every stage is known (utopia, nadir, payoff)."""
    stages: dict[str, StageResult] = field(default_factory=dict)
    points: dict[str, StageResult] = field(default_factory=dict)
    """User points by name ``point-<id>``."""
    trajectories: dict[str, Trajectory] = field(default_factory=dict)
    """Nominal flight per trajectory name (set with :meth:`set_trajectory`)."""
    evaluations: dict[str, dict] = field(default_factory=dict)
    """``evaluation.summary`` payload per trajectory name (set with :meth:`set_evaluation`)."""
    evaluation_serials: dict[str, int] = field(default_factory=dict)
    """A number unique in this process per evaluation payload: the plots' redraw key."""

    selected: str | None = None
    selected_by_user: bool = False
    """Whether the user chose the selection (a running plan then leaves it alone)."""
    shown: set[str] = field(default_factory=lambda: set(DEFAULT_SHOWN))
    weights: tuple[float, float, float] = COP_WEIGHTS
    log10_rho: float = -4.0
    auto_compute: bool = True

    jobs: dict[str, JobStatus] = field(default_factory=dict)
    progress: dict[str, StageProgress] = field(default_factory=dict)
    """Per stage of the running plan, and ``"point"`` for the running point."""
    message: str = ""
    """Last informational message (one line)."""
    export_report: str = ""
    """Feasibility report of the last exported trajectory for the preset's vehicle (text table)."""
    error: str = ""
    """Last error (one line), shown until the next successful action."""
    target_error: str = ""
    """The error of the target fields as typed ("" when they are valid)."""
    compiling: bool = False
    """The running plan is building the preset's compiled C code first (a minute, once per preset)."""
    version: int = 0
    """Bumped on every change (tests and the measurement script wait on it)."""

    # ------------------------------------------------------------------ derived, read under the lock
    @property
    def rho(self) -> float:
        return float(10.0**self.log10_rho)

    def result_of(self, name: str) -> StageResult | None:
        """The stage or point result of a trajectory name."""
        return self.stages.get(name) or self.points.get(name)

    def names(self) -> list[str]:
        """Every known trajectory in display order (stages, then points by id)."""
        return sort_kinds([*[s for s in STAGES if s in self.stages], *self.points])

    def compared(self) -> list[str]:
        """Trajectories in the comparison (shown ones and the selection), in display order."""
        known = set(self.names())
        wanted = set(self.shown) | ({self.selected} if self.selected else set())
        return sort_kinds(sorted(wanted & known))

    def missing_trajectories(self) -> dict[str, np.ndarray]:
        """Decision vectors of known trajectories without a nominal flight yet."""
        return {n: self.result_of(n).z for n in self.names() if n not in self.trajectories}

    def missing_evaluations(self) -> dict[str, np.ndarray]:
        """Decision vectors of compared trajectories without an evaluation yet."""
        return {n: self.result_of(n).z for n in self.compared() if n not in self.evaluations}

    def set_trajectory(self, name: str, payload: dict | Trajectory) -> Trajectory:
        """Keep the nominal flight of ``name`` (a worker's or the store's payload dict, or typed)."""
        traj = payload if isinstance(payload, Trajectory) else Trajectory.from_payload(payload)
        self.trajectories[name] = traj
        return traj

    def set_evaluation(self, name: str, payload: dict) -> None:
        """Keep the ``evaluation.summary`` payload of ``name``, with a fresh serial."""
        self.evaluations[name] = payload
        self.evaluation_serials[name] = next_serial()

    def touch(self) -> None:
        self.version += 1
