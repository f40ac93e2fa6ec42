"""APF factors, invariances and the two formulations (SPEC §4)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from controllers.apf import (ApfParams, ApfValueError, LidarApf, ObstacleApf, evaluate_terms, heading_factor,
                             repulsion_magnitude, time_factor, velocity_factor)
from maps import Circle, Wall, World
from tests import tolerances as tol

ANG = np.arange(360) * math.pi / 180


def _scan_of_circle(pose, centre, radius, n_beams=360):
    """Exact ranges of a 360-beam scan from ``pose`` to one circle (inf = no hit)."""
    x, y, th = pose
    a = th + ANG[:n_beams]
    dx, dy = np.cos(a), np.sin(a)
    ox, oy = x - centre[0], y - centre[1]
    b = dx * ox + dy * oy
    c = ox * ox + oy * oy - radius * radius
    disc = b * b - c
    with np.errstate(invalid="ignore"):
        r = -b - np.sqrt(disc)
    return np.where((disc >= 0) & (r > 0), r, np.inf)


def _call(apf, t, pose, v, goal, ranges):
    return apf(t, np.asarray(pose, float)[None], np.array([v], float), np.asarray(goal, float)[None],
               None if ranges is None else np.asarray(ranges, float)[None])


# ------------------------------------------------------------------ factor bounds
@settings(max_examples=200, deadline=None)
@given(x=st.floats(-10, 10), h=st.floats(0, 3), c=st.floats(0, 1))
def test_heading_factor_bounds_and_symmetry(x, h, c):
    k = float(heading_factor(x, h, c))
    assert c - tol.EXACT <= k <= h + c + tol.EXACT
    assert float(heading_factor(-x, h, c)) == pytest.approx(k, abs=tol.EXACT)


@settings(max_examples=200, deadline=None)
@given(x=st.floats(0, math.pi), y=st.floats(0, math.pi), h=st.floats(0.01, 3), c=st.floats(0, 1))
def test_heading_factor_monotone_in_abs_angle(x, y, h, c):
    lo, hi = min(x, y), max(x, y)
    assert float(heading_factor(lo, h, c)) >= float(heading_factor(hi, h, c)) - tol.EXACT
    assert float(heading_factor(0.0, h, c)) == pytest.approx(h + c, abs=tol.EXACT)
    assert float(heading_factor(math.pi, h, c)) == pytest.approx(c, abs=tol.EXACT)


@settings(max_examples=200, deadline=None)
@given(t=st.floats(-5, 50), a=st.floats(0.01, 100), acc=st.floats(-100, 100), D=st.floats(0, 20))
def test_time_and_velocity_factor_bounds(t, a, acc, D):
    kt = float(time_factor(t, a))
    assert 0.0 <= kt <= 1.0
    if t >= 1.0 / a:
        assert kt == 1.0
    assert float(velocity_factor(acc, D)) >= 1.0
    assert float(velocity_factor(np.nan, D)) == 1.0


def test_repulsion_zero_outside_field_and_finite_in_contact():
    u = repulsion_magnitude(np.array([-0.5, 0.0, 0.2, 0.6, 0.61, np.inf, np.nan]), 0.6, 1.0, 0.01)
    assert np.all(np.isfinite(u))
    assert u[3] == 0 and u[4] == 0 and u[5] == 0 and u[6] == 0
    assert u[0] == u[1] == pytest.approx((1 / 0.01 - 1 / 0.6) ** 2)
    assert u[1] > u[2] > 0


# ------------------------------------------------------------------ reductions and invariances
def test_novel_with_all_factors_off_is_classic(rng):
    p = ApfParams()
    off = ApfParams(heading=False, time=False, velocity=False, shift=False)
    world = World(bounds=(-3, -3, 3, 3), primitives=(Circle(center=(1.0, 0.2), radius=0.5),
                                                     Wall(start=(-1, 1), end=(1, 1.2))))
    for cls, kw in ((LidarApf, {}), (ObstacleApf, {"world": world})):
        a, b = cls(off, method="novel", **kw), cls(p, method="classic", **kw)
        a.reset(1), b.reset(1)
        for k in range(6):
            t = 0.2 * k
            pose = (0.0 + 0.03 * k, 0.0, 0.1 * k)
            ranges = _scan_of_circle(pose, (1.0, 0.2), 0.5)
            ra, rb = _call(a, t, pose, 0.1, (3, 0), ranges), _call(b, t, pose, 0.1, (3, 0), ranges)
            np.testing.assert_allclose(ra, rb, atol=tol.EXACT)
            assert abs(ra[0][0]) > 0  # the obstacle is inside the field: the comparison is not vacuous


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_evaluate_terms_is_independent_of_term_order(seed):
    rng = np.random.default_rng(seed)
    T = 40
    d = rng.uniform(0.0, 0.8, (2, T))
    ang = rng.uniform(-math.pi, math.pi, (2, T))
    t_in = rng.uniform(0, 2, (2, T))
    acc = rng.normal(0, 1, (2, T))
    p = ApfParams()
    kw = dict(reversing=np.array([False, True]), goal_sin=np.array([0.3, -0.2]))
    e1 = evaluate_terms(p, d, np.cos(ang), np.sin(ang), t_in=t_in, closing_accel=acc, **kw)
    perm = rng.permutation(T)
    e2 = evaluate_terms(p, d[:, perm], np.cos(ang[:, perm]), np.sin(ang[:, perm]), t_in=t_in[:, perm],
                        closing_accel=acc[:, perm], **kw)
    for f in ("f_h", "f_n", "shift"):
        np.testing.assert_allclose(getattr(e1, f), getattr(e2, f), rtol=1e-12, atol=1e-12)


def test_lidar_is_rotation_equivariant():
    """Beam k points at θ + k°: the world-frame repulsion does not depend on θ when only distances matter,
    and rotating the whole scene about the robot rotates the (novel, heading-dependent) repulsion with it."""
    centre = np.array([1.1, 0.45])
    plain = ApfParams(time=False, velocity=False, heading=False, shift=False)
    novel = ApfParams(time=False, velocity=False)
    ref_plain = ref_novel = None
    for s in (0, 17, 200):
        th = s * math.pi / 180
        apf = LidarApf(plain)
        apf.reset(1)
        apf.record = True
        _call(apf, 0.0, (0, 0, th), 0.1, (0, 3), _scan_of_circle((0, 0, th), centre, 0.5))
        f = apf.last["f_world"][0].copy()
        if ref_plain is None:
            ref_plain = f
            assert np.linalg.norm(f) > 0
        np.testing.assert_allclose(f, ref_plain, rtol=1e-9, atol=0)
        R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
        apf = LidarApf(novel)
        apf.reset(1)
        apf.record = True
        c2 = R @ centre
        _call(apf, 0.0, (0, 0, th), 0.1, R @ np.array([0.0, 3.0]), _scan_of_circle((0, 0, th), c2, 0.5))
        f, sh = R.T @ apf.last["f_world"][0], apf.last["shift"][0]
        if ref_novel is None:
            ref_novel = (f, sh)
        np.testing.assert_allclose(f, ref_novel[0], rtol=1e-6, atol=0)   # exact ray casts at rotated angles
        assert sh == pytest.approx(ref_novel[1], rel=1e-6)


def test_lidar_matches_stateless_reference():
    p = ApfParams(time=False, velocity=False)
    pose = (0.2, -0.1, 0.4)
    ranges = _scan_of_circle(pose, (1.0, 0.3), 0.5)
    apf = LidarApf(p, body_radius=0.105)
    apf.reset(1)
    dv, dw = _call(apf, 0.0, pose, 0.1, (3, 3), ranges)
    d = np.where(np.isfinite(ranges), ranges - 0.105, np.nan)[None]
    ev = evaluate_terms(p, d, np.cos(ANG), np.sin(ANG), weight=p.beam_weight,
                        goal_sin=np.array([math.sin(math.atan2(3.1, 2.8) - 0.4)]))
    assert dv[0] == pytest.approx(p.k_l * ev.f_h[0], rel=1e-9)
    assert dw[0] == pytest.approx(p.k_alpha * ev.f_n[0] + ev.shift[0], rel=1e-9)


def test_beams_outside_sensor_range_are_ignored():
    p = ApfParams(field_radius=4.0, time=False, velocity=False)  # a field larger than the sensor range
    pose = (0.0, 0.0, 0.0)
    base = np.full(360, np.inf)
    base[20:30] = 0.8
    ref = LidarApf(p, range_min=0.12, range_max=3.5)
    ref.reset(1)
    r0 = _call(ref, 0.0, pose, 0.1, (5, 0), base)
    noisy = base.copy()
    noisy[100:110] = 0.05        # below range_min
    noisy[200:210] = 3.9         # beyond range_max
    noisy[300:310] = np.inf      # no return
    apf = LidarApf(p, range_min=0.12, range_max=3.5)
    apf.reset(1)
    r1 = _call(apf, 0.0, pose, 0.1, (5, 0), noisy)
    np.testing.assert_allclose(r1, r0, atol=tol.EXACT)
    empty = np.full(360, 0.05)
    apf.reset(1)
    assert np.all(np.asarray(_call(apf, 0.0, pose, 0.1, (5, 0), empty)) == 0.0)


# ------------------------------------------------------------------ factor behaviour inside the classes
def test_time_factor_ramps_per_beam_and_resets_on_exit():
    p = ApfParams(heading=False, velocity=False, shift=False, a=1.0)
    apf = LidarApf(p)
    apf.reset(1)
    apf.record = True
    ranges = np.full(360, np.inf)
    ranges[0] = 0.5
    seen = []
    for k in range(8):
        _call(apf, 0.2 * k, (0, 0, 0), 0.0, (5, 0), ranges)
        seen.append(apf.last["k_t"][0, 0])
    np.testing.assert_allclose(seen, [0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.0, 1.0], atol=tol.EXACT)
    _call(apf, 1.6, (0, 0, 0), 0.0, (5, 0), np.full(360, np.inf))   # leaves the field
    _call(apf, 1.8, (0, 0, 0), 0.0, (5, 0), ranges)                  # re-enters: starts from 0
    assert apf.last["k_t"][0, 0] == 0.0


def test_velocity_factor_sees_accelerating_approach_but_not_turning_on_the_spot():
    p = ApfParams(heading=False, time=False, shift=False, D=1.0)
    apf = LidarApf(p)
    apf.reset(1)
    apf.record = True
    # approach with closing speed rising by 0.5 m/s per scan period (0.2 s): d/dt = 2.5 m/s²
    rs = [0.60, 0.58, 0.46, 0.24]
    for k, r in enumerate(rs):
        ranges = np.full(360, np.inf)
        ranges[0] = r
        _call(apf, 0.2 * k, (0, 0, 0), 0.1, (5, 0), ranges)
    kd = apf.last["k_d"][0, 0]
    assert kd == pytest.approx(1 + 1.0 * ((0.46 - 0.24) / 0.2 - (0.58 - 0.46) / 0.2) / 0.2, rel=1e-9)
    # turning on the spot in front of a circle: beams see the same world directions -> no closing speed
    apf.reset(1)
    for k in range(5):
        th = math.radians(7 * k)
        _call(apf, 0.2 * k, (0, 0, th), 0.0, (5, 0), _scan_of_circle((0, 0, th), (0.9, 0.1), 0.5))
    assert np.all(apf.last["k_d"][apf.last["in_field"]] == pytest.approx(1.0, abs=1e-6))


def test_heading_factor_uses_direction_of_motion():
    p = ApfParams(time=False, velocity=False, shift=False)
    ranges = np.full(360, np.inf)
    ranges[0] = 0.5  # straight ahead
    apf = LidarApf(p)
    apf.reset(1)
    apf.record = True
    _call(apf, 0.0, (0, 0, 0), 0.1, (5, 0), ranges)
    assert apf.last["k_h"][0, 0] == pytest.approx(p.h_gain + p.c)
    _call(apf, 0.2, (0, 0, 0), -0.1, (5, 0), ranges)  # reversing away from it
    assert apf.last["k_h"][0, 0] == pytest.approx(p.c)


def test_shift_turns_away_from_the_obstacle_side_and_breaks_ties_deterministically():
    p = ApfParams(time=False, velocity=False, heading=False, k_alpha=0.0)   # isolate the shift on ω
    def dw(centre, goal):
        apf = LidarApf(p)
        apf.reset(1)
        # radius 0.47: no beam grazes the circle (a tangent beam at ±30° could hit on one side only)
        return _call(apf, 0.0, (0, 0, 0), 0.1, goal, _scan_of_circle((0, 0, 0), centre, 0.47))[1][0]
    assert dw((1.0, 0.05), (5, 0)) < 0       # obstacle slightly left -> turn right
    assert dw((1.0, -0.05), (5, 0)) > 0      # slightly right -> turn left
    # obstacle exactly ahead (symmetric scan: beams k and 360 - k): the goal's side decides
    assert dw((1.0, 0.0), (5, 1)) > 0
    assert dw((1.0, 0.0), (5, -1)) < 0
    assert dw((1.0, 0.0), (5, 0)) > 0        # goal also ahead: always left
    # the shift is largest for an obstacle dead ahead, zero outside the cone
    assert abs(dw((1.0, 0.0), (5, 0))) >= abs(dw((1.0, 0.3), (5, 0)))
    assert dw((0.0, 0.9), (5, 0)) == 0.0


def test_shift_is_continuous_at_the_cone_edge():
    p = ApfParams(time=False, velocity=False, heading=False)
    phi = p.shift_half_angle
    d = np.array([[0.3]])
    vals = []
    for a in (phi - 1e-6, phi + 1e-6):
        ev = evaluate_terms(p, d, np.cos([[a]]), np.sin([[a]]))
        vals.append(ev.shift[0])
    assert abs(vals[0] - vals[1]) < 1e-5


# ------------------------------------------------------------------ obstacle-based geometry
def test_obstacle_distances_are_exact(rng):
    wall = Wall(start=(-1.0, 1.0), end=(1.5, 1.4), thickness=0.1)
    circ = Circle(center=(1.0, -0.5), radius=0.4)
    world = World(bounds=(-3, -3, 3, 3), primitives=(circ, wall))
    apf = ObstacleApf(ApfParams(), world, body_radius=0.1, agents=False)
    pts = rng.uniform(-2, 2, (50, 2))
    apf.reset(len(pts))
    d, ux, uy = apf.geometry(np.c_[pts, np.zeros(len(pts))])
    np.testing.assert_allclose(d[:, 0] + 0.1, circ.signed_distance(pts), atol=tol.EXACT)
    np.testing.assert_allclose(d[:, 1] + 0.1, wall.signed_distance(pts), atol=tol.EXACT)
    np.testing.assert_allclose(np.hypot(ux, uy), 1.0, atol=tol.EXACT)
    # moving along û increases the distance at rate 1 (û is the outward normal at the nearest point)
    h = 1e-6
    d2, _, _ = apf.geometry(np.c_[pts + h * np.c_[ux[:, 1], uy[:, 1]], np.zeros(len(pts))])
    np.testing.assert_allclose((d2[:, 1] - d[:, 1]) / h, 1.0, atol=tol.FD_JACOBIAN)


def test_other_agents_repel_each_other():
    world = World(bounds=(-3, -3, 3, 3), primitives=(Circle(center=(2.5, 2.5), radius=0.1),))
    apf = ObstacleApf(ApfParams(time=False, velocity=False, shift=False), world)
    apf.reset(2)
    poses = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, math.pi]])  # facing each other, 0.29 m apart
    dv, dw = apf(0.0, poses, np.array([0.1, 0.1]), np.array([[2.0, 0.0], [-2.0, 0.0]]), None)
    assert dv[0] < 0 and dv[1] < 0
    assert dv[0] == pytest.approx(dv[1], rel=1e-12)


# ------------------------------------------------------------------ input validation
def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ApfValueError, match="c"):
        ApfParams(c=-0.1)
    with pytest.raises(ApfValueError, match="field_radius"):
        ApfParams(field_radius=float("nan"))
    with pytest.raises(ApfValueError, match="unknown APF method"):
        LidarApf(ApfParams(), method="fancy")
    with pytest.raises(ApfValueError, match="unknown APF parameter"):
        ApfParams.from_mapping({"omega": 1})
    apf = LidarApf()
    apf.reset(1)
    bad = np.full(360, np.inf)
    bad[3] = np.nan
    with pytest.raises(ApfValueError, match="NaN"):
        _call(apf, 0.0, (0, 0, 0), 0.0, (1, 1), bad)
    with pytest.raises(ApfValueError, match="shape"):
        apf(0.0, np.zeros((1, 3)), np.zeros(1), np.zeros((1, 2)), np.zeros((1, 180)))
    with pytest.raises(ApfValueError, match="finite"):
        _call(apf, 0.0, (np.nan, 0, 0), 0.0, (1, 1), np.full(360, np.inf))
    assert issubclass(ApfValueError, ValueError)
