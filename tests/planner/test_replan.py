"""Incremental replanning with iSAM2 (planner.replan): a box dropped on the route, a closed gap, bad input."""
from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from maps import Rectangle, World
from planner import PlannerParams, PlanStatus, plan
from planner.errors import InvalidProblemError
from planner.graph import build_graph
from planner.replan import IncrementalPlanner
from planner.trajectory import Trajectory

from gpmp2_worlds import gap_world, two_leaders

BOX = Rectangle(center=[6.0, 3.7], size=[0.6, 0.6])
BOX_REGION = [[5.7, 3.4, 6.3, 4.0]]


@pytest.fixture(scope="module")
def open_plan():
    sdf0 = World(bounds=(0, 0, 10, 6)).sdf(0.05)
    prob = two_leaders(sdf0, PlannerParams())
    r = plan(prob)
    assert r.succeeded
    return prob, r


def _margin(ip, sdf):
    return ip.params.collision_margin + sdf.optimism_m


def test_graph_tags_name_every_factor():
    """BuiltGraph.tags has one (kind, i, k) per factor, in graph order, in every factor mode."""
    sdf = World(bounds=(0, 0, 10, 6)).sdf(0.1)
    for mode in ("interval", "batched"):
        prob = two_leaders(sdf, PlannerParams(factor_mode=mode, n_support=12))
        b = build_graph(prob, prob.params, total_time=20.0)
        assert len(b.tags) == b.graph.size()
        kinds = {t[0] for t in b.tags}
        assert {"prior", "gp", "formation", "separation"} <= kinds
        assert ("obstacle" in kinds) == (mode == "interval") and ("agent_group" in kinds) == (mode == "batched")
        assert b.tags.count(("prior", 0, 0)) == 1 and ("gp", 1, 10) in b.tags


def test_box_on_the_route_is_planned_around_incrementally(open_plan):
    """A 0.6 m box appears on L1's straight route: iSAM2 replaces only the obstacle factors near it, moves the start
    priors to the switch state, and the new trajectories clear the box by the planner's margin.  Before the
    switch nothing changes (exactly: the old support states are kept); at the switch both trajectories share
    the support state, so position and velocity match (the issue asks ≤ 1 cm, ≤ 1 cm/s; here ≤ 1e-9)."""
    prob, r = open_plan
    sdf1 = World(bounds=(0, 0, 10, 6), primitives=(BOX,)).sdf(0.05)
    ip = IncrementalPlanner(prob, r)
    T = r.total_time_s
    out = ip.replan(sdf1, t_switch=0.25 * T, regions=BOX_REGION)
    assert out.mode == "incremental" and out.status == PlanStatus.SUCCEEDED, out.message
    # the whole box, 0.2 m off the route: its field pushes the path sideways, so no local detour is seeded
    # (planner.replan.SEED_ALONG_COS; the slab test below is the other side of the rule)
    assert "local detour" not in out.message
    assert out.min_clearance_m >= _margin(ip, sdf1)
    assert out.switch_error_m <= 1e-9 and out.switch_error_m_s <= 1e-9
    k = out.k_switch
    assert out.t_switch >= 0.25 * T and out.t_switch == pytest.approx(r.trajectories["L1"].times[k])
    for a in ("L1", "L2"):
        np.testing.assert_array_equal(out.trajectories[a].states[:k + 1], r.trajectories[a].states[:k + 1])
    # only the intervals near the box: far fewer than the agents' intervals after the switch
    n_after = 2 * (len(r.trajectories["L1"].times) - 1 - k)
    assert 0 < out.factors_replaced < n_after / 3
    # L1 leaves the straight line near the box and rejoins it: its goal is unchanged
    P = out.trajectories["L1"].positions
    assert np.max(np.abs(P[:, 1] - 3.5)) > 0.1
    np.testing.assert_allclose(P[-1], r.trajectories["L1"].positions[-1], atol=0.02)  # σ_goal-level
    # the old plan collides with the box: the replan was needed
    old_clear = sdf1.distance(r.trajectories["L1"].positions).min()
    assert old_clear < 0


@pytest.mark.parametrize("fallback", ["rerouted", "batch"])
def test_closed_gap_is_replanned_through_the_other_gap(fallback, monkeypatch):
    """The team planned through the gap at y = 3 of a wall at x = 4; the gap closes and another opens at y = 1:
    the old homotopy class is blocked (the remaining plan crosses a large obstacle), so the replanner reroutes —
    the global route from the switch states seeds the reroute's own Gauss–Newton solve (``rerouted``) — or, when
    that is not possible (forced here), falls back to the batch planner; either way the trajectories pass the new
    gap, the switch stays continuous, and the graph then holds the new plan from the switch, once ``prepare``
    built it."""
    if fallback == "batch":
        monkeypatch.setattr(IncrementalPlanner, "_reroute", lambda self, *a, **k: None)
    w0 = gap_world(1.6)
    prob = two_leaders(w0.sdf(0.05), PlannerParams(), spacing=0.6)
    r = plan(prob)
    assert r.succeeded
    closed = World(bounds=(0, 0, 10, 6), primitives=(
        Rectangle(center=[4.0, 3.6], size=[0.4, 4.8]),      # y 1.2 .. 6 closed (was the gap at 2.2 .. 3.8)
        Rectangle(center=[4.0, 0.1], size=[0.4, 0.2])))     # a 1.0 m gap at y 0.2 .. 1.2
    sdf1 = closed.sdf(0.05)
    ip = IncrementalPlanner(prob, r)
    out = ip.replan(sdf1, t_switch=0.15 * r.total_time_s, max_updates=15)
    assert out.mode == fallback and out.status == PlanStatus.SUCCEEDED, out.message
    assert ("Gauss–Newton" in out.message) == (fallback == "rerouted")
    assert out.min_clearance_m >= _margin(ip, sdf1)
    for a in ("L1", "L2"):
        P = out.trajectories[a].positions
        i = int(np.argmin(np.abs(P[:, 0] - 4.0)))
        assert P[i, 1] < 1.3, (a, P[i])                      # through the new gap
    assert out.switch_error_m <= 1e-9 and out.switch_error_m_s <= 1e-9
    tail = ip.trajectories()
    start = out.t_switch
    assert tail["L1"].times[0] == pytest.approx(start)
    np.testing.assert_allclose(tail["L1"].sample(out.t_switch + 2.0)[0], out.trajectories["L1"].sample(out.t_switch + 2.0)[0],
                               atol=1e-9)  # the same cubic pieces: equal to rounding
    assert ip.prepare() and not ip.prepare()
    assert ip.t_offset == pytest.approx(start)
    again = ip.replan(sdf1, t_switch=out.t_switch + 3.0, max_updates=15)  # nothing new on the map: the new plan holds
    assert again.mode == "incremental" and again.succeeded, again.message


@pytest.mark.parametrize("seed", [True, False])
def test_a_slab_across_the_route_is_passed_by_a_local_detour_without_a_reroute(open_plan, seed, monkeypatch):
    """What a LiDAR sees of a box straight ahead is its front face: a 0.1 m slab across L1's route.  Started through
    it, the hinges push the states back along the path, not round it, and the incremental solution stays in
    collision (then the global reroute takes over: ``seed=False`` shows it).  With the local seed the colliding
    stretch starts on a detour found by a route search in a window round it: the replan stays incremental (the
    same graph), clears the slab by the planner's margin and matches the old plan at the switch (≤ 1e-9)."""
    prob, r = open_plan
    y = float(prob.agents[0].start[1])
    sdf1 = World(bounds=(0, 0, 10, 6), primitives=(Rectangle(center=[5.75, y], size=[0.1, 0.6]),)).sdf(0.05)
    ip = IncrementalPlanner(prob, r)
    if not seed:
        monkeypatch.setattr(ip, "_local_seed", lambda sdf, X, k_s: (X, 0, None))
    out = ip.replan(sdf1, t_switch=0.25 * r.total_time_s, regions=[[5.6, y - 0.4, 5.9, y + 0.4]], max_updates=15)
    assert out.status == PlanStatus.SUCCEEDED, out.message
    if not seed:
        assert out.mode == "rerouted" and "stayed in collision" in out.message
        return
    assert out.mode == "incremental" and "1 agent(s) started on a local detour" in out.message, out.message
    assert out.min_clearance_m >= _margin(ip, sdf1)
    assert out.switch_error_m <= 1e-9 and out.switch_error_m_s <= 1e-9
    k = out.k_switch
    for a, tr in out.trajectories.items():  # the past is untouched
        np.testing.assert_array_equal(tr.states[:k + 1], r.trajectories[a].states[:k + 1])


def test_bad_switch_states_and_non_uniform_plans_are_refused(open_plan):
    prob, r = open_plan
    ip = IncrementalPlanner(prob, r)
    with pytest.raises(InvalidProblemError, match="switch state of 'L1'"):
        ip.replan(prob.sdf, t_switch=5.0, states={"L1": [1.0, np.nan, 0.0, 0.0]})
    with pytest.raises(InvalidProblemError, match="switch state of 'L2'"):
        ip.replan(prob.sdf, t_switch=5.0, states={"L2": [1.0, 2.0]})
    tr = r.trajectories["L1"]
    bent = Trajectory(agent_id="L1", times=np.concatenate([tr.times[:-1], [tr.times[-1] + 3.0]]), states=tr.states)
    with pytest.raises(InvalidProblemError, match="uniform support times|same support times"):
        IncrementalPlanner(prob, dataclasses.replace(r, trajectories={**r.trajectories, "L1": bent}))


def test_nothing_to_replan_after_the_plan_ends(open_plan):
    prob, r = open_plan
    out = IncrementalPlanner(prob, r).replan(prob.sdf, t_switch=r.total_time_s + 1.0)
    assert out.mode == "none" and out.succeeded
    np.testing.assert_array_equal(out.trajectories["L2"].states, r.trajectories["L2"].states)


def test_crosses_only_small_tells_a_box_from_a_wall():
    """plan()'s small-obstacle rule on any path: a 0.6 m box (diagonal ≈ 0.85 m + radius margins) is small for
    the default local_obstacle_size 2 m, a 4.8 m wall is not, a free path is; size 0 makes any crossing large."""
    from planner.planner import crosses_only_small

    path = np.column_stack([np.linspace(1.0, 9.0, 400), np.full(400, 3.7)])
    box = World(bounds=(0, 0, 10, 6), primitives=(BOX,)).sdf(0.05)
    wall = World(bounds=(0, 0, 10, 6), primitives=(Rectangle(center=[4.0, 3.6], size=[0.4, 4.8]),)).sdf(0.05)
    free = World(bounds=(0, 0, 10, 6)).sdf(0.05)
    assert crosses_only_small(box, [(path, 0.2)], 2.0)
    assert not crosses_only_small(wall, [(path, 0.2)], 2.0)
    assert crosses_only_small(free, [(path, 0.2)], 0.0)
    assert not crosses_only_small(box, [(path, 0.2)], 0.0)


def _crosses_only_small_whole_lattice(sdf, paths, small):
    """Reference for the windowed labelling: every blocked region of the whole lattice labelled (the rule as
    written before session 9)."""
    import math

    from scipy import ndimage

    opt = float(getattr(sdf, "optimism_m", 0.0))
    for pts, radius in paths:
        r = float(radius) + opt
        hit = sdf.distance(pts) < r
        if not hit.any():
            continue
        if small <= 0:
            return False
        lab, _ = ndimage.label(sdf.values < r, structure=np.ones((3, 3), bool))
        boxes = ndimage.find_objects(lab)
        u = np.rint((pts[hit] - sdf.origin) / sdf.resolution).astype(int)
        u[:, 0] = np.clip(u[:, 0], 0, lab.shape[1] - 1)
        u[:, 1] = np.clip(u[:, 1], 0, lab.shape[0] - 1)
        for k in np.unique(lab[u[:, 1], u[:, 0]]):
            if k and math.hypot(boxes[k - 1][0].stop - boxes[k - 1][0].start,
                                boxes[k - 1][1].stop - boxes[k - 1][1].start) * sdf.resolution > small:
                return False
    return True


def test_crosses_only_small_labels_a_window_with_the_whole_lattices_answer():
    """The rule labels the blocked regions only in a window reaching ``small`` beyond the hit cells (5 ms → < 1 ms a
    replan on replan_two_goals' map); on 60 random worlds of boxes and bars (sizes round the threshold, some
    touching the border) and random straight paths it answers exactly as labelling the whole lattice, both ways."""
    from planner.planner import crosses_only_small

    rng = np.random.default_rng(11)
    answers = set()
    for _ in range(60):
        prims = tuple(Rectangle(center=rng.uniform([0, 0], [10, 6]), size=rng.uniform([0.1, 0.1], [2.5, 2.5]))
                      for _ in range(int(rng.integers(1, 7))))
        sdf = World(bounds=(0, 0, 10, 6), primitives=prims).sdf(0.1)
        a, b = rng.uniform([0, 0], [10, 6], size=(2, 2))
        path = a + np.linspace(0.0, 1.0, 300)[:, None] * (b - a)
        small = float(rng.uniform(0.5, 3.0))
        want = _crosses_only_small_whole_lattice(sdf, [(path, 0.2)], small)
        assert crosses_only_small(sdf, [(path, 0.2)], small) == want
        answers.add(want)
    assert answers == {True, False}


def test_the_graph_starts_anew_from_the_switch_after_an_incremental_replan(open_plan):
    """After an incremental replan from a switch past a quarter of the plan, prepare() builds the graph of the plan
    from the switch on: fewer variables (the past dropped), its trajectories the replanned plan from the switch
    (exactly: the same support states on the same clock), and a second replan from it (a second box further on)
    still matches the current plan at its switch (≤ 1e-9: they share the support state) and clears both boxes.
    A replan from the first quarter keeps the graph (nothing is queued)."""
    prob, r = open_plan
    T = r.total_time_s
    box2 = Rectangle(center=[7.5, 2.3], size=[0.5, 0.5])  # on L2's route (y = 2.5), past the first box
    sdf1 = World(bounds=(0, 0, 10, 6), primitives=(BOX,)).sdf(0.05)
    sdf2 = World(bounds=(0, 0, 10, 6), primitives=(BOX, box2)).sdf(0.05)
    early = IncrementalPlanner(prob, r)
    assert early.replan(sdf1, t_switch=0.1 * T, regions=BOX_REGION).succeeded and not early.prepare()
    ip = IncrementalPlanner(prob, r)
    n0 = ip.variables
    out = ip.replan(sdf1, t_switch=0.3 * T, regions=BOX_REGION)
    assert out.mode == "incremental" and out.succeeded, out.message
    k = out.k_switch
    assert ip.prepare()
    assert ip.variables == n0 - 2 * k  # 2 agents: k support states each dropped
    now = ip.trajectories()
    for a in ("L1", "L2"):
        assert now[a].times[0] == pytest.approx(out.t_switch, abs=1e-12)
        np.testing.assert_allclose(now[a].times, out.trajectories[a].times[k:], atol=1e-9)
        np.testing.assert_array_equal(now[a].states, out.trajectories[a].states[k:])
    out2 = ip.replan(sdf2, t_switch=0.6 * T, regions=[[7.25, 2.05, 7.75, 2.55]])
    assert out2.succeeded, out2.message
    assert out2.switch_error_m <= 1e-9 and out2.switch_error_m_s <= 1e-9
    assert out2.min_clearance_m >= _margin(ip, sdf2)
    assert sdf2.distance(now["L2"].positions).min() < 0  # the plan before the second replan hit box 2


def test_the_past_priors_and_hinge_factors_go_in_prepare_and_the_graph_stays_consistent(open_plan):
    """A replan's switch priors supersede the priors on the past, and its updates leave the past's hinge factors
    alone: both stay in iSAM2 until prepare() (removed during the replan, they made iSAM2 re-eliminate from the
    first support on).  Before prepare(): the start priors and the past's factors are still in the graph, the
    bookkeeping names every factor iSAM2 holds; after it: gone from both.  A replan asked for an earlier switch
    than the last removes the later switch priors at once (they would pin the future).  The result is that of
    the same replan with the start priors removed before it, to 1e-6 (measured 3.3e-7): the past priors pull
    only on states the updates do not move, and on the future through the 1e-4 m switch prior."""
    prob, r = open_plan
    T = r.total_time_s
    sdf1 = World(bounds=(0, 0, 10, 6), primitives=(BOX,)).sdf(0.05)

    def held(ip):  # iSAM2's factor slots in use, and those the planner's bookkeeping names
        fg = ip.isam.getFactorsUnsafe()
        used = {i for i in range(fg.size()) if fg.exists(i)}
        named = {i for v in ip.index.values() for i in v} | {int(i) for i in ip.terms.o_idx[ip.terms.o_idx >= 0]}
        named |= {int(i) for i in ip.terms.v_idx[ip.terms.v_idx >= 0]} | {it[2] for it in ip._sep if it[2] >= 0}
        return used, named

    ip = IncrementalPlanner(prob, r, reanchor_fraction=2.0)  # no re-anchoring: the same graph throughout
    assert ip.terms.o_idx[:, :5].max() < 0  # nothing near a hinge on the open map yet
    out = ip.replan(sdf1, t_switch=0.2 * T, regions=BOX_REGION)
    assert out.mode == "incremental" and out.succeeded, out.message
    k1 = out.k_switch
    assert ("prior", 0, 0) in ip.index and ("switch", 0, k1) in ip.index
    used, named = held(ip)
    assert used == named
    assert not ip.prepare()
    assert ("prior", 0, 0) not in ip.index and ("prior", 0, 0) not in ip._prior_cost
    assert (ip.terms.o_idx[:, :k1] < 0).all()
    used, named = held(ip)
    assert used == named
    # a second replan later on: the first switch's priors are superseded, kept until prepare()
    box2 = Rectangle(center=[8.0, 2.3], size=[0.5, 0.5])  # on L2's route, past the first box
    sdf2 = World(bounds=(0, 0, 10, 6), primitives=(BOX, box2)).sdf(0.05)
    out2 = ip.replan(sdf2, t_switch=0.7 * T, regions=[[7.75, 2.05, 8.25, 2.55]])
    assert out2.succeeded, out2.message
    k2 = out2.k_switch
    had = int((ip.terms.o_idx[:, :k2] >= 0).sum())
    assert ("switch", 0, k1) in ip.index and ("switch", 0, k2) in ip.index and had > 0  # the box's past hinges
    ip.prepare()
    assert ("switch", 0, k1) not in ip.index and (ip.terms.o_idx[:, :k2] < 0).all()
    # an earlier switch than the last: the later switch priors go at once (one prior per agent on the future)
    out3 = ip.replan(sdf2, t_switch=0.5 * T, regions=None)
    assert out3.succeeded and out3.k_switch < k2, out3.message
    assert ("switch", 0, k2) not in ip.index and ("switch", 0, out3.k_switch) in ip.index
    used, named = held(ip)
    assert used == named
    # a replan that fails from a tracker's state off the plan leaves its switch prior on a state the plan does not
    # have: the next replan removes it at once (kept, it would pull on the past)
    ip2 = IncrementalPlanner(prob, r, reanchor_fraction=2.0)
    tr = ip2.trajectories()
    k = int(np.searchsorted(tr["L1"].times, 0.2 * T - 1e-9))
    wall = World(bounds=(0, 0, 10, 6), primitives=(Rectangle(center=[5.0, 3.0], size=[0.4, 4.0]),)).sdf(0.05)
    off = {"L1": tr["L1"].states[k] + np.array([0.0, 0.3, 0.0, 0.0])}
    failed = ip2.replan(wall, t_switch=0.2 * T, states=off, fallback=False)
    assert not failed.succeeded and ("switch", 0, failed.k_switch) in ip2.index
    again = ip2.replan(sdf1, t_switch=0.3 * T, regions=BOX_REGION)
    assert again.succeeded and again.k_switch > failed.k_switch, again.message
    assert ("switch", 0, failed.k_switch) not in ip2.index and ("switch", 0, failed.k_switch) not in ip2._superseded
    assert ("switch", 1, failed.k_switch) in ip2._superseded  # L2's switch state was the plan's: deferred
    used, named = held(ip2)
    assert used == named
    # the same replan with the start priors removed before it (as they were with the first update) gives the
    # same plan
    a = IncrementalPlanner(prob, r, reanchor_fraction=2.0)
    b = IncrementalPlanner(prob, r, reanchor_fraction=2.0)
    gone = []
    for i in range(2):
        gone += b.index.pop(("prior", i, 0))
        b._fixed.pop(("prior", i, 0))
        b._prior_cost.pop(("prior", i, 0))
        b.priors[i] = ("removed", i, 10 ** 9)  # nothing left to supersede
    b._prior_stack = None
    b.isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), gone)
    ra = a.replan(sdf1, t_switch=0.2 * T, regions=BOX_REGION)
    rb = b.replan(sdf1, t_switch=0.2 * T, regions=BOX_REGION)
    assert ra.succeeded and rb.succeeded and ra.k_switch == rb.k_switch and ra.updates == rb.updates
    for ag in ("L1", "L2"):
        np.testing.assert_allclose(rb.trajectories[ag].states, ra.trajectories[ag].states, atol=1e-6)


def test_the_graph_started_anew_keeps_the_formations_per_support_displacements_and_weights():
    """A formation with one displacement and one weight per support state (a time-varying formation, weights the
    planner lowers in narrow passages): the graph started anew from the switch takes them from the switch on,
    exactly — not their mean, and not dropped (which would enforce the formation where the plan released it)."""
    from planner.planner import FormationEdge

    sdf0 = World(bounds=(0, 0, 10, 6)).sdf(0.05)
    base = two_leaders(sdf0, PlannerParams(n_support=30))
    n = 30
    delta = np.column_stack([np.zeros(n), np.linspace(1.0, 0.8, n)])
    weight = np.linspace(1.0, 0.4, n)
    prob = dataclasses.replace(base, formation=(FormationEdge(a="L1", b="L2", delta=delta, weight=weight),))
    r = plan(prob)
    assert r.succeeded and len(r.trajectories["L1"].times) == n
    sdf1 = World(bounds=(0, 0, 10, 6), primitives=(BOX,)).sdf(0.05)
    ip = IncrementalPlanner(prob, r)
    out = ip.replan(sdf1, t_switch=0.3 * r.total_time_s, regions=BOX_REGION)
    assert out.mode == "incremental" and out.succeeded, out.message
    k = out.k_switch
    assert ip.prepare()
    (e,) = ip.problem.formation
    np.testing.assert_array_equal(e.delta, delta[k:])
    np.testing.assert_array_equal(e.weight, weight[k:])


def test_affected_intervals_are_the_intervals_within_reach_of_a_changed_box(open_plan):
    """_affected_intervals (the hinges a map change forces to relinearise) against its definition: an interval from
    the switch on is affected when one of its check points — the last interval's also the end point t_N — comes
    within reach of a changed box.  Random boxes, plans and switches, and a box within reach of t_N only (the
    remaining check points' bounding box alone would cull it)."""
    from planner.graph import check_positions
    from planner.replan import _box_distance

    prob, r = open_plan
    ip = IncrementalPlanner(prob, r)
    A, N = ip.layout.n_agents, ip.layout.n_support - 1

    def reference(X, k_s, boxes):
        Pc, Pe = check_positions(X, ip._coef)
        d = np.array([[min(_box_distance(Pc[a, k, :, :2], boxes).min(),
                           _box_distance(Pe[a:a + 1, :2], boxes)[0] if k == N - 1 else np.inf)
                       for k in range(N)] for a in range(A)])
        out = d <= ip._reach
        out[:, :k_s] = False
        return out

    rng = np.random.default_rng(7)
    for trial in range(300):
        X = ip.states + (rng.normal(0.0, 0.5, ip.states.shape) if trial % 2 else 0.0)
        k_s = N - 1 if trial % 5 == 0 else int(rng.integers(0, N))
        c = rng.uniform([-1.0, -1.0], [11.0, 7.0], (int(rng.integers(1, 6)), 2))
        s = rng.uniform(0.05, 1.0, c.shape)
        boxes = np.concatenate([c - s / 2, c + s / 2], axis=1)
        np.testing.assert_array_equal(ip._affected_intervals(X, k_s, boxes), reference(X, k_s, boxes))
    # a box just within reach of the end point, beyond the check points' reach: the end velocity carries t_N away
    X = ip.states.copy()
    X[:, -1, 2:] = [0.5, 0.0]
    Pc, Pe = check_positions(X[:, N - 1:], ip._coef)
    x_end = float(Pe[:, 0].max())
    assert x_end > float(Pc[..., 0].max())
    box = np.array([[x_end + ip._reach - 1e-3, 0.0, x_end + ip._reach + 0.5, 6.0]])
    got = ip._affected_intervals(X, N - 1, box)
    np.testing.assert_array_equal(got, reference(X, N - 1, box))
    assert got[:, -1].any()
