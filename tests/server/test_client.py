"""server.client over loopback: typed errors, several planners, fail-over when a planner disappears, times
out or is busy; a second planner as a real `tvf serve` subprocess (ended by pid); the CLI commands."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter

import pytest

from server import client
from server.planner_service import straight_line_planner
from server.schema import PlanReply, PlanRequest

from conftest import ROOT, WAIT_S, wait_planners, wait_until  # noqa: E402  (tests/server/conftest.py)


def test_plan_returns_reply_and_accepts_name_dict_or_message(make_service, client_session):
    make_service("pa")
    s = client_session
    assert wait_planners(s, ["pa"])
    for req in ("ch5_gp_case1", {"scenario": "ch5_gp_case1"},
                PlanRequest.from_dict({"schema": PlanRequest.SCHEMA, "scenario": "ch5_gp_case1"})):
        rep = client.plan(req, 10, session=s)
        assert isinstance(rep, PlanReply) and rep.status == "SUCCEEDED" and rep.planner_id == "pa"


def test_rejected_carries_code_name_message(make_service, client_session):
    make_service("pa")
    assert wait_planners(client_session, ["pa"])
    with pytest.raises(client.PlanRejected) as ei:
        client.plan("no_such_scenario", 10, session=client_session)
    e = ei.value
    assert (e.code, e.name, e.planner_id) == (6, "UNKNOWN_SCENARIO", "pa") and "no_such_scenario" in e.message
    assert isinstance(e, client.PlanClientError)


def test_unsuccessful_plan_raises_with_result(make_service, client_session):
    def planner(job):
        out = straight_line_planner(job)
        out["status"] = "IN_COLLISION"
        return out
    make_service("pa", planner=planner)
    assert wait_planners(client_session, ["pa"])
    with pytest.raises(client.PlanRejected) as ei:
        client.plan("ch5_gp_case1", 10, session=client_session)
    assert ei.value.name == "PLAN_IN_COLLISION" and ei.value.result.status == "IN_COLLISION"
    assert ei.value.result.trajectory is not None


def test_no_planner_available(client_session):
    t0 = time.monotonic()
    with pytest.raises(client.NoPlannerAvailable):
        client.plan("ch5_gp_case1", 5, session=client_session, discovery_timeout_s=0.3)
    assert time.monotonic() - t0 < 5  # gave up after discovery, not after the full timeout


def test_bad_arguments():
    with pytest.raises(ValueError):
        client.plan("ch5_gp_case1", 0)
    with pytest.raises(TypeError):
        client.make_request(42)


def test_timeout(make_service, client_session):
    release = threading.Event()

    def slow(job):
        release.wait(10)
        return straight_line_planner(job)
    make_service("pa", planner=slow)
    try:
        assert wait_planners(client_session, ["pa"])
        t0 = time.monotonic()
        with pytest.raises(client.PlanTimeout):
            client.plan("ch5_gp_case1", 0.5, session=client_session)
        assert time.monotonic() - t0 < 5
    finally:
        release.set()


def test_several_planners_share_requests_and_planner_id_targets_one(make_service, client_session):
    make_service("pa")
    make_service("pb")
    s = client_session
    assert wait_planners(s, ["pa", "pb"])
    used = Counter(client.plan("ch5_gp_case1", 10, session=s).planner_id for _ in range(20))
    assert set(used) == {"pa", "pb"}  # random pick: all 20 on one planner has probability 2^-19
    for pid in ("pa", "pb"):
        assert client.plan("ch5_gp_case1", 10, session=s, planner_id=pid).planner_id == pid
    with pytest.raises(client.NoPlannerAvailable):
        client.plan("ch5_gp_case1", 1.0, session=s, planner_id="nobody")


def test_failover_when_chosen_planner_disappears_mid_request(make_service, sessions):
    entered = threading.Event()

    def hang(job):
        entered.set()
        job.cancel.wait(10)
        return straight_line_planner(job)

    sa = sessions("client")
    make_service("pa", planner=hang, session=sa)
    s = sessions("client")
    assert wait_planners(s, ["pa"])
    result = {}

    def run():
        try:
            result["r"] = client.plan("ch5_gp_case1", 20, session=s)
        except Exception as exc:  # reported by the assertion below
            result["r"] = exc
    t = threading.Thread(target=run)
    t.start()
    assert entered.wait(10)  # the request is running on pa, the only planner
    make_service("pb")
    assert wait_planners(s, ["pb"])
    t0 = time.monotonic()
    sa.close()  # pa vanishes without answering: its token and queryables go away
    t.join(WAIT_S)
    assert not t.is_alive()
    assert isinstance(result["r"], PlanReply), result["r"]
    assert result["r"].planner_id == "pb"
    assert time.monotonic() - t0 < 10  # failed over on the token going away, not on a timeout


def test_failover_on_busy(make_service, client_session):
    release, entered = threading.Event(), threading.Event()

    def block(job):
        entered.set()
        release.wait(10)
        return straight_line_planner(job)
    make_service("pa", planner=block, workers=1, max_pending=1)
    make_service("pb")
    s = client_session
    assert wait_planners(s, ["pa", "pb"])
    try:
        t = threading.Thread(target=lambda: client.plan("ch5_gp_case1", 20, session=s, planner_id="pa"))
        t.start()
        assert entered.wait(10)
        for _ in range(6):  # whichever planner is picked first, the reply comes from pb
            assert client.plan("ch5_gp_case1", 10, session=s).planner_id == "pb"
    finally:
        release.set()
        t.join(15)


def test_subprocess_planner_timeout_failover_and_kill(router, spawn_planner, make_service, client_session):
    """A real `tvf serve` process: paused (SIGSTOP) -> the client times out on it and fails over; killed ->
    requests keep succeeding on the other planner; every process is ended by pid."""
    pp = spawn_planner("psub")
    s = client_session
    assert wait_planners(s, ["psub"])
    assert client.plan("ch5_gp_case1", 10, session=s, planner_id="psub").planner_id == "psub"
    make_service("plocal")
    assert wait_planners(s, ["plocal"])
    os.kill(pp.pid, signal.SIGSTOP)
    try:
        ids = Counter(client.plan("ch5_gp_case1", 4, session=s, attempt_timeout_s=1.0).planner_id for _ in range(4))
        assert ids == Counter({"plocal": 4})
    finally:
        os.kill(pp.pid, signal.SIGCONT)
    os.kill(pp.pid, signal.SIGKILL)
    pp.proc.wait(timeout=10)
    for _ in range(5):  # right after the kill the token may still be visible: fail-over covers it
        assert client.plan("ch5_gp_case1", 10, session=s, attempt_timeout_s=2.0).planner_id == "plocal"
    assert wait_planners(s, ["psub"], present=False)


def _tvf(*args, timeout=60):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "server.cli", *args], cwd=str(ROOT), env=env, capture_output=True,
                          text=True, timeout=timeout)


def test_cli_request_serve_router(router, spawn_planner, tmp_path):
    ep = router.endpoints[0]
    spawn_planner("pcli", "--workers", "1", "--prefix", "tvf/v1", "--map-folder", str(tmp_path))
    out = tmp_path / "reply.json"
    r = _tvf("request", "ch5_gp_case1", "--connect", ep, "--timeout", "10", "--planner-timeout", "5",
             "--team", "blue", "--set", "n_support=20", "--out", str(out))
    assert r.returncode == 0, r.stderr
    rep = PlanReply.from_json(out.read_bytes())
    assert rep.team == "blue" and rep.planner_id == "pcli" and len(rep.trajectory["agents"]["r1"]["t"]) == 20
    assert "SUCCEEDED" in r.stdout
    r = _tvf("request", "no_such", "--connect", ep, "--timeout", "10", "--planner-id", "pcli", "--no-publish")
    assert r.returncode == 2 and "UNKNOWN_SCENARIO" in r.stderr
    sc = tmp_path / "s.yaml"
    sc.write_text((ROOT / "maps" / "data" / "scenarios" / "ch5_gp_case1.yaml").read_text())
    r = _tvf("request", str(sc), "--inline", "--connect", ep, "--timeout", "10")
    assert r.returncode == 0, r.stderr
    r = _tvf("request", "ch5_gp_case1", "--connect", "tcp/127.0.0.1:1", "--timeout", "2")
    assert r.returncode == 3
    r = _tvf("request", "ch5_gp_case1", "--connect", "tcp/10.1.2.3:7447", "--timeout", "2")
    assert r.returncode == 2 and "not loopback" in r.stderr  # refused before any connection attempt
    r = _tvf("request", "ch5_gp_case1", "--set", "novalue", "--timeout", "2")
    assert r.returncode == 2
    r = _tvf("serve", "--id", "bad/id", "--connect", ep, "--lifetime", "1")
    assert r.returncode == 2
    r = _tvf("serve", "--id", "pz", "--connect", "tcp/127.0.0.1:1", "--connect-timeout", "0.3", "--lifetime", "1")
    assert r.returncode == 3


def test_cli_router_and_listening_planner(tmp_path):
    from server.transport import endpoint, free_port

    ep = endpoint(free_port())
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    procs = []
    try:
        rp = subprocess.Popen([sys.executable, "-m", "server.cli", "router", "--listen", ep, "--lifetime", "60"],
                              cwd=str(ROOT), env=env, stdout=subprocess.PIPE, text=True)
        procs.append(rp)
        assert "listening" in rp.stdout.readline()
        # a planner that listens itself (peer mode) and also connects to the router
        sp = subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--id", "plisten", "--listen",
                               endpoint(free_port()), "--connect", ep, "--planner", "fake", "--ros2", "--lifetime", "60"],
                              cwd=str(ROOT), env=env, stdout=subprocess.PIPE, text=True)
        procs.append(sp)
        assert "ready" in sp.stdout.readline()
        r = _tvf("request", "ch5_gp_case1", "--connect", ep, "--timeout", "10")
        assert r.returncode == 0, r.stderr
        sp.send_signal(signal.SIGTERM)
        assert sp.wait(timeout=10) == 0
        rp.send_signal(signal.SIGINT)
        assert rp.wait(timeout=10) == 0
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=5)
            if p.stdout:
                p.stdout.close()
