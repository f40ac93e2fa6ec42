"""A replanned generation of a refined (unicycle) plan (server.refined_splice): the old nodes to the switch, the
GP replan in held-control form after it, sampled as the trackers sample it (server.tracker.plan.PlanTrack)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from planner.trajectory import Trajectory
from server.refined_splice import node_period, refined_splice, refined_state
from server.schema import AgentTrajectory
from server.tracker.clock import TeamClock
from server.tracker.plan import PlanTrack

V, W, DT = 0.2, 0.15, 0.1  # [m/s, rad/s, s] the old plan: a constant-curvature arc, nodes every 0.1 s


def _arc_message(T: float = 20.0) -> AgentTrajectory:
    t = np.arange(0.0, T + 1e-9, DT)
    th = W * t
    x, y = V / W * np.sin(th), V / W * (1.0 - np.cos(th))  # exact arcs of the held (V, W)
    return AgentTrajectory(team="t", agent="r1", plan_id="p", planner_id="q", stamp=100.0, t0=0.0, t=tuple(t),
                           x=tuple(x), y=tuple(y), vx=tuple(V * np.cos(th)), vy=tuple(V * np.sin(th)),
                           theta=tuple(th), omega=(W,) * len(t))


def _gp_from(p0, v0, t_s: float, T: float = 20.0) -> Trajectory:
    """A GP trajectory from (p0, v0) at t_s bending the other way and coming to rest at T (support every 0.8 s)."""
    t = np.linspace(t_s, T, 18)
    u = (t - t_s) / (T - t_s)
    s = u - u ** 2 * (1 - u) - u ** 3 * 0.5                       # arc-length shape: starts at speed 1 (× T - t_s)
    L = float(np.hypot(*v0)) * (T - t_s)
    d = np.asarray(v0) / np.hypot(*v0)
    n = np.array([-d[1], d[0]])
    P = p0[None] + (L * s)[:, None] * d[None] - (0.8 * u ** 2 * (1 - u) ** 0)[:, None] * n[None]
    dsdu = 1 - (2 * u - 3 * u ** 2) - 1.5 * u ** 2
    Vv = ((L * dsdu)[:, None] * d[None] - (1.6 * u)[:, None] * n[None]) / (T - t_s)
    Vv[-1] = 0.0
    return Trajectory(agent_id="r1", times=t, states=np.column_stack([P, Vv]))


def _tracks(old, fields):
    new = AgentTrajectory(team="t", agent="r1", plan_id="p", planner_id="q", stamp=100.0, t0=0.0, generation=1,
                          switch_t=fields["t"][0], **fields)
    clock = TeamClock(epoch=0.0, scale=1.0)
    return PlanTrack.of(old, clock), PlanTrack.of(new, clock), new


def test_the_new_generation_equals_the_old_refined_one_to_the_switch_and_the_replan_after():
    """Before the switch the new generation samples exactly as the old (same nodes, 1e-12: the same arithmetic on
    the same numbers); at the switch the position is the old arc's (≤ 1e-9 m) and the velocity within the issue's
    1 cm/s (1.6 mm/s here); after it every node lies on the GP replan (1e-9 m) and between nodes the arcs stay
    within a·Δ²/8 + 0.1 mm of it: a held speed cannot follow the GP's acceleration a inside a node interval Δ
    (1.06 mm for this test's GP, whose acceleration reaches 0.85 m/s²; 0.84 mm observed), the 0.1 mm for the
    heading held over the interval; headings follow the GP velocity."""
    old = _arc_message()
    t_s = 7.35  # between two old nodes
    (xs, th_s) = refined_state(old, t_s)
    assert th_s == pytest.approx(W * t_s, abs=1e-12)
    gp = _gp_from(xs[:2], xs[2:], t_s)
    fields = refined_splice(old, gp, t_s)
    assert node_period(old) == pytest.approx(DT)
    o, n, msg = _tracks(old, fields)
    assert msg.t[:74] == old.t[:74] and min(t for t in msg.t if t >= t_s) == t_s
    for t in np.linspace(0.0, t_s - 1e-6, 200):
        assert np.allclose(o.sample(t), n.sample(t), atol=1e-12, rtol=0), t
    a, b = o.sample(t_s), n.sample(t_s)
    assert math.hypot(a[0] - b[0], a[1] - b[1]) <= 1e-9
    assert math.hypot(a[2] - b[2], a[3] - b[3]) <= 0.01
    assert abs(a[6] - b[6]) <= 1e-12  # the heading at the switch is the old one
    k0 = msg.t.index(t_s)
    P, Vg, _ = gp.sample(np.asarray(msg.t[k0 + 1:]))
    assert np.allclose(np.column_stack([msg.x[k0 + 1:], msg.y[k0 + 1:]]), P, atol=1e-9, rtol=0)
    tt = np.linspace(t_s, gp.times[-1] - 1e-6, 2000)
    Pg, _, Ag = gp.sample(tt)
    Pn = np.array([n.sample(t)[:2] for t in tt])
    a_max = float(np.max(np.hypot(Ag[:, 0], Ag[:, 1])))
    assert float(np.max(np.hypot(*(Pn - Pg).T))) <= a_max * DT ** 2 / 8 + 1e-4
    moving = np.hypot(Vg[:, 0], Vg[:, 1]) > 1e-3
    th_gp = np.arctan2(Vg[moving, 1], Vg[moving, 0])
    th_new = np.asarray(msg.theta[k0 + 1:])[moving]
    assert np.allclose(np.angle(np.exp(1j * (th_new - th_gp))), 0.0, atol=1e-9)
    assert n.sample(gp.times[-1] + 1.0)[:4] == pytest.approx((*P[-1], 0.0, 0.0), abs=1e-9)  # at rest at the end


def test_a_switch_on_an_old_node_and_bad_periods():
    """A switch exactly on an old node keeps the nodes before it (not the node itself, which the replan's first
    node replaces with the same pose); a non-positive period and a switch at or past the end are refused."""
    old = _arc_message()
    t_s = old.t[40]
    xs, _ = refined_state(old, t_s)
    gp = _gp_from(xs[:2], xs[2:], t_s)
    f = refined_splice(old, gp, t_s)
    assert f["t"][:40] == old.t[:40] and f["t"][40] == pytest.approx(t_s, abs=1e-12)
    assert (f["x"][40], f["y"][40]) == pytest.approx((old.x[40], old.y[40]), abs=1e-12)
    with pytest.raises(ValueError, match="period"):
        refined_splice(old, gp, t_s, period=0.0)
    with pytest.raises(ValueError, match="before the new trajectory's end"):
        refined_splice(old, gp, float(gp.times[-1]))
