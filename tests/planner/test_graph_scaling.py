"""Scaling layout of the factor graph: culled separation factors, per-agent/per-pair batched factors, the Python LM.

Culling must be conservative (every pair-window with a non-zero separation cost
carries its factor after an update, far ones are dropped, pairs that come close
during the optimisation are re-activated and the result keeps its separation),
every factor mode must give the same cost for the same active set, and a formation
edge may give one displacement per support state.
"""
import dataclasses

import gtsam
import numpy as np
import pytest

from planner import PlanAgent, PlannerParams, PlanProblem, Trajectory, dense_check, gp
from planner.graph import CULL_MARGIN, build_graph, initial_states, pair_window_distances, values_to_states, windows
from planner.planner import horizon
from planner.solve import optimize, optimize_built
from tests.planner.gpmp2_worlds import blob_world, fd_jacobian, open_world
from tests.tolerances import EXACT

MODES = ("batched", "interval", "naive")


def _values(layout, X) -> gtsam.Values:
    v = gtsam.Values()
    for a in range(layout.n_agents):
        for k in range(layout.n_support):
            v.insert(int(layout.keys[a, k]), np.array(X[a, k], dtype=float))
    return v


def _problem(sdf, ys, *, goals=None, n_support=12, check_inter=2, total_time=30.0, mode="batched", formation=None,
             radius=0.105, **kw):
    goals = ys if goals is None else goals
    ags = tuple(PlanAgent(id=f"a{i}", start=[1.0, y0], goal=[9.0, y1], radius=radius, v_max=kw.pop("v_max", None))
                for i, (y0, y1) in enumerate(zip(ys, goals)))
    prm = PlannerParams(n_support=n_support, check_inter=check_inter, total_time=total_time, factor_mode=mode,
                        initialisation="gp_mean", **kw)
    return PlanProblem(sdf=sdf, agents=ags, formation=formation or {}, params=prm)


def _build(pr, **kw):
    T, _ = horizon(pr)
    return build_graph(pr, pr.params, total_time=T, **kw)


def _hessian(graph, values):
    return graph.linearize(values).hessian()


def _brute_min_distances(X, layout, pairs, wins):
    """(P, W) min centre distance per pair-window, straight from Λ/Ψ (independent of planner.graph's code)."""
    dim = layout.dim
    T = layout.check_start[1] - layout.check_start[0]
    tau = np.arange(T) * (layout.dt / T)
    lam, psi = gp.interpolation(layout.dt, tau, 1.0, dim=dim)
    N = layout.n_support - 1
    out = np.full((len(pairs), len(wins)), np.inf)
    for p, (a, b) in enumerate(pairs):
        for w, (k0, k1) in enumerate(wins):
            for k in range(k0, k1):
                pa = (lam @ X[a, k] + psi @ X[a, k + 1])[:, :dim]
                pb = (lam @ X[b, k] + psi @ X[b, k + 1])[:, :dim]
                out[p, w] = min(out[p, w], np.linalg.norm(pa - pb, axis=1).min())
            if k1 == N:
                out[p, w] = min(out[p, w], np.linalg.norm(X[a, N, :dim] - X[b, N, :dim]))
    return out


@pytest.fixture(scope="module")
def open_sdf():
    return open_world().sdf(0.1)


@pytest.fixture(scope="module")
def blob_sdf():
    return blob_world().sdf(0.1)


# ------------------------------------------------------------------ culling rule
def test_close_pair_is_active_and_far_pairs_are_culled(open_sdf):
    pr = _problem(open_sdf, [2.8, 3.2, 5.5])          # a0-a1 0.4 m apart (< reach 0.56 m), a2 2.3 m away
    culled = _build(pr, cull_pairs=True)
    full = _build(pr)
    assert [tuple(p) for p in culled.pairs] == [(0, 1), (0, 2), (1, 2)]
    assert culled.active[0].all() and not culled.active[1:].any()
    assert full.active.all()
    assert culled.counts["pair_window"] == len(culled.pair_windows) < full.counts["pair_window"]
    assert culled.active_pairs == [(0, 1)]
    v = culled.initial
    assert culled.graph.error(v) == pytest.approx(full.graph.error(v), rel=1e-12)
    # the reach is r_a + r_b + ε_sep + margin: at 0.57 m apart the pair is culled, at 0.55 m it is not
    R = 0.21 + pr.params.separation_epsilon
    for gap, active in ((R + CULL_MARGIN + 0.01, False), (R + CULL_MARGIN - 0.01, True)):
        b = _build(_problem(open_sdf, [3.0, 3.0 + gap]), cull_pairs=True)
        assert b.active.all() == active and b.active.any() == active


def test_culling_is_conservative_at_random_states(open_sdf, rng):
    """After every update, each pair-window whose hinge is non-zero anywhere (distance < r_a + r_b + ε_sep) is active,
    and the culled graph has exactly the full graph's cost and Hessian."""
    pr = _problem(open_sdf, [2.0, 2.6, 3.4, 4.4], n_support=10)
    culled, full = _build(pr, cull_pairs=True), _build(pr)
    L = culled.layout
    R = culled.radius_sum + culled.separation_epsilon
    X = values_to_states(culled.initial, L).copy()
    saw_culled = saw_close = 0
    for _ in range(12):
        X = X + rng.normal(size=X.shape) * np.array([0.15, 0.15, 0.01, 0.01])   # an optimiser-like step
        v = _values(L, X)
        culled.update_pairs(v)
        d = _brute_min_distances(X, L, culled.pairs, culled.pair_windows)
        np.testing.assert_allclose(culled.pair_distances(v), d, atol=EXACT)
        hinge_on = d < R[:, None]
        assert not (hinge_on & ~culled.active).any()
        assert not ((d < (R + CULL_MARGIN)[:, None]) & ~culled.active).any()     # everything within reach is on
        saw_culled += int((~culled.active).sum())
        saw_close += int(hinge_on.sum())
        assert culled.graph.error(v) == pytest.approx(full.graph.error(v), rel=1e-12)
        Hc, Hf = _hessian(culled.graph, v), _hessian(full.graph, v)
        np.testing.assert_allclose(Hc[0], Hf[0], rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(Hc[1], Hf[1], rtol=1e-9, atol=1e-6)
    assert saw_culled and saw_close                       # both cases were exercised


def test_update_reports_changes_and_keeps_a_band_of_hysteresis(open_sdf):
    pr = _problem(open_sdf, [2.0, 5.0])                  # 3 m apart: culled
    b = _build(pr, cull_pairs=True)
    L = b.layout
    R = float(b.radius_sum[0] + b.separation_epsilon)
    X = values_to_states(b.initial, L).copy()
    assert not b.active.any()
    assert b.update_pairs(b.initial) is False              # same values: nothing changes
    graph = b.graph

    def at_gap(gap):
        Y = X.copy()
        Y[1, :, 1] = Y[0, :, 1] + gap
        return _values(L, Y)

    # into the band between add (R + m) and drop (R + 2m): the big move itself widens the reach -> active
    band = R + 1.5 * CULL_MARGIN
    assert b.update_pairs(at_gap(band)) is True and b.active.all() and b.graph is not graph
    assert b.update_pairs(at_gap(band)) is False and b.active.all()          # no movement: stays (hysteresis)
    assert b.rebuilds == 1
    # far beyond the drop distance even with this step's movement added: culled again
    far = band + 1.0                                      # moved 1 m: reach R + 1 m, drop beyond R + 1.25 m
    assert b.update_pairs(at_gap(far)) is True and not b.active.any()
    assert b.rebuild(at_gap(far)) is None


def test_pair_distances_vectorised_with_bounding_boxes(rng):
    A, N, T, dim = 5, 9, 3, 3
    P = rng.normal(size=(A, N, T, dim)) * 2
    Pe = rng.normal(size=(A, dim)) * 2
    pairs = np.array([(a, b) for a in range(A) for b in range(a + 1, A)])
    wins = windows(N, 4)
    exact = pair_window_distances(P, Pe, pairs, wins)
    for p, (a, b) in enumerate(pairs):
        for w, (k0, k1) in enumerate(wins):
            d = np.linalg.norm(P[a, k0:k1] - P[b, k0:k1], axis=-1).min()
            if k1 == N:
                d = min(d, np.linalg.norm(Pe[a] - Pe[b]))
            assert exact[p, w] == pytest.approx(d, abs=EXACT)
    # with a threshold: below it exact, above it a lower bound that is still above the threshold
    thr = np.median(exact)
    culled = pair_window_distances(P, Pe, pairs, wins, thr)
    close = exact < thr
    np.testing.assert_allclose(culled[close.any(axis=1)], exact[close.any(axis=1)], atol=EXACT)
    assert np.all(culled <= exact + EXACT)
    assert np.all((culled >= thr) | close.any(axis=1)[:, None])


# ------------------------------------------------------------------ the three modes with culling
@pytest.fixture(scope="module")
def culled_modes(blob_sdf):
    out = {}
    for mode in MODES:
        pr = _problem(blob_sdf, [2.6, 3.1, 3.6, 5.2], n_support=8, check_inter=2, mode=mode, v_max=0.3,
                      formation={("a0", "a1"): [0.0, -0.5]})
        out[mode] = _build(pr, cull_pairs=True)
    out["reference"] = _build(dataclasses.replace(pr, params=dataclasses.replace(pr.params, factor_mode="interval")))
    return out


def test_modes_give_the_same_cost_with_culling(culled_modes, rng):
    b = culled_modes["batched"]
    L = b.layout
    X0 = values_to_states(b.initial, L)
    some_culled = False
    for _ in range(3):
        X = X0 + rng.normal(size=X0.shape) * 0.12
        v = _values(L, X)
        for m in MODES:
            culled_modes[m].update_pairs(v)
        for m in ("interval", "naive"):
            np.testing.assert_array_equal(culled_modes[m].active, b.active)
        some_culled |= not b.active.all()
        errs = {m: culled_modes[m].graph.error(v) for m in (*MODES, "reference")}
        assert errs["batched"] > 0
        for m in ("interval", "naive", "reference"):
            assert errs[m] == pytest.approx(errs["batched"], rel=1e-10)
        H = {m: _hessian(culled_modes[m].graph, v) for m in (*MODES, "reference")}
        for m in ("interval", "naive", "reference"):
            np.testing.assert_allclose(H[m][0], H["batched"][0], rtol=1e-9, atol=1e-6)
            np.testing.assert_allclose(H[m][1], H["batched"][1], rtol=1e-9, atol=1e-6)
    assert some_culled
    w = b.pair_windows
    per_window = (w[:, 1] - w[:, 0])[None, :] * np.ones_like(b.active, dtype=int)
    assert culled_modes["interval"].counts["separation"] == int(per_window[b.active].sum())   # one per pair-interval
    assert b.counts["pair_window"] == int(b.active.sum())


def test_a_graph_held_from_before_an_update_still_evaluates_correctly(blob_sdf, rng):
    """Factors culled since (kept alive in an old graph object) are evaluated on their own, not from a stale cache."""
    pr = _problem(blob_sdf, [2.6, 3.1, 5.2], n_support=8)
    b = _build(pr)                                         # every window active
    ref = _build(dataclasses.replace(pr, params=dataclasses.replace(pr.params, factor_mode="interval")))
    old = b.graph
    far = values_to_states(b.initial, b.layout).copy()
    far[2, :, 1] += 0.5
    assert b.update_pairs(_values(b.layout, far)) and not b.active.all()
    for _ in range(3):
        X = values_to_states(b.initial, b.layout) + rng.normal(size=far.shape) * 0.3    # culled pairs may be close
        v = _values(b.layout, X)
        assert old.error(v) == pytest.approx(ref.graph.error(v), rel=1e-10)
        np.testing.assert_allclose(_hessian(old, v)[0], _hessian(ref.graph, v)[0], rtol=1e-9, atol=1e-6)


def test_batched_gradient_matches_finite_differences(blob_sdf, rng):
    """Gradient Jᵀe of the whole batched graph (two spheres, speed limits, active pairs) against the error's FD."""
    ags = (PlanAgent(id="a", start=[4.0, 2.3], goal=[6.0, 2.0], spheres=([[0.0, 0.0], [0.12, 0.05]], [0.15, 0.08]),
                     v_max=0.05),
           PlanAgent(id="b", start=[4.2, 2.55], goal=[6.0, 2.35], radius=0.12, v_max=0.05))
    prm = PlannerParams(n_support=5, check_inter=2, total_time=20.0, initialisation="gp_mean")
    pr = PlanProblem(sdf=blob_sdf, agents=ags, params=prm)
    b = _build(pr, cull_pairs=True)
    assert b.active.any()
    L = b.layout
    X = values_to_states(b.initial, L).copy()
    X[:, 1:-1, 1] += 0.3                                   # into the disc's ε band
    X[:, :, :2] += rng.uniform(0.01, 0.04, size=X[:, :, :2].shape)   # off the SDF lattice lines (gradient kinks)
    x = X.reshape(-1)

    def err(y):
        return np.array([b.graph.error(_values(L, y.reshape(X.shape)))])

    v = _values(L, X)
    assert b.graph.error(v) > 0
    lin = b.graph.linearize(v)
    grad = lin.gradientAtZero()
    g = np.concatenate([grad.at(int(k)) for k in L.keys.reshape(-1)])
    fd = fd_jacobian(err, x, h=1e-5).reshape(-1)
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-4 * np.abs(fd).max())


# ------------------------------------------------------------------ optimisation with culling
def _dense_separation(pr, built, values):
    X = values_to_states(values, built.layout)
    trajs = {a.id: Trajectory(agent_id=a.id, times=built.layout.times, states=X[i]) for i, a in enumerate(pr.agents)}
    return dense_check(pr, trajs)[1]


def _solve_kw(pr):
    p = pr.params
    return dict(max_iterations=p.max_iterations, relative_tolerance=p.relative_tolerance,
                absolute_tolerance=p.absolute_tolerance, lm_lambda_initial=p.lm_lambda_initial,
                lm_diagonal_damping=p.lm_diagonal_damping)


def test_pair_is_reactivated_when_agents_move_close(open_sdf):
    """Warm start far apart in the middle, a formation pulling the two agents to 0.15 m (< r_a + r_b): the middle
    windows start culled, come back while the optimiser pulls them in, and the separation hinge holds them apart."""
    ys = [2.8, 3.2]
    pr = _problem(open_sdf, ys, n_support=16, check_inter=3, total_time=40.0,
                  formation={("a1", "a0"): [0.0, 0.15]})
    T, _ = horizon(pr)
    X0 = initial_states(pr, pr.params, T)
    bend = np.sin(np.linspace(0.0, np.pi, pr.params.n_support)) * 1.5
    X0[0, :, 1] -= bend
    X0[1, :, 1] += bend
    X0[:, :, 3] = np.gradient(X0[:, :, 1], T / (pr.params.n_support - 1), axis=1)
    built = build_graph(pr, pr.params, total_time=T, init_states=X0, cull_pairs=True)
    start = built.active.copy()
    assert start[0, 0] and start[0, -1] and not start[0, 1:-1].any()
    out = optimize_built(built, **_solve_kw(pr))
    assert out.converged and out.rebuilds >= 1
    assert built.active.all()                             # every window came back
    sep = _dense_separation(pr, built, out.values)
    assert sep > 0.05                                     # kept apart (≈ 0.09 m at the optimum of hinge vs formation)
    # the same optimum as with every pair active from the start
    full = build_graph(pr, pr.params, total_time=T, init_states=X0)
    ref = optimize(full.graph, full.initial, **_solve_kw(pr))
    assert out.final_error == pytest.approx(ref.final_error, rel=1e-3)
    np.testing.assert_allclose(values_to_states(out.values, built.layout)[..., :2],
                               values_to_states(ref.values, full.layout)[..., :2], atol=5e-3)
    # ... while the initially culled graph, never updated, lets the formation pull them into each other
    stale = build_graph(pr, pr.params, total_time=T, init_states=X0, cull_pairs=True)
    bad = optimize(stale.graph, stale.initial, **_solve_kw(pr))
    assert _dense_separation(pr, stale, bad.values) < 0


def test_many_agents_with_culling_keep_separation(open_sdf):
    """Six agents swapping sides (every pair meets somewhere): culled solve == all-pairs solve, no collision."""
    ys = [1.0, 1.8, 2.6, 3.4, 4.2, 5.0]
    pr = _problem(open_sdf, ys, goals=ys[::-1], n_support=20, check_inter=3, total_time=60.0)
    culled = _build(pr, cull_pairs=True)
    assert not culled.active.all()
    out = optimize_built(culled, **_solve_kw(pr))
    assert out.converged
    assert _dense_separation(pr, culled, out.values) >= 0
    full = _build(pr)
    ref = optimize(full.graph, full.initial, **_solve_kw(pr))
    assert out.final_error == pytest.approx(ref.final_error, rel=1e-2)
    assert full.graph.error(out.values) == pytest.approx(culled.graph.error(out.values), rel=1e-12)


# ------------------------------------------------------------------ formation deltas per support state
def _two_with_delta(sdf, delta, mode="batched", n_support=10):
    pr = _problem(sdf, [3.5, 3.0], n_support=n_support, mode=mode, formation={("a0", "a1"): [0.0, 0.5]},
                  use_separation=False)
    if delta is not None:                                 # FormationEdge validation wants (dim,): set it afterwards
        object.__setattr__(pr.formation[0], "delta", np.asarray(delta, dtype=float))
    return pr


@pytest.mark.parametrize("mode", MODES)
def test_formation_delta_per_support_state(open_sdf, mode):
    n = 10
    d2 = np.column_stack([np.zeros(n), 0.5 + 0.05 * np.arange(n)])
    pr = _two_with_delta(open_sdf, d2, mode, n)
    b = _build(pr)
    no_form = _build(pr, use_formation=False)
    L = b.layout
    X = values_to_states(b.initial, L).copy()
    # positions that follow the per-state displacement exactly: no formation cost
    X[0, :, :2] = X[1, :, :2] + d2
    v = _values(L, X)
    assert b.graph.error(v) == pytest.approx(no_form.graph.error(v), rel=1e-12)
    # a constant displacement of 0.5 m: row k of the delta is used at support state k (interior states only)
    X[0, :, :2] = X[1, :, :2] + [0.0, 0.5]
    v = _values(L, X)
    sig = pr.params.sigma_formation
    expect = 0.5 * sum(float(np.sum((np.array([0.0, 0.5]) - d2[k]) ** 2)) / sig**2 for k in range(1, n - 1))
    assert b.graph.error(v) - no_form.graph.error(v) == pytest.approx(expect, rel=1e-9)
    # flattened row by row (what FormationEdge's validation makes of an (n, dim) array) means the same
    flat = _build(_two_with_delta(open_sdf, d2.reshape(-1), mode, n))
    assert flat.graph.error(v) == pytest.approx(b.graph.error(v), rel=1e-12)
    # a constant (n, dim) delta is the same as the (dim,) one
    const = _build(_two_with_delta(open_sdf, np.tile([0.0, 0.45], (n, 1)), mode, n))
    one = _build(_two_with_delta(open_sdf, [0.0, 0.45], mode, n))
    assert const.graph.error(v) == pytest.approx(one.graph.error(v), rel=1e-12)


def test_formation_delta_of_a_wrong_shape_is_rejected(open_sdf):
    for bad in (np.zeros((7, 2)), np.zeros(7), np.zeros((10, 3))):
        with pytest.raises(ValueError, match="n_support"):
            _build(_two_with_delta(open_sdf, bad))


# ------------------------------------------------------------------ the Python LM is GTSAM's LM
@pytest.mark.parametrize("optimizer", ["levenberg_marquardt", "gauss_newton"])
def test_python_iteration_matches_gtsam_optimizer(blob_sdf, optimizer):
    pr = _problem(blob_sdf, [3.4, 2.8], n_support=12, formation={("a0", "a1"): [0.0, 0.6]})
    b = _build(pr)
    kw = _solve_kw(pr)
    out = optimize(b.graph, b.initial, optimizer=optimizer, max_iterations=6, **{k: v for k, v in kw.items()
                                                                                if k != "max_iterations"})
    if optimizer == "levenberg_marquardt":
        p = gtsam.LevenbergMarquardtParams()
        p.setlambdaInitial(kw["lm_lambda_initial"])
        p.setDiagonalDamping(kw["lm_diagonal_damping"])
        p.setRelativeErrorTol(kw["relative_tolerance"])
        opt = gtsam.LevenbergMarquardtOptimizer(b.graph, b.initial, p)
    else:
        opt = gtsam.GaussNewtonOptimizer(b.graph, b.initial, gtsam.GaussNewtonParams())
    ref = []
    for _ in range(out.iterations):
        opt.iterate()
        ref.append(opt.error())
    np.testing.assert_allclose(out.errors, ref, rtol=1e-9)
    assert out.initial_error == pytest.approx(b.graph.error(b.initial), rel=1e-12)


def test_rebuild_hook_swaps_the_graph_and_restarts_the_bookkeeping(blob_sdf):
    """A rebuild that adds cost after the first iteration: the error jumps, the solve goes on from there."""
    pr = _problem(blob_sdf, [3.4], n_support=10)
    b = _build(pr)
    extra = gtsam.NonlinearFactorGraph()
    extra.push_back(b.graph)
    key = int(b.layout.keys[0, 5])
    extra.add(gtsam.PriorFactorVector(key, np.array([5.0, 4.5, 0.0, 0.0]), gtsam.noiseModel.Isotropic.Sigma(4, 0.5)))
    calls = []

    def rebuild(values):
        calls.append(values.size())
        return extra if len(calls) == 2 else None       # before the first iteration: no; after it: swap

    out = optimize(b.graph, b.initial, rebuild=rebuild, **_solve_kw(pr))
    assert out.rebuilds == 1 and len(calls) == out.iterations + 1
    assert out.converged and out.iterations >= 2
    assert out.final_error == pytest.approx(extra.error(out.values), rel=1e-12)
    assert out.final_error <= out.errors[0]
