"""The *Computed points* folder: the points table (HTML), its CSV, delete."""

from __future__ import annotations

import csv
import html
import io

import numpy as np
import viser

from cop_app.app.controller import Studio
from cop_app.app.panels.common import (
    Panel,
    _short,
)
from cop_app.app.state import AppState, infeasible_reason
from cop_app.evaluation import plots
from cop_app.planning import tchebycheff as tch
from cop_app.planning.optimize import STATUS_OK
from cop_app.planning.pipeline import SINGLE_STAGES

ENVELOPE_COLUMNS = (
    (
        "tracking_error_max_m",
        "track. err. [m]",
        "largest distance between the nominal closed-loop flight and its reference",
    ),
    ("box_margin_m", "box margin [m]", "smallest distance inside the admissible box (negative: outside)"),
    ("speed_max_m_s", "speed [m/s]", "peak speed of flight and reference"),
    ("tilt_max_deg", "tilt [°]", "peak tilt of the body z axis from vertical"),
)


def points_rows(s: AppState) -> list[dict]:
    """One row per known trajectory: name, weights, ρ, F, posterior filter, status, envelope, why unusable."""
    rows = []
    for n in s.names():
        st = s.result_of(n)
        w = st.weights
        if w is None and n in SINGLE_STAGES:
            w = tuple(np.eye(3)[SINGLE_STAGES.index(n)])
        rows.append(
            {
                "name": n,
                "label": plots.kind_label(n),
                "id": st.point_id,
                "weights": w,
                "rho": st.rho,
                "F": st.F,
                "accepted": st.accepted if (n == "cop" or n.startswith("point-")) else None,
                "status": st.result.status,
                "envelope": dict(getattr(st.result, "envelope", None) or {}),
                "infeasible": infeasible_reason(st),
            }
        )
    return rows


OK_STATUSES = STATUS_OK
"""Statuses of a usable result (the optimiser's own list)."""

TABLE_STYLE = (
    "<style>.cop-points{border-collapse:collapse;font-size:0.7em;width:100%}"
    ".cop-points th,.cop-points td{padding:2px 3px;border-bottom:1px solid #e3e3e3;text-align:right;white-space:nowrap}"
    ".cop-points th{font-weight:600;vertical-align:bottom;white-space:normal}"
    ".cop-points th:nth-child(2),.cop-points td:nth-child(2){text-align:left}"
    ".cop-points tr.sel td{background:#eaf3fb;font-weight:600}"
    ".cop-points tr.bad td{color:#999}.cop-wrap{overflow-x:auto}</style>"
)
HEADERS = (
    ("", ""),
    ("trajectory", "stage or user point (id)"),
    ("w", "weights w_Π/w_Θ/w_E2LOG of the utility [–]"),
    ("ρ", "augmentation of the utility [–]"),
    ("F_Π [m·s]", "tracking sensitivity"),
    ("F_Θ [(rev/s)²·s]", "input sensitivity"),
    ("F_E2LOG [–]", "−λ_min of the observability Gramian"),
    ("filter", "posterior filter: ✓ better than INIT in U_SIS and F_E2LOG, ✗ not"),
)


def points_html(s: AppState) -> str:
    """The computed points as a compact HTML table (selected row highlighted, ▶)."""
    rows = points_rows(s)
    if not rows:
        return '<div class="cop-points-panel"><i>No trajectories yet: press Plan.</i></div>'
    has_env = any(r["envelope"] for r in rows)
    headers = list(HEADERS) + ([(label, hint) for _, label, hint in ENVELOPE_COLUMNS] if has_env else [])
    head = "".join(f'<th title="{html.escape(hint)}">{html.escape(h)}</th>' for h, hint in headers)
    body = []
    usable = [i for i, r in enumerate(rows) if r["status"] in OK_STATUSES and not r["infeasible"]]
    doms = dict(zip(usable, tch.dominators([rows[i]["F"] for i in usable]), strict=True))
    for i, r in enumerate(rows):
        w = "–" if r["weights"] is None else "/".join(f"{v:.2f}" for v in r["weights"])
        rho = "–" if r["rho"] is None else _short(r["rho"])
        filt = "–" if r["accepted"] is None else ("✓" if r["accepted"] else "✗")
        selected = r["name"] == s.selected
        label = html.escape(r["label"])
        warn = ""
        if r["infeasible"]:
            warn = f' <span class="bad" title="{html.escape(r["infeasible"])}">⚠ {html.escape(r["status"])}</span>'
        elif r["status"] not in OK_STATUSES:
            warn = f' <span title="{html.escape(r["status"])}">⚠ {html.escape(r["status"])}</span>'
        if doms.get(i):
            by = ", ".join(rows[usable[a]]["label"] for a in doms[i])
            warn += f' <span class="dom" title="dominated by {html.escape(by)}">⊘</span>'
        colour = plots.kind_color(r["name"])
        cells = [w, rho, *(_short(v) for v in r["F"]), filt]
        if has_env:
            cells += [_short(r["envelope"].get(key)) for key, _, _ in ENVELOPE_COLUMNS]
        tds = (
            f"<td>{'▶' if selected else ''}</td>"
            f'<td style="border-left:4px solid {colour}">{label}{warn}</td>' + "".join(f"<td>{c}</td>" for c in cells)
        )
        cls = " ".join(c for c in ("sel" if selected else "", "bad" if r["infeasible"] else "") if c)
        body.append(f'<tr class="{cls}">{tds}</tr>')
    notes = [html.escape(f"{r['label']}: {r['infeasible']}") for r in rows if r["infeasible"]]
    note = ("<div style='font-size:0.75em;color:#a33'>⚠ not usable: " + "; ".join(notes) + "</div>") if notes else ""
    return (
        f'{TABLE_STYLE}<div class="cop-wrap cop-points-panel"><table class="cop-points"><thead><tr>{head}</tr></thead>'
        f"<tbody>{''.join(body)}</tbody></table></div>{note}"
    )


def points_csv(s: AppState) -> str:
    """The points table as CSV: one row per trajectory, objectives and envelope with units in the header."""
    rows = points_rows(s)
    env_keys = sorted({k for r in rows for k in r["envelope"]})
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(
        [
            "name",
            "label",
            "point_id",
            "w_pi",
            "w_theta",
            "w_e2log",
            "rho",
            "F_pi_m_s",
            "F_theta_rev2_s",
            "F_e2log",
            "filter_accepted",
            "dominated_by",
            "status",
            "unusable_reason",
            *env_keys,
        ]
    )
    usable = [i for i, r in enumerate(rows) if r["status"] in OK_STATUSES and not r["infeasible"]]
    doms = dict(zip(usable, tch.dominators([rows[i]["F"] for i in usable]), strict=True))
    for i, r in enumerate(rows):
        w = r["weights"] if r["weights"] is not None else (None, None, None)
        writer.writerow(
            [
                r["name"],
                r["label"],
                "" if r["id"] is None else r["id"],
                *("" if v is None else repr(float(v)) for v in w),
                "" if r["rho"] is None else repr(float(r["rho"])),
                *(repr(float(v)) for v in r["F"]),
                "" if r["accepted"] is None else int(bool(r["accepted"])),
                ";".join(rows[usable[a]]["name"] for a in doms.get(i, [])),
                r["status"],
                r["infeasible"],
                *("" if r["envelope"].get(k) is None else repr(float(r["envelope"][k])) for k in env_keys),
            ]
        )
    return buf.getvalue()


def filter_note(s: AppState) -> str:
    """What the ✗ and ⊘ marks of the current points mean, and what to do when every point has them."""
    rows = [r for r in points_rows(s) if r["accepted"] is not None]
    if not rows:
        return ""
    rejected = [r for r in rows if not r["accepted"]]
    if len(rejected) < len(rows):
        return ""
    return (
        "ℹ️ Every COP-type point here is **✗**: none beats INIT in both U_SIS (tracking sensitivity) "
        "*and* F_E2LOG (observability). The trajectories still exist and can be flown and compared; the "
        "filter only says that INIT is as good on one of the two. Try weights nearer the corners "
        "(e.g. w_E2LOG 0.6), a longer flight (the paper preset), or another target."
    )


def populate_points_panel(server: viser.ViserServer, state: AppState, studio: Studio) -> Panel:
    """The computed points (w, ρ, objectives, posterior filter, envelope) as a table; delete, CSV."""
    with server.gui.add_folder("Computed points"):
        table = server.gui.add_html("")  # first, so its rows are above the fold at 1280x800
        server.gui.add_markdown(
            "Select with **Trajectory** (top) or a click on a sphere of the 3-D Pareto inset. "
            "**✗**: rejected by the posterior filter; **⊘**: another point is better in all three objectives "
            "(hover it); **⚠**: infeasible, never exported. Hover a header for its meaning; About explains more."
        )
        note = server.gui.add_markdown("")
        delete = server.gui.add_button(
            "Delete selected point", color="red", hint="Remove the selected user point from the store (stages stay)"
        )
        download = server.gui.add_button("Download points CSV", hint="The table above as a CSV file (full precision)")

    @delete.on_click
    def _(event) -> None:
        with studio.state.lock:
            name = studio.state.selected
        if name and name.startswith("point-"):
            studio.delete_point(name)

    @download.on_click
    def _(event) -> None:
        client = event.client
        if client is None:
            return
        with studio.state.lock:
            text, name = points_csv(studio.state), studio.state.preset_name
        client.send_file_download(f"cop-points-{name}.csv", text.encode(), save_immediately=True)

    def draw() -> None:
        with studio.state.lock:
            text = points_html(studio.state)
            extra = filter_note(studio.state)
            can_delete = bool(studio.state.selected and studio.state.selected.startswith("point-"))
        table.content = text
        note.content = extra
        if delete.disabled == can_delete:
            delete.disabled = not can_delete

    return Panel(
        "points",
        frozenset({"points", "selection", "problem"}),
        draw,
        {"table": table, "note": note, "delete": delete, "download": download},
    )
