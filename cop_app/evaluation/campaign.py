r"""The paper's evaluation campaign (paper Sec. IV; docs/DESIGN.md §8): many targets, four trajectory kinds.

For each of ``targets`` seeded targets :math:`P_T = (U(2,5), U(2,5), U(-0.5,1))` m, yaw 0 (the box is
``trajectory.target_low/high`` of the preset), the whole COP pipeline runs (:func:`cop_app.planning.pipeline.plan`:
INIT, the single objectives Π, Θ, E2LOG, then SIS and COP), and every stage's trajectory is evaluated
(:func:`cop_app.evaluation.monte_carlo.summary`): ``evaluation.flights`` perturbed closed-loop flights per level in
``evaluation.levels`` (positional mean integral error norm :math:`\frac1T\int_0^T\|r-r_d\|\,dt`), and
``estimation.runs`` EKF runs (final relative standard deviation of kf, km). The paper's four kinds are
INIT, SIS, E2LOG and COP; the Π- and Θ-optimal trajectories are evaluated as well (cheap) and reported
in the tables, never in the findings.

**Work split.** One target is one task: :func:`compute_target` (top level, picklable) takes the preset
as a dict and the target, runs the pipeline without a store and the evaluations, and returns a plain
payload. Tasks run on a local ``ProcessPoolExecutor`` (``spawn``) or, with ``scheduler="tcp://HOST:PORT"``,
on a Dask cluster (``distributed.Client(scheduler).get_executor()``); ``workers=0`` runs them in the
calling process. Only the coordinating process writes the :class:`~cop_app.io.store.ResultStore`: per target,
in one transaction, every stage under the target's problem key (``pipeline.problem_for(preset,
target).problem_key()``, the key the interactive app uses too) and the blob :data:`EVAL_BLOB` with the
evaluations.

**Resume.** A target whose :data:`EVAL_BLOB` is in the store, written with the same evaluation settings
(:func:`evaluation_key`), is loaded, not recomputed; a target killed mid-way left nothing and is computed
again. Stages already in the store (e.g. planned in the app) are handed to the task and not re-optimised.

**Statistics** (see :mod:`cop_app.evaluation.report`) pool all flights (runs) of all targets per kind, as the
paper's box plots do. Diverged flights and failed EKF runs are NaN, counted and left out of the medians.

Outputs in ``out_dir``: ``report.html``, ``results.json`` (setup, findings, per-target numbers),
``tracking.csv`` (target, kind, level, flight, error_m), ``estimation.csv`` (target, kind, run,
rel_std_kf, rel_std_km, rel_err_kf, rel_err_km, status), each with a ``cop_accepted`` column (``yes``/``no``
on COP rows).

**Initial trajectories.** Each target draws its own random initial way-points: target i plans with
``planning.seed = init_seed(seed, i)`` (:func:`init_seed`, from the campaign seed and the index), as the
paper's campaign used different initial trajectories; the seed is part of the target's problem (and
its store key) and recorded in the results. ``per_target_init=False`` uses the preset's
``planning.seed`` for every target instead (then a campaign target shares its stored results with the
same target planned in the app).

**COP kinds.** Statistics of COP use the targets whose a_COP the posterior filter accepted; the rejected
a_COP are evaluated too and reported beside them as ``cop_rejected`` ("COP (rejected)"), with their
count, never in COP's numbers (:mod:`cop_app.evaluation.report`). Per target the results give how far each stage's
point is from a_INIT (:func:`distance_from_init`).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import logging
import math
import multiprocessing
import os
import queue as queue_module
import sys
import threading
import time
from collections.abc import Callable, Mapping
from concurrent.futures import Executor, Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np

from cop_app import vocabulary
from cop_app.config import MODEL_VERSION, Preset, PresetError, check_target, load_preset, preset_from_dict
from cop_app.evaluation import monte_carlo as evaluation
from cop_app.io.store import ResultStore, StoreError
from cop_app.planning import pipeline
from cop_app.planning import tchebycheff as tch

if TYPE_CHECKING:
    from cop_app.evaluation.report import Finding

__all__ = [
    "CAMPAIGN_KINDS",
    "EVAL_BLOB",
    "EVALUATED_KINDS",
    "CampaignEntry",
    "CampaignError",
    "CampaignProgress",
    "CampaignResult",
    "ProgressLine",
    "TargetFailure",
    "campaign_targets",
    "compute_target",
    "distance_from_init",
    "init_seed",
    "evaluation_key",
    "main",
    "run_campaign",
    "run_campaign_cli",
    "target_problems",
]

log = logging.getLogger(__name__)

CAMPAIGN_KINDS: tuple[str, ...] = tuple(vocabulary.PAPER_KINDS)
"""The paper's four trajectory kinds (Sec. IV-A), in display order."""

EVALUATED_KINDS: tuple[str, ...] = tuple(vocabulary.STAGES)
"""Every stage whose trajectory is evaluated (Π- and Θ-optimal for completeness)."""

EVAL_BLOB = "campaign-eval"
"""Name of the store blob holding one target's evaluations."""

CAMPAIGN_VERSION = 2
"""Bumped when the content of :data:`EVAL_BLOB` changes; part of :func:`evaluation_key`."""

U_SIS_RHO = 1e-4
"""ρ of U_SIS as the posterior filter measures it (:meth:`cop_app.planning.pipeline.PlanResult.u_sis`)."""

DASK_CONNECT_TIMEOUT_S = 30.0
"""How long to wait for a Dask scheduler before :class:`CampaignError`."""

PROGRESS_INTERVAL_S = 0.25
"""Shortest interval between two progress messages of one task (stage ends are always sent)."""


class CampaignError(ValueError):
    """The campaign cannot run as asked (bad arguments, Dask missing or unreachable)."""


# --------------------------------------------------------------------------------------------------
# targets and keys
# --------------------------------------------------------------------------------------------------
def campaign_targets(preset: Preset, n: int, seed: int) -> np.ndarray:
    """(n, 4) seeded targets: x, y, z [m] uniform in ``trajectory.target_low/high``, yaw 0 rad.

    The paper's campaign: 20 targets ``(U(2,5), U(2,5), U(-0.5,1))`` m. Row i depends only on
    ``seed`` and i (``numpy.random.default_rng(seed).uniform(low, high, (n, 3))``), so the first
    targets of a larger campaign are those of a smaller one with the same seed.

    Raises:
        PresetError: ``n < 1``, or a target outside the admissible box (the message names the
            ``trajectory.target_low/high`` keys).
    """
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise PresetError(f"campaign targets: expected a positive integer, got {n!r}")
    t = preset.trajectory
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(t.target_low, t.target_high, size=(int(n), 3))
    targets = np.column_stack([xyz, np.zeros(int(n))])
    lo, hi = np.asarray(t.box_position_low[:3]), np.asarray(t.box_position_high[:3])
    if np.any(np.asarray(t.target_low) < lo) or np.any(np.asarray(t.target_high) > hi):
        # only an error if a drawn target actually leaves the box
        for i, tgt in enumerate(targets):
            try:
                check_target(preset, tgt, name=f"campaign target {i}")
            except PresetError as exc:
                raise PresetError(
                    f"{exc}; trajectory.target_low = {list(t.target_low)} and trajectory.target_high = "
                    f"{list(t.target_high)} must lie within the admissible box trajectory.box_position_low/high"
                ) from None
    return targets


def init_seed(seed: int, index: int) -> int:
    """Seed of target ``index``'s random initial way-points in a campaign with target seed ``seed``:
    ``numpy.random.SeedSequence([seed, index])``'s first 32-bit word, masked to [0, 2^31 − 1]."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0] & 0x7FFFFFFF)


def target_problems(preset: Preset, targets: np.ndarray, seed: int, per_target_init: bool = True) -> list[Preset]:
    """The problem of each campaign target: the preset with the target fixed and, with
    ``per_target_init``, ``planning.seed = init_seed(seed, i)``."""
    out = []
    for i, tgt in enumerate(np.asarray(targets, float)):
        p = preset.with_changes(planning={"seed": init_seed(seed, i)}) if per_target_init else preset
        out.append(pipeline.problem_for(p, tgt))
    return out


def distance_from_init(flight, stages: Mapping[str, pipeline.StageResult]) -> dict[str, dict]:
    """Per stage: how far its point is from a_INIT and where in its run it was found.

    ``scaled``: ‖x − x_INIT‖₂ in the optimiser's variables scaled to [0, 1] over the admissible box
    (:func:`cop_app.planning.optimize.decision_bounds`; the box diagonal is √n); ``rms``: the same divided by
    √n; ``iterate``: 1-based index of the evaluation in the stage's history that holds the point;
    ``evaluations``: the history's length.
    """
    from cop_app.planning.optimize import decision_bounds

    if "init" not in stages:
        return {}
    lo, hi = decision_bounds(flight)
    x0 = (np.asarray(stages["init"].z, float) - lo) / (hi - lo)
    out = {}
    for name, st in stages.items():
        x = (np.asarray(st.z, float) - lo) / (hi - lo)
        d = float(np.linalg.norm(x - x0))
        hz = np.asarray(st.result.history.get("z", np.zeros((0, x.size))), float).reshape(-1, x.size)
        k = int(np.argmin(np.linalg.norm(hz - st.z, axis=1))) + 1 if len(hz) else 0
        out[name] = {"scaled": d, "rms": d / math.sqrt(x.size), "iterate": k, "evaluations": len(hz)}
    return out


def evaluation_key(preset: Preset) -> str:
    """Hash of everything that changes the evaluations but not the planning (``evaluation``,
    ``estimation``, the evaluated kinds, the model and campaign versions)."""
    d = preset.to_dict()
    blob = json.dumps(
        [MODEL_VERSION, CAMPAIGN_VERSION, list(EVALUATED_KINDS), d["evaluation"], d["estimation"]],
        sort_keys=True,
        default=float,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def u_sis(F, utopia, nadir, normalised: bool) -> float:
    """U_SIS of objective values F (3,): w = (1/2, 1/2, 0), ρ = :data:`U_SIS_RHO` (the filter's measure)."""
    return tch.tchebycheff(F, utopia, nadir, pipeline.SIS_WEIGHTS, U_SIS_RHO, normalised)


# --------------------------------------------------------------------------------------------------
# result objects
# --------------------------------------------------------------------------------------------------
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
        ev = next(iter(self.evaluations.values()), {"tracking": {}})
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


# --------------------------------------------------------------------------------------------------
# the task of one target (runs in a worker)
# --------------------------------------------------------------------------------------------------
_WORKER_CHANNEL = None
"""Progress queue of a local pool worker, set by :func:`_init_worker`."""


def _init_worker(channel) -> None:
    global _WORKER_CHANNEL
    from cop_app.lifetime import die_with_parent

    die_with_parent()  # no worker outlives a killed campaign
    _WORKER_CHANNEL = channel


class _KnownStages:
    """The three store methods :func:`pipeline.plan` uses, answering stages handed to the task."""

    def __init__(self, stages: Mapping[str, dict]):
        self.stages = dict(stages)

    def put_problem(self, key, preset) -> None:
        pass

    def get_stage(self, key, name):
        return self.stages.get(name)

    def put_stage(self, key, name, payload) -> None:
        self.stages[name] = payload


def compute_target(
    preset_dict: dict,
    target,
    index: int = 0,
    known_stages: Mapping[str, dict] | None = None,
    channel=None,
) -> dict:
    """Plan and evaluate one target; top level and picklable, for any executor's worker.

    Args:
        preset_dict: ``Preset.to_dict()`` of the campaign preset.
        target: (4,) x, y, z [m], yaw [rad].
        index: the target's index (only echoed in progress messages).
        known_stages: stage payloads already stored for this problem; they are not re-optimised.
        channel: an object with ``put(message)`` for progress messages
            ``("stage", index, stage, evaluation, cost)`` / ``("phase", index, text)``; default: the
            local pool's queue, if any.

    Returns:
        A plain payload (dicts, lists, floats, arrays): ``problem_key``, ``problem`` (preset dict),
        ``target``, ``stages`` (stage payloads), ``from_store``, ``utopia``, ``nadir``, ``payoff``,
        ``cop_accepted``, ``u_sis`` (per stage), ``evaluations`` (kind -> summary payload),
        ``evaluation_key`` and the wall times ``plan_wall_time_s``, ``eval_wall_time_s``,
        ``wall_time_s``.
    """
    t0 = time.perf_counter()
    channel = channel if channel is not None else _WORKER_CHANNEL
    preset = preset_from_dict(preset_dict)
    last = [0.0]

    def send(message) -> None:
        if channel is None:
            return
        try:
            channel.put(message)
        except Exception as exc:  # progress must never break the computation
            log.debug("progress message lost: %s", exc)

    def progress(stage: str, evaluation_no: int, cost: float) -> None:
        now = time.monotonic()
        if evaluation_no < 0 or now - last[0] >= PROGRESS_INTERVAL_S:
            last[0] = now
            send(("stage", int(index), stage, int(evaluation_no), float(cost)))

    store = _KnownStages(known_stages) if known_stages else None
    plan = pipeline.plan(preset, target=target, store=store, progress=progress)
    t_plan = time.perf_counter() - t0
    send(("phase", int(index), "evaluation"))
    t1 = time.perf_counter()
    evaluations = {}
    for kind in EVALUATED_KINDS:
        stage = plan.stages.get(kind)
        if stage is None or not np.all(np.isfinite(stage.z)):
            continue
        evaluations[kind] = evaluation.summary(plan.preset, stage.z, plan.target)
    t_eval = time.perf_counter() - t1
    from cop_app.core.flight import get_flight

    distance = distance_from_init(get_flight(plan.preset), plan.stages)
    return {
        "problem_key": plan.problem_key,
        "problem": plan.preset.to_dict(),
        "target": np.asarray(plan.target, float),
        "stages": {name: st.to_payload() for name, st in plan.stages.items()},
        "from_store": list(plan.from_store),
        "utopia": np.asarray(plan.utopia, float),
        "nadir": np.asarray(plan.nadir, float),
        "payoff": np.asarray(plan.payoff, float),
        "cop_accepted": bool(plan.cop_accepted),
        "u_sis": {name: float(plan.u_sis(st.F)) for name, st in plan.stages.items()},
        "evaluations": evaluations,
        "evaluation_key": evaluation_key(preset),
        "init_seed": int(plan.preset.planning.seed),
        "distance": distance,
        "plan_wall_time_s": float(t_plan),
        "eval_wall_time_s": float(t_eval),
        "wall_time_s": float(time.perf_counter() - t0),
    }


_BLOB_FIELDS = (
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


def _entry(index: int, payload: Mapping, stages: Mapping[str, dict], normalised: bool, source: str) -> CampaignEntry:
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


# --------------------------------------------------------------------------------------------------
# progress
# --------------------------------------------------------------------------------------------------
class _Tracker:
    """Coordinator-side progress state; every change calls the user's callback (serialised)."""

    def __init__(self, total: int, callback: Callable[[CampaignProgress], None] | None):
        self.total, self.callback = total, callback
        self.loaded = self.computed = self.failed = 0
        self.running: dict[int, str] = {}
        self.t0 = time.perf_counter()
        self.lock = threading.Lock()

    def emit(self, event: str, index: int | None = None) -> None:
        if self.callback is None:
            return
        snap = CampaignProgress(
            total=self.total,
            done=self.loaded + self.computed,
            loaded=self.loaded,
            computed=self.computed,
            failed=self.failed,
            running=dict(sorted(self.running.items())),
            event=event,
            index=index,
            elapsed_s=time.perf_counter() - self.t0,
        )
        try:
            self.callback(snap)
        except Exception:  # a broken display must not stop the campaign
            log.exception("campaign progress callback failed")

    def update(self, event: str, index: int | None = None, running: str | None = None) -> None:
        with self.lock:
            if event == "loaded":
                self.loaded += 1
            elif event == "computed":
                self.computed += 1
            elif event == "failed":
                self.failed += 1
            if index is not None:
                if running is None:
                    self.running.pop(index, None)
                else:
                    self.running[index] = running
            self.emit(event, index)

    def message(self, msg) -> None:
        """A task's message ``("stage", i, stage, evaluation, cost)`` or ``("phase", i, text)``."""
        if msg[0] == "stage":
            _, i, stage, n, _cost = msg
            text = f"{stage} done" if n < 0 else f"{stage} {n}"
        else:
            _, i, text = msg
        with self.lock:
            if i in self.running:  # a late message of a finished task is dropped
                self.running[i] = text
                self.emit("stage", i)


class _DirectChannel:
    """In-process channel (``workers=0``): messages go straight to the tracker."""

    def __init__(self, tracker: _Tracker):
        self.tracker = tracker

    def put(self, msg) -> None:
        self.tracker.message(msg)


class _Drain:
    """A thread moving messages from the tasks' queue to the tracker.

    ``source`` is a ``multiprocessing`` queue (blocking ``get`` with a timeout) or, with ``batch``, a
    ``distributed.Queue`` polled with ``get(batch=True)`` (a timed-out ``get`` there logs an error on
    the scheduler every time).
    """

    def __init__(self, source, tracker: _Tracker, batch: bool = False):
        self.source, self.tracker, self.batch = source, tracker, batch
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="campaign-progress", daemon=True)
        self.thread.start()

    def _fetch(self) -> list:
        if self.batch:
            messages = list(self.source.get(batch=True))
            if not messages:
                self.stop.wait(0.2)
            return messages
        try:
            return [self.source.get(timeout=0.2)]
        except queue_module.Empty:
            return []

    def _run(self) -> None:
        while not self.stop.is_set():
            try:
                messages = self._fetch()
            except Exception:  # a queue closed at shutdown, a lost scheduler connection
                if self.stop.wait(0.5):
                    return
                continue
            for msg in messages:
                try:
                    self.tracker.message(msg)
                except Exception:
                    log.exception("bad progress message %r", msg)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=2.0)


class ProgressLine:
    """A one-line text progress display (``\\r``-updated on a terminal, one line per target otherwise).

    ``[campaign] 3/20 targets (1 loaded, 0 failed) 00:42 | #3 sis 12 | #4 evaluation``
    """

    def __init__(self, stream: IO[str] | None = None, min_interval_s: float = 0.1):
        self.stream = stream if stream is not None else sys.stderr
        self.min_interval_s = min_interval_s
        self.interactive = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last = 0.0
        self._width = 0
        self._previous = ""

    @staticmethod
    def format(p: CampaignProgress) -> str:
        m, s = divmod(int(p.elapsed_s), 60)
        head = f"[campaign] {p.done}/{p.total} targets ({p.loaded} loaded, {p.failed} failed) {m:02d}:{s:02d}"
        active = [f"#{i} {what}" for i, what in p.running.items() if what != "queued"]
        queued = sum(what == "queued" for what in p.running.values())
        return " | ".join([head, *active, *([f"{queued} queued"] if queued else [])])

    def __call__(self, p: CampaignProgress) -> None:
        line = self.format(p)
        if not self.interactive:  # a log file: one line per finished target, no repeats
            if p.event in ("start", "loaded", "computed", "failed", "finished") and line != self._previous:
                self._previous = line
                self.stream.write(line + "\n")
                self.stream.flush()
            return
        now = time.monotonic()
        if p.event == "stage" and now - self._last < self.min_interval_s:
            return
        self._last = now
        pad = max(self._width - len(line), 0)
        self._width = len(line)
        self.stream.write("\r" + line + " " * pad + ("\n" if p.event == "finished" else ""))
        self.stream.flush()


# --------------------------------------------------------------------------------------------------
# the campaign
# --------------------------------------------------------------------------------------------------
def _dask_executor(scheduler: str):
    try:
        import distributed
    except ImportError:
        raise CampaignError(
            f"scheduler {scheduler!r}: Dask is not installed; install it with pip install 'cop-app[dask]'"
        ) from None
    try:
        client = distributed.Client(scheduler, timeout=DASK_CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError) as exc:
        raise CampaignError(f"scheduler {scheduler!r}: cannot connect to the Dask scheduler ({exc})") from None
    name = f"cop-campaign-{os.getpid()}-{time.time_ns()}"
    return client, client.get_executor(pure=False), distributed.Queue(name, client=client), _DaskChannel(name)


class _DaskChannel:
    """The tasks' end of a named ``distributed.Queue``: pickled as its name, opened inside the worker
    (a queue object itself does not survive the scheduler's deserialisation of the task)."""

    def __init__(self, name: str):
        self.name = name
        self._queue = None

    def __getstate__(self) -> dict:
        return {"name": self.name}

    def __setstate__(self, state: dict) -> None:
        self.name, self._queue = state["name"], None

    def put(self, message) -> None:
        if self._queue is None:
            import distributed

            self._queue = distributed.Queue(self.name)
        self._queue.put(message)


def _load_finished(store: ResultStore, key: str, ev_key: str) -> tuple[dict | None, dict[str, dict]]:
    """(blob if finished with these evaluation settings, stored stages) of one problem."""
    stages = {}
    for name in pipeline.STAGES:
        payload = store.get_stage(key, name)
        if payload is not None:
            stages[name] = payload
    blob = store.get_blob(key, EVAL_BLOB)
    if blob is None or blob.get("evaluation_key") != ev_key or set(stages) != set(pipeline.STAGES):
        return None, stages
    return blob, stages


def _store_target(store: ResultStore, payload: Mapping) -> None:
    """Stages and the evaluation blob of one target, in one transaction (all or nothing)."""
    key = payload["problem_key"]
    with store.transaction():
        store.put_problem(key, payload["problem"])
        for name, stage in payload["stages"].items():
            store.put_stage(key, name, stage)
        store.put_blob(key, EVAL_BLOB, {k: payload[k] for k in _BLOB_FIELDS})


def run_campaign(
    preset: Preset,
    *,
    targets: int = 20,
    seed: int = 0,
    workers: int = 2,
    scheduler: str | None = None,
    out_dir: Path,
    store: ResultStore | None = None,
    progress: Callable[[CampaignProgress], None] | None = None,
    per_target_init: bool = True,
) -> CampaignResult:
    """Run (or resume) the campaign and write the report, the JSON results and the CSV tables.

    Args:
        preset: the campaign's preset (its target is replaced by each campaign target).
        targets: number of seeded targets (:func:`campaign_targets`; paper: 20).
        seed: seed of the targets.
        workers: local worker processes (``spawn``); 0 runs every target in this process. Ignored
            with ``scheduler`` (the cluster decides).
        scheduler: ``"tcp://HOST:PORT"`` of a Dask scheduler, or None for local processes.
        out_dir: folder for ``report.html``, ``results.json``, ``tracking.csv``, ``estimation.csv``
            (created).
        store: where finished targets are kept (and found again on a rerun); None: a private store
            ``out_dir/store.sqlite``.
        progress: called with a :class:`CampaignProgress` after every event (e.g. :class:`ProgressLine`).
        per_target_init: each target its own initial way-points (``planning.seed = init_seed(seed, i)``,
            default); False: the preset's ``planning.seed`` for all.

    Returns:
        A :class:`CampaignResult`; a target whose task raised is a :class:`TargetFailure` in it
        (status ``"partial"``), not an exception.

    Raises:
        PresetError: bad ``targets`` or targets outside the admissible box.
        CampaignError: bad ``workers``; Dask missing or its scheduler unreachable.
    """
    from cop_app.evaluation import report  # report reads campaign results; imported here to keep one direction

    t0 = time.perf_counter()
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise CampaignError(f"campaign workers: expected an integer >= 0, got {workers!r}")
    all_targets = campaign_targets(preset, targets, seed)
    problems = target_problems(preset, all_targets, seed, per_target_init)
    keys = [p.problem_key() for p in problems]
    ev_key = evaluation_key(preset)
    normalised = preset.planning.rho_normalised
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    own_store = store is None
    if own_store:
        store = ResultStore(out_dir / "store.sqlite")
    tracker = _Tracker(len(all_targets), progress)
    tracker.update("start")

    entries: dict[int, CampaignEntry] = {}
    failures: list[TargetFailure] = []
    todo: list[tuple[int, dict[str, dict]]] = []
    try:
        for i, key in enumerate(keys):
            blob, stages = _load_finished(store, key, ev_key)
            if blob is not None:
                entries[i] = _entry(i, {**blob, "problem_key": key}, stages, normalised, "loaded")
                tracker.update("loaded", i)
            else:
                todo.append((i, stages))
        if todo:
            _compute(
                preset, problems, all_targets, todo, workers, scheduler, store, tracker, entries, failures, normalised
            )
    finally:
        if own_store:
            store.close()

    ordered = [entries[i] for i in sorted(entries)]
    findings = report.findings(ordered)
    status = "complete" if not failures else ("partial" if ordered else "failed")
    paths = {
        "report": out_dir / "report.html",
        "results": out_dir / "results.json",
        "tracking": out_dir / "tracking.csv",
        "estimation": out_dir / "estimation.csv",
        "store": Path(store.path),
    }
    result = CampaignResult(
        preset=preset,
        targets=all_targets,
        seed=int(seed),
        workers=int(workers),
        scheduler=scheduler,
        per_target_init=bool(per_target_init),
        entries=ordered,
        failures=sorted(failures, key=lambda f: f.index),
        findings=findings,
        wall_time_s=0.0,
        paths=paths,
        status=status,
    )
    _write_csv(
        paths["tracking"], ["target", "kind", "level", "flight", "error_m", "cop_accepted"], _tracking_rows(ordered)
    )
    _write_csv(
        paths["estimation"],
        ["target", "kind", "run", "rel_std_kf", "rel_std_km", "rel_err_kf", "rel_err_km", "status", "cop_accepted"],
        _estimation_rows(ordered),
    )
    result.wall_time_s = time.perf_counter() - t0
    _write_text(paths["results"], json.dumps(_jsonable(results_payload(result)), indent=1, allow_nan=False))
    _write_text(paths["report"], report.build_report(result))
    result.wall_time_s = time.perf_counter() - t0
    tracker.update("finished")
    return result


def _compute(
    preset, problems, all_targets, todo, workers, scheduler, store, tracker, entries, failures, normalised
) -> None:
    """Run the unfinished targets on the chosen executor; store and collect each as it finishes."""
    pds = [p.to_dict() for p in problems]  # per target: its own planning.seed (and target)
    client = None
    executor: Executor | None = None
    channel = drain = None
    if scheduler is not None:
        client, executor, coordinator_queue, channel = _dask_executor(scheduler)
        drain = _Drain(coordinator_queue, tracker, batch=True)
    elif workers == 0:
        channel = _DirectChannel(tracker)
    else:
        from cop_app.core.flight import get_flight

        get_flight(preset)  # build the compiled libraries once here, not in every worker at once
        ctx = multiprocessing.get_context("spawn")
        local_queue = ctx.Queue()
        executor = ProcessPoolExecutor(
            max_workers=workers, mp_context=ctx, initializer=_init_worker, initargs=(local_queue,)
        )
        drain = _Drain(local_queue, tracker)

    def finish(i: int, payload: dict) -> None:
        _store_target(store, payload)
        entries[i] = _entry(i, payload, payload["stages"], normalised, "computed")
        tracker.update("computed", i)

    def fail(i: int, exc: BaseException) -> None:
        log.error("campaign target %d %s failed: %s: %s", i, all_targets[i].tolist(), type(exc).__name__, exc)
        failures.append(TargetFailure(i, all_targets[i], f"{type(exc).__name__}: {exc}"))
        tracker.update("failed", i)

    try:
        if executor is None:
            for i, known in todo:
                tracker.update("stage", i, running="started")
                try:
                    payload = compute_target(pds[i], all_targets[i].tolist(), i, known, channel)
                except Exception as exc:
                    fail(i, exc)
                    continue
                finish(i, payload)
            return
        futures: dict[Future, int] = {}
        for i, known in todo:
            futures[executor.submit(compute_target, pds[i], all_targets[i].tolist(), i, known, channel)] = i
            tracker.update("stage", i, running="queued")
        for fut in as_completed(futures):
            i = futures[fut]
            try:
                payload = fut.result()
            except Exception as exc:
                fail(i, exc)
                continue
            finish(i, payload)
    finally:
        if isinstance(executor, ProcessPoolExecutor):
            executor.shutdown(wait=True, cancel_futures=True)
        elif executor is not None:
            executor.shutdown(wait=False)  # Dask: cancels what is still pending
        if drain is not None:
            drain.close()
        if client is not None:
            client.close()


# --------------------------------------------------------------------------------------------------
# outputs
# --------------------------------------------------------------------------------------------------
def _nanmedian(x) -> float:
    x = np.asarray(x, float).ravel()
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else math.nan


def results_payload(result: CampaignResult) -> dict:
    """The content of ``results.json``: setup, findings and the per-target numbers."""
    from cop_app.evaluation import report

    entries = []
    for e in result.entries:
        entries.append(
            {
                "index": e.index,
                "target": e.target.tolist(),
                "problem_key": e.problem_key,
                "source": e.source,
                "stages_from_store": e.stages_from_store,
                "statuses": {n: st.result.status for n, st in e.stages.items()},
                "evaluations": {n: int(st.result.evaluations) for n, st in e.stages.items()},
                "F": {n: np.asarray(st.F, float).tolist() for n, st in e.stages.items()},
                "U_SIS": {n: e.u_sis(st.F) for n, st in e.stages.items()},
                "utopia": e.utopia.tolist(),
                "nadir": e.nadir.tolist(),
                "payoff": e.payoff.tolist(),
                "cop_accepted": e.cop_accepted,
                "init_seed": e.init_seed,
                "distance_from_init": e.distance,
                "stage_messages": {n: st.result.message for n, st in e.stages.items()},
                "tracking_median_m": {
                    k: {f"{lv:g}": _nanmedian(e.tracking_errors(k, lv)) for lv in e.levels} for k in e.evaluations
                },
                "tracking_diverged": {
                    k: {f"{lv:g}": int(np.sum(~np.isfinite(e.tracking_errors(k, lv)))) for lv in e.levels}
                    for k in e.evaluations
                },
                "estimation_median_rel_std": {
                    k: [_nanmedian(e.estimation_std(k)[:, j]) for j in range(2)] for k in e.evaluations
                },
                "estimation_median_abs_rel_err": {
                    k: [_nanmedian(np.abs(e.estimation_error(k)[:, j])) for j in range(2)] for k in e.evaluations
                },
                "estimation_status": {k: e.evaluations[k]["estimation"]["status"] for k in e.evaluations},
                "wall_time_s": {"plan": e.plan_wall_time_s, "evaluation": e.eval_wall_time_s, "total": e.wall_time_s},
            }
        )
    return {
        "preset": result.preset.name,
        "preset_dict": result.preset.to_dict(),
        "targets": len(result.targets),
        "seed": result.seed,
        "workers": result.workers,
        "scheduler": result.scheduler,
        "per_target_init": result.per_target_init,
        "cop_mode": result.preset.planning.cop_mode,
        "optimizer": result.preset.planning.optimizer,
        "status": result.status,
        "wall_time_s": result.wall_time_s,
        "compute_time_s": result.compute_time_s,
        "computed": result.computed,
        "loaded": result.loaded,
        "failures": [{"index": f.index, "target": f.target.tolist(), "message": f.message} for f in result.failures],
        "findings": [f.to_dict() for f in result.findings],
        "statistics": report.statistics(result.entries),
        "per_target": report.per_target_rows(result.entries),
        "entries": entries,
    }


def _accepted_cell(e: CampaignEntry, kind: str) -> str:
    return ("yes" if e.cop_accepted else "no") if kind == "cop" else ""


def _tracking_rows(entries):
    for e in entries:
        for kind in e.evaluations:
            for lv in e.levels:
                for j, err in enumerate(e.tracking_errors(kind, lv)):
                    yield [e.index, kind, f"{lv:g}", j, repr(float(err)), _accepted_cell(e, kind)]


def _estimation_rows(entries):
    for e in entries:
        for kind in e.evaluations:
            std, err = e.estimation_std(kind), e.estimation_error(kind)
            status = np.asarray(e.evaluations[kind]["estimation"]["run_status"]).astype(str)
            for j in range(std.shape[0]):
                yield [
                    e.index,
                    kind,
                    j,
                    *(repr(float(v)) for v in (*std[j], *err[j])),
                    status[j],
                    _accepted_cell(e, kind),
                ]


def _jsonable(x: Any) -> Any:
    """Plain JSON values; non-finite floats become null."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return _jsonable(x.item())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, Path):
        return str(x)
    return x


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _write_csv(path: Path, header: list[str], rows) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    os.replace(tmp, path)


# --------------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------------
def run_campaign_cli(
    preset: Preset | str,
    targets: int = 20,
    workers: int = 2,
    scheduler: str | None = None,
    out: Path | str = Path("campaign-out"),
    store: ResultStore | None = None,
    seed: int = 0,
    *,
    optimizer: str | None = None,
    cop_mode: str | None = None,
    per_target_init: bool = True,
) -> int:
    """``cop-app campaign``: run with a progress line on stderr, print the findings; exit status.

    ``optimizer`` (``gradient``/``cobyla``) and ``cop_mode`` (``paper``/``constrained``) override the
    preset's ``planning.optimizer`` and ``planning.cop_mode``. Returns 0 when every target finished, 1
    when some failed (their errors are printed).
    """
    if isinstance(preset, str):
        preset = load_preset(preset)
    changes = {k: v for k, v in (("optimizer", optimizer), ("cop_mode", cop_mode)) if v is not None}
    if changes:
        preset = preset.with_changes(planning=changes)
    result = run_campaign(
        preset,
        targets=targets,
        seed=seed,
        workers=workers,
        scheduler=scheduler,
        out_dir=Path(out),
        store=store,
        progress=ProgressLine(sys.stderr),
        per_target_init=per_target_init,
    )
    p = preset.planning
    lines = [
        f"campaign {preset.name} ({p.optimizer}, COP mode {p.cop_mode}): {len(result.entries)}/{len(result.targets)} "
        f"targets ({len(result.loaded)} loaded, {len(result.computed)} computed, {len(result.failures)} failed) "
        f"in {result.wall_time_s:.1f} s",
    ]
    for f in result.findings:
        lines.append(f"  {f.id} {f.verdict.upper()}: {f.statement}")
    for fl in result.failures:
        lines.append(f"  target {fl.index} failed: {fl.message}")
    lines.append(f"report: {result.paths['report']}")
    sys.stdout.write("\n".join(lines) + "\n")
    return 0 if result.status == "complete" else 1


def _check_cli_arguments(args) -> None:
    """Bounds of ``--targets``/``--workers``/``--seed`` and an ``--out`` that is (or can be) a folder."""
    from cop_app.config import check_campaign_targets

    check_campaign_targets(args.targets, "--targets")
    if not 0 <= args.workers <= 64:
        raise CampaignError(f"--workers: {args.workers} is outside the allowed range [0, 64]")
    if not 0 <= args.seed <= 2**31 - 1:
        raise CampaignError(f"--seed: {args.seed} is outside the allowed range [0, 2147483647]")
    out = Path(args.out).expanduser()
    if out.exists() and not out.is_dir():
        raise CampaignError(f"--out: {out} is a file; the campaign writes a folder (report.html, results.json, ...)")
    if any(parent.exists() and not parent.is_dir() for parent in out.parents):
        raise CampaignError(f"--out: {out} is below a file")


def main(argv: list[str] | None = None) -> int:
    """``python -m cop_app.evaluation.campaign``: the same as ``cop-app campaign``."""
    ap = argparse.ArgumentParser(
        prog="python -m cop_app.evaluation.campaign", description="the paper's evaluation campaign"
    )
    ap.add_argument("--preset", default="demo", help="preset name in presets/ or a TOML path")
    ap.add_argument("--targets", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0, help="seed of the targets")
    ap.add_argument("--workers", type=int, default=2, help="local worker processes (0: in this process)")
    ap.add_argument("--scheduler", help="Dask scheduler address tcp://HOST:PORT")
    ap.add_argument("--out", default="campaign-out")
    ap.add_argument("--store", help="result store path (default: OUT/store.sqlite)")
    ap.add_argument("--optimizer", choices=("gradient", "cobyla"), help="override planning.optimizer")
    ap.add_argument("--cop-mode", choices=("paper", "constrained"), help="override planning.cop_mode")
    ap.add_argument(
        "--shared-init", action="store_true", help="one initial trajectory seed (planning.seed) for every target"
    )
    args = ap.parse_args(argv)
    try:
        _check_cli_arguments(args)  # every argument before the store is opened or anything runs
        store = ResultStore(args.store) if args.store else None
        try:
            return run_campaign_cli(
                args.preset,
                args.targets,
                args.workers,
                args.scheduler,
                args.out,
                store,
                args.seed,
                optimizer=args.optimizer,
                cop_mode=args.cop_mode,
                per_target_init=not args.shared_init,
            )
        finally:
            if store is not None:
                store.close()
    except (ValueError, StoreError) as exc:  # PresetError, CampaignError, a damaged store
        sys.stderr.write(f"error: {exc}\n")
        return 2


if __name__ == "__main__":
    sys.exit(main())
