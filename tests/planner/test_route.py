"""Global routes for GPMP2: route search, homotopy classes, NO_PATH, dense speed limit, formation-set schedule."""
import dataclasses

import numpy as np
import pytest

from maps import Circle, World
from maps.geometry import Wall
from planner import FormationEdge, FormationMember, PlanAgent, PlannerParams, PlanProblem, PlanStatus, plan
from planner.formation_schedule import schedule_deltas, shape_coordinate
from planner.route import NoRoute, find_routes, polyline_length, time_route

R = 0.105  # burger body radius [m]


def gap_world(gap_y=8.5, gap=0.7):
    """10 × 10 m, a wall at x = 5 with one gap centred at ``gap_y`` (far from the y = 2 straight line)."""
    lo, hi = gap_y - gap / 2, gap_y + gap / 2
    return World(bounds=(0, 0, 10, 10), primitives=(Wall(start=(5, 0), end=(5, lo), thickness=0.1),
                                                    Wall(start=(5, hi), end=(5, 10), thickness=0.1)))


def exact_clearance(world, traj, radius, step=0.005):
    """Body clearance against the exact primitives along the GP-interpolated path, samples ≤ ``step`` apart."""
    t = traj.times
    per = int(np.ceil(np.max(np.linalg.norm(np.diff(traj.positions, axis=0), axis=1)) * 1.5 / step)) + 1
    return float(np.min(world.primitive_distance(traj.dense_positions(per)[1][:, :2])) - radius)


def test_route_finds_a_far_gap_and_stays_clear():
    w = gap_world()
    sdf = w.sdf(0.05)
    routes = find_routes(sdf, (1, 2), (9, 2), R)
    assert routes, "a route exists through the gap"
    p = routes[0].points
    k = np.argmin(np.abs(p[:, 0] - 5.0))
    assert abs(p[k, 1] - 8.5) < 0.35  # through the gap, 6.5 m off the straight line
    # every point of the route keeps the body clear of the exact walls (0.5 cm tolerance: resampling)
    assert np.min(w.primitive_distance(p)) >= R - 0.005
    assert routes[0].length == pytest.approx(polyline_length(p))


def test_routes_are_distinct_homotopy_classes():
    """A disc in open space: the shortest routes pass it above and below (two classes), not twice on one side."""
    w = World(bounds=(0, 0, 10, 6), primitives=(Circle(center=(5, 3), radius=1.0),))
    routes = find_routes(w.sdf(0.05), (1, 3), (9, 3), R)
    assert len(routes) >= 2
    ys = [r.points[np.argmin(np.abs(r.points[:, 0] - 5.0)), 1] for r in routes[:2]]
    assert (ys[0] - 3) * (ys[1] - 3) < 0  # one above, one below the disc


def test_no_route_names_the_cut():
    w = World(bounds=(0, 0, 10, 10), primitives=(Wall(start=(5, 0), end=(5, 10), thickness=0.1),))
    with pytest.raises(NoRoute) as ei:
        find_routes(w.sdf(0.05), (1, 5), (9, 5), R, agent="r7")
    assert "'r7'" in str(ei.value) and "unreachable" in str(ei.value)
    assert abs(ei.value.cut[0] - 5.0) < 0.3


def test_gap_narrower_than_the_body_is_no_path():
    w = gap_world(gap_y=5.0, gap=0.18)  # 18 cm < 21 cm body diameter
    ag = (PlanAgent(id="a", start=[1.0, 2.0], goal=[9.0, 2.0], v_max=0.22),)
    r = plan(PlanProblem(sdf=w.sdf(0.05), agents=ag))
    assert r.status is PlanStatus.NO_PATH
    assert "cut near" in r.message and "'a'" in r.message


def test_boxed_in_start_is_no_path():
    ring = tuple(Wall(start=(2 + np.cos(a), 5 + np.sin(a)), end=(2 + np.cos(b), 5 + np.sin(b)), thickness=0.1)
                 for a, b in zip(np.linspace(0, 2 * np.pi, 13)[:-1], np.linspace(0, 2 * np.pi, 13)[1:]))
    w = World(bounds=(0, 0, 10, 10), primitives=ring)
    ag = (PlanAgent(id="boxed", start=[2.0, 5.0], goal=[8.0, 5.0]),)
    r = plan(PlanProblem(sdf=w.sdf(0.05), agents=ag))
    assert r.status is PlanStatus.NO_PATH and "'boxed'" in r.message


def test_far_gap_is_planned_through_with_formation():
    """Two leaders in a line formation: the straight line is blocked by the wall, GPMP2 alone fails; the
    routed planner succeeds and the result is clear of the exact walls (independent check)."""
    w = gap_world(gap_y=8.0, gap=1.2)
    sdf = w.sdf(0.05)
    ag = (PlanAgent(id="a", start=[1.0, 2.3], goal=[9.0, 2.3], radius=R, v_max=0.22),
          PlanAgent(id="b", start=[1.0, 1.7], goal=[9.0, 1.7], radius=R, v_max=0.22))
    form = (FormationEdge(a="a", b="b", delta=[0.0, 0.6]),)
    straight = plan(PlanProblem(sdf=sdf, agents=ag, formation=form, params=PlannerParams(initialisation="gp_mean")))
    assert straight.status is not PlanStatus.SUCCEEDED
    r = plan(PlanProblem(sdf=sdf, agents=ag, formation=form))
    assert r.status is PlanStatus.SUCCEEDED, r.message
    assert "route" in r.initialisation  # a global route (formation centre or per agent), not the straight line
    for a in ag:
        assert exact_clearance(w, r.trajectories[a.id], R) >= 0.0
    assert r.min_separation_m >= 0


def test_dense_speed_within_two_percent_of_v_max():
    """The speed limit holds between support states too (time scaling keeps the path, lowers the speed)."""
    w = gap_world(gap_y=8.0, gap=1.2)
    ag = (PlanAgent(id="a", start=[1.0, 2.0], goal=[9.0, 2.0], v_max=0.22),)
    r = plan(PlanProblem(sdf=w.sdf(0.05), agents=ag, params=PlannerParams(total_time=20.0)))  # far too short
    tr = r.trajectories["a"]
    v = tr.sample(tr.dense_times(20))[1]
    peak = float(np.max(np.linalg.norm(v, axis=1)))
    assert peak <= 0.22 * 1.02  # the tolerance: within 2 % at every dense sample
    assert r.peak_speed_m_s == pytest.approx(peak, rel=0.02)
    assert r.time_scale > 1.0 and r.total_time_s == pytest.approx(tr.duration)


def test_time_scaling_keeps_the_path():
    from planner.planner import _time_scale

    w = World(bounds=(0, 0, 10, 6), primitives=(Circle(center=(5, 3), radius=0.5),))
    pr = PlanProblem(sdf=w.sdf(0.05), agents=(PlanAgent(id="a", start=[1, 3.2], goal=[9, 3.2], v_max=0.1),),
                     params=PlannerParams(time_scaling=False, total_time=30.0))
    r = plan(pr)
    assert r.time_scale == 1.0
    trs, c, _ = _time_scale(pr, r.trajectories, {"a": r.peak_speed_m_s})
    assert c > 1.0
    a, b = r.trajectories["a"], trs["a"]
    # the same positions at the corresponding times (scaled by c): the curve is unchanged (1e-9 m: round-off)
    np.testing.assert_allclose(b.sample(a.dense_times(7) * c)[0], a.sample(a.dense_times(7))[0], atol=1e-9)


def test_time_route_is_rest_to_rest_along_the_polyline():
    pts = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]])
    X = time_route(pts, 41, 20.0)
    assert np.allclose(X[0, :2], pts[0]) and np.allclose(X[-1, :2], pts[-1])
    assert np.allclose(X[0, 2:], 0) and np.allclose(X[-1, 2:], 0)
    # arc length of the samples grows monotonically to the polyline length (4 m)
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(X[:, :2], axis=0), axis=1))])
    assert np.all(np.diff(s) >= 0) and s[-1] == pytest.approx(4.0, abs=0.05)


# ----------------------------------------------------------------------------- formation sets
def test_shape_coordinate_matches_spec_example():
    """SPEC §6: M_1 = 1.5, M_2 = 0.5, W = 0.8 → ζ = 0.3 (70 % of the way to the narrow member): u = 0.7."""
    u = shape_coordinate(np.array([2.0, 1.5, 0.8, 0.5, 0.3]), [1.5, 0.5])
    np.testing.assert_allclose(u, [0.0, 0.0, 0.7, 1.0, 1.0], atol=1e-12)


def test_formation_set_narrows_in_the_gap_and_widens_after():
    w = gap_world(gap_y=5.0, gap=1.0)
    sdf = w.sdf(0.05)
    ag = (PlanAgent(id="a", start=[1.0, 5.6], goal=[9.0, 5.6], v_max=0.22),
          PlanAgent(id="b", start=[1.0, 4.4], goal=[9.0, 4.4], v_max=0.22))
    wide = FormationMember(name="wide", min_width=1.6, edges=(FormationEdge(a="a", b="b", delta=[0.0, 1.2]),))
    narrow = FormationMember(name="narrow", min_width=0.4, edges=(FormationEdge(a="a", b="b", delta=[0.6, 0.0]),))
    pr = PlanProblem(sdf=sdf, agents=ag, formation=wide.edges, formation_set=(wide, narrow))
    # the schedule along a straight centre line through the gap
    n = 81
    times = np.linspace(0, 60, n)
    xs = np.linspace(1, 9, n)
    P = np.stack([np.column_stack([xs, np.full(n, 5.6)]), np.column_stack([xs, np.full(n, 4.4)])])
    d, u = schedule_deltas(sdf, times, P, pr.formation_set)
    k_gap = np.argmin(np.abs(xs - 5.0))
    assert u[0] == 0.0 and u[-1] == 0.0             # the wide member in open space
    # in the gap W = 1.0 m: u = (1.6 − 1.0)/(1.6 − 0.4) = 0.5 (± 0.1: W is read from a 5 cm SDF, 2·res/1.2)
    assert u[k_gap] == pytest.approx(0.5, abs=0.1)
    assert np.all(np.abs(np.diff(u) / np.diff(times)) <= 0.2 + 1e-9)   # rate-limited (0.2 member/s)
    np.testing.assert_allclose(d[("a", "b")][0], [0.0, 1.2])
    r = plan(pr)
    assert r.status is PlanStatus.SUCCEEDED, r.message
    for a in ag:
        assert exact_clearance(w, r.trajectories[a.id], R) >= 0.0


def test_formation_set_must_match_edges():
    w = World(bounds=(0, 0, 10, 6))
    ag = (PlanAgent(id="a", start=[1, 3], goal=[9, 3]), PlanAgent(id="b", start=[1, 2], goal=[9, 2]))
    e = (FormationEdge(a="a", b="b", delta=[0, 1]),)
    bad = FormationMember(name="x", min_width=0.5, edges=(FormationEdge(a="b", b="a", delta=[0, 1]),))
    good = FormationMember(name="w", min_width=1.5, edges=e)
    with pytest.raises(ValueError, match="edges"):
        PlanProblem(sdf=w.sdf(0.1), agents=ag, formation=e, formation_set=(good, bad))
    with pytest.raises(ValueError, match="strictly decrease"):
        PlanProblem(sdf=w.sdf(0.1), agents=ag, formation=e,
                    formation_set=(dataclasses.replace(good, min_width=0.5), dataclasses.replace(good, min_width=1.0)))


@pytest.mark.parametrize("shape", [(121, 201), (40, 40), (7, 13)])
@pytest.mark.parametrize("factor", [2, 3, 4])
def test_the_search_lattice_is_the_block_minimum_of_the_field(shape, factor):
    """The coarse search lattice (strided minima) equals the block-minimum by definition — every factor × factor
    block of samples (padded with +inf) reduced to its smallest — exactly, blocks cut by the border included."""
    from types import SimpleNamespace

    from planner.route import _coarsen

    rng = np.random.default_rng(factor * 1000 + shape[0])
    V = rng.normal(size=shape)
    sdf = SimpleNamespace(values=V, origin=np.array([-1.0, 2.0]), resolution=0.05)
    lat = _coarsen(sdf, factor)
    R, C = -(-shape[0] // factor), -(-shape[1] // factor)
    ref = np.array([[V[i * factor:(i + 1) * factor, j * factor:(j + 1) * factor].min() for j in range(C)]
                    for i in range(R)])
    np.testing.assert_array_equal(lat.values, ref)
    assert lat.resolution == pytest.approx(0.05 * factor)
    np.testing.assert_allclose(lat.origin, [-1.0 + 0.025 * (factor - 1), 2.0 + 0.025 * (factor - 1)])
