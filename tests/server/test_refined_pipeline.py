"""Refined leader plans through the pipeline: the request option ``refine``, heading θ and turn rate ω on the
wire (tvf.agent_trajectory/1 ``theta``, ``omega``), PlanTrack sampling a unicycle trajectory exactly, the
planner service publishing refined leaders, and a tracker following a 180° turn on the spot."""
from __future__ import annotations

import math

import numpy as np
import pytest

from server.errors import InvalidMessageError
from server.schema import AgentTrajectory, PlanOptions, PlanRequest, all_json_schemas
from server.tracker import PlanTrack, TeamClock

from conftest import wait_until  # noqa: E402  (tests/server/conftest.py)

# PlanTrack and planner.refine.RefinedTrajectory evaluate the same closed-form arc (one in Python floats, one in
# numpy; sinc vs sin(x)/x): equal to rounding.
SAME_ARC = 1e-9
# A tracker whose control ticks do not fall on the refined nodes (its trajectory starts at the publication
# stamp) holds each (v, ω) up to one step too long at every node: ≈ Δv·dt ≲ 0.3 mm here, observed ≤ 0.5 mm
# over the run.  The velocity-only reading of the same plan lags the initial 180° turn by ~6 cm.
TRACKER_REFINED_M = 0.01
# After the initial turn (whose first tick may come up to one step, ω_max·dt = 0.11 rad, behind the reference,
# which turns at the plant's ω_max) the heading follows the refined θ; observed 6e-4 rad, 0.01 rad bounds it.
TURN_HEADING_RAD = 0.01


def _entry(n=4):
    return {"t": [0.0, 1.0, 2.0, 3.0][:n], "x": [0.0, 0.0, 0.1, 0.2][:n], "y": [0.0] * n, "vx": [0.0, 0.1, 0.1, 0.0][:n],
            "vy": [0.0] * n, "theta": [math.pi, 0.0, 0.0, 0.0][:n], "omega": [-math.pi, 0.0, 0.0, 0.0][:n]}


def _msg(entry, **kw):
    return AgentTrajectory.from_entry(entry, team="t", agent="r1", plan_id="p", planner_id="q", stamp=1.0, **kw)


# --------------------------------------------------------------------------- wire
def test_request_option_refine():
    assert PlanOptions().refine is False
    req = PlanRequest.from_dict({"schema": "tvf.plan_request/1", "scenario": "ch5_gp_case1",
                                 "options": {"refine": True}})
    assert req.options.refine is True
    with pytest.raises(InvalidMessageError, match="options.refine"):
        PlanRequest.from_dict({"schema": "tvf.plan_request/1", "scenario": "x", "options": {"refine": "yes"}})
    schemas = all_json_schemas()
    assert schemas["tvf.plan_request/1"]["$defs"]["PlanOptions"]["properties"]["refine"]["default"] is False
    props = schemas["tvf.agent_trajectory/1"]["properties"]
    assert "theta" in props and "omega" in props and "theta" not in schemas["tvf.agent_trajectory/1"]["required"]


def test_agent_trajectory_carries_heading_and_turn_rate():
    m = _msg({**_entry(), "role": "L1"})
    assert m.theta == (math.pi, 0.0, 0.0, 0.0) and m.omega[0] == -math.pi
    back = AgentTrajectory.from_json(m.to_json())
    assert back == m and back.entry() == {**_entry(), "role": "L1"}
    plain = _msg({k: v for k, v in _entry().items() if k not in ("theta", "omega")})
    assert plain.theta is None and "theta" not in plain.to_dict()  # GP trajectories unchanged on the wire
    with pytest.raises(InvalidMessageError, match="theta and omega go together"):
        _msg({k: v for k, v in _entry().items() if k != "omega"})
    with pytest.raises(InvalidMessageError, match="omega"):
        _msg({**_entry(), "omega": [0.0, 0.0]})
    with pytest.raises(InvalidMessageError, match="ground"):
        _msg({**_entry(), "z": [1.0] * 4, "vz": [0.0] * 4})


def test_refined_entry_conversion():
    ref = {"t": [0.0, 1.0, 2.0], "x": [0.0, 0.0, 0.1], "y": [1.0, 1.0, 1.0], "theta": [0.5, 0.0, 0.0],
           "v": [0.0, 0.1, 0.0], "omega": [-0.5, 0.0, 0.0], "status": "SUCCEEDED", "solve_time_s": 0.1}
    e = AgentTrajectory.refined_entry(ref, role="L2")
    assert set(e) == {"t", "x", "y", "vx", "vy", "theta", "omega", "role"}
    assert e["vx"] == pytest.approx([0.0, 0.1, 0.0]) and e["vy"] == pytest.approx([0.0, 0.0, 0.0])
    m = _msg(e)
    assert m.role == "L2" and m.theta == (0.5, 0.0, 0.0)


# --------------------------------------------------------------------------- sampling
@pytest.fixture(scope="module")
def refined():
    """A real refinement: a straight GP line to +x started facing -x (IPOPT turns on the spot first)."""
    from planner.refine import RefineParams, refine

    t = np.linspace(0.0, 12.0, 13)
    s = 1.5 * (3 * (t / 12) ** 2 - 2 * (t / 12) ** 3)
    ds = 1.5 * (6 * (t / 12) - 6 * (t / 12) ** 2) / 12
    P = np.column_stack([s, np.zeros_like(s)])
    V = np.column_stack([ds, np.zeros_like(ds)])
    r = refine(t, P, V, theta0=math.pi, params=RefineParams.for_robot("burger", allow_reverse=False,
                                                                      control_period_s=0.04, max_step_s=0.32))
    assert r.success
    return r


def test_refinement_nodes_on_the_control_grid(refined):
    m = refined.t[:-1] / 0.04
    np.testing.assert_allclose(m, np.rint(m), atol=1e-9)
    assert np.diff(refined.t).max() <= 0.32 + 1e-9 and np.diff(refined.t).min() >= 0.04 - 1e-9
    assert refined.omega[0] != 0.0 and refined.v[0] == pytest.approx(0.0, abs=1e-3)  # a turn on the spot first


def _doc_entry(r):
    return {"t": r.t.tolist(), "x": r.x.tolist(), "y": r.y.tolist(), "theta": r.theta.tolist(), "v": r.v.tolist(),
            "omega": r.omega.tolist(), "status": r.status}


def test_plan_track_samples_the_refined_trajectory_exactly(refined):
    """PlanTrack on the published refined trajectory = RefinedTrajectory.sample / sample_heading: inside the
    intervals, at the nodes, a rounding error before a node, before the start and after the end; the wire
    message's reference (to_planner_trajectory) too."""
    m = _msg(AgentTrajectory.refined_entry(_doc_entry(refined)), t0=5.0)
    tr = PlanTrack.of(m, TeamClock(epoch=0.0))
    assert tr.has_heading and tr.t_end == pytest.approx(5.0 + refined.t[-1])
    rng = np.random.default_rng(1)
    taus = np.concatenate([rng.uniform(0, refined.t[-1], 200), refined.t[1:-1], refined.t[1:-1] - 1e-12,
                           [-1.0, refined.t[-1], refined.t[-1] + 3.0]])
    P, V, A = refined.sample(taus)
    th, w = refined.sample_heading(taus)
    ref = m.to_planner_trajectory()
    P2, V2, _ = ref.sample_many(taus)
    th2, w2 = ref.sample_heading(taus)
    for i, tau in enumerate(taus):
        got = tr.sample(5.0 + float(tau))
        assert len(got) == 8
        np.testing.assert_allclose(got[0:2], P[i], atol=SAME_ARC)
        np.testing.assert_allclose(got[2:4], V[i], atol=SAME_ARC)
        np.testing.assert_allclose(got[4:6], A[i], atol=SAME_ARC)
        assert math.remainder(got[6] - th[i], 2 * math.pi) == pytest.approx(0.0, abs=SAME_ARC)
        assert got[7] == pytest.approx(w[i], abs=SAME_ARC)
    np.testing.assert_allclose(P2, P, atol=SAME_ARC)
    np.testing.assert_allclose(V2, V, atol=SAME_ARC)
    np.testing.assert_allclose(np.angle(np.exp(1j * (th2 - th))), 0.0, atol=SAME_ARC)
    np.testing.assert_allclose(w2, w, atol=SAME_ARC)
    gp = PlanTrack.of(_msg({k: v for k, v in _entry().items() if k not in ("theta", "omega")}, t0=0.0),
                      TeamClock(epoch=0.0))
    assert not gp.has_heading and len(gp.sample(0.5)) == 6  # GP trajectories: the GP sample, as before


# --------------------------------------------------------------------------- planner service
def test_service_publishes_refined_leaders():
    """plan_request with options.refine on ch5_gp_case1 (real GPMP2 + CasADi): the document has a refined entry
    per leader, on the scenario's control period, starting at the robot's heading; the published trajectories
    carry theta and omega; the reply says which agents were refined."""
    from maps.scenario import load_scenario
    from server.config import ServiceConfig
    from server.planner_service import PlannerService, gpmp2_planner
    from server.schema import PlanReply, dumps_json

    svc = PlannerService(None, ServiceConfig(id="pr"), planner=gpmp2_planner)
    out = svc.process(dumps_json({"schema": "tvf.plan_request/1", "scenario": "ch5_gp_case1", "team": "blue",
                                  "options": {"refine": True, "t0": 0.0}}))
    assert out.ok, out.payload[:500]
    rep = PlanReply.from_json(out.payload)
    doc = rep.trajectory
    sc = load_scenario("ch5_gp_case1")
    dt = float(sc.section("sim").get("dt", 0.02))
    leaders = doc["leaders"]
    assert set(doc["refined"]) == set(doc["agents"]) and set(leaders) <= set(doc["refined"])
    assert "refined (published with theta, omega)" in rep.message
    msgs = {}
    for key, body in out.publish:
        if "/trajectory/" in key:
            m = AgentTrajectory.from_json(body)
            msgs[m.agent] = m
    for aid in leaders:
        r = doc["refined"][aid]
        assert r["status"] == "SUCCEEDED"
        mm = np.asarray(r["t"][:-1]) / dt
        np.testing.assert_allclose(mm, np.rint(mm), atol=1e-9)  # nodes on the trackers' control period
        m = msgs[aid]
        assert m.theta is not None and m.t == tuple(r["t"]) and m.t0 == 0.0
        assert m.theta[0] == pytest.approx(sc.agent(aid).start[2], abs=1e-9)  # from the robot's start heading
        assert m.role == doc["agents"][aid]["role"]
        assert min(r["v"]) >= -1e-9  # no reversing: the scenario's TSMC drives forward only


# --------------------------------------------------------------------------- a tracker on Zenoh
def _refined_planner(job):
    """The tracker tests' straight-leaders planner, then planner.refine of every leader from its start heading
    on the scenario's control period (what gpmp2_planner does with refine: true, in zero planning time)."""
    from planner.refine import RefineParams, refine
    from test_tracker import leaders_planner

    res = leaders_planner(job)
    doc = res["trajectory"]
    dt = float(job.scenario.section("sim")["dt"])
    if job.request.options.refine:
        doc["refined"] = {}
        for aid, e in doc["agents"].items():
            a = job.scenario.agent(aid)
            prm = RefineParams.for_robot("burger", allow_reverse=False, control_period_s=dt, max_step_s=8 * dt)
            r = refine(np.asarray(e["t"]), np.column_stack([e["x"], e["y"]]), np.column_stack([e["vx"], e["vy"]]),
                       theta0=float(a.start[2]), params=prm)
            doc["refined"][aid] = _doc_entry(r)
    return res


@pytest.mark.parametrize("refine", [True, False], ids=["refined", "gp"])
def test_tracker_follows_a_turn_on_the_spot(router, sessions, make_service, tmp_path, refine):
    """Leaders start facing away from the goal (180°).  With refine: true the leader's tracker gets the refined
    trajectory (theta, omega), turns on the spot with it and stays within a centimetre of it; the GP plan of the
    same request without refine is followed with the old, velocity-only reading (several cm behind)."""
    from server import client
    from test_tracker import TEAM, TeamEnv, open_doc

    doc = open_doc()
    for a in doc["team"]:
        if a["id"] in ("r1", "r2"):
            a["start"] = [a["start"][0], a["start"][1], math.pi]
    env = TeamEnv(router, sessions, tmp_path, doc=doc, scale=4.0)  # 16 s plan: 4 s wall
    try:
        make_service(id="pr", planner=_refined_planner)
        r1 = env.start("r1")
        assert env.wait_alive(["r1"])
        # the plan starts 10 s of team time (2.5 s wall: planning + refinement on a loaded machine) after the
        # request; the tracker holds its start pose until then (a tracker that got its plan late would chase a
        # reference that already runs at v_max, and never catch up)
        t0 = env.clock.now() + 10.0
        rep = client.plan({"inline": env.doc, "team": TEAM, "options": {"refine": refine, "t0": t0}}, 10.0,
                          session=env.session)
        assert rep.roles["r1"] == "L1"
        assert wait_until(lambda: r1.tracker.view.kind == "leader", 5.0)
        track = r1.tracker.view.track
        assert track.has_heading is refine and track.t0 == t0
        assert r1.tracker.sim_t < t0, "the plan reached the tracker after its start time (machine too slow)"
        env.team_time_wait(track.t_end + 1.0)
        assert wait_until(lambda: r1.tracker.sim_t >= track.t_end + 0.5, 5.0)
        rec = r1.tracker._rec
        n = min(len(rec["t"]), len(rec["x"]), len(rec["y"]), len(rec["yaw"]))
        t = np.asarray(rec["t"][:n])
        sel = (t >= track.t0) & (t <= track.t_end)
        assert sel.sum() > 100
        ref = [track.sample(float(x)) for x in t[sel]]
        e = np.hypot(np.asarray(rec["x"][:n])[sel] - [s[0] for s in ref], np.asarray(rec["y"][:n])[sel] - [s[1] for s in ref])
        if refine:
            assert e.max() < TRACKER_REFINED_M, e.max()
            yaw_err = np.angle(np.exp(1j * (np.asarray(rec["yaw"][:n])[sel] - [s[6] for s in ref])))
            # the first tick after t0 may come up to one step after the reference began turning at ω_max; the
            # plant saturates at ω_max too, so that lag stays until the turn (π at 2.84 rad/s, ~1.1 s) is over
            assert np.abs(yaw_err).max() < 2.84 * 0.04 + TURN_HEADING_RAD
            assert np.abs(yaw_err[t[sel] > track.t0 + 2.0]).max() < TURN_HEADING_RAD
        else:
            assert e.max() > 3 * TRACKER_REFINED_M, e.max()
        assert r1.tracker.stats["collisions_obstacle"] == 0
    finally:
        env.close()
