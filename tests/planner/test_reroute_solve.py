"""The reroute's own solver (planner.reroute_solve: Gauss–Newton, banded normal equations) against the iSAM2
graph of the same problem, the bookkeeping of the factors iSAM2 holds, the reroute seed's timing and the batched
factor construction the graph relies on."""
from __future__ import annotations

import numpy as np
import pytest

import gtsam

from maps import Rectangle, World
from planner import PlannerParams, PlanStatus, plan
from planner.factors.base import linear, linear_graph, zero_values
from planner.keys import state_key, state_keys
from planner.replan import IncrementalPlanner, ReplanResult, _retimed_seed
from planner.route import time_route

from gpmp2_worlds import gap_world, two_leaders

CLOSED = World(bounds=(0, 0, 10, 6), primitives=(
    Rectangle(center=[4.0, 3.6], size=[0.4, 4.8]),      # the planned gap (y 2.2 .. 3.8) closed
    Rectangle(center=[4.0, 0.1], size=[0.4, 0.2])))     # another one open at y 0.2 .. 1.2
BOX = World(bounds=(0, 0, 10, 6), primitives=(Rectangle(center=[6.0, 3.7], size=[0.6, 0.6]),))


@pytest.fixture(scope="module")
def gap_plan():
    prob = two_leaders(gap_world(1.6).sdf(0.05), PlannerParams(), spacing=0.6)
    r = plan(prob)
    assert r.succeeded
    return prob, r


@pytest.fixture(scope="module")
def open_plan():
    prob = two_leaders(World(bounds=(0, 0, 10, 6)).sdf(0.05), PlannerParams())
    r = plan(prob)
    assert r.succeeded
    return prob, r


def _untracked(ip) -> tuple[set, set]:
    """(factors iSAM2 holds that no bookkeeping knows, indices the bookkeeping knows that iSAM2 does not hold)."""
    known = set()
    for v in ip.index.values():
        known |= {int(i) for i in v}
    known |= {int(i) for i in ip.terms.o_idx[ip.terms.o_idx >= 0]} | {int(i) for i in ip.terms.v_idx[ip.terms.v_idx >= 0]}
    known |= {int(it[2]) for it in ip._sep if it[2] >= 0}
    fg = ip.isam.getFactorsUnsafe()
    held = {i for i in range(fg.size()) if fg.exists(i)}
    return held - known, known - held


def _capture_solves(monkeypatch) -> list:
    """Every reroute solve from now on, as ``(RerouteSolve, seed)`` (the solver and the states it started from)."""
    from planner import reroute_solve

    made = []
    real = reroute_solve.RerouteSolve.solve

    def solve(self, X, **kw):
        made.append((self, X.copy()))
        return real(self, X, **kw)

    monkeypatch.setattr(reroute_solve.RerouteSolve, "solve", solve)
    return made


@pytest.mark.parametrize("case", ["incremental", "rerouted"])
def test_every_factor_isam2_holds_is_tracked_after_a_replan(case, gap_plan, open_plan):
    """The hinges' factors at a replan's solution are made by prepare() (the next replan calls it first): the factors
    they replace must leave iSAM2 and the new ones enter it; a reroute's graph is built anew by prepare().  Before
    session 9 stale hinges stayed in the graph untracked, counted twice by later replans (2 on this reroute).
    Checked after the replan and prepare(), and again after a second replan."""
    prob, r = open_plan if case == "incremental" else gap_plan
    sdf1 = BOX.sdf(0.05) if case == "incremental" else CLOSED.sdf(0.05)
    ip = IncrementalPlanner(prob, r)
    assert _untracked(ip) == (set(), set())
    out = ip.replan(sdf1, t_switch=0.15 * r.total_time_s, max_updates=15)
    assert out.succeeded and out.mode == case, out.message
    ip.prepare()
    assert _untracked(ip) == (set(), set())
    again = ip.replan(sdf1, t_switch=out.t_switch + 4.0, max_updates=15)
    assert again.succeeded, again.message
    ip.prepare()
    assert _untracked(ip) == (set(), set())


@pytest.mark.parametrize("spacing", [0.6, 0.35])
def test_a_reroute_step_is_the_isam2_graphs_gauss_newton_step(spacing, gap_plan, monkeypatch):
    """The reroute's first step — every active hinge, the separation windows within reach, GP, formation and goal rows
    linearised at the seed, one banded solve with the switch states fixed — equals the estimate of an iSAM2 graph of
    the same problem built at the seed (what prepare() builds: GTSAM's own factors and elimination; the switch held
    by its prior, σ = 1e-4) to 1e-5 m and m/s (measured 1e-6: the prior's give).  Then the whole solve: as many
    steps as the iSAM2 updates took (3 at 0.6 m), and the graph prepare() builds holds the solution.  At 0.35 m the
    pair's separation hinges are within reach all along (rows of four states); at 0.6 m they are culled."""
    from types import SimpleNamespace

    from planner import reroute_solve
    from planner.trajectory import Trajectory

    made = _capture_solves(monkeypatch)
    if spacing == 0.6:
        prob, r = gap_plan
    else:
        prob = two_leaders(gap_world(1.6).sdf(0.05), PlannerParams(), spacing=spacing)
        r = plan(prob)
        assert r.succeeded
    sdf1 = CLOSED.sdf(0.05)
    ip = IncrementalPlanner(prob, r)
    out = ip.replan(sdf1, t_switch=0.15 * r.total_time_s, max_updates=15)
    assert out.succeeded and out.mode == "rerouted" and out.updates <= (3 if spacing == 0.6 else 5), out.message
    assert out.min_separation_m >= 0
    rs, X0 = made[0]
    assert (len(rs.sep_ak) > 0) == (spacing < 0.5)
    assert out.variables == len(prob.agents) * rs.n  # the new plan's, not the old graph's
    sub = ip._pending[0]
    seed = {ag.id: Trajectory(agent_id=ag.id, times=np.arange(X0.shape[1]) * rs.layout.dt, states=X0[i])
            for i, ag in enumerate(sub.agents)}
    graph = IncrementalPlanner(sub, SimpleNamespace(trajectories=seed))
    assert graph.layout.n_support == rs.n and graph.layout.check_start[1] == rs.layout.check_start[1]
    ev = rs.terms.evaluate(X0, sdf1)
    act = ev.obstacle_active()
    vact = ev.ev > 0 if ev.ev is not None else np.zeros((rs.A, rs.n), dtype=bool)
    ab, g = reroute_solve.normal_equations(rs._hinge_rows(ev, act, vact), X0)
    X1 = reroute_solve.banded_step((ab + rs._fixed_normal[0], g + rs._fixed_normal[1]), X0)
    np.testing.assert_allclose(X1, graph.estimate(), atol=1e-5)
    assert np.max(np.abs(X1 - X0)) > 0.05  # a real step, not the seed twice
    ip.prepare()
    tail = ip.trajectories()
    for ag in prob.agents:
        np.testing.assert_allclose(tail[ag.id].states, out.trajectories[ag.id].states[-ip.layout.n_support:], atol=1e-12)


@pytest.mark.parametrize("stacked", [False, True])
def test_the_banded_normal_equations_solve_the_least_squares_problem(stacked):
    """normal_equations + banded_step: the minimiser of Σ‖rows‖² over random row blocks on one and two consecutive
    supports (support 0 fixed) equals numpy's dense least squares of the same stacked system to 1e-9 — also with
    the kinds stacked into one (Rows.stack: one-key rows padded with a zero block on the fixed support 0, far from
    their own key in the band)."""
    from planner.reroute_solve import Rows, banded_step, normal_equations

    rng = np.random.default_rng(3)
    A, n, D = 3, 7, 4
    X = rng.normal(size=(A, n, D))
    kinds = []
    a2, k2 = rng.integers(0, A, 40), rng.integers(0, n - 1, 40)
    b2 = rng.integers(0, A, 40)
    kinds.append(Rows(np.stack([np.column_stack([a2, k2]), np.column_stack([b2, k2 + 1])], axis=1),
                      rng.normal(size=(40, 2, 3, D)), rng.normal(size=(40, 3))))
    a1, k1 = np.repeat(np.arange(A), n), np.tile(np.arange(n), A)     # every state once: the system has full rank
    kinds.append(Rows(np.column_stack([a1, k1])[:, None], rng.normal(size=(A * n, 1, D, D)), rng.normal(size=(A * n, D))))
    Xs = banded_step(normal_equations([Rows.stack(kinds)] if stacked else kinds, X), X)
    np.testing.assert_array_equal(Xs[:, 0], X[:, 0])
    # the same problem densely: columns (a, k ≥ 1, d), the fixed states' part on the right-hand side
    col = {(a, k): ((k - 1) * A + a) * D for a in range(A) for k in range(1, n)}
    rows, rhs = [], []
    for R in kinds:
        for r in range(R.B.shape[0]):
            M = np.zeros((R.B.shape[2], (n - 1) * A * D))
            y = R.b[r].copy()
            for j, (a, k) in enumerate(R.ak[r]):
                if k == 0:
                    y -= R.B[r, j] @ X[a, 0]
                else:
                    M[:, col[(a, k)]:col[(a, k)] + D] += R.B[r, j]
            rows.append(M)
            rhs.append(y)
    x = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    for (a, k), c in col.items():
        np.testing.assert_allclose(Xs[a, k], x[c:c + D], atol=1e-9)


def test_a_failed_reroute_keeps_the_plan_and_its_graph(gap_plan, monkeypatch):
    """Fault injection: the reroute's solution fails its dense check and the batch fallback finds nothing.  The
    replan reports the failure with the old trajectories, the planner still holds the old plan and its graph (the
    reroute never touches it: no graph waits to be built), nothing leaks, and the next replan works from there."""
    prob, r = gap_plan
    sdf1 = CLOSED.sdf(0.05)
    ip = IncrementalPlanner(prob, r)
    before = ip.trajectories()
    n0 = ip.layout.n_support
    real_check = IncrementalPlanner._check

    def check(self, sdf, trajs, k_s):
        status, clear, sep, msg = real_check(self, sdf, trajs, k_s)
        if len(next(iter(trajs.values())).times) != n0:  # the reroute's solution (a new horizon)
            return PlanStatus.IN_COLLISION, clear, sep, "injected"
        return status, clear, sep, msg

    def no_batch(self, sdf, old, xs, k_s, t0, *a, **k):
        return ReplanResult(status=PlanStatus.IN_COLLISION, trajectories=old, mode="batch", t_switch=0.0, k_switch=k_s,
                            message="batch: injected failure")

    monkeypatch.setattr(IncrementalPlanner, "_check", check)
    monkeypatch.setattr(IncrementalPlanner, "_batch", no_batch)
    out = ip.replan(sdf1, t_switch=0.15 * r.total_time_s, max_updates=15)
    assert out.status == PlanStatus.IN_COLLISION and out.mode == "batch"
    kept = ip.trajectories()
    for ag in before:
        np.testing.assert_array_equal(kept[ag].times, before[ag].times)
        np.testing.assert_array_equal(kept[ag].states, before[ag].states)
    assert ip.layout.n_support == n0
    assert not ip.prepare()  # nothing to build: the graph is the current plan's
    assert _untracked(ip) == (set(), set())
    monkeypatch.undo()
    again = ip.replan(sdf1, t_switch=0.15 * r.total_time_s, max_updates=15)
    assert again.succeeded and again.mode == "rerouted", again.message
    assert ip.prepare()
    assert ip.sdf is sdf1 and ip.problem.sdf is sdf1
    assert _untracked(ip) == (set(), set())


def test_the_reroute_seed_keeps_the_route_and_its_duration_under_the_speed_cap():
    """_retimed_seed: the same paths, from the switch speed to rest, cruise ≤ the cap (tolerance 1 %: velocities are
    central differences of the piecewise-quadratic arc length); the smoothstep seed it replaces peaks at 1.5× the
    mean speed.  Without the cap binding, the duration is kept (to one support); with it, stretched."""
    pts = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 2.0]])
    L, T0, dt = 5.0, 5.0 / 0.15, 0.5
    X0 = np.stack([time_route(pts, 80, T0), time_route(pts + [0.0, 0.5], 80, T0)])
    assert np.linalg.norm(X0[0, :, 2:], axis=1).max() > 1.45 * 0.15        # the smoothstep's peak
    S = _retimed_seed(X0, T0, 0.1, 0.22, dt)
    n = S.shape[1]
    assert (n - 2) * dt < T0 <= (n - 1) * dt + 1e-9
    sp = np.linalg.norm(S[:, :, 2:], axis=2)
    assert sp.max() <= 0.22 * 1.01 and sp[:, -1].max() < 0.03 and sp[:, 1].max() < 0.15
    np.testing.assert_allclose(S[:, 0, :2], X0[:, 0, :2], atol=1e-12)
    np.testing.assert_allclose(S[:, -1, :2], X0[:, -1, :2], atol=1e-9)
    # the seed stays on the route's polyline: within the corner cut of interpolating X0's samples (0.063 m apart)
    P = S[0, :, :2]
    leg1 = np.hypot(np.clip(P[:, 0], 0, 3) - P[:, 0], P[:, 1])
    leg2 = np.hypot(P[:, 0] - 3.0, np.clip(P[:, 1], 0, 2) - P[:, 1])
    assert np.minimum(leg1, leg2).max() < 0.05
    capped = _retimed_seed(X0, T0, 0.1, 0.12, dt)
    assert np.linalg.norm(capped[:, :, 2:], axis=2).max() <= 0.12 * 1.01
    assert capped.shape[1] > n                                               # stretched to keep under the cap
    fast_start = _retimed_seed(X0, T0, 5.0, 0.22, dt)                        # a switch speed above the cap: clipped
    assert np.linalg.norm(fast_start[:, 1:, 2:], axis=2).max() <= 0.22 * 1.01
    assert _retimed_seed(X0, T0, 0.1, 1e-12, dt, 1000) is None               # more supports than allowed: none
    assert _retimed_seed(X0, T0, 0.1, 0.22, dt, n - 1) is None and _retimed_seed(X0, T0, 0.1, 0.22, dt, n) is not None
    still = _retimed_seed(np.repeat(X0[:, :1], 5, axis=1), T0, 0.3, 0.22, dt)  # no route length: at rest
    assert np.all(still[:, :, 2:] == 0.0) and np.allclose(still[:, :, :2], X0[:, :1, :2])


def test_state_keys_are_the_state_keys():
    K = state_keys(3, 7)
    assert K.dtype == np.int64 and K.shape == (3, 7)
    assert all(int(K[a, k]) == state_key(a, k) for a in range(3) for k in range(7))
    with pytest.raises(ValueError):
        state_keys(1, 1 << 21)


def test_linear_graph_gives_the_factors_linear_gives():
    """The batched construction (one ConvertLinearGraph call, a shared zero linearisation point) has the same error
    at any values as linear() one by one (1e-12 relative: the same whitened rows)."""
    rng = np.random.default_rng(3)
    keys = [state_key(0, k) for k in range(4)]
    rows = [([keys[0], keys[1]], [rng.normal(size=(5, 4)), rng.normal(size=(5, 4))], rng.normal(size=5)),
            ([keys[2]], [rng.normal(size=(2, 4))], rng.normal(size=2)),
            ([keys[3], keys[1]], [rng.normal(size=(3, 4)), rng.normal(size=(3, 4))], rng.normal(size=3))]
    g = linear_graph(rows, zero_values(keys, 4))
    one = gtsam.NonlinearFactorGraph()
    for k, As, b in rows:
        one.add(linear(k, As, b, whitened=True))
    v = gtsam.Values()
    for k in keys:
        v.insert(k, rng.normal(size=4))
    assert g.size() == len(rows)
    assert g.error(v) == pytest.approx(one.error(v), rel=1e-12)
    for i in range(len(rows)):
        assert g.at(i).error(v) == pytest.approx(one.at(i).error(v), rel=1e-12)


@pytest.mark.parametrize("case", ["incremental", "rerouted", "free_goal_velocity"])
def test_the_line_search_cost_is_gtsams_error_of_the_fixed_factors(case, gap_plan, open_plan):
    """The line search's cost of the fixed factors (GP, formation, priors, separation; its own sparse rows, the grown
    graph's columns moved and new rows assembled in numpy, the priors as stacked blocks) equals GTSAM's error of the
    same factors, at the plan and at a perturbed estimate (1e-9 relative: the same whitened rows summed in another
    order).  ``free_goal_velocity``: a goal prior without velocity rows (σ_v None) among the priors with them."""
    if case == "free_goal_velocity":
        prob = two_leaders(World(bounds=(0, 0, 10, 6)).sdf(0.05), PlannerParams(sigma_goal_velocity=None))
        r = plan(prob)
        assert r.succeeded
        case = "incremental"
    else:
        prob, r = open_plan if case == "incremental" else gap_plan
    sdf1 = BOX.sdf(0.05) if case == "incremental" else CLOSED.sdf(0.05)
    ip = IncrementalPlanner(prob, r)
    out = ip.replan(sdf1, t_switch=0.15 * r.total_time_s, max_updates=15)
    assert out.succeeded and out.mode == case, out.message
    g = gtsam.NonlinearFactorGraph()
    for fs in ip._fixed.values():
        for f in fs:
            g.add(f)
    rng = np.random.default_rng(5)
    for X in (ip.states, ip.states + rng.normal(scale=0.05, size=ip.states.shape)):
        v = gtsam.Values()
        for a in range(X.shape[0]):
            for k in range(X.shape[1]):
                v.insert(int(ip.layout.keys[a, k]), X[a, k])
        assert ip._fixed_cost(X) == pytest.approx(g.error(v), rel=1e-9)


def test_a_batch_fallback_that_fails_its_check_keeps_the_plan(gap_plan, monkeypatch):
    """The batch planner succeeds but the stitched trajectories fail the replanner's dense check (fault injection):
    the replan reports the failure and the planner keeps its plan — the batch plan does not become its graph (it
    did before: the trackers kept the old trajectories while the planner replanned from the rejected ones)."""
    prob, r = gap_plan
    sdf1 = CLOSED.sdf(0.05)
    ip = IncrementalPlanner(prob, r)
    before = ip.trajectories()
    monkeypatch.setattr(IncrementalPlanner, "_reroute", lambda self, *a, **k: None)
    real_check = IncrementalPlanner._check
    calls = []

    def check(self, sdf, trajs, k_s):
        calls.append(1)
        status, clear, sep, msg = real_check(self, sdf, trajs, k_s)
        return PlanStatus.IN_COLLISION, clear, sep, "injected"

    monkeypatch.setattr(IncrementalPlanner, "_check", check)
    out = ip.replan(sdf1, t_switch=0.15 * r.total_time_s, max_updates=15)
    assert out.mode == "batch" and out.status == PlanStatus.IN_COLLISION and calls, out.message
    assert not ip.prepare()
    kept = ip.trajectories()
    for ag in before:
        np.testing.assert_array_equal(kept[ag].states, before[ag].states)


def test_a_close_pairs_separation_hinges_are_the_factors_own_in_one_pass():
    """Two leaders 0.35 m apart (every separation window within reach): the line search's separation cost, computed
    in one numpy pass, is GTSAM's error of the separation factors (1e-9 relative, the same rows summed in another
    order), and the linear factors relinearised in one pass are the factors' own linearisations — the same
    whitened A and b (1e-12) — at the plan and at a perturbed estimate."""
    prob = two_leaders(World(bounds=(0, 0, 10, 6)).sdf(0.05), PlannerParams(), spacing=0.35)
    r = plan(prob)
    assert r.succeeded
    ip = IncrementalPlanner(prob, r)
    assert len(ip._sep) > 20
    rng = np.random.default_rng(3)
    keys = ip.layout.keys
    for X in (ip.states, ip.states + rng.normal(scale=0.05, size=ip.states.shape)):
        v = gtsam.Values()
        for a in range(X.shape[0]):
            for k in range(X.shape[1]):
                v.insert(int(keys[a, k]), X[a, k])
        g = gtsam.NonlinearFactorGraph()
        for fs in ip._fixed.values():
            for f in fs:
                g.add(f)
        assert ip._fixed_cost(X) == pytest.approx(g.error(v), rel=1e-9)
        for it in ip._sep:
            it[3] = None  # every hinge relinearised
        lg, slots, _ = ip._relinearise_separation(X)
        assert slots == list(range(len(ip._sep)))
        for i, j in enumerate(slots):
            f = ip._sep[j][0]
            own = f.linearize(v).jacobian()
            got = lg.at(i).linearize(v).jacobian()
            np.testing.assert_allclose(got[0], own[0], rtol=0, atol=1e-12)
            np.testing.assert_allclose(got[1], own[1], rtol=0, atol=1e-12)


def test_the_reroute_solves_the_cost_of_the_graph_prepare_builds_for_a_mixed_team(monkeypatch):
    """Three agents (one of two body spheres, one of a larger radius, speed limits), two formation edges with
    per-support displacements and weights (released at some supports, 0.0005 at one), a goal without velocity
    prior, a predicted mover: the reroute's cost equals the cost of the iSAM2 graph of the same problem (its fixed
    factors and hinges) at the seed, at a seed three times too fast (speed hinges active) and perturbed (1e-9
    relative: the same rows summed in another order), and its first step equals that graph's estimate (1e-5)."""
    import dataclasses
    from types import SimpleNamespace

    from maps.moving import PredictedDisc
    from planner import PlanAgent, PlanProblem
    from planner import reroute_solve
    from planner.planner import FormationEdge
    from planner.trajectory import Trajectory

    sph = (np.array([[0.08, 0.0], [-0.08, 0.0]]), np.array([0.09, 0.09]))
    agents = (PlanAgent(id="L1", start=[1.0, 3.35], goal=[9.0, 3.35], v_max=0.5, spheres=sph),
              PlanAgent(id="L2", start=[1.0, 2.65], goal=[9.0, 2.65], v_max=0.5),
              PlanAgent(id="L3", start=[0.6, 3.0], goal=[8.6, 3.0], v_max=0.5, radius=0.12))
    prob = PlanProblem(sdf=gap_world(1.8).sdf(0.05), agents=agents,
                       formation={("L1", "L2"): [0.0, 0.7], ("L1", "L3"): [0.4, 0.35]},
                       params=PlannerParams(sigma_goal_velocity=None, velocity_limit=True))
    r = plan(prob)
    assert r.succeeded, r.message
    made = _capture_solves(monkeypatch)
    ip = IncrementalPlanner(prob, r)
    sdf1 = CLOSED.sdf(0.05)
    mover = PredictedDisc(centre=[3.0, 1.5], velocity=[0.0, 0.0], radius=0.3, t0=0.0, t_end=1e3)
    out = ip.replan(sdf1, t_switch=0.15 * r.total_time_s, max_updates=15, movers=(mover,))
    assert out.mode == "rerouted" and out.succeeded, out.message
    rs, X0 = made[0]
    sub, _, ts = ip._pending
    n = rs.n
    rng = np.random.default_rng(1)
    edges = []
    for e in sub.formation:
        w = rng.uniform(0.0, 1.0, n)
        w[rng.integers(0, n, 8)] = 0.0
        w[5] = 0.0005
        edges.append(FormationEdge(a=e.a, b=e.b, weight=w,
                                   delta=np.asarray(e.delta, dtype=float) + rng.normal(scale=0.05, size=(n, 2))))
    subF = dataclasses.replace(sub, formation=tuple(edges))
    fast = X0.copy()
    fast[:, 1:, 2:] *= 3.0
    for X in (X0, fast):
        solver = reroute_solve.RerouteSolve(
            subF, X, rs.layout.dt, sdf1, spheres=(ip._offsets, ip._radii, ip._nsph), gp_blocks=ip._gp_blocks,
            pairs=ip._pairs, radius_sum=ip._rsum, cull_margin=ip._cull_margin, threshold=ip._threshold,
            check_inter=int(rs.layout.check_start[1]) - 1, movers=ip.movers, t0=ts)
        seed = {ag.id: Trajectory(agent_id=ag.id, times=np.arange(n) * rs.layout.dt, states=X[i])
                for i, ag in enumerate(subF.agents)}
        graph = IncrementalPlanner(dataclasses.replace(subF, movers=tuple(m.shifted(ts) for m in ip.movers)),
                                   SimpleNamespace(trajectories=seed), t_offset=ts)
        ak = solver.fixed.ak  # formation rows: two agents at one support (the GP's: one agent, two supports)
        same_k = (ak[:, 0, 1] == ak[:, 1, 1]) & (ak[:, 0, 0] != ak[:, 1, 0])
        assert sum(1 for t in graph._fixed if t[0] == "formation") == int(same_k.sum()) > 0
        for Y in (X, X + rng.normal(scale=0.03, size=X.shape)):
            Y[:, 0] = X[:, 0]
            want = graph._fixed_cost(Y) + graph.terms.evaluate(Y, sdf1).cost(0)
            assert solver.cost(Y, solver.terms.evaluate(Y, sdf1)) == pytest.approx(want, rel=1e-9)
        ev = solver.terms.evaluate(X, sdf1)
        vact = ev.ev > 0
        if X is fast:
            assert vact.sum() > 10  # the speed rows are in it
        ab, g = reroute_solve.normal_equations(solver._hinge_rows(ev, ev.obstacle_active(), vact), X)
        X1 = reroute_solve.banded_step((ab + solver._fixed_normal[0], g + solver._fixed_normal[1]), X)
        np.testing.assert_allclose(X1, graph.estimate(), atol=1e-5)
