"""SDF of occupancy grids (cells = closed squares) against an exact brute-force reference.

The bounds checked here are the ones maps/sdf.py proves (module docstring), in cells of the map:

* optimism: the interpolated field never reads more than 1/4 cell above the exact signed distance to the
  occupied (and unknown) squares, anywhere — the issue allows 1/2; we assert the proven 1/4 plus float
  slack (EXACT), so a regression to the raw exact samples (which reach 1/√2 inside obstacles, 0.30 at a
  post's corner) or to the old corner lattice fails;
* pessimism: on the grid it never reads more than 1/√2 cell below it (the "not absurdly pessimistic"
  check; a broken build — wrong sign, wrong lattice, a missing site — breaks it);
* every occupied / unknown cell centre reads <= -(1/2 + margin) cell < 0.
"""
from __future__ import annotations

import itertools
import math
from importlib import resources

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import maps.sdf as sdf_mod
from maps import Circle, MapValueError, OccupancyGrid, SignedDistanceField, World
from maps.mapserver import read_map
from maps.sdf import GRID_MARGIN_CELLS, GRID_OPTIMISM_CELLS, SAMPLED_OPTIMISM_CELLS, squares_signed_distance
from tests.tolerances import EXACT

PESSIMISM_CELLS = 1.0 / math.sqrt(2.0)  # proven on the grid (maps/sdf.py); measured max 0.707 (chord far away)


# --------------------------------------------------------------------------- exact reference
def exact_sd(occ: np.ndarray, res: float, origin, pts: np.ndarray) -> np.ndarray:
    """Exact signed distance [m] at pts (N, 2) to the closed squares of the True cells; outside the array free.

    Brute force over all cells (numpy), independent of maps.sdf: the distance to a closed axis-aligned
    square is |max(|p - c| - h, 0)|; inside, minus the distance to the nearest free square (the free ring
    around the array stands for the free plane outside it: for points on the array it is the nearest part).
    """
    occ = np.asarray(occ, bool)
    h = 0.5 * res
    o = np.asarray(origin, float)
    rc_occ = np.argwhere(occ)
    pad = np.pad(~occ, 1, constant_values=True)
    rc_free = np.argwhere(pad) - 1

    def dist(rc, P):
        out = np.full(len(P), np.inf)
        if len(rc) == 0:
            return out
        c = o + rc[:, ::-1] * res
        for s in range(0, len(P), 512):
            q = np.maximum(np.abs(P[s:s + 512, None, :] - c[None]) - h, 0.0)
            out[s:s + 512] = np.sqrt((q * q).sum(-1)).min(axis=1)
        return out

    pts = np.asarray(pts, float)
    d = dist(rc_occ, pts)
    inside = d <= 1e-9 * res  # on a shared edge of two occupied squares rounding leaves ~1e-17 m: that is inside
    if inside.any():
        d[inside] = -dist(rc_free, pts[inside])
    return d


def world_of(data: np.ndarray, res: float = 0.1, origin=(0.3, -0.2), bounds=None) -> World:
    g = OccupancyGrid(data=np.asarray(data, np.int16), resolution=res, origin=origin)
    return World(bounds=g.extent if bounds is None else bounds, grid=g)


def probe_points(grid: OccupancyGrid, rng: np.random.Generator, n: int = 1500) -> np.ndarray:
    """Random points anywhere on the map, plus every cell centre, corner and edge midpoint."""
    x0, y0, x1, y1 = grid.extent
    rows, cols = grid.shape
    h = 0.5 * grid.resolution
    ii, jj = np.meshgrid(np.arange(-1, 2 * rows), np.arange(-1, 2 * cols), indexing="ij")
    lattice = grid.origin + np.column_stack([jj.ravel(), ii.ravel()]) * h  # half-cell lattice: centres, edges, corners
    rand = np.column_stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)])
    return np.vstack([lattice, rand])


grids = st.tuples(st.integers(2, 11), st.integers(2, 11), st.sampled_from([0.02, 0.1, 0.3, 0.6, 0.9]),
                  st.floats(0.0, 0.3), st.integers(0, 2**31 - 1))


def random_cells(spec) -> np.ndarray:
    """nav_msgs cells: occupied 100, unknown -1 (counts as occupied), a few probabilities, the rest free."""
    rows, cols, dens, unknown, seed = spec
    rng = np.random.default_rng(seed)
    data = np.zeros((rows, cols), np.int16)
    data[rng.random((rows, cols)) < dens] = 100
    data[rng.random((rows, cols)) < unknown] = -1
    data[rng.random((rows, cols)) < 0.05] = rng.integers(1, 100)  # >= 65 occupied, below free
    return data


# --------------------------------------------------------------------------- exact samples
@settings(max_examples=60, deadline=None)
@given(grids)
def test_samples_are_the_exact_square_distance_minus_the_margin_inside(spec):
    data = random_cells(spec)
    w = world_of(data)
    occ = w.grid.occupied()
    sdf = w.sdf(0.1)
    centres = w.grid.cell_centers()
    exact = exact_sd(occ, 0.1, w.grid.origin, centres)
    got = sdf.distance(centres)
    want = exact - GRID_MARGIN_CELLS * 0.1 * occ.ravel()
    if occ.any():
        assert np.allclose(got, want, atol=EXACT)
        assert np.allclose(squares_signed_distance(occ).ravel() * 0.1, exact, atol=EXACT)
    # every occupied / unknown centre reads <= -(1/2 + margin) cell
    assert np.all(got[occ.ravel()] <= -(0.5 + GRID_MARGIN_CELLS) * 0.1 + EXACT)


def test_half_lattice_claim_on_a_post_and_a_diagonal():
    # free centre diagonal to an isolated post: nearest point is the post's corner, sqrt(2)/2 cells away;
    # the centre-to-centre EDT (GPMP2, from_occupancy) says sqrt(2) cells
    occ = np.zeros((5, 5), bool)
    occ[2, 2] = True
    d = squares_signed_distance(occ)
    assert d[3, 3] == pytest.approx(math.sqrt(0.5), abs=EXACT)
    assert d[2, 4] == pytest.approx(1.5, abs=EXACT)
    assert d[2, 2] == pytest.approx(-0.5, abs=EXACT)
    gp = SignedDistanceField.from_occupancy(occ, 1.0, (0, 0))
    assert gp.values[3, 3] == pytest.approx(math.sqrt(2.0), abs=EXACT)


@pytest.mark.parametrize("budget,halo", [(200, 1), (300, 2), (700, 3)])
def test_banded_transform_is_exact_near_obstacles_and_never_too_high(monkeypatch, budget, halo):
    """Force the banded path (large maps) on small grids: exact within the halo, a lower bound beyond."""
    monkeypatch.setattr(sdf_mod, "_WINDOW_PIXELS", budget)
    monkeypatch.setattr(sdf_mod, "_HALO_CELLS", halo)
    rng = np.random.default_rng(budget)
    slack = math.sqrt(2.0) * (sdf_mod._BLOCK - 1)  # [cells] far-field lower bound (module doc)
    banded = 0
    for t in range(40):
        rows, cols = rng.integers(8, 36, 2)
        occ = rng.random((rows, cols)) < rng.choice([0.005, 0.03, 0.2, 0.6])
        if t % 4 == 0:  # a lone post, or two far apart: bands without any site, and sites outside the window
            occ[:] = False
            occ[rng.integers(rows), rng.integers(cols)] = True
            if t % 8 == 0:
                occ[rng.integers(rows), rng.integers(cols)] = True
        if not occ.any():
            continue
        banded += len(sdf_mod._band_layout(rows, 2 * cols + 1)[0]) > 1
        got = squares_signed_distance(occ)
        ex = exact_sd(occ, 1.0, (0.0, 0.0), np.argwhere(np.ones_like(occ))[:, ::-1].astype(float)).reshape(occ.shape)
        assert np.all(np.sign(got) == np.sign(ex))
        assert np.all(np.abs(got) <= np.abs(ex) + EXACT)  # never farther than the truth
        near = np.abs(ex) <= halo
        assert np.allclose(got[near], ex[near], atol=EXACT)
        assert np.all(np.abs(got) >= np.abs(ex) - slack - EXACT)
    assert banded >= 30


# --------------------------------------------------------------------------- the bounds
@settings(max_examples=60, deadline=None)
@given(grids)
def test_never_more_than_a_quarter_cell_optimistic_nor_a_cell_pessimistic(spec):
    data = random_cells(spec)
    w = world_of(data, res=0.1)
    sdf = w.sdf(0.05)  # the requested resolution is not used: the map's lattice
    assert sdf.resolution == pytest.approx(0.1)
    pts = probe_points(w.grid, np.random.default_rng(spec[-1]))
    ex = exact_sd(w.grid.occupied(), 0.1, w.grid.origin, pts)
    got = sdf.distance(pts)
    if not w.grid.occupied().any():
        assert np.all(got > 0) and sdf.optimism_m == 0.0
        return
    assert sdf.optimism_m == pytest.approx(0.025)
    assert np.max(got - ex) <= GRID_OPTIMISM_CELLS * 0.1 + EXACT
    assert np.max(got - ex) <= sdf.optimism_m + EXACT
    assert np.min(got - ex) >= -PESSIMISM_CELLS * 0.1 - EXACT
    # and World.distance uses the same field
    assert np.allclose(w.distance(pts), got, atol=EXACT)


def test_bounds_hold_on_seeded_random_maps_with_dense_probes(rng):
    worst_hi, worst_lo = -np.inf, np.inf
    for _ in range(25):
        rows, cols = rng.integers(3, 16, 2)
        data = np.where(rng.random((rows, cols)) < rng.choice([0.05, 0.25, 0.5, 0.8]), 100, 0)
        data[rng.random((rows, cols)) < 0.1] = -1
        w = world_of(data, res=0.05, origin=(-1.0, 2.0))
        if not w.grid.occupied().any():
            continue
        pts = probe_points(w.grid, rng, n=4000)
        e = w.sdf(0.05).distance(pts) - exact_sd(w.grid.occupied(), 0.05, w.grid.origin, pts)
        worst_hi, worst_lo = max(worst_hi, e.max()), min(worst_lo, e.min())
    assert worst_hi <= 0.25 * 0.05 + EXACT
    assert worst_lo >= -PESSIMISM_CELLS * 0.05 - EXACT


def test_margin_is_needed_inside_a_block_whose_diagonal_neighbours_are_free():
    """The case that makes the margin necessary: exact samples would read 1/√2 cell high at the block centre."""
    occ = np.ones((4, 4), bool)
    occ[0, 0] = occ[0, 3] = occ[3, 0] = occ[3, 3] = False
    x = np.array([[1.5, 1.5]])  # centre of the 2x2 inner block, world = cells with origin (0, 0)
    ex = exact_sd(occ, 1.0, (0, 0), x)[0]
    raw = squares_signed_distance(occ)[1:3, 1:3].mean()
    assert ex == pytest.approx(-math.sqrt(2.0)) and raw - ex == pytest.approx(1 / math.sqrt(2.0))
    got = SignedDistanceField.from_cells(occ, 1.0, (0, 0)).distance(x)[0]
    assert got - ex == pytest.approx(0.25, abs=EXACT)  # the proven bound is attained here


def test_local_bound_for_mixed_dual_cells():
    """Case (C) of the proof in maps/sdf.py, checked numerically (a computer-assisted step).

    For each of the 14 mixed 2x2 patterns: upper bounds of the four samples (occupied <= -1/2 - m; free =
    1/2 next to an occupied cell of the block, <= 1/√2 diagonal to one) against a lower bound of the true
    distance (the block with everything around it occupied), on a 201² grid over the dual cell; plus the
    grid's Lipschitz slack (the difference is (2.35 + 1)-Lipschitz, points are within 0.0036 of the grid).
    """
    n = 201
    u = np.linspace(0.0, 1.0, n)
    X, Y = np.meshgrid(u, u)
    P = np.column_stack([X.ravel(), Y.ravel()])
    cells = np.array([[0, 0], [1, 0], [0, 1], [1, 1]], float)
    fx, fy = P[:, 0], P[:, 1]
    w = np.column_stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy])

    def sq(c):
        q = np.maximum(np.abs(P - c) - 0.5, 0.0)
        return np.hypot(q[:, 0], q[:, 1])

    edge = np.minimum.reduce([P[:, 0] + 0.5, 1.5 - P[:, 0], P[:, 1] + 0.5, 1.5 - P[:, 1]])
    worst = -np.inf
    for pat in itertools.product([False, True], repeat=4):
        if sum(pat) in (0, 4):
            continue
        d_u = edge.copy()
        d_f = np.full(len(P), np.inf)
        v = []
        for i, occ in enumerate(pat):
            if occ:
                d_u = np.minimum(d_u, sq(cells[i]))
                v.append(-0.5 - GRID_MARGIN_CELLS)
            else:
                d_f = np.minimum(d_f, sq(cells[i]))
                adj = any(pat[j] and np.abs(cells[j] - cells[i]).sum() == 1 for j in range(4))
                v.append(0.5 if adj else math.sqrt(0.5))
        s_lb = np.where(d_u > 0, d_u, -d_f)
        worst = max(worst, float(np.max(w @ np.array(v) - s_lb)))
    slack = 3.35 * math.sqrt(2.0) / (2 * (n - 1))
    assert worst + slack < GRID_OPTIMISM_CELLS
    # cases (A) and (B): the margin closes (A) exactly at 1/4; (B) is sqrt(β² + ρ²) - β <= 1/4
    assert 1 / math.sqrt(2.0) - GRID_MARGIN_CELLS == pytest.approx(GRID_OPTIMISM_CELLS)
    beta = np.minimum.reduce([fx + 0.5, 1.5 - fx, fy + 0.5, 1.5 - fy])
    rho2 = fx * (1 - fx) + fy * (1 - fy)
    assert np.max(np.sqrt(beta ** 2 + rho2) - beta) <= 0.25 + EXACT


# --------------------------------------------------------------------------- posts and thin walls
def test_single_cell_posts_are_in_the_field():
    rng = np.random.default_rng(3)
    data = np.zeros((60, 80), np.int16)
    posts = set()
    while len(posts) < 25:
        r, c = int(rng.integers(1, 59)), int(rng.integers(1, 79))
        if all(abs(r - a) > 2 or abs(c - b) > 2 for a, b in posts):
            posts.add((r, c))
    for r, c in posts:
        data[r, c] = 100
    w = world_of(data, res=0.05, origin=(0.025, 0.025))
    for res in (0.05, 0.1, 0.173):  # whatever the scenario asks for
        sdf = w.sdf(res)
        rc = np.array(sorted(posts))
        centre = w.grid.cell_to_world(rc)
        assert np.all(sdf.distance(centre) <= -(0.5 + GRID_MARGIN_CELLS) * 0.05 + EXACT)
        # a straight line through a post (any direction) meets negative values
        for ang in (0.0, 0.4, np.pi / 4, 1.3):
            t = np.linspace(-0.1, 0.1, 401)
            line = centre[:, None, :] + t[None, :, None] * np.array([np.cos(ang), np.sin(ang)])
            assert np.all(sdf.distance(line.reshape(-1, 2)).reshape(len(rc), -1).min(axis=1) < 0)
        # the corners of a post read at most a quarter cell (true distance 0 there)
        corners = centre[:, None, :] + 0.025 * np.array([[1, 1], [-1, 1], [1, -1], [-1, -1]])
        assert np.all(sdf.distance(corners.reshape(-1, 2)) <= 0.25 * 0.05 + EXACT)


@pytest.mark.parametrize("kind", ["row", "column", "staircase"])
def test_one_cell_walls_cannot_be_crossed_unseen(kind):
    data = np.zeros((30, 30), np.int16)
    if kind == "row":
        data[14, 3:27] = 100
        a, b = np.array([0.5, 0.2]), np.array([0.5, 1.3])
    elif kind == "column":
        data[3:27, 14] = 100
        a, b = np.array([0.2, 0.5]), np.array([1.3, 0.5])
    else:  # diagonal cells touching at corners only: the squares still form a closed barrier
        for i in range(30):
            data[i, i] = 100
        a, b = np.array([0.1, 1.4]), np.array([1.4, 0.1])
    w = world_of(data, res=0.05, origin=(0.0, 0.0))
    sdf = w.sdf(0.05)
    t = np.linspace(0.0, 1.0, 4001)[:, None]
    seg = a + t * (b - a)
    d = sdf.distance(seg)
    if kind == "staircase":  # crossing exactly at a shared corner (true distance 0): at most a quarter cell
        assert d.min() <= 0.25 * 0.05 + EXACT
        # with the optimism bound as margin, a body of radius 0 is flagged (what the planner does)
        assert d.min() - sdf.optimism_m <= EXACT
    else:  # the crossing passes the wall's centre line, where the field is -(1/2 + m) cell all along
        assert d.min() < -0.5 * 0.05
        cells = np.argwhere(w.grid.occupied())
        line = w.grid.cell_to_world(cells)
        mid = 0.5 * (line[1:] + line[:-1])
        assert np.all(sdf.distance(np.vstack([line, mid])) <= -(0.5 + GRID_MARGIN_CELLS) * 0.05 + EXACT)


# --------------------------------------------------------------------------- worlds
def test_grid_world_sdf_ignores_the_requested_resolution_and_covers_the_bounds():
    data = np.zeros((12, 9), np.int16)
    data[5, 4] = 100
    w = world_of(data, res=0.1, origin=(0.05, 0.05))
    a, b = w.sdf(0.02), w.sdf(0.5)
    assert a is b  # cached: one field per world
    assert a.resolution == pytest.approx(0.1) and np.array_equal(a.values, b.values)
    x0, y0, x1, y1 = w.bounds
    corners = np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]])
    assert np.all(a.contains(corners))
    # the samples sit on the map cells' centres (origin = a cell centre, one free ring outside)
    assert np.allclose((a.origin - w.grid.origin) / 0.1, np.round((a.origin - w.grid.origin) / 0.1), atol=EXACT)
    with pytest.raises(MapValueError, match="resolution"):
        w.sdf(0.0)
    with pytest.raises(MapValueError, match="primitives-only"):
        w.sdf(0.1, method="exact")
    with pytest.raises(MapValueError, match="occupancy grid"):
        World(bounds=(0, 0, 1, 1)).sdf(0.1, method="cells")


def test_bounds_larger_than_the_grid_are_free_and_covered(rng):
    data = np.zeros((10, 10), np.int16)
    data[4:6, 4:6] = 100
    g = OccupancyGrid(data=data, resolution=0.1, origin=(0.05, 0.05))  # extent [0, 1]²
    w = World(bounds=(-0.73, -0.4, 1.61, 1.2), grid=g)
    sdf = w.sdf(0.1)
    assert np.all(sdf.contains(np.array([[-0.73, -0.4], [1.61, 1.2]])))
    pts = np.column_stack([rng.uniform(-0.73, 1.61, 3000), rng.uniform(-0.4, 1.2, 3000)])
    # exact reference on a grid enlarged to the bounds (outside cells free)
    big = np.zeros((40, 40), bool)
    big[10:20, 10:20] = g.occupied()
    ex = exact_sd(big, 0.1, g.origin - 1.0, pts)
    e = sdf.distance(pts) - ex
    assert e.max() <= 0.025 + EXACT and e.min() >= -PESSIMISM_CELLS * 0.1 - EXACT


def test_bounds_smaller_than_the_grid_crop_the_field_but_keep_outside_obstacles():
    data = np.zeros((20, 20), np.int16)
    data[10, 15] = 100  # just right of the bounds below
    g = OccupancyGrid(data=data, resolution=0.1, origin=(0.05, 0.05))
    w = World(bounds=(0.0, 0.0, 1.42, 2.0), grid=g)
    sdf = w.sdf(0.1)
    assert sdf.extent[2] >= 1.42 and sdf.extent[2] < 1.42 + 0.1 + EXACT and sdf.extent[0] <= 0.0
    p = np.array([[1.4, 1.05]])  # 0.1 m left of the post's square [1.5, 1.6] x [1.0, 1.1]
    assert sdf.distance(p)[0] == pytest.approx(0.1, abs=EXACT)


def test_primitives_in_a_grid_world_combine_by_min():
    data = np.zeros((20, 20), np.int16)
    data[5, 5] = 100
    g = OccupancyGrid(data=data, resolution=0.1, origin=(0.05, 0.05))
    circ = Circle(center=(1.5, 1.5), radius=0.2)
    w = World(bounds=g.extent, grid=g, primitives=(circ,))
    only = World(bounds=g.extent, grid=g)
    sdf, ref = w.sdf(0.1), only.sdf(0.1)
    assert sdf.shape == ref.shape and np.all(sdf.values <= ref.values + EXACT)
    pts = sdf.origin + np.argwhere(np.ones(sdf.shape))[:, ::-1] * 0.1
    assert np.allclose(sdf.values.ravel(), np.minimum(ref.values.ravel(), circ.signed_distance(pts)), atol=EXACT)
    assert sdf.optimism_m == pytest.approx(0.1 * SAMPLED_OPTIMISM_CELLS)  # a thin primitive can hide between samples
    assert ref.optimism_m == pytest.approx(0.025)


def test_optimism_attribute_semantics():
    v = np.zeros((3, 4))
    assert SignedDistanceField(v, 0.5, (0, 0)).optimism_m == pytest.approx(0.5 / math.sqrt(2.0))
    assert SignedDistanceField(v, 0.5, (0, 0), optimism_m=0.1).optimism_m == 0.1
    assert SignedDistanceField(v, 0.5, (0, 0), optimism_m=math.inf).optimism_m == math.inf
    for bad in (-0.1, float("nan")):
        with pytest.raises(MapValueError, match="optimism_m"):
            SignedDistanceField(v, 0.5, (0, 0), optimism_m=bad)
    f = SignedDistanceField(v, 0.5, (0, 0))
    with pytest.raises(AttributeError):
        f.optimism_m = 0.0
    occ = np.zeros((4, 4), bool)
    occ[1, 1] = True
    assert SignedDistanceField.from_cells(occ, 0.2, (0, 0)).optimism_m == pytest.approx(0.05)
    assert SignedDistanceField.from_occupancy(occ, 0.2, (0, 0)).optimism_m == pytest.approx(0.2 * math.sqrt(2.0))
    assert SignedDistanceField.from_cells(np.zeros((3, 3), bool), 0.2, (0, 0)).optimism_m == 0.0
    prim = World(bounds=(0, 0, 2, 2), primitives=(Circle(center=(1, 1), radius=0.3),))
    assert prim.sdf(0.1).optimism_m == pytest.approx(0.1 / math.sqrt(2.0))
    assert prim.sdf(0.1, method="edt").optimism_m == math.inf  # rasterising loses thin obstacles
    assert World(bounds=(0, 0, 2, 2)).sdf(0.1).optimism_m == 0.0
    assert "optimism_m" in repr(f)


def test_primitive_samples_reach_their_stated_bound():
    """A small disc at the centre of four samples: the sampled field reads ~res/√2 high — the bound is tight."""
    c = Circle(center=(1.05, 1.05), radius=1e-3)
    sdf = World(bounds=(0, 0, 2, 2), primitives=(c,)).sdf(0.1)
    e = sdf.distance([[1.05, 1.05]])[0] - c.signed_distance(np.array([[1.05, 1.05]]))[0]
    assert e == pytest.approx(0.1 / math.sqrt(2.0), abs=EXACT) and e <= sdf.optimism_m + EXACT


def test_outside_the_samples_the_extension_keeps_the_bound(rng):
    data = np.zeros((8, 8), np.int16)
    data[0, 3] = data[7, 7] = 100
    w = world_of(data, res=0.1, origin=(0.0, 0.0))
    sdf = w.sdf(0.1)
    pts = rng.uniform(-1.0, 1.8, (3000, 2))
    big = np.zeros((40, 40), bool)
    big[15:23, 15:23] = w.grid.occupied()
    ex = exact_sd(big, 0.1, (-1.5, -1.5), pts)
    assert np.max(sdf.distance(pts) - ex) <= sdf.optimism_m + EXACT


# --------------------------------------------------------------------------- a real map_server map
def test_bundled_arena5_map(rng):
    yaml_path = resources.files("maps.data.maps") / "arena5.yaml"
    with resources.as_file(yaml_path) as p:
        m = read_map(p)
    g = m.grid
    w = World(bounds=g.extent, grid=g)
    sdf = w.sdf(0.1)  # a coarser request still gives the map's lattice
    assert sdf.resolution == pytest.approx(m.resolution) and sdf.optimism_m == pytest.approx(m.resolution / 4)
    occ = g.occupied()
    assert occ.any() and (~occ).any()
    centres = g.cell_centers()
    assert np.all(sdf.distance(centres[occ.ravel()]) < 0)
    assert np.all(sdf.distance(centres[~occ.ravel()]) >= 0.5 * m.resolution - EXACT)
    x0, y0, x1, y1 = g.extent
    pts = np.column_stack([rng.uniform(x0, x1, 3000), rng.uniform(y0, y1, 3000)])
    pts = np.vstack([pts, centres[rng.choice(len(centres), 500)] + 0.5 * m.resolution])  # cell corners
    e = sdf.distance(pts) - exact_sd(occ, m.resolution, g.origin, pts)
    assert e.max() <= 0.25 * m.resolution + EXACT
    assert e.min() >= -PESSIMISM_CELLS * m.resolution - EXACT
