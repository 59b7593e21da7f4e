"""Markdown summary of a campaign's ``results.json``: findings with intervals, medians per kind.

Usage: ``python scripts/campaign_summary.py OUT/results.json [--title TEXT]`` (BENCHMARKS.md tables).
"""

from __future__ import annotations

import argparse
import json
import math
import sys

LABELS = {
    "init": "INIT",
    "pi": "Π-optimal",
    "theta": "Θ-optimal",
    "sis": "SIS",
    "e2log": "E2LOG",
    "cop": "COP (accepted)",
    "cop_rejected": "COP (rejected)",
}


def _g(x, scale=1.0, digits=3) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x * scale:.{digits}g}"


def summary(doc: dict, title: str = "") -> str:
    st = doc["statistics"]
    levels = [f"{lv:g}" for lv in st["levels"]]
    out = []
    if title:
        out.append(f"#### {title}\n")
    acc = sum(e["cop_accepted"] for e in doc["entries"])
    n = len(doc["entries"])
    with_cop = sum("cop" in e["statuses"] for e in doc["entries"])
    bad_init = [e["index"] for e in doc["entries"] if e["statuses"].get("init") == "infeasible"]
    out.append(
        f"{n}/{doc['targets']} targets, {doc['optimizer']}, COP mode {doc['cop_mode']}, wall time "
        f"{doc['wall_time_s']:.0f} s ({doc['wall_time_s'] / 60:.1f} min), a_COP accepted {acc}/{with_cop} "
        f"targets with a COP stage; infeasible INIT (plan ended): {len(bad_init)} {bad_init or ''}; "
        f"failures {len(doc['failures'])}.\n"
    )
    out.append("| finding | verdict | claims (estimate, 95 % CI, threshold: outcome) |")
    out.append("|---|---|---|")
    for f in doc["findings"]:
        claims = "; ".join(
            f"{c['name']}: {_g(c['estimate'])} [{_g(c['low'])}, {_g(c['high'])}] vs {_g(c['threshold'])}: {c['outcome']}"
            + (
                f" ({c['undefined_fraction']:.0%} of resamples undefined)"
                if c.get("undefined_fraction") and not (c["low"] is not None and math.isfinite(c["low"]))
                else ""
            )
            for c in f["claims"]
        )
        out.append(f"| {f['id']} | **{f['verdict']}** | {claims or f['statement']} |")
    out.append("")
    out.append(
        "| kind | targets | "
        + " | ".join(f"median error ±{float(lv) * 100:g} % [mm]" for lv in levels)
        + " | median σ(kf)/kf | median σ(km)/km |"
    )
    out.append("|---|---|" + "---|" * len(levels) + "---|---|")
    for k in st["kinds"]:
        tr = [_g(st["tracking"][k][lv]["median"], 1e3) for lv in levels]
        div = sum(st["tracking"][k][lv]["nan"] for lv in levels)
        est = st["estimation"][k]
        fail = est["km"]["nan"]
        row = [LABELS.get(k, k), str(st["targets"].get(k, ""))]
        row += tr
        row += [_g(est["kf"]["median"]), _g(est["km"]["median"]) + (f" ({fail} failed)" if fail else "")]
        if div:
            row[2] += f" ({div} diverged)"
        out.append("| " + " | ".join(row) + " |")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results")
    ap.add_argument("--title", default="")
    args = ap.parse_args(argv)
    with open(args.results) as f:
        doc = json.load(f)
    sys.stdout.write(summary(doc, args.title))
    return 0


if __name__ == "__main__":
    sys.exit(main())
