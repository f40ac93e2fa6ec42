"""Replanning a chained goal sequence leg by leg (planner.sequence_replan): later legs, time shifts, derived pieces."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from maps import Rectangle, World
from planner import PlanAgent, PlannerParams, PlanProblem, PlanStatus
from planner.errors import InvalidProblemError
from planner.planner import dense_check
from planner.replan import IncrementalPlanner
from planner.sequence import concatenate, plan_sequence
from planner.sequence_replan import SequenceReplanner
from planner.trajectory import Trajectory

BOUNDS = (0, 0, 14, 6)
SPACING = 1.0
FOLLOWER_OFFSET = np.array([-1.0, 0.0])  # F behind the leaders' midpoint


def _problem(sdf, x0: float, x1: float) -> PlanProblem:
    ag = (PlanAgent(id="L1", start=[x0, 3.0 + SPACING / 2], goal=[x1, 3.0 + SPACING / 2]),
          PlanAgent(id="L2", start=[x0, 3.0 - SPACING / 2], goal=[x1, 3.0 - SPACING / 2]))
    return PlanProblem(sdf=sdf, agents=ag, formation={("L1", "L2"): [0.0, SPACING]},
                       params=PlannerParams(n_support=24))


def _derive(agent_id, leg) -> Trajectory:
    """The follower "F": the leaders' midpoint plus FOLLOWER_OFFSET, at the leaders' support times."""
    tr = leg.result.trajectories
    S = 0.5 * (tr["L1"].states + tr["L2"].states)
    S[:, :2] += FOLLOWER_OFFSET
    return Trajectory(agent_id=agent_id, times=tr["L1"].times, states=S)


@pytest.fixture(scope="module")
def two_legs():
    """Two leaders planned over two legs on the open map, (1, y) -> (6, y) -> (12, y); a follower "F" (never
    planned) gets a derived piece in both, as plan_sequence's derive gives one to an agent that follows."""
    sdf0 = World(bounds=BOUNDS).sdf(0.05)
    seq = plan_sequence([_problem(sdf0, 1.0, 6.0), _problem(sdf0, 6.0, 12.0)])
    assert seq.succeeded
    legs_r = tuple(dataclasses.replace(lg, derived={"F": _derive("F", lg)}) for lg in seq.legs)
    trajs = dict(seq.trajectories)
    trajs["F"] = concatenate([lg.derived["F"] for lg in legs_r], agent_id="F")
    return dataclasses.replace(seq, legs=legs_r, trajectories=trajs), sdf0


def _world(*prims):
    return World(bounds=BOUNDS, primitives=tuple(prims)).sdf(0.05)


def _margin(prob, sdf):
    return prob.params.collision_margin + sdf.optimism_m


def test_a_box_on_a_later_leg_is_replanned_from_the_running_leg(two_legs):
    """A box on L1's route in leg 1 while the team drives leg 0: leg 1 is replanned (its pieces came within the
    trigger distance), leg 0 is not (nothing new near it) and is unchanged before the switch (1e-9), the new leg 1 clears the box by the
    planner's margin, the follower's leg-1 piece is derived again from the new leaders, and the legs meet (the
    second starts at the first's end state: 1e-4 m, m/s — the goal prior's σ)."""
    seq, _ = two_legs
    box = Rectangle(center=[9.0, 3.7], size=[0.6, 0.6])
    sdf1 = _world(box)
    sr = SequenceReplanner(seq, derive=_derive)
    old = sr.trajectories()
    t_sw = 0.5 * seq.legs[0].t_end
    out = sr.replan(sdf1, t_switch=t_sw, regions=[[8.7, 3.4, 9.3, 4.0]])
    assert out.succeeded and out.leg == 0, out.message
    assert out.legs_replanned == (1,) and not out.failed_legs  # leg 0 passes nowhere near the box: left as it is
    assert 0 not in out.results and out.mode == "incremental"
    assert out.shift_s == pytest.approx(0.0, abs=1e-9)  # incremental: the leg keeps its horizon
    assert out.leg_times[1] == pytest.approx((seq.legs[1].t_start, seq.legs[1].t_end))
    new = out.trajectories
    tt = np.linspace(0.0, out.t_switch, 30)
    for a in ("L1", "L2", "F"):
        assert np.allclose(old[a].sample(tt)[0], new[a].sample(tt)[0], atol=1e-9, rtol=0), a
    leg1 = {a: Trajectory(agent_id=a, times=new[a].times[new[a].times >= seq.legs[1].t_start - 1e-9],
                          states=new[a].states[new[a].times >= seq.legs[1].t_start - 1e-9]) for a in ("L1", "L2")}
    prob1 = dataclasses.replace(seq.legs[1].problems[0], sdf=sdf1)
    clear, _, _ = dense_check(prob1, leg1)
    assert min(clear.values()) >= _margin(prob1, sdf1)
    old1 = {a: Trajectory(agent_id=a, times=old[a].times[old[a].times >= seq.legs[1].t_start - 1e-9],
                          states=old[a].states[old[a].times >= seq.legs[1].t_start - 1e-9]) for a in ("L1", "L2")}
    assert dense_check(prob1, old1)[0]["L1"] < 0  # the old leg 1 runs through the box
    # F's leg-1 piece follows the new leaders
    ts = np.linspace(seq.legs[1].t_start, seq.legs[1].t_end, 40)
    mid = 0.5 * (new["L1"].sample(ts)[0] + new["L2"].sample(ts)[0]) + FOLLOWER_OFFSET
    assert np.allclose(new["F"].sample(ts)[0], mid, atol=1e-6)
    assert not np.allclose(old["F"].sample(ts)[0], new["F"].sample(ts)[0], atol=0.02)
    tj = out.leg_times[0][1]
    for a in ("L1", "L2"):
        p0, v0, _ = new[a].sample(tj - 1e-9)
        p1, v1, _ = new[a].sample(tj + 1e-9)
        assert np.allclose(p0, p1, atol=1e-4) and np.allclose(v0, v1, atol=1e-4)


def test_a_longer_detour_moves_the_later_legs(two_legs):
    """A wall across leg 0's route (the reroute: a new horizon at the old pace): leg 0 ends later and leg 1 runs
    exactly that much later, unchanged otherwise (its pieces at t + shift are the old ones at t, 1e-4 m — the
    rerouted leg's end state, where leg 1 starts, is the goal prior's to σ)."""
    seq, _ = two_legs
    wall = Rectangle(center=[3.5, 3.0], size=[0.3, 3.0])
    sdf1 = _world(wall)
    sr = SequenceReplanner(seq, derive=_derive)
    old = sr.trajectories()
    out = sr.replan(sdf1, t_switch=0.15 * seq.legs[0].t_end, regions=[[3.35, 1.5, 3.65, 4.5]])
    assert out.succeeded and out.mode in ("rerouted", "batch"), out.message
    assert out.legs_replanned == (0,)
    assert out.shift_s > 1.0  # round the wall is longer
    (s0, e0), (s1, e1) = out.leg_times
    assert e0 == pytest.approx(seq.legs[0].t_end + out.shift_s) and s1 == pytest.approx(e0)
    assert e1 == pytest.approx(seq.legs[1].t_end + out.shift_s)
    ts = np.linspace(seq.legs[1].t_start, seq.legs[1].t_end, 50)
    for a in ("L1", "L2", "F"):
        assert np.allclose(out.trajectories[a].sample(ts + out.shift_s)[0], old[a].sample(ts)[0], atol=1e-4), a
        assert out.trajectories[a].times[-1] == pytest.approx(e1)
    # the planners of the later legs are on the moved clock too: a replan of leg 1 now starts at its new start
    assert sr.switch_time(s1 + 0.01) > s1 and sr.leg_at(s1 + 0.01) == 1
    # trajectories() joins the pieces again once they changed (it keeps the last join): the new pieces, not the old
    for a in ("L1", "L2", "F"):
        joined = concatenate([lg.pieces()[a] for lg in sr.legs if a in lg.pieces()], agent_id=a)
        np.testing.assert_array_equal(sr.trajectories()[a].states, joined.states)
        np.testing.assert_array_equal(sr.trajectories()[a].times, joined.times)


def test_one_leg_replans_as_the_incremental_planner_does(two_legs):
    """A one-leg sequence is replanned exactly as IncrementalPlanner replans the leg (same trajectories, 1e-12)."""
    seq, _ = two_legs
    one = dataclasses.replace(seq, legs=(dataclasses.replace(seq.legs[0], derived={}),), n_legs=1,
                              trajectories=dict(seq.legs[0].result.trajectories))
    box = Rectangle(center=[3.5, 3.7], size=[0.6, 0.6])
    sdf1 = _world(box)
    region = [[3.2, 3.4, 3.8, 4.0]]
    a = SequenceReplanner(one).replan(sdf1, t_switch=4.0, regions=region)
    b = IncrementalPlanner(one.legs[0].problems[0], one.legs[0].result).replan(sdf1, t_switch=4.0, regions=region)
    assert a.succeeded and b.succeeded and a.mode == b.mode
    for ag in ("L1", "L2"):
        np.testing.assert_allclose(a.trajectories[ag].states, b.trajectories[ag].states, atol=1e-12, rtol=0)
    assert a.switch_error_m == pytest.approx(b.switch_error_m, abs=1e-12)


def test_sequences_it_cannot_replan_are_refused_by_name(two_legs):
    seq, sdf0 = two_legs
    with pytest.raises(InvalidProblemError, match="derive callback"):
        SequenceReplanner(seq)  # F is derived
    lg = seq.legs[0]
    grouped = dataclasses.replace(seq, legs=(dataclasses.replace(lg, problems=(lg.problems[0], lg.problems[0])),))
    with pytest.raises(InvalidProblemError, match="leg 0 is planned as 2 groups"):
        SequenceReplanner(grouped, derive=_derive)
    with pytest.raises(InvalidProblemError, match="no planned leg"):
        SequenceReplanner(dataclasses.replace(seq, legs=()))


def test_a_failed_switch_leg_changes_nothing(two_legs):
    """The switch state inside an obstacle of the new map: the replan fails, names the leg, and the plan is kept."""
    seq, _ = two_legs
    sr = SequenceReplanner(seq, derive=_derive)
    old = sr.trajectories()
    t_sw = 0.5 * seq.legs[0].t_end
    p = old["L1"].sample(sr.switch_time(t_sw))[0]
    sdf1 = _world(Rectangle(center=list(p), size=[1.2, 1.2]))
    out = sr.replan(sdf1, t_switch=t_sw)
    assert not out.succeeded and out.status != PlanStatus.SUCCEEDED
    assert out.message.startswith("leg 0 of 2: ")
    for a in old:
        np.testing.assert_array_equal(sr.trajectories()[a].states, old[a].states)


def test_a_second_replan_after_the_leg_graph_started_anew_keeps_the_whole_leg(two_legs):
    """After a replan late in a leg the leg's graph starts anew from the switch (IncrementalPlanner re-anchoring), so
    the next replan's trajectories begin there; the leg's pieces still cover the whole leg: the plan starts at 0,
    equals the previous one before the second switch (1e-9) and the legs still meet."""
    seq, _ = two_legs
    sr = SequenceReplanner(seq, derive=_derive)
    T0 = seq.legs[0].t_end
    first = sr.replan(_world(Rectangle(center=[4.5, 3.7], size=[0.6, 0.6])), t_switch=0.4 * T0,
                      regions=[[4.2, 3.4, 4.8, 4.0]])
    assert first.succeeded, first.message
    assert sr.prepare(0.4 * T0)  # the graph from the switch on (re-anchored), off the latency path
    assert sr.legs[0].planner.t_offset + sr.legs[0].planner.times[0] > 0.0
    before = sr.trajectories()
    boxes = (Rectangle(center=[4.5, 3.7], size=[0.6, 0.6]), Rectangle(center=[5.3, 2.3], size=[0.4, 0.4]))
    second = sr.replan(_world(*boxes), t_switch=0.6 * T0, regions=[[5.1, 2.1, 5.5, 2.5]])
    assert second.succeeded and second.mode != "none", second.message
    assert np.max(np.abs(second.trajectories["L2"].positions[:, 1] - before["L2"].positions[:, 1])) > 0.05
    for a in ("L1", "L2", "F"):
        tr = second.trajectories[a]
        assert tr.times[0] == 0.0 and tr.times[-1] == pytest.approx(second.leg_times[1][1])
        tt = np.linspace(0.0, second.t_switch - 1e-6, 40)
        assert np.allclose(before[a].sample(tt)[0], tr.sample(tt)[0], atol=1e-9, rtol=0), a
    assert second.switch_error_m <= 1e-9 and second.switch_error_m_s <= 1e-9


def test_a_leg_the_batch_planner_replanned_is_built_again_from_its_pieces(two_legs, monkeypatch):
    """A batch fallback changes the leg's support spacing at the switch.  A planner built again from those pieces
    (its graph dropped: SequenceReplanner.prepare drops the graphs of ended legs) starts at the last spacing
    change, and replans as any: the plan before the new switch unchanged (1e-9), the new box cleared."""
    seq, _ = two_legs
    monkeypatch.setattr(IncrementalPlanner, "_reroute", lambda self, *a, **k: None)  # straight to the batch planner
    sr = SequenceReplanner(seq, derive=_derive)
    T0 = seq.legs[0].t_end
    wall = Rectangle(center=[3.5, 3.0], size=[0.3, 3.0])
    first = sr.replan(_world(wall), t_switch=0.15 * T0, regions=[[3.35, 1.5, 3.65, 4.5]])
    assert first.succeeded and first.mode == "batch", first.message
    d = np.diff(sr.legs[0].planned["L1"].times)
    assert np.ptp(d) > 1e-3  # two spacings: the old plan's to the switch, the batch plan's after
    monkeypatch.undo()
    sr.prepare(first.t_switch)
    sr.legs[0].planner = None  # as if dropped
    before = sr.trajectories()
    t2 = first.t_switch + 0.5 * (first.leg_times[0][1] - first.t_switch)
    box = Rectangle(center=list(np.asarray(before["L2"].sample(t2 + 4.0)[0]) + [0.0, -0.2]), size=[0.4, 0.4])
    second = sr.replan(_world(wall, box), t_switch=t2)
    assert second.succeeded and second.legs_replanned and second.legs_replanned[0] == 0, second.message
    assert sr.legs[0].planner.t_offset == pytest.approx(first.t_switch)  # the graph starts at the spacing change
    tt = np.linspace(0.0, second.t_switch - 1e-6, 40)
    for a in ("L1", "L2", "F"):
        assert np.allclose(before[a].sample(tt)[0], second.trajectories[a].sample(tt)[0], atol=1e-9, rtol=0), a
    prob = dataclasses.replace(seq.legs[0].problems[0], sdf=_world(wall, box))
    leg0 = {a: Trajectory(agent_id=a, times=tr.times[tr.times <= second.leg_times[0][1] + 1e-9],
                          states=tr.states[tr.times <= second.leg_times[0][1] + 1e-9])
            for a, tr in second.trajectories.items() if a in ("L1", "L2")}
    assert min(dense_check(prob, leg0)[0].values()) >= _margin(prob, prob.sdf)


def test_off_tube_names_the_leaders_away_from_their_plan_only(two_legs):
    """off_tube: a leader 0.4 m from its planned position is off a 0.35 m tube (its position and the plan's velocity
    there are returned), one 0.3 m away is not; the follower F is never (its piece is derived, not driven), nor an
    agent the plan does not know."""
    seq, _ = two_legs
    sr = SequenceReplanner(seq, derive=_derive)
    tr = sr.trajectories()
    t = 0.5 * seq.legs[0].t_end
    p = {a: np.asarray(tr[a].sample(t)[0])[:2] for a in ("L1", "L2", "F")}
    obs = [("L1", t, p["L1"] + [0.0, 0.4]), ("L2", t, p["L2"] + [0.3, 0.0]), ("F", t, p["F"] + [2.0, 0.0]),
           ("nobody", t, (0.0, 0.0))]
    off = sr.off_tube(obs, 0.35)
    assert set(off) == {"L1"}
    np.testing.assert_allclose(off["L1"][0], p["L1"] + [0.0, 0.4])
    np.testing.assert_allclose(off["L1"][1], np.asarray(tr["L1"].sample(t)[1])[:2], atol=1e-12)
    # after the plan's end nobody is off a tube (a replan from there changes nothing): a leader 1 m from its goal
    t_end = seq.legs[-1].t_end
    goal = np.asarray(tr["L1"].sample(t_end)[0])[:2]
    assert set(sr.off_tube([("L1", t_end - 0.5, goal + [1.0, 0.0])], 0.35)) == {"L1"}
    assert sr.off_tube([("L1", t_end, goal + [1.0, 0.0]), ("L1", t_end + 5.0, goal + [1.0, 0.0])], 0.35) == {}
    # nor when a replan switching lead_s later would switch at or after the end
    assert sr.off_tube([("L1", t_end - 0.5, goal + [1.0, 0.0])], 0.35, lead_s=0.5) == {}
    assert set(sr.off_tube([("L1", t_end - 0.6, goal + [1.0, 0.0])], 0.35, lead_s=0.5)) == {"L1"}


def test_a_later_leg_close_to_what_its_map_already_had_is_not_replanned(two_legs):
    """A later leg's pieces that already passed close to an obstacle of the map they were planned on (a doorway
    post within the trigger distance) are not a reason to replan it: only a new field that makes them worse is."""
    seq, _ = two_legs
    p = seq.legs[1].result.trajectories["L1"].sample(0.5 * (seq.legs[1].t_start + seq.legs[1].t_end))[0]
    r1 = seq.legs[1].problems[0].agents[0].radius
    post = Rectangle(center=[float(p[0]), float(p[1]) + r1 + 0.05 + 0.1], size=[0.2, 0.2])  # 0.05 m beyond L1's body
    mapped = _world(post)
    legs = tuple(dataclasses.replace(lg, problems=(dataclasses.replace(lg.problems[0], sdf=mapped),))
                 for lg in seq.legs)
    seq_m = dataclasses.replace(seq, legs=legs)
    prob1 = legs[1].problems[0]
    assert min(dense_check(prob1, seq.legs[1].result.trajectories)[0].values()) < 0.5 * prob1.params.epsilon
    sr = SequenceReplanner(seq_m, derive=_derive)
    elsewhere = Rectangle(center=[3.0, 0.6], size=[0.3, 0.3])  # a new box far from every route
    out = sr.replan(_world(post, elsewhere), t_switch=0.5 * seq.legs[0].t_end)
    assert out.succeeded and out.legs_replanned == () and out.mode == "none", out.message
    box = Rectangle(center=[9.0, 3.7], size=[0.6, 0.6])  # and one on L1's route of leg 1
    out = sr.replan(_world(post, elsewhere, box), t_switch=0.5 * seq.legs[0].t_end)
    assert out.succeeded and out.legs_replanned == (1,), out.message


def test_the_legs_keep_the_sequence_time_budget_not_what_was_left_of_it(two_legs):
    """Each leg's problem is the chained one, whose planner budget was what the sequence had left when it reached the
    leg; a replan's batch fallback gets the sequence's budget (the first leg's) instead."""
    seq, _ = two_legs
    legs = list(seq.legs)
    for k, b in ((0, 30.0), (1, 1e-6)):
        p = legs[k].problems[0]
        legs[k] = dataclasses.replace(legs[k], problems=(dataclasses.replace(
            p, params=dataclasses.replace(p.params, time_budget_s=b)),))
    sr = SequenceReplanner(dataclasses.replace(seq, legs=tuple(legs)), derive=_derive)
    assert [lg.problem.params.time_budget_s for lg in sr.legs] == [30.0, 30.0]


def test_a_later_leg_that_cannot_be_replanned_keeps_its_pieces_and_is_named(two_legs):
    """A box over L1's goal of leg 1 (no replan can end there): the replan still succeeds for what it could do, leg
    1 is named in failed_legs and keeps its old pieces (the service then keeps the trigger's regions)."""
    seq, _ = two_legs
    sr = SequenceReplanner(seq, derive=_derive)
    old = sr.trajectories()
    g = seq.legs[1].result.trajectories["L1"].positions[-1]
    out = sr.replan(_world(Rectangle(center=list(g), size=[0.5, 0.5])), t_switch=0.5 * seq.legs[0].t_end)
    assert out.succeeded and out.failed_legs == (1,) and 1 not in out.legs_replanned, out.message
    assert "not replanned (old pieces kept)" in out.message and "leg 1 of 2" in out.message
    for a in ("L1", "L2", "F"):
        np.testing.assert_array_equal(out.trajectories[a].states, old[a].states)


def test_switch_time_is_the_leg_graphs_own_after_it_started_anew(two_legs):
    """After a re-anchor the leg's graph starts at the last switch: a switch asked for before it is made there (the
    graph has no earlier support), and switch_time says so (a refined reference is sampled there)."""
    seq, _ = two_legs
    sr = SequenceReplanner(seq, derive=_derive)
    T0 = seq.legs[0].t_end
    first = sr.replan(_world(Rectangle(center=[4.5, 3.7], size=[0.6, 0.6])), t_switch=0.4 * T0,
                      regions=[[4.2, 3.4, 4.8, 4.0]])
    assert first.succeeded and sr.prepare(0.4 * T0)
    dt = float(np.diff(seq.legs[0].result.trajectories["L1"].times)[0])
    assert sr.switch_time(first.t_switch - 2.5 * dt) == pytest.approx(first.t_switch)
    assert sr.switch_time(first.t_switch + 0.5 * dt) == pytest.approx(first.t_switch + dt)


def test_a_switch_state_within_centimetres_of_the_plan_does_not_make_the_switch_leg_replan(two_legs):
    """In a sequence the switch leg is replanned from given switch states only when one is off the plan (OFF_PLAN_M):
    2 cm off (a refined reference's state) leaves leg 0 as it is; 0.3 m off replans it from there."""
    from planner.sequence_replan import OFF_PLAN_M

    seq, sdf0 = two_legs
    sr = SequenceReplanner(seq, derive=_derive)
    t_sw = 0.5 * seq.legs[0].t_end
    t_s = sr.switch_time(t_sw)
    p, v, _ = sr.trajectories()["L1"].sample(t_s)
    near = {"L1": np.concatenate([np.asarray(p)[:2] + [0.0, 0.4 * OFF_PLAN_M], np.asarray(v)[:2]])}
    out = sr.replan(sdf0, t_switch=t_sw, states=near)
    assert out.succeeded and out.legs_replanned == () and out.mode == "none", out.message
    off = {"L1": np.concatenate([np.asarray(p)[:2] + [0.0, 0.3], np.asarray(v)[:2]])}
    out = sr.replan(sdf0, t_switch=t_sw, states=off)
    assert out.succeeded and out.legs_replanned[:1] == (0,), out.message
    assert out.switch_error_m == pytest.approx(0.3, abs=1e-6)  # it starts where L1 is


def test_a_mover_predicted_on_a_later_leg_replans_that_leg(two_legs):
    """A person predicted to cross L1's route in leg 1 (not leg 0's): given the prediction while the team drives
    leg 0, the sequence replans leg 1 too (its pieces come near the disc when it is there), and the new leg 1
    keeps the leaders clear of the disc at every time it is predicted."""
    from maps.moving import PredictedDisc, predicted_distance

    seq, sdf0 = two_legs
    lg1 = seq.legs[1]
    tr = lg1.result.trajectories["L1"]
    t_x = float(np.interp(9.0, tr.positions[:, 0], tr.times))  # L1 at x = 9 (a leg's times: the plan clock)
    t_sw = 0.5 * seq.legs[0].t_end
    disc = PredictedDisc(centre=[9.0, 3.5 - 0.25 * (t_x - t_sw)], velocity=[0.0, 0.25], radius=0.25, t0=t_sw,
                         t_end=lg1.t_end)
    sr = SequenceReplanner(seq, derive=_derive)
    out = sr.replan(sdf0, t_switch=t_sw, movers=(disc,))
    assert out.succeeded and 1 in out.legs_replanned, out.message
    new = sr.trajectories()
    for a in ("L1", "L2"):
        ts = np.linspace(t_sw, float(new[a].times[-1]), 3000)
        d, _ = predicted_distance(np.asarray(new[a].sample(ts)[0])[:, :2], ts, [disc])
        assert float(d.min()) - 0.2 > 0.02, a  # body radius 0.2 m; > 2 cm: the hinge's equilibrium
    old = seq.trajectories["L1"]
    ts = np.linspace(t_sw, float(old.times[-1]), 3000)
    assert float(predicted_distance(np.asarray(old.sample(ts)[0])[:, :2], ts, [disc])[0].min()) - 0.2 < 0
    # the same prediction again, with a trigger just below ε (the replanned leg keeps ~0.185 m from the disc):
    # leg 1 was planned round it, so it is not replanned again (its clearance is compared with the last movers')
    again = sr.replan(sdf0, t_switch=t_sw + 0.2, movers=(disc,), trigger_m=0.19)
    assert again.succeeded and 1 not in again.legs_replanned, again.message


def test_prepare_after_the_last_leg_builds_nothing(two_legs, monkeypatch):
    """Once the plan time is past the last leg's end there is nothing left to replan: prepare() drops the leg
    planners and builds none again.  Before, it dropped the last leg's planner and built it anew on every call (the
    service calls it on every scan step): an IncrementalPlanner per scan for the rest of the run, half the
    planner service's CPU in the ×8 demo, which starved the trackers into tube replans."""
    seq, sdf0 = two_legs
    sr = SequenceReplanner(seq, derive=_derive)
    built = []
    real = SequenceReplanner._planner

    def counting(self, lg):
        built.append(lg.index)
        return real(self, lg)

    monkeypatch.setattr(SequenceReplanner, "_planner", counting)
    assert sr.prepare(0.0) and built == [0, 1]
    t_after = sr.legs[-1].t_end + 1.0
    sr.prepare(t_after)
    n = len(built)
    for k in range(3):
        assert not sr.prepare(t_after + k)
    assert len(built) == n and all(lg.planner is None for lg in sr.legs)
    out = sr.replan(sdf0, t_switch=t_after + 5.0)  # a replan asked for after the end: nothing to do, nothing built
    assert out.succeeded and len(built) == n
