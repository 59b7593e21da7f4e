r"""The campaign's self-contained HTML report (paper Sec. IV): setup, findings F1-F5 with their rules and
intervals, the statistics tables, the per-target table and the figures (Figs. 3-5, the Pareto points).

The findings it shows are :mod:`cop_app.evaluation.findings`, their verdicts
:mod:`cop_app.evaluation.claims`, the statistics and figure data :mod:`cop_app.evaluation.pooled`.
"""

from __future__ import annotations

import html
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import plotly.graph_objects as go

from cop_app.evaluation import plots
from cop_app.evaluation.claims import (
    BOOTSTRAP_SEED,
    CONFIDENCE,
    N_RESAMPLES,
    VERDICT_RULE,
)
from cop_app.evaluation.findings import findings, fmt_value
from cop_app.evaluation.pooled import (
    COP_REJECTED,
    PAPER_KINDS,
    convergence_histories,
    kind_label,
    kinds_present,
    levels_of,
    pareto_points,
    per_target_rows,
    pooled_estimation,
    pooled_tracking,
    statistics,
)

__all__ = ["build_report"]

if TYPE_CHECKING:
    from cop_app.config import Preset
    from cop_app.evaluation.campaign.results import CampaignEntry, CampaignResult


def _table(header: Sequence[str], rows: Sequence[Sequence], cls: str = "") -> str:
    esc = lambda v: html.escape(str(v))  # noqa: E731
    head = "".join(f"<th>{esc(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{esc(v)}</td>" for v in row) + "</tr>" for row in rows)
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def _setup_rows(result: CampaignResult) -> list[tuple[str, str]]:
    """The setup table: the targets and seeds, the methods and their settings, how the campaign ran."""
    return [*_target_rows(result), *_method_rows(result.preset), *_run_rows(result)]


def _target_rows(result: CampaignResult) -> list[tuple[str, str]]:
    p, pl = result.preset, result.preset.planning
    init_seeds = (
        "per target: init_seed(targets seed, index) (recorded per target)"
        if result.per_target_init
        else f"{pl.seed} for every target"
    )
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
            f"targets {result.seed}, initial way-points {init_seeds}, perturbations "
            f"{p.evaluation.seed}, estimation {p.estimation.seed}",
        ),
    ]


def _method_rows(p: Preset) -> list[tuple[str, str]]:
    pl = p.planning
    precondition = getattr(pl, "precondition_method", None)
    return [
        (
            "trajectory",
            f"T = {p.trajectory.duration_s:g} s, {p.trajectory.pieces} pieces, n_jc = {p.trajectory.n_jc}, "
            f"dt = {p.integrator.dt_s:g} s",
        ),
        (
            "planning",
            f"{pl.optimizer}, max_evals {pl.max_evals} (preconditioning {pl.precondition_max_evals}"
            + (f", method {precondition}" if precondition else "")
            + f"), ρ = {pl.rho:g}, COP mode {pl.cop_mode}, posterior filter: at least "
            f"{pl.filter_min_improvement:.3g} relative improvement in U_SIS and F_E2LOG",
        ),
        (
            "tracking",
            f"{p.evaluation.flights} flights per level, levels {[f'±{lv * 100:g} %' for lv in p.evaluation.levels]}, "
            f"{p.evaluation.distribution}",
        ),
        ("estimation", f"{p.estimation.runs} EKF runs, initial guesses ±{p.estimation.initial_spread * 100:g} %"),
        (
            "intervals",
            f"{CONFIDENCE:.0%} percentile bootstrap over targets, {N_RESAMPLES} resamples, seed {BOOTSTRAP_SEED}",
        ),
    ]


def _run_rows(result: CampaignResult) -> list[tuple[str, str]]:
    return [
        (
            "executor",
            f"Dask scheduler {result.scheduler}"
            if result.scheduler
            else (f"{result.workers} local processes" if result.workers else "in process"),
        ),
        ("wall time", f"{result.wall_time_s:.1f} s this run; {result.compute_time_s:.1f} s of target tasks in total"),
    ]


def _stat_tables(stats: dict) -> str:
    rows: list[tuple] = []
    for k in stats["kinds"]:
        for lv in stats["levels"]:
            q = stats["tracking"][k][f"{lv:g}"]
            rows.append(
                (
                    kind_label(k),
                    stats["targets"].get(k, 0),
                    f"±{lv * 100:g} %",
                    fmt_value(q["median"], "", 1e3, 4),
                    fmt_value(q["q25"], "", 1e3, 4),
                    fmt_value(q["q75"], "", 1e3, 4),
                    fmt_value(q["iqr"], "", 1e3, 3),
                    q["n"],
                    q["nan"],
                )
            )
    tracking = _table(
        ["kind", "targets", "level", "median [mm]", "q25 [mm]", "q75 [mm]", "IQR [mm]", "flights", "diverged"], rows
    )
    rows = []  # the estimation table
    for k in stats["kinds"]:
        e = stats["estimation"][k]
        rows.append(
            (
                kind_label(k),
                stats["targets"].get(k, 0),
                fmt_value(e["kf"]["median"]),
                fmt_value(e["kf"]["iqr"]),
                fmt_value(e["km"]["median"]),
                fmt_value(e["km"]["iqr"]),
                e["kf"]["n"],
                e["kf"]["nan"],
            )
        )
    est = _table(["kind", "targets", "median σ(kf)/kf", "IQR", "median σ(km)/km", "IQR", "runs", "failed"], rows)
    note = (
        "<p>COP: the targets whose a_COP the posterior filter accepted; COP (rejected): the others, "
        "evaluated but never part of COP's numbers or of the findings.</p>"
    )
    return (
        "<h2>Tracking error (pooled over targets and flights)</h2>"
        + tracking
        + "<h2>Estimation: final relative standard deviation (pooled over targets and runs)</h2>"
        + est
        + note
    )


def _pct(x: float) -> str:
    return "–" if not math.isfinite(x) else f"{x * 100:+.2f} %"


def _target_table(result: CampaignResult) -> str:
    entries = result.entries
    levels = levels_of(entries)
    per = {r["index"]: r for r in per_target_rows(entries)}
    rows: list[tuple] = [_target_row(e, per[e.index], levels) for e in entries]
    width = 4 + 2 * len(PAPER_KINDS) + 7 + len(levels) * len(PAPER_KINDS) + len(PAPER_KINDS) + 2
    for f in result.failures:
        row = [f.index, ", ".join(f"{v:.3f}" for v in f.target[:3]), "–", f"failed: {f.message}"]
        rows.append((*row, *["–"] * (width - len(row) - 2), "failed", "–"))
    note = (
        "<p>COP columns show a_COP whether accepted or not (COP accepted: the posterior filter's verdict). "
        "ΔU_SIS and ΔF_E2LOG: change against INIT relative to INIT's |value| (negative: better). "
        "‖x_COP − x_INIT‖: distance in the optimiser's variables scaled to [0, 1] over the admissible box "
        "(box diagonal √51 ≈ 7.1 on the paper preset); iterate: which evaluation of the COP run holds a_COP.</p>"
    )
    table = _table(_target_header(levels), sorted(rows, key=lambda r: r[0]), "targets")
    return "<h2>Targets</h2>" + table + note


def _target_row(e: CampaignEntry, r: dict, levels: Sequence[float]) -> tuple:
    """One finished target's row of the targets table (``r``: its :func:`per_target_rows` entry)."""
    st = e.stages
    u = [fmt_value(e.u_sis(st[k].F), "", 1.0, 4) if k in st else "–" for k in PAPER_KINDS]
    f2 = [fmt_value(float(st[k].F[2]), "", 1.0, 4) if k in st else "–" for k in PAPER_KINDS]
    tr = [
        fmt_value(r["tracking_median_m"].get(k, {}).get(f"{lv:g}", math.nan), "", 1e3, 3)
        for lv in levels
        for k in PAPER_KINDS
    ]
    km = [fmt_value(r["estimation_median_rel_std"].get(k, [math.nan, math.nan])[1]) for k in PAPER_KINDS]
    statuses = " ".join(f"{k}: {s.result.status}" for k, s in st.items() if not s.result.ok)
    return (
        e.index,
        ", ".join(f"{v:.3f}" for v in e.target[:3]),
        "–" if e.init_seed is None else e.init_seed,
        statuses or "all feasible",
        *u,
        *f2,
        "yes" if e.cop_accepted else "no",
        _pct(r["cop_u_sis_change"]),
        _pct(r["cop_e2log_change"]),
        fmt_value(r["cop_scaled_distance"], "", 1.0, 3),
        f"{r['cop_iterate']}/{r['cop_evaluations']}" if r["cop_iterate"] is not None else "–",
        "yes" if r["sis_raised_e2log"] else "no",
        "yes" if r["e2log_raised_u_sis"] else "no",
        *tr,
        *km,
        e.source,
        f"{e.wall_time_s:.1f}",
    )


def _target_header(levels: Sequence[float]) -> list[str]:
    return [
        "#",
        "target x, y, z [m]",
        "INIT seed",
        "infeasible / failed stages",
        *(f"U_SIS {kind_label(k)}" for k in PAPER_KINDS),
        *(f"F_E2LOG {kind_label(k)}" for k in PAPER_KINDS),
        "COP accepted",
        "COP ΔU_SIS",
        "COP ΔF_E2LOG (of |INIT|)",
        "‖x_COP − x_INIT‖ (scaled)",
        "COP iterate / evaluations",
        "F1: SIS raised F_E2LOG",
        "F1: E2LOG raised U_SIS",
        *(f"median error {kind_label(k)} ±{lv * 100:g} % [mm]" for lv in levels for k in PAPER_KINDS),
        *(f"median σ(km)/km {kind_label(k)}" for k in PAPER_KINDS),
        "source",
        "time [s]",
    ]


REJECTED_STYLE = {"marker": {"color": "#98df8a", "symbol": "x", "size": 4}, "fillcolor": "rgba(255,255,255,0)"}
"""Box style of the rejected a_COP: hollow, light green, cross markers (COP is filled green)."""


def _figures(entries: Sequence[CampaignEntry]) -> list[tuple[str, go.Figure]]:
    kinds, levels = kinds_present(entries), levels_of(entries)
    name = lambda k: kind_label(k) if k == COP_REJECTED else k  # noqa: E731  (plots label the known kinds)
    errors: dict[str, dict] = {}
    for k in kinds:
        errors[name(k)] = {}
        for lv in levels:
            x = pooled_tracking(entries, k, lv)
            errors[name(k)][lv] = x[np.isfinite(x)]
    stds = {}
    for k in kinds:
        s = pooled_estimation(entries, k)
        stds[name(k)] = s[np.all(np.isfinite(s), axis=1)]
    tracking = plots.tracking_box_figure(errors)
    estimation = plots.estimation_box_figure(stds)
    for fig in (tracking, estimation):
        fig.update_traces(selector={"name": kind_label(COP_REJECTED)}, line={"color": "#2ca02c"}, **REJECTED_STYLE)
    pareto = plots.pareto_figure(pareto_points(entries), np.zeros(3), np.ones(3), axes=("F_Pi", "F_E2LOG"))
    pareto.update_traces(selector={"name": kind_label(COP_REJECTED)}, marker={"color": "#98df8a", "symbol": "x"})
    pareto.update_xaxes(title_text="normalised F_Π: (F − F^O)/(F^N − F^O) [–]")
    pareto.update_yaxes(title_text="normalised F_E2LOG: (F − F^O)/(F^N − F^O) [–]")
    return [
        (
            "Fig. 3: cost convergence (mean ± 1σ over targets, normalised by the initial cost)",
            plots.convergence_figure(convergence_histories(entries)),
        ),
        (
            "Fig. 4: positional mean integral error norm (all flights of all targets; COP accepted filled, "
            "COP (rejected) hollow)",
            tracking,
        ),
        (
            "Fig. 5: final relative standard deviation of kf and km (all EKF runs of all targets; COP accepted "
            "filled, COP (rejected) hollow)",
            estimation,
        ),
        ("Pareto view: every computed point, normalised per target (utopia 0, nadir 1)", pareto),
    ]


def build_report(result: CampaignResult) -> str:
    """The campaign's self-contained HTML page: setup, findings F1-F5 with their rules and intervals,
    statistics, the per-target table, Figs. 3-5 and the Pareto scatter (:func:`cop_app.evaluation.plots.figure_to_html`)."""
    entries = result.entries
    found = result.findings if result.findings else findings(entries)
    setup = "<h2>Setup</h2>" + _table(["", ""], _setup_rows(result), "setup")
    rows = [(f.id, f.claim, f.verdict or ("yes" if f.reproduced else "no"), f.rule, f.statement) for f in found]
    finding_table = (
        "<h2>Findings of the paper, as measured</h2>"
        + _table(["", "paper's claim", "verdict", "verdict rule", "measured"], rows, "findings")
        + f"<p>Rule of every verdict: {html.escape(VERDICT_RULE)}. Statistics pool every flight (EKF run) of every "
        "finished target; diverged flights and failed runs are counted and left out. COP means the accepted "
        "a_COP only. The Π- and Θ-optimal trajectories are shown for completeness and take no part in the "
        "findings.</p>"
    )
    tables = setup + finding_table
    if entries:
        tables += _stat_tables(statistics(entries))
    tables += _target_table(result)
    figs = _figures(entries) if entries else []
    return plots.figure_to_html(figs, f"COP campaign: {result.preset.name}", tables_html=tables)
