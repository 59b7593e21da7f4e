"""Smallest eigenvalue of the whole E2LOG Gramian against the (kf, km) block, per trajectory kind.

Plans one target (the preset's default target unless ``--target`` is given), then, for the INIT,
SIS, E2LOG and COP trajectories, sums the window Gramians along the nominal flight exactly as the
objective does (windows starting at k·Δt, k = 0 .. N/w − 1) and prints

* λ_min of the whole 15×15 Gramian in raw units,
* λ_min of the whole Gramian with the parameter rows and columns scaled by p_c (the relative
  scaling the objective uses for the block),
* λ_min of the scaled (kf, km) block (= −F_E2LOG, the project's objective).

Usage: ``python scripts/gramian_kinds.py [--preset paper] [--optimizer gradient|cobyla] [--json OUT]``
(README, deviation 3).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from cop_app.config import load_preset
from cop_app.core import observability
from cop_app.core.flight import get_flight
from cop_app.core.model import NP, NX
from cop_app.planning import pipeline

KINDS = ("init", "sis", "e2log", "cop")


def whole_gramian(preset, flight, z, start, target) -> np.ndarray:
    """(15, 15) raw-unit E2LOG Gramian of the nominal flight of ``z`` (the objective's windows)."""
    nom = flight.nominal(z, start, target)
    Z, U = nom["Z"], nom["U"]
    w = flight.structure.window_steps
    idx = list(range(0, preset.steps, w))
    W_fn = observability.window_gramian_function(preset.vehicle, preset.metrics)
    p = preset.vehicle.p_nominal
    W = np.zeros((NX + NP, NX + NP))
    for k in idx:
        W += np.asarray(W_fn(Z[:NX, k], U[:, k], p))
    return W


def measure(preset_name: str, optimizer: str | None) -> dict:
    preset = load_preset(preset_name)
    result = pipeline.plan(preset, method=optimizer)
    flight = get_flight(result.preset)
    p_c = np.asarray(result.preset.vehicle.p_nominal, float)
    scale = np.concatenate([np.ones(NX), p_c])
    out = {
        "preset": preset_name,
        "target": result.target.tolist(),
        "windows": len(range(0, result.preset.steps, flight.structure.window_steps)),
        "kinds": {},
    }
    for kind in KINDS:
        st = result.stages[kind]
        W = whole_gramian(result.preset, flight, st.z, result.start, result.target)
        Ws = W * np.outer(scale, scale)
        out["kinds"][kind] = {
            "status": st.result.status,
            "accepted": bool(st.accepted),
            "lambda_min_whole_raw": float(np.linalg.eigvalsh(W)[0]),
            "lambda_min_whole_scaled": float(np.linalg.eigvalsh(Ws)[0]),
            "lambda_min_block_scaled": float(np.linalg.eigvalsh(Ws[NX:, NX:])[0]),
            "minus_F_E2LOG": float(-st.F[2]),
        }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--optimizer", choices=("gradient", "cobyla"))
    ap.add_argument("--json", help="also write the numbers to this file")
    args = ap.parse_args(argv)
    out = measure(args.preset, args.optimizer)
    lines = [f"preset {out['preset']}, target {out['target']}, {out['windows']} windows"]
    lines.append(f"{'kind':6s} {'whole raw':>12s} {'whole scaled':>13s} {'block scaled':>13s} {'-F_E2LOG':>10s}")
    for k, v in out["kinds"].items():
        lines.append(
            f"{k:6s} {v['lambda_min_whole_raw']:12.4g} {v['lambda_min_whole_scaled']:13.4g} "
            f"{v['lambda_min_block_scaled']:13.4g} {v['minus_F_E2LOG']:10.4g}  ({v['status']})"
        )
    sys.stdout.write("\n".join(lines) + "\n")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
