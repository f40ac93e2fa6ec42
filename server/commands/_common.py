"""Shared CLI bits of the Zenoh commands: endpoint flags, signal handling, lifetime."""
from __future__ import annotations

import signal
import threading


def add_endpoint_args(p, *, listen: bool = True, connect: bool = True) -> None:
    if connect:
        p.add_argument("--connect", action="append", metavar="ENDPOINT", default=None,
                       help="endpoint to connect to, tcp/127.0.0.1:PORT (repeatable; default tcp/127.0.0.1:7447)")
    if listen:
        p.add_argument("--listen", action="append", metavar="ENDPOINT", default=None,
                       help="endpoint to listen on, tcp/127.0.0.1:PORT (repeatable)")
    p.add_argument("--prefix", default=None, help="key prefix (default tvf/v1)")


def stop_event_on_signals() -> threading.Event:
    """An event set by SIGINT / SIGTERM (installed only in the main thread)."""
    ev = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: ev.set())
    return ev


def lifetime_arg(p) -> None:
    p.add_argument("--lifetime", type=float, default=None, metavar="S",
                   help="exit by itself after S seconds (safety net for scripted runs)")
