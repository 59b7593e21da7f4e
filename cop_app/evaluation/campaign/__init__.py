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

**Statistics** (see :mod:`cop_app.evaluation.findings`) pool all flights (runs) of all targets per kind, as the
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
count, never in COP's numbers (:mod:`cop_app.evaluation.findings`). Per target the results give how far each stage's
point is from a_INIT (:func:`distance_from_init`).

Modules: :mod:`.targets` (targets and keys), :mod:`.results` (result objects), :mod:`.task` (one target's
task), :mod:`.progress` (progress plumbing), :mod:`.executors` (in-process, local pool, Dask),
:mod:`.runner` (:func:`run_campaign`), :mod:`.output` (JSON and CSV files), :mod:`.cli` (the command line).
"""

from cop_app.evaluation.campaign.cli import main, run_campaign_cli
from cop_app.evaluation.campaign.output import results_payload
from cop_app.evaluation.campaign.progress import ProgressLine
from cop_app.evaluation.campaign.results import CampaignEntry, CampaignProgress, CampaignResult, TargetFailure
from cop_app.evaluation.campaign.runner import run_campaign
from cop_app.evaluation.campaign.targets import (
    CAMPAIGN_KINDS,
    CAMPAIGN_VERSION,
    EVAL_BLOB,
    EVALUATED_KINDS,
    U_SIS_RHO,
    CampaignError,
    campaign_targets,
    distance_from_init,
    evaluation_key,
    init_seed,
    target_problems,
    u_sis,
)
from cop_app.evaluation.campaign.task import compute_target, init_worker

__all__ = [
    "CAMPAIGN_KINDS",
    "CAMPAIGN_VERSION",
    "EVAL_BLOB",
    "EVALUATED_KINDS",
    "U_SIS_RHO",
    "CampaignEntry",
    "CampaignError",
    "CampaignProgress",
    "CampaignResult",
    "ProgressLine",
    "TargetFailure",
    "campaign_targets",
    "compute_target",
    "distance_from_init",
    "evaluation_key",
    "init_seed",
    "init_worker",
    "main",
    "results_payload",
    "run_campaign",
    "run_campaign_cli",
    "target_problems",
    "u_sis",
]
