r"""The campaign's results pooled per trajectory kind (paper Sec. IV): the data of the report's figures,
tables and of the findings F1-F5 (:mod:`cop_app.evaluation.findings`).

Statistics pool every flight (EKF run) of every finished target per trajectory kind, as the paper's box
plots do; NaN (a diverged flight, a failed EKF run) is counted and left out. Medians and quartiles are
``numpy.median`` / ``numpy.percentile`` (linear interpolation).

**COP: accepted only.** The kind ``cop`` pools the targets whose a_COP the posterior filter accepted
(:attr:`cop_app.evaluation.campaign.CampaignEntry.cop_accepted`). The rejected a_COP are the kind
:data:`COP_REJECTED` ("COP (rejected)"), reported beside with their count and drawn as hollow boxes;
they take no part in the findings.

U_SIS is :func:`cop_app.evaluation.campaign.u_sis` (w = (1/2, 1/2, 0), ρ = 1e-4, the target's utopia and nadir);
the U_SIS history of a run is that function applied to each evaluation's (F_Π, F_Θ, F_E2LOG).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from cop_app import vocabulary
from cop_app.evaluation import plots

if TYPE_CHECKING:
    from cop_app.evaluation.campaign.results import CampaignEntry

__all__ = [
    "COP_REJECTED",
    "PAPER_KINDS",
    "convergence_histories",
    "kind_label",
    "kinds_present",
    "levels_of",
    "nanmedian",
    "pareto_points",
    "per_target_rows",
    "pooled_estimation",
    "pooled_tracking",
    "relative_changes",
    "source_kind",
    "statistics",
    "target_estimation",
    "target_tracking",
    "u_sis_history",
]

PAPER_KINDS: tuple[str, ...] = tuple(vocabulary.PAPER_KINDS)

COP_REJECTED = "cop_rejected"
"""Pseudo-kind of the a_COP the posterior filter rejected (evaluated, reported beside COP)."""


def kind_label(kind: str) -> str:
    """Display label of a kind, with "COP (rejected)" for :data:`COP_REJECTED`."""
    return "COP (rejected)" if kind == COP_REJECTED else plots.kind_label(kind)


def source_kind(e: CampaignEntry, kind: str) -> str | None:
    """The evaluated kind of ``e`` that contributes to ``kind`` (None: this target contributes nothing)."""
    if kind == "cop":
        return "cop" if "cop" in e.evaluations and e.cop_accepted else None
    if kind == COP_REJECTED:
        return "cop" if "cop" in e.evaluations and not e.cop_accepted else None
    return kind if kind in e.evaluations else None


def kinds_present(entries: Sequence[CampaignEntry]) -> list[str]:
    kinds = plots.sort_kinds([k for e in entries for k in e.evaluations])
    if any(source_kind(e, COP_REJECTED) for e in entries):
        kinds.insert(kinds.index("cop") + 1, COP_REJECTED)
    return kinds


def levels_of(entries: Sequence[CampaignEntry]) -> list[float]:
    return sorted({lv for e in entries for lv in e.levels})


def target_tracking(e: CampaignEntry, kind: str, level: float) -> np.ndarray | None:
    src = source_kind(e, kind)
    return None if src is None else e.tracking_errors(src, level)


def target_estimation(e: CampaignEntry, kind: str) -> np.ndarray | None:
    src = source_kind(e, kind)
    return None if src is None else e.estimation_std(src)


def pooled_tracking(entries: Sequence[CampaignEntry], kind: str, level: float) -> np.ndarray:
    """All flights' errors [m] of ``kind`` at ``level`` over the targets (NaN: diverged); ``"cop"``:
    accepted a_COP only, :data:`COP_REJECTED`: the rejected ones."""
    parts = [x for e in entries if (x := target_tracking(e, kind, level)) is not None]
    return np.concatenate(parts) if parts else np.zeros(0)


def pooled_estimation(entries: Sequence[CampaignEntry], kind: str) -> np.ndarray:
    """(runs over targets, 2) final relative std of (kf, km) of ``kind`` (NaN rows: failed runs);
    ``"cop"``: accepted a_COP only, :data:`COP_REJECTED`: the rejected ones."""
    parts = [x for e in entries if (x := target_estimation(e, kind)) is not None]
    return np.concatenate(parts) if parts else np.zeros((0, 2))


def _quartiles(x) -> dict:
    x = np.asarray(x, float).ravel()
    ok = x[np.isfinite(x)]
    if ok.size == 0:
        return {"median": math.nan, "q25": math.nan, "q75": math.nan, "iqr": math.nan, "n": 0, "nan": int(x.size)}
    q25, med, q75 = np.percentile(ok, [25, 50, 75])
    return {
        "median": float(med),
        "q25": float(q25),
        "q75": float(q75),
        "iqr": float(q75 - q25),
        "n": int(ok.size),
        "nan": int(x.size - ok.size),
    }


def statistics(entries: Sequence[CampaignEntry]) -> dict:
    """Pooled statistics: ``tracking[kind][level]`` and ``estimation[kind]["kf"|"km"]``, each with
    median, q25, q75, iqr, n (finite values) and nan (diverged / failed); ``targets[kind]``: how many
    targets contribute (``cop``: accepted a_COP, :data:`COP_REJECTED`: rejected)."""
    kinds, levels = kinds_present(entries), levels_of(entries)
    return {
        "kinds": kinds,
        "levels": levels,
        "targets": {k: sum(source_kind(e, k) is not None for e in entries) for k in kinds},
        "tracking": {k: {f"{lv:g}": _quartiles(pooled_tracking(entries, k, lv)) for lv in levels} for k in kinds},
        "estimation": {
            k: {p: _quartiles(pooled_estimation(entries, k)[:, j]) for j, p in enumerate(("kf", "km"))} for k in kinds
        },
    }


def u_sis_history(entry: CampaignEntry, stage: str) -> np.ndarray:
    """(n_evals,) U_SIS of each evaluation of ``stage``'s run (its F history), with the target's F^O, F^N."""
    h = entry.stages[stage].result.history
    F = np.column_stack([np.asarray(h[k], float) for k in ("F_Pi", "F_Theta", "F_E2LOG")])
    with np.errstate(invalid="ignore"):
        return np.array([entry.u_sis(row) if np.all(np.isfinite(row)) else math.nan for row in F])


def convergence_histories(entries: Sequence[CampaignEntry]) -> dict[str, list[dict[str, np.ndarray]]]:
    """Input of :func:`cop_app.evaluation.plots.convergence_figure` (paper Fig. 3): for the SIS, E2LOG and COP runs,
    per target ``{"sis": U_SIS history, "e2log": F_E2LOG history}`` (COP runs also ``"cop"``: U_COP)."""
    out: dict[str, list[dict[str, np.ndarray]]] = {"sis": [], "e2log": [], "cop": []}
    for e in entries:
        for kind in out:
            if kind not in e.stages:
                continue
            h = e.stages[kind].result.history
            run = {"sis": u_sis_history(e, kind), "e2log": np.asarray(h["F_E2LOG"], float)}
            if kind == "cop":
                run["cop"] = np.asarray(h["U"], float)
            out[kind].append(run)
    return out


def pareto_points(entries: Sequence[CampaignEntry]) -> list[dict]:
    """Every stage of every target in normalised objectives :math:`(F - F^O) / |F^N - F^O|`
    (utopia at 0, nadir at 1), for :func:`cop_app.evaluation.plots.pareto_figure`; a rejected a_COP is the kind
    "COP (rejected)"."""
    from cop_app.planning import tchebycheff as tch

    pts = []
    for e in entries:
        span = tch.objective_ranges(e.utopia, e.nadir)
        for kind in plots.sort_kinds(list(e.stages)):
            F = (np.asarray(e.stages[kind].F, float) - e.utopia) / span
            shown = kind_label(COP_REJECTED) if kind == "cop" and not e.cop_accepted else kind
            pts.append({"label": f"target {e.index} {kind_label(kind)}", "kind": shown, "F": F})
    return pts


def nanmedian(x) -> float:
    """Median of the finite values of ``x`` (NaN when there are none)."""
    x = np.asarray(x, float).ravel()
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else math.nan


def relative_changes(e: CampaignEntry, kind: str = "cop") -> tuple[float, float]:
    """(ΔU_SIS / U_SIS(INIT), ΔF_E2LOG / |F_E2LOG(INIT)|) of ``kind``'s point against INIT (negative: better)."""
    if kind not in e.stages or "init" not in e.stages:
        return math.nan, math.nan
    F0, F = np.asarray(e.stages["init"].F, float), np.asarray(e.stages[kind].F, float)
    u0, u = e.u_sis(F0), e.u_sis(F)
    du = (u - u0) / abs(u0) if u0 else math.nan
    de = (F[2] - F0[2]) / abs(F0[2]) if F0[2] else math.nan
    return float(du), float(de)


def per_target_rows(entries: Sequence[CampaignEntry]) -> list[dict]:
    """One row per target: INIT seed, COP verdict and message, COP's change against INIT, its distance
    from a_INIT (:func:`cop_app.evaluation.campaign.distance_from_init`), the F1 indicators, and per paper kind
    (COP whether accepted or not) the median tracking error per level and the median final relative std."""
    rows = []
    for e in entries:
        du, de = relative_changes(e)
        dist = e.distance.get("cop", {})
        sis_e = e.u_sis(e.stages["init"].F) if "init" in e.stages else math.nan
        row = {
            "index": e.index,
            "target": [float(v) for v in e.target[:3]],
            "init_seed": e.init_seed,
            "cop_accepted": bool(e.cop_accepted),
            "cop_status": e.stages["cop"].result.status if "cop" in e.stages else None,
            "cop_message": e.stages["cop"].result.message if "cop" in e.stages else "",
            "cop_u_sis_change": du,
            "cop_e2log_change": de,
            "cop_scaled_distance": float(dist.get("scaled", math.nan)),
            "cop_iterate": dist.get("iterate"),
            "cop_evaluations": dist.get("evaluations"),
            "u_sis_init": sis_e,
            "sis_raised_e2log": bool("sis" in e.stages and e.stages["sis"].F[2] > e.stages["init"].F[2]),
            "e2log_raised_u_sis": bool("e2log" in e.stages and e.u_sis(e.stages["e2log"].F) > sis_e),
            "tracking_median_m": {
                k: {f"{lv:g}": nanmedian(e.tracking_errors(k, lv)) for lv in e.levels}
                for k in PAPER_KINDS
                if k in e.evaluations
            },
            "estimation_median_rel_std": {
                k: [nanmedian(e.estimation_std(k)[:, j]) for j in range(2)] for k in PAPER_KINDS if k in e.evaluations
            },
        }
        rows.append(row)
    return rows
