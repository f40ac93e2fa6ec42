"""Chapters 5–6 in the tracker processes (server.tracker.team): scans on Zenoh, the formation supervisor replica
in every tracker, the coordinator's formation state, leg schedules, ζ and the quadrotor's height, the
decentralised centre, and a stale neighbour while shaping.

Pure pieces run without Zenoh; the rest runs trackers in threads of this process (each with its own client
session to an in-process loopback router, scouting off) on small synthetic scenarios written to tmp_path,
with sped-up team time.  Every wait is bounded; every tracker is closed at teardown."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from server.keyexpr import Keys
from server.schema import FormationState, LegEntry, LidarScan, TeamLegs, parse
from server.tracker import Tracker
from server.tracker.formation import role_slots
from server.tracker.team import Decision, DecentralisedCentre, FormationReplica, formation_kind

from conftest import wait_until  # noqa: E402  (tests/server/conftest.py)
from test_tracker import TeamEnv  # noqa: E402

KEYS = Keys()
TEAM = "fteam"
SCALE = 4.0


# --------------------------------------------------------------------------- scenarios and test planners
def gap_doc(**over) -> dict:
    """Four burgers in a 1 m square heading +x through a 0.9 m gap in a wall at x = 3.5 (SPEC §5.2, Fig 5.8 in
    small): the square must shrink to pass and expand after."""
    doc = {"schema": "tvf.scenario/1", "name": TEAM,
           "world": {"bounds": [-1.0, -3.0, 7.5, 3.0], "resolution": 0.05, "obstacles": [
               {"type": "wall", "start": [3.5, -3.0], "end": [3.5, -0.45], "thickness": 0.2},
               {"type": "wall", "start": [3.5, 0.45], "end": [3.5, 3.0], "thickness": 0.2}]},
           "team": [{"id": "r1", "type": "burger", "start": [0.8, 0.5, 0.0]},
                    {"id": "r2", "type": "burger", "start": [0.8, -0.5, 0.0]},
                    {"id": "r3", "type": "burger", "start": [-0.2, 0.5, 0.0]},
                    {"id": "r4", "type": "burger", "start": [-0.2, -0.5, 0.0]}],
           "goals": [[5.8, 0.0]],
           "formation": {"name": "square", "offsets": {"r1": [0.5, 0.5], "r2": [0.5, -0.5], "r3": [-0.5, 0.5],
                                                     "r4": [-0.5, -0.5]}},
           "topology": "auto",
           "parameters": {"formation": {"clearance": 0.3, "p": 0.33, "expand_after_all": True},
                          "sim": {"dt": 0.05, "goal_tolerance": 0.1}}}
    doc.update(over)
    return doc


def _smooth(a, b, T, ts):
    """Smoothstep from a to b over [0, T] (rest at both ends): positions and velocities at ts."""
    s = np.clip(ts / T, 0.0, 1.0)[:, None]
    h = 3 * s ** 2 - 2 * s ** 3
    dh = (6 * s - 6 * s ** 2) / T
    a, b = np.asarray(a, float), np.asarray(b, float)
    return a + (b - a) * h, (b - a) * dh


def _entry(P, V, ts, role):
    return {"t": ts.tolist(), "x": P[:, 0].tolist(), "y": P[:, 1].tolist(), "vx": V[:, 0].tolist(),
            "vy": V[:, 1].tolist(), "role": role}


def squeeze_planner(T=42.0, wall_x=3.5, squeeze=0.36, n=85):
    """A zero-time planner that does what GPMP2 with the formation factor does through a gap: the leaders move
    with the formation centre (smoothstep, rest at the ends) and their lateral spacing shrinks to ``squeeze`` of
    nominal within 0.6 m of the wall (linear ramps over 1 m either side)."""

    def plan(job):
        sc = job.scenario
        slots = role_slots(sc)
        roles = {s: r for r, s in slots.items()}  # slot ids are the agent ids here
        offs = {a: np.asarray(o, float) for a, o in sc.formation.offsets.items()}
        members = [a for a in sc.agents if a.id in offs]
        c0 = np.mean([np.asarray(a.start[:2], float) - offs[a.id] for a in members], axis=0)
        g = np.asarray(sc.goals[0], float)
        ts = np.linspace(0.0, T, n)
        dense = np.linspace(0.0, T, 20 * n)
        C, _ = _smooth(c0, g, T, dense)
        agents = {}
        for r, s in slots.items():
            if not r.startswith("L"):
                continue
            x = C[:, 0] + offs[s][0]
            d = np.abs(x - wall_x)
            k = np.where(d <= 0.6, squeeze, np.where(d >= 1.6, 1.0, squeeze + (1 - squeeze) * (d - 0.6)))
            P = np.column_stack([x, C[:, 1] + offs[s][1] * k])
            V = np.gradient(P, dense, axis=0)
            Pk = np.column_stack([np.interp(ts, dense, P[:, 0]), np.interp(ts, dense, P[:, 1])])
            Vk = np.column_stack([np.interp(ts, dense, V[:, 0]), np.interp(ts, dense, V[:, 1])])
            agents[s] = _entry(Pk, Vk, ts, r)
        doc = {"schema": "tvf.trajectory/1", "scenario": sc.name, "status": "SUCCEEDED", "roles": roles,
               "leaders": list(agents), "goal": g.tolist(), "agents": agents}
        return {"status": "SUCCEEDED", "trajectory": doc, "roles": roles, "leaders": list(agents), "iterations": 0,
                "solve_time_s": 0.0, "min_clearance_m": None, "message": "squeezed leaders (test)"}
    return plan


def legs_planner(speed=0.13):
    """A zero-time multi-leg planner: the legs of server.planning.build_problem (leaders re-selected at every
    goal, E-CARGO slots), each leg a smoothstep of the slots from goal k-1 to goal k; every agent that leads in
    some leg gets a trajectory over all legs (docs/trajectory.md), with ``legs`` and ``agent_legs``."""

    def plan(job):
        from server.planning import build_problem

        sc = job.scenario
        setup = build_problem(sc)
        offs = {a: np.asarray(o, float) for a, o in setup.offsets.items()}
        starts = np.array([sc.agent(a).start[:2] for a in offs])
        c0 = (starts - np.array([offs[a] for a in offs])).mean(axis=0)
        centres = [c0] + [np.asarray(lg.goal, float) for lg in setup.legs]
        pieces = {a: [] for a in offs}
        legs, t = [], 0.0
        for k, lg in enumerate(setup.legs):
            T = max(4.0, float(np.hypot(*(centres[k + 1] - centres[k]))) / speed)
            ts = np.linspace(0.0, T, 21)
            for a in offs:
                P, V = _smooth(centres[k] + offs[a], centres[k + 1] + offs[a], T, ts)
                pieces[a].append((ts + t, P, V))
            legs.append({"index": k, "kind": "goal", "goal": centres[k + 1].tolist(), "t_start": t, "t_end": t + T,
                         "leaders": list(lg.leaders), "roles": dict(lg.roles), "status": "SUCCEEDED",
                         "planned": list(lg.leaders), "derived": [a for a in offs if a not in lg.leaders]})
            t += T
        lead_any = {a for lg in setup.legs for a in lg.leaders}
        agents = {}
        for a in offs:
            if a not in lead_any:
                continue
            ts = np.concatenate([p[0] if i == 0 else p[0][1:] for i, p in enumerate(pieces[a])])
            P = np.concatenate([p[1] if i == 0 else p[1][1:] for i, p in enumerate(pieces[a])])
            V = np.concatenate([p[2] if i == 0 else p[2][1:] for i, p in enumerate(pieces[a])])
            agents[a] = _entry(P, V, ts, setup.roles[a])
        doc = {"schema": "tvf.trajectory/1", "scenario": sc.name, "status": "SUCCEEDED", "roles": dict(setup.roles),
               "leaders": list(setup.leaders), "goal": centres[-1].tolist(), "agents": agents, "legs": legs,
               "agent_legs": {a: {"planned": [k for k, lg in enumerate(legs) if a in lg["leaders"]],
                                  "derived": [k for k, lg in enumerate(legs) if a not in lg["leaders"]]} for a in agents}}
        return {"status": "SUCCEEDED", "trajectory": doc, "roles": dict(setup.roles), "leaders": list(setup.leaders),
                "iterations": 0, "solve_time_s": 0.0, "min_clearance_m": None, "message": "legs (test)"}
    return plan


class FEnv(TeamEnv):
    """TeamEnv with a plan time origin a little in the future (trackers all start the plan together) and the
    leg schedule published the way the planner service's legs message is (server.schema.TeamLegs)."""

    def config(self, agent, **kw):
        kw.setdefault("rate_hz", 40.0)
        kw.setdefault("stale_s", 2.0)
        kw.setdefault("team", TEAM)
        return super().config(agent, **kw)

    def plan_at(self, lead_s=1.0, legs=True, timeout=10.0):
        from server import client

        t0 = self.clock.now() + lead_s * self.clock.scale
        rep = client.plan({"inline": self.doc, "team": TEAM, "options": {"t0": t0}}, timeout, session=self.session)
        msg = None
        if legs:
            msg = TeamLegs.from_document(rep.trajectory, team=TEAM, plan_id=rep.plan_id, planner_id=rep.planner_id,
                                         stamp=time.time(), t0=t0)
            if msg is not None:
                self.session.put(KEYS.legs(TEAM), msg.to_json(), encoding="application/json")
        return rep, t0, msg


@pytest.fixture
def fenv(router, sessions, make_service, tmp_path):
    envs = []

    def make(doc, planner, *, scale=SCALE):
        env = FEnv(router, sessions, tmp_path, doc=doc, scale=scale)
        env.service = make_service(id=f"pf{len(envs)}", planner=planner)
        envs.append(env)
        return env

    yield make
    for env in envs:
        env.close()


def start_all(env, agents, **kw):
    rs = {a: env.start(a, **kw) for a in agents}
    assert env.wait_alive(list(rs)), "trackers did not come up"
    return rs


def samples(tracker):
    r = tracker._rec
    n = min(len(v) for v in r.values())
    return {k: list(v[:n]) for k, v in r.items()}


def own_trace(tracker):
    tr = tracker.formation.trace
    n = min(len(v) for v in tr.values())
    return {k: list(v[:n]) for k, v in tr.items()}


# --------------------------------------------------------------------------- pure pieces
def _scenario(doc):
    from maps.scenario import parse_scenario

    return parse_scenario(doc)


def _rigid_run(rep, sc, c0, v, t_end, period=0.2):
    """Drive a rigid team along +x at speed v, its offsets the replica's, scanning the world; returns the outputs."""
    from maps.raycast import LidarSpec, scan, scan_to_points

    spec = LidarSpec()
    c = np.asarray(c0, float).copy()
    outs = []
    t = 0.0
    while t < t_end:
        X = c + rep.offsets
        poses = np.column_stack([X, np.zeros(len(X))])
        P = scan_to_points(poses, scan(poses, sc.world, spec, None, self_index=None), spec)
        outs.append((c.copy(), rep.step(t, X, P)))
        c = c + np.array([v * period, 0.0])
        t += period
    return outs


def test_formation_kind_matches_tvf_sim_auto():
    from maps.scenario import load_scenario

    assert formation_kind(_scenario(gap_doc())) == "supervised"
    assert formation_kind(load_scenario("ch5_gp_case1")) == "planned"       # planner section: planned leaders
    assert formation_kind(load_scenario("ch6_hetero")) == "supervised"      # formation set
    assert formation_kind(load_scenario("ch6_circle")) == "supervised"      # reference + set
    assert formation_kind(load_scenario("ch5_gp_case1"), "off") == "off"
    with pytest.raises(ValueError, match="supervised, planned or off"):
        formation_kind(load_scenario("ch5_gap"), "nope")


def test_replica_shapes_through_the_gap_and_expands_after():
    """The replica (tvf sim's supervisor on the tracker's inputs) detects the 0.9 m gap from the merged scans,
    shrinks the leader edge to s_f = (W - clearance - 2 r)/w_c = (0.9 - 0.3 - 0.21)/1.0 = 0.39, rate-limited,
    holds it through the gap and expands back to 1 after the whole team passed (expand_after_all)."""
    sc = _scenario(gap_doc())
    rep = FormationReplica(sc)
    assert rep.slots == ("r1", "r2", "r3", "r4") and rep.mode == "vl" and not rep.decentralised
    outs = _rigid_run(rep, sc, (0.3, 0.0), 0.2, 32.0)
    states = [o["state"] for _, o in outs]
    assert states[0] == "clear"  # 2.7 m from the wall: beyond the 2.5 m lookahead
    i_sh = states.index("shaping")
    assert outs[i_sh][1]["W"] == pytest.approx(0.9, abs=0.03)  # gap width from LiDAR returns on its edges
    smin = min(o["scale"] for _, o in outs)
    assert smin == pytest.approx(0.39, abs=0.03)
    in_gap = [o for c, o in outs if abs(c[0] - 3.5) < 0.3]
    assert in_gap and all(o["state"] == "shaping" and abs(o["offsets"][2, 1]) < 0.3 for o in in_gap)
    assert states[-1] == "clear" and outs[-1][1]["scale"] == 1.0
    np.testing.assert_allclose(outs[-1][1]["offsets"], rep.nominal, atol=1e-9)
    assert all(o["leaders"] == (0, 1) for _, o in outs)  # the front slots lead towards +x


@pytest.mark.parametrize("name, steps", [("ch5_gap", 700), ("ch6_circle", 800)])
def test_replica_decides_as_tvf_sim_does(name, steps):
    """On the same inputs (positions, merged cloud every 4th 0.05 s step), the tracker's replica commands exactly
    the offsets of ``tvf sim``'s hook (controllers.formation_loop.SupervisedFormation): goal mode (gap shaping)
    and reference mode (circle, formation set, offsets rotating with the reference).  Exact: the same code on
    the same numbers."""
    from maps.raycast import LidarSpec, scan, scan_to_points
    from maps.scenario import load_scenario
    from controllers.formation_loop import formation_hook_from_scenario
    from controllers.reference import sample_reference
    from controllers.simulate import simulation_from_scenario

    sc = load_scenario(name)
    hook = formation_hook_from_scenario(sc)
    hook.reset(simulation_from_scenario(sc, "tsmc", formation=hook, sim_overrides={"dt": 0.05}))
    rep = FormationReplica(sc)
    spec = LidarSpec()
    mem = hook.members
    X0 = np.array([a.start[:2] for a in sc.agents], float)
    seen = set()
    for k in range(steps):
        t = k * 0.05
        if rep.mode == "reference":
            Xm = sample_reference(rep.ref, np.array([t]))[0][0] + hook.off[mem]
        else:
            Xm = hook.vl + hook.off[mem] if k else X0[mem]
        X = X0.copy()
        X[mem] = Xm
        pts = None
        if k % 4 == 0:
            poses = np.column_stack([Xm, np.zeros(len(Xm))])
            pts = scan_to_points(poses, scan(poses, sc.world, spec, None, self_index=None), spec)
        hook(t, X, np.zeros(len(X)), pts)
        if k % 4 == 0:
            out = rep.step(t, Xm, pts, tau=t)
            np.testing.assert_array_equal(out["offsets"], hook.st.offsets)
            assert out["state"] == hook.st.shape.state and out["height"] == (hook.st.height if rep.set else None)
            seen.add(out["state"])
    assert "shaping" in seen


def test_replica_zeta_and_height_follow_the_passage_width():
    """Formation set pair (M1 = 1.5 m) / column (M2 = 0.5 m) through a 1.0 m gap: ζ = (1.0 - 0.5)/(1.5 - 0.5) =
    0.5 (SPEC §6), so the commanded quadrotor height goes to height_min + ζ (height_max - height_min) = 0.75 m
    (rate-limited) and back to 1.0 m after."""
    doc = hetero_doc()
    sc = _scenario(doc)
    rep = FormationReplica(sc)
    assert rep.set is not None and rep.others == ("q1",)
    outs = _rigid_run(rep, sc, (0.0, 0.0), 0.15, 45.0)
    z = [o["zeta_total"] for _, o in outs]
    h = [o["height"] for _, o in outs]
    assert z[0] == 1.0 and h[0] == 1.0
    assert min(z) == pytest.approx(0.5, abs=0.03)
    assert min(h) == pytest.approx(0.75, abs=0.02)
    assert z[-1] == 1.0 and h[-1] == 1.0
    for (c, o) in outs:  # height is the function of ζ at every step
        assert o["height"] == pytest.approx(0.5 + 0.5 * o["zeta_total"], abs=1e-9)


def test_decentralised_centre_estimates_converge_on_the_ring():
    """Four agents' own (5.6) estimators exchanging their estimates (one step old) converge to the true centre of
    a static square, and every agent's consensus round ends on the same leader choice."""
    doc = gap_doc()
    doc["parameters"]["formation"]["delay_max"] = 0.3
    sc = _scenario(doc)
    rep = FormationReplica(sc)
    assert rep.decentralised
    cs = {s: DecentralisedCentre(rep, s) for s in rep.slots}
    true = np.array([1.3, -0.7])
    X = true + rep.nominal + np.array([[0.02, 0.0], [0.0, -0.03], [-0.01, 0.01], [0.0, 0.0]])
    for _ in range(200):
        est = {s: c.estimate for s, c in cs.items()}
        for s, c in cs.items():
            nb = {j: (X[j], est[rep.slots[j]]) for j in c.nbrs if est[rep.slots[j]] is not None}
            c.step(X[rep.index[s]], nb)
    fixed = np.mean(X - rep.nominal, axis=0)
    for c in cs.values():
        assert np.linalg.norm(c.estimate - fixed) < 0.02  # within the members' spread of x_j - δ_j
    goal = (5.0, -0.7)
    for c in cs.values():
        c.start_round(0, goal)
    for _ in range(10):
        for s, c in cs.items():
            for j in c.nbrs:
                o = cs[rep.slots[j]]
                c.offer(o.origin, o.choice, o.confidence, o.round)
    choices = {c.choice for c in cs.values()}
    assert choices == {("r1", "r2")}


def test_leader_path_arc_length_and_trailing_point():
    """LeaderPath: a leader going +x then turning to -y; the point 1 m behind it along its path after the turn is
    on the first segment's line near the corner, not 1 m straight back through the inside of the corner."""
    from server.tracker.team import LeaderPath

    class L:  # 2 m along +x in 10 s, then 2 m along -y in 10 s (rest at the ends)
        t0, t_end = 0.0, 20.0

        def sample(self, t):
            if t <= 10.0:
                return (0.2 * t, 0.0, 0.2, 0.0, 0.0, 0.0)
            return (2.0, -0.2 * (min(t, 20.0) - 10.0), 0.0, -0.2, 0.0, 0.0)

    p = LeaderPath([L()], 0.0, 20.0)
    assert p.ok and p.s[-1] == pytest.approx(4.0 + 4.0, abs=0.02)  # 4 m straight back-extension + 4 m path
    s_now = p.locate((2.0, -0.5))
    assert s_now == pytest.approx(p.s0 + 2.5, abs=1e-6)
    q, u = p.at(s_now - 1.0)
    assert q == pytest.approx((1.5, 0.0), abs=1e-6) and u == pytest.approx((1.0, 0.0))
    q0, _ = p.at(p.s0 - 1.0)  # behind the start: on the straight extension back
    assert q0 == pytest.approx((-1.0, 0.0), abs=1e-6)


def _r1_with_roles(sc, name: str):
    """``(tracker, its formation, roles)``: r1's tracker of the four-robot scenario ``sc`` with the roles of plan p1
    (r1, r2 lead) taken."""
    from server.schema import RoleAssignment
    from server.tracker import TeamClock, TrackerConfig

    tr = Tracker(TrackerConfig(agent="r1", scenario=name, team=TEAM), scenario=sc, clock=TeamClock(epoch=0.0))
    roles = {"r1": "L1", "r2": "L2", "r3": "F1", "r4": "F2"}
    tr.offer_roles(RoleAssignment(team=TEAM, plan_id="p1", planner_id="q", stamp=1.0, roles=roles))
    tr._rebuild_view()
    fm = tr.formation
    fm._team = TEAM
    return tr, fm, roles


def test_leg_clock_waits_for_the_previous_goal():
    """The leg clock (server.tracker.team): leg 1 does not begin at its planned start while the supervisor has
    not seen the team reach goal 0; it begins when it has (the later legs' pieces then play Δ later, the
    leaders hold leg 0's end meanwhile), and a goal that is never reached lets the next leg begin after
    LEG_WAIT_S."""
    from server.tracker.team import LEG_WAIT_S

    tr, fm, roles = _r1_with_roles(_scenario(three_goal_doc()), "x")
    assert tr.formation_kind == "supervised"
    legs = TeamLegs(team=TEAM, plan_id="p1", planner_id="q", stamp=1.0, t0=100.0, legs=(
        LegEntry(index=0, t_start=0.0, t_end=10.0, leaders=("r1", "r2"), roles=roles, goal=(2.3, 0.0)),
        LegEntry(index=1, t_start=10.0, t_end=25.0, leaders=("r1", "r3"), roles=roles, goal=(2.3, 1.8)),
        LegEntry(index=2, t_start=25.0, t_end=40.0, leaders=("r3", "r4"), roles=roles, goal=(0.5, 1.8))))
    fm.offer_legs(legs)
    tr._rebuild_view()
    tab = fm._schedule_table()
    assert fm._advance_leg(105.0, tab) == (0, 100.0)
    assert fm._advance_leg(111.0, tab) == (0, 100.0)  # due at 110, goal 0 not reached yet
    assert fm.plan_time(111.0) == (110.0, True)  # leaders hold leg 0's end
    fm._reached[0] = 114.0
    assert fm._advance_leg(114.2, tab) == (1, 114.0)
    assert fm.leg_at(114.2)[2] == ("r1", "r3")
    assert fm.plan_time(120.0) == (pytest.approx(116.0), False)  # leg 1 plays 4 s late
    # goal 1 never reached: leg 2 begins LEG_WAIT_S after its (shifted) due time 114 + 15 = 129
    assert fm._advance_leg(129.0 + LEG_WAIT_S - 0.5, tab)[0] == 1
    k, start = fm._advance_leg(129.0 + LEG_WAIT_S + 0.1, tab)
    assert k == 2 and start == pytest.approx(129.0 + LEG_WAIT_S + 0.1)
    assert any(e["event"] == "leg_timeout" and e["leg"] == 1 for e in tr.events)


def test_a_rescheduled_plan_keeps_the_leg_clock_of_a_supervised_team():
    """Supervised leg clock: leg 1 began 4 s late (the team reached goal 0 late).  A replan then moves leg 2 5 s
    later (generation 1 of the same plan's schedule): the running leg and its 4 s lateness are kept (not reset to
    the nominal clock), and leg 2 becomes due at its new start + 4 s."""
    tr, fm, roles = _r1_with_roles(_scenario(three_goal_doc()), "x")

    def legs(gen: int, t2: float) -> TeamLegs:
        return TeamLegs(team=TEAM, plan_id="p1", planner_id="q", stamp=1.0, t0=100.0, generation=gen, legs=(
            LegEntry(index=0, t_start=0.0, t_end=10.0, leaders=("r1", "r2"), roles=roles, goal=(2.3, 0.0)),
            LegEntry(index=1, t_start=10.0, t_end=t2, leaders=("r1", "r3"), roles=roles, goal=(2.3, 1.8)),
            LegEntry(index=2, t_start=t2, t_end=t2 + 15.0, leaders=("r3", "r4"), roles=roles, goal=(0.5, 1.8))))

    fm.offer_legs(legs(0, 25.0))
    tr._rebuild_view()
    fm._advance_leg(105.0, fm._schedule_table())
    fm._reached[0] = 114.0
    assert fm._advance_leg(114.2, fm._schedule_table()) == (1, 114.0)
    fm.offer_legs(legs(1, 30.0))
    tr._rebuild_view()
    tab = fm._schedule_table()
    assert tab[0].generation == 1
    assert fm._advance_leg(120.0, tab) == (1, 114.0)
    assert fm.plan_time(120.0) == (pytest.approx(116.0), False)  # still 4 s late
    fm._reached[1] = 133.0
    assert fm._advance_leg(133.9, tab)[0] == 1  # due at 100 + 30 + 4 = 134
    assert fm._advance_leg(134.1, tab) == (2, pytest.approx(134.0))


def test_a_replanned_schedule_of_the_same_plan_replaces_the_old_one():
    """A planned formation (replan_two_goals) runs its legs by the schedule's times.  A replan that moved leg 1
    5 s later republishes the schedule as generation 1 of the same plan (same stamp): it replaces generation 0
    and the leg change moves with it; generation 0 arriving late afterwards (a late-joiner reply) is ignored."""
    from maps.scenario import load_scenario

    tr, fm, roles = _r1_with_roles(load_scenario("replan_two_goals"), "replan_two_goals")
    assert tr.formation_kind == "planned"

    def legs(gen: int, t1: float) -> TeamLegs:
        return TeamLegs(team=TEAM, plan_id="p1", planner_id="q", stamp=1.0, t0=100.0, generation=gen, legs=(
            LegEntry(index=0, t_start=0.0, t_end=t1, leaders=("r1", "r2"), roles=roles, goal=(6.0, 3.0)),
            LegEntry(index=1, t_start=t1, t_end=t1 + 30.0, leaders=("r1", "r3"), roles=roles, goal=(6.0, 7.8))))

    fm.offer_legs(legs(0, 33.0))
    tr._rebuild_view()
    assert fm.leg_at(100.0 + 35.0)[0] == 1 and fm.leg_at(100.0 + 35.0)[2] == ("r1", "r3")
    fm.offer_legs(legs(1, 38.0))
    assert fm.schedule().generation == 1
    assert fm.leg_at(100.0 + 35.0)[0] == 0 and fm.leg_at(100.0 + 38.5)[0] == 1
    assert fm.plan_end(100.0) == pytest.approx(68.0)
    fm.offer_legs(legs(0, 33.0))  # the old generation, late
    assert fm.schedule().generation == 1 and fm.leg_at(100.0 + 35.0)[0] == 0


def test_messages_round_trip_and_legs_from_a_document():
    d = Decision(t=3.0, seq=4, source="r1", leg=1, goal_index=1, goal=(2.0, 1.0), leaders=("r1", "r3"),
                 offsets={"r1": (0.5, 0.5), "r3": (-0.5, 0.5), "q1": (0.0, 0.0)}, neighbours={"q1": ("r1", "r3")},
                 centre=(1.0, 1.0), heading=0.5, state="shaping", W=0.9, scale=0.5, zeta=0.3, zeta_total=0.3, member=0,
                 member_name="square", height=0.65, plan_id="p1")
    m = d.to_message(team=TEAM, stamp=10.0)
    back = parse(m.to_json())
    assert isinstance(back, FormationState) and Decision.from_message(back) == d
    doc = {"schema": "tvf.trajectory/1", "agents": {}, "legs": [
        {"index": 0, "kind": "goal", "goal": [1.0, 0.0], "t_start": 0.0, "t_end": 10.0, "leaders": ["a"], "roles": {"a": "L1", "b": "F1"}},
        {"index": 1, "kind": "goal", "goal": [1.0, 2.0], "t_start": 10.0, "t_end": 25.0, "leaders": ["b"], "roles": {"a": "F1", "b": "L1"}}]}
    legs = TeamLegs.from_document(doc, team=TEAM, plan_id="p1", planner_id="pl", stamp=5.0, t0=2.0)
    assert parse(legs.to_json()) == legs
    assert [legs.leg_at(t) for t in (-1.0, 0.0, 9.99, 10.0, 30.0)] == [0, 0, 0, 1, 1]
    assert TeamLegs.from_document({"schema": "tvf.trajectory/1", "agents": {}}, team=TEAM, plan_id="p", planner_id="q",
                                  stamp=1.0) is None
    from server.errors import MessageError

    with pytest.raises(MessageError, match="in order"):
        TeamLegs(team=TEAM, plan_id="p", planner_id="q", stamp=1.0, legs=(LegEntry(index=1),))
    with pytest.raises(MessageError, match="ranges"):
        LidarScan(agent="r1", t=0.0, stamp=1.0, x=0.0, y=0.0, yaw=0.0, angle_increment=0.1, range_max=3.5,
                  ranges=(1.0, -2.0))


# --------------------------------------------------------------------------- trackers on zenoh
def test_scans_are_published_at_a_bounded_rate_and_decode(fenv):
    """A ground tracker of a supervised scenario publishes tvf.scan/1 on robots/<agent>/scan: 360 beams with
    null for no return, the pose at the scan; world-frame points lie on the wall; at most scan_max_hz per wall
    second although the LiDAR runs at 5 Hz of team time (×10 = 50 Hz wall)."""
    env = fenv(gap_doc(), squeeze_planner())
    got = []
    sub = env.session.declare_subscriber(KEYS.scan("r1"), lambda s: got.append((time.monotonic(), s.payload.to_bytes())))
    try:
        start_all(env, ["r1"], scan_max_hz=8.0)
        assert wait_until(lambda: len(got) >= 3, 10.0)
        t_a = time.monotonic()
        n_a = len(got)
        time.sleep(2.0)
        n_b = len(got)
        rate = (n_b - n_a) / (time.monotonic() - t_a)
    finally:
        sub.undeclare()
    assert 0 < rate <= 8.0 * 1.25  # the cap (+25 %: window edges, scheduling)
    m = LidarScan.from_json(got[-1][1])
    assert m.agent == "r1" and m.team == TEAM and len(m.ranges) == 360 and None in m.ranges
    assert m.angle_increment == pytest.approx(math.pi / 180) and m.range_max == 3.5
    assert m.x == pytest.approx(0.8, abs=0.05) and m.y == pytest.approx(0.5, abs=0.05)
    pts = m.points()
    sc = env.running["r1"].tracker.scenario
    d = sc.world.sdf(0.02).distance(pts)
    assert len(pts) > 20 and np.all(np.abs(d) < 0.05)  # every return is on the wall (ray casting, no bodies here)
    ts = [LidarScan.from_json(b).t for _, b in got[-6:]]
    assert all(b - a >= 0.2 - 1e-6 for a, b in zip(ts, ts[1:]))  # never faster than the LiDAR (team time)


def test_trackers_agree_on_shaping_through_a_gap(fenv):
    """Four trackers of the gap scenario: each runs the supervisor replica on the scans it receives; the lowest
    id (r1) coordinates, the others use its decision; all replicas detect the gap and shrink about equally; the
    followers' offsets shrink in the gap (their lateral spacing with it) and recover after; no collision."""
    # x3, not x4: four 40 Hz trackers and the planner share one interpreter; at x4 a machine busy with other work
    # (one core taken) made the replicas miss the gap onset by >1 s and the follower fall back to its own replica
    env = fenv(gap_doc(), squeeze_planner(), scale=3.0)
    agents = ["r1", "r2", "r3", "r4"]
    rs = start_all(env, agents)
    rep, t0, _ = env.plan_at(legs=False)
    assert rep.roles == {"r1": "L1", "r2": "L2", "r3": "F1", "r4": "F2"}
    T_end = t0 + 42.0
    env.team_time_wait(T_end + 6.0, cap_s=20.0)
    assert wait_until(lambda: all(r.tracker.sim_t > T_end + 4.0 for r in rs.values()), 10.0)
    trs = {a: r.tracker for a, r in rs.items()}
    for a, tr in trs.items():
        assert tr.formation.coordinator == "r1", (a, tr.formation.coordinator, len([e for e in tr.events if e["event"] in ("coordinator", "replica_failed")]), {b: (round(x.stats["max_lag_s"],2), x.stats["bursts_capped"], x.stats["late_publications"]) for b, x in trs.items()})
        assert tr.stats["collisions_obstacle"] == 0, a
        assert tr.formation_kind == "supervised"
    assert trs["r1"].formation.states_published > 20
    assert all(trs[a].formation.states_published <= 3 for a in ("r2", "r3", "r4"))  # only before hearing r1
    # every replica saw the gap: onset within 1 s team of the coordinator's, minimum scale within 0.05
    ref = own_trace(trs["r1"])
    on_ref = ref["t"][ref["state"].index("shaping")]
    for a in agents:
        o = own_trace(trs[a])
        assert "shaping" in o["state"] and o["state"][-1] == "clear", a
        assert abs(o["t"][o["state"].index("shaping")] - on_ref) <= 1.0, a
        assert abs(min(o["scale"]) - min(ref["scale"])) <= 0.05, a
    # the follower used the coordinator's decisions: at every sample its scale is a decision of the coordinator
    # in effect then (its "coordinator" events): r1's, or its own replica's while r1's states were not fresh (the
    # design's fallback, seen on a loaded machine), made before the sample and no older than the design lets a
    # received decision be used (server.tracker.team._coordinator_msg: fresh for max(stale_s / scale,
    # COORDINATOR_HOLD_S) wall seconds after receipt, 3 s of team time at x3) plus 0.5 s of team time for the
    # publication period (0.2 s) and delivery.  "Before the sample" allows the follower's own loop lag (its
    # samples carry its simulated time, which trails the team clock by up to stats["max_lag_s"] when the loop wakes
    # late, while r1 decides on its own clock).  1e-3: the log rounds to 1e-4.  r1 coordinates most of the run.
    from server.tracker.team import COORDINATOR_HOLD_S

    fresh_team_s = max(trs["r3"].config.stale_s / env.clock.scale, COORDINATOR_HOLD_S) * env.clock.scale + 0.5
    s3 = samples(trs["r3"])
    used = np.array([np.nan if v is None else v for v in s3["scale"]])
    tt = np.array(s3["t"])
    ok = np.flatnonzero(np.isfinite(used) & (tt > t0))
    switches = [(e["t"], e["agent"]) for e in trs["r3"].events if e["event"] == "coordinator"]
    assert switches, "r3 never chose a coordinator"
    sw_t = np.array([t for t, _ in switches])
    by = np.array([a for _, a in switches])[np.maximum(np.searchsorted(sw_t, tt, side="right") - 1, 0)]
    traces = {a: (np.array(tr["t"]), np.array(tr["scale"])) for a, tr in ((a, own_trace(trs[a])) for a in agents)}
    assert np.mean(by[ok] == "r1") > 0.75, switches
    behind_s = trs["r3"].stats["max_lag_s"] + trs["r3"].dt + 1e-6
    for i in ok[::5]:
        rt, rs_ = traces[by[i]]
        win = rs_[(rt <= tt[i] + behind_s) & (rt >= tt[i] - fresh_team_s)]
        assert win.size and np.min(np.abs(win - used[i])) < 1e-3, (tt[i], by[i], used[i], win)
    assert np.nanmin(used) < 0.6 and used[-1] == 1.0
    # the followers' lateral spacing: squeezed while r3 is in the gap, back to the square after
    x3, y3 = np.array(s3["x"]), np.array(s3["y"])
    s4 = samples(trs["r4"])
    y4 = np.interp(tt, s4["t"], s4["y"])
    at_wall = np.abs(x3 - 3.5) < 0.15
    assert at_wall.any() and np.max(np.abs(y3[at_wall] - y4[at_wall])) < 0.7
    assert abs((y3[-1] - y4[-1]) - 1.0) < 0.15
    # the log's own offset: the shaped lateral offset in the gap, the nominal one at the end
    oy = np.array([np.nan if v is None else v for v in s3["off_y"]])
    assert np.nanmin(np.abs(oy[at_wall])) < 0.3 and oy[-1] == pytest.approx(0.5, abs=1e-3)
    # leaders per sample (the log's table) never changed: the front pair leads towards +x
    fr = trs["r3"].formation_report()
    assert [fr["leader_sets"][i] for i in sorted(set(s3["leaders"])) if fr["leader_sets"][i]] == [["r1", "r2"]]


def hetero_doc() -> dict:
    """Two burgers switch continuously between a pair (M1 = 1.5 m) and a column (M2 = 0.5 m) through a 1.0 m gap
    (ζ = 0.5); a quadrotor q1 (not a member) tracks their centre and lowers its height with ζ (ch6_hetero in small)."""
    return {"schema": "tvf.scenario/1", "name": TEAM,
            "world": {"bounds": [-1.5, -3.0, 8.0, 3.0], "resolution": 0.05, "obstacles": [
                {"type": "wall", "start": [3.5, -3.0], "end": [3.5, -0.5], "thickness": 0.2},
                {"type": "wall", "start": [3.5, 0.5], "end": [3.5, 3.0], "thickness": 0.2}]},
            "team": [{"id": "r1", "type": "burger", "start": [0.0, 0.5, 0.0]},
                     {"id": "r2", "type": "burger", "start": [0.0, -0.5, 0.0]},
                     {"id": "q1", "type": "crazyflie", "start": [0.0, 0.0], "z": 1.0}],
            "goals": [[6.5, 0.0]],
            "formation": {"members": ["r1", "r2"], "set": [
                {"name": "pair", "min_width": 1.5, "offsets": {"r1": [0.0, 0.5], "r2": [0.0, -0.5]}},
                {"name": "column", "min_width": 0.5, "offsets": {"r1": [0.4, 0.0], "r2": [-0.4, 0.0]}}]},
            "topology": "auto",
            "parameters": {"formation": {"zeta_rate": 0.2, "height_max": 1.0, "height_min": 0.5},
                           "sim": {"dt": 0.05, "goal_tolerance": 0.15}}}


def test_quadrotor_height_follows_zeta(fenv):
    """ch6_hetero in small: the two ground leaders squeeze through the 1.0 m gap; ζ drops to 0.5 and the
    quadrotor's commanded (and flown) height follows height(ζ) down to 0.75 m and back to 1.0 m, while it keeps
    over the members' centre."""
    env = fenv(hetero_doc(), squeeze_planner(T=44.0, squeeze=0.36), scale=6.0)
    rs = start_all(env, ["r1", "r2", "q1"])
    rep, t0, _ = env.plan_at(legs=False)
    assert "q1" not in rep.roles
    env.team_time_wait(t0 + 50.0, cap_s=20.0)
    assert wait_until(lambda: all(r.tracker.sim_t > t0 + 48.0 for r in rs.values()), 10.0)
    q = rs["q1"].tracker
    s = samples(q)
    z = np.array(s["z"])
    zt = np.array([np.nan if v is None else v for v in s["zeta"]])
    assert q.formation.coordinator == "r1" and q.mode == "following"
    assert np.nanmin(zt) == pytest.approx(0.5, abs=0.05)
    assert z.min() == pytest.approx(0.75, abs=0.03) and z[-1] == pytest.approx(1.0, abs=1e-6)
    # the flown height lags the command by at most the height rate limit
    hgt = 0.5 + 0.5 * zt
    ok = np.isfinite(hgt)
    lag = np.abs(z[ok] - hgt[ok])
    assert np.percentile(lag, 95) < 0.05
    # over the members' centre (the leaders' midpoint): a Crazyflie TSMC following a moving point
    tt = np.array(s["t"])
    P1 = np.column_stack([np.interp(tt, samples(rs["r1"].tracker)["t"], samples(rs["r1"].tracker)[k]) for k in "xy"])
    P2 = np.column_stack([np.interp(tt, samples(rs["r2"].tracker)["t"], samples(rs["r2"].tracker)[k]) for k in "xy"])
    err = np.hypot(*(np.column_stack([s["x"], s["y"]]) - 0.5 * (P1 + P2)).T)
    late = tt > t0 + 5.0
    # observed: a few mm while every loop keeps up; a loaded machine runs a loop late (it catches up in bursts,
    # its neighbours then extrapolate its state), hence the median and a loose upper percentile
    assert np.median(err[late]) < 0.05 and np.percentile(err[late], 80) < 0.3
    assert all(r.tracker.stats["collisions_obstacle"] == 0 for r in rs.values())


def three_goal_doc() -> dict:
    """Four burgers (1 m square) visit three goals in open space: +x, then +y, then -x; leaders re-selected at
    every goal (front pair, top pair, left pair); the centre is estimated decentrally (delay_max)."""
    return {"schema": "tvf.scenario/1", "name": TEAM,
            "world": {"bounds": [-1.5, -1.5, 4.5, 4.0], "resolution": 0.1, "obstacles": []},
            "team": [{"id": "r1", "type": "burger", "start": [1.0, 0.5, 0.0]},
                     {"id": "r2", "type": "burger", "start": [1.0, -0.5, 0.0]},
                     {"id": "r3", "type": "burger", "start": [0.0, 0.5, 0.0]},
                     {"id": "r4", "type": "burger", "start": [0.0, -0.5, 0.0]}],
            "goals": [[2.3, 0.0], [2.3, 1.8], [0.5, 1.8]],
            "formation": {"name": "square", "offsets": {"r1": [0.5, 0.5], "r2": [0.5, -0.5], "r3": [-0.5, 0.5],
                                                      "r4": [-0.5, -0.5]}},
            "topology": "auto",
            "parameters": {"formation": {"delay_max": 0.3}, "sim": {"dt": 0.05, "goal_tolerance": 0.15}}}


def test_leaders_reselected_at_every_leg(fenv):
    """A three-goal plan with a leg schedule (tvf.legs/1): from each leg's start (its planned start, or when the
    team reached the previous goal) the leg's leaders lead (track their planned piece), the others follow; every
    tracker switches leaders at the same legs; r2 leads leg 0 only, r3 legs 1-2; decentralised centre estimates
    are published and every tracker's consensus holds the leg's planned leaders; the team ends on the last goal
    in formation."""
    from server.planning import build_problem

    doc = three_goal_doc()
    env = fenv(doc, legs_planner())
    expect = [tuple(lg.leaders) for lg in build_problem(_scenario(doc)).legs]
    assert expect == [("r1", "r2"), ("r1", "r3"), ("r3", "r4")]
    agents = ["r1", "r2", "r3", "r4"]
    rs = start_all(env, agents)
    rep, t0, legs = env.plan_at(legs=True)
    assert legs is not None and len(legs.legs) == 3
    t_end = t0 + legs.legs[-1].t_end
    env.team_time_wait(t_end + 6.0, cap_s=25.0)
    assert wait_until(lambda: all(r.tracker.sim_t > t_end + 5.0 for r in rs.values()), 10.0)
    trs = {a: r.tracker for a, r in rs.items()}
    for a, tr in trs.items():
        s = samples(tr)
        fr = tr.formation_report()
        assert fr["legs"] is not None and [lg["leaders"] for lg in fr["legs"]] == [list(e) for e in expect]
        tt = np.array(s["t"])
        lg = np.array([-1 if v is None else v for v in s["leg"]])
        assert list(dict.fromkeys(lg[tt > t0].tolist())) == [0, 1, 2], a  # the legs in order, each once
        for k, leg in enumerate(legs.legs):
            on = tt[lg == k]
            # never before its planned start; later only while the team reaches the previous goal
            assert on[0] >= t0 + leg.t_start - 0.3 or k == 0, (a, k, on[0] - t0, leg.t_start)
            sel = (lg == k) & (tt > on[0] + 1.0) & (tt < on[-1] - 1.0)
            assert sel.any()
            assert {tuple(fr["leader_sets"][s["leaders"][i]]) for i in np.flatnonzero(sel)} == {expect[k]}, (a, k)
            modes = [tr_mode(s["mode"][i]) for i in np.flatnonzero(sel)]
            if a in expect[k]:  # tracking its planned piece (holding its end while the next leg waits)
                assert set(modes) <= {"tracking", "holding"} and modes.count("tracking") > 0.6 * len(modes), (a, k)
            else:
                assert set(modes) == {"following"}, (a, k, set(modes))
        leg_events = [e["leg"] for e in tr.events if e["event"] == "leg"]
        assert leg_events == [0, 1, 2], (a, leg_events)
        # consensus on each tracker's own estimate: the last round held the planned leaders of leg 2
        c = tr.formation.centre
        assert c is not None and c.round == 2 and set(c.choice) == set(expect[2]), (a, c.choice)
        assert tr.stats["collisions_agent"] == 0
    g = np.array(doc["goals"][-1])
    for a, tr in trs.items():
        p = np.array([tr.source.state().x, tr.source.state().y])
        assert np.linalg.norm(p - (g + np.array(doc["formation"]["offsets"][a]))) < 0.15, (a, p)


def tr_mode(code):
    from server.tracker import MODES

    return MODES[code]


def test_stale_neighbours_while_shaping_make_the_follower_brake(fenv):
    """While the team shapes through the gap, the follower's two neighbours (the leaders) go silent: the follower
    brakes to a stop (no crash, the replica keeps running on their last states, r4 never started); when they
    are heard again it follows again."""
    env = fenv(gap_doc(), squeeze_planner())
    rs = start_all(env, ["r1", "r2", "r3"], stale_s=1.0)
    rep, t0, _ = env.plan_at(legs=False)
    r3 = rs["r3"].tracker
    assert wait_until(lambda: r3.formation.decision is not None and r3.formation.decision.state == "shaping", 20.0)
    assert wait_until(lambda: r3.mode == "following", 5.0)
    assert set(r3.formation.decision.neighbours["r3"]) == {"r1", "r2"}
    rs["r1"].mute()
    rs["r2"].mute()
    try:
        assert wait_until(lambda: r3.mode == "stopped", 10.0), r3.mode
        seq0 = r3.formation.own.seq
        assert wait_until(lambda: r3.formation.own.seq > seq0 + 3, 5.0)  # the replica steps on
        assert r3.source.state().v == 0.0
        modes = [e["mode"] for e in r3.events if e["event"] == "mode"]
        assert "stopping" in modes and modes[-1] == "stopped"
    finally:
        rs["r1"].mute(False)
        rs["r2"].mute(False)
    assert wait_until(lambda: r3.mode == "following", 10.0)
    assert not any(e["event"] == "replica_failed" for e in r3.events)
    assert r3.stats["collisions_obstacle"] == 0


def _trail_standin(heading_leg_goals=((2.5, -1.0), (2.5, 1.3))):
    """A stand-in tracker for Tracker._trail at the last goal of ch5_decentralised: leaders r1 (δ = (-0.75, 0.75))
    and r2 at rest at the end of their +y leg paths, follower r4 (δ = (-0.75, -0.75)) behind r1."""
    from types import SimpleNamespace as NS

    from server.tracker.core import Tracker
    from server.tracker.team import LeaderPath

    class Line:  # from (x, -1.45) to (x, 2.05) in 10 s, at rest after
        def __init__(self, x):
            self.x = x

        def sample(self, t):
            t = min(max(t, 0.0), 10.0)
            return (self.x, -1.45 + 0.35 * t, 0.0, 0.35 if t < 10.0 else 0.0, 0.0, 0.0)

    paths = {"r1": LeaderPath([Line(1.75)], 0.0, 10.0), "r2": LeaderPath([Line(3.25)], 0.0, 10.0)}
    offs = {"r1": (-0.75, 0.75), "r2": (0.75, 0.75), "r3": (0.75, -0.75), "r4": (-0.75, -0.75)}
    legs = NS(legs=[NS(kind="goal", goal=g, index=k) for k, g in enumerate(heading_leg_goals)])
    fm = NS(replica=NS(index={a: i for i, a in enumerate(offs)}), offset=lambda a, t: offs[a],
            leader_path=lambda t, lead: paths[lead[0]], leg_at=lambda t: (1, legs.legs[1], ("r1", "r2")),
            schedule=lambda: legs)
    fake = NS(agent="r4", formation=fm, forward=(0.93, -0.37), _trail_released=None, events=[])
    fake._event = lambda kind, **kw: fake.events.append(kind)
    fake._trail_frame = lambda t, d: Tracker._trail_frame(fake, t, d)
    fake._leg_forward = lambda leg: Tracker._leg_forward(fake, leg)
    trail = lambda d, smp=None: Tracker._trail(fake, 20.0, d, 2.5, 1.3, 0.0, 0.0, offs["r4"], smp)  # noqa: E731
    return fake, trail, offs


@pytest.mark.parametrize("heading", [0.0, 0.7, math.pi / 2, 2.5, -1.0])
def test_trail_frame_is_the_legs_direction_not_the_goal_bearing(heading):
    """The decision's heading (bearing from the estimated centre to the goal) swings and freezes at an arbitrary
    angle at the last goal; the trail must split offsets along the leg's direction (here +y) whatever it is: r4
    trails r1, 1.5 m behind it on r1's path (ch5_decentralised sent it across the obstacle and back through the
    gap with a frame turned by the frozen heading)."""
    from server.tracker.team import Decision

    _fake, trail, offs = _trail_standin()
    d = Decision(t=20.0, seq=1, source="r1", leg=1, goal_index=2, goal=None, leaders=("r1", "r2"), offsets=offs,
                 neighbours={}, centre=(2.5, 1.3), heading=heading, state="shaping")
    out = trail(d)
    assert out is not None and out[:2] == pytest.approx((1.75, 0.55), abs=1e-6)


def test_trail_released_for_the_slot_once_the_leader_rests_at_its_path_end():
    """With the leader at rest at its path's end, a follower that came to its trail point leaves the trail (None:
    the plain slot target) for the rest of that leg, also when it then moves away from the trail point; before it
    gets there it keeps trailing."""
    from types import SimpleNamespace as NS

    from server.tracker.team import Decision

    fake, trail, offs = _trail_standin()
    d = Decision(t=20.0, seq=1, source="r1", leg=1, goal_index=2, goal=None, leaders=("r1", "r2"), offsets=offs,
                 neighbours={}, centre=(2.5, 1.3), heading=math.pi / 2, state="shaping")
    assert trail(d, NS(x=1.75, y=-0.8)) is not None          # still on its way along the path: trail
    assert trail(d, NS(x=1.80, y=0.60)) is None              # at the trail point: released
    assert fake.events == ["trail_released"]
    assert trail(d, NS(x=1.75, y=-0.8)) is None              # and stays released for this leg's path


def _hold_run(rep, sc, c_path, t0=0.0, period=0.2):
    """Step the replica with a rigid team (its own offsets) at the centres ``c_path``, one supervisor period apart,
    each step with the team's merged scan of the world."""
    from maps.raycast import LidarSpec, scan, scan_to_points

    spec = LidarSpec()
    outs = []
    for k, c in enumerate(c_path):
        X = np.asarray(c, float) + rep.offsets
        poses = np.column_stack([X, np.zeros(len(X))])
        P = scan_to_points(poses, scan(poses, sc.world, spec, None, self_index=None), spec)
        outs.append(rep.step(t0 + k * period, X, P))
    return outs


def test_replica_keeps_its_heading_near_the_goal():
    """Within HEADING_HOLD_M of the goal the bearing centre → goal swings round (it pointed back at the passage the
    team had just left in map_arena5, and shaping for that kept the centre off the goal): the replica keeps the
    heading it arrived with.  Far from the goal the heading is the bearing, as in tvf sim."""
    from server.tracker.team import HEADING_HOLD_M

    sc = _scenario(gap_doc())
    rep = FormationReplica(sc)
    far = _hold_run(rep, sc, [(0.3 + 0.1 * k, 0.0) for k in range(3)])
    assert far[-1]["heading"] == pytest.approx(0.0, abs=1e-9)  # towards the goal (5.8, 0)
    # 0.36 m past the goal and to the side (not within the 0.1 m tolerance): the bearing would be about -146°
    near = _hold_run(rep, sc, [(6.1, 0.2)], t0=1.0)[0]
    assert 0.36 < HEADING_HOLD_M and near["goal_index"] == 0
    assert near["heading"] == pytest.approx(0.0, abs=1e-9)


def test_replica_takes_the_nominal_shape_once_the_last_goal_is_reached():
    """A goal just past a gap: the centre reaches it while the rear slots are still before the gap's line, so
    expand_after_all would keep the formation shrunk for ever once the (planned) leaders rest at the goal.  At the
    last goal the replica commands the nominal formation ("clear", scale 1), which the plan placed there."""
    sc = _scenario(gap_doc(goals=[[3.8, 0.0]]))
    rep = FormationReplica(sc)
    path = [(0.3 + 0.04 * k, 0.0) for k in range(int((3.8 - 0.3) / 0.04) + 1)] + [(3.8, 0.0)] * 10
    outs = _hold_run(rep, sc, path)
    states = [o["state"] for o in outs]
    assert "shaping" in states
    i_done = next(i for i, o in enumerate(outs) if o["done"])
    assert all(o["state"] == "clear" and o["scale"] == 1.0 for o in outs[i_done:])
    np.testing.assert_allclose(outs[-1]["offsets"], rep.nominal, atol=1e-12)


def test_trail_frame_is_the_shapers_frame_while_shaping():
    """Shaped offsets are lateral × s_f, along × s_f^p in the shaper's (frozen) frame; the trail splits them in
    that frame when the decision carries it, so the lateral distance from the leader's path is the shrunk one.
    Here the shaper's frame is +y (the legs' path) while the leg's goal-to-goal direction would be diagonal."""
    from server.tracker.team import Decision

    fake, trail, offs = _trail_standin(heading_leg_goals=((1.0, -2.0), (3.0, 1.3)))
    d = Decision(t=20.0, seq=1, source="r1", leg=1, goal_index=2, goal=None, leaders=("r1", "r2"), offsets=offs,
                 neighbours={}, centre=(2.5, 1.3), heading=0.3, state="shaping", shape_heading=math.pi / 2)
    assert fake._trail_frame(20.0, d) == pytest.approx((0.0, 1.0), abs=1e-12)
    d_none = Decision(**{**d.__dict__, "shape_heading": None})
    fx, fy = fake._trail_frame(20.0, d_none)
    assert abs(fx) > 0.4  # the leg's diagonal direction (2, 3.3)/|.| without the shaper's frame
    assert trail(d)[:2] == pytest.approx((1.75, 0.55), abs=1e-6)  # 1.5 m behind r1 on its +y path, no lateral
