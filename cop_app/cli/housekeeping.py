"""``cop-app bench | store | presets``: speed figures, the result store's check, repair and export, the presets."""

from __future__ import annotations

from pathlib import Path

from cop_app.cli.common import CliError, check_out_file
from cop_app.config import available_presets, load_preset


def add_bench(sub) -> None:
    p = sub.add_parser("bench", help="measure speed against the SciPy baseline")
    p.add_argument("--preset", default="paper")
    p.add_argument("--json", help="also write the figures to this JSON file")
    p.add_argument("--quick", action="store_true", help="skip the whole-pipeline benchmarks")
    p.add_argument("--build", action="store_true", help="also time a first build in a fresh cache")
    p.set_defaults(func=cmd_bench)


def add_store(sub) -> None:
    p = sub.add_parser("store", help="check, repair or export a result store")
    p.add_argument("action", choices=("check", "repair", "export"))
    p.add_argument("store", nargs="?", help="store path (default: $COP_STUDIO_STORE or the user data dir)")
    p.add_argument("--out", help="export: the JSON file to write")
    p.set_defaults(func=cmd_store)


def add_presets(sub) -> None:
    p = sub.add_parser("presets", help="list the shipped presets")
    p.set_defaults(func=cmd_presets)


def cmd_bench(args) -> int:
    from cop_app.benchmark.bench import run_benchmarks

    return run_benchmarks(preset=args.preset, json_path=args.json, quick=args.quick, build=args.build)


def cmd_store(args) -> int:
    from cop_app.io.store import check_store, default_store_path, export_store, repair_store

    path = Path(args.store).expanduser() if args.store else default_store_path()
    if args.action == "export":
        if not args.out:
            raise CliError("--out: store export needs an output file (JSON)")
        report = export_store(path, check_out_file(args.out))
    elif args.action == "repair":
        report = repair_store(path)
    else:
        report = check_store(path)
    rows = ", ".join(f"{n} {t}" for t, n in report["rows"].items())
    print(
        f"{report['path']}: {'ok' if report['ok'] else 'DAMAGED'} (integrity: {report['integrity']}); readable: {rows}"
    )
    for table, problems in report["damaged"].items():
        for text in problems:
            print(f"  damaged {table}: {text}")
    if args.action == "repair":
        print(f"repaired: the readable rows are in {report['path']}; the damaged file is now {report['moved_to']}")
        return 0
    if args.action == "export":
        print(f"exported the readable rows to {report['out']}")
        return 0
    return 0 if report["ok"] else 1


def cmd_presets(args) -> int:
    for name in available_presets():
        p = load_preset(name)
        print(f"{name:12s} {p.description}")
    return 0
