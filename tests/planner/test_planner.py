"""GPMP2 planning: optimum properties, formation factor, bundled scenarios, statuses, bad input."""
import dataclasses
import threading

import gtsam
import numpy as np
import pytest

from maps import Circle, Rectangle, World
from planner import (FormationEdge, GoalInCollisionError, GoalOutsideMapError, InvalidHorizonError,
                     InvalidParameterError, InvalidProblemError, NonFiniteInputError, PlanAgent, PlannerError,
                     PlannerParams, PlanProblem, PlanStatus, StartInCollisionError, StartOutsideMapError,
                     compare_formation, formation_metrics, gp, plan)
from planner.factors import gp_prior_linear_factor, state_prior_linear_factor
from planner.graph import gp_mean_line
from tests.planner.gpmp2_worlds import blob_world, gap_world, open_world, scenario_leaders_problem, two_leaders
from tests.tolerances import GPMP2_EPS_BAND, GPMP2_OPTIMUM


@pytest.fixture(scope="module")
def open_sdf():
    return open_world().sdf(0.1)


@pytest.fixture(scope="module")
def gap_sdf():
    return gap_world().sdf(0.05)


def test_two_position_priors_and_a_gp_prior_recover_the_velocity():
    dt = 2.0
    g = gtsam.NonlinearFactorGraph()
    g.add(state_prior_linear_factor(0, [1.0, 2.0], None, 1e-3, None, 2))
    g.add(state_prior_linear_factor(1, [2.0, 1.0], None, 1e-3, None, 2))
    g.add(gp_prior_linear_factor(0, 1, dt, 1.0, 2))
    v = gtsam.Values()
    v.insert(0, np.zeros(4))
    v.insert(1, np.zeros(4))
    r = gtsam.LevenbergMarquardtOptimizer(g, v).optimize()
    np.testing.assert_allclose(r.atVector(0)[2:], [0.5, -0.5], atol=GPMP2_OPTIMUM)
    np.testing.assert_allclose(r.atVector(1)[2:], [0.5, -0.5], atol=GPMP2_OPTIMUM)


def test_no_obstacles_free_end_velocities_gives_constant_velocity_line(open_sdf):
    ag = (PlanAgent(id="a", start=[1.0, 1.0], goal=[8.0, 5.0]),)
    prm = PlannerParams(n_support=20, total_time=40.0, sigma_start_velocity=None, sigma_goal_velocity=None,
                        initialisation="constant_velocity", epsilon=0.2)
    # a world with no obstacles at all; start from a bent initial guess so the optimiser must work
    bent = gp_mean_line([1.0, 1.0], [0.0, 0.5], [8.0, 5.0], [0.5, 0.0], 20, 40.0)
    r = plan(PlanProblem(sdf=open_sdf, agents=ag, params=prm, initial={"a": bent}))
    assert r.status is PlanStatus.SUCCEEDED
    X = r.trajectories["a"].states
    s = np.linspace(0, 1, 20)[:, None]
    np.testing.assert_allclose(X[:, :2], [1.0, 1.0] + s * [7.0, 4.0], atol=GPMP2_OPTIMUM * 10)
    np.testing.assert_allclose(X[:, 2:], np.broadcast_to([7.0 / 40, 4.0 / 40], (20, 2)), atol=GPMP2_OPTIMUM * 10)


def test_no_obstacles_rest_to_rest_is_the_straight_segment(open_sdf):
    ag = (PlanAgent(id="a", start=[1.0, 1.0], goal=[8.0, 5.0]),)
    r = plan(PlanProblem(sdf=open_sdf, agents=ag, params=PlannerParams(n_support=20, total_time=40.0)))
    assert r.status is PlanStatus.SUCCEEDED
    P = r.trajectories["a"].positions
    d = np.array([7.0, 4.0]) / np.hypot(7, 4)
    lateral = (P - [1.0, 1.0]) @ np.array([-d[1], d[0]])
    np.testing.assert_allclose(lateral, 0, atol=GPMP2_OPTIMUM)
    np.testing.assert_allclose(r.trajectories["a"].velocities[[0, -1]], 0, atol=GPMP2_OPTIMUM * 10)
    np.testing.assert_allclose(r.trajectories["a"].states, gp_mean_line([1, 1], [0, 0], [8, 5], [0, 0], 20, 40.0),
                               atol=GPMP2_OPTIMUM * 10)


def test_avoids_obstacle_with_clearance():
    sdf = blob_world().sdf(0.05)
    ag = (PlanAgent(id="a", start=[1.0, 3.0], goal=[9.0, 3.0], radius=0.15),)
    r = plan(PlanProblem(sdf=sdf, agents=ag, params=PlannerParams(n_support=30, total_time=50.0)))
    assert r.status is PlanStatus.SUCCEEDED
    assert r.min_clearance_m >= 0.2 - GPMP2_EPS_BAND
    assert r.iterations > 0 and r.final_error < r.initial_error
    assert len(r.errors) == r.iterations


def test_formation_factor_lowers_displacement_rms(gap_sdf):
    pr = two_leaders(gap_sdf, n_support=30, total_time=45.0)
    cmp = compare_formation(pr)
    assert cmp.with_formation.succeeded and cmp.without_formation.succeeded
    assert cmp.metrics_with.rms_displacement_error_m < 0.8 * cmp.metrics_without.rms_displacement_error_m
    assert cmp.metrics_with.min_leader_spacing_m > 0.21  # two bodies of 0.105 m never touch
    assert len(cmp.table()) == 2


@pytest.mark.parametrize("name", ["ch5_gp_case1", "ch5_gp_case2", "ch5_gp_case3"])
def test_bundled_gp_scenarios_succeed_with_clearance(name):
    pr = scenario_leaders_problem(name)
    r = plan(pr)
    assert r.status is PlanStatus.SUCCEEDED, r.message
    assert r.min_clearance_m >= pr.params.epsilon - GPMP2_EPS_BAND
    assert r.min_separation_m >= 0
    for a in pr.agents:  # endpoints held by the tight priors
        tr = r.trajectories[a.id]
        np.testing.assert_allclose(tr.positions[0], a.start, atol=1e-2)
        np.testing.assert_allclose(tr.positions[-1], a.goal, atol=1e-2)
    if name == "ch5_gp_case3":
        # The thesis' GPMP2 (straight-line initialisation) goes around the block with one leader on each
        # side (Fig 5.18); the default route initialisation takes both leaders round one side (its own test).
        r = plan(dataclasses.replace(pr, params=dataclasses.replace(pr.params, initialisation="gp_mean")))
        assert r.status is PlanStatus.SUCCEEDED, r.message
        t = r.trajectories["r1"].times
        p1 = r.trajectories["r1"].sample(t)[0]
        p2 = r.trajectories["r2"].sample(t)[0]
        k = np.argmin(np.abs(p1[:, 0] - 6.5))
        j = np.argmin(np.abs(p2[:, 0] - 6.5))
        assert p1[k, 1] > 3.75 and p2[j, 1] < 2.95


def test_speed_limit_at_support_states():
    """Rest-to-rest over the scenario's 45 s peaks above v_max = 0.22 m/s; the soft limit pulls it back."""
    free = plan(scenario_leaders_problem("ch5_gp_case1"))
    lim = plan(scenario_leaders_problem("ch5_gp_case1", v_max=True))
    speed = lambda r: max(np.linalg.norm(t.velocities, axis=1).max() for t in r.trajectories.values())
    assert speed(free) > 0.25
    assert lim.succeeded and speed(lim) <= 0.22 + 0.005  # soft hinge, σ_v = 5 mm/s


def test_many_agents_swapping_sides_keep_separation(open_sdf):
    ags = tuple(PlanAgent(id=f"a{i}", start=[2.0, 1.0 + i], goal=[8.0, 4.0 - i]) for i in range(4))
    r = plan(PlanProblem(sdf=open_sdf, agents=ags, params=PlannerParams(n_support=25, total_time=40.0)))
    assert r.status is PlanStatus.SUCCEEDED, r.message
    assert r.min_separation_m >= 0


def test_three_dimensional_agent():
    sdf = blob_world().sdf(0.05)
    ag = (PlanAgent(id="q", start=[1.0, 3.0, 0.5], goal=[9.0, 3.0, 1.5], radius=0.1),)
    r = plan(PlanProblem(sdf=sdf, agents=ag, params=PlannerParams(n_support=30, total_time=50.0)))
    assert r.status is PlanStatus.SUCCEEDED
    tr = r.trajectories["q"]
    assert tr.dim == 3 and r.min_clearance_m >= 0.2 - GPMP2_EPS_BAND
    np.testing.assert_allclose(tr.positions[-1], [9.0, 3.0, 1.5], atol=1e-2)
    assert np.all(np.diff(tr.positions[:, 2]) >= -1e-6)  # z simply climbs (no obstacle acts on it)


@pytest.mark.parametrize("optimizer", ["gauss_newton", "dogleg"])
def test_other_optimizers(optimizer):
    sdf = blob_world().sdf(0.05)
    ag = (PlanAgent(id="a", start=[1.0, 3.0], goal=[9.0, 3.0]),)
    # from the straight line (undamped Gauss–Newton may reject its first step from a route that already
    # sits in the hinge band; the route initialisation is tested with the default LM)
    r = plan(PlanProblem(sdf=sdf, agents=ag, params=PlannerParams(n_support=25, total_time=50.0, optimizer=optimizer,
                                                                 initialisation="gp_mean")))
    assert r.status in (PlanStatus.SUCCEEDED, PlanStatus.NOT_CONVERGED)
    assert r.final_error < r.initial_error
    assert r.min_clearance_m > 0


def test_factor_modes_agree(gap_sdf):
    res = {m: plan(two_leaders(gap_sdf, n_support=10, check_inter=2, total_time=45.0, factor_mode=m))
           for m in ("batched", "interval", "naive")}
    for m in ("interval", "naive"):
        assert res[m].iterations == res["batched"].iterations
        for k in ("L1", "L2"):
            np.testing.assert_allclose(res[m].trajectories[k].states, res["batched"].trajectories["L1" if k == "L1" else "L2"].states,
                                       atol=1e-8)


# ------------------------------------------------------------------ statuses, callbacks
def test_progress_and_cancel(gap_sdf):
    seen = []
    pr = two_leaders(gap_sdf, n_support=20, total_time=45.0)
    r = plan(pr, progress=lambda p: seen.append(p))
    assert [p.iteration for p in seen] == list(range(1, r.iterations + 1))
    assert all(p.error >= 0 and p.elapsed_s >= 0 for p in seen)
    ev = threading.Event()
    ev.set()
    r = plan(pr, cancel=ev)
    assert r.status is PlanStatus.CANCELLED and r.iterations == 0
    assert set(r.trajectories) == {"L1", "L2"}  # a failed result still carries trajectories
    n = []
    r = plan(pr, cancel=lambda: len(n) >= 2, progress=lambda p: n.append(p))
    assert r.status is PlanStatus.CANCELLED and r.iterations == 2


def test_time_budget_and_iteration_limit(gap_sdf):
    r = plan(two_leaders(gap_sdf, n_support=20, total_time=45.0, time_budget_s=1e-9))
    assert r.status is PlanStatus.TIMED_OUT
    r = plan(two_leaders(gap_sdf, n_support=20, total_time=45.0, max_iterations=1))
    assert r.status in (PlanStatus.NOT_CONVERGED, PlanStatus.IN_COLLISION) and r.iterations == 1


def test_unavoidable_wall_is_reported_in_collision():
    """Straight-line-only GPMP2 (initialisation gp_mean) cannot cross the wall: an optimiser failure."""
    w = World(bounds=(0, 0, 10, 6), primitives=(Rectangle(center=[5.0, 3.0], size=[0.3, 6.0]),))
    ag = (PlanAgent(id="a", start=[1.0, 3.0], goal=[9.0, 3.0]),)
    r = plan(PlanProblem(sdf=w.sdf(0.05), agents=ag, params=PlannerParams(n_support=20, total_time=40.0,
                                                                          initialisation="gp_mean")))
    assert r.status is PlanStatus.IN_COLLISION
    assert r.min_clearance_m < 0 and "clearance" in r.message


def test_unavoidable_wall_is_no_path_with_route_search():
    """The default planner proves there is no route and says where the free space is cut."""
    w = World(bounds=(0, 0, 10, 6), primitives=(Rectangle(center=[5.0, 3.0], size=[0.3, 6.0]),))
    ag = (PlanAgent(id="a", start=[1.0, 3.0], goal=[9.0, 3.0]),)
    r = plan(PlanProblem(sdf=w.sdf(0.05), agents=ag, params=PlannerParams(n_support=20, total_time=40.0)))
    assert r.status is PlanStatus.NO_PATH
    assert "'a'" in r.message and "cut near" in r.message and "unreachable" in r.message
    # the cut lies on the wall (x = 5 ± its half thickness + the body)
    x = float(r.message.split("cut near (")[1].split(",")[0])
    assert abs(x - 5.0) <= 0.15 + 0.105 + 0.05
    assert r.trajectories["a"].positions.shape[0] == 20  # a failed result still carries trajectories


# ------------------------------------------------------------------ bad input
def test_bad_inputs_raise_specific_errors(open_sdf):
    sdf = blob_world().sdf(0.1)
    ok = dict(id="a", start=[1.0, 1.0], goal=[8.0, 5.0])
    cases = [
        (StartInCollisionError, dict(ok, start=[5.0, 3.1])),
        (GoalInCollisionError, dict(ok, goal=[5.0, 3.1])),
        (GoalOutsideMapError, dict(ok, goal=[12.0, 3.0])),
        (StartOutsideMapError, dict(ok, start=[-1.0, 3.0])),
    ]
    for err, kw in cases:
        with pytest.raises(err) as ei:
            plan(PlanProblem(sdf=sdf, agents=(PlanAgent(**kw),)))
        assert isinstance(ei.value, ValueError) and isinstance(ei.value, PlannerError)
        assert "agent 'a'" in str(ei.value)
    with pytest.raises(NonFiniteInputError):
        PlanAgent(id="a", start=[np.nan, 1.0], goal=[2.0, 2.0])
    with pytest.raises(NonFiniteInputError):
        PlanAgent(id="a", start=[1.0, 1.0], goal=[2.0, np.inf])
    with pytest.raises(InvalidProblemError):
        PlanAgent(id="a", start=[1.0, 1.0, 1.0, 1.0], goal=[2.0, 2.0, 2.0, 2.0])
    with pytest.raises(InvalidProblemError):
        PlanAgent(id="a", start=[1.0, 1.0], goal=[2.0, 2.0, 0.0])
    a, b = PlanAgent(**ok), PlanAgent(id="b", start=[1.0, 2.0], goal=[8.0, 4.0])
    with pytest.raises(InvalidProblemError):
        PlanProblem(sdf=open_sdf, agents=())
    with pytest.raises(InvalidProblemError):
        PlanProblem(sdf=open_sdf, agents=(a, a))
    with pytest.raises(InvalidProblemError):
        PlanProblem(sdf=open_sdf, agents=(a, b), formation={("a", "zz"): [0.0, 1.0]})
    with pytest.raises(InvalidProblemError):
        PlanProblem(sdf=open_sdf, agents=(a, PlanAgent(id="q", start=[1, 1, 1], goal=[2, 2, 2])))
    with pytest.raises(InvalidProblemError):
        FormationEdge(a="a", b="a", delta=[0.0, 1.0])
    with pytest.raises(InvalidProblemError):
        PlanProblem(sdf=np.zeros((3, 3)), agents=(a,))
    with pytest.raises(InvalidProblemError):
        PlanProblem(sdf=open_sdf, agents=(a,), initial={"a": np.zeros((3, 4))})


@pytest.mark.parametrize("kw, err", [
    (dict(total_time=0.0), InvalidHorizonError),
    (dict(total_time=-5.0), InvalidHorizonError),
    (dict(total_time=float("nan")), InvalidHorizonError),
    (dict(n_support=1), InvalidHorizonError),
    (dict(qc=0.0), InvalidParameterError),
    (dict(sigma_obs=-1.0), InvalidParameterError),
    (dict(qc=float("nan")), NonFiniteInputError),
    (dict(check_inter=-1), InvalidParameterError),
    (dict(n_support=10.5), InvalidParameterError),
    (dict(optimizer="adam"), InvalidParameterError),
    (dict(factor_mode="fast"), InvalidParameterError),
    (dict(initialisation="random"), InvalidParameterError),
    (dict(use_formation="yes"), InvalidParameterError),
    (dict(time_budget_s=0.0), InvalidParameterError),
])
def test_bad_parameters(kw, err):
    with pytest.raises(err):
        PlannerParams(**kw)
    assert issubclass(err, ValueError)


def test_params_from_dict():
    p = PlannerParams.from_dict({"n_support": 30.0, "check_inter": 4.0, "total_time": 45.0})
    assert p.n_support == 30 and isinstance(p.n_support, int)
    with pytest.raises(InvalidParameterError, match="unknown planner parameter"):
        PlannerParams.from_dict({"n_supports": 30})


def test_dense_check_of_a_team_on_one_clock_is_each_agents_own():
    """dense_check samples a team whose trajectories share uniform support times in one pass and looks the field
    up once for all: the clearances, the separation and the times equal those of each agent sampled and checked
    on its own (_clearance per agent, the per-trajectory samples), bit for bit.  Agents with one disc and with
    two spheres; a second run on non-uniform times takes the per-trajectory path and must agree with it too."""
    from planner.planner import _clearance, _dense_per, dense_check, dense_samples
    from planner.trajectory import Trajectory

    sdf = World(bounds=(0, 0, 8, 4), primitives=(Circle(center=(4.0, 2.0), radius=0.6),)).sdf(0.05)
    ags = (PlanAgent(id="a", start=[1.0, 1.0], goal=[7.0, 1.2]),
           PlanAgent(id="b", start=[1.0, 3.0], goal=[7.0, 2.6], spheres=([[0.1, 0.0], [-0.1, 0.0]], [0.12, 0.1])))
    prob = PlanProblem(sdf=sdf, agents=ags, params=PlannerParams(n_support=12))
    rng = np.random.default_rng(3)
    for times in (np.linspace(0.0, 11.0, 12), np.cumsum(np.r_[0.0, rng.uniform(0.6, 1.4, 11)])):
        trajs = {}
        for ag, y0, y1 in ((ags[0], 1.0, 1.9), (ags[1], 3.0, 2.1)):
            x = np.linspace(1.0, 7.0, 12)
            y = np.linspace(y0, y1, 12) + 0.05 * np.sin(x)
            V = np.gradient(np.column_stack([x, y]), times, axis=0)
            trajs[ag.id] = Trajectory(agent_id=ag.id, times=times, states=np.column_stack([x, y, V]))
        clear, sep, t = dense_check(prob, trajs, 0.03)
        trs = list(trajs.values())
        seg = max(float(np.max(np.linalg.norm(np.diff(tr.positions, axis=0), axis=1))) for tr in trs)
        vmax = max(float(np.max(np.linalg.norm(tr.velocities, axis=1))) for tr in trs)
        per = _dense_per(seg, vmax, float(np.max(np.diff(times))), 0.03)
        own = {a: tr.dense_positions(per) for a, tr in trajs.items()}
        assert {a: s[1].tobytes() for a, s in dense_samples(prob, trajs, 0.03).items()} == \
            {a: s[1].tobytes() for a, s in own.items()}
        for ag in ags:
            assert clear[ag.id] == float(_clearance(sdf, ag, own[ag.id][1]).min())
        d = np.linalg.norm(own["a"][1] - own["b"][1], axis=1) - (ags[0].radius + ags[1].radius)
        assert sep == float(d.min())
        np.testing.assert_array_equal(t, own["b"][0])
