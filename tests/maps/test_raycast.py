"""LiDAR ray casting (maps.raycast): analytic hits, grid traversal, agents, LDS-01 ranges, fast path vs dense path."""
from __future__ import annotations

import gc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from maps import Circle, MapValueError, OccupancyGrid, Polygon, Rectangle, Wall, World
from maps.raycast import LidarSpec, RayCaster, cast_rays, scan, scan_to_points
from tests.tolerances import EXACT, RAY_TRACE_ORACLE

SQ2 = np.sqrt(2.0)


def world_of(*prims, bounds=(-10, -10, 10, 10), grid=None) -> World:
    return World(bounds=bounds, primitives=tuple(prims), grid=grid)


# --------------------------------------------------------------------------- LidarSpec
def test_lidar_spec_defaults_are_lds01():
    s = LidarSpec()
    assert s.n_beams == 360
    assert s.angle_increment == pytest.approx(np.pi / 180, abs=EXACT)
    assert (s.range_min, s.range_max, s.period) == (0.12, 3.5, 0.2)
    assert s.rate == pytest.approx(5.0)
    assert s.beam_angles[90] == pytest.approx(np.pi / 2, abs=EXACT)


@pytest.mark.parametrize("kw", [
    {"n_beams": 0}, {"n_beams": 2.5}, {"n_beams": True}, {"n_beams": 361},  # 361 beams of 1° overlap
    {"angle_increment": 0.0}, {"angle_increment": float("nan")},
    {"range_min": -0.1}, {"range_max": 0.1}, {"range_max": float("inf")}, {"period": 0.0}, {"range_min": "a"},
])
def test_lidar_spec_rejects_bad_values(kw):
    with pytest.raises(MapValueError):
        LidarSpec(**kw)


# --------------------------------------------------------------------------- circles
def test_circle_head_on():
    w = world_of(Circle(center=(3.0, 0.0), radius=0.5))
    assert cast_rays((0.0, 0.0), [0.0], w)[0] == pytest.approx(2.5, abs=EXACT)
    # from the other side, and from an arbitrary direction
    assert cast_rays((6.0, 0.0), [np.pi], w)[0] == pytest.approx(2.5, abs=EXACT)
    a = 0.7
    o = np.array([3.0, 0.0]) - 2.0 * np.array([np.cos(a), np.sin(a)])
    assert cast_rays(o, [a], w)[0] == pytest.approx(1.5, abs=EXACT)


@pytest.mark.parametrize("b", [0.0, 0.3, 0.49, 0.499999])
def test_circle_offset_rays_chord_formula(b):
    # ray along +x at height b hits the circle (3, 0), r = 0.5 at x = 3 - sqrt(r² - b²)
    w = world_of(Circle(center=(3.0, 0.0), radius=0.5))
    expect = 3.0 - np.sqrt(0.25 - b * b)
    # near tangency the root's condition number is r/sqrt(r² - b²) ~ 500: tolerance scaled accordingly
    tol = EXACT * 0.5 / np.sqrt(0.25 - b * b)
    assert cast_rays((0.0, b), [0.0], w)[0] == pytest.approx(expect, abs=tol)


def test_circle_exact_tangent_hits_and_just_outside_misses():
    w = world_of(Circle(center=(3.0, 0.0), radius=0.5))
    assert cast_rays((0.0, 0.5), [0.0], w)[0] == pytest.approx(3.0, abs=EXACT)  # documented: grazing hits
    assert np.isinf(cast_rays((0.0, 0.5001), [0.0], w)[0])
    assert np.isinf(cast_rays((0.0, 0.0), [np.pi], w)[0])  # circle behind the ray


def test_origin_inside_circle_returns_exit_distance():
    w = world_of(Circle(center=(0.0, 0.0), radius=1.0))
    r = cast_rays((0.5, 0.0), [0.0, np.pi, np.pi / 2], w)
    np.testing.assert_allclose(r, [0.5, 1.5, np.sqrt(0.75)], atol=EXACT)


# --------------------------------------------------------------------------- polygons
def test_polygon_edge_at_angle():
    # diamond |x - 3| + |y| = h (square of side 1 rotated 45°), h = √2/2
    h = SQ2 / 2
    w = world_of(Rectangle(center=(3.0, 0.0), size=(1.0, 1.0), angle=np.pi / 4))
    for a in (0.05, 0.1, -0.1):
        # upper-left edge (3 - x) + y = h for a > 0; lower-left (3 - x) - y = h for a < 0
        expect = (3 - h) / (np.cos(a) - np.sin(abs(a)))
        assert cast_rays((0.0, 0.0), [a], w)[0] == pytest.approx(expect, abs=EXACT)
    # the ray through the left vertex hits it (documented vertex tolerance)
    assert cast_rays((0.0, 0.0), [0.0], w)[0] == pytest.approx(3 - h, abs=EXACT)


def test_nonconvex_polygon_first_edge_wins():
    # a U shape opening upward; a ray along +x at y = 1.5 enters the left arm first
    u = Polygon(vertices=[(0, 0), (3, 0), (3, 2), (2, 2), (2, 1), (1, 1), (1, 2), (0, 2)])
    w = world_of(u)
    assert cast_rays((-1.0, 1.5), [0.0], w)[0] == pytest.approx(1.0, abs=EXACT)
    assert cast_rays((1.5, 1.5), [0.0], w)[0] == pytest.approx(0.5, abs=EXACT)  # inside the notch
    assert cast_rays((1.5, 1.5), [-np.pi / 2], w)[0] == pytest.approx(0.5, abs=EXACT)
    assert np.isinf(cast_rays((1.5, 1.5), [np.pi / 2], w)[0])


def test_scan_from_inside_a_walled_room_matches_analytic():
    # square room: walls' inner faces at |x| = 1.95, |y| = 1.95 (centre lines at ±2, thickness 0.1)
    walls = [Wall(start=(-2, -2), end=(2, -2)), Wall(start=(2, -2), end=(2, 2)),
             Wall(start=(2, 2), end=(-2, 2)), Wall(start=(-2, 2), end=(-2, -2))]
    w = world_of(*walls)
    theta = 0.3
    r = scan((0.0, 0.0, theta), w, LidarSpec(range_max=5.0))
    a = theta + np.arange(360) * np.pi / 180
    expect = 1.95 / np.maximum(np.abs(np.cos(a)), np.abs(np.sin(a)))
    np.testing.assert_allclose(r, expect, atol=EXACT)


def test_origin_inside_polygon_returns_exit_distance():
    w = world_of(Rectangle(center=(0.0, 0.0), size=(2.0, 1.0)))
    np.testing.assert_allclose(cast_rays((0.2, 0.0), [0.0, np.pi / 2], w), [0.8, 0.5], atol=EXACT)


# --------------------------------------------------------------------------- grid
def block_world():
    """20x20 grid, 0.1 m cells covering [0, 2]²; occupied block x in [1.0, 1.3], y in [0.5, 0.8]."""
    d = np.zeros((20, 20), np.int16)
    d[5:8, 10:13] = 100
    g = OccupancyGrid(data=d, resolution=0.1, origin=(0.05, 0.05))
    return World(bounds=(0, 0, 2, 2), grid=g)


@pytest.mark.parametrize("origin, angle, expect", [
    ((0.25, 0.65), 0.0, 0.75),                               # +x into the left face
    ((1.15, 1.5), -np.pi / 2, 0.7),                          # -y onto the top face
    ((1.9, 0.55), np.pi, 0.6),                               # -x onto the right face
    ((1.15, 0.1), np.pi / 2, 0.4),                           # +y onto the bottom face
    ((0.1, 0.2), np.arctan2(0.3, 0.9), np.hypot(0.9, 0.3)),  # oblique, onto the left face at y = 0.5
    ((-1.0, 0.65), 0.0, 2.0),                                # from outside the grid
    ((3.0, 0.65), np.pi, 1.7),                               # from outside, other side
])
def test_grid_block_exact_distances(origin, angle, expect):
    assert cast_rays(origin, [angle], block_world())[0] == pytest.approx(expect, abs=EXACT)


def test_grid_misses_and_start_cell_rule():
    w = block_world()
    r = cast_rays((0.25, 0.65), [np.pi, np.pi / 2, -np.pi / 2], w)
    assert np.all(np.isinf(r))  # leaves the grid: cells outside are free
    # documented: the origin's own cell is not tested; the next occupied cell is
    assert cast_rays((1.15, 0.65), [0.0], w)[0] == pytest.approx(0.05, abs=EXACT)
    # entering from outside into an occupied edge cell hits at the grid edge
    d = np.zeros((4, 4)); d[:, 0] = 100
    g = World(bounds=(0, 0, 4, 4), grid=OccupancyGrid(data=d, resolution=1.0, origin=(0.5, 0.5)))
    assert cast_rays((-2.0, 1.5), [0.0], g)[0] == pytest.approx(2.0, abs=EXACT)


def test_grid_diagonal_through_lattice_corners():
    # from the centre of cell (0, 0) at 45° the ray passes exactly through the corners (1, 1), (2, 2), ...
    def world(cells):
        d = np.zeros((10, 10), np.int16)
        for r, c in cells:
            d[r, c] = 100
        return World(bounds=(0, 0, 10, 10), grid=OccupancyGrid(data=d, resolution=1.0, origin=(0.5, 0.5)))
    a = np.pi / 4
    assert cast_rays((0.5, 0.5), [a], world([(3, 3)]))[0] == pytest.approx(2.5 * SQ2, abs=EXACT)
    # cells touched only at a corner are not entered (documented)
    assert np.isinf(cast_rays((0.5, 0.5), [a], world([(2, 3), (3, 2)]))[0])
    assert cast_rays((0.5, 0.5), [a], world([(2, 3), (4, 4)]))[0] == pytest.approx(3.5 * SQ2, abs=EXACT)


def test_grid_unknown_cells_block_beams():
    d = np.zeros((10, 10), np.int16)
    d[:, 6] = -1
    w = World(bounds=(0, 0, 1, 1), grid=OccupancyGrid(data=d, resolution=0.1, origin=(0.05, 0.05)))
    assert cast_rays((0.05, 0.5), [0.0], w)[0] == pytest.approx(0.55, abs=EXACT)


def grid_oracle(occ, res, corner, o, a, max_range):
    """Independent reference: all line crossings, sorted, cell at the midpoint after each event."""
    rows, cols = occ.shape
    d = np.array([np.cos(a), np.sin(a)])
    u = (np.asarray(o) - corner) / res
    k = d / res
    tin, tout = 0.0, max_range
    for ax, n in ((0, cols), (1, rows)):
        if k[ax] == 0:
            if not 0 <= u[ax] <= n:
                return np.inf
            continue
        t1, t2 = sorted(((0 - u[ax]) / k[ax], (n - u[ax]) / k[ax]))
        tin, tout = max(tin, t1), min(tout, t2)
    if tin >= tout:
        return np.inf
    # events closer than 1e-9 cell are one event (a lattice corner, or the line through the origin)
    tiny = 1e-9 * res
    events = [tin] if tin > 0 else []
    for ax, n in ((0, cols), (1, rows)):
        if k[ax] != 0:
            ts = (np.arange(n + 1) - u[ax]) / k[ax]
            events += [t for t in ts if tin + tiny < t <= tout]
    events = sorted(events)
    for i, t in enumerate(events):
        t_next = events[i + 1] if i + 1 < len(events) else tout
        if t_next - t <= tiny:
            continue
        m = u + k * 0.5 * (t + t_next)
        c, r = int(np.floor(m[0])), int(np.floor(m[1]))
        if 0 <= r < rows and 0 <= c < cols and occ[r, c]:
            return t
    return np.inf


def test_grid_traversal_matches_independent_oracle(rng):
    occ = rng.random((23, 31)) < 0.08
    res, corner = 0.07, np.array([-0.4, 0.3])
    g = OccupancyGrid(data=np.where(occ, 100, 0), resolution=res, origin=corner + 0.5 * res)
    w = World(bounds=(-1, 0, 2, 2), grid=g)
    origins = np.column_stack([rng.uniform(-1.5, 2.8, 60), rng.uniform(-0.5, 2.5, 60)])
    angles = rng.uniform(-np.pi, np.pi, (60, 12))
    got = cast_rays(origins, angles, w, max_range=2.0)
    for i in range(60):
        for j in range(12):
            e = grid_oracle(occ, res, corner, origins[i], angles[i, j], 2.0)
            if np.isinf(e):
                assert np.isinf(got[i, j]), (i, j)
            else:
                assert got[i, j] == pytest.approx(e, abs=EXACT), (i, j)


def test_grid_and_primitives_combine_nearest_wins():
    d = np.zeros((20, 20), np.int16)
    d[:, 15] = 100  # a wall of cells at x in [1.5, 1.6]
    g = OccupancyGrid(data=d, resolution=0.1, origin=(0.05, 0.05))
    w = World(bounds=(0, 0, 2, 2), primitives=(Circle(center=(1.0, 1.0), radius=0.2),), grid=g)
    r = cast_rays((0.2, 1.0), [0.0], w)[0]
    assert r == pytest.approx(0.6, abs=EXACT)  # circle first
    r = cast_rays((0.2, 0.3), [0.0], w)[0]
    assert r == pytest.approx(1.3, abs=EXACT)  # grid wall where the circle is not


# --------------------------------------------------------------------------- ranges, agents
def test_no_return_is_inf_not_zero_or_max():
    r = scan((0.0, 0.0, 0.0), world_of())
    assert r.shape == (360,) and np.all(np.isinf(r))
    w = world_of(Circle(center=(10.0, 0.0), radius=0.5))
    assert np.all(np.isinf(scan((0.0, 0.0, 0.0), w)))


def test_range_min_and_range_max():
    spec = LidarSpec()
    # front target at 0.10 m (< range_min) -> inf; back target at 3.4 m -> kept; left at 3.6 m -> inf
    w = world_of(Circle(center=(0.3, 0.0), radius=0.2), Circle(center=(-3.9, 0.0), radius=0.5),
                 Circle(center=(0.0, 4.1), radius=0.5))
    r = scan((0.0, 0.0, 0.0), w, spec)
    assert np.isinf(r[0])
    assert r[180] == pytest.approx(3.4, abs=EXACT)
    assert np.isinf(r[90])
    assert cast_rays((0.0, 0.0), [0.0], w)[0] == pytest.approx(0.1, abs=EXACT)  # cast_rays has no range_min
    assert np.isinf(cast_rays((0.0, 0.0), [np.pi / 2], w, max_range=3.5)[0])


def test_beam_k_points_at_heading_plus_k_degrees():
    w = world_of(Circle(center=(0.0, 2.0), radius=0.3))
    r0 = scan((0.0, 0.0, 0.0), w)
    r1 = scan((0.0, 0.0, np.pi / 2), w)
    assert np.argmin(r0) == 90 and np.argmin(r1) == 0
    np.testing.assert_allclose(np.roll(r0, -90), r1, atol=1e-9)  # heading turns the scan, nothing else


def test_other_agents_seen_as_circles_and_self_excluded():
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, np.pi], [0.0, 2.0, -np.pi / 2]])
    radii = np.array([0.105, 0.22, 0.105])
    w = world_of()
    r = scan(poses, w, other_agents=(poses[:, :2], radii))
    assert r.shape == (3, 360)
    assert r[0, 0] == pytest.approx(1.0 - 0.22, abs=EXACT)     # robot 0 sees robot 1 ahead
    assert r[1, 0] == pytest.approx(1.0 - 0.105, abs=EXACT)    # robot 1 (facing -x) sees robot 0
    assert r[2, 0] == pytest.approx(2.0 - 0.105, abs=EXACT)    # robot 2 (facing -y) sees robot 0
    assert r[0, 90] == pytest.approx(2.0 - 0.105, abs=EXACT)
    # nobody sees its own body: without others every beam would be inf
    alone = scan(poses[:1], w, other_agents=(poses[:1, :2], radii[:1]))
    assert np.all(np.isinf(alone))
    # explicit self_index gives the same result
    r2 = scan(poses, w, other_agents=(poses[:, :2], radii), self_index=np.arange(3))
    np.testing.assert_array_equal(r, r2)


def test_self_index_excludes_exactly_that_agent():
    # two overlapping bodies: auto-exclusion drops both, self_index keeps the other one (seen from inside)
    cen = np.array([[0.0, 0.0], [0.15, 0.0]])
    rad = np.array([0.2, 0.2])
    w = world_of()
    auto = cast_rays((0.0, 0.0), [0.0], w, agents=(cen, rad))
    assert np.isinf(auto[0])
    idx = cast_rays((0.0, 0.0), [0.0], w, agents=(cen, rad), self_index=0)
    assert idx[0] == pytest.approx(0.35, abs=EXACT)
    # -1 excludes nobody: from inside both, the nearer exit (agent 1's, at x = -0.05) wins
    none = cast_rays((0.0, 0.0), [np.pi], w, agents=(cen, rad), self_index=-1)
    assert none[0] == pytest.approx(0.05, abs=EXACT)


def test_independent_of_beam_order(rng):
    w = random_world(rng)
    o = np.array([0.3, -0.2])
    a = rng.uniform(-np.pi, np.pi, 200)
    perm = rng.permutation(200)
    r = cast_rays(o, a, w, max_range=6.0)
    np.testing.assert_array_equal(cast_rays(o, a[perm], w, max_range=6.0), r[perm])
    # and of which other origins are cast in the same call
    many = cast_rays(np.array([[5.0, 5.0], o, [-3.0, 1.0]]), np.stack([a, a, a]), w, max_range=6.0)
    np.testing.assert_array_equal(many[1], r)


# --------------------------------------------------------------------------- fast path vs dense path vs oracle
def random_world(rng, n=14) -> World:
    prims = []
    for i in range(n):
        c = rng.uniform(-4, 4, 2)
        if i % 3 == 0:
            prims.append(Circle(center=c, radius=rng.uniform(0.1, 0.6)))
        elif i % 3 == 1:
            prims.append(Rectangle(center=c, size=rng.uniform(0.1, 1.0, 2), angle=rng.uniform(-np.pi, np.pi)))
        else:
            prims.append(Wall(start=c, end=c + rng.uniform(-2, 2, 2), thickness=rng.uniform(0.05, 0.2)))
    return world_of(*prims)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_robots=st.integers(1, 4))
def test_scan_fast_path_equals_dense_cast(seed, n_robots):
    rng = np.random.default_rng(seed)
    w = random_world(rng)
    poses = np.column_stack([rng.uniform(-5, 5, (n_robots, 2)), rng.uniform(-4, 4, n_robots)])
    agents = (rng.uniform(-5, 5, (3, 2)), rng.uniform(0.1, 0.3, 3))
    spec = LidarSpec(n_beams=int(rng.integers(20, 361)), range_max=float(rng.uniform(1, 6)))
    fast = scan(poses, w, spec, other_agents=agents)
    ang = poses[:, 2:3] + spec.beam_angles
    dense = cast_rays(poses[:, :2], ang, w, agents=agents, max_range=spec.range_max)
    dense[dense < spec.range_min] = np.inf
    np.testing.assert_array_equal(np.isinf(fast), np.isinf(dense))
    m = np.isfinite(fast)
    np.testing.assert_allclose(fast[m], dense[m], atol=EXACT)


def sphere_trace(w: World, o, a, max_range):
    """Independent reference for primitives: march by the exact signed distance."""
    d = np.array([np.cos(a), np.sin(a)])
    t = 0.0
    for _ in range(5000):
        s = w.primitive_distance((o + t * d)[None])[0]
        if s < 1e-10:
            return t, True
        t += s
        if t > max_range:
            return np.inf, True
    return t, False  # grazing: did not settle


def test_primitives_match_sphere_tracing_oracle(rng):
    w = random_world(rng, n=10)
    done = 0
    for _ in range(80):
        o = rng.uniform(-5, 5, 2)
        if w.primitive_distance(o[None])[0] <= 0.05:
            continue
        a = rng.uniform(-np.pi, np.pi)
        e, ok = sphere_trace(w, o, a, 8.0)
        if not ok:
            continue
        got = cast_rays(o, [a], w, max_range=8.0)[0]
        if np.isinf(e):
            assert np.isinf(got)
        else:
            assert got == pytest.approx(e, abs=RAY_TRACE_ORACLE)
        done += 1
    assert done > 50


# --------------------------------------------------------------------------- points, caster, validation
def test_scan_to_points_lie_on_obstacle_surfaces(rng):
    w = random_world(rng)
    poses = np.array([[0.0, 0.0, 0.4], [2.0, -1.0, 2.0]])
    r = scan(poses, w, LidarSpec(range_max=8.0))
    pts = scan_to_points(poses, r, LidarSpec(range_max=8.0))
    assert pts.shape == (np.isfinite(r).sum(), 2)
    np.testing.assert_allclose(w.primitive_distance(pts), 0.0, atol=1e-9)
    one = scan_to_points(poses[1], r[1], LidarSpec(range_max=8.0))
    np.testing.assert_allclose(one, pts[np.isfinite(r[0]).sum():], atol=EXACT)
    with pytest.raises(MapValueError):
        scan_to_points(poses[0], r[0][:10])
    with pytest.raises(MapValueError):
        scan_to_points(poses[0], np.full(360, np.nan))


def test_raycaster_is_cached_per_world_and_accepted_everywhere():
    w = world_of(Circle(center=(2.0, 0.0), radius=0.5), Rectangle(center=(-2, 0), size=(1, 1)))
    rc = RayCaster.of(w)
    assert RayCaster.of(w) is rc and RayCaster.of(rc) is rc
    assert rc.n_circles == 1 and rc.n_edges == 4 and rc.world is w
    np.testing.assert_array_equal(scan((0, 0, 0), rc), scan((0, 0, 0), w))
    w2 = world_of(Circle(center=(2.0, 0.0), radius=0.5))
    assert RayCaster.of(w2) is not rc
    from maps import raycast
    key = id(w2)
    del w2
    gc.collect()
    assert key not in raycast._CACHE  # the cache does not keep worlds alive


@pytest.mark.parametrize("call", [
    lambda w: scan((0, 0), w),
    lambda w: scan((0, 0, np.nan), w),
    lambda w: scan((0, 0, 0), w, spec="lds"),
    lambda w: cast_rays((0, 0, 0), [0.0], w),
    lambda w: cast_rays([[0, 0], [1, 1]], [[0.0, 1.0]] * 3, w),
    lambda w: cast_rays((0, 0), [np.inf], w),
    lambda w: cast_rays((0, 0), [0.0], w, max_range=0.0),
    lambda w: cast_rays((0, 0), [0.0], w, agents=(np.zeros((2, 2)), [0.1])),
    lambda w: cast_rays((0, 0), [0.0], w, agents=(np.zeros((1, 2)), [-0.1])),
    lambda w: cast_rays((0, 0), [0.0], w, agents=(np.zeros((1, 2)), [0.1]), self_index=3),
    lambda w: cast_rays((0, 0), [0.0], w, agents=(np.zeros((1, 2)), [0.1]), self_index=0.5),
    lambda w: cast_rays((0, 0), [0.0], "not a world"),
])
def test_bad_inputs_raise_map_value_error(call):
    with pytest.raises(MapValueError):
        call(world_of(Circle(center=(2.0, 0.0), radius=0.5)))
