"""Tracker faults on loopback Zenoh: stale neighbours, a planner killed mid-run (and a new one picked up),
a tracker restarted (latest roles and trajectories, resumed pose, also with no planner alive), an agent
that disappears (E-CARGO reassignment republished).  Trackers run in threads of the test process with
sped-up simulated time; planners in-process or as `tvf serve` subprocesses ended by pid."""
from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from server.client import LatestFollower, fetch_latest
from server.keyexpr import Keys
from server.tracker import Tracker

from conftest import wait_planners, wait_until  # noqa: E402  (tests/server/conftest.py)
from test_tracker import TEAM, Running, TeamEnv, leaders_planner, open_doc  # noqa: E402
import tolerances as tol  # noqa: E402

KEYS = Keys()


def _moving(team, r: Running, t_rel: float = 3.0):
    """Wait until the run is ``t_rel`` team seconds into the leader's trajectory (bounded)."""
    assert wait_until(lambda: r.tracker.view.track is not None, 10.0)
    track = r.tracker.view.track
    team.team_time_wait(track.t0 + t_rel)
    return track


def test_stale_neighbours_follower_brakes_to_a_stop_and_resumes(router, sessions, make_service, tmp_path):
    # x6 and a 2 s stale limit: 0.33 s of wall time, so a loaded machine's late publications do not count
    stale = 2.0
    team = TeamEnv(router, sessions, tmp_path, scale=6.0)
    make_service(id="pt", planner=leaders_planner)
    try:
        rs = {a: team.start(a, stale_s=stale) for a in ("r1", "r2", "r3")}
        assert team.wait_alive(rs)
        team.plan()
        assert wait_until(lambda: rs["r3"].tracker.view.kind == "follower" and rs["r1"].tracker.view.kind == "leader", 5)
        _moving(team, rs["r1"], 2.0)
        assert wait_until(lambda: rs["r3"].tracker.mode == "following", 5.0)
        # one neighbour's states stop arriving (it drives on, unseen): the follower follows the fresh one.
        # (r2, beside the follower's path: its last known body stays where it was and is not in the way)
        rs["r2"].mute()
        team.team_time_wait(team.clock.now() + stale + 1.0)
        assert rs["r3"].tracker.mode == "following"
        # both: after the stale limit it brakes instead of chasing their old (extrapolated) states
        rs["r1"].mute()
        t_mute = team.clock.now()
        p_mute = rs["r3"].pos()
        v_mute = abs(rs["r3"].tracker.source.state().v)
        assert wait_until(lambda: rs["r3"].tracker.mode == "stopped", 10.0)
        t_stop = team.clock.now()
        p_stop = rs["r3"].pos()
        assert abs(rs["r3"].tracker.source.state().v) < 1e-3 and rs["r3"].tracker.source.state().w == 0.0
        # it moved at most: the stale window (+ one publication period, 50 Hz wall) at its speed, plus the
        # braking distance v²/(2a) at a = 0.5 m/s², plus one control step
        bound = v_mute * (stale + team.clock.scale / 50.0) + v_mute ** 2 / (2 * 0.5) + 0.22 * 0.04
        assert np.linalg.norm(p_stop - p_mute) <= bound
        modes = [e["mode"] for e in rs["r3"].tracker.events if e["event"] == "mode" and e["t"] >= t_mute - 1.0]
        assert modes[:2] == ["stopping", "stopped"]
        team.team_time_wait(t_stop + 3.0)
        assert rs["r3"].tracker.mode == "stopped"
        assert np.linalg.norm(rs["r3"].pos() - p_stop) < 0.01  # holds where it stopped
        # fresh states again: it resumes following (and catches up with its slot)
        rs["r1"].mute(False)
        rs["r2"].mute(False)
        assert wait_until(lambda: rs["r3"].tracker.mode == "following", 10.0)
    finally:
        team.close()


def test_planner_killed_mid_run_trackers_finish_and_hold_then_pick_up_a_new_planner(router, sessions, spawn_planner,
                                                                                   tmp_path):
    """`tvf serve` (fake planner) is SIGKILLed while the team drives: the trackers finish their last
    trajectory and hold its end; a new planner's plan (newer stamp) replaces it."""
    team = TeamEnv(router, sessions, tmp_path)
    try:
        pa = spawn_planner("pa")
        rs = {a: team.start(a) for a in ("r1", "r2")}
        assert team.wait_alive(rs) and wait_planners(team.session, ["pa"])
        rep1 = team.plan()
        assert wait_until(lambda: all(r.tracker.view.kind == "leader" for r in rs.values()), 5.0)
        track = _moving(team, rs["r1"], 4.0)
        os.kill(pa.pid, signal.SIGKILL)
        pa.proc.wait(timeout=10)
        assert wait_planners(team.session, ["pa"], present=False)
        assert all(r.tracker.mode == "tracking" for r in rs.values())
        team.team_time_wait(track.t_end + 6.0)
        for r in rs.values():
            tk = r.tracker
            assert wait_until(lambda: tk.mode == "holding", 5.0) and tk.view.plan_id == rep1.plan_id
            assert wait_until(lambda: np.linalg.norm(r.pos() - np.array(tk.view.track.end)) <= tol.GOAL_STOP_M, 5.0)
        # a new planner: plan from where the robots are to a new goal
        pb = spawn_planner("pb")
        assert wait_planners(team.session, ["pb"])
        doc = open_doc(goals=[[5.0, 1.5]])
        for a in doc["team"]:
            if a["id"] in rs:
                p = rs[a["id"]].pos()
                a["start"] = [float(p[0]), float(p[1]), 0.0]
        rep2 = team.plan(doc)
        assert rep2.planner_id == "pb" and rep2.plan_id != rep1.plan_id
        assert wait_until(lambda: all(r.tracker.view.track.plan_id == rep2.plan_id for r in rs.values()), 5.0)
        t_end2 = max(r.tracker.view.track.t_end for r in rs.values())
        team.team_time_wait(t_end2 + 6.0)
        for r in rs.values():
            tk = r.tracker
            assert wait_until(lambda: tk.mode == "holding", 5.0)
            assert wait_until(lambda: np.linalg.norm(r.pos() - np.array(tk.view.track.end)) <= tol.GOAL_STOP_M, 5.0)
        assert pb.proc.poll() is None
    finally:
        team.close()


def test_restarted_tracker_gets_latest_trajectory_and_roles_even_without_a_planner(router, sessions, make_service,
                                                                                  tmp_path):
    """A follower's tracker ends mid-run and starts again after the planner is gone: it resumes from its last
    published state (served by the other trackers), gets the roles and the leaders' trajectories from the
    other trackers' caches, and finishes on its slot."""
    team = TeamEnv(router, sessions, tmp_path)
    svc = make_service(id="pt", planner=leaders_planner)
    try:
        rs = {a: team.start(a, reassign_grace_s=20.0) for a in ("r1", "r2", "r3")}
        assert team.wait_alive(rs)
        rep = team.plan()
        assert wait_until(lambda: rs["r3"].tracker.view.kind == "follower", 5.0)
        track = _moving(team, rs["r1"], 5.0)
        rs["r3"].stop()
        time.sleep(0.2)  # its last publication reaches the others
        held = rs["r1"].tracker.peer_state("r3")  # the last state of r3 the team holds
        svc.close()  # no planner from here on: only the trackers hold the team's last values
        assert wait_planners(team.session, ["pt"], present=False)
        tr = Tracker(team.config("r3", reassign_grace_s=20.0), clock=team.clock).start()
        rs["r3"] = team.running["r3"] = Running(tr)  # closed at teardown like the others
        assert tr.stats["resumed"]
        # its last published state (to the 1e-9 of a JSON round trip), not the scenario start
        assert np.linalg.norm(rs["r3"].pos() - np.array([held.x, held.y])) < 1e-9
        assert held.x > 1.5  # it had driven off its start (1.0, 3.5)
        assert wait_until(lambda: tr.view.kind == "follower", 5.0)
        assert tr.view.role == "F1" and tr.view.plan_id == rep.plan_id and tr.view.generation == 0
        assert set(tr.view.leader_tracks) == {"L1", "L2"} and tr.view.shape is not None
        got = fetch_latest(team.session, KEYS.roles(TEAM))
        assert [m.plan_id for m in got.values()] == [rep.plan_id]  # served by the trackers alone
        team.team_time_wait(track.t_end + 6.0)
        assert wait_until(lambda: np.linalg.norm(rs["r3"].pos() - np.array([4.5, 3.5])) < tol.FOLLOWER_OFFSET_FINAL_M,
                          5.0)
    finally:
        team.close()


def test_agent_disappears_roles_reassigned_and_republished(router, sessions, make_service, tmp_path):
    """Leader r1 leaves for good: after the grace period the lowest alive agent republishes the roles
    (E-CARGO, generation 1) without r1; the agent that took L1 follows L1's planned trajectory and the
    remaining follower listens only to agents that are there; late joiners get generation 1."""
    team = TeamEnv(router, sessions, tmp_path)
    make_service(id="pt", planner=leaders_planner)
    roles = LatestFollower(team.session, KEYS.roles(TEAM))
    try:
        rs = {a: team.start(a) for a in ("r1", "r2", "r3", "r4")}
        assert team.wait_alive(rs)
        rep = team.plan()
        assert wait_until(lambda: all(r.tracker.view.kind != "none" for r in rs.values()), 5.0)
        _moving(team, rs["r1"], 3.0)
        gone = rs.pop("r1")
        gone.stop()
        key = KEYS.roles(TEAM)
        ok = wait_until(lambda: key in roles.latest and roles.latest[key].generation >= 1, 15.0)
        assert ok, ([e for r in rs.values() for e in r.tracker.events if e["event"].startswith("role")],
                    {a: r.tracker.role_manager.last_seen for a, r in rs.items()}, time.monotonic(), roles.latest)
        new = roles.latest[key]
        assert new.plan_id == rep.plan_id and "r1" not in new.roles
        # the unaffected leader keeps L2 (keep-bonus); L1 goes to one of the followers (the one E-CARGO rates
        # nearest to L1's planned point now; r1's stopped body deflects the follower behind it); one follower
        # role stays vacant
        assert new.roles["r2"] == "L2" and sorted(new.roles.values()) in (["F1", "L1", "L2"], ["F2", "L1", "L2"])
        # published by a role manager (the lowest alive id first; a later one may repeat the same result)
        assert new.planner_id in ("roles_r2", "roles_r3", "roles_r4") and new.generation == 1
        lead1 = next(a for a, r in new.roles.items() if r == "L1")
        fol = next(a for a, r in new.roles.items() if r.startswith("F"))
        assert new.leaders == (lead1, "r2")
        tl = rs[lead1].tracker
        assert wait_until(lambda: tl.view.kind == "leader" and tl.view.role == "L1", 5.0)
        assert tl.view.track.traj.agent == "r1"  # L1's planned trajectory
        tf = rs[fol].tracker
        assert wait_until(lambda: tf.view.generation >= 1, 5.0)
        assert tf.view.kind == "follower" and {j for j, _ in tf.view.neighbours} <= {"r2", lead1} and tf.view.neighbours
        assert any(e["event"] == "reassigned" for r in rs.values() for e in r.tracker.events)
        assert wait_until(lambda: all(r.tracker.view.roles == new.roles for r in rs.values()), 5.0)
        got = fetch_latest(team.session, key)
        assert got[key].generation == new.generation  # the newest stamp wins over the planner's generation 0
        team.team_time_wait(tl.view.track.t_end + 8.0)
        assert wait_until(lambda: tl.mode == "holding", 5.0)
        end = np.array(tl.view.track.end)
        assert wait_until(lambda: np.linalg.norm(rs[lead1].pos() - end) < tol.FOLLOWER_OFFSET_FINAL_M, 5.0)
    finally:
        roles.close()
        team.close()


def _stepped_follower(stale_s: float):
    """ch5_gp_case1's follower F1 with its two leaders' states handed in by hand (no Zenoh, golden-test style):
    ``(tracker, neighbours, publish(t))``, where ``publish(t)`` delivers both leaders' states stamped ``t``."""
    from maps.scenario import load_scenario
    from server.schema import RobotState, RoleAssignment
    from server.tracker import role_slots

    from test_golden_tracker import EPOCH, _trackers  # noqa: E402  (tests/server)

    name = "ch5_gp_case1"
    sc = load_scenario(name)
    roles = {s: r for r, s in role_slots(sc).items()}
    leaders = tuple(sorted(a for a, r in roles.items() if r.startswith("L")))
    me = next(a for a, r in roles.items() if r == "F1")
    tr = _trackers(name, [me], {}, stale_s=stale_s)[me]
    tr.offer_roles(RoleAssignment(team=name, plan_id="p", planner_id="q", stamp=100.0, roles=roles, leaders=leaders))

    def publish(t):
        for a in leaders:  # at rest on their starts: the follower's slot target does not move
            x, y, yaw = sc.agent(a).start
            tr._raw_states[a] = RobotState(team=name, agent=a, stamp=EPOCH + t, t=t, x=x, y=y, yaw=yaw, vx=0.0, vy=0.0).to_json()
    return tr, leaders, publish


def test_a_tracker_late_by_its_own_stall_does_not_take_its_neighbours_for_silent():
    """The stale window is ``stale_s`` plus this loop's own lateness (Tracker.stale_window): a follower whose own
    loop wakes 5 s late (its process stalled: it could not have heard anything either) still follows on states
    5.5 s old; on time, the same neighbours silent for longer than ``stale_s`` make it brake."""
    stale = 1.0
    tr, leaders, publish = _stepped_follower(stale)
    publish(0.0)
    tr.spin(tr.dt)
    assert tr.view.kind == "follower" and tr.mode == "following"
    # a stall: the next wake-up is 5 s late; the burst runs with states up to 5 s + one step old
    publish(0.5)
    t_wake = 5.5
    tr.spin(t_wake)
    assert tr.stale_window() == pytest.approx(stale + t_wake - 2 * tr.dt, abs=1e-9)
    assert tr.mode == "following"
    assert tr.peer_position(leaders[0], tr.sim_t)[4]
    # the stalled neighbours' queued states arrive; on time from here (one step per spin), and silent again:
    # after stale_s of it the follower brakes
    publish(t_wake)
    modes = []
    while tr.sim_t < t_wake + 2.0 * stale:
        tr.spin(tr.sim_t + tr.dt)
        modes.append((round(tr.sim_t, 6), tr.mode))
        assert tr.stale_window() == pytest.approx(stale, abs=1e-9)
    stop_at = next(t for t, m in modes if m != "following")
    # a step at t sees the state of t_wake fresh while t - t_wake <= stale_s (steps are taken at sim_t before
    # it advances by dt): the first non-following record is within one step after t_wake + stale_s
    assert t_wake + stale < stop_at <= t_wake + stale + 2 * tr.dt + 1e-9, modes[:5]
    assert modes[-1][1] in ("stopping", "stopped")
