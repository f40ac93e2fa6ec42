"""Replanning in the planner service (server.replan_service, issue 16): scans on Zenoh → a new plan generation."""
from __future__ import annotations

import contextlib
import json
import time

import numpy as np
import pytest

from maps.raycast import LidarSpec, scan
from maps.scenario import load_scenario
from server.keyexpr import Keys
from server.planner_service import gpmp2_planner
from server.schema import AgentTrajectory, LidarScan, TeamLegs
from server.replan_service import ClockFit

from conftest import wait_planners, wait_until  # noqa: E402  (tests/server/conftest.py)

KEYS = Keys()


def _traj_sample(msg: AgentTrajectory, t: float):
    from planner.trajectory import Trajectory

    tr = Trajectory(agent_id=msg.agent, times=msg.t, states=np.column_stack([msg.x, msg.y, msg.vx, msg.vy]))
    p, v, _ = tr.sample(t)
    return np.asarray(p, float), np.asarray(v, float), tr


def test_scans_of_an_unmapped_box_make_the_service_publish_a_new_generation(make_service, client_session):
    """replan_box through a replanning service: the plan (t0 = 0 on the team clock) drives r1 through a box the
    map lacks; scans taken where the leaders are planned to be at t = 2…10 s, cast against the true world, are
    put on <p>/robots/<agent>/scan; the service publishes generation 1 of the same plan (same stamp and t0) with
    switch_t after the scan that revealed the box, equal to generation 0 before switch_t (1e-6 m, m/s), and
    clear of the box."""
    team = "rb"
    with _planned_replan_box(make_service, client_session, team, {"t0": 0.0}) as (svc, got):
        rp = svc.replanner(team)
        assert rp is not None and rp.leaders == ["r1", "r2"]
        sc = load_scenario("replan_box")
        g0 = {a: got[(a, 0)] for a in ("r1", "r2")}
        put_t = _scan_until_replanned(client_session, team, sc, g0, got, _traj_sample)
        assert wait_until(lambda: ("r1", 1) in got and ("r2", 1) in got, 20.0), rp.events
        g1 = {a: got[(a, 1)] for a in ("r1", "r2")}
        for a in ("r1", "r2"):
            old, new = g0[a], g1[a]
            assert new.plan_id == old.plan_id and new.stamp == old.stamp and new.t0 == old.t0 == 0.0
            assert new.switch_t is not None and (put_t is None or new.switch_t > 2.0)
            for t in np.linspace(0.0, new.switch_t, 25):
                p0, v0, _ = _traj_sample(old, t)
                p1, v1, _ = _traj_sample(new, t)
                assert np.allclose(p0, p1, atol=1e-6) and np.allclose(v0, v1, atol=1e-6), (a, t)
        _, _, tr1 = _traj_sample(g1["r1"], 0.0)
        _, _, tr0 = _traj_sample(g0["r1"], 0.0)
        assert float(np.min(sc.world.distance(tr0.positions))) < 0        # generation 0 hits the box
        assert float(np.min(sc.world.distance(tr1.positions))) > 0.105    # generation 1 clears it (r1's radius)
        ev = rp.events[-1]
        assert ev["generation"] == 1 and ev["status"] == "SUCCEEDED"
        # the late-joiner cache answers with the newest generation
        late = [AgentTrajectory.from_json(r.ok.payload.to_bytes())
                for r in client_session.get(KEYS.trajectory(team, "r1"), timeout=5.0) if r.ok is not None]
        assert late and max(m.generation for m in late) == 1


@contextlib.contextmanager
def _planned_replan_box(make_service, session, team: str, options: dict, scenario: str = "replan_box",
                        agents=("r1", "r2")):
    """A replanning service that has planned ``scenario`` for ``team`` (request ``options``) and published generation
    0 of ``agents``: yields ``(service, got)``, ``got[(agent, generation)]`` the first message of each, and
    ``got[("legs", generation)]`` the leg schedules."""
    svc = make_service("pr", planner=gpmp2_planner, replan=True)
    assert wait_planners(session, ["pr"])
    got: dict = {}

    def on_traj(sample):
        m = AgentTrajectory.from_json(sample.payload.to_bytes())
        got.setdefault((m.agent, m.generation), m)

    def on_legs(sample):
        m = TeamLegs.from_json(sample.payload.to_bytes())
        got.setdefault(("legs", m.generation), m)

    subs = [session.declare_subscriber(KEYS.team_trajectories(team), on_traj),
            session.declare_subscriber(KEYS.legs(team), on_legs)]
    try:
        req = {"schema": "tvf.plan_request/1", "scenario": scenario, "team": team, "options": options}
        replies = list(session.get(KEYS.plan, payload=json.dumps(req).encode(), timeout=120.0))
        assert len(replies) == 1 and replies[0].ok is not None
        assert wait_until(lambda: all((a, 0) in got for a in agents))
        yield svc, got
    finally:
        for sub in subs:
            sub.undeclare()


def _scan_until_replanned(session, team, sc, g0, got, sample, t_begin: float = 2.0):
    """Put the scans the agents of ``g0`` would take where generation 0 has them at t = t_begin … t_begin + 8 s
    (5 Hz, cast against the true world) until generation 1 of all of them arrives in ``got``; returns the team
    time of the last scan put (None: none revealed enough).  ``sample(msg, t)`` -> (p, v, _): the trajectory as
    the trackers follow it."""
    for k in range(41):  # a cell must stay occupied 3 s to trigger
        t = t_begin + 0.2 * k
        for msg in _scans_at(team, sc, g0, t, sample):
            session.put(KEYS.scan(msg.agent), msg.to_json())
        time.sleep(0.25)  # the service takes ≤ 5 scans per second per agent
        if all((a, 1) in got for a in g0):
            return t
    return None


def test_a_goal_sequence_is_replanned_and_its_schedule_republished(make_service, client_session):
    """replan_two_goals (two team goals, leaders r1, r2 then r1, r3; a box the map lacks on r1's route of leg 1)
    through a replanning service: scans taken where leg 1's leaders are planned to be make the service replan leg
    1 (the one running at the switch).  Every agent with a trajectory gets generation 1, equal to generation 0
    before switch_t (1e-6 m, m/s; r2 follows in leg 1: its derived piece is derived again); r1's clears the box;
    the leg schedule comes again as generation 1 with the leg times the trajectories have."""
    team = "rs"
    agents = ("r1", "r2", "r3")  # r4 leads in no leg: it has no trajectory
    with _planned_replan_box(make_service, client_session, team, {"t0": 0.0}, "replan_two_goals", agents) as (svc, got):
        rp = svc.replanner(team)
        assert rp is not None and rp.leaders == ["r1", "r2", "r3"]
        assert wait_until(lambda: ("legs", 0) in got)  # published after the trajectories: may come a moment later
        legs0 = got[("legs", 0)]
        assert [lg.leaders for lg in legs0.legs] == [("r1", "r2"), ("r1", "r3")]
        t1 = legs0.legs[1].t_start
        sc = load_scenario("replan_two_goals")
        g0 = {a: got[(a, 0)] for a in agents}
        _scan_until_replanned(client_session, team, sc, {a: g0[a] for a in ("r1", "r3")}, got, _traj_sample,
                              t_begin=t1)
        assert wait_until(lambda: all((a, 1) in got for a in agents) and ("legs", 1) in got, 20.0), rp.events
        ev = rp.events[-1]
        assert ev["generation"] == 1 and ev["leg"] == 1 and ev["legs_replanned"] == [1], ev
        for a in agents:
            old, new = g0[a], got[(a, 1)]
            assert new.switch_t is not None and new.switch_t > t1 and new.stamp == old.stamp
            for t in np.linspace(0.0, new.switch_t, 40):
                p0, v0, _ = _traj_sample(old, t)
                p1, v1, _ = _traj_sample(new, t)
                assert np.allclose(p0, p1, atol=1e-6) and np.allclose(v0, v1, atol=1e-6), (a, t)
        _, _, tr0 = _traj_sample(g0["r1"], 0.0)
        _, _, tr1 = _traj_sample(got[("r1", 1)], 0.0)
        assert float(np.min(sc.world.distance(tr0.positions))) < 0        # generation 0 hits the box
        assert float(np.min(sc.world.distance(tr1.positions))) > 0.105    # generation 1 clears it (r1's radius)
        legs1 = got[("legs", 1)]
        assert legs1.stamp == legs0.stamp and legs1.plan_id == legs0.plan_id
        assert legs1.legs[1].t_end == pytest.approx(float(got[("r1", 1)].t[-1]), abs=1e-9)
        assert legs1.legs[0].t_end == pytest.approx(legs1.legs[1].t_start, abs=1e-9)
        assert [lg.leaders for lg in legs1.legs] == [lg.leaders for lg in legs0.legs]


def _scans_at(team, sc, g0, t: float, sample) -> list:
    """The LidarScans the agents of ``g0`` take at team time ``t`` where generation 0 has them (cast against the true
    world, its moving discs where they are at ``t``); ``sample(msg, t)`` -> (p, v, _)."""
    from maps.moving import discs_at

    spec = LidarSpec()
    movers = discs_at(sc.moving, t) if sc.moving else None
    out = []
    for a, m in g0.items():
        p, v, _ = sample(m, t)
        pose = (float(p[0]), float(p[1]), float(np.arctan2(v[1], v[0])))
        out.append(LidarScan.of(agent=a, team=team, t=t, stamp=time.time(), pose=pose,
                                ranges=scan(np.array(pose), sc.world, spec, movers), spec=spec))
    return out


def test_a_walking_person_seen_in_the_scans_is_planned_around(make_service, client_session):
    """replan_person through a replanning service: the leaders' scans (where generation 0 has them, the person
    where it walks) make the service track the person and replan for its prediction ("mover", one mover) before
    it crosses; the new generation keeps the leaders farther from where the person really is at each time than
    generation 0 did (which runs r1 through it), and is seamless at the switch (1e-6)."""
    team = "rp"
    with _planned_replan_box(make_service, client_session, team, {"t0": 0.0}, "replan_person") as (svc, got):
        rp = svc.replanner(team)
        # step() by hand, on the test's clock (no scans come over Zenoh for this team: its worker stays idle)
        published = []
        rp.publish = published.extend
        sc = load_scenario("replan_person")
        g0 = {a: got[(a, 0)] for a in ("r1", "r2")}
        events = []
        for k in range(60):  # 10 … 22 s at 5 Hz: the person walks from y = 0.3 at 0.25 m/s
            ev = rp.step(_scans_at(team, sc, g0, 10.0 + 0.2 * k, _traj_sample))
            if ev:
                events.append(ev)
                break
        assert events and events[0]["why"] == "mover" and events[0]["movers"] == 1, (events, rp.events)
        ev = events[0]
        assert ev["status"] == "SUCCEEDED" and ev["generation"] == 1
        assert ev["switch_error_m"] <= 1e-6 and ev["switch_error_m_s"] <= 1e-6
        person = sc.moving[0]
        new = {m.agent: m for m in (AgentTrajectory.from_json(b) for k, b in published if "/trajectory" in str(k))}

        def clearance(msg):
            ts = np.arange(ev["t_switch"], msg.t[-1], 0.05)
            P = np.array([_traj_sample(msg, t)[0][:2] for t in ts])
            C = np.array([person.position(t) for t in ts])
            return float(np.min(np.hypot(*(P - C).T))) - person.radius

        assert min(clearance(new[a]) for a in ("r1", "r2")) > min(clearance(g0[a]) for a in ("r1", "r2")) + 0.1
        assert min(clearance(new[a]) for a in ("r1", "r2")) > 0.105  # beyond a burger's radius


def test_a_closed_replanner_publishes_nothing(make_service, client_session):
    """A replan that finishes after its replanner was closed (the service closing, or a new plan replacing it)
    publishes nothing: the scans that reveal the box still make it replan, but no generation goes out."""
    team = "rc"
    with _planned_replan_box(make_service, client_session, team, {"t0": 0.0}) as (svc, got):
        rp = svc.replanner(team)
        rp.close()  # its worker has ended: step() below runs as a replan still in flight at the close would
        published = []
        rp.publish = published.append
        sc = load_scenario("replan_box")
        g0 = {a: got[(a, 0)] for a in ("r1", "r2")}
        events = [ev for k in range(41) if (ev := rp.step(_scans_at(team, sc, g0, 2.0 + 0.2 * k, _traj_sample)))]
        assert events and all(e["status"] == "SUCCEEDED" for e in events), events
        assert all("generation" not in e for e in events) and not published
        time.sleep(0.5)
        assert ("r1", 1) not in got and ("r2", 1) not in got


def _refined_sample(msg: AgentTrajectory, t: float):
    from server.refined_splice import refined_state

    x, _ = refined_state(msg, t)
    return x[:2], x[2:], None


def test_a_refined_plan_is_replanned_and_stays_refined(make_service, client_session):
    """replan_box with ``refine: true``: the leaders follow refined (unicycle) trajectories; the service replans
    them on the GP plan they were refined from, starting at the refined state at the switch, and publishes
    generation 1 in the same unicycle form (server.refined_splice): equal to generation 0 before switch_t (the
    same nodes: 1e-9 m, m/s), within the issue's 1 cm and 1 cm/s at it, clear of the box after it."""
    from server.tracker.clock import TeamClock
    from server.tracker.plan import PlanTrack

    team = "rr"
    with _planned_replan_box(make_service, client_session, team, {"t0": 0.0, "refine": True}) as (svc, got):
        g0 = {a: got[(a, 0)] for a in ("r1", "r2")}
        assert all(m.theta is not None for m in g0.values())  # refined
        rp = svc.replanner(team)
        assert rp is not None, "a refined plan must get a replanner"
        sc = load_scenario("replan_box")
        _scan_until_replanned(client_session, team, sc, g0, got, _refined_sample)
        assert wait_until(lambda: ("r1", 1) in got and ("r2", 1) in got, 20.0), rp.events
        clock = TeamClock(epoch=0.0, scale=1.0)
        for a in ("r1", "r2"):
            old, new = g0[a], got[(a, 1)]
            assert new.theta is not None and new.switch_t is not None and new.t0 == old.t0 == 0.0
            o, n = PlanTrack.of(old, clock), PlanTrack.of(new, clock)
            for t in np.linspace(0.0, new.switch_t - 1e-6, 60):
                assert np.allclose(o.sample(t)[:4], n.sample(t)[:4], atol=1e-9, rtol=0), (a, t)
            s0, s1 = o.sample(new.switch_t), n.sample(new.switch_t)
            assert np.hypot(s0[0] - s1[0], s0[1] - s1[1]) <= 0.01 and np.hypot(s0[2] - s1[2], s0[3] - s1[3]) <= 0.01
        tt = np.linspace(0.0, got[("r1", 1)].t[-1], 3000)
        P0 = np.array([PlanTrack.of(g0["r1"], clock).sample(t)[:2] for t in tt])
        P1 = np.array([PlanTrack.of(got[("r1", 1)], clock).sample(t)[:2] for t in tt])
        assert float(np.min(sc.world.distance(P0))) < 0        # generation 0 hits the box
        assert float(np.min(sc.world.distance(P1))) > 0.105    # generation 1 clears it (r1's radius)
        ev = rp.events[-1]
        assert ev["generation"] == 1 and ev["switch_error_m"] <= 0.01 and ev["switch_error_m_s"] <= 0.01


def test_clock_fit_recovers_the_team_clock():
    """Team time = k·(wall − epoch): fitted from (stamp, t) pairs with millisecond publication jitter, to
    better than 10 ms of team time at time scale 8 (jitter 1 ms × 8 = 8 ms per sample, averaged)."""
    rng = np.random.default_rng(0)
    epoch, k = 1.7e9, 8.0
    fit = ClockFit()
    assert fit.team_of_wall(epoch + 1.0) is None
    for w in np.linspace(epoch + 1.0, epoch + 6.0, 60):
        fit.add(w + rng.uniform(0.0, 2e-3), k * (w - epoch))  # published up to 2 ms after the scan
    assert fit.team_of_wall(epoch + 10.0) == pytest.approx(k * 10.0, abs=0.01)
    assert fit.scale() == pytest.approx(k, rel=1e-3)  # the run's time scale


def test_clock_fit_follows_the_least_lagging_tracker():
    """A tracker short of CPU runs behind the team clock: its scans carry its simulated time, seconds older than
    their stamps.  The fit takes the clock from the least-lagging scans (a scan's time can only lag its stamp's
    team time): with one tracker on time and one 3 s behind at ×8, it is within 20 ms of the team clock; the
    least-squares offset (the average lag, 1.5 s) put the plan 1.5 s later than the trackers and called leaders
    on their plan off their tube."""
    rng = np.random.default_rng(1)
    epoch, k = 1.7e9, 8.0
    fit = ClockFit()
    for w in np.linspace(epoch + 1.0, epoch + 3.0, 120):
        late = rng.random() < 0.5                                          # two trackers, interleaved
        fit.add(w + rng.uniform(0.0, 2e-3), k * (w - epoch) - (3.0 if late else 0.0), "r2" if late else "r1")
    assert fit.scale() == pytest.approx(k, rel=1e-2)
    assert fit.team_of_wall(epoch + 3.5) == pytest.approx(k * 3.5, abs=0.02)
    P = np.asarray([p[:2] for p in fit.pairs])
    ls = float(P[:, 1].mean() + k * (epoch + 3.5 - P[:, 0].mean()))
    assert abs(ls - k * 3.5) > 1.0                                        # what the least-squares offset said


def _msg(gen: int, stamp: float = 100.0, planner: str = "pa", plan: str = "p1", x0: float = 0.0) -> AgentTrajectory:
    return AgentTrajectory(team="rb", agent="r1", plan_id=plan, planner_id=planner, stamp=stamp, role="L1", t0=0.0,
                           generation=gen, switch_t=None if gen == 0 else 1.0, t=(0.0, 1.0, 2.0),
                           x=(x0, 1.0, 2.0), y=(0.0, 0.0, 0.0), vx=(1.0, 1.0, 1.0), vy=(0.0, 0.0, 0.0))


def test_trackers_keep_the_highest_generation_whatever_the_arrival_order():
    """Competing and late messages on one trajectory key: the tracker keeps (stamp, generation, planner_id) max —
    a late older generation (a late-joiner reply, or a restarted planner's cache) does not replace a newer one,
    two planners' competing generations resolve to the same one on every tracker, and a new plan (newer stamp)
    replaces every generation of the old one."""
    import threading
    from types import SimpleNamespace as NS

    from server.tracker.core import Tracker

    def tracker():
        return NS(team="rb", _lock=threading.Lock(), _trajs={}, _traj_raw={}, _dirty=False, stats={"trajectories": 0})

    orders = [[_msg(0), _msg(2), _msg(1)], [_msg(2), _msg(0), _msg(1)], [_msg(1, planner="pb"), _msg(1, planner="pa")],
              [_msg(1, planner="pa"), _msg(1, planner="pb")]]
    kept = []
    for order in orders:
        tr = tracker()
        for m in order:
            Tracker._on_traj(tr, "k", m)
        kept.append((tr._trajs["k"].generation, tr._trajs["k"].planner_id))
    assert kept[0] == kept[1] == (2, "pa")
    assert kept[2] == kept[3] == (1, "pb")  # the same winner on every tracker
    tr = tracker()
    for m in (_msg(3), _msg(0, stamp=200.0, plan="p2", x0=0.5)):
        Tracker._on_traj(tr, "k", m)
    assert tr._trajs["k"].plan_id == "p2"


def test_goal_sequences_of_supervised_formations_are_not_replanned():
    """A supervised formation's trackers begin each leg on their own clock (once the team reached the goal), which the
    replanner's plan clock does not follow: its goal sequences get no replanner; a planned formation's do."""
    from server.planner_service import _trackers_supervise

    assert _trackers_supervise(load_scenario("ch5_three_goals"))
    assert not _trackers_supervise(load_scenario("replan_two_goals"))
    assert not _trackers_supervise(load_scenario("replan_box"))
