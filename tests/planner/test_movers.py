"""Space-time obstacles (PlanProblem.movers, IncrementalPlanner.replan(movers=)): a disc predicted to walk across
a leader's straight route is avoided at the time it is there, by the batch planner and by an iSAM2 replan."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from maps import World
from maps.moving import PredictedDisc, predicted_distance
from planner import PlannerParams, plan
from planner.errors import InvalidProblemError
from planner.replan import IncrementalPlanner
from planner.trajectory import Trajectory

from gpmp2_worlds import two_leaders


@pytest.fixture(scope="module")
def crossing():
    """The open two-leader plan and a 0.25 m disc walking +y at 0.25 m/s through L1's route (y = 3.5, x = 5) when
    L1 gets there (t ≈ T/2)."""
    sdf = World(bounds=(0, 0, 10, 6)).sdf(0.05)
    prob = two_leaders(sdf, PlannerParams(time_scaling=False))
    r = plan(prob)
    assert r.succeeded
    T = r.total_time_s
    t0 = 0.3 * T
    disc = PredictedDisc(centre=[5.0, 3.5 - 0.25 * (0.5 * T - t0)], velocity=[0.0, 0.25], radius=0.25, t0=t0,
                         t_end=0.8 * T)
    return prob, r, disc


def _mover_clearance(trajs, disc, radius):
    """[m] smallest body clearance from the disc, sampled every ~25 ms, where and when the disc is."""
    out = {}
    for a, tr in trajs.items():
        ts = np.linspace(tr.times[0], tr.times[-1], 2000)
        d, _ = predicted_distance(np.asarray(tr.sample(ts)[0])[:, :2], ts, [disc])
        out[a] = float(d.min()) - radius
    return out


def test_batch_plan_avoids_a_predicted_mover(crossing):
    """Without the mover L1 runs through it (clearance < 0); with it both leaders keep clear of the disc at every
    time (the hinge's equilibrium with the GP prior: > 2 cm, well inside ε), and the plan is not re-timed."""
    prob, r, disc = crossing
    R = float(prob.agents[0].radius)
    assert _mover_clearance(r.trajectories, disc, R)["L1"] < 0
    rm = plan(dataclasses.replace(prob, movers=(disc,)))
    assert rm.succeeded, rm.message
    assert min(_mover_clearance(rm.trajectories, disc, R).values()) > 0.02
    assert rm.total_time_s == pytest.approx(r.total_time_s)
    # the dense check counts the mover (the map is open: its clearance is the mover's); 1 cm: its sampling
    # against the 2000 samples here
    assert rm.min_clearance_m == pytest.approx(min(_mover_clearance(rm.trajectories, disc, R).values()), abs=0.01)


def test_a_mover_no_replan_gets_round_is_no_success(crossing):
    """A disc wider than the world coming head-on at 3 m/s, met within MOVER_CHECK_S of the switch (and over them
    for 4 s): neither iSAM2 nor the fallbacks get round it, and the replan says so (IN_COLLISION, not SUCCEEDED
    with trajectories through the prediction)."""
    from planner.replan import MOVER_CHECK_S

    prob, r, _ = crossing
    T = r.total_time_s
    ts = 0.3 * T
    x = float(r.trajectories["L1"].sample(ts)[0][0])
    wall = PredictedDisc(centre=[x + 8.0, 3.0], velocity=[-3.0, 0.0], radius=6.0, t0=ts, t_end=1.5 * T)
    assert (8.0 - 6.0) / 3.0 < MOVER_CHECK_S                                     # met inside the window
    out = IncrementalPlanner(prob, r).replan(prob.sdf, t_switch=ts, movers=(wall,))
    assert not out.succeeded and out.status.value == "IN_COLLISION", (out.mode, out.message)


def test_a_replan_is_not_refused_on_a_prediction_beyond_the_check_window(crossing):
    """A disc predicted to stand on the leaders' goals past the plan's end (more than MOVER_CHECK_S after the
    switch): plan() held to the whole prediction reports the goals inside it (clearance below the margin, not
    SUCCEEDED), the replan — held to the margin over the window, the far prediction left to a later replan —
    succeeds and keeps the near term clear of it.  Before, the replan failed too: no new generation at all while a
    person crossed the team's path in tvf demo."""
    from planner.replan import MOVER_CHECK_S

    prob, r, _ = crossing
    T = r.total_time_s
    ts = 0.3 * T
    goal = PredictedDisc(centre=[9.0, 3.0], velocity=[0.0, 0.0], radius=1.0, t0=ts, t_end=1.5 * T)
    assert 0.7 * T > MOVER_CHECK_S + 5.0                                          # the goals are far beyond the window
    full = plan(dataclasses.replace(prob, movers=(goal.shifted(ts),),
                                    params=dataclasses.replace(prob.params, time_scaling=False)))
    assert not full.succeeded, full.message
    out = IncrementalPlanner(prob, r).replan(prob.sdf, t_switch=ts, movers=(goal,))
    assert out.succeeded, (out.mode, out.message)
    R = float(prob.agents[0].radius)
    near = {a: Trajectory(agent_id=a, times=tr.times[tr.times <= out.t_switch + MOVER_CHECK_S + 1e-9],
                          states=tr.states[tr.times <= out.t_switch + MOVER_CHECK_S + 1e-9])
            for a, tr in out.trajectories.items()}
    assert min(_mover_clearance(near, goal, R).values()) > 0.0


def test_incremental_replan_avoids_a_predicted_mover(crossing):
    """iSAM2 from 0.3 T with the prediction: only the intervals near the disc's path in space-time are
    relinearised, the switch is seamless (support state shared: 1e-9) and the leaders clear the disc."""
    prob, r, disc = crossing
    R = float(prob.agents[0].radius)
    ip = IncrementalPlanner(prob, r)
    out = ip.replan(prob.sdf, t_switch=0.3 * r.total_time_s, movers=(disc,))
    assert out.mode == "incremental" and out.succeeded, out.message
    assert out.switch_error_m <= 1e-9 and out.switch_error_m_s <= 1e-9
    assert min(_mover_clearance(out.trajectories, disc, R).values()) > 0.02
    n_after = 2 * (len(r.trajectories["L1"].times) - 1 - out.k_switch)
    assert 0 < out.factors_replaced < n_after / 2
    assert ip.movers == (disc,)
    # movers=() clears them: the next replan lets the path relax back towards the straight line
    back = ip.replan(prob.sdf, t_switch=0.35 * r.total_time_s, movers=())
    assert back.succeeded and ip.movers == ()
    assert _mover_clearance(back.trajectories, disc, R)["L1"] < min(_mover_clearance(out.trajectories, disc,
                                                                                     R).values())


def test_mover_clock_follows_the_graph(crossing):
    """A graph whose plan starts later (t_offset) sees the disc on the plan's clock: the same replan, moved by
    10 s together with the prediction, gives the same trajectories moved by 10 s (1e-9)."""
    prob, r, disc = crossing
    a = IncrementalPlanner(prob, r).replan(prob.sdf, t_switch=0.3 * r.total_time_s, movers=(disc,))
    b = IncrementalPlanner(prob, r, t_offset=10.0).replan(prob.sdf, t_switch=0.3 * r.total_time_s + 10.0,
                                                          movers=(disc.shifted(-10.0),))
    for ag in ("L1", "L2"):
        np.testing.assert_allclose(b.trajectories[ag].times, a.trajectories[ag].times + 10.0, atol=1e-9)
        np.testing.assert_allclose(b.trajectories[ag].states, a.trajectories[ag].states, atol=1e-9)


def test_movers_are_checked(crossing):
    prob, r, disc = crossing
    with pytest.raises(InvalidProblemError, match="PredictedDisc"):
        dataclasses.replace(prob, movers=((5.0, 3.0),))
    with pytest.raises(InvalidProblemError, match="more than"):
        dataclasses.replace(prob, movers=(disc,) * 65)
    with pytest.raises(InvalidProblemError, match="batched"):
        plan(dataclasses.replace(prob, movers=(disc,), params=dataclasses.replace(prob.params, factor_mode="interval")))
    with pytest.raises(InvalidProblemError, match="PredictedDisc"):
        IncrementalPlanner(prob, r).replan(prob.sdf, t_switch=1.0, movers=["not a disc"])


def test_a_mover_beside_the_switch_state_does_not_fail_every_replan(crossing):
    """A person 0.1 m beside L1 at the switch (inside the prediction's margin already: the APF's business), walking
    away at 1 m/s: the replan succeeds (the dense check holds a trajectory that starts inside a prediction to not
    getting deeper, not to the margin it cannot have), instead of failing after every fallback."""
    prob, r, _ = crossing
    ip = IncrementalPlanner(prob, r)
    ts = ip.switch_time(0.3 * r.total_time_s)
    p = np.asarray(r.trajectories["L1"].sample(ts)[0])[:2]
    near = PredictedDisc(centre=p + [0.0, 0.1], velocity=[0.0, 1.0], radius=0.15, t0=ts, t_end=ts + 8.0)
    out = ip.replan(prob.sdf, t_switch=ts, movers=(near,))
    assert out.succeeded and out.mode == "incremental", out.message
