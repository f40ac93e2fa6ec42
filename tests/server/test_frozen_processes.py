"""Frozen and restarted processes (issue 14), on loopback with bounded waits: real ``tvf router``, ``tvf serve``
and ``tvf track`` subprocesses started here and ended by pid.

* a planner frozen (SIGSTOP) while a request is outstanding at it: the client fails over to the other planner
  within its timeout; continued (SIGCONT), the planner answers again;
* the router frozen for 5 s: the trackers hold (followers without fresh neighbours stop), then resume; the
  states published meanwhile still arrive (state publishers are reliable with ``CongestionControl.BLOCK``:
  nothing is dropped, only delayed);
* the router restarted on its port: every session (planners, trackers, this test's) reconnects by itself.
"""
from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from server import client
from server.keyexpr import Keys
from server.transport import TransportConfig, endpoint, free_port, open_session

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = "ch6_tri_line"  # three trackers: a leader on a reference line, two followers in formation
AGENTS = ("r1", "r2", "r3")
TIME_SCALE = 4.0
WAIT_S = 30.0  # bound of any single wait (reconnection, a state, a reply)
START_WAIT_S = 90.0  # six Python processes importing numpy/scipy/zenoh at once on two shared cores: ~10 s idle,
# 30 s seen at load 7


def _tvf_cmd() -> list[str]:
    exe = Path(sys.executable).with_name("tvf")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "server.cli"]


class Proc:
    """A tvf subprocess with its output in a log file; ended by pid (SIGCONT, SIGTERM, wait, SIGKILL, wait)."""

    def __init__(self, name: str, args: list[str], logdir: Path):
        self.name, self.args = name, args
        self.log = logdir / f"{name}.log"
        self._f = open(self.log, "ab")
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
                   TVF_PROGRESS="off")
        self.proc = subprocess.Popen(_tvf_cmd() + args, cwd=str(ROOT), env=env, stdin=subprocess.DEVNULL,
                                     stdout=self._f, stderr=subprocess.STDOUT)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_for(self, marker: str, timeout_s: float = WAIT_S) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if marker in self.text():
                return True
            if self.proc.poll() is not None:
                return marker in self.text()
            time.sleep(0.05)
        return False

    def signal(self, sig) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, sig)

    def stop(self) -> int | None:
        p = self.proc
        if p.poll() is None:
            try:
                os.kill(p.pid, signal.SIGCONT)
                p.terminate()
                p.wait(timeout=10)
            except ProcessLookupError:
                pass
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)
        self._f.close()
        return p.returncode


def _router(ep: str, logdir: Path, name: str = "router") -> Proc:
    r = Proc(name, ["router", "--listen", ep, "--lifetime", "150"], logdir)
    assert r.wait_for("listening on", START_WAIT_S), r.text()
    return r


class StateLog:
    """Every tvf.robot_state/1 this test's session receives: (receive time, agent, stamp, mode)."""

    def __init__(self, session, keys: Keys):
        self.rows: list[tuple[float, str, float, str]] = []
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(keys.all_states, self._on)

    def _on(self, sample) -> None:
        try:
            d = json.loads(bytes(sample.payload.to_bytes()))
        except Exception:  # noqa: BLE001 - not a state: ignore
            return
        with self._lock:
            self.rows.append((time.time(), d.get("agent"), float(d.get("stamp", 0.0)), d.get("mode")))

    def snapshot(self):
        with self._lock:
            return list(self.rows)

    def agents_since(self, t_wall: float) -> set:
        return {a for _, a, stamp, _ in self.snapshot() if stamp > t_wall}

    def wait_all_since(self, t_wall: float, timeout_s: float = WAIT_S) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.agents_since(t_wall) >= set(AGENTS):
                return True
            time.sleep(0.05)
        return False


@pytest.fixture(scope="module")
def team(tmp_path_factory):
    """Router, two fake planners (pa, pb) and one tracker per agent of SCENARIO, all driving a published plan."""
    logdir = tmp_path_factory.mktemp("frozen")
    ep = endpoint(free_port())
    procs: dict[str, Proc] = {}
    session = None
    try:
        procs["router"] = _router(ep, logdir)
        for pid in ("pa", "pb"):
            procs[pid] = Proc(pid, ["serve", "--id", pid, "--connect", ep, "--planner", "fake", "--lifetime", "150"],
                              logdir)
        epoch = f"{time.time() + 1.0:.3f}"
        for a in AGENTS:
            procs[a] = Proc(a, ["track", "--agent", a, "--scenario", SCENARIO, "--connect", ep, "--time-scale",
                                f"{TIME_SCALE:g}", "--epoch", epoch, "--rate", "20", "--lifetime", "150",
                                "--log", str(logdir / f"{a}.json")], logdir)
        for name in ("pa", "pb", *AGENTS):
            assert procs[name].wait_for("ready", START_WAIT_S), f"{name} did not start: {procs[name].text()}"
        session = open_session(TransportConfig(mode="client", connect=(ep,)))
        keys = Keys("tvf/v1")
        states = StateLog(session, keys)
        t0 = time.time()
        assert states.wait_all_since(t0), "no state from every tracker"
        reply = client.plan(SCENARIO, 20, session=session)  # published: the leader tracks, the followers follow
        assert reply.status == "SUCCEEDED"
        yield {"ep": ep, "procs": procs, "session": session, "states": states, "logdir": logdir, "keys": keys}
    finally:
        if session is not None:
            try:
                session.close()
            except Exception:  # noqa: BLE001
                pass
        for p in reversed(list(procs.values())):
            p.stop()


def test_planner_frozen_mid_request_client_fails_over_within_its_timeout(team, monkeypatch):
    s, pa = team["session"], team["procs"]["pa"]
    assert client.plan(SCENARIO, 10, session=s, planner_id="pa").planner_id == "pa"
    # pa first: the client picks among the alive planners in random order; make the frozen one its first choice
    monkeypatch.setattr(random, "shuffle", lambda xs: xs.sort(key=lambda p: p != "pa"))
    req = {"schema": "tvf.plan_request/1", "scenario": SCENARIO, "options": {"publish": False}}
    pa.signal(signal.SIGSTOP)  # the query reaches pa's socket while it is frozen: outstanding at pa
    try:
        t = time.monotonic()
        reply = client.plan(req, 8.0, session=s, attempt_timeout_s=2.0)  # PlanTimeout if no fail-over in 8 s
        took = time.monotonic() - t
    finally:
        pa.signal(signal.SIGCONT)
    assert reply.planner_id == "pb" and reply.status == "SUCCEEDED"
    assert took >= 2.0  # pa was asked first and its whole 2 s attempt ran out: a fail-over, not a lucky pick
    # continued, pa serves again (its stale query is answered into the void, nothing is stuck)
    assert client.plan(req, 10, session=s, planner_id="pa").planner_id == "pa"


FREEZE_S = 5.0
STALE_WALL_S = 2.0 / TIME_SCALE  # tvf track --stale (2 team seconds) in wall seconds


def test_router_frozen_5_s_trackers_hold_then_resume_nothing_lost(team):
    router, states = team["procs"]["router"], team["states"]
    assert states.wait_all_since(time.time())
    t_stop = time.time()
    router.signal(signal.SIGSTOP)
    try:
        time.sleep(FREEZE_S)
    finally:
        router.signal(signal.SIGCONT)
    t_cont = time.time()
    assert states.wait_all_since(t_cont), "not every tracker resumed publishing through the router"
    rows = states.snapshot()
    assert not [r for r in rows if t_stop + 0.5 < r[0] < t_cont - 0.1], "states got through a frozen router"
    followers = {ag for _, ag, st, m in rows if t_stop - 2.0 < st < t_stop and m == "following"}
    assert followers, "no follower was following before the freeze"
    end = time.monotonic() + WAIT_S  # followers resume following once their neighbours' states flow again
    while time.monotonic() < end and not followers <= {ag for _, ag, st, m in states.snapshot()
                                                       if st > t_cont and m == "following"}:
        time.sleep(0.1)
    rows = states.snapshot()
    for a in AGENTS:
        # nothing lost: the states published while the router was frozen arrive afterwards (reliable, BLOCK).
        # At 20 Hz consecutive stamps are 0.05 s apart; a dropped stretch would leave a gap of about the 5 s
        # freeze, so half of it is the bound (it also tolerates a tracker starved of CPU for a moment)
        stamps = sorted(st for _, ag, st, _ in rows if ag == a and t_stop - 1.0 <= st <= t_cont + 1.0)
        assert stamps and stamps[0] < t_stop and stamps[-1] > t_cont, a
        gap = max(b - x for x, b in zip(stamps, stamps[1:]))
        assert gap < FREEZE_S / 2, f"{a}: {gap:.2f} s without a state across the freeze"
        during = {m for _, ag, st, m in rows if ag == a and t_stop + STALE_WALL_S + 1.0 < st < t_cont}
        after = {m for _, ag, st, m in rows if ag == a and st > t_cont}
        if a in followers:  # no fresh neighbour: brake and hold, then follow again
            assert during and during <= {"stopping", "stopped"}, (a, during)
            assert "following" in after, (a, after)
        else:  # a leader needs nobody: it keeps tracking its trajectory, or holds its end
            assert during and during <= {"tracking", "holding"}, (a, during)
        assert team["procs"][a].proc.poll() is None, team["procs"][a].text()


def test_router_restarted_every_session_reconnects(team):
    procs, states = team["procs"], team["states"]
    procs["router"].signal(signal.SIGKILL)
    procs["router"].proc.wait(timeout=10)
    time.sleep(1.0)
    procs["router"] = _router(team["ep"], team["logdir"], "router2")  # the same port
    t_up = time.time()
    # the trackers' sessions and this test's (its subscriber) reconnect: states flow through the new router
    assert states.wait_all_since(t_up), "the trackers (or this session) did not reconnect"
    # the planners' sessions too: their liveliness tokens are back and each answers on its own key again
    end = time.monotonic() + WAIT_S
    while time.monotonic() < end and not {"pa", "pb"} <= set(client.list_planners(team["session"], timeout_s=0.5)):
        time.sleep(0.1)
    assert {"pa", "pb"} <= set(client.list_planners(team["session"], timeout_s=1.0))
    for pid in ("pa", "pb"):
        assert client.plan(SCENARIO, 15, session=team["session"], planner_id=pid).planner_id == pid
    for name in ("pa", "pb", *AGENTS):
        assert procs[name].proc.poll() is None, procs[name].text()
