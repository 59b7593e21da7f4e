"""Run (or resume) a campaign: load finished targets, compute the rest, write the outputs."""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

import numpy as np

from cop_app.config import Preset
from cop_app.evaluation.campaign import executors
from cop_app.evaluation.campaign.output import output_paths, write_outputs
from cop_app.evaluation.campaign.progress import Tracker
from cop_app.evaluation.campaign.results import (
    BLOB_FIELDS,
    CampaignEntry,
    CampaignProgress,
    CampaignResult,
    TargetFailure,
    entry_from_payload,
)
from cop_app.evaluation.campaign.targets import (
    EVAL_BLOB,
    CampaignError,
    campaign_targets,
    evaluation_key,
    target_problems,
)
from cop_app.evaluation.findings import findings
from cop_app.io.store import ResultStore
from cop_app.planning import pipeline

log = logging.getLogger(__name__)


def load_finished(store: ResultStore, key: str, ev_key: str) -> tuple[dict | None, dict[str, dict]]:
    """(blob if finished with these evaluation settings, stored stages) of one problem."""
    stages: dict[str, dict] = {}
    for name in pipeline.STAGES:
        payload = store.get_stage(key, name)
        if payload is not None:
            stages[name] = payload
    blob = store.get_blob(key, EVAL_BLOB)
    if blob is None or blob.get("evaluation_key") != ev_key or set(stages) != set(pipeline.STAGES):
        return None, stages
    return blob, stages


def store_target(store: ResultStore, payload: Mapping) -> None:
    """Stages and the evaluation blob of one target, in one transaction (all or nothing)."""
    key = payload["problem_key"]
    with store.transaction():
        store.put_problem(key, payload["problem"])
        for name, stage in payload["stages"].items():
            store.put_stage(key, name, stage)
        store.put_blob(key, EVAL_BLOB, {k: payload[k] for k in BLOB_FIELDS})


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
        out_dir: the folder (created) for ``report.html``, ``results.json``, ``tracking.csv``, ``estimation.csv``.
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
    t0 = time.perf_counter()
    all_targets, problems = _checked_targets(preset, targets, seed, workers, per_target_init)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tracker = Tracker(len(all_targets), progress)
    tracker.update("start")
    with _campaign_store(store, out_dir) as kept:
        entries, failures = _load_and_compute(preset, problems, all_targets, kept, tracker, workers, scheduler)
    setup = _setup(preset, all_targets, seed, workers, scheduler, per_target_init)
    result = _campaign_result(setup, entries, failures, output_paths(out_dir, Path(kept.path)))
    write_outputs(result, lambda: time.perf_counter() - t0)
    result.wall_time_s = time.perf_counter() - t0
    tracker.update("finished")
    return result


def _checked_targets(
    preset: Preset, targets: int, seed: int, workers: int, per_target_init: bool
) -> tuple[np.ndarray, list[Preset]]:
    """(the (n, 4) campaign targets, each target's problem), every argument checked before anything runs."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise CampaignError(f"campaign workers: expected an integer >= 0, got {workers!r}")
    all_targets = campaign_targets(preset, targets, seed)
    return all_targets, target_problems(preset, all_targets, seed, per_target_init)


@contextlib.contextmanager
def _campaign_store(store: ResultStore | None, out_dir: Path) -> Iterator[ResultStore]:
    """The caller's store (left open), or a private ``out_dir/store.sqlite`` closed afterwards."""
    if store is not None:
        yield store
        return
    own = ResultStore(out_dir / "store.sqlite")
    try:
        yield own
    finally:
        own.close()


def _setup(preset: Preset, all_targets: np.ndarray, seed, workers, scheduler, per_target_init) -> dict:
    """The campaign's setup fields of its :class:`CampaignResult`."""
    return {
        "preset": preset,
        "targets": all_targets,
        "seed": int(seed),
        "workers": int(workers),
        "scheduler": scheduler,
        "per_target_init": bool(per_target_init),
    }


def _campaign_result(
    setup: dict, entries: Mapping[int, CampaignEntry], failures: list[TargetFailure], paths: dict[str, Path]
) -> CampaignResult:
    """The result: the entries in target order, the failures, the findings on the entries and the status
    (complete; partial: some targets failed; failed: all did); its wall time is set by the caller."""
    ordered = [entries[i] for i in sorted(entries)]
    return CampaignResult(
        **setup,
        entries=ordered,
        failures=sorted(failures, key=lambda f: f.index),
        findings=findings(ordered),
        wall_time_s=0.0,
        paths=paths,
        status="complete" if not failures else ("partial" if ordered else "failed"),
    )


def _load_and_compute(
    preset: Preset,
    problems: list[Preset],
    all_targets: np.ndarray,
    store: ResultStore,
    tracker: Tracker,
    workers: int,
    scheduler: str | None,
) -> tuple[dict[int, CampaignEntry], list[TargetFailure]]:
    """Load every target finished with these evaluation settings, compute and store the others."""
    ev_key = evaluation_key(preset)
    normalised = preset.planning.rho_normalised
    entries: dict[int, CampaignEntry] = {}
    failures: list[TargetFailure] = []
    todo: list[tuple[int, dict[str, dict]]] = []
    for i, problem in enumerate(problems):
        key = problem.problem_key()
        blob, stages = load_finished(store, key, ev_key)
        if blob is not None:
            entries[i] = entry_from_payload(i, {**blob, "problem_key": key}, stages, normalised, "loaded")
            tracker.update("loaded", i)
        else:
            todo.append((i, stages))

    def done(i: int, payload: dict) -> None:
        store_target(store, payload)
        entries[i] = entry_from_payload(i, payload, payload["stages"], normalised, "computed")
        tracker.update("computed", i)

    def failed(i: int, exc: BaseException) -> None:
        log.error("campaign target %d %s failed: %s: %s", i, all_targets[i].tolist(), type(exc).__name__, exc)
        failures.append(TargetFailure(i, all_targets[i], f"{type(exc).__name__}: {exc}"))
        tracker.update("failed", i)

    if todo:
        executors.compute_targets(
            preset,
            problems,
            all_targets,
            todo,
            workers=workers,
            scheduler=scheduler,
            tracker=tracker,
            on_done=done,
            on_failed=failed,
        )
    return entries, failures
