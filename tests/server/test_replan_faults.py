"""Replanning faults in the planner service (issue 16): competing planners, scans that stop, a planner closed and
restarted in the middle of a replan.  Loopback Zenoh, in-process services; every wait is bounded."""
from __future__ import annotations

import json
import threading
import time

import numpy as np

from maps.raycast import LidarSpec, scan
from maps.scenario import load_scenario
from server.keyexpr import Keys
from server.planner_service import gpmp2_planner
from server.schema import AgentTrajectory, LidarScan
from server.tracker.core import _traj_rank

from conftest import wait_planners, wait_until  # noqa: E402  (tests/server/conftest.py)

KEYS = Keys()
LEADERS = ("r1", "r2")


class Collector:
    """What a tracker keeps: per agent the best message by the trackers' own ranking (_traj_rank), plus all seen."""

    def __init__(self, session, team: str):
        self.best: dict = {}
        self.seen: list = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(KEYS.team_trajectories(team), self._on)

    def _on(self, sample) -> None:
        m = AgentTrajectory.from_json(sample.payload.to_bytes())
        with self._lock:
            self.seen.append(m)
            old = self.best.get(m.agent)
            if old is None or _traj_rank(m) > _traj_rank(old):
                self.best[m.agent] = m

    def has(self, pred) -> bool:
        with self._lock:
            return any(pred(m) for m in self.seen)

    def close(self) -> None:
        self._sub.undeclare()


def _request(session, planner: str, team: str) -> None:
    req = {"schema": "tvf.plan_request/1", "scenario": "replan_box", "team": team, "options": {"t0": 0.0}}
    replies = list(session.get(KEYS.planner_plan(planner), payload=json.dumps(req).encode(), timeout=60.0))
    assert len(replies) == 1 and replies[0].ok is not None, replies


def _drive_scans(session, team: str, plan_msgs: dict, until, *, t_from: float = 2.0, steps: int = 41) -> None:
    """Scans of the true world (the box included) where the leaders are planned to be, 5 Hz of team time."""
    from planner.trajectory import Trajectory

    sc = load_scenario("replan_box")
    spec = LidarSpec()
    trs = {a: Trajectory(agent_id=a, times=m.t, states=np.column_stack([m.x, m.y, m.vx, m.vy]))
           for a, m in plan_msgs.items()}
    for k in range(steps):
        t = t_from + 0.2 * k
        for a, tr in trs.items():
            p, v, _ = tr.sample(t)
            pose = (float(p[0]), float(p[1]), float(np.arctan2(v[1], v[0])))
            msg = LidarScan.of(agent=a, team=team, t=t, stamp=time.time(), pose=pose,
                               ranges=scan(np.array(pose), sc.world, spec), spec=spec)
            session.put(KEYS.scan(a), msg.to_json())
        time.sleep(0.25)
        if until():
            return


def test_two_planners_replanning_one_team_agree_on_one_generation_everywhere(make_service, client_session, sessions):
    """Both planners were asked for the team's plan and both replan it from the same scans.  Two trackers (their
    own sessions) end on the same message for every leader — one plan (the newer stamp), its newest generation —
    and both leaders come from the same planner's same generation (a team never mixes two plans)."""
    svcs = [make_service(pid, planner=gpmp2_planner, replan=True) for pid in ("pa", "pb")]
    assert wait_planners(client_session, ["pa", "pb"])
    team = "duo"
    trackers = [Collector(sessions("client"), team), Collector(sessions("client"), team)]
    try:
        time.sleep(0.3)  # subscriptions in place
        _request(client_session, "pa", team)
        _request(client_session, "pb", team)
        assert wait_until(lambda: all(len(t.best) == 2 for t in trackers))
        assert all(s.replanner(team) is not None for s in svcs)
        g0 = {}
        for m in trackers[0].seen:
            if m.generation == 0 and m.planner_id == "pa":
                g0[m.agent] = m
        both_replanned = lambda: all(t.has(lambda m, p=p: m.generation >= 1 and m.planner_id == p)  # noqa: E731
                                     for t in trackers for p in ("pa", "pb"))
        _drive_scans(client_session, team, g0, both_replanned)
        assert wait_until(both_replanned, 20.0), [s.replanner(team).events for s in svcs]
        time.sleep(0.5)  # the last messages delivered everywhere
        keep = [{a: (m.planner_id, m.stamp, m.generation) for a, m in t.best.items()} for t in trackers]
        assert keep[0] == keep[1], keep
        assert len({v for v in keep[0].values()}) == 1, keep[0]  # r1 and r2: the same planner, plan, generation
        winner = keep[0]["r1"]
        stamps = {m.planner_id: m.stamp for m in trackers[0].seen}
        assert winner[1] == max(stamps.values()) and winner[2] >= 1
    finally:
        for t in trackers:
            t.close()


def test_scans_that_stop_and_a_planner_closed_mid_replan_leave_the_trackers_on_the_last_generation(
        make_service, client_session, monkeypatch):
    """Scans stop after the replan: no further generation (no storm, nothing decays into a replan), the service
    keeps answering.  A second team's replan is held inside the planner while the service is closed: close
    returns (bounded), no generation is published half (never one leader without the other), and after a
    restart with the same id the tracker still holds the generation it had — the new instance has no cache
    that could override it."""
    import planner.replan as replan_mod

    svc = make_service("pr", planner=gpmp2_planner, replan=True)
    assert wait_planners(client_session, ["pr"])
    team = "stop"
    tr = Collector(client_session, team)
    try:
        time.sleep(0.3)
        _request(client_session, "pr", team)
        assert wait_until(lambda: len(tr.best) == 2)
        g0 = dict(tr.best)
        _drive_scans(client_session, team, g0, lambda: all(tr.best[a].generation >= 1 for a in LEADERS))
        assert wait_until(lambda: all(tr.best[a].generation >= 1 for a in LEADERS), 20.0)
        gen = tr.best["r1"].generation
        rp = svc.replanner(team)
        n_ev, n_scans = len(rp.events), rp.stats["scans"]
        time.sleep(3.5)  # the scans have stopped: longer than the trigger's 3 s persistence
        assert rp.stats["scans"] == n_scans and len(rp.events) == n_ev
        assert all(m.generation <= gen for m in tr.seen)
        assert rp._thread.is_alive()
    finally:
        tr.close()

    # a replan held inside the planner while the service closes
    entered, release = threading.Event(), threading.Event()
    real = replan_mod.IncrementalPlanner.replan

    def slow(self, *a, **k):
        entered.set()
        release.wait(5.0)
        return real(self, *a, **k)

    team2 = "held"
    tr2 = Collector(client_session, team2)
    try:
        time.sleep(0.3)
        _request(client_session, "pr", team2)
        assert wait_until(lambda: len(tr2.best) == 2)
        g0 = dict(tr2.best)
        monkeypatch.setattr(replan_mod.IncrementalPlanner, "replan", slow)
        _drive_scans(client_session, team2, g0, entered.is_set)
        assert entered.wait(20.0)
        t0 = time.monotonic()
        closer = threading.Thread(target=svc.close, kwargs={"timeout_s": 2.0})
        closer.start()
        time.sleep(0.5)
        release.set()  # the held replan finishes while the service is closing
        closer.join(10.0)
        assert not closer.is_alive() and time.monotonic() - t0 < 10.0
        monkeypatch.setattr(replan_mod.IncrementalPlanner, "replan", real)
        time.sleep(0.5)
        gens = {}
        for m in tr2.seen:
            gens.setdefault(m.generation, set()).add(m.agent)
        assert all(agents == set(LEADERS) for agents in gens.values()), gens  # no half generation
        held = {a: (tr2.best[a].stamp, tr2.best[a].generation) for a in LEADERS}
        make_service("pr", planner=gpmp2_planner, replan=True)  # restarted, same id
        assert wait_planners(client_session, ["pr"])
        late = [r for r in client_session.get(KEYS.trajectory(team2, "r1"), timeout=3.0) if r.ok is not None]
        for r in late:  # whatever a late-joiner query returns cannot outrank what the tracker holds
            m = AgentTrajectory.from_json(r.ok.payload.to_bytes())
            assert _traj_rank(m) <= _traj_rank(tr2.best["r1"])
        time.sleep(1.0)
        assert {a: (tr2.best[a].stamp, tr2.best[a].generation) for a in LEADERS} == held
    finally:
        release.set()
        tr2.close()
