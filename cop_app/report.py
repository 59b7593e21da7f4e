r"""The paper's findings F1-F5 measured on a campaign, and the campaign's HTML report (paper Sec. IV).

Statistics pool every flight (EKF run) of every finished target per trajectory kind, as the paper's box
plots do; NaN (a diverged flight, a failed EKF run) is counted and left out. Medians and quartiles are
``numpy.median`` / ``numpy.percentile`` (linear interpolation).

Findings (brief Sec. 8), each decided by a rule fixed here, never tuned to agree:

* **F1** SIS and E2LOG conflict. Each run starts at a_INIT; counted per target: the SIS run's result
  has a larger F_E2LOG than INIT, and the E2LOG run's result a larger U_SIS than INIT (the other cost
  rose). Reproduced if both hold for more than half the targets. Also reported: the cross comparison
  (F_E2LOG at the SIS point vs at the E2LOG point, U_SIS at the E2LOG point vs at the SIS point) and the
  last value of Fig. 3's mean normalised curves.
* **F2** median tracking error SIS < COP < E2LOG, at every perturbation level.
* **F3** median final relative std E2LOG < COP < SIS < INIT, for kf and for km.
* **F4** COP lowers both U_SIS and F_E2LOG below INIT: the posterior filter's verdict; reproduced if
  a_COP was accepted for more than half the targets.
* **F5** differences between kinds shrink with the perturbation: the relative spread of the four
  kinds' medians :math:`s(\sigma) = (\max_k m_k - \min_k m_k) / \operatorname{mean}_k m_k` is smaller
  at the largest level than at the smallest.

U_SIS is :func:`cop_app.campaign.u_sis` (w = (1/2, 1/2, 0), ρ = 1e-4, the target's utopia and nadir);
the U_SIS history of a run is that function applied to each evaluation's (F_Π, F_Θ, F_E2LOG).
"""

from __future__ import annotations

import html
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import plotly.graph_objects as go

from cop_app import plots

if TYPE_CHECKING:
    from cop_app.campaign import CampaignEntry, CampaignResult

__all__ = [
    "CLAIMS",
    "Finding",
    "build_report",
    "convergence_histories",
    "findings",
    "pareto_points",
    "pooled_estimation",
    "pooled_tracking",
    "statistics",
    "u_sis_history",
]

PAPER_KINDS: tuple[str, ...] = ("init", "sis", "e2log", "cop")

CLAIMS: dict[str, str] = {
    "F1": "SIS and E2LOG conflict: optimising one worsens the other",
    "F2": "median tracking error SIS < COP < E2LOG",
    "F3": "median estimation std E2LOG < COP < SIS < INIT (kf and km)",
    "F4": "COP lowers both U_SIS and F_E2LOG below INIT",
    "F5": "differences between kinds shrink from the smallest to the largest perturbation",
}
"""The paper's findings (brief Sec. 8), as checked."""


@dataclass(frozen=True)
class Finding:
    """One of the paper's findings, measured."""

    id: str
    claim: str
    reproduced: bool
    statement: str
    """One line with the measured numbers."""
    numbers: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


# --------------------------------------------------------------------------------------------------
# pooled data
# --------------------------------------------------------------------------------------------------
def _kinds(entries: Sequence[CampaignEntry]) -> list[str]:
    return plots.sort_kinds([k for e in entries for k in e.evaluations])


def _levels(entries: Sequence[CampaignEntry]) -> list[float]:
    return sorted({lv for e in entries for lv in e.levels})


def pooled_tracking(entries: Sequence[CampaignEntry], kind: str, level: float) -> np.ndarray:
    """All flights' errors [m] of ``kind`` at ``level`` over the targets (NaN: diverged)."""
    parts = [e.tracking_errors(kind, level) for e in entries if kind in e.evaluations]
    return np.concatenate(parts) if parts else np.zeros(0)


def pooled_estimation(entries: Sequence[CampaignEntry], kind: str) -> np.ndarray:
    """(runs over targets, 2) final relative std of (kf, km) of ``kind`` (NaN rows: failed runs)."""
    parts = [e.estimation_std(kind) for e in entries if kind in e.evaluations]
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
    median, q25, q75, iqr, n (finite values) and nan (diverged / failed)."""
    kinds, levels = _kinds(entries), _levels(entries)
    return {
        "kinds": kinds,
        "levels": levels,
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
    """Input of :func:`cop_app.plots.convergence_figure` (paper Fig. 3): for the SIS, E2LOG and COP runs,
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
    (utopia at 0, nadir at 1), for :func:`cop_app.plots.pareto_figure`."""
    from cop_app import tchebycheff as tch

    pts = []
    for e in entries:
        span = tch.objective_ranges(e.utopia, e.nadir)
        for kind in plots.sort_kinds(list(e.stages)):
            F = (np.asarray(e.stages[kind].F, float) - e.utopia) / span
            pts.append({"label": f"target {e.index} {plots.kind_label(kind)}", "kind": kind, "F": F})
    return pts


# --------------------------------------------------------------------------------------------------
# findings
# --------------------------------------------------------------------------------------------------
def _fmt(x: float, unit: str = "", scale: float = 1.0, digits: int = 3) -> str:
    return "n/a" if not math.isfinite(x) else f"{x * scale:.{digits}g}{unit}"


def _strict_order(values: Sequence[float]) -> bool:
    v = list(values)
    return all(math.isfinite(a) for a in v) and all(a < b for a, b in zip(v, v[1:], strict=False))


def _last(x: np.ndarray) -> float:
    return float(x[-1]) if x.size else math.nan


def _f1(entries) -> Finding:
    n = len(entries)
    usable = [e for e in entries if all(k in e.stages for k in ("init", "sis", "e2log"))]
    F = {k: np.array([e.stages[k].F for e in usable]).reshape(-1, 3) for k in ("init", "sis", "e2log")}
    U = {k: np.array([e.u_sis(f) for e, f in zip(usable, F[k], strict=True)]) for k in F}
    sis_raises_e2log = int(np.sum(F["sis"][:, 2] > F["init"][:, 2]))
    e2log_raises_usis = int(np.sum(U["e2log"] > U["init"]))
    cross_e2log = int(np.sum(F["sis"][:, 2] > F["e2log"][:, 2]))
    cross_usis = int(np.sum(U["e2log"] > U["sis"]))
    hist = convergence_histories(usable)
    end_sis_run = plots.convergence_statistics(hist["sis"], "e2log")[0]
    end_e2log_run = plots.convergence_statistics(hist["e2log"], "sis")[0]
    m = len(usable)
    reproduced = m > 0 and sis_raises_e2log > m / 2 and e2log_raises_usis > m / 2
    statement = (
        f"SIS run raised F_E2LOG above INIT for {sis_raises_e2log}/{m} targets, E2LOG run raised U_SIS above "
        f"INIT for {e2log_raises_usis}/{m}; F_E2LOG(SIS) > F_E2LOG(E2LOG) for {cross_e2log}/{m}, "
        f"U_SIS(E2LOG) > U_SIS(SIS) for {cross_usis}/{m}; Fig. 3 last mean: λ_min(0)/λ_min = "
        f"{_fmt(_last(end_sis_run))} in SIS runs, U_SIS/U_SIS(0) = {_fmt(_last(end_e2log_run))} in E2LOG runs"
    )
    if m < n:
        statement += f" ({n - m} targets without all stages left out)"
    return Finding(
        "F1",
        CLAIMS["F1"],
        bool(reproduced),
        statement,
        {
            "targets": m,
            "sis_raises_e2log": sis_raises_e2log,
            "e2log_raises_u_sis": e2log_raises_usis,
            "e2log_worse_at_sis_than_at_e2log": cross_e2log,
            "u_sis_worse_at_e2log_than_at_sis": cross_usis,
            "fig3_last_inverse_e2log_in_sis_runs": _last(end_sis_run),
            "fig3_last_u_sis_in_e2log_runs": _last(end_e2log_run),
        },
    )


def _f2(entries, stats) -> Finding:
    order = ("sis", "cop", "e2log")
    parts, holds, numbers = [], [], {}
    for lv in stats["levels"]:
        key = f"{lv:g}"
        med = {k: stats["tracking"].get(k, {}).get(key, {"median": math.nan})["median"] for k in (*order, "init")}
        ok = _strict_order([med[k] for k in order])
        holds.append(ok)
        numbers[key] = med
        parts.append(
            f"±{lv * 100:g} %: SIS {_fmt(med['sis'], ' mm', 1e3)}, COP {_fmt(med['cop'], ' mm', 1e3)}, "
            f"E2LOG {_fmt(med['e2log'], ' mm', 1e3)} (INIT {_fmt(med['init'], ' mm', 1e3)}) "
            f"{'holds' if ok else 'does not hold'}"
        )
    reproduced = bool(holds) and all(holds)
    statement = "; ".join(parts) or "no tracking data"
    left_out = _left_out(
        {k: sum(v["nan"] for v in stats["tracking"].get(k, {}).values()) for k in PAPER_KINDS},
        {k: sum(v["n"] + v["nan"] for v in stats["tracking"].get(k, {}).values()) for k in PAPER_KINDS},
    )
    if left_out:
        statement += f"; diverged flights left out: {left_out}"
    return Finding("F2", CLAIMS["F2"], reproduced, statement, numbers)


def _left_out(bad: dict[str, int], total: dict[str, int]) -> str:
    """``"SIS 34/200, COP 2/200"`` for the kinds with NaN values (diverged flights, failed EKF runs)."""
    return ", ".join(f"{plots.kind_label(k)} {bad[k]}/{total[k]}" for k in PAPER_KINDS if bad.get(k))


def _f3(entries, stats) -> Finding:
    order = ("e2log", "cop", "sis", "init")
    parts, holds, numbers = [], [], {}
    for p in ("kf", "km"):
        med = {k: stats["estimation"].get(k, {}).get(p, {"median": math.nan})["median"] for k in order}
        ok = _strict_order([med[k] for k in order])
        holds.append(ok)
        numbers[p] = med
        parts.append(
            f"{p}: E2LOG {_fmt(med['e2log'])}, COP {_fmt(med['cop'])}, SIS {_fmt(med['sis'])}, "
            f"INIT {_fmt(med['init'])} {'holds' if ok else 'does not hold'}"
        )
    reproduced = bool(entries) and all(holds)
    statement = "; ".join(parts)
    est = stats["estimation"]
    left_out = _left_out(
        {k: est[k]["kf"]["nan"] for k in PAPER_KINDS if k in est},
        {k: est[k]["kf"]["n"] + est[k]["kf"]["nan"] for k in PAPER_KINDS if k in est},
    )
    if left_out:
        statement += f"; diverged EKF runs left out: {left_out}"
    return Finding("F3", CLAIMS["F3"], reproduced, statement, numbers)


def _f4(entries) -> Finding:
    usable = [e for e in entries if "cop" in e.stages and "init" in e.stages]
    m = len(usable)
    accepted = sum(e.cop_accepted for e in usable)
    lower_u = sum(e.u_sis(e.stages["cop"].F) < e.u_sis(e.stages["init"].F) for e in usable)
    lower_e = sum(float(e.stages["cop"].F[2]) < float(e.stages["init"].F[2]) for e in usable)
    ok = sum(e.stages["cop"].result.ok for e in usable)
    reproduced = m > 0 and accepted > m / 2
    statement = (
        f"a_COP accepted by the posterior filter for {accepted}/{m} targets "
        f"({_fmt(accepted / m * 100 if m else math.nan, ' %')}); U_SIS(COP) < U_SIS(INIT) for {lower_u}/{m}, "
        f"F_E2LOG(COP) < F_E2LOG(INIT) for {lower_e}/{m}, COP run feasible for {ok}/{m}"
    )
    return Finding(
        "F4",
        CLAIMS["F4"],
        bool(reproduced),
        statement,
        {
            "targets": m,
            "accepted": int(accepted),
            "u_sis_lower": int(lower_u),
            "e2log_lower": int(lower_e),
            "cop_feasible": int(ok),
            "fraction_accepted": accepted / m if m else math.nan,
        },
    )


def _spread(stats, level: float) -> float:
    meds = [stats["tracking"].get(k, {}).get(f"{level:g}", {"median": math.nan})["median"] for k in PAPER_KINDS]
    if not all(math.isfinite(v) for v in meds):
        return math.nan
    return float((max(meds) - min(meds)) / np.mean(meds))


def _f5(entries, stats) -> Finding:
    levels = [lv for lv in stats["levels"] if lv > 0]
    if len(levels) < 2:
        return Finding("F5", CLAIMS["F5"], False, f"needs two perturbation levels > 0, evaluated: {levels}", {})
    lo, hi = levels[0], levels[-1]
    s_lo, s_hi = _spread(stats, lo), _spread(stats, hi)
    ok = math.isfinite(s_lo) and math.isfinite(s_hi) and s_hi < s_lo
    statement = (
        f"relative spread (max − min)/mean of the INIT, SIS, E2LOG, COP median errors: {_fmt(s_lo)} at "
        f"±{lo * 100:g} %, {_fmt(s_hi)} at ±{hi * 100:g} % ({'shrinks' if ok else 'does not shrink'})"
    )
    return Finding("F5", CLAIMS["F5"], bool(ok), statement, {f"{lo:g}": s_lo, f"{hi:g}": s_hi})


def findings(entries: Sequence[CampaignEntry]) -> list[Finding]:
    """F1-F5 (module docstring) measured on the finished targets; never raises on missing data
    (a finding that cannot be measured is not reproduced and says why)."""
    entries = list(entries)
    if not entries:
        return [Finding(k, c, False, "no finished targets") for k, c in CLAIMS.items()]
    stats = statistics(entries)
    return [_f1(entries), _f2(entries, stats), _f3(entries, stats), _f4(entries), _f5(entries, stats)]


# --------------------------------------------------------------------------------------------------
# HTML
# --------------------------------------------------------------------------------------------------
def _table(header: Sequence[str], rows: Sequence[Sequence], cls: str = "") -> str:
    esc = lambda v: html.escape(str(v))  # noqa: E731
    head = "".join(f"<th>{esc(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{esc(v)}</td>" for v in row) + "</tr>" for row in rows)
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def _setup_rows(result: CampaignResult) -> list[tuple[str, str]]:
    p = result.preset
    return [
        ("preset", f"{p.name}: {p.description}"),
        (
            "targets",
            f"{len(result.entries)}/{len(result.targets)} finished ({len(result.loaded)} loaded from the "
            f"store, {len(result.computed)} computed, {len(result.failures)} failed)",
        ),
        ("target box", f"x, y, z ~ U({list(p.trajectory.target_low)}, {list(p.trajectory.target_high)}) m, yaw 0"),
        (
            "seeds",
            f"targets {result.seed}, initial way-points {p.planning.seed}, perturbations "
            f"{p.evaluation.seed}, estimation {p.estimation.seed}",
        ),
        (
            "trajectory",
            f"T = {p.trajectory.duration_s:g} s, {p.trajectory.pieces} pieces, n_jc = {p.trajectory.n_jc}, "
            f"dt = {p.integrator.dt_s:g} s",
        ),
        (
            "planning",
            f"{p.planning.optimizer}, max_evals {p.planning.max_evals} (preconditioning "
            f"{p.planning.precondition_max_evals}), ρ = {p.planning.rho:g}",
        ),
        (
            "tracking",
            f"{p.evaluation.flights} flights per level, levels {[f'±{lv * 100:g} %' for lv in p.evaluation.levels]}, "
            f"{p.evaluation.distribution}",
        ),
        ("estimation", f"{p.estimation.runs} EKF runs, initial guesses ±{p.estimation.initial_spread * 100:g} %"),
        (
            "executor",
            f"Dask scheduler {result.scheduler}"
            if result.scheduler
            else (f"{result.workers} local processes" if result.workers else "in process"),
        ),
        ("wall time", f"{result.wall_time_s:.1f} s this run; {result.compute_time_s:.1f} s of target tasks in total"),
    ]


def _stat_tables(stats: dict) -> str:
    rows = []
    for k in stats["kinds"]:
        for lv in stats["levels"]:
            q = stats["tracking"][k][f"{lv:g}"]
            rows.append(
                (
                    plots.kind_label(k),
                    f"±{lv * 100:g} %",
                    _fmt(q["median"], "", 1e3, 4),
                    _fmt(q["q25"], "", 1e3, 4),
                    _fmt(q["q75"], "", 1e3, 4),
                    _fmt(q["iqr"], "", 1e3, 3),
                    q["n"],
                    q["nan"],
                )
            )
    tracking = _table(["kind", "level", "median [mm]", "q25 [mm]", "q75 [mm]", "IQR [mm]", "flights", "diverged"], rows)
    rows = []
    for k in stats["kinds"]:
        e = stats["estimation"][k]
        rows.append(
            (
                plots.kind_label(k),
                _fmt(e["kf"]["median"]),
                _fmt(e["kf"]["iqr"]),
                _fmt(e["km"]["median"]),
                _fmt(e["km"]["iqr"]),
                e["kf"]["n"],
                e["kf"]["nan"],
            )
        )
    est = _table(["kind", "median σ(kf)/kf", "IQR", "median σ(km)/km", "IQR", "runs", "failed"], rows)
    return (
        "<h2>Tracking error (pooled over targets and flights)</h2>"
        + tracking
        + "<h2>Estimation: final relative standard deviation (pooled over targets and runs)</h2>"
        + est
    )


def _target_table(result: CampaignResult) -> str:
    rows = []
    for e in result.entries:
        st = e.stages
        u = [_fmt(e.u_sis(st[k].F), "", 1.0, 4) if k in st else "–" for k in PAPER_KINDS]
        f2 = [_fmt(float(st[k].F[2]), "", 1.0, 4) if k in st else "–" for k in PAPER_KINDS]
        statuses = " ".join(f"{k}: {s.result.status}" for k, s in st.items() if not s.result.ok)
        rows.append(
            (
                e.index,
                ", ".join(f"{v:.3f}" for v in e.target[:3]),
                statuses or "all feasible",
                *u,
                *f2,
                "yes" if e.cop_accepted else "no",
                e.source,
                f"{e.wall_time_s:.1f}",
            )
        )
    for f in result.failures:
        rows.append(
            (
                f.index,
                ", ".join(f"{v:.3f}" for v in f.target[:3]),
                f"failed: {f.message}",
                *["–"] * 8,
                "–",
                "failed",
                "–",
            )
        )
    header = [
        "#",
        "target x, y, z [m]",
        "infeasible / failed stages",
        *(f"U_SIS {plots.kind_label(k)}" for k in PAPER_KINDS),
        *(f"F_E2LOG {plots.kind_label(k)}" for k in PAPER_KINDS),
        "COP accepted",
        "source",
        "time [s]",
    ]
    return "<h2>Targets</h2>" + _table(header, sorted(rows, key=lambda r: r[0]))


def _figures(entries: Sequence[CampaignEntry]) -> list[tuple[str, go.Figure]]:
    kinds, levels = _kinds(entries), _levels(entries)
    errors = {}
    for k in kinds:
        errors[k] = {}
        for lv in levels:
            x = pooled_tracking(entries, k, lv)
            errors[k][lv] = x[np.isfinite(x)]
    stds = {}
    for k in kinds:
        s = pooled_estimation(entries, k)
        stds[k] = s[np.all(np.isfinite(s), axis=1)]
    pareto = plots.pareto_figure(pareto_points(entries), np.zeros(3), np.ones(3), axes=("F_Pi", "F_E2LOG"))
    pareto.update_xaxes(title_text="normalised F_Π: (F − F^O)/(F^N − F^O) [–]")
    pareto.update_yaxes(title_text="normalised F_E2LOG: (F − F^O)/(F^N − F^O) [–]")
    return [
        (
            "Fig. 3: cost convergence (mean ± 1σ over targets, normalised by the initial cost)",
            plots.convergence_figure(convergence_histories(entries)),
        ),
        ("Fig. 4: positional mean integral error norm (all flights of all targets)", plots.tracking_box_figure(errors)),
        (
            "Fig. 5: final relative standard deviation of kf and km (all EKF runs of all targets)",
            plots.estimation_box_figure(stds),
        ),
        ("Pareto view: every computed point, normalised per target (utopia 0, nadir 1)", pareto),
    ]


def build_report(result: CampaignResult) -> str:
    """The campaign's self-contained HTML page: setup, findings F1-F5, statistics, targets, Figs. 3-5 and
    the Pareto scatter (:func:`cop_app.plots.figure_to_html`)."""
    entries = result.entries
    found = result.findings if result.findings else findings(entries)
    setup = "<h2>Setup</h2>" + _table(["", ""], _setup_rows(result), "setup")
    rows = [(f.id, f.claim, "yes" if f.reproduced else "no", f.statement) for f in found]
    finding_table = (
        "<h2>Findings of the paper, as measured</h2>"
        + _table(["", "paper's claim", "reproduced", "measured"], rows, "findings")
        + "<p>Decision rules: see <code>cop_app.report</code>. Statistics pool every flight (EKF run) of every "
        "finished target; diverged flights and failed runs are counted and left out. The Π- and Θ-optimal "
        "trajectories are shown for completeness and take no part in the findings.</p>"
    )
    tables = setup + finding_table
    if entries:
        tables += _stat_tables(statistics(entries))
    tables += _target_table(result)
    figs = _figures(entries) if entries else []
    return plots.figure_to_html(figs, f"COP campaign: {result.preset.name}", tables_html=tables)
