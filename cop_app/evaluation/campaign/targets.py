"""Campaign targets and the keys of their results: seeded targets, per-target initial seeds, the
evaluation key, U_SIS as the posterior filter measures it, distances from a_INIT."""

from __future__ import annotations

import hashlib
import json
import logging
import math
from collections.abc import Mapping

import numpy as np

from cop_app import vocabulary
from cop_app.config import InputError, Preset, PresetError, check_target, model_version
from cop_app.planning import pipeline
from cop_app.planning import tchebycheff as tch

log = logging.getLogger(__name__)


CAMPAIGN_KINDS: tuple[str, ...] = tuple(vocabulary.PAPER_KINDS)
"""The paper's four trajectory kinds (Sec. IV-A), in display order."""

EVALUATED_KINDS: tuple[str, ...] = tuple(vocabulary.STAGES)
"""Every stage whose trajectory is evaluated (Π- and Θ-optimal for completeness)."""

EVAL_BLOB = "campaign-eval"
"""Name of the store blob holding one target's evaluations."""

CAMPAIGN_VERSION = 2
"""Bumped when the content of :data:`EVAL_BLOB` changes; part of :func:`evaluation_key`."""

U_SIS_RHO = pipeline.FILTER_RHO
"""ρ of U_SIS as the posterior filter measures it (:meth:`cop_app.planning.pipeline.PlanResult.u_sis`)."""


class CampaignError(InputError):
    """The campaign cannot run as asked (bad arguments, Dask missing or unreachable)."""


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
        [model_version(), CAMPAIGN_VERSION, list(EVALUATED_KINDS), d["evaluation"], d["estimation"]],
        sort_keys=True,
        default=float,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def u_sis(F, utopia, nadir, normalised: bool) -> float:
    """U_SIS of objective values F (3,): w = (1/2, 1/2, 0), ρ = :data:`U_SIS_RHO` (the filter's measure)."""
    return tch.tchebycheff(F, utopia, nadir, pipeline.SIS_WEIGHTS, U_SIS_RHO, normalised)
