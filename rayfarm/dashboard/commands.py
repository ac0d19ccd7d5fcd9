"""``rayfarm dashboard``: serve the dashboard, its JSON API and ``/metrics`` with uvicorn."""

import os

DEFAULT_HOST = "127.0.0.1"  # nobody else's browser, unless asked
DEFAULT_PORT = 8470
TOKEN_ENV = "RAYFARM_DASHBOARD_TOKEN"


def register(subparsers) -> None:
    """Add ``dashboard``."""
    from rayfarm.scheduler.commands import _redis_arg

    p = subparsers.add_parser("dashboard", help="web dashboard, JSON API and Prometheus /metrics")
    _redis_arg(p)
    p.add_argument("--host", default=DEFAULT_HOST, help=f"address to bind (default {DEFAULT_HOST})")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"port (default {DEFAULT_PORT})")
    p.add_argument("--token", default=os.environ.get(TOKEN_ENV), metavar="T",
                   help=f"bearer token the actions (cancel, retry, priority) need (default ${TOKEN_ENV}); "
                        "without one they are refused; prefer the variable, argv shows in `ps`")
    p.set_defaults(func=cmd_dashboard)


def cmd_dashboard(args) -> int:
    """Serve until interrupted (uvicorn ends on SIGINT / SIGTERM)."""
    import sys

    import uvicorn

    from rayfarm import queue as q
    from rayfarm.dashboard.app import create_app
    from rayfarm.scheduler.commands import _connect

    farm = q.FarmQueue(_connect(args))
    actions = "actions need the token" if args.token else f"actions off (no --token or ${TOKEN_ENV})"
    print(f"rayfarm: dashboard on http://{args.host}:{args.port}/ ({actions})", file=sys.stderr, flush=True)
    uvicorn.run(create_app(farm, token=args.token), host=args.host, port=args.port, log_level="warning")
    return 0
