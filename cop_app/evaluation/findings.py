r"""The paper's findings F1-F5 measured on a campaign (paper Sec. IV); the HTML page is :mod:`cop_app.evaluation.report`.

**Uncertainty.** Every finding is a set of *claims* "measure > threshold". Each measure gets a
:data:`CONFIDENCE` = 95 % percentile bootstrap interval over targets (``scipy.stats.bootstrap``,
:data:`N_RESAMPLES` resamples of the targets with replacement, seed :data:`BOOTSTRAP_SEED`; a resampled
target brings all its flights and EKF runs). A claim **holds** if the interval lies above the threshold,
**fails** if it lies at or below it, and is **inconclusive** if it contains the threshold (or is
undefined because some resamples hold no data of a kind, e.g. no accepted COP). A finding is
*reproduced* if all its claims hold, *not reproduced* if any fails, *not measurable* if a measure has
no value on the whole campaign, and *inconclusive* otherwise.

Findings (docs/DESIGN.md §8) and their claims:

* **F1** SIS and E2LOG conflict. Claims: the fraction of targets whose SIS run ended with a larger
  F_E2LOG than INIT's, and the fraction whose E2LOG run ended with a larger U_SIS than INIT's, are
  each > 1/2. Also reported: the cross comparison and the last value of Fig. 3's mean curves.
* **F2** median tracking error SIS < COP < E2LOG at every perturbation level. Claims per level:
  m_COP − m_SIS > 0 and m_E2LOG − m_COP > 0 (m: pooled median, m).
* **F3** median final relative std E2LOG < COP < SIS < INIT for kf and km. Claims per parameter and
  adjacent pair (a < b): m_b / m_a − 1 > :data:`F3_REL_TOL` = 5 %: a difference smaller than 5 % of
  the lower median (kf's std barely depends on the trajectory) does not count as an ordering.
* **F4** COP lowers both U_SIS and F_E2LOG below INIT. Claim: the fraction of targets whose a_COP was
  accepted (by at least ``planning.filter_min_improvement`` in both) is > 1/2.
* **F5** differences between kinds shrink with the perturbation. Claim: s(σ_min) − s(σ_max) > 0 with
  the relative spread of the four kinds' medians :math:`s(\sigma) = (\max_k m_k - \min_k m_k) /
  \operatorname{mean}_k m_k` at the smallest and the largest level > 0.

U_SIS is :func:`cop_app.evaluation.campaign.u_sis` (w = (1/2, 1/2, 0), ρ = 1e-4, the target's utopia and nadir);
the U_SIS history of a run is that function applied to each evaluation's (F_Π, F_Θ, F_E2LOG).

The pooled data they are measured on (kinds, levels, statistics, Fig. 3 histories, per-target rows) is
:mod:`cop_app.evaluation.pooled`; the pooled flights and statistics are re-exported here.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from cop_app.evaluation import plots
from cop_app.evaluation.claims import (
    Claim,
    Finding,
    combine_outcomes,
    make_claim,
)
from cop_app.evaluation.pooled import (
    COP_REJECTED,
    PAPER_KINDS,
    convergence_histories,
    kind_label,
    nanmedian,
    per_target_rows,
    pooled_estimation,
    pooled_tracking,
    relative_changes,
    statistics,
    target_estimation,
    target_tracking,
)

if TYPE_CHECKING:
    from cop_app.evaluation.campaign.results import CampaignEntry


__all__ = [
    "CLAIMS",
    "COP_REJECTED",
    "PAPER_KINDS",
    "RULES",
    "convergence_histories",
    "findings",
    "fmt_value",
    "kind_label",
    "per_target_rows",
    "pooled_estimation",
    "pooled_tracking",
    "statistics",
]

F3_REL_TOL = 0.05
"""F3: relative difference of two medians below which they count as not ordered."""

CLAIMS: dict[str, str] = {
    "F1": "SIS and E2LOG conflict: optimising one worsens the other",
    "F2": "median tracking error SIS < COP < E2LOG",
    "F3": "median estimation std E2LOG < COP < SIS < INIT (kf and km)",
    "F4": "COP lowers both U_SIS and F_E2LOG below INIT",
    "F5": "differences between kinds shrink from the smallest to the largest perturbation",
}
"""The paper's findings (docs/DESIGN.md §8), as checked."""

RULES: dict[str, str] = {
    "F1": "both fractions of targets (SIS raised F_E2LOG above INIT; E2LOG raised U_SIS above INIT) > 1/2",
    "F2": "at every level, median COP − median SIS > 0 and median E2LOG − median COP > 0 (accepted COP only)",
    "F3": f"for kf and km and each adjacent pair a < b of E2LOG < COP < SIS < INIT, median_b / median_a − 1 > "
    f"{F3_REL_TOL:g} (accepted COP only)",
    "F4": "fraction of targets with a_COP accepted by the posterior filter > 1/2",
    "F5": "s(smallest level) − s(largest level) > 0, s = (max − min)/mean of the INIT, SIS, E2LOG, COP medians",
}
"""Verdict rule of each finding; each claim is decided by its bootstrap interval (module docstring)."""


def _median_difference(
    high: Sequence[np.ndarray | None], low: Sequence[np.ndarray | None]
) -> Callable[[np.ndarray], float]:
    """idx -> median of ``high`` − median of ``low`` over the targets idx (:func:`_median_of`)."""
    return lambda idx: _median_of(high, idx) - _median_of(low, idx)


def _median_ratio_minus_one(
    high: Sequence[np.ndarray | None], low: Sequence[np.ndarray | None]
) -> Callable[[np.ndarray], float]:
    """idx -> median of ``high`` / median of ``low`` − 1 over the targets idx (:func:`_median_of`)."""
    return lambda idx: _median_of(high, idx) / _median_of(low, idx) - 1.0


def _median_of(parts: Sequence[np.ndarray | None], idx: np.ndarray) -> float:
    """Median of the finite values of the parts picked by idx (None parts contribute nothing)."""
    chosen = [parts[i] for i in idx if parts[i] is not None]
    if not chosen:
        return math.nan
    x = np.concatenate([np.asarray(c, float).ravel() for c in chosen])
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else math.nan


# --------------------------------------------------------------------------------------------------
# findings
# --------------------------------------------------------------------------------------------------
def fmt_value(x: float, unit: str = "", scale: float = 1.0, digits: int = 3) -> str:
    return "n/a" if not math.isfinite(x) else f"{x * scale:.{digits}g}{unit}"


def _last(x: np.ndarray) -> float:
    return float(x[-1]) if x.size else math.nan


def _finding(fid: str, statement: str, numbers: dict, claims: Sequence[Claim]) -> Finding:
    verdict = combine_outcomes([c.outcome for c in claims])
    return Finding(
        fid,
        CLAIMS[fid],
        verdict == "reproduced",
        statement,
        numbers,
        verdict=verdict,
        rule=RULES[fid],
        claims=tuple(claims),
    )


def _f1(entries) -> Finding:
    n = len(entries)
    usable = [e for e in entries if all(k in e.stages for k in ("init", "sis", "e2log"))]
    m = len(usable)
    F = {k: np.array([e.stages[k].F for e in usable]).reshape(-1, 3) for k in ("init", "sis", "e2log")}
    U = {k: np.array([e.u_sis(f) for e, f in zip(usable, F[k], strict=True)]) for k in F}
    a = F["sis"][:, 2] > F["init"][:, 2]
    b = U["e2log"] > U["init"]
    cross_e2log = int(np.sum(F["sis"][:, 2] > F["e2log"][:, 2]))
    cross_usis = int(np.sum(U["e2log"] > U["sis"]))
    hist = convergence_histories(usable)
    end_sis_run = plots.convergence_statistics(hist["sis"], "e2log")[0]
    end_e2log_run = plots.convergence_statistics(hist["e2log"], "sis")[0]
    claims = [
        make_claim("fraction SIS raised F_E2LOG", m, lambda i: float(np.mean(a[i])), 0.5),
        make_claim("fraction E2LOG raised U_SIS", m, lambda i: float(np.mean(b[i])), 0.5),
    ]
    statement = (
        f"SIS run raised F_E2LOG above INIT for {int(a.sum())}/{m} targets, E2LOG run raised U_SIS above "
        f"INIT for {int(b.sum())}/{m}; F_E2LOG(SIS) > F_E2LOG(E2LOG) for {cross_e2log}/{m}, "
        f"U_SIS(E2LOG) > U_SIS(SIS) for {cross_usis}/{m}; Fig. 3 last mean: λ_min(0)/λ_min = "
        f"{fmt_value(_last(end_sis_run))} in SIS runs, U_SIS/U_SIS(0) = {fmt_value(_last(end_e2log_run))} in E2LOG runs; "
        + "; ".join(c.describe() for c in claims)
    )
    if m < n:
        statement += f" ({n - m} targets without all stages left out)"
    numbers = {
        "targets": m,
        "sis_raises_e2log": int(a.sum()),
        "e2log_raises_u_sis": int(b.sum()),
        "e2log_worse_at_sis_than_at_e2log": cross_e2log,
        "u_sis_worse_at_e2log_than_at_sis": cross_usis,
        "fig3_last_inverse_e2log_in_sis_runs": _last(end_sis_run),
        "fig3_last_u_sis_in_e2log_runs": _last(end_e2log_run),
    }
    return _finding("F1", statement, numbers, claims)


def _left_out(bad: dict[str, int], total: dict[str, int]) -> str:
    """``"SIS 34/200, COP 2/200"`` for the kinds with NaN values (diverged flights, failed EKF runs)."""
    return ", ".join(f"{kind_label(k)} {bad[k]}/{total[k]}" for k in (*PAPER_KINDS, COP_REJECTED) if bad.get(k))


def _cop_counts(stats) -> str:
    t = stats.get("targets", {})
    return f"COP accepted for {t.get('cop', 0)} targets, rejected for {t.get(COP_REJECTED, 0)}"


def _f2(entries, stats) -> Finding:
    n = len(entries)
    mm = lambda v: fmt_value(v, " mm", 1e3)  # noqa: E731
    parts, claims, numbers = [], [], {}
    for lv in stats["levels"]:
        key = f"{lv:g}"
        per = {k: [target_tracking(e, k, lv) for e in entries] for k in ("sis", "cop", "e2log", "init", COP_REJECTED)}
        med = {k: stats["tracking"].get(k, {}).get(key, {"median": math.nan})["median"] for k in per}
        numbers[key] = med
        c1 = make_claim(f"±{lv * 100:g} % COP − SIS", n, _median_difference(per["cop"], per["sis"]), 0.0)
        c2 = make_claim(
            f"±{lv * 100:g} % E2LOG − COP",
            n,
            _median_difference(per["e2log"], per["cop"]),
            0.0,
        )
        claims += [c1, c2]
        parts.append(
            f"±{lv * 100:g} %: SIS {mm(med['sis'])}, COP {mm(med['cop'])}, E2LOG {mm(med['e2log'])} "
            f"(INIT {mm(med['init'])}, COP rejected {mm(med[COP_REJECTED])}); "
            + "; ".join(c.describe(mm) for c in (c1, c2))
        )
    statement = ("; ".join(parts) or "no tracking data") + f"; {_cop_counts(stats)}"
    kinds = (*PAPER_KINDS, COP_REJECTED)
    left_out = _left_out(
        {k: sum(v["nan"] for v in stats["tracking"].get(k, {}).values()) for k in kinds},
        {k: sum(v["n"] + v["nan"] for v in stats["tracking"].get(k, {}).values()) for k in kinds},
    )
    if left_out:
        statement += f"; diverged flights left out: {left_out}"
    return _finding("F2", statement, numbers, claims)


def _f3(entries, stats) -> Finding:
    n = len(entries)
    order = ("e2log", "cop", "sis", "init")
    parts, claims, numbers = [], [], {}
    for j, p in enumerate(("kf", "km")):
        per = {}
        for k in (*order, COP_REJECTED):
            per[k] = [None if (x := target_estimation(e, k)) is None else x[:, j] for e in entries]
        med = {k: stats["estimation"].get(k, {}).get(p, {"median": math.nan})["median"] for k in per}
        numbers[p] = med
        pair_claims = []
        for a, b in zip(order, order[1:], strict=False):
            pair_claims.append(
                make_claim(
                    f"{p} {kind_label(b)}/{kind_label(a)} − 1",
                    n,
                    _median_ratio_minus_one(per[b], per[a]),
                    F3_REL_TOL,
                )
            )
        claims += pair_claims
        parts.append(
            f"{p}: E2LOG {fmt_value(med['e2log'])}, COP {fmt_value(med['cop'])}, SIS {fmt_value(med['sis'])}, "
            f"INIT {fmt_value(med['init'])} (COP rejected {fmt_value(med[COP_REJECTED])}); "
            + "; ".join(c.describe() for c in pair_claims)
        )
    statement = "; ".join(parts) + f"; {_cop_counts(stats)}"
    est = stats["estimation"]
    kinds = [k for k in (*PAPER_KINDS, COP_REJECTED) if k in est]
    left_out = _left_out(
        {k: est[k]["kf"]["nan"] for k in kinds}, {k: est[k]["kf"]["n"] + est[k]["kf"]["nan"] for k in kinds}
    )
    if left_out:
        statement += f"; diverged EKF runs left out: {left_out}"
    return _finding("F3", statement, numbers, claims)


def _f4(entries) -> Finding:
    usable = [e for e in entries if "cop" in e.stages and "init" in e.stages]
    m = len(usable)
    acc = np.array([bool(e.cop_accepted) for e in usable], bool)
    lower_u = sum(e.u_sis(e.stages["cop"].F) < e.u_sis(e.stages["init"].F) for e in usable)
    lower_e = sum(float(e.stages["cop"].F[2]) < float(e.stages["init"].F[2]) for e in usable)
    ok = sum(e.stages["cop"].result.ok for e in usable)
    rel = [relative_changes(e) for e in usable]
    du = np.array([r[0] for r, a in zip(rel, acc, strict=True) if a])
    de = np.array([r[1] for r, a in zip(rel, acc, strict=True) if a])
    dist = np.array([e.distance.get("cop", {}).get("scaled", math.nan) for e in usable], float)
    claim = make_claim("fraction accepted", m, lambda i: float(np.mean(acc[i])), 0.5)
    statement = (
        f"a_COP accepted by the posterior filter for {int(acc.sum())}/{m} targets "
        f"({fmt_value(acc.mean() * 100 if m else math.nan, ' %')}); U_SIS(COP) < U_SIS(INIT) for {lower_u}/{m}, "
        f"F_E2LOG(COP) < F_E2LOG(INIT) for {lower_e}/{m} (returned points, any margin), COP run feasible for "
        f"{ok}/{m}; accepted: median change U_SIS {fmt_value(nanmedian(du) * 100, ' %')}, F_E2LOG "
        f"{fmt_value(nanmedian(de) * 100, ' %')} of |INIT|; median scaled distance ‖x_COP − x_INIT‖ "
        f"{fmt_value(nanmedian(dist))}; {claim.describe()}"
    )
    if m < len(entries):
        statement += f" ({len(entries) - m} targets without a COP stage, e.g. an infeasible INIT, left out)"
    numbers = {
        "targets": m,
        "accepted": int(acc.sum()),
        "u_sis_lower": int(lower_u),
        "e2log_lower": int(lower_e),
        "cop_feasible": int(ok),
        "fraction_accepted": float(acc.mean()) if m else math.nan,
        "median_u_sis_change_accepted": nanmedian(du),
        "median_e2log_change_accepted": nanmedian(de),
        "median_scaled_distance": nanmedian(dist),
    }
    return _finding("F4", statement, numbers, [claim])


def _spread_of(meds: Sequence[float]) -> float:
    if not all(math.isfinite(v) for v in meds):
        return math.nan
    return float((max(meds) - min(meds)) / np.mean(meds))


def _f5(entries, stats) -> Finding:
    levels = [lv for lv in stats["levels"] if lv > 0]
    if len(levels) < 2:
        return Finding(
            "F5",
            CLAIMS["F5"],
            False,
            f"needs two perturbation levels > 0, evaluated: {levels}",
            {},
            verdict="not measurable",
            rule=RULES["F5"],
        )
    n = len(entries)
    lo, hi = levels[0], levels[-1]
    per = {lv: {k: [target_tracking(e, k, lv) for e in entries] for k in PAPER_KINDS} for lv in (lo, hi)}

    def spread(lv, idx):
        return _spread_of([_median_of(per[lv][k], idx) for k in PAPER_KINDS])

    s_lo, s_hi = spread(lo, np.arange(n)), spread(hi, np.arange(n))
    claim = make_claim("s(lo) − s(hi)", n, lambda i: spread(lo, i) - spread(hi, i), 0.0)
    statement = (
        f"relative spread (max − min)/mean of the INIT, SIS, E2LOG, COP (accepted) median errors: {fmt_value(s_lo)} at "
        f"±{lo * 100:g} %, {fmt_value(s_hi)} at ±{hi * 100:g} %; {claim.describe()}"
    )
    return _finding("F5", statement, {f"{lo:g}": s_lo, f"{hi:g}": s_hi}, [claim])


def findings(entries: Sequence[CampaignEntry]) -> list[Finding]:
    """F1-F5 (module docstring) measured on the finished targets; never raises on missing data
    (a finding that cannot be measured is "not measurable" and says why)."""
    entries = list(entries)
    if not entries:
        return [
            Finding(k, c, False, "no finished targets", verdict="not measurable", rule=RULES[k])
            for k, c in CLAIMS.items()
        ]
    stats = statistics(entries)
    return [_f1(entries), _f2(entries, stats), _f3(entries, stats), _f4(entries), _f5(entries, stats)]
