"""``python -m cop_app.evaluation.campaign`` / ``cop-app campaign``: arguments, progress line, findings."""

from __future__ import annotations

import argparse
import logging
import sys
import traceback
from pathlib import Path

from cop_app.config import InputError, Preset, load_preset
from cop_app.evaluation.campaign.progress import ProgressLine
from cop_app.evaluation.campaign.runner import run_campaign
from cop_app.evaluation.campaign.targets import CampaignError
from cop_app.io.store import ResultStore, StoreError

log = logging.getLogger(__name__)


def run_campaign_cli(
    preset: Preset | str,
    targets: int = 20,
    workers: int = 2,
    scheduler: str | None = None,
    out: Path | str = Path("campaign-out"),
    store: ResultStore | None = None,
    seed: int = 0,
    *,
    optimizer: str | None = None,
    cop_mode: str | None = None,
    per_target_init: bool = True,
) -> int:
    """``cop-app campaign``: run with a progress line on stderr, print the findings; exit status.

    ``optimizer`` (``gradient``/``cobyla``) and ``cop_mode`` (``paper``/``constrained``) override the
    preset's ``planning.optimizer`` and ``planning.cop_mode``. Returns 0 when every target finished, 1
    when some failed (their errors are printed).
    """
    if isinstance(preset, str):
        preset = load_preset(preset)
    changes = {k: v for k, v in (("optimizer", optimizer), ("cop_mode", cop_mode)) if v is not None}
    if changes:
        preset = preset.with_changes(planning=changes)
    result = run_campaign(
        preset,
        targets=targets,
        seed=seed,
        workers=workers,
        scheduler=scheduler,
        out_dir=Path(out),
        store=store,
        progress=ProgressLine(sys.stderr),
        per_target_init=per_target_init,
    )
    p = preset.planning
    lines = [
        f"campaign {preset.name} ({p.optimizer}, COP mode {p.cop_mode}): {len(result.entries)}/{len(result.targets)} "
        f"targets ({len(result.loaded)} loaded, {len(result.computed)} computed, {len(result.failures)} failed) "
        f"in {result.wall_time_s:.1f} s",
    ]
    for f in result.findings:
        lines.append(f"  {f.id} {f.verdict.upper()}: {f.statement}")
    for fl in result.failures:
        lines.append(f"  target {fl.index} failed: {fl.message}")
    lines.append(f"report: {result.paths['report']}")
    sys.stdout.write("\n".join(lines) + "\n")
    return 0 if result.status == "complete" else 1


def _check_cli_arguments(args) -> None:
    """Bounds of ``--targets``/``--workers``/``--seed`` and an ``--out`` that is (or can be) a folder."""
    from cop_app.config import check_campaign_targets

    check_campaign_targets(args.targets, "--targets")
    if not 0 <= args.workers <= 64:
        raise CampaignError(f"--workers: {args.workers} is outside the allowed range [0, 64]")
    if not 0 <= args.seed <= 2**31 - 1:
        raise CampaignError(f"--seed: {args.seed} is outside the allowed range [0, 2147483647]")
    out = Path(args.out).expanduser()
    if out.exists() and not out.is_dir():
        raise CampaignError(f"--out: {out} is a file; the campaign writes a folder (report.html, results.json, ...)")
    if any(parent.exists() and not parent.is_dir() for parent in out.parents):
        raise CampaignError(f"--out: {out} is below a file")


def main(argv: list[str] | None = None) -> int:
    """``python -m cop_app.evaluation.campaign``: the same as ``cop-app campaign``."""
    ap = argparse.ArgumentParser(
        prog="python -m cop_app.evaluation.campaign", description="the paper's evaluation campaign"
    )
    ap.add_argument("--preset", default="demo", help="preset name in presets/ or a TOML path")
    ap.add_argument("--targets", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0, help="seed of the targets")
    ap.add_argument("--workers", type=int, default=2, help="local worker processes (0: in this process)")
    ap.add_argument("--scheduler", help="Dask scheduler address tcp://HOST:PORT")
    ap.add_argument("--out", default="campaign-out")
    ap.add_argument("--store", help="result store path (default: OUT/store.sqlite)")
    ap.add_argument("--optimizer", choices=("gradient", "cobyla"), help="override planning.optimizer")
    ap.add_argument("--cop-mode", choices=("paper", "constrained"), help="override planning.cop_mode")
    ap.add_argument(
        "--shared-init", action="store_true", help="one initial trajectory seed (planning.seed) for every target"
    )
    ap.add_argument("-v", "--verbose", action="store_true", help="log debug messages; tracebacks with errors")
    args = ap.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        _check_cli_arguments(args)  # every argument before the store is opened or anything runs
        store = ResultStore(args.store) if args.store else None
        try:
            return run_campaign_cli(
                args.preset,
                args.targets,
                args.workers,
                args.scheduler,
                args.out,
                store,
                args.seed,
                optimizer=args.optimizer,
                cop_mode=args.cop_mode,
                per_target_init=not args.shared_init,
            )
        finally:
            if store is not None:
                store.close()
    except (InputError, StoreError, OSError) as exc:  # PresetError, CampaignError, a damaged store, the disk
        if args.verbose:
            traceback.print_exc()
        sys.stderr.write(f"error: {exc}\n")
        return 2
