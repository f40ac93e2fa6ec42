"""controllers.sliding_mode: parameters, bounded finite outputs (hypothesis), |s| decreasing in closed loop."""
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from controllers.errors import ControllerValueError
from controllers.graph import CommGraph
from controllers.models import AgentConfig, QuadrotorModel
from controllers.reference import LineReference, PointReference
from controllers.simulate import SimConfig, Simulation, Team
from controllers.sliding_mode import (GroundSMCParams, GroundTSMCParams, QuadSMCParams, QuadTSMCParams, ground_smc,
                                      ground_tsmc, make_controller, quad_smc, quad_tsmc)
from tests.tolerances import EXACT

MODEL = QuadrotorModel()
big = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
# errors: exactly zero, tiny (inside the regularisation / boundary layer), moderate, huge
err = st.one_of(st.just(0.0), st.floats(-1e-4, 1e-4), st.floats(-10, 10), big)


def arr(elem, shape):
    return st.lists(elem, min_size=int(np.prod(shape)), max_size=int(np.prod(shape))).map(
        lambda v: np.array(v, dtype=float).reshape(shape))


def test_thesis_defaults_and_validation():
    q, t = QuadSMCParams(), QuadTSMCParams()
    assert (q.eta, q.beta, q.lambda0, q.lambda1) == (0.1, 0.001, 1.0, 1.0)
    assert (t.eta, t.beta, t.c1, t.c2, t.c3, t.q, t.p) == (0.1, 0.001, 1.0, 1.0, 1.0, 5, 7)
    assert GroundSMCParams().L == 0.1 and GroundTSMCParams().eta == 0.1
    with pytest.raises(ControllerValueError, match="odd"):
        QuadTSMCParams(q=4, p=7)
    with pytest.raises(ControllerValueError, match="q < p|odd"):
        GroundTSMCParams(q=9, p=7)
    with pytest.raises(ValueError, match="eta"):
        QuadSMCParams(eta=0.0)
    with pytest.raises(ControllerValueError, match="beta"):
        GroundSMCParams(beta=float("nan"))


def test_make_controller_overrides():
    c = make_controller("tsmc", {"eta": 0.2, "quad_k": 0.05, "ground_lam": 2.0})
    assert c.quad.eta == 0.2 and c.ground.eta == 0.2 and c.quad.k == 0.05 and c.ground.lam == 2.0
    with pytest.raises(ControllerValueError, match="unknown tsmc controller parameter 'lambda0'"):
        make_controller("tsmc", {"lambda0": 1.0})
    with pytest.raises(ControllerValueError):
        make_controller("smc", {"eta": -1})
    with pytest.raises(ControllerValueError, match="smc, tsmc"):
        make_controller("pid")


def test_tsmc_terminal_term_is_regular_and_its_slope_exact():
    """σ(e) = e (e² + ε²)^((r-1)/2): ≈ sig(e)^r away from 0, finite slope ε^(r-1) at 0, and the law uses its exact
    derivative (checked through s and u: u must cancel ds/dt = σ'(e_p) e_v + ...)."""
    p = QuadTSMCParams()
    r = p.q / p.p
    z = np.zeros((1, 2))
    one = np.array([1.0])
    e = np.array([[10 * p.eps, -0.3]])
    _, s = quad_tsmc(e, z, z, z, one, z, p, MODEL)
    assert np.allclose(s, e + np.sign(e) * np.abs(e) ** r, rtol=2e-3)  # within 0.15 % of sig(e)^r at 10 ε
    _, s0 = quad_tsmc(z, z, z, z, one, z, p, MODEL)
    assert np.all(s0 == 0)
    h = 1e-9
    reach = lambda x: p.eta * x / (abs(x) + p.beta)  # noqa: E731  (k = 0)
    ev = np.array([[1.0, 0.0]])
    for e0 in (0.0, 0.3 * p.eps, p.eps, 4.0):
        ep = np.array([[e0, 0.0]])
        sp = quad_tsmc(ep + [[h, 0]], z, z, z, one, z, p, MODEL)[1][0, 0]
        sm = quad_tsmc(ep - [[h, 0]], z, z, z, one, z, p, MODEL)[1][0, 0]
        slope_fd = (sp - sm) / (2 * h) - p.c1  # dσ/de by finite differences of the surface
        u1, s1 = quad_tsmc(ep, ev, z, z, one, z, p, MODEL)
        u0, s0 = quad_tsmc(ep, z, z, z, one, z, p, MODEL)
        # γ c_B Δu = -(reach(s1) - reach(s0)) - (c1 + c3 σ') · 1: the slope the law used
        slope_law = (-(u1[0, 0] - u0[0, 0]) * MODEL.c_B - (reach(s1[0, 0]) - reach(s0[0, 0])) - p.c1) / p.c3
        assert abs(slope_fd - slope_law) < 1e-4 * max(1.0, abs(slope_fd)), (e0, slope_fd, slope_law)
        assert slope_fd <= p.eps ** (r - 1) * (1 + 1e-6)


@settings(max_examples=300, deadline=None)
@given(ep=arr(err, (4, 2)), ev=arr(err, (4, 2)), eth=arr(err, (4, 2)), th=arr(st.floats(-0.5, 0.5), (4, 2)),
       ff=arr(st.floats(-10, 10), (4, 2)), gamma=arr(st.sampled_from([1.0, 2.0, 3.0]), (4,)))
def test_quadrotor_laws_finite_and_bounded(ep, ev, eth, th, ff, gamma):
    g, cB, cA = MODEL.g, MODEL.c_B, MODEL.c_A
    G = gamma[:, None] * cB
    p = QuadSMCParams()
    u, s = quad_smc(ep, ev, eth, th, gamma, ff, p, MODEL)
    assert np.all(np.isfinite(u)) and np.all(np.isfinite(s))
    bound = (p.eta + p.lambda1 * g * np.abs(eth) + p.lambda0 * np.abs(ev)) / (g * G) + np.abs(ff) / G + abs(cA / cB) * np.abs(th)
    assert np.all(np.abs(u) <= bound * (1 + 1e-9) + 1e-12)
    t = QuadTSMCParams()
    u, s = quad_tsmc(ep, ev, eth, th, gamma, ff, t, MODEL)
    assert np.all(np.isfinite(u)) and np.all(np.isfinite(s))
    r = t.q / t.p
    slope = t.eps ** (r - 1)  # the regularised terminal term's largest slope (at e = 0)
    bound = (t.eta + (t.c1 + t.c3 * slope) * np.abs(ev) + t.c2 * g * np.abs(eth) + np.abs(ff)) / G + abs(cA / cB) * np.abs(th)
    assert np.all(np.abs(u) <= bound * (1 + 1e-9) + 1e-12)


def test_quadrotor_laws_at_zero_error_hold_attitude_feedforward():
    z = np.zeros((2, 2))
    th = np.array([[0.1, -0.05], [0.0, 0.02]])
    for law, p in ((quad_smc, QuadSMCParams()), (quad_tsmc, QuadTSMCParams())):
        u, s = law(z, z, z, th, np.array([1.0, 2.0]), z, p, MODEL)
        assert np.all(s == 0)
        assert np.allclose(u, -MODEL.c_A / MODEL.c_B * th, atol=EXACT)  # θ̇ = 0: hold the attitude error at 0


@settings(max_examples=300, deadline=None)
@given(xy=arr(big, (3, 2)), th=arr(st.floats(-10, 10), (3,)), pd=arr(err, (3, 2)), vd=arr(err, (3, 2)),
       ad=arr(err, (3, 2)), vnow=arr(st.floats(-0.3, 0.3), (3,)), same=st.booleans())
def test_ground_laws_finite_and_bounded(xy, th, pd, vd, ad, vnow, same):
    poses = np.column_stack([xy, th])
    p_d = poses[:, :2].copy() if same else xy + pd  # includes 'at the goal' exactly
    prm = GroundTSMCParams()
    v, w, s, xe, ye = ground_tsmc(poses, vnow, p_d, vd, ad, prm)
    for a in (v, w, s, xe, ye):
        assert np.all(np.isfinite(a))
    rv = np.hypot(*(vd + prm.lookahead * ad).T) + np.abs(vnow)
    mu_wd = np.hypot(*ad.T) / (2 * prm.v0)
    wb = rv / (2 * prm.goal_radius)
    smax = math.pi + (1 + prm.lam) * 2 * math.pi
    wbound = (mu_wd + (1 + prm.lam) * wb + prm.eta + prm.k_alpha * smax) / (1 + prm.lam)
    assert np.all(np.abs(w) <= wbound * (1 + 1e-9) + 1e-12)
    assert np.all(np.abs(s) <= smax + 1e-9)
    r = prm.q / prm.p
    assert np.all(np.abs(v) <= np.hypot(*vd.T) + prm.k1 * np.abs(xe) + prm.k2 * np.abs(xe) ** r + 1e-9)
    assert np.all(v >= 0)  # no reversing by default
    gp = GroundSMCParams()
    gam = np.array([1.0, 2.0, 3.0])
    v, w, s, u = ground_smc(pd, vd, gam, poses, gp)
    assert np.all(np.isfinite(v)) and np.all(np.isfinite(w))
    assert np.all(np.abs(u) <= (np.abs(vd) + gp.eta) / gam[:, None] + 1e-9)


# ------------------------------------------------------------------ closed loop: |s| decreases
def _one_agent(kind, start, ref, controller, dt, steps, z=1.0):
    a = AgentConfig(id="a", type=kind, start=start, z=z)
    team = Team(agents=(a,), graph=CommGraph.independent(("a",)))
    sim = Simulation(team, controller, ref, config=SimConfig(dt=dt, t_max=dt * steps, stop_on_goal=False))
    return sim.run()


def _assert_decreasing(s, layer):
    """|s_{k+1}| < |s_k| wherever |s_k| is outside the boundary layer (per column)."""
    a = np.abs(s)
    out = a[:-1] > layer
    assert np.all(a[1:][out] < a[:-1][out]), np.max((a[1:] - a[:-1])[out])


@settings(max_examples=60, deadline=None)
@given(p=arr(st.floats(-50, 50), (2,)), v=arr(st.floats(-2, 2), (2,)), th=arr(st.floats(-0.15, 0.15), (2,)),
       moving=st.booleans(), ctrl=st.sampled_from(["smc", "tsmc"]))
def test_quadrotor_sliding_variable_decreases(p, v, th, moving, ctrl):
    ref = LineReference.along((1.0, -2.0), 0.7, 0.3) if moving else PointReference(point=(1.0, -2.0))
    a = AgentConfig(id="a", type="crazyflie", start=(p[0], p[1], 0.0), z=1.0)
    team = Team(agents=(a,), graph=CommGraph.independent(("a",)))
    sim = Simulation(team, ctrl, ref, config=SimConfig(dt=1e-3, t_max=0.05, stop_on_goal=False))
    sim.Xq[0, 1] = v  # initial velocity and attitude (state lives in the simulator's arrays)
    sim.Xq[0, 2] = th
    res = sim.run()
    s = res.sliding[:, 0, :].copy()
    if ctrl == "tsmc":
        # The law makes ṡ = −η sat(s) in continuous time; the zero-order hold keeps u fixed over a step while
        # the terminal term's slope σ'(e_p) keeps changing.  The per-step error in ṡ is about
        # c3 |σ''(e_p)| ė_p² dt, so the discrete-time boundary layer of TSMC is where that exceeds the
        # reaching rate (here taken as η/2), plus where e_p crosses the regularised core (|e_p| < ε) within
        # a step.  σ(e) ≈ sig(e)^r for |e| ≫ ε, so |σ''| ≈ r (1 − r) |e|^(r − 2).
        qp = sim.controller.quad
        r = qp.q / qp.p
        vl_v = np.array([ref.sample(t)[1] for t in res.times])
        ep, ev = res.local_errors[:, 0], res.velocities[:, 0] - vl_v
        curv = r * (1 - r) * np.maximum(np.abs(ep), qp.eps) ** (r - 2)
        steep = (np.abs(ep) < 2 * (qp.eps + np.abs(ev) * sim.config.dt)) \
            | (qp.c3 * curv * ev ** 2 * sim.config.dt > 0.5 * qp.eta)
        s[steep] = 0.0
        s[1:][steep[:-1]] = 0.0
    _assert_decreasing(s, layer=10 * sim.controller.quad.beta)


@settings(max_examples=40, deadline=None)
@given(start=arr(st.floats(-5, 5), (2,)), th=st.floats(-math.pi, math.pi), goal=arr(st.floats(-5, 5), (2,)))
def test_ground_smc_sliding_variable_decreases(start, th, goal):
    assume(np.hypot(*(goal - start)) > 0.5)
    res = _one_agent("burger", (start[0], start[1], th), PointReference(point=goal), "smc", 1e-3, 200, z=0.0)
    _assert_decreasing(res.sliding[:, 0, :], layer=10 * GroundSMCParams().beta)


@settings(max_examples=40, deadline=None)
@given(start=arr(st.floats(-5, 5), (2,)), th=st.floats(-math.pi, math.pi), goal=arr(st.floats(-5, 5), (2,)))
def test_ground_tsmc_angular_surface_decreases(start, th, goal):
    assume(np.hypot(*(goal - start)) > 1.0)
    res = _one_agent("burger", (start[0], start[1], th), PointReference(point=goal), "tsmc", 1e-3, 300, z=0.0)
    s = res.sliding[1:, 0, 0:1]  # from the second step on, the robot's speed is its own last command
    _assert_decreasing(s, layer=10 * GroundTSMCParams().beta)
