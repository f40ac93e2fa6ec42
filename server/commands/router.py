"""`tvf router [--listen tcp/127.0.0.1:7447]` — a Python Zenoh router for multi-process set-ups."""
from __future__ import annotations

import argparse
import sys

from ._common import end_process, exit_with_parent, lifetime_arg, stop_event_on_signals


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("router", help="run a Zenoh router (Python session in router mode) on loopback")
    p.add_argument("--listen", action="append", metavar="ENDPOINT", default=None,
                   help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", default=None,
                   help="another router to connect to (repeatable)")
    lifetime_arg(p)
    p.set_defaults(func=run)


def run(args) -> int:
    """The command (:func:`_run`); run as a process it then ends the process at once with its code
    (:func:`server.commands._common.end_process`)."""
    return end_process(args, _run(args))


def _run(args) -> int:
    stop = stop_event_on_signals()
    exit_with_parent()
    from server.errors import ConfigError, TransportError
    from server.router import run_router
    from server.transport import DEFAULT_ENDPOINT

    listen = tuple(args.listen or (DEFAULT_ENDPOINT,))
    if stop.is_set():
        return 0
    try:
        return run_router(listen, tuple(args.connect or ()), stop=stop, lifetime_s=args.lifetime,
                          on_ready=lambda: print(f"tvf router: listening on {', '.join(listen)}", flush=True))
    except ConfigError as exc:
        print(f"tvf router: error: {exc}", file=sys.stderr)
        return 2
    except TransportError as exc:
        print(f"tvf router: error: {exc}", file=sys.stderr)
        return 3
