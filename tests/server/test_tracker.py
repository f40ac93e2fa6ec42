"""Tracker clients (server.tracker): plan sampling, roles → slots, topology, formation shape, E-CARGO
reassignment, config checks, and trackers on loopback Zenoh (leader reaches the end of its trajectory,
follower keeps its offset, ROS 2 odometry, external state source, CLI flags).

Trackers run in threads of the test process (each with its own client session to an in-process router)
with simulated time sped up; every wait is bounded and every tracker is closed at teardown."""
from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
import yaml

from server.client import LatestFollower
from server.keyexpr import Keys
from server.schema import AgentTrajectory, RobotState
from server.tracker import (PlanTrack, ShapeTransform, TeamClock, Tracker, TrackerConfig, role_slots, topology_for)
from server.tracker.formation import travel_direction

from conftest import wait_until  # noqa: E402  (tests/server/conftest.py)
import tolerances as tol  # noqa: E402

KEYS = Keys()
TEAM = "open4"
SCALE = 12.0  # simulated seconds per wall second in these tests


# --------------------------------------------------------------------------- shared helpers (also test_faults.py)
def open_doc(**over) -> dict:
    """An obstacle-free 8 m x 6 m field, four burgers in a 1 m square, team goal 3.5 m ahead."""
    doc = {"schema": "tvf.scenario/1", "name": TEAM,
           "world": {"bounds": [0, 0, 8, 6], "resolution": 0.1, "obstacles": []},
           "team": [{"id": "r1", "type": "burger", "start": [2.0, 3.5, 0.0]},
                    {"id": "r2", "type": "burger", "start": [2.0, 2.5, 0.0]},
                    {"id": "r3", "type": "burger", "start": [1.0, 3.5, 0.0]},
                    {"id": "r4", "type": "burger", "start": [1.0, 2.5, 0.0]}],
           "goals": [[5.0, 3.0]],
           "formation": {"name": "square", "offsets": {"r1": [0.5, 0.5], "r2": [0.5, -0.5], "r3": [-0.5, 0.5],
                                                     "r4": [-0.5, -0.5]}},
           "parameters": {"planner": {"total_time": 16.0, "n_support": 17}, "sim": {"dt": 0.04}}}
    doc.update(over)
    return doc


def leaders_planner(job) -> dict:
    """Zero-time planner for tests: straight lines for the *leader* slots only (like the GPMP2 layer: roles L1..
    for the leader slots, F1.. for the others), every agent gets a role, formation offsets in the document."""
    sc = job.scenario
    slots = role_slots(sc)
    n = int(job.planner_params.get("n_support", 17))
    T = float(job.planner_params.get("total_time", 16.0))
    goal = np.asarray(sc.goals[0], dtype=float)
    agent_of_slot = {a.id: a.id for a in sc.agents}  # identity: slot ids are the scenario's agent ids
    roles = {agent_of_slot[s]: r for r, s in slots.items()}
    agents = {}
    for r, s in slots.items():
        if not r.startswith("L"):
            continue
        a = sc.agent(agent_of_slot[s])
        p0 = np.asarray(a.start[:2], dtype=float)
        g = goal + np.asarray(sc.formation.offsets[s], dtype=float)
        ts = np.linspace(0.0, T, n)
        v = (g - p0) / T
        agents[a.id] = {"t": ts.tolist(), "x": (p0[0] + v[0] * ts).tolist(), "y": (p0[1] + v[1] * ts).tolist(),
                        "vx": [float(v[0])] * n, "vy": [float(v[1])] * n, "role": r}
    doc = {"schema": "tvf.trajectory/1", "scenario": sc.name, "status": "SUCCEEDED", "roles": roles,
           "leaders": [a for a in agents], "goal": goal.tolist(),
           "formation": {"name": "square", "offsets": {a: list(map(float, sc.formation.offsets[a])) for a in roles}},
           "agents": agents}
    return {"status": "SUCCEEDED", "trajectory": doc, "roles": roles, "leaders": list(agents), "iterations": 0,
            "solve_time_s": 0.0, "min_clearance_m": None, "message": "straight leaders (test)"}


def recorded(tracker, times) -> np.ndarray:
    """(T, 2) positions of a tracker's run record interpolated at team ``times``."""
    r = tracker._rec
    n = min(len(r["t"]), len(r["x"]), len(r["y"]))  # the tracker thread may be appending
    t, x, y = r["t"][:n], r["x"][:n], r["y"][:n]
    return np.stack((np.interp(times, t, x), np.interp(times, t, y)), axis=1)


class Running:
    """A tracker running in a thread; ``stop()`` ends the loop and closes it (bounded)."""

    def __init__(self, tracker: Tracker):
        self.tracker = tracker
        self.stop_event = threading.Event()
        self.thread = threading.Thread(target=tracker.run, args=(self.stop_event,), daemon=True)
        self.thread.start()

    def pause(self):
        """Stop the loop but keep the session (the robot freezes and stops publishing)."""
        self.stop_event.set()
        self.thread.join(timeout=5)
        assert not self.thread.is_alive()

    def resume(self):
        self.stop_event = threading.Event()
        self.thread = threading.Thread(target=self.tracker.run, args=(self.stop_event,), daemon=True)
        self.thread.start()

    def mute(self, on: bool = True):
        """Drop this tracker's state publications (a network fault): the robot drives on, unseen."""
        tr = self.tracker
        if on:
            tr.publish_state = lambda: None
        else:
            tr.__dict__.pop("publish_state", None)

    def stop(self):
        self.pause()
        self.tracker.close()

    def pos(self):
        s = self.tracker.source.state()
        return np.array([s.x, s.y])


class TeamEnv:
    """Scenario file, team clock, trackers in threads and a client session, all on one loopback router."""

    def __init__(self, router, sessions, tmp_path, doc=None, scale=SCALE):
        self.router = router
        self.ep = router.endpoints[0]
        self.doc = doc or open_doc()
        self.path = tmp_path / f"{self.doc['name']}.yaml"
        self.path.write_text(yaml.safe_dump(self.doc))
        self.clock = TeamClock(epoch=time.time(), scale=scale)
        self.session = sessions("client")
        self.running: dict[str, Running] = {}

    def config(self, agent, **kw) -> TrackerConfig:
        base = dict(agent=agent, scenario=str(self.path), team=TEAM, connect=(self.ep,), time_scale=self.clock.scale,
                    epoch=self.clock.epoch, rate_hz=50.0, stale_s=2.0, reassign_grace_s=0.6)
        base.update(kw)
        return TrackerConfig(**base)

    def start(self, agent, **kw) -> Running:
        tr = Tracker(self.config(agent, **kw), clock=self.clock).start()
        r = Running(tr)
        self.running[agent] = r
        return r

    def plan(self, doc=None, timeout=10.0):
        from server import client

        return client.plan({"inline": doc or self.doc, "team": TEAM}, timeout, session=self.session)

    def wait_alive(self, agents, timeout=10.0) -> bool:
        def ok():
            seen = set()
            for rep in self.session.liveliness().get(KEYS.alive_trackers, timeout=0.5):
                if rep.ok is not None:
                    seen.add(str(rep.ok.key_expr).rsplit("/", 1)[-1])
            return set(agents) <= seen
        return wait_until(ok, timeout, 0.05)

    def team_time_wait(self, t_team: float, cap_s: float = 20.0):
        """Sleep until the team clock reads ``t_team`` (bounded by ``cap_s`` wall seconds)."""
        left = min(cap_s, max(0.0, self.clock.wall_of_team(t_team) - time.time()))
        time.sleep(left)

    def close(self):
        for r in self.running.values():
            try:
                r.stop()
            except Exception:
                pass


@pytest.fixture
def team(router, sessions, make_service, tmp_path):
    env = TeamEnv(router, sessions, tmp_path)
    env.service = make_service(id="pt", planner=leaders_planner)
    yield env
    env.close()


# --------------------------------------------------------------------------- pure pieces
def test_plan_track_matches_planner_trajectory():
    """PlanTrack's Hermite evaluation equals planner.Trajectory.sample (same GP formula) inside, before and
    after the support times; tolerance 1e-9: both evaluate the same cubic in double precision."""
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.3, 1.2, 12))
    t -= t[0]
    x, y = rng.normal(size=12).cumsum(), rng.normal(size=12).cumsum()
    vx, vy = rng.normal(size=12), rng.normal(size=12)
    m = AgentTrajectory(team="t", agent="a", plan_id="p", planner_id="q", stamp=10.0, t0=5.0, t=tuple(t), x=tuple(x),
                        y=tuple(y), vx=tuple(vx), vy=tuple(vy))
    ref = m.to_planner_trajectory()
    tr = PlanTrack.of(m, TeamClock(epoch=0.0))
    assert tr.t0 == 5.0 and tr.t_end == pytest.approx(5.0 + t[-1])
    knots = set(t[1:-1].tolist())
    for tau in np.concatenate([rng.uniform(t[0], t[-1], 50), t[1:-1], [-1.0, t[-1] + 2.0]]):
        p, v, a = ref.sample(float(tau))
        got = tr.sample(5.0 + float(tau))
        np.testing.assert_allclose(got[:2], p, atol=1e-9)
        np.testing.assert_allclose(got[2:4], v, atol=1e-9)
        if float(tau) not in knots:  # the acceleration of a cubic spline jumps at its knots (one-sided there)
            np.testing.assert_allclose(got[4:6], a, atol=1e-9)


def test_plan_track_time_origin_from_stamp():
    """Without t0 the trajectory starts at its publication stamp on the team clock (the same for every tracker)."""
    m = AgentTrajectory(team="t", agent="a", plan_id="p", planner_id="q", stamp=1010.0, t=(0.0, 1.0), x=(0.0, 1.0),
                        y=(0.0, 0.0), vx=(1.0, 1.0), vy=(0.0, 0.0))
    tr = PlanTrack.of(m, TeamClock(epoch=1000.0, scale=4.0))
    assert tr.t0 == pytest.approx(40.0)
    assert tr.position(40.5) == pytest.approx((0.5, 0.0))


@pytest.mark.parametrize("name", ["ch5_gp_case1", "ch5_three_goals", "ch5_three_goals_hex", "ch6_hetero",
                                  "ch3_six_agents", "ch6_circle", "ch6_tri_line", "ch5_decentralised"])
def test_role_slots_match_planning_layer(name):
    """role -> slot recomputed from the scenario agrees with server.planning.build_problem's roles (the roles
    the planner publishes) when agents sit on their own slots; also for a point reference planned in layers
    (ch3_six_agents: roles L1..L4 over the ground and quadrotor layers, F1, F2 — an empty mapping there left
    the followers without a slot, waiting) and for reference scenarios."""
    from maps.scenario import load_scenario
    from server.planning import build_problem

    sc = load_scenario(name)
    setup = build_problem(sc)
    slots = role_slots(sc)
    for agent, role in setup.roles.items():
        assert slots[role] == setup.slot_of[agent], (agent, role)


def test_topology_follows_roles_and_skips_vacant_slots():
    from maps.scenario import load_scenario

    sc = load_scenario("ch5_gp_case1")
    slots = role_slots(sc)
    topo = topology_for(sc, {"r1": "L1", "r2": "L2", "r3": "F1", "r4": "F2"}, slots)
    assert topo["r1"] == () and topo["r2"] == ()
    assert set(topo["r3"]) == {"r1", "r2"}            # the follower nearest the leaders listens to both
    assert len(topo["r4"]) == 2 and "r4" not in topo["r4"]
    # r1 gone, r3 took L1: the remaining follower listens only to agents that are there
    topo2 = topology_for(sc, {"r3": "L1", "r2": "L2", "r4": "F2"}, slots)
    assert topo2["r3"] == () and set(topo2["r4"]) <= {"r2", "r3"} and topo2["r4"]


class _Line:
    """A stand-in track: p(t) = p0 + v t (sample returns position, velocity, zero acceleration)."""

    def __init__(self, p0, v):
        self.p0, self.v = np.asarray(p0, float), np.asarray(v, float)

    def sample(self, t):
        p = self.p0 + self.v * t
        return p[0], p[1], self.v[0], self.v[1], 0.0, 0.0


def test_shape_transform_scales_laterally_and_delays_by_the_longitudinal_offset():
    """Leaders 1 m apart in formation -> offsets unchanged; leaders converging -> a follower's lateral offset
    scales with the leader spacing the leaders had when they were where the follower is."""
    oa, ob = (0.5, 0.5), (0.5, -0.5)
    same = ShapeTransform(_Line((0, 0.5), (0.2, 0)), _Line((0, -0.5), (0.2, 0)), oa, ob, forward=(1.0, 0.0))
    assert same.offset((-0.5, 0.5), 3.0) == pytest.approx((-0.5, 0.5))
    # leader spacing shrinks linearly from 1 m at t=0 to 0.5 m at t=5 s while they advance at 0.2 m/s
    conv = ShapeTransform(_Line((0, 0.5), (0.2, -0.05)), _Line((0, -0.5), (0.2, 0.05)), oa, ob, forward=(1.0, 0.0),
                          delay=True)
    lat_leader = conv.offset(oa, 5.0)
    assert lat_leader[1] == pytest.approx(0.25, abs=1e-3)       # leaders themselves: no delay, s = 0.5
    # the follower 1 m behind takes the shape of 1 m / 0.2 m/s (midpoint speed) = 5 s earlier: t = 0, s = 1
    assert conv.offset((-0.5, 0.5), 5.0)[1] == pytest.approx(0.5, abs=1e-3)
    nodelay = ShapeTransform(conv.track_a, conv.track_b, oa, ob, forward=(1.0, 0.0), delay=False)
    assert nodelay.offset((-0.5, 0.5), 5.0)[1] == pytest.approx(0.25, abs=1e-3)
    # a leader line turned by 90° turns the shape with it
    rot = ShapeTransform(_Line((-0.5, 0), (0, 0)), _Line((0.5, 0), (0, 0)), oa, ob, forward=(1.0, 0.0), delay=False)
    assert rot.offset((-0.5, 0.5), 0.0) == pytest.approx((0.0, -1.0))  # (-1, 0.5) turned by +90° about c0
    from maps.scenario import load_scenario

    assert travel_direction(load_scenario("ch5_gp_case1")) == pytest.approx((1.0, 0.0))


def test_reassign_roles_fills_the_leader_role_of_a_gone_agent():
    """E-CARGO: r1 (L1) disappears -> the nearest remaining agent takes L1, the leader L2 keeps its role, and one
    follower role stays vacant (3 agents for 4 roles; the best subset is kept)."""
    pytest.importorskip("qpsolvers")
    from server.role_manager import reassign_roles

    roles = {"r1": "L1", "r2": "L2", "r3": "F1", "r4": "F2"}
    pos = {"r2": (5.0, 2.5), "r3": (4.0, 3.5), "r4": (4.0, 2.5)}
    rpos = {"L1": (5.0, 3.5), "L2": (5.0, 2.5), "F1": (4.0, 3.5), "F2": (4.0, 2.5)}
    new = reassign_roles(agents=["r1", "r2", "r3", "r4"], roles=roles, alive={"r2", "r3", "r4"}, positions=pos,
                         role_positions=rpos)
    assert "r1" not in new and new["r2"] == "L2"
    assert sorted(new.values()) == ["F2", "L1", "L2"] and new["r3"] == "L1"
    # two agents left for two leader roles: both lead
    new2 = reassign_roles(agents=["r1", "r2", "r3", "r4"], roles=roles, alive={"r3", "r4"}, positions=pos,
                          role_positions=rpos)
    assert sorted(new2.values()) == ["L1", "L2"] and new2["r3"] == "L1"
    # nobody gone: nothing changes
    assert reassign_roles(agents=list(roles), roles=roles, alive=set(roles), positions={**pos, "r1": (5, 3.5)},
                          role_positions=rpos) == roles


def test_simulated_unicycle_matches_the_controllers_plant():
    """The tracker's scalar plant equals controllers.models (saturate_unicycle + unicycle_step) step by step,
    saturation included; 1e-12: the same closed-form arc in double precision."""
    from controllers.errors import InvalidCommandError
    from controllers.models import saturate_unicycle, unicycle_step
    from server.tracker import SimulatedUnicycle

    rng = np.random.default_rng(7)
    sim = SimulatedUnicycle((1.0, 2.0, 3.0), v_max=0.22, omega_max=2.84)
    pose = np.array([[1.0, 2.0, 3.0]])
    for _ in range(300):
        v, w, dt = rng.uniform(-0.4, 0.4), rng.uniform(-4, 4) * (rng.random() > 0.1), rng.uniform(0.005, 0.1)
        sim.apply((v, w), dt)
        vs, ws, _ = saturate_unicycle(np.array([v]), np.array([w]), np.array([0.22]), np.array([2.84]))
        pose = unicycle_step(pose, vs, ws, dt)
        np.testing.assert_allclose(sim.pose, pose, atol=1e-12)
        assert sim.v == vs[0] and sim.w == ws[0]
    with pytest.raises(InvalidCommandError, match="non-finite"):
        sim.apply((float("nan"), 0.0), 0.02)


@pytest.mark.parametrize("kw, msg", [
    ({"connect": ("tcp/10.1.2.3:7447",)}, "not loopback"),
    ({"rate_hz": 0.0}, "rate_hz"),
    ({"time_scale": -1.0}, "time_scale"),
    ({"stale_s": float("nan")}, "stale_s"),
    ({"agent": "bad id"}, "agent id"),
    ({"state_source": "ros"}, "state_source"),
    ({"start": (1.0, float("inf"))}, "start"),
])
def test_tracker_config_rejects_bad_values(kw, msg):
    from server.errors import ConfigError, InvalidIdError

    base = dict(agent="r1", scenario="ch5_gp_case1")
    base.update(kw)
    with pytest.raises((ConfigError, InvalidIdError), match=msg):
        TrackerConfig(**base)


# --------------------------------------------------------------------------- trackers on zenoh
def test_leader_follows_its_published_trajectory_to_the_end(team):
    """A leader tracker picks up its role's trajectory, tracks it (sped-up time) and holds its end point."""
    r1 = team.start("r1")
    assert team.wait_alive(["r1"])
    assert r1.tracker.mode == "waiting"
    rep = team.plan()
    assert rep.roles["r1"] == "L1"
    assert wait_until(lambda: r1.tracker.view.kind == "leader", 5.0)
    track = r1.tracker.view.track
    assert track.plan_id == rep.plan_id and track.role == "L1"
    team.team_time_wait(track.t_end + 6.0)
    assert wait_until(lambda: r1.tracker.mode == "holding", 5.0)
    end = np.array(track.end)
    # TSMC stops within its goal radius of a point at rest (SPEC §3.5 acceptance bound); bounded wait: a
    # loaded machine may run the tracker's loop late (it catches up in bursts)
    assert wait_until(lambda: np.linalg.norm(r1.pos() - end) <= tol.GOAL_STOP_M, 5.0), r1.pos()
    st = r1.tracker.stats
    assert st["collisions_obstacle"] == 0 and st["published"] > 10
    # the state on the wire says so too
    got = {}
    sub = team.session.declare_subscriber(KEYS.state("r1"), lambda s: got.setdefault("m", RobotState.from_json(
        s.payload.to_bytes())))
    try:
        assert wait_until(lambda: "m" in got, 3.0)
    finally:
        sub.undeclare()
    m = got["m"]
    assert m.role == "L1" and m.mode == "holding" and m.team == TEAM
    assert math.hypot(m.x - end[0], m.y - end[1]) <= tol.GOAL_STOP_M


def test_follower_keeps_its_offset(team):
    """A follower (F1, receiving from both leaders) holds its slot relative to the leaders while they drive,
    and ends on the team goal plus its offset."""
    rs = {a: team.start(a) for a in ("r1", "r2", "r3")}
    assert team.wait_alive(rs)
    # the leaders drive at 80 % of the burger's 0.22 m/s (3.5 m in 20 s): a follower needs a speed margin to
    # close a gap it fell behind by (at 16 s the leaders ran at 0.219 m/s, and a deficit from one late loop stayed)
    rep = team.plan(open_doc(parameters={"planner": {"total_time": 20.0, "n_support": 21}, "sim": {"dt": 0.04}}))
    assert rep.roles["r3"] == "F1"
    assert wait_until(lambda: rs["r3"].tracker.view.kind == "follower", 5.0)
    assert {j for j, _ in rs["r3"].tracker.view.neighbours} == {"r1", "r2"}
    assert wait_until(lambda: rs["r1"].tracker.view.kind == "leader", 5.0)
    track = rs["r1"].tracker.view.track
    t_end = track.t_end
    assert wait_until(lambda: rs["r1"].tracker.mode == "holding", 30.0)
    team.team_time_wait(t_end + 6.0)
    assert wait_until(lambda: np.linalg.norm(rs["r3"].pos() - np.array([4.5, 3.5])) < tol.FOLLOWER_OFFSET_FINAL_M, 5.0)
    # formation keeping while moving, on the trackers' own records (positions at the same team time; a
    # thread that was scheduled late does not count as a formation error): observed ≤ 5 cm
    grid = np.arange(track.t0 + 4.0, t_end, 0.1)
    P = {a: recorded(r.tracker, grid) for a, r in rs.items()}
    errs = np.linalg.norm(P["r3"] - (0.5 * (P["r1"] + P["r2"]) + np.array([-1.0, 0.5])), axis=1)
    assert errs.size > 50 and errs.max() < tol.FOLLOWER_OFFSET_MOVING_M
    assert rs["r3"].tracker.mode == "following"
    assert all(r.tracker.stats["collisions_agent"] == 0 for r in rs.values())


def test_ros2_odometry_and_path(team):
    """With ros2=True a tracker publishes nav_msgs/Odometry (CDR) on <agent>/odom and its followed trajectory
    as nav_msgs/Path on <agent>/plan."""
    from server.ros2 import odometry_cdr_to_state, path_cdr_to_arrays

    got = {"odom": [], "plan": []}
    subs = [team.session.declare_subscriber(KEYS.ros2_odom("r1"), lambda s: got["odom"].append(s.payload.to_bytes())),
            team.session.declare_subscriber("r1/formation_plan", lambda s: got["plan"].append(s.payload.to_bytes()))]
    try:
        r1 = team.start("r1", ros2=True)
        assert team.wait_alive(["r1"])
        team.plan()
        assert wait_until(lambda: got["odom"] and got["plan"], 5.0)
    finally:
        for s in subs:
            s.undeclare()
    st = odometry_cdr_to_state(got["odom"][-1])
    # the odometry is the state at its stamp (wall time, on the team clock): the tracker's own record there, to the
    # 1e-4 m rounding of the record plus one control step of motion (0.22 m/s x 0.04 s)
    assert st.agent == "r1"
    t_st = r1.tracker.clock.team_of_wall(st.t)
    assert np.linalg.norm(np.array([st.x, st.y]) - recorded(r1.tracker, [t_st])[0]) < 0.22 * 0.04 + 1e-4
    path = path_cdr_to_arrays(got["plan"][-1])
    assert path["frame_id"] == "map" and path["xyz"].shape[0] == r1.tracker.view.track.traj.t.__len__()


def test_external_state_source_over_zenoh(team):
    """state_source='zenoh': the tracker reads odometry (tvf.robot_state JSON) from a key and sends Twist
    commands; a stand-in robot integrates them, and the tracker drives it along the leader trajectory."""
    from controllers.models import unicycle_step
    from server.tracker.plant import twist_from_cdr

    pose = np.array([[2.0, 3.5, 0.0]])
    cmd = {"v": 0.0, "w": 0.0}
    stop = threading.Event()
    sub = team.session.declare_subscriber("ext/r1/cmd_vel", lambda s: cmd.update(zip(("v", "w"), twist_from_cdr(
        s.payload.to_bytes()))))

    def robot():  # integrates the last command at 20 ms steps of team time; publishes odometry
        nonlocal pose
        t_last = team.clock.now()
        n = 0
        while not stop.is_set() and n < 20000:
            n += 1
            time.sleep(0.005)
            t = team.clock.now()
            pose = unicycle_step(pose, np.array([min(max(cmd["v"], -0.22), 0.22)]),
                                 np.array([min(max(cmd["w"], -2.8), 2.8)]), t - t_last)
            t_last = t
            x, y, th = pose[0]
            team.session.put("ext/r1/odom", RobotState(agent="r1", t=t, stamp=time.time(), x=x, y=y, yaw=th,
                                                        vx=cmd["v"] * math.cos(th), vy=cmd["v"] * math.sin(th),
                                                        yaw_rate=cmd["w"]).to_json())
    th = threading.Thread(target=robot, daemon=True)
    th.start()
    try:
        r1 = team.start("r1", state_source="zenoh", odom_key="ext/r1/odom", cmd_key="ext/r1/cmd_vel")
        assert wait_until(lambda: r1.tracker.source.state() is not None, 5.0)
        team.plan()
        assert wait_until(lambda: r1.tracker.view.kind == "leader", 5.0)
        t_end = r1.tracker.view.track.t_end
        team.team_time_wait(t_end + 6.0)
        end = np.array(r1.tracker.view.track.end)
        # the loop closes over Zenoh (odometry and commands each a few ms old at x12 time): 0.1 m
        assert wait_until(lambda: np.linalg.norm(pose[0, :2] - end) < tol.EXTERNAL_SOURCE_END_M, 5.0), pose
        assert r1.tracker.source.received > 20
    finally:
        stop.set()
        th.join(timeout=5)
        sub.undeclare()


def test_track_cli_flags(router, tmp_path, capsys):
    """`tvf track` exit codes: unknown agent or non-loopback endpoint 2, router unreachable 3; a run with
    --lifetime ends 0 and writes its log."""
    import json
    import signal

    from server.cli import main
    from server.transport import free_port

    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}  # main() installs its own
    try:
        _track_cli_flags(router, tmp_path, capsys, main, free_port, json)
    finally:
        for sig, h in saved.items():
            signal.signal(sig, h)


def _track_cli_flags(router, tmp_path, capsys, main, free_port, json):
    p = tmp_path / "open4.yaml"
    p.write_text(yaml.safe_dump(open_doc()))
    assert main(["track", "--agent", "zz", "--scenario", str(p), "--connect", router.endpoints[0]]) == 2
    assert main(["track", "--agent", "r1", "--scenario", str(p), "--connect", "tcp/192.168.0.1:7447"]) == 2
    assert main(["track", "--agent", "r1", "--scenario", str(p), "--rate", "0"]) == 2
    assert main(["track", "--agent", "r1", "--scenario", str(p), "--connect", f"tcp/127.0.0.1:{free_port()}",
                 "--connect-timeout", "0.2"]) == 3
    log = tmp_path / "r1.json"
    assert main(["track", "--agent", "r1", "--scenario", str(p), "--connect", router.endpoints[0], "--lifetime", "0.6",
                 "--time-scale", "5", "--rate", "10", "--stale", "1", "--dt", "0.05", "--no-avoid", "--ros2",
                 "--start", "1.5,2.0,0.3", "--no-resume", "--no-role-manager", "--reassign-grace", "1",
                 "--log", str(log)]) == 0
    out = capsys.readouterr().out
    assert "ready at (1.50, 2.00)" in out and "stopping in mode waiting" in out
    d = json.loads(log.read_text())
    assert d["agent"] == "r1" and d["dt"] == 0.05 and d["samples"]["t"] and d["stats"]["published"] >= 1
    # team, epoch, prefix and ROS 2 namespace: states on the custom prefix, odometry under the namespace
    from server.transport import TransportConfig, open_session

    s = open_session(TransportConfig(mode="client", connect=router.endpoints))
    seen = {"state": 0, "odom": 0}
    subs = [s.declare_subscriber("lab/v9/robots/r1/state", lambda _: seen.__setitem__("state", seen["state"] + 1)),
            s.declare_subscriber("sim/r1/odom", lambda _: seen.__setitem__("odom", seen["odom"] + 1))]
    try:
        assert main(["track", "--agent", "r1", "--scenario", str(p), "--connect", router.endpoints[0], "--team", "blue",
                     "--epoch", "1000", "--prefix", "lab/v9", "--ros2", "--ros2-namespace", "sim", "--lifetime", "0.8",
                     "--rate", "20", "--log", str(log)]) == 0
        time.sleep(0.2)
    finally:
        for x in subs:
            x.undeclare()
        s.close()
    d = json.loads(log.read_text())
    assert d["team"] == "blue" and d["epoch"] == 1000.0 and seen["state"] >= 3 and seen["odom"] >= 3
    # an external state source without odometry: ready, waits, ends cleanly
    assert main(["track", "--agent", "r1", "--scenario", str(p), "--connect", router.endpoints[0], "--state-source",
                 "zenoh", "--odom-key", "ext/r1/odom", "--cmd-key", "ext/r1/cmd", "--lifetime", "0.3"]) == 0
    assert "waiting for odometry" in capsys.readouterr().out


def test_quadrotor_tracker_follows_its_trajectory(router, sessions, make_service, tmp_path):
    """A crazyflie's tracker runs the built-in quadrotor plant (linear Crazyflie axes, exact ZOH) with the
    fast TSMC of SPEC §3.3 towards its trajectory and ends near its end point, flying above the ground."""
    from server.planner_service import straight_line_planner

    doc = {"schema": "tvf.scenario/1", "name": TEAM, "world": {"bounds": [0, 0, 6, 4], "resolution": 0.1},
           "team": [{"id": "q1", "type": "crazyflie", "start": [1.0, 1.0], "z": 1.0, "goals": [[4.0, 2.5]]}],
           "parameters": {"planner": {"total_time": 12.0, "n_support": 13}, "sim": {"dt": 0.02}}}
    env = TeamEnv(router, sessions, tmp_path, doc=doc)
    make_service(id="pq", planner=straight_line_planner)
    try:
        q = env.start("q1")
        assert env.wait_alive(["q1"])
        env.plan()
        assert wait_until(lambda: q.tracker.view.kind == "leader", 5.0)
        track = q.tracker.view.track
        env.team_time_wait(track.t_end + 10.0)
        assert wait_until(lambda: q.tracker.mode == "holding", 5.0)
        assert wait_until(lambda: math.hypot(q.pos()[0] - 4.0, q.pos()[1] - 2.5) < tol.QUAD_TRACKER_END_M, 5.0)
        assert q.tracker.current_state().z == 1.0
        assert np.max(np.abs(q.tracker.source.attitude)) < math.radians(10.0)  # linear-model validity
    finally:
        env.close()
