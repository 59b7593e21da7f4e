"""Command-line interface: ``cop-app serve | plan | front | export | campaign | bench | presets | store``.

Every expected failure (a malformed preset, weights off the simplex, ρ out of range, a target
outside the box, an unusable output path, a damaged store, a bad host or a busy port) ends in a
one-line ``error: ...`` naming the field and the allowed range, and exit status 2 (with ``-v``, the
traceback before it). Any other exception is a bug: it propagates with its traceback (exit status 1). Every argument is checked before the result store is opened, so a refused command
leaves no file behind; a path that is not a COP Studio store is never written, moved or created.

One module per sub-command group, each with its parser (``add_<command>``) and its command
(``cmd_<command>``): :mod:`~cop_app.cli.plan`, :mod:`~cop_app.cli.front`, :mod:`~cop_app.cli.export`,
:mod:`~cop_app.cli.serve`, :mod:`~cop_app.cli.campaign`, :mod:`~cop_app.cli.housekeeping` (bench,
store, presets); what they share (argument checks, output files, progress, store, worker pool) is in
:mod:`~cop_app.cli.common`. ``python -m cop_app.cli`` runs :func:`main`.
"""

from __future__ import annotations

import argparse
import logging
import sys
import traceback

from cop_app.cli import campaign, export, front, housekeeping, plan, serve
from cop_app.cli.campaign import cmd_campaign
from cop_app.cli.common import CliError, Parser
from cop_app.cli.export import cmd_export
from cop_app.cli.front import cmd_front
from cop_app.cli.housekeeping import cmd_bench, cmd_presets, cmd_store
from cop_app.cli.plan import cmd_plan
from cop_app.cli.serve import cmd_serve
from cop_app.config import InputError

__all__ = [
    "CliError",
    "build_parser",
    "cmd_bench",
    "cmd_campaign",
    "cmd_export",
    "cmd_front",
    "cmd_plan",
    "cmd_presets",
    "cmd_serve",
    "cmd_store",
    "main",
]


def build_parser() -> argparse.ArgumentParser:
    """The ``cop-app`` argument parser: one sub-command each, built by its module's ``add_<command>``."""
    ap = Parser(prog="cop-app", description=__doc__.splitlines()[0])
    ap.add_argument("-v", "--verbose", action="store_true", help="log debug messages; tracebacks with errors")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=Parser)
    serve.add_serve(sub)
    plan.add_plan(sub)
    export.add_export(sub)
    front.add_front(sub)
    campaign.add_campaign(sub)
    housekeeping.add_bench(sub)
    housekeeping.add_store(sub)
    housekeeping.add_presets(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    from cop_app.io.store import StoreError

    try:
        return args.func(args)
    except (InputError, StoreError, OSError) as exc:  # what the user gave, or the machine: one line
        if args.verbose:
            traceback.print_exc()
        text = " ".join(str(exc).split()) or type(exc).__name__
        print(f"error: {text}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: finished stages are in the store", file=sys.stderr)
        return 130
