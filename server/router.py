"""``tvf router``: a Python Zenoh session in ``mode: "router"`` for multi-process set-ups.

No ``zenohd`` binary is available from our registries, so planners,
trackers and clients of a run connect to this router (``tcp/127.0.0.1:7447``
by default).  Scouting is off like every tvf session; the router listens on
explicit loopback endpoints only (unless the config allows remote ones).
"""
from __future__ import annotations

import threading
import time

from .transport import DEFAULT_ENDPOINT, TransportConfig, open_session

__all__ = ["Router", "run_router"]


class Router:
    """An in-process router session; a context manager (tests use it as a fixture)."""

    def __init__(self, listen: tuple[str, ...] = (DEFAULT_ENDPOINT,), connect: tuple[str, ...] = (), *,
                 allow_remote: bool = False, zenoh_config_file: str | None = None):
        self.config = TransportConfig(mode="router", listen=tuple(listen), connect=tuple(connect),
                                      allow_remote=allow_remote, zenoh_config_file=zenoh_config_file)
        self.session = None

    @property
    def endpoints(self) -> tuple[str, ...]:
        return self.config.listen

    def start(self) -> "Router":
        self.session = open_session(self.config)
        return self

    def close(self, timeout_s: float | None = None) -> bool:
        """Close the session within ``timeout_s`` (the trackers' close timeout by default): False when it did not
        return in time (it is then left to the process's end)."""
        from .tracker.link import CLOSE_TIMEOUT_S, bounded

        if self.session is None:
            return True
        session, self.session = self.session, None
        return bounded(session.close, CLOSE_TIMEOUT_S if timeout_s is None else timeout_s)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()


def run_router(listen=(DEFAULT_ENDPOINT,), connect=(), *, stop: threading.Event | None = None,
               lifetime_s: float | None = None, on_ready=None, allow_remote: bool = False) -> int:
    """Run a router until ``stop`` is set or ``lifetime_s`` passes; returns 0."""
    stop = stop or threading.Event()
    with Router(tuple(listen), tuple(connect), allow_remote=allow_remote):
        if on_ready is not None:
            on_ready()
        end = None if lifetime_s is None else time.monotonic() + lifetime_s
        while not stop.is_set():
            wait = 0.5 if end is None else min(0.5, end - time.monotonic())
            if wait <= 0:
                break
            stop.wait(wait)
    return 0
