"""GPMP2 factors: numpy errors, Jacobians against finite differences, GTSAM wrappers, batched evaluation."""
import gtsam
import numpy as np
import pytest

from maps import Circle, World
from planner import PlannerParams, gp
from planner import keys as K
from planner.factors import (check_coefficients, custom, formation_error, formation_factor, formation_linear_factor,
                             gp_prior_error, gp_prior_factor, gp_prior_linear_factor, obstacle_error,
                             prior_selector, separation_error, state_prior_error, state_prior_factor,
                             state_prior_linear_factor, velocity_limit_error)
from planner.graph import build_graph
from planner.planner import horizon
from tests.planner.gpmp2_worlds import blob_world, fd_jacobian, two_leaders
from tests.tolerances import EXACT, FD_JACOBIAN


@pytest.fixture(scope="module")
def sdf():
    return World(bounds=(0, 0, 4, 4), primitives=(Circle(center=[2.0, 2.0], radius=0.5),)).sdf(0.05)


def _values(d):
    v = gtsam.Values()
    for k, x in d.items():
        v.insert(k, np.asarray(x, dtype=float))
    return v


def test_gp_prior_zero_at_constant_velocity():
    dt = 0.6
    phi = gp.transition(dt, 2)
    x0 = np.array([1.0, 2.0, 0.3, -0.2])
    x1 = phi @ x0
    e, _ = gp_prior_error(x0, x1, phi)
    np.testing.assert_allclose(e, 0, atol=EXACT)
    f = gp_prior_factor(1, 2, dt, 0.5, 2)
    assert f.error(_values({1: x0, 2: x1})) == pytest.approx(0, abs=EXACT)
    # an acceleration costs ½ eᵀ Q⁻¹ e
    x1b = x1 + np.array([0.0, 0.0, 0.1, 0.0])
    e = phi @ x0 - x1b
    Q = gp.process_covariance(dt, 0.5, dim=2)
    assert f.error(_values({1: x0, 2: x1b})) == pytest.approx(0.5 * e @ np.linalg.solve(Q, e), rel=1e-9)


def test_gp_prior_jacobians(rng):
    phi = gp.transition(0.4, 3)
    x0, x1 = rng.normal(size=6), rng.normal(size=6)
    _, (J0, J1) = gp_prior_error(x0, x1, phi)
    np.testing.assert_allclose(J0, fd_jacobian(lambda x: gp_prior_error(x, x1, phi)[0], x0), atol=FD_JACOBIAN)
    np.testing.assert_allclose(J1, fd_jacobian(lambda x: gp_prior_error(x0, x, phi)[0], x1), atol=FD_JACOBIAN)


def test_native_linear_factors_equal_custom_factors(rng):
    """The C++ (LinearContainerFactor) forms give the same error and linearisation as the CustomFactor forms."""
    x0, x1 = rng.normal(size=4), rng.normal(size=4)
    vals = _values({1: x0, 2: x1})
    pairs = [
        (gp_prior_factor(1, 2, 0.7, 0.3, 2), gp_prior_linear_factor(1, 2, 0.7, 0.3, 2)),
        (state_prior_factor(1, [1.0, 2.0], [0.1, 0.0], 0.01, 0.02, 2),
         state_prior_linear_factor(1, [1.0, 2.0], [0.1, 0.0], 0.01, 0.02, 2)),
        (state_prior_factor(2, [1.0, 2.0], None, 0.01, None, 2), state_prior_linear_factor(2, [1.0, 2.0], None, 0.01, None, 2)),
        (formation_factor(1, 2, [0.0, 1.0], 0.2), formation_linear_factor(1, 2, [0.0, 1.0], 0.2)),
    ]
    for cf, lf in pairs:
        assert lf.error(vals) == pytest.approx(cf.error(vals), rel=1e-9)
        gc, gl = gtsam.GaussianFactorGraph(), gtsam.GaussianFactorGraph()
        gc.push_back(cf.linearize(vals))
        gl.push_back(lf.linearize(vals))
        Hc, hc = gc.hessian()
        Hl, hl = gl.hessian()
        np.testing.assert_allclose(Hl, Hc, rtol=1e-9, atol=1e-9 * np.abs(Hc).max())
        np.testing.assert_allclose(hl, hc, rtol=1e-9, atol=1e-9 * max(np.abs(hc).max(), 1))


def test_state_prior_and_formation_jacobians(rng):
    x = rng.normal(size=4)
    S = prior_selector(2, False)
    e, (J,) = state_prior_error(x, np.array([1.0, 2.0]), S)
    np.testing.assert_allclose(e, x[:2] - [1.0, 2.0], atol=EXACT)
    np.testing.assert_allclose(J, fd_jacobian(lambda y: state_prior_error(y, np.array([1.0, 2.0]), S)[0], x), atol=FD_JACOBIAN)
    xa, xb, d = rng.normal(size=4), rng.normal(size=4), np.array([0.3, -1.0])
    e, (Ja, Jb) = formation_error(xa, xb, d)
    np.testing.assert_allclose(e, xa[:2] - xb[:2] - d, atol=EXACT)
    np.testing.assert_allclose(Ja, fd_jacobian(lambda y: formation_error(y, xb, d)[0], xa), atol=FD_JACOBIAN)
    np.testing.assert_allclose(Jb, fd_jacobian(lambda y: formation_error(xa, y, d)[0], xb), atol=FD_JACOBIAN)


@pytest.mark.parametrize("dim", [2, 3])
def test_obstacle_error_jacobians(sdf, rng, dim):
    """Interval factor (support state + 4 interpolated points, two spheres) near the disc, both sides of ε."""
    tau, coef = check_coefficients(1.0, 4)
    off = np.array([[0.0, 0.0], [0.15, 0.05]])
    rad = np.array([0.2, 0.1])
    for _ in range(5):
        x0 = np.concatenate([[1.1 + rng.uniform(0, 0.2), 1.2 + rng.uniform(0, 0.3)], rng.normal(size=dim - 2),
                             [0.6, 0.5], rng.normal(size=dim - 2) * 0.1])
        x1 = np.concatenate([[1.9 + rng.uniform(0, 0.2), 1.2 + rng.uniform(0, 0.2)], rng.normal(size=dim - 2),
                             [0.4, 0.3], rng.normal(size=dim - 2) * 0.1])
        x0 = np.concatenate([x0[:dim], x0[dim:]])
        e, J0, J1 = obstacle_error(x0, x1, coef, sdf, off, rad, 0.3)
        assert e.shape == (5, 2) and np.all(e >= 0) and np.any(e > 0)
        D = 2 * dim
        np.testing.assert_allclose(J0.reshape(-1, D), fd_jacobian(lambda y: obstacle_error(y, x1, coef, sdf, off, rad, 0.3)[0], x0),
                                   atol=FD_JACOBIAN)
        np.testing.assert_allclose(J1.reshape(-1, D), fd_jacobian(lambda y: obstacle_error(x0, y, coef, sdf, off, rad, 0.3)[0], x1),
                                   atol=FD_JACOBIAN)


def test_obstacle_error_far_away_is_zero_and_points_are_gp_interpolated(sdf):
    tau, coef = check_coefficients(2.0, 3)
    x0, x1 = np.array([0.3, 0.3, 0.1, 0.0]), np.array([0.5, 0.3, 0.1, 0.0])
    e, J0, J1 = obstacle_error(x0, x1, coef, sdf, np.zeros((1, 2)), np.array([0.1]), 0.2)
    np.testing.assert_array_equal(e, 0)
    np.testing.assert_array_equal(J0, 0)
    # the check positions are Λ/Ψ interpolations
    from planner.factors.obstacle import interpolate_positions
    lam, psi = gp.interpolation(2.0, tau, 1.0, dim=2)
    np.testing.assert_allclose(interpolate_positions(x0, x1, coef), (lam @ x0 + psi @ x1)[:, :2], atol=EXACT)


def test_separation_jacobians(rng):
    tau, coef = check_coefficients(0.8, 3)
    for _ in range(5):
        xa0, xa1 = np.array([0.0, 0.0, 0.2, 0.1]) + rng.normal(size=4) * 0.05, np.array([0.2, 0.1, 0.2, 0.1]) + rng.normal(size=4) * 0.05
        xb0, xb1 = np.array([0.25, 0.1, 0.0, 0.1]) + rng.normal(size=4) * 0.05, np.array([0.3, 0.2, 0.1, 0.0]) + rng.normal(size=4) * 0.05
        args = [xa0, xa1, xb0, xb1]
        e, Js = separation_error(*args, coef, 0.3, 0.1)
        assert np.any(e > 0)
        for i in range(4):
            def f(y, i=i):
                a = list(args)
                a[i] = y
                return separation_error(*a, coef, 0.3, 0.1)[0]
            np.testing.assert_allclose(Js[i], fd_jacobian(f, args[i]), atol=FD_JACOBIAN)


def test_separation_coincident_centres_pushes_along_x():
    _, coef = check_coefficients(1.0, 0)
    x = np.array([1.0, 1.0, 0.0, 0.0])
    e, (Ja0, _, Jb0, _) = separation_error(x, x, x, x, coef, 0.2, 0.1)
    assert e[0] == pytest.approx(0.3)
    np.testing.assert_allclose(Ja0[0], [-1.0, 0, 0, 0])
    np.testing.assert_allclose(Jb0[0], [1.0, 0, 0, 0])


def test_velocity_limit(rng):
    x = np.array([0.0, 0.0, 0.3, 0.4])
    e, (J,) = velocity_limit_error(x, 0.2)
    assert e[0] == pytest.approx(0.3)
    np.testing.assert_allclose(J, fd_jacobian(lambda y: velocity_limit_error(y, 0.2)[0], x), atol=FD_JACOBIAN)
    e, (J,) = velocity_limit_error(np.array([0.0, 0.0, 0.1, 0.0]), 0.2)
    assert e[0] == 0 and not J.any()


def test_custom_wrapper_whitens_like_gtsam():
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 0.5)
    f = custom(noise, [7], lambda x, jac: (x[:2] - 1.0, [np.eye(2, 4) if jac else None]))
    v = _values({7: [2.0, 3.0, 0.0, 0.0]})
    assert f.error(v) == pytest.approx(0.5 * ((1 / 0.5) ** 2 + (2 / 0.5) ** 2))


# ------------------------------------------------------------------ whole graphs: the three factor modes
@pytest.fixture(scope="module")
def modes_graphs():
    sdf = blob_world().sdf(0.1)
    out = {}
    for mode, group in (("batched", None), ("batched1", 1), ("batched3", 3), ("interval", None), ("naive", None)):
        pr = two_leaders(sdf, n_support=8, check_inter=3, factor_mode=mode.rstrip("13"), total_time=20.0, v_max=0.3,
                         slice_intervals=group)
        T, _ = horizon(pr)
        out[mode] = build_graph(pr, pr.params, total_time=T)
    return out


def _perturbed(built, rng, scale=0.3):
    v = gtsam.Values()
    L = built.layout
    X = gtsam.utilities.extractVectors(built.initial, K.STATE_CHAR).reshape(L.n_agents, L.n_support, L.D)
    X = X + rng.normal(size=X.shape) * scale
    for a in range(L.n_agents):
        for k in range(L.n_support):
            v.insert(int(L.keys[a, k]), X[a, k])
    return v


def test_factor_modes_give_the_same_cost_and_gradient(modes_graphs, rng):
    """batched (one shared vectorised evaluation) == interval == naive per-point factors (speed limits active)."""
    assert modes_graphs["batched"].batch.vel_agent.tolist() == [0, 1]
    for _ in range(3):
        v = _perturbed(modes_graphs["batched"], rng)
        errs = {m: b.graph.error(v) for m, b in modes_graphs.items()}
        assert errs["batched"] > 0
        assert errs["interval"] == pytest.approx(errs["batched"], rel=1e-10)
        assert errs["naive"] == pytest.approx(errs["batched"], rel=1e-10)
        assert errs["batched1"] == pytest.approx(errs["batched"], rel=1e-10)
        assert errs["batched3"] == pytest.approx(errs["batched"], rel=1e-10)
        H = {m: b.graph.linearize(v).hessian() for m, b in modes_graphs.items()}
        # same ordering of variables (keys sorted) in all three
        for m in ("batched1", "batched3", "interval", "naive"):  # 7 intervals: groups of 7, 1×7, 3+3+1
            np.testing.assert_allclose(H[m][0], H["batched"][0], rtol=1e-9, atol=1e-6)
            np.testing.assert_allclose(H[m][1], H["batched"][1], rtol=1e-9, atol=1e-6)


def test_batched_cache_is_order_independent(modes_graphs, rng):
    """Alternating evaluations at two different points never serve stale slices."""
    b = modes_graphs["batched3"]
    ref = modes_graphs["interval"]
    v1, v2 = _perturbed(b, rng), _perturbed(b, rng)
    for v in (v1, v2, v1, v1, v2):
        assert b.graph.error(v) == pytest.approx(ref.graph.error(v), rel=1e-10)
    # single factors in reverse order, alternating values
    n = b.graph.size()
    for i in reversed(range(n)):
        f = b.graph.at(i)
        for v in (v1, v2):
            assert np.isfinite(f.error(v))
    assert b.graph.error(v2) == pytest.approx(ref.graph.error(v2), rel=1e-10)
