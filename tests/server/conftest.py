"""Loopback Zenoh fixtures: a router on a free port, sessions connected to it, planner services
(in-process or as subprocesses).  Every session: scouting off, tcp/127.0.0.1 endpoints only.
Every started process is ended by its pid at teardown (terminate, wait, kill, wait)."""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from server.config import ServiceConfig
from server.planner_service import PlannerService, straight_line_planner
from server.router import Router
from server.transport import TransportConfig, endpoint, free_port, open_session

ROOT = Path(__file__).resolve().parents[2]
WAIT_S = 20.0  # upper bound for any single wait in these tests (process start, token visible)


@pytest.fixture
def router():
    """An in-process router listening on tcp/127.0.0.1:<free port>."""
    for attempt in range(5):  # the free port may be taken between probe and bind
        ep = endpoint(free_port())
        try:
            r = Router((ep,)).start()
            break
        except Exception:
            if attempt == 4:
                raise
    try:
        yield r
    finally:
        r.close()


@pytest.fixture
def sessions(router):
    """``open(mode="client")`` opens a session connected to the router; all are closed at teardown.
    (With gossip off, two *peer* sessions behind a router do not see each other: tvf uses clients.)"""
    opened = []

    def open_(mode: str = "client"):
        s = open_session(TransportConfig(mode=mode, connect=router.endpoints))
        opened.append(s)
        return s

    yield open_
    for s in reversed(opened):
        try:
            s.close()
        except Exception:
            pass


@pytest.fixture
def client_session(sessions):
    return sessions("client")


@pytest.fixture
def make_service(router, sessions):
    """``make_service(id="pa", planner=fn, **config)`` starts an in-process planner service on its own session."""
    started = []

    def make(id: str = "pa", planner=straight_line_planner, session=None, **cfg):
        s = session or sessions("client")
        conf = ServiceConfig(id=id, transport=TransportConfig(connect=router.endpoints), **cfg)
        svc = PlannerService(s, conf, planner=planner).start()
        started.append(svc)
        return svc

    yield make
    for svc in started:
        svc.close(timeout_s=2.0)


def wait_until(pred, timeout_s: float = WAIT_S, step: float = 0.01) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return False


def wait_planners(session, ids, timeout_s: float = WAIT_S, present: bool = True) -> bool:
    """Wait until all ``ids`` are in the liveliness set (``present``) or none of them is (not ``present``)."""
    from server.client import list_planners

    ids = set(ids)

    def ok():
        seen = set(list_planners(session, timeout_s=0.5))
        return ids <= seen if present else not (ids & seen)
    return wait_until(ok, timeout_s, 0.02)


class PlannerProcess:
    """``tvf serve`` in a subprocess (fake planner), ended by pid."""

    def __init__(self, router: Router, planner_id: str, *extra: str):
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        cmd = [sys.executable, "-m", "server.cli", "serve", "--id", planner_id, "--connect", router.endpoints[0],
               "--planner", "fake", "--lifetime", "120", *extra]
        self.id = planner_id
        self.proc = subprocess.Popen(cmd, cwd=str(ROOT), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True)
        self.ready_line = None
        ready = threading.Event()

        def reader():
            for line in self.proc.stdout:
                if "ready" in line and self.ready_line is None:
                    self.ready_line = line
                    ready.set()
        self._t = threading.Thread(target=reader, daemon=True)
        self._t.start()
        if not ready.wait(WAIT_S):
            self.stop()
            raise RuntimeError(f"planner {planner_id} did not start: {self.proc.stderr.read() if self.proc.poll() is not None else ''}")

    @property
    def pid(self) -> int:
        return self.proc.pid

    def stop(self) -> int | None:
        p = self.proc
        if p.poll() is None:
            try:
                os.kill(p.pid, 18)  # SIGCONT in case a test paused it
            except ProcessLookupError:
                pass
            p.terminate()
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        for f in (p.stdout, p.stderr):
            try:
                f.close()
            except Exception:
                pass
        return p.returncode


@pytest.fixture
def spawn_planner(router):
    procs = []

    def spawn(planner_id: str, *extra: str) -> PlannerProcess:
        pp = PlannerProcess(router, planner_id, *extra)
        procs.append(pp)
        return pp

    yield spawn
    for pp in procs:
        pp.stop()


class _Util:
    wait_until = staticmethod(wait_until)
    wait_planners = staticmethod(wait_planners)


@pytest.fixture
def zu():
    """Wait helpers (``zu.wait_until``, ``zu.wait_planners``), every wait bounded."""
    return _Util
