"""planner.sequence: chained legs, concatenation at the junctions, statuses naming the leg, derived pieces."""
import dataclasses

import numpy as np
import pytest

from maps import Circle, Rectangle, World
from planner import (GoalInCollisionError, InvalidProblemError, PlanAgent, PlannerParams, PlanProblem, PlanStatus,
                     Trajectory)
from planner.sequence import concatenate, plan_sequence, shift_trajectory
from tests.tolerances import EXACT

# the end priors are tight (σ = 1e-3 m, 1e-3 m/s): a chained start sits within a few σ of the previous end
PRIOR = 5e-3


@pytest.fixture(scope="module")
def sdf():
    return World(bounds=(0, 0, 10, 6)).sdf(0.1)


def _prm(**kw):
    base = dict(n_support=12, check_inter=2, initialisation="gp_mean", max_iterations=50)
    base.update(kw)
    return PlannerParams(**base)


def _leg(sdf, moves, **kw):
    """moves: {agent id: (start, goal) or (start, goal, start_velocity, goal_velocity)}."""
    ags = []
    for aid, m in moves.items():
        sv, gv = (m[2], m[3]) if len(m) == 4 else (None, None)
        ags.append(PlanAgent(id=aid, start=m[0], goal=m[1], start_velocity=sv, goal_velocity=gv, v_max=0.5))
    return PlanProblem(sdf=sdf, agents=tuple(ags), params=_prm(**kw))


@pytest.fixture(scope="module")
def three_legs(sdf):
    legs = [
        _leg(sdf, {"a": ([1, 1], [4, 2], None, [0.1, 0.05]), "b": ([1, 4], [4, 5], None, [0.1, 0.0])}, total_time=20.0),
        _leg(sdf, {"a": ([4, 2], [7, 1]), "b": ([4, 5], [7, 4])}, total_time=25.0, n_support=16),
        _leg(sdf, {"a": ([7, 1], [8, 3]), "b": ([7, 4], [8, 5])}),
    ]
    return legs, plan_sequence(legs)


def test_legs_concatenate_continuously_with_times_offset(three_legs):
    legs, res = three_legs
    assert res.status is PlanStatus.SUCCEEDED and res.succeeded
    assert res.message.startswith("all 3 legs succeeded")
    assert len(res.legs) == res.n_legs == 3 and res.stopped_at is None
    durations = [leg.t_end - leg.t_start for leg in res.legs]
    assert durations[0] == pytest.approx(20.0) and durations[1] == pytest.approx(25.0)
    for k in range(1, 3):
        assert res.legs[k].t_start == res.legs[k - 1].t_end
    for aid in ("a", "b"):
        tr = res.trajectories[aid]
        assert np.all(np.diff(tr.times) > 0)
        assert tr.start_time == 0.0
        assert tr.end_time == pytest.approx(sum(durations), abs=EXACT)
        # one duplicated junction state dropped per junction
        assert len(tr.times) == sum(len(r.trajectories[aid].times) for leg in res.legs for r in leg.results) - 2
        assert res.planned_legs[aid] == (0, 1, 2) and res.derived_legs[aid] == ()
        for k in range(1, 3):
            prev, cur = res.legs[k - 1].result.trajectories[aid], res.legs[k].result.trajectories[aid]
            tj = res.legs[k].t_start
            # position and velocity continuous at the junction: the next leg starts at the previous end state
            np.testing.assert_allclose(cur.positions[0], prev.positions[-1], atol=PRIOR)
            np.testing.assert_allclose(cur.velocities[0], prev.velocities[-1], atol=PRIOR)
            p_lo, v_lo, _ = tr.sample(tj - 1e-6)
            p_hi, v_hi, _ = tr.sample(tj + 1e-6)
            np.testing.assert_allclose(p_lo, p_hi, atol=1e-5)
            np.testing.assert_allclose(v_lo, v_hi, atol=1e-4)
        # the concatenation samples like each leg's own trajectory inside that leg (up to the junction state
        # kept from the previous leg, within the end priors, in a leg's first interval)
        for leg in res.legs:
            ts = np.linspace(leg.t_start + 0.1, leg.t_end - 0.1, 7)
            np.testing.assert_allclose(tr.sample(ts)[0], leg.result.trajectories[aid].sample(ts)[0], atol=PRIOR)
            ts = np.linspace(leg.t_start + (leg.t_end - leg.t_start) / 4, leg.t_end - 0.1, 5)  # past the first interval
            np.testing.assert_allclose(tr.sample(ts)[0], leg.result.trajectories[aid].sample(ts)[0], atol=EXACT)
    # a moving junction: leg 1 started with leg 0's end velocity (≈ its goal velocity), not at rest
    a1 = res.legs[1].problems[0].agents[0]
    np.testing.assert_allclose(a1.start_velocity, [0.1, 0.05], atol=PRIOR)
    np.testing.assert_allclose(a1.start, res.legs[0].result.trajectories["a"].positions[-1], atol=EXACT)


def test_summary_numbers_and_plan_result(three_legs):
    legs, res = three_legs
    pr = res.to_plan_result()
    assert pr.status is PlanStatus.SUCCEEDED
    assert pr.iterations == sum(leg.result.iterations for leg in res.legs) == res.iterations
    assert pr.solve_time_s == pytest.approx(sum(leg.result.solve_time_s for leg in res.legs))
    assert pr.min_clearance_m == min(leg.result.min_clearance_m for leg in res.legs)
    assert pr.total_time_s == pytest.approx(res.legs[-1].t_end)
    assert set(pr.trajectories) == {"a", "b"} and pr.trajectories["a"] is res.trajectories["a"]


def test_failing_leg_names_the_leg_and_later_legs_are_still_planned(three_legs):
    legs, _ = three_legs
    # a disc on agent a's straight line of leg 1 only, and one iteration there: leg 1 cannot succeed
    blocked = World(bounds=(0, 0, 10, 6), primitives=(Circle(center=[5.5, 1.5], radius=0.4),)).sdf(0.1)
    legs = [dataclasses.replace(p, sdf=blocked) for p in legs]
    legs[1] = dataclasses.replace(legs[1], params=dataclasses.replace(legs[1].params, max_iterations=1,
                                                                      initialisation="gp_mean"))
    res = plan_sequence(legs)
    assert not res.succeeded and res.status is res.legs[1].status
    assert res.status in (PlanStatus.NOT_CONVERGED, PlanStatus.IN_COLLISION)
    assert res.message.startswith("leg 1 of 3: ") and res.legs[1].result.message in res.message
    assert res.legs[0].status is PlanStatus.SUCCEEDED and res.legs[2].status is PlanStatus.SUCCEEDED
    assert res.trajectories["a"].end_time == pytest.approx(res.legs[2].t_end)


def test_cancel_stops_the_sequence(three_legs):
    legs, _ = three_legs
    res = plan_sequence(legs, cancel=lambda: True)
    assert res.status is PlanStatus.CANCELLED and res.message.startswith("leg 0 of 3: ")
    assert len(res.legs) == 1 and res.stopped_at == 1
    assert res.trajectories["a"].end_time == pytest.approx(res.legs[0].t_end)


def test_time_budget_covers_the_whole_sequence(three_legs):
    legs, _ = three_legs
    res = plan_sequence(legs, time_budget_s=1e-9)
    assert res.status is PlanStatus.TIMED_OUT and res.message.startswith("leg ")
    assert len(res.legs) <= 1


def test_progress_reports_the_leg(three_legs):
    legs, _ = three_legs
    seen = []
    plan_sequence(legs[:2], progress=lambda p: seen.append((p.leg, p.n_legs, p.iteration)))
    assert {s[0] for s in seen} == {0, 1} and all(s[1] == 2 and s[2] >= 1 for s in seen)


def test_input_error_of_a_later_leg_names_it():
    world = World(bounds=(0, 0, 10, 6), primitives=(Rectangle(center=[8.0, 3.0], size=[1.0, 1.0]),))
    sdf = world.sdf(0.1)
    legs = [_leg(sdf, {"a": ([1, 3], [5, 3])}), _leg(sdf, {"a": ([5, 3], [8, 3])})]
    with pytest.raises(GoalInCollisionError, match=r"^leg 1: agent 'a' goal"):
        plan_sequence(legs)


def test_agents_missing_from_a_leg_need_derive(sdf):
    legs = [_leg(sdf, {"a": ([1, 1], [4, 1])}), _leg(sdf, {"b": ([4, 3], [7, 3])})]
    with pytest.raises(InvalidProblemError, match="derive"):
        plan_sequence(legs)


def test_derived_pieces_fill_the_legs_an_agent_does_not_lead(sdf):
    """a leads leg 0, b leads leg 1; the other one follows 2 m above/below its leader (derived)."""
    legs = [_leg(sdf, {"a": ([1, 1], [4, 1])}, total_time=20.0), _leg(sdf, {"b": ([4, 3], [7, 3])}, total_time=20.0)]
    shift = {"b": np.array([0.0, 2.0]), "a": np.array([0.0, -2.0])}
    calls = []

    def derive(aid, leg):
        calls.append((aid, leg.index))
        (lead,) = leg.result.trajectories.values()
        st = np.hstack([lead.positions + shift[aid], lead.velocities])
        return Trajectory(agent_id=aid, times=lead.times, states=st)

    res = plan_sequence(legs, derive=derive)
    assert res.succeeded and calls == [("b", 0), ("a", 1)]
    assert res.planned_legs == {"a": (0,), "b": (1,)} and res.derived_legs == {"a": (1,), "b": (0,)}
    # b's leg 1 started at the end of its derived piece (chained hand-off), not at the nominal (4, 3)
    np.testing.assert_allclose(res.legs[1].problems[0].agents[0].start, res.legs[0].derived["b"].positions[-1],
                               atol=EXACT)
    for aid in ("a", "b"):
        tr = res.trajectories[aid]
        assert tr.start_time == 0.0 and tr.end_time == pytest.approx(40.0) and np.all(np.diff(tr.times) > 0)


def test_groups_of_a_leg_are_planned_independently(sdf):
    g1 = _leg(sdf, {"a": ([1, 1], [4, 1])}, total_time=15.0)
    g2 = _leg(sdf, {"b": ([1, 1.1], [4, 1.1])}, total_time=15.0)  # would overlap a: no separation across groups
    res = plan_sequence([(g1, g2)])
    assert res.succeeded and len(res.legs[0].results) == 2
    assert set(res.trajectories) == {"a", "b"}
    with pytest.raises(InvalidProblemError, match="different horizons"):
        plan_sequence([(g1, dataclasses.replace(g2, params=_prm(total_time=20.0)))])


def test_concatenate_and_shift():
    t1 = Trajectory(agent_id="a", times=[0.0, 1.0, 2.0], states=np.zeros((3, 4)))
    t2 = shift_trajectory(Trajectory(agent_id="a", times=[0.0, 0.5, 1.5], states=np.ones((3, 4))), 2.0)
    assert t2.times.tolist() == [2.0, 2.5, 3.5]
    c = concatenate([t1, t2], role="L1")
    assert c.times.tolist() == [0.0, 1.0, 2.0, 2.5, 3.5] and c.role == "L1"
    assert c.states[2].tolist() == [0.0] * 4  # the earlier leg's end state is kept at the junction
    with pytest.raises(InvalidProblemError, match="must meet"):
        concatenate([t1, shift_trajectory(t2, 0.5)])
    with pytest.raises(InvalidProblemError):
        concatenate([])
