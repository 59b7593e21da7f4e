"""``cop-app campaign``: the paper's evaluation campaign with an HTML report."""

from __future__ import annotations

import os
from pathlib import Path

from cop_app.cli.common import CliError, add_common_options, open_store, preset_from_args
from cop_app.config import check_campaign_targets


def add_campaign(sub) -> None:
    p = sub.add_parser("campaign", help="the paper's evaluation campaign with an HTML report")
    add_common_options(p)
    p.add_argument("--targets", type=int, default=20, help="number of seeded targets (paper: 20; at most 1000)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--scheduler", help="Dask scheduler address tcp://HOST:PORT (default: local processes)")
    p.add_argument("--optimizer", choices=("gradient", "cobyla"))
    p.add_argument(
        "--cop-mode",
        choices=("paper", "constrained"),
        help="COP stage: paper (run, then the posterior filter) or constrained (the filter's conditions as constraints)",
    )
    p.add_argument(
        "--shared-init",
        action="store_true",
        help="one initial trajectory seed (planning.seed) for every target (default: one per target)",
    )
    p.add_argument("--out", default="campaign-out")
    p.set_defaults(func=cmd_campaign)


def cmd_campaign(args) -> int:
    from cop_app.evaluation.campaign import run_campaign_cli

    preset, _ = preset_from_args(args)
    targets = check_campaign_targets(args.targets, "--targets")
    out = Path(args.out).expanduser()
    if out.exists() and not out.is_dir():
        raise CliError(f"--out: {out} is a file; the campaign writes a folder (report.html, results.json, ...)")
    if not out.exists() and out.parent.exists() and not os.access(out.parent, os.W_OK | os.X_OK):
        raise CliError(f"--out: cannot create {out}: {out.parent} is not writable")
    if out.is_dir() and not os.access(out, os.W_OK | os.X_OK):
        raise CliError(f"--out: {out} is not writable")
    return run_campaign_cli(
        preset,
        targets,
        args.workers,
        args.scheduler,
        out,
        open_store(args),
        args.seed if args.seed is not None else 0,
        cop_mode=args.cop_mode,
        per_target_init=not args.shared_init,
    )
