"""Tests of the findings' statistics (:mod:`cop_app.evaluation.report`) on synthetic campaigns with known answers.

No flight is compiled: campaign entries are built by hand (:func:`entry`) with chosen objective values,
tracking errors and EKF standard deviations, so every number the report computes has a closed form.
The bootstrap intervals are checked against the normal-theory interval of a mean and against the
coverage of a known mean (oracles independent of ``scipy.stats.bootstrap``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cop_app.evaluation import claims, report
from cop_app.evaluation import findings as fnd
from cop_app.evaluation.campaign import CampaignEntry
from cop_app.planning.optimize import OptimizationResult
from cop_app.planning.pipeline import StageResult

LEVELS = (0.01, 0.05)
UTOPIA, NADIR = np.array([1.0, 1.0, -10.0]), np.array([3.0, 3.0, -1.0])


def _stage(name: str, F, status: str = "max_evals", F0=(2.0, 2.0, -2.0)) -> StageResult:
    """A stage whose run went from INIT's F0 to F in two evaluations."""
    hist = {k: np.array([F0[j], F[j]], float) for j, k in enumerate(("F_Pi", "F_Theta", "F_E2LOG"))}
    hist.update(U=np.array([1.0, 0.5]), feasible=np.array([True, True]), z=np.zeros((2, 3)))
    res = OptimizationResult(
        status=status,
        z=np.zeros(3),
        F=np.asarray(F, float),
        g=np.zeros(4),
        U=0.0,
        max_violation=0.0,
        evaluations=1,
        gradient_evaluations=0,
        wall_time_s=0.0,
        optimizer="gradient",
        history=hist,
    )
    return StageResult(name, res)


def _evaluation(errors: float | np.ndarray, std: tuple[float, float], flights: int = 5, runs: int = 4) -> dict:
    err = np.broadcast_to(np.asarray(errors, float), (flights,))
    return {
        "tracking": {f"{lv:g}": {"level": lv, "errors": (err * (1 + lv)).tolist()} for lv in LEVELS},
        "estimation": {
            "relative_std": np.tile(np.asarray(std, float), (runs, 1)),
            "relative_error": np.zeros((runs, 2)),
            "status": "ok",
            "run_status": np.array(["ok"] * runs),
        },
    }


def entry(
    index: int,
    accepted: bool = True,
    cop_error: float = 0.02,
    std: dict | None = None,
    F: dict | None = None,
) -> CampaignEntry:
    """A finished target: errors INIT 40 mm, SIS 3 mm, COP ``cop_error``, E2LOG 100 mm (×(1+σ) per level)."""
    std = std or {"init": (2e-4, 2e-3), "sis": (1.8e-4, 1.5e-3), "cop": (1.6e-4, 1e-3), "e2log": (1.4e-4, 8e-4)}
    F = F or {"init": (2.0, 2.0, -2.0), "sis": (1.1, 1.1, -1.5), "e2log": (2.9, 2.9, -10.0), "cop": (1.5, 1.5, -6.0)}
    errors = {"init": 0.04, "sis": 0.003, "cop": cop_error, "e2log": 0.1}
    return CampaignEntry(
        index=index,
        target=np.array([3.0, 3.0, 0.0, 0.0]),
        problem_key=f"k{index}",
        stages={k: _stage(k, F[k]) for k in F},
        utopia=UTOPIA,
        nadir=NADIR,
        payoff=np.eye(3),
        cop_accepted=accepted,
        rho_normalised=True,
        evaluations={k: _evaluation(errors[k], std[k]) for k in errors},
        plan_wall_time_s=0.0,
        eval_wall_time_s=0.0,
        wall_time_s=0.0,
        init_seed=index,
        distance={"cop": {"scaled": 0.5, "rms": 0.07, "iterate": 3, "evaluations": 10}},
    )


# ------------------------------------------------------------------------------------------- bootstrap
def test_bootstrap_interval_of_a_mean_matches_the_normal_theory_interval() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(5.0, 2.0, 400)
    lo, hi, undefined = claims.bootstrap_interval(x.size, lambda i: float(np.mean(x[i])), n_resamples=4000)
    half = 1.959964 * x.std(ddof=1) / math.sqrt(x.size)
    assert undefined == 0.0
    assert lo == pytest.approx(x.mean() - half, abs=0.1 * half)
    assert hi == pytest.approx(x.mean() + half, abs=0.1 * half)


def test_bootstrap_interval_covers_a_known_mean_about_95_percent_of_the_time() -> None:
    rng = np.random.default_rng(2)
    hits, reps = 0, 120
    for r in range(reps):
        x = rng.exponential(1.0, 40)  # true mean 1, skewed
        lo, hi, _ = claims.bootstrap_interval(x.size, lambda i, x=x: float(np.mean(x[i])), n_resamples=999, seed=r)
        hits += lo <= 1.0 <= hi
    # the percentile interval under-covers a little for skewed data at n = 40 (nominal 0.95)
    assert 0.84 <= hits / reps <= 0.99, hits / reps


def test_bootstrap_of_a_fraction_is_the_binomial_spread() -> None:
    flags = np.array([True] * 14 + [False] * 6)
    lo, hi, _ = claims.bootstrap_interval(20, lambda i: float(np.mean(flags[i])), n_resamples=4000)
    half = 1.959964 * math.sqrt(0.7 * 0.3 / 20)  # normal approximation of the binomial, ±0.20
    assert lo == pytest.approx(0.7 - half, abs=0.06) and hi == pytest.approx(0.7 + half, abs=0.06)


def test_bootstrap_is_undefined_when_many_resamples_have_no_data() -> None:
    has = np.array([True] + [False] * 19)  # one target with data: most resamples miss it
    lo, hi, undefined = claims.bootstrap_interval(20, lambda i: 1.0 if has[i].any() else math.nan)
    assert math.isnan(lo) and math.isnan(hi) and 0.2 < undefined < 0.5  # (19/20)^20 = 0.36


def test_bootstrap_leaves_out_a_few_undefined_resamples() -> None:
    # 8 of 20 targets have data: (12/20)^20 = 4e-5 of the resamples miss them all, far below 2.5 %
    rng = np.random.default_rng(6)
    x = rng.normal(3.0, 1.0, 20)
    has = np.arange(20) < 8

    def mean_with_data(i):
        sel = i[has[i]]
        return float(np.mean(x[sel])) if sel.size else math.nan

    lo, hi, undefined = claims.bootstrap_interval(20, mean_with_data, n_resamples=4000)
    assert undefined < 0.01 and lo < np.mean(x[has]) < hi
    half = 1.959964 * x[has].std(ddof=1) / math.sqrt(8)
    assert hi - lo == pytest.approx(2 * half, rel=0.35)  # the resampled count of data targets adds spread


def test_decide_and_combine_follow_the_stated_rule() -> None:
    assert claims.decide(0.7, 0.55, 0.85, 0.5) == "holds"
    assert claims.decide(0.3, 0.1, 0.5, 0.5) == "fails"  # at the threshold counts as failing
    assert claims.decide(0.6, 0.4, 0.8, 0.5) == "inconclusive"
    assert claims.decide(0.6, math.nan, math.nan, 0.5) == "inconclusive"
    assert claims.decide(math.nan, math.nan, math.nan, 0.5) == "not measurable"
    assert claims.combine_outcomes(["holds", "holds"]) == "reproduced"
    assert claims.combine_outcomes(["holds", "inconclusive"]) == "inconclusive"
    assert claims.combine_outcomes(["inconclusive", "fails"]) == "not reproduced"
    assert claims.combine_outcomes(["holds", "not measurable"]) == "not measurable"


# ------------------------------------------------------------------------------------- accepted COP only
def test_a_rejected_cop_never_enters_the_cop_statistics() -> None:
    # accepted a_COP track at 20 mm, the rejected one at 5 m: any leak moves COP's median or IQR
    entries = [entry(i, accepted=True) for i in range(5)] + [entry(5, accepted=False, cop_error=5.0)]
    stats = fnd.statistics(entries)
    assert stats["targets"]["cop"] == 5 and stats["targets"][fnd.COP_REJECTED] == 1
    for lv in LEVELS:
        q = stats["tracking"]["cop"][f"{lv:g}"]
        assert q["median"] == pytest.approx(0.02 * (1 + lv)) and q["iqr"] == pytest.approx(0.0, abs=1e-15)
        assert q["n"] == 5 * 5  # five targets of five flights
        rej = stats["tracking"][fnd.COP_REJECTED][f"{lv:g}"]
        assert rej["median"] == pytest.approx(5.0 * (1 + lv)) and rej["n"] == 5
        assert np.all(fnd.pooled_tracking(entries, "cop", lv) < 1.0)
    assert fnd.pooled_estimation(entries, "cop").shape == (5 * 4, 2)
    f = {x.id: x for x in fnd.findings(entries)}
    assert f["F2"].numbers["0.01"]["cop"] == pytest.approx(0.0202)
    assert "rejected for 1" in f["F2"].statement
    # F5's spread uses the accepted COP median (20.2 mm), not one polluted by the 5 m flights
    meds = [0.0404, 0.00303, 0.101, 0.0202]
    assert f["F5"].numbers["0.01"] == pytest.approx((max(meds) - min(meds)) / np.mean(meds))


def test_no_accepted_cop_makes_the_cop_findings_not_measurable() -> None:
    entries = [entry(i, accepted=False) for i in range(4)]
    f = {x.id: x for x in fnd.findings(entries)}
    assert fnd.statistics(entries)["targets"]["cop"] == 0
    assert f["F2"].verdict == "not measurable" and not f["F2"].reproduced
    assert f["F3"].verdict == "not measurable"
    assert f["F4"].verdict == "not reproduced" and f["F4"].numbers["accepted"] == 0


def test_findings_verdicts_on_a_clear_synthetic_campaign() -> None:
    rng = np.random.default_rng(3)
    entries = []
    for i in range(20):
        e = entry(i, accepted=i < 15)  # 15/20 accepted: the interval of the fraction lies above 1/2
        for ev in e.evaluations.values():  # flight-to-flight spread, so the medians are not ties
            for t in ev["tracking"].values():
                t["errors"] = (np.asarray(t["errors"]) * rng.uniform(0.9, 1.1, len(t["errors"]))).tolist()
        entries.append(e)
    f = {x.id: x for x in fnd.findings(entries)}
    assert f["F1"].verdict == "reproduced"  # SIS raises F_E2LOG (-1.5 > -2) and E2LOG raises U_SIS everywhere
    assert f["F2"].verdict == "reproduced"  # 3 < 20 < 100 mm, far apart
    assert f["F4"].verdict == "reproduced" and f["F4"].claims[0].low > 0.5
    assert all(c.outcome == "holds" for c in f["F3"].claims)  # every adjacent ratio 1.125-1.6 > 1.05
    assert f["F3"].verdict == "reproduced"
    for x in f.values():
        assert x.rule == fnd.RULES[x.id] and x.claims


def test_f3_counts_a_difference_within_the_tolerance_as_no_ordering() -> None:
    base = {"init": (2e-4, 2e-3), "sis": (1.8e-4, 1.5e-3), "cop": (1.6e-4, 1e-3), "e2log": (1.4e-4, 8e-4)}
    close = dict(base, cop=(1.39e-4 * 1.01, 1e-3))  # kf: COP only 1 % above E2LOG, in the right direction
    rng = np.random.default_rng(4)
    entries = []
    for i in range(12):
        e = entry(i, std={k: tuple(np.asarray(v) * rng.uniform(0.995, 1.005)) for k, v in close.items()})
        entries.append(e)
    f3 = {c.name: c for c in fnd.findings(entries)[2].claims}
    assert f3["kf COP/E2LOG − 1"].outcome == "fails"  # 1 % < 5 %: not an ordering
    assert f3["km COP/E2LOG − 1"].outcome == "holds"  # 25 %
    assert fnd.findings(entries)[2].verdict == "not reproduced"


def test_per_target_rows_give_the_cop_change_and_distance() -> None:
    rows = fnd.per_target_rows([entry(0), entry(1, accepted=False)])
    r = rows[0]
    e = entry(0)
    u_init, u_cop = e.u_sis(e.stages["init"].F), e.u_sis(e.stages["cop"].F)
    assert r["cop_u_sis_change"] == pytest.approx((u_cop - u_init) / u_init)
    assert r["cop_e2log_change"] == pytest.approx((-6.0 + 2.0) / 2.0)
    assert r["cop_scaled_distance"] == 0.5 and r["cop_iterate"] == 3 and r["init_seed"] == 0
    assert rows[1]["cop_accepted"] is False


def test_box_plots_show_accepted_and_rejected_cop_distinguishably() -> None:
    entries = [entry(0), entry(1, accepted=False, cop_error=1.0), entry(2)]
    figs = dict(report._figures(entries))
    for title, fig in figs.items():
        if not title.startswith(("Fig. 4", "Fig. 5")):
            continue
        cop = [t for t in fig.data if t.name == "COP"]
        rejected = [t for t in fig.data if t.name == "COP (rejected)"]
        assert cop and len(rejected) == len(cop)  # one box each per subplot
        assert rejected[0].fillcolor == "rgba(255,255,255,0)" and rejected[0].marker.symbol == "x"
        assert cop[0].fillcolor != rejected[0].fillcolor
        if title.startswith("Fig. 4"):  # the accepted box holds the accepted targets' flights only
            assert max(cop[0].y) < 0.1 and min(rejected[0].y) >= 1.0
