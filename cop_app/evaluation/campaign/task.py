"""The task of one campaign target (runs in a worker): plan, evaluate, return a plain payload."""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping

import numpy as np

from cop_app.config import preset_from_dict
from cop_app.evaluation import monte_carlo as evaluation
from cop_app.evaluation.campaign.results import PhaseMessage, StageMessage, TaskMessage
from cop_app.evaluation.campaign.targets import EVALUATED_KINDS, distance_from_init, evaluation_key
from cop_app.planning import pipeline

log = logging.getLogger(__name__)


PROGRESS_INTERVAL_S = 0.25
"""Shortest interval between two progress messages of one task (stage ends are always sent)."""


_WORKER_CHANNEL = None
"""Progress queue of a local pool worker, set by :func:`init_worker`."""


def init_worker(channel) -> None:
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
            (:class:`~cop_app.evaluation.campaign.results.StageMessage` /
            :class:`~cop_app.evaluation.campaign.results.PhaseMessage`); default: the
            local pool's queue, if any.

    Returns:
        A plain payload (dicts, lists, floats, arrays): ``problem_key``, ``problem`` (preset dict),
        ``target``, ``stages`` (stage payloads), ``from_store``, ``utopia``, ``nadir``, ``payoff``,
        ``cop_accepted``, ``u_sis`` (per stage), ``evaluations`` (kind -> summary payload),
        ``evaluation_key`` and the wall times ``plan_wall_time_s``, ``eval_wall_time_s``,
        ``wall_time_s``.
    """
    t0 = time.perf_counter()
    reporter = _Reporter(channel if channel is not None else _WORKER_CHANNEL, int(index))
    preset = preset_from_dict(preset_dict)
    store = _KnownStages(known_stages) if known_stages else None
    plan = pipeline.plan(preset, target=target, store=store, progress=reporter.stage_progress)
    t_plan = time.perf_counter() - t0
    reporter.send(PhaseMessage(int(index), "evaluation"))
    t1 = time.perf_counter()
    evaluations = _evaluate_stages(plan)
    t_eval = time.perf_counter() - t1
    from cop_app.core.flight import get_flight

    distance = distance_from_init(get_flight(plan.preset), plan.stages)
    return {
        **_plan_payload(plan),
        "evaluations": evaluations,
        "evaluation_key": evaluation_key(preset),
        "init_seed": int(plan.preset.planning.seed),
        "distance": distance,
        "plan_wall_time_s": float(t_plan),
        "eval_wall_time_s": float(t_eval),
        "wall_time_s": float(time.perf_counter() - t0),
    }


class _Reporter:
    """A target's progress messages on ``channel`` (None: dropped); sending never raises."""

    def __init__(self, channel, index: int) -> None:
        self.channel, self.index, self.last = channel, index, 0.0

    def send(self, message: TaskMessage) -> None:
        if self.channel is None:
            return
        try:
            self.channel.put(message)
        except Exception as exc:  # progress must never break the computation
            log.debug("progress message lost: %s", exc)

    def stage_progress(self, stage: str, evaluation_no: int, cost: float) -> None:
        """The pipeline's progress callback: every finished stage, else at most every PROGRESS_INTERVAL_S."""
        now = time.monotonic()
        if evaluation_no < 0 or now - self.last >= PROGRESS_INTERVAL_S:
            self.last = now
            self.send(StageMessage(self.index, stage, int(evaluation_no), float(cost)))


def _evaluate_stages(plan: pipeline.PlanResult) -> dict:
    """kind -> Monte-Carlo tracking and EKF summary payload of each evaluated kind with a finite optimum."""
    evaluations = {}
    for kind in EVALUATED_KINDS:
        stage = plan.stages.get(kind)
        if stage is None or not np.all(np.isfinite(stage.z)):
            continue
        evaluations[kind] = evaluation.summary(plan.preset, stage.z, plan.target)
    return evaluations


def _plan_payload(plan: pipeline.PlanResult) -> dict:
    """The plan's part of the target payload: problem, target, stages, utopia, nadir, payoff, verdict, U_SIS."""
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
    }
