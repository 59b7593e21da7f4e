"""``cop-app serve``: the dashboard in the browser, every option checked before anything starts."""

from __future__ import annotations

from pathlib import Path

from cop_app.cli.common import WORKERS_RANGE, check_int
from cop_app.config import load_preset


def add_serve(sub) -> None:
    p = sub.add_parser("serve", help="the dashboard in the browser")
    p.add_argument("--preset", default="demo")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1, loopback only)")
    p.add_argument("--port", type=int, default=8080, help="TCP port in [1, 65535] (default 8080); refused if in use")
    p.add_argument("--port-auto", action="store_true", help="if --port is in use, take the next free port")
    p.add_argument(
        "--token", action="store_true", help="require a random per-run token, printed in the URL (shared machines)"
    )
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--store")
    p.set_defaults(func=cmd_serve)


def cmd_serve(args) -> int:
    from cop_app.app.access import check_bind  # light: the address is checked before viser is imported
    from cop_app.io.store import check_store_path, default_store_path

    check_int(args.workers, "--workers", *WORKERS_RANGE)
    check_bind(args.host, args.port, port_auto=args.port_auto)  # fails fast: nothing is started
    load_preset(args.preset)  # validate before starting anything
    check_store_path(Path(args.store).expanduser() if args.store else default_store_path())
    from cop_app.app.server import serve

    serve(
        **{name: getattr(args, name) for name in ("preset", "host", "port", "workers", "store", "token", "port_auto")}
    )
    return 0
