"""Process hygiene: SIGINT and SIGTERM to `tvf demo`, `tvf serve`, `tvf router` and `tvf track` end every
process of the run and flush its logs.  The real commands run as subprocesses on tcp/127.0.0.1:<free port>;
after each signal the test checks by pid and by scanning /proc (processes whose command line holds the run's
unique port or output folder) that nothing is left.  Every wait is bounded."""
from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from conftest import ROOT  # noqa: E402  (tests/server/conftest.py)
from test_demo_pipeline import procs_matching  # noqa: E402

pytestmark = pytest.mark.skipif(not os.path.isdir("/proc"), reason="needs /proc to look for left-over processes")
SIGNALS = [signal.SIGINT, signal.SIGTERM]


class Cmd:
    """A ``python -m server.cli ...`` subprocess whose output lines are read into a queue."""

    def __init__(self, *args):
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
                   PYTHONUNBUFFERED="1")
        self.p = subprocess.Popen([sys.executable, "-m", "server.cli", *args], cwd=str(ROOT), env=env,
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                  stdin=subprocess.DEVNULL)
        self.lines: list[str] = []
        self.q: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.p.stdout:
            self.lines.append(line)
            self.q.put(line)

    def wait_for(self, text: str, timeout: float = 90.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = self.q.get(timeout=0.2)
            except queue.Empty:
                if self.p.poll() is not None and self.q.empty():
                    return False
                continue
            if text in line:
                return True
        return False

    def signal_and_wait(self, sig, timeout: float = 30.0) -> int:
        self.p.send_signal(sig)
        return self.p.wait(timeout=timeout)

    def kill(self):
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait(timeout=10)


def wait_gone(text: str, timeout: float = 20.0) -> list[int]:
    end = time.monotonic() + timeout
    left = procs_matching(text)
    while left and time.monotonic() < end:
        time.sleep(0.1)
        left = procs_matching(text)
    return left


@pytest.fixture
def port():
    from server.transport import free_port

    return free_port()


@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: s.name)
def test_demo_signal_while_driving_ends_every_child_and_writes_the_summary(tmp_path, sig):
    out = tmp_path / f"demo_{sig.name}"
    d = Cmd("demo", "--out", str(out), "--planner", "fake", "--budget", "120")
    try:
        assert d.wait_for("published plan"), "".join(d.lines[-20:])
        time.sleep(0.5)
        rc = d.signal_and_wait(sig)
    finally:
        d.kill()
    assert rc == 128 + sig, "".join(d.lines[-20:])
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] == sig.name and s["reached"] is False
    assert set(s["pids"]) == {"router", "planner", "track_r1", "track_r2", "track_r3", "track_r4"}
    assert all(c == 0 for c in s["exit_codes"].values()), s["exit_codes"]  # each child ended on its SIGTERM
    for a in s["agents"]:  # logs flushed: every tracker's run log and every process's output
        assert json.loads((out / "logs" / f"{a}.json").read_text())["schema"] == "tvf.tracker_log/1"
        assert "stopping" in (out / "logs" / f"track_{a}.log").read_text()
    assert "stopping" in (out / "logs" / "planner.log").read_text()
    assert isinstance(s["collisions"], int)  # a short run still counts them
    assert "INTERRUPTED" in "".join(d.lines)
    for name, pid in s["pids"].items():
        assert not os.path.exists(f"/proc/{pid}") or pid not in procs_matching("server.cli"), name
    assert wait_gone(str(out), 5.0) == [] and wait_gone(s["endpoint"], 5.0) == []


def test_demo_signal_while_planning_ends_router_and_planner(tmp_path):
    out = tmp_path / "early"
    d = Cmd("demo", "--out", str(out), "--planner", "fake")
    try:
        assert d.wait_for("router pid"), "".join(d.lines[-20:])
        rc = d.signal_and_wait(signal.SIGTERM)
    finally:
        d.kill()
    assert rc == 128 + signal.SIGTERM
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] == "SIGTERM"
    assert wait_gone(str(out), 5.0) == [] and wait_gone(s["endpoint"], 5.0) == []


def test_demo_killed_outright_leaves_no_child(tmp_path):
    """SIGKILL cannot be handled: the children end themselves (PR_SET_PDEATHSIG, TVF_EXIT_WITH_PARENT)."""
    out = tmp_path / "killed"
    d = Cmd("demo", "--out", str(out), "--planner", "fake", "--budget", "120")
    try:
        assert d.wait_for("published plan"), "".join(d.lines[-20:])
        assert len(procs_matching(str(out))) == 5  # the demo and its four trackers (their --log path holds it)
        d.p.kill()
        d.p.wait(timeout=10)
    finally:
        d.kill()
    assert wait_gone(str(out), 20.0) == []
    ep = next(line.split(" on ")[1].split(",")[0] for line in d.lines if "router pid" in line)
    assert wait_gone(ep, 20.0) == []


@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: s.name)
def test_router_serve_track_end_on_signal_and_flush(tmp_path, port, sig):
    ep = f"tcp/127.0.0.1:{port}"
    log = tmp_path / "r1.json"
    procs = []
    try:
        r = Cmd("router", "--listen", ep, "--lifetime", "120")
        procs.append(r)
        assert r.wait_for("listening")
        s = Cmd("serve", "--id", f"psig{port}", "--connect", ep, "--planner", "fake", "--lifetime", "120")
        procs.append(s)
        t = Cmd("track", "--agent", "r1", "--scenario", "ch5_gp_case1", "--connect", ep, "--log", str(log),
                "--lifetime", "120")
        procs.append(t)
        assert s.wait_for("ready") and t.wait_for("ready")
        time.sleep(0.5)
        assert t.signal_and_wait(sig) == 0
        assert json.loads(log.read_text())["stats"]["steps"] > 0  # the run log is written on the way out
        assert any("stopping" in x for x in t.lines)
        assert s.signal_and_wait(sig) == 0 and any("stopping" in x for x in s.lines)
        assert r.signal_and_wait(sig) == 0
    finally:
        for p in procs:
            p.kill()
    assert wait_gone(ep, 5.0) == []


@pytest.mark.parametrize("cmd", ["serve", "track"])
def test_signal_while_still_reaching_the_router_ends_at_once(tmp_path, port, cmd):
    """No router listens: the command keeps retrying for --connect-timeout; a signal ends the wait (exit 0)."""
    ep = f"tcp/127.0.0.1:{port}"
    args = (["serve", "--planner", "fake"] if cmd == "serve" else
            ["track", "--agent", "r1", "--scenario", "ch5_gp_case1", "--log", str(tmp_path / "r1.json")])
    p = Cmd(*args, "--connect", ep, "--connect-timeout", "60", "--lifetime", "120")
    try:
        time.sleep(4.0)  # past the imports: retrying to connect
        assert p.p.poll() is None
        t = time.monotonic()
        rc = p.signal_and_wait(signal.SIGTERM, timeout=20)
        took = time.monotonic() - t
    finally:
        p.kill()
    assert rc == 0 and took < 15, (rc, took, "".join(p.lines[-5:]))
    assert wait_gone(ep, 5.0) == []
