"""Heading-aware references (controllers.reference.UnicycleReference, sample_heading) and the 2WMR TSMC's
heading-aware law (SPEC §3.4 θ_d, ω_d given): turns on the spot are followed, nothing changes without them."""
import math

import numpy as np
import pytest

from controllers.errors import ControllerValueError, ReferenceValueError
from controllers.graph import CommGraph
from controllers.models import AgentConfig
from controllers.reference import (HeadingReference, LineReference, PointReference, Reference, UnicycleReference,
                                   sample_heading)
from controllers.simulate import SimConfig, Simulation, Team
from controllers.sliding_mode import GroundTSMCParams, ground_tsmc, ground_tsmc_complex, make_controller
from tests.tolerances import EXACT, FD_JACOBIAN

DT = 0.02
# A robot that starts on a unicycle reference whose nodes lie on the control grid executes its controls
# exactly (same exact-arc plant): what remains is rounding and the IPOPT-free analytic nodes' own rounding.
# Observed ≤ 1e-9 m; 1e-6 m leaves room for platform differences and still fails for any real lag.
ON_GRID_TRACK_M = 1e-6
# The velocity-only reading of the same turn-then-drive reference lags by the whole turn: observed 0.19 m max.
# 0.05 m says "it lags a lot" without depending on the TSMC's gains.
VELOCITY_ONLY_LAG_M = 0.05
# Starting 0.1 m beside a reference that first turns on the spot: the bearing term pulls the robot in while the
# heading term follows the turn; after 20 s the error is observed at 0.2 mm; 5 mm bounds "converged".
CONVERGED_M = 5e-3


def turn_then_drive(theta0=0.0, turn=math.pi, t_turn=2.0, speed=0.15, t_drive=10.0, dt=DT, start=(0.0, 0.0)):
    """Turn on the spot by ``turn`` over ``t_turn`` seconds, then drive straight at ``speed`` for ``t_drive``;
    nodes every 5 control periods (node times m·dt, as a refinement with control_period_s = dt gives)."""
    n1, n2 = int(round(t_turn / dt)), int(round(t_drive / dt))
    m = np.arange(0, n1 + n2 + 1, 5)
    if m[-1] != n1 + n2:
        m = np.append(m, n1 + n2)
    t = m * dt
    w = np.where(m < n1, turn / t_turn, 0.0)
    v = np.where((m >= n1) & (m < n1 + n2), speed, 0.0)
    th = theta0 + np.minimum(m, n1) * dt * turn / t_turn
    d = np.maximum(m - n1, 0) * dt * speed
    x, y = start[0] + d * np.cos(theta0 + turn), start[1] + d * np.sin(theta0 + turn)
    return UnicycleReference(t=t, x=x, y=y, theta=th, v=v, omega=w)


class VelocityOnly:
    """The same reference without sample_heading (what every reference looked like to the TSMC before)."""

    def __init__(self, ref):
        self.ref, self.end_time = ref, getattr(ref, "end_time", math.inf)

    def sample_many(self, ts):
        return self.ref.sample_many(ts)

    def sample(self, t):
        return self.ref.sample(t)


def one_robot(start, ref, t_max, **cfg):
    agent = AgentConfig(id="r1", type="burger", start=start, v_max=0.22, omega_max=1.8)
    team = Team(agents=(agent,), graph=CommGraph.complete(("r1",), ("r1",)))
    conf = SimConfig(dt=DT, t_max=t_max, **{"goal_tolerance": 0.02, "stop_on_goal": False, **cfg})
    return Simulation(team, make_controller("tsmc"), ref, config=conf)


# --------------------------------------------------------------------------- the reference
def test_unicycle_reference_is_consistent():
    ref = turn_then_drive(theta0=0.3, turn=2.0, t_turn=1.0, speed=0.2, t_drive=3.0)
    assert isinstance(ref, Reference) and isinstance(ref, HeadingReference)
    assert not isinstance(LineReference.along((0, 0), 0.0, 0.1), HeadingReference)
    h = 1e-6
    for t in (0.31, 0.77, 1.43, 2.9, 3.7):  # inside intervals: velocity and ω are the derivatives
        (p0, v0, a0), (pp, vp, _), (pm, vm, _) = ref.sample(t), ref.sample(t + h), ref.sample(t - h)
        assert np.allclose((pp - pm) / (2 * h), v0, atol=FD_JACOBIAN)
        assert np.allclose((vp - vm) / (2 * h), a0, atol=FD_JACOBIAN)
        th, w = sample_heading(ref, np.array([t - h, t, t + h]))
        assert (th[2] - th[0]) / (2 * h) == pytest.approx(w[1], abs=FD_JACOBIAN)
        if np.hypot(*v0) > 0:
            assert math.atan2(v0[1], v0[0]) == pytest.approx(math.remainder(th[1], 2 * math.pi), abs=EXACT)
    # the turn on the spot: no velocity, a turn rate; the nodes are reproduced exactly
    P, V, _ = ref.sample_many(ref.t)
    np.testing.assert_allclose(P, np.column_stack([ref.x, ref.y]), atol=EXACT)
    th, w = ref.sample_heading(np.array([0.5]))
    assert w[0] == pytest.approx(2.0) and np.all(ref.sample(0.5)[1] == 0.0)
    # before the start and from the end on: at rest at the first / last pose
    th, w = ref.sample_heading(np.array([-1.0, ref.end_time, ref.end_time + 5.0]))
    assert th[0] == pytest.approx(0.3) and th[1] == pytest.approx(ref.theta[-1]) and np.all(w == 0)
    p, v, a = ref.sample(ref.end_time + 1.0)
    assert np.allclose(p, [ref.x[-1], ref.y[-1]]) and np.all(v == 0) and np.all(a == 0)
    # a time a rounding error short of a node counts as the node
    k = 7
    assert ref.sample(ref.t[k] - 1e-12)[1] == pytest.approx(ref.sample(ref.t[k])[1], abs=EXACT)
    assert UnicycleReference.from_dict({"t": ref.t, "x": ref.x, "y": ref.y, "theta": ref.theta, "v": ref.v,
                                        "omega": ref.omega, "status": "SUCCEEDED"}).end_time == ref.end_time


def test_unicycle_reference_rejects_bad_input():
    good = dict(t=[0, 1], x=[0, 0], y=[0, 0], theta=[0, 0], v=[0, 0], omega=[0, 0])
    with pytest.raises(ReferenceValueError, match="strictly increasing"):
        UnicycleReference(**{**good, "t": [1, 0]})
    with pytest.raises(ReferenceValueError, match="theta must be 2 finite"):
        UnicycleReference(**{**good, "theta": [0, float("nan")]})
    with pytest.raises(ReferenceValueError, match="omega must be 2"):
        UnicycleReference(**{**good, "omega": [0]})
    with pytest.raises(ReferenceValueError, match="missing"):
        UnicycleReference.from_dict({k: v for k, v in good.items() if k != "v"})


def test_sample_heading_helper():
    assert sample_heading(PointReference(point=(0, 0)), np.zeros(3)) is None

    class Bad:
        def sample(self, t):
            return np.zeros(2), np.zeros(2), np.zeros(2)

        def sample_heading(self, ts):
            return np.zeros(len(ts) + 1), np.zeros(len(ts))

    with pytest.raises(ReferenceValueError, match="shape"):
        sample_heading(Bad(), np.zeros(3))
    Bad.sample_heading = lambda self, ts: (np.full(len(ts), np.inf), np.zeros(len(ts)))
    with pytest.raises(ReferenceValueError, match="non-finite heading"):
        sample_heading(Bad(), np.zeros(3))


# --------------------------------------------------------------------------- the law
def test_heading_law_on_the_reference_turns_with_it():
    """On the reference point during a turn on the spot: v = 0 and ω = ω_d exactly (s_α = 0); with a heading
    error the reaching law adds η sat(s) + k s (w = 0 there: the bearing term is off)."""
    prm = GroundTSMCParams()
    pose = np.array([[1.0, 2.0, 0.4]])
    z = np.zeros((1, 2))
    v, w, s, xe, ye = ground_tsmc(pose, [0.0], pose[:, :2], z, z, prm, theta_d=[0.4], omega_d=[1.3])
    assert v[0] == 0.0 and w[0] == pytest.approx(1.3, abs=1e-12) and abs(s[0]) < 1e-15  # e^{iθ} rounding
    v, w, s, *_ = ground_tsmc(pose, [0.0], pose[:, :2], z, z, prm, theta_d=[0.6], omega_d=[1.3])
    assert s[0] == pytest.approx(0.2)
    assert w[0] == pytest.approx(1.3 + prm.eta * 0.2 / (0.2 + prm.beta) + prm.k_alpha * 0.2)
    # without θ_d the same point at rest asks for nothing (the turn is invisible): the reason for this law
    v, w, *_ = ground_tsmc(pose, [0.0], pose[:, :2], z, z, prm)
    assert v[0] == 0.0 and w[0] == 0.0


def test_heading_law_reaching_condition_and_scalar_broadcast():
    """Far from the point (w ≈ 1, ẇ ≈ 0) the law makes ṡ_α = -η sat(s) - k s (finite difference of s_α along the
    closed loop over a tiny step, with the robot's speed equal to the commanded one), and scalar θ_d, ω_d
    broadcast over robots."""
    prm = GroundTSMCParams()
    rng = np.random.default_rng(3)
    k = 5
    pos = rng.uniform(-1, 1, k) + 1j * rng.uniform(-1, 1, k)
    h = np.exp(1j * rng.uniform(-3, 3, k))
    pd = np.full(k, 20.0 + 15.0j)
    vd = np.zeros(k, complex)
    hd, wd = np.exp(1j * 0.7), 0.3
    v, _, _, _ = ground_tsmc_complex(pos, h, np.zeros(k), pd, vd, vd, prm, heading_d=hd, omega_d=wd)
    v, w, s, _ = ground_tsmc_complex(pos, h, v, pd, vd, vd, prm, heading_d=hd, omega_d=wd)  # v does not use v_now
    assert v.shape == w.shape == s.shape == (k,)
    dt = 1e-6
    pos2 = pos + v * dt * h * np.exp(0.5j * w * dt)
    h2 = h * np.exp(1j * w * dt)
    _, _, s2, _ = ground_tsmc_complex(pos2, h2, v, pd, vd, vd, prm, heading_d=hd * np.exp(1j * wd * dt),
                                      omega_d=wd)
    want = -s * (prm.eta / (np.abs(s) + prm.beta) + prm.k_alpha)
    np.testing.assert_allclose((s2 - s) / dt, want, rtol=1e-3)


def test_heading_arguments_go_together():
    z = np.zeros(1, complex)
    with pytest.raises(ControllerValueError, match="both"):
        ground_tsmc_complex(z, z + 1, np.zeros(1), z, z, z, GroundTSMCParams(), heading_d=z + 1)
    with pytest.raises(ControllerValueError, match="both"):
        ground_tsmc(np.zeros((1, 3)), [0.0], np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2)),
                    GroundTSMCParams(), omega_d=[0.0])


# --------------------------------------------------------------------------- closed loop
def test_turn_on_the_spot_is_followed_in_the_simulator():
    """The simulator hands a HeadingReference's θ_d, ω_d to the TSMC: from the reference's start pose the robot
    turns with it and drives its line exactly; the same reference read from its velocity alone lags the turn."""
    ref = turn_then_drive()
    res = one_robot((0.0, 0.0, 0.0), ref, ref.end_time + 2.0).run()
    P = res.positions[:, 0]
    e = np.hypot(*(P - ref.sample_many(res.times)[0]).T)
    assert e.max() < ON_GRID_TRACK_M
    th, _ = ref.sample_heading(res.times)
    assert np.abs(np.angle(np.exp(1j * (res.headings[:, 0] - th)))).max() < 1e-6
    old = one_robot((0.0, 0.0, 0.0), VelocityOnly(ref), ref.end_time + 2.0).run()
    e_old = np.hypot(*(old.positions[:, 0] - ref.sample_many(old.times)[0]).T)
    assert e_old.max() > VELOCITY_ONLY_LAG_M


def test_recorded_sliding_variable_is_the_heading_law():
    ref = turn_then_drive()
    sim = one_robot((0.05, -0.05, 0.3), ref, 4.0)
    res = sim.run()
    k = 60  # a step inside the turn
    t = res.times[k]
    p, _, _ = ref.sample(t)
    th, w = ref.sample_heading(np.array([t]))
    pose = np.array([[res.positions[k, 0, 0], res.positions[k, 0, 1], res.headings[k, 0]]])
    v_prev = res.commands[k - 1, 0, 0]
    p_ref, v_ref, a_ref = ref.sample(t)
    _, _, s, xe, _ = ground_tsmc(pose, [v_prev], p_ref[None], v_ref[None], a_ref[None], sim.controller.ground,
                                 theta_d=th, omega_d=w)
    assert res.sliding[k, 0, 0] == pytest.approx(s[0], abs=1e-9)
    assert res.sliding[k, 0, 1] == pytest.approx(xe[0], abs=1e-9)


def test_offset_start_converges_and_stops_at_the_final_pose():
    """0.1 m beside the reference and 0.5 rad off: the robot converges onto it, then stops at its final pose with
    its final heading (the reference's heading holds at rest; no circling)."""
    ref = turn_then_drive(theta0=0.5, turn=-2.5, t_turn=2.0, speed=0.15, t_drive=15.0)
    res = one_robot((0.0, 0.1, 1.0), ref, ref.end_time + 10.0, stop_on_goal=True).run()
    P = res.positions[:, 0]
    e = np.hypot(*(P - ref.sample_many(res.times)[0]).T)
    late = (res.times > 12.0) & (res.times < ref.end_time)
    assert e[late].max() < CONVERGED_M
    assert res.status == "goal"
    assert abs(math.remainder(res.headings[-1, 0] - ref.theta[-1], 2 * math.pi)) < 0.05
    assert res.metrics.collisions == 0


def test_line_reference_runs_are_unchanged_by_the_heading_path():
    """A reference without sample_heading runs the old law: wrapping a line reference (no heading either way)
    changes nothing, bit for bit."""
    line = LineReference.along((0.0, 0.0), math.pi / 4, 0.15)
    a = one_robot((0.0, -0.2, 0.0), line, 30.0).run()
    b = one_robot((0.0, -0.2, 0.0), VelocityOnly(line), 30.0).run()
    np.testing.assert_array_equal(a.positions, b.positions)
    assert np.hypot(*(a.positions[-1, 0] - line.sample(30.0)[0])) < 0.01
