"""The campaign's files: ``results.json`` and the CSV tables (written atomically)."""

from __future__ import annotations

import csv
import json
import logging
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from cop_app.evaluation import pooled
from cop_app.evaluation.campaign.results import CampaignEntry, CampaignResult
from cop_app.evaluation.report import build_report

log = logging.getLogger(__name__)


def _nanmedian(x) -> float:
    x = np.asarray(x, float).ravel()
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else math.nan


def results_payload(result: CampaignResult) -> dict:
    """The content of ``results.json``: setup, findings and the per-target numbers."""
    entries = [_entry_payload(e) for e in result.entries]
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
        "statistics": pooled.statistics(result.entries),
        "per_target": pooled.per_target_rows(result.entries),
        "entries": entries,
    }


def _entry_payload(e: CampaignEntry) -> dict:
    """One target's numbers in ``results.json``: stages, objective values, medians, statuses, times."""
    return {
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


def _accepted_cell(e: CampaignEntry, kind: str) -> str:
    return ("yes" if e.cop_accepted else "no") if kind == "cop" else ""


def tracking_rows(entries):
    for e in entries:
        for kind in e.evaluations:
            for lv in e.levels:
                for j, err in enumerate(e.tracking_errors(kind, lv)):
                    yield [e.index, kind, f"{lv:g}", j, repr(float(err)), _accepted_cell(e, kind)]


def estimation_rows(entries):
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


def jsonable(x: Any) -> Any:
    """Plain JSON values; non-finite floats become null."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        return jsonable(x.item())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, Path):
        return str(x)
    return x


def write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def write_csv(path: Path, header: list[str], rows) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    os.replace(tmp, path)


def output_paths(out_dir: Path, store_path: Path) -> dict[str, Path]:
    """The campaign's files in ``out_dir`` and its store."""
    return {
        "report": out_dir / "report.html",
        "results": out_dir / "results.json",
        "tracking": out_dir / "tracking.csv",
        "estimation": out_dir / "estimation.csv",
        "store": Path(store_path),
    }


def write_outputs(result: CampaignResult, elapsed_s: Callable[[], float]) -> None:
    """The CSV tables, ``results.json`` (with the wall time so far, ``elapsed_s()``) and ``report.html``."""
    paths, entries = result.paths, result.entries
    write_csv(
        paths["tracking"], ["target", "kind", "level", "flight", "error_m", "cop_accepted"], tracking_rows(entries)
    )
    write_csv(
        paths["estimation"],
        ["target", "kind", "run", "rel_std_kf", "rel_std_km", "rel_err_kf", "rel_err_km", "status", "cop_accepted"],
        estimation_rows(entries),
    )
    result.wall_time_s = elapsed_s()
    write_text(paths["results"], json.dumps(jsonable(results_payload(result)), indent=1, allow_nan=False))
    write_text(paths["report"], build_report(result))
