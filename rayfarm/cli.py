"""The ``rayfarm`` command: argument parsing and the error-to-exit-code policy.

Each part registers its own subcommands (``register(subparsers)`` in its
``commands`` module) so this file stays a table of contents. Every subcommand is
``func(args) -> int``. A :class:`~rayfarm.errors.RayfarmError` becomes one line on
stderr and its ``exit_code``; ``--debug`` shows the traceback instead. ``--log-format``
(:mod:`rayfarm.logformat`) sets how every log line of the process looks.
"""

import argparse
import importlib
import os
import sys

from rayfarm import logformat
from rayfarm.errors import RayfarmError

# Modules that define ``register(subparsers)``; imported lazily so that ``rayfarm
# --help`` does not pay for OpenCL or Redis imports.
COMMAND_MODULES = (
    "rayfarm.bvh_cache.commands",  # bvh stats
    "rayfarm.bvh_cache.cache_commands",  # cache ls|stats|clear
    "rayfarm.dashboard.commands",  # dashboard
    "rayfarm.kernels.commands",  # devices, render-still
    "rayfarm.scheduler.commands",  # render, submit, scheduler, status, cancel, retry
    "rayfarm.tradeoff.commands",  # tradeoff
    "rayfarm.worker.commands",  # worker
)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser, with every part's subcommands registered."""
    parser = argparse.ArgumentParser(prog="rayfarm", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    parser.add_argument("--log-format", choices=logformat.FORMATS, default=None,
                        help=f"log lines as text or one JSON object each (default ${logformat.ENV} or text)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # part not written yet
                continue
            raise
        module.register(sub)
    return parser


def main(argv=None) -> int:
    """Entry point: parse, run one subcommand, map errors to exit codes."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        logformat.configure(logformat.resolve_format(args.log_format))
    except ValueError as exc:
        parser.error(str(exc))
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except RayfarmError as exc:
        if args.debug:
            raise
        print(f"rayfarm: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("rayfarm: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # `rayfarm status | head`: the reader left; not an error, and no traceback at exit
        # when Python flushes stdout (the recipe of the signal module's docs)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
