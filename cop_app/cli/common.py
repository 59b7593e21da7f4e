"""What every ``cop-app`` sub-command shares: one-line argument errors, checked output files written
atomically, the progress line, the preset and target from the options, the store and the worker pool."""

from __future__ import annotations

import argparse
import math
import multiprocessing
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from cop_app.config import InputError, PresetError, load_preset
from cop_app.vocabulary import STAGES

KINDS = STAGES
SEED_RANGE = (0, 2**31 - 1)
WORKERS_RANGE = (1, 64)
POINT_ID_MAX = 2**63 - 1
"""SQLite integer ids are signed 64-bit."""


class CliError(InputError):
    """A command-line argument is invalid (one-line message naming the option)."""


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``error: cop-app plan: argument --workers: ...``), exit 2."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"error: {self.prog}: {message} (see {self.prog} --help)\n")


def check_int(value, name: str, lo: int, hi: int) -> int:
    if not lo <= value <= hi:
        raise CliError(f"{name}: {value} is outside the allowed range [{lo}, {hi}]")
    return value


def check_out_file(path: str | Path, name: str = "--out") -> Path:
    """An output file we can create or replace: its folder exists and is writable, it is not a folder.

    Checked before any work (a plan may take minutes); a temporary file is created and removed.
    """
    out = Path(path).expanduser()
    if out.is_dir():
        raise CliError(f"{name}: {out} is a folder; give a file name")
    if out.exists() and not out.is_file():
        raise CliError(f"{name}: {out} is not a regular file")
    parent = out.parent
    if not parent.exists():
        raise CliError(f"{name}: the folder {parent} does not exist")
    if not parent.is_dir():
        raise CliError(f"{name}: {parent} is a file, not a folder")
    try:
        with tempfile.NamedTemporaryFile(dir=parent, prefix=f".{out.name}.", delete=True):
            pass
    except OSError as exc:
        raise CliError(f"{name}: cannot write in {parent}: {exc.strerror or exc}") from None
    return out


def write_file(out: Path, data: bytes, name: str = "--out") -> None:
    """Write ``data`` atomically (a temporary file in the same folder, then a rename)."""
    tmp = None
    try:
        with tempfile.NamedTemporaryFile(dir=out.parent, prefix=f".{out.name}.", delete=False) as f:
            tmp = Path(f.name)
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, out)
    except OSError as exc:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
        raise CliError(f"{name}: cannot write {out}: {exc.strerror or exc}") from None


class Progress:
    """One status line on stderr: stage, evaluation, cost."""

    def __init__(self, stream=sys.stderr):
        self.stream = stream
        self.last = 0.0
        self.interactive = stream.isatty()

    def __call__(self, stage: str, evaluation: int, cost: float) -> None:
        if evaluation < 0:
            self.stream.write(f"\r  {stage:6s} done (cost {cost:.6g})".ljust(60) + "\n")
            self.stream.flush()
            return
        now = time.monotonic()
        if self.interactive and now - self.last > 0.1:
            self.stream.write(f"\r  {stage:6s} evaluation {evaluation:4d}  cost {cost:.6g}".ljust(60))
            self.stream.flush()
            self.last = now


def preset_from_args(args) -> tuple:
    if getattr(args, "seed", None) is not None:
        check_int(args.seed, "--seed", *SEED_RANGE)
    if getattr(args, "workers", None) is not None:
        check_int(args.workers, "--workers", *(0 if args.command == "campaign" else 1, WORKERS_RANGE[1]))
    preset = load_preset(args.preset)
    if getattr(args, "seed", None) is not None:
        preset = preset.with_changes(trajectory={"target_seed": args.seed}, planning={"seed": args.seed})
    if getattr(args, "optimizer", None):
        preset = preset.with_changes(planning={"optimizer": args.optimizer})
    target = None
    if getattr(args, "target", None):
        if len(args.target) not in (3, 4):
            raise PresetError("--target: expected X Y Z [YAW]")
        if not all(math.isfinite(v) for v in args.target):
            raise PresetError(f"--target: expected finite numbers, got {args.target}")
        target = np.array(args.target + ([0.0] if len(args.target) == 3 else []), dtype=float)
    return preset, target


def open_store(args):
    from cop_app.io.store import ResultStore

    if getattr(args, "no_store", False):
        return None
    return ResultStore(args.store)


def process_pool(workers: int):
    from cop_app.lifetime import die_with_parent

    if workers <= 1:
        return None
    return ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=die_with_parent,  # no worker outlives a killed cop-app
        initargs=(os.getpid(),),
    )


def add_common_options(p, store: bool = True) -> None:
    """The options every planning command takes: preset, seed, target and (``store``) the store."""
    p.add_argument("--preset", default="demo", help="preset name in presets/ or a TOML path (default: demo)")
    p.add_argument("--seed", type=int, help="seed of the random target and of the initial way-points")
    p.add_argument("--target", type=float, nargs="+", metavar="V", help="target X Y Z [YAW] (m, rad)")
    if store:
        p.add_argument("--store", help="result store path (default: $COP_STUDIO_STORE or the user data dir)")
        p.add_argument("--no-store", action="store_true", help="do not read or write the result store")
