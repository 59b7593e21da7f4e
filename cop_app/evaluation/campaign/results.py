"""Result objects of a campaign: one finished target, a failure, a progress snapshot, the whole run."""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cop_app.config import Preset
from cop_app.evaluation.campaign.targets import u_sis
from cop_app.evaluation.claims import Finding
from cop_app.planning import pipeline

log = logging.getLogger(__name__)


@dataclass
class CampaignEntry:
    """One finished target: its pipeline stages and the evaluations of their trajectories."""

    index: int
    """Position in the campaign's target list."""
    target: np.ndarray
    """(4,) x, y, z [m], yaw [rad]."""
    problem_key: str
    stages: dict[str, pipeline.StageResult]
    utopia: np.ndarray
    """(3,) F^O."""
    nadir: np.ndarray
    """(3,) F^N."""
    payoff: np.ndarray
    """(3, 3) row j = a_j^O (pi, theta, e2log), column i = F_i."""
    cop_accepted: bool
    """The posterior filter kept a_COP (U_SIS and F_E2LOG below INIT's by ``planning.filter_min_improvement``)."""
    rho_normalised: bool
    evaluations: dict[str, dict]
    """kind -> :func:`cop_app.evaluation.monte_carlo.summary` payload."""
    plan_wall_time_s: float
    eval_wall_time_s: float
    wall_time_s: float
    """s, the whole task (pipeline + evaluations), as measured where it ran."""
    plan_u_sis: dict[str, float] = field(default_factory=dict)
    """stage -> U_SIS of its F as :meth:`cop_app.planning.pipeline.PlanResult.u_sis` measured it."""
    source: str = "computed"
    """``"computed"`` in this run or ``"loaded"`` from the store."""
    stages_from_store: list[str] = field(default_factory=list)
    init_seed: int | None = None
    """Seed of the target's random initial way-points (its ``planning.seed``)."""
    distance: dict[str, dict] = field(default_factory=dict)
    """stage -> :func:`distance_from_init` of its point."""

    def u_sis(self, F) -> float:
        """U_SIS of objective values F with this target's utopia and nadir."""
        return u_sis(F, self.utopia, self.nadir, self.rho_normalised)

    @property
    def levels(self) -> list[float]:
        """Perturbation levels evaluated (ascending)."""
        ev: dict[str, Any] = next(iter(self.evaluations.values()), {"tracking": {}})
        return sorted(float(t["level"]) for t in ev["tracking"].values())

    def tracking_errors(self, kind: str, level: float) -> np.ndarray:
        """(M,) m positional mean integral error norms of ``kind`` at ``level`` (NaN: diverged)."""
        for t in self.evaluations[kind]["tracking"].values():
            if math.isclose(float(t["level"]), float(level), rel_tol=1e-9, abs_tol=1e-12):
                return np.asarray(t["errors"], float)
        raise KeyError(f"level {level:g} was not evaluated (levels: {self.levels})")

    def estimation_std(self, kind: str) -> np.ndarray:
        """(runs, 2) final relative std of (kf, km) (NaN rows: failed runs)."""
        return np.asarray(self.evaluations[kind]["estimation"]["relative_std"], float).reshape(-1, 2)

    def estimation_error(self, kind: str) -> np.ndarray:
        """(runs, 2) final signed relative error of (kf, km)."""
        return np.asarray(self.evaluations[kind]["estimation"]["relative_error"], float).reshape(-1, 2)


@dataclass(frozen=True)
class TargetFailure:
    """A target whose task raised; nothing of it was stored, a rerun computes it again."""

    index: int
    target: np.ndarray
    message: str


@dataclass(frozen=True)
class StageMessage:
    """A task's progress inside a pipeline stage (sent from the worker to the coordinator)."""

    index: int
    """The target's index."""
    stage: str
    evaluation: int
    """Objective evaluations so far; -1: the stage finished."""
    cost: float
    """The stage's current objective value."""

    def text(self) -> str:
        return f"{self.stage} done" if self.evaluation < 0 else f"{self.stage} {self.evaluation}"


@dataclass(frozen=True)
class PhaseMessage:
    """A task entered a phase outside the pipeline (``"evaluation"``)."""

    index: int
    phase: str

    def text(self) -> str:
        return self.phase


TaskMessage = StageMessage | PhaseMessage
"""What a task sends on its progress channel."""


@dataclass(frozen=True)
class CampaignProgress:
    """A snapshot for progress displays, sent after every event."""

    total: int
    done: int
    """Targets finished (loaded + computed)."""
    loaded: int
    computed: int
    failed: int
    running: Mapping[int, str]
    """Target index -> what its task is doing (``"sis 12"``: stage and evaluation)."""
    event: str
    """``"start"``, ``"loaded"``, ``"stage"``, ``"computed"``, ``"failed"`` or ``"finished"``."""
    index: int | None
    elapsed_s: float


@dataclass
class CampaignResult:
    """Everything a campaign produced (entries sorted by target index)."""

    preset: Preset
    targets: np.ndarray
    """(n, 4) all targets of the campaign."""
    seed: int
    workers: int
    scheduler: str | None
    entries: list[CampaignEntry]
    failures: list[TargetFailure]
    findings: list[Finding]
    wall_time_s: float
    """s, this invocation (coordinator clock)."""
    paths: dict[str, Path]
    status: str
    """``"complete"``, ``"partial"`` (some targets failed) or ``"failed"`` (none finished)."""
    per_target_init: bool = True
    """Each target planned from its own random initial way-points (:func:`init_seed`)."""

    @property
    def computed(self) -> list[int]:
        return [e.index for e in self.entries if e.source == "computed"]

    @property
    def loaded(self) -> list[int]:
        return [e.index for e in self.entries if e.source == "loaded"]

    @property
    def compute_time_s(self) -> float:
        """s, sum of the task times of all finished targets (loaded ones as they were measured)."""
        return float(sum(e.wall_time_s for e in self.entries))


BLOB_FIELDS = (
    "target",
    "utopia",
    "nadir",
    "payoff",
    "cop_accepted",
    "u_sis",
    "evaluations",
    "evaluation_key",
    "init_seed",
    "distance",
    "plan_wall_time_s",
    "eval_wall_time_s",
    "wall_time_s",
)


def entry_from_payload(
    index: int, payload: Mapping, stages: Mapping[str, dict], normalised: bool, source: str
) -> CampaignEntry:
    return CampaignEntry(
        index=index,
        target=np.asarray(payload["target"], float),
        problem_key=str(payload["problem_key"]),
        stages={n: pipeline.StageResult.from_payload(p) for n, p in stages.items()},
        utopia=np.asarray(payload["utopia"], float),
        nadir=np.asarray(payload["nadir"], float),
        payoff=np.asarray(payload["payoff"], float),
        cop_accepted=bool(payload["cop_accepted"]),
        rho_normalised=normalised,
        evaluations=dict(payload["evaluations"]),
        plan_wall_time_s=float(payload["plan_wall_time_s"]),
        eval_wall_time_s=float(payload["eval_wall_time_s"]),
        wall_time_s=float(payload["wall_time_s"]),
        plan_u_sis={k: float(v) for k, v in payload.get("u_sis", {}).items()},
        source=source,
        stages_from_store=list(payload.get("from_store", [])),
        init_seed=None if payload.get("init_seed") is None else int(payload["init_seed"]),
        distance=dict(payload.get("distance", {})),
    )
