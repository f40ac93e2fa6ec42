"""maps.live_map: observed obstacles from simulated scans, REP 117 ranges, tile change sets, incremental SDF.

Tolerances: the incremental SDF is compared with a full SignedDistanceField.from_cells rebuild clipped at
influence_m (the documented invariant, maps/live_map.py).  Both take square roots of the same integer
lattice distances and apply the same margin and scale, so they agree to float rounding: EXACT (1e-9 m).
Log-odds are float32: sums of a few terms are compared to 1e-6 (float32 has 24 bits, values <= 3.5).
"""
from __future__ import annotations

import numpy as np
import pytest

from maps import MapValueError, OccupancyGrid, Rectangle, World
from maps.errors import MapError
from maps.live_map import LiveMap, add_boxes
from maps.mapserver import read_map
from maps.raycast import LidarSpec, scan
from maps.sdf import GRID_MARGIN_CELLS, SignedDistanceField
from tests.tolerances import EXACT

F32 = 1e-6  # float32 log-odds, a few additions of O(1) values
SPEC = LidarSpec()  # LDS-01: 360 beams, 1°, 0.12..3.5 m
ARGS = (0.0, SPEC.angle_increment, SPEC.range_min, SPEC.range_max)
BOX = Rectangle(center=(4.013, 3.021), size=(0.6, 0.6))  # off the lattice's half-cell lines (no ties)
EMPTY = World(bounds=(0.0, 0.0, 6.0, 6.0))
WITH_BOX = World(bounds=(0.0, 0.0, 6.0, 6.0), primitives=(BOX,))
POSE = (2.0, 3.0, 0.3)


def _near_box(lm: LiveMap, cells: np.ndarray, tol: float) -> np.ndarray:
    xy = lm.origin + cells[:, ::-1] * lm.resolution
    return WITH_BOX.primitive_distance(xy) <= tol


def _clipped_rebuild(lm: LiveMap) -> np.ndarray:
    full = SignedDistanceField.from_cells(lm.occupied(), lm.resolution, lm.origin).values
    D = lm.influence_m
    return np.clip(full, -(D + GRID_MARGIN_CELLS * lm.resolution), D)


def _tiles_of_diff(lm: LiveMap, before: np.ndarray, after: np.ndarray) -> frozenset:
    r, c = np.nonzero(before != after)
    return frozenset(zip((r // lm.tile).tolist(), (c // lm.tile).tolist()))


# --------------------------------------------------------------------------- observed obstacles
def test_box_appears_then_clears_along_beams():
    lm = LiveMap.from_world(EMPTY, 0.05, decay_per_s=0.0)
    assert not lm.occupied().any()
    for i in range(3):
        lm.integrate_scan(POSE, scan(POSE, WITH_BOX, SPEC), *ARGS, t=0.2 * i)
    obs = np.argwhere(lm.observed())
    # the face the LiDAR sees: 0.6 m of face at 0.05 m cells, about 12 cells (hits round to cell centres)
    assert len(obs) >= 10
    # every observed cell is a hit cell: its centre within half a cell diagonal of the box (no false positives)
    assert _near_box(lm, obs, 0.05 * np.sqrt(0.5)).all()
    assert np.allclose(lm.log_odds[tuple(obs.T)], 3 * 0.85, atol=F32)
    # box removed: each scan clears -0.4 along the beams; 3 hits (2.55) need 7 free passes
    for i in range(6):
        lm.integrate_scan(POSE, scan(POSE, EMPTY, SPEC), *ARGS, t=1.0 + 0.2 * i)
    assert lm.observed().sum() == len(obs)
    lm.integrate_scan(POSE, scan(POSE, EMPTY, SPEC), *ARGS, t=3.0)
    assert not lm.observed().any()
    assert lm.observed().shape == lm.occupied().shape == (121, 121)  # bounded: the static map's shape


def test_pending_changed_boxes_stay_the_distinct_windows_however_many_scans():
    """The boxes waiting for the next replan (add_boxes, as the replan hook and service collect them from every
    scan's last_update) hold each changed window once: a window reported by 30 scans with no replan between is one
    box, another window is added (a numpy row counts as its tuple), and the order is first-seen."""
    lm = LiveMap.from_world(EMPTY, 0.05, decay_per_s=0.0)
    lm.integrate_scan(POSE, scan(POSE, WITH_BOX, SPEC), *ARGS, t=0.0)
    lm.sdf()
    first = lm.last_update.boxes
    assert first
    pending = []
    for _ in range(30):  # the same windows reported by every scan until a replan takes them
        add_boxes(pending, first)
    assert pending == [tuple(b) for b in dict.fromkeys(first)]
    add_boxes(pending, [np.array(pending[0]), (0.0, 0.0, 1.0, 1.0)])
    assert pending[-1] == (0.0, 0.0, 1.0, 1.0) and len(pending) == len(set(first)) + 1


def test_unseen_obstacle_decays_away():
    lm = LiveMap.from_world(EMPTY, 0.05, decay_per_s=1.0)
    lm.integrate_scan(POSE, scan(POSE, WITH_BOX, SPEC), *ARGS, t=0.0)
    lm.integrate_scan(POSE, scan(POSE, WITH_BOX, SPEC), *ARGS, t=0.1)  # decays 0.1 first: 0.85 - 0.1 + 0.85
    obs = lm.observed()
    assert obs.sum() >= 10
    assert np.allclose(lm.log_odds[obs], 1.6, atol=F32)
    assert lm.decay(1.0) == frozenset()  # 1.6 - 0.9 = 0.7 > 0: still there, nothing changed
    assert np.array_equal(lm.observed(), obs)
    assert lm.decay(0.5) == frozenset()  # time does not run backwards: no decay, no un-decay
    assert np.allclose(lm.log_odds[obs], 0.7, atol=F32)
    before = lm.occupied()
    changed = lm.decay(1.8)  # 0.7 - 0.8 -> clamped at the prior 0
    assert not lm.observed().any()
    assert changed == _tiles_of_diff(lm, before, lm.occupied()) != frozenset()
    assert np.all(lm.log_odds == 0.0)  # the free cells' negative log-odds decayed back to 0 too (not below)


def test_static_cells_fixed_or_clearable():
    static = np.zeros((40, 40), bool)
    static[18:22, 30:34] = True  # 0.2 m block at x 1.5..1.65, y 0.9..1.05 (res 0.05)
    fixed = LiveMap(static, 0.05, (0.0, 0.0), decay_per_s=0.0)
    free = LiveMap(static, 0.05, (0.0, 0.0), decay_per_s=0.0, static_is_fixed=False)
    ranges = np.full(1, np.inf)
    for t in range(20):  # one beam along y = 1.0 through the block, clearing to 3 m
        fixed.integrate_scan((0.2, 1.0, 0.0), ranges, 0.0, 0.01, 0.1, 3.0, t=float(t))
        free.integrate_scan((0.2, 1.0, 0.0), ranges, 0.0, 0.01, 0.1, 3.0, t=float(t))
    assert np.array_equal(fixed.occupied(), static) and not fixed.observed().any()
    assert not free.occupied()[20, 30:34].any()  # l_max 3.5 cleared by 20 x -0.4 (clamped at -2)
    assert free.occupied()[18, 30:34].all()  # rows the beam did not cross stay
    assert np.allclose(free.sdf().values, _clipped_rebuild(free), atol=EXACT, rtol=0)


def test_team_mates_are_excluded_but_box_is_not():
    mates = (np.array([[2.0, 3.0], [3.0, 4.2]]), np.array([0.105, 0.105]))  # the scanner itself and a mate
    ranges = scan(POSE, WITH_BOX, SPEC, other_agents=mates)
    plain = LiveMap.from_world(EMPTY, 0.05, decay_per_s=0.0)
    plain.integrate_scan(POSE, ranges, *ARGS, t=0.0)
    lm = LiveMap.from_world(EMPTY, 0.05, decay_per_s=0.0)
    lm.integrate_scan(POSE, ranges, *ARGS, t=0.0, exclude=mates)
    seen = np.argwhere(plain.observed())
    assert (~_near_box(plain, seen, 0.05)).sum() >= 3  # without exclusion the mate shows up as an obstacle
    obs = np.argwhere(lm.observed())
    assert len(obs) >= 10 and _near_box(lm, obs, 0.05 * np.sqrt(0.5)).all()  # with it: only the box
    with pytest.raises(MapValueError):
        lm.integrate_scan(POSE, ranges, *ARGS, t=0.0, exclude=(np.zeros((2, 2)), np.array([0.1, np.nan])))


def test_an_excluded_return_leaves_the_cell_it_lands_in_as_it_was():
    """A return inside an excluded circle (a team mate, a tracked person) is no hit, and the beam clears the cells
    before it but not the one it lands in: a person standing against the face of an obstacle the map has observed
    does not erase that face while the person's returns are excluded."""
    lm = LiveMap.from_world(EMPTY, 0.05, decay_per_s=0.0)
    ranges = scan(POSE, WITH_BOX, SPEC)
    for i in range(5):
        lm.integrate_scan(POSE, ranges, *ARGS, t=0.2 * i)
    k = np.flatnonzero(np.isfinite(ranges))
    a = POSE[2] + k * SPEC.angle_increment
    hits = np.column_stack([POSE[0] + ranges[k] * np.cos(a), POSE[1] + ranges[k] * np.sin(a)])
    cells = np.rint((hits - lm.origin) / lm.resolution).astype(int)
    face = lm.log_odds[cells[:, 1], cells[:, 0]].copy()
    assert (face > 0).all()
    # the same returns, every one excluded (a disc round each)
    lm.integrate_scan(POSE, ranges, *ARGS, t=1.0, exclude=(hits, np.full(len(hits), 0.02)))
    np.testing.assert_array_equal(lm.log_odds[cells[:, 1], cells[:, 0]], face)
    mid = np.rint(((0.5 * (hits + np.asarray(POSE[:2]))) - lm.origin) / lm.resolution).astype(int)
    assert (lm.log_odds[mid[:, 1], mid[:, 0]] < 0).all()  # the beams still clear on their way


# --------------------------------------------------------------------------- REP 117 ranges
def _one_beam(r, *, rmin=0.12, rmax=2.0, pose=(1.0, 1.0, 0.0), shape=(40, 80)):
    lm = LiveMap(np.zeros(shape, bool), 0.05, (0.0, 0.0), decay_per_s=0.0)
    changed = lm.integrate_scan(pose, [r], 0.0, 0.01, rmin, rmax, t=0.0)
    return lm, changed


def test_ranges_inf_clears_to_range_max():
    lm, changed = _one_beam(np.inf)
    L = lm.log_odds
    assert np.allclose(L[20, 20:60], -0.4, atol=F32)  # x = 1.0 .. 2.95: clear up to range_max 2.0 m
    assert L[20, 61:].max() == 0.0 and np.count_nonzero(L) == 41  # cells 20..60 only (3.0 m is the end)
    assert changed == frozenset() and not lm.occupied().any()  # free cells were already free


def test_ranges_finite_hit_wins_over_free():
    lm, changed = _one_beam(1.0)
    L = lm.log_odds
    assert np.isclose(L[20, 40], 0.85, atol=F32)  # the hit cell (x = 2.0), not cleared
    assert np.allclose(L[20, 20:40], -0.4, atol=F32)  # free up to, not including, the hit cell
    assert np.count_nonzero(L) == 21
    assert changed == frozenset({(0, 1)})  # cell (20, 40) is in tile (20 // 32, 40 // 32)


@pytest.mark.parametrize("r", [np.nan, -np.inf, 0.05, 2.5, -1.0])
def test_ranges_invalid_are_ignored(r):
    lm, changed = _one_beam(r)  # NaN, -inf, below range_min 0.12, above range_max 2.0, negative
    assert changed == frozenset() and not np.any(lm.log_odds)


def test_one_scan_counts_a_cell_once_and_clamps():
    lm = LiveMap(np.zeros((40, 80), bool), 0.05, (0.0, 0.0), decay_per_s=0.0, l_max=2.0, l_min=-1.0)
    ranges = np.full(50, 1.0)  # 50 beams 1e-4 rad apart: the same cells
    lm.integrate_scan((1.0, 1.0, 0.0), ranges, 0.0, 1e-4, 0.1, 3.0, t=0.0)
    assert np.isclose(lm.log_odds[20, 40], 0.85, atol=F32)
    assert np.allclose(lm.log_odds[20, 20:40], -0.4, atol=F32)
    for t in range(1, 5):
        lm.integrate_scan((1.0, 1.0, 0.0), ranges, 0.0, 1e-4, 0.1, 3.0, t=float(t))
    assert lm.log_odds[20, 40] == 2.0 and np.all(lm.log_odds[20, 20:40] == -1.0)  # clamped


def test_beams_leaving_the_map_are_clipped():
    # pose near the right edge, beams fan out of the map; and a pose outside the map looking in
    lm = LiveMap(np.zeros((40, 40), bool), 0.05, (0.0, 0.0), decay_per_s=0.0)
    lm.integrate_scan((1.9, 1.0, 0.0), np.full(90, np.inf), -np.pi / 4, np.pi / 180, 0.1, 50.0, t=0.0)
    assert np.count_nonzero(lm.log_odds) > 0 and lm.log_odds[:, :30].max() == 0.0
    lm2 = LiveMap(np.zeros((40, 40), bool), 0.05, (0.0, 0.0), decay_per_s=0.0)
    lm2.integrate_scan((-1e6, 1.0, 0.0), [1e6 + 1.0], 0.0, 0.01, 0.1, 2e6, t=0.0)  # hit at x = 1.0
    assert np.isclose(lm2.log_odds[20, 20], 0.85, atol=F32)
    assert np.allclose(lm2.log_odds[20, :20], -0.4, atol=F32) and np.count_nonzero(lm2.log_odds) == 21


# --------------------------------------------------------------------------- tiles and SDF
def test_tile_sets_and_incremental_sdf_match_full_rebuild(rng):
    """Random scans (hits, clearing, decay) on a map with a static wall: after every step the returned
    tiles are exactly those with changed cells, the SDF equals the clipped full rebuild, and the field
    changed only inside last_update.boxes."""
    static = np.zeros((128, 160), bool)
    static[60:100, 20:26] = True  # a wall 2 m long, 0.3 m thick
    static[10:50, 100:150] = True  # a block 2 m x 2.5 m: deeper than influence_m inside
    lm = LiveMap(static, 0.05, (-1.0, 2.0), tile=16, decay_per_s=2.0, influence_m=0.4)
    prev = lm.sdf().values.copy()
    assert lm.last_update.full
    assert np.allclose(prev, _clipped_rebuild(lm), atol=EXACT, rtol=0)
    t = 0.0
    n_partial = 0
    for step in range(25):
        t += float(rng.uniform(0.05, 0.6))
        before = lm.occupied()
        if step % 6 == 5:
            changed = lm.decay(t)
        else:
            pose = (float(rng.uniform(-1, 7)), float(rng.uniform(2, 8.4)), float(rng.uniform(-np.pi, np.pi)))
            ranges = rng.uniform(0.05, 1.1, 90)  # a 1 m LiDAR: a scan touches part of the 8 m x 6.4 m map
            ranges[rng.random(90) < 0.2] = np.inf
            ranges[rng.random(90) < 0.05] = np.nan
            changed = lm.integrate_scan(pose, ranges, -np.pi, 2 * np.pi / 90, 0.12, 1.0, t=t)
        after = lm.occupied()
        assert changed == _tiles_of_diff(lm, before, after)
        assert changed <= lm.changed_tiles()
        if step % 2 == 1:
            pending = lm.changed_tiles()
            region = lm.changed_region()
            assert len(region) == len(pending)
            f = lm.sdf()
            assert lm.changed_tiles() == frozenset() and lm.last_update.tiles_changed == len(pending)
            assert np.allclose(f.values, _clipped_rebuild(lm), atol=EXACT, rtol=0)
            outside = np.ones(f.shape, bool)
            ys = lm.origin[1] + np.arange(f.shape[0]) * lm.resolution
            xs = lm.origin[0] + np.arange(f.shape[1]) * lm.resolution
            for x0, y0, x1, y1 in lm.last_update.boxes:
                outside[np.ix_((ys > y0) & (ys < y1), (xs > x0) & (xs < x1))] = False
            assert np.array_equal(f.values[outside], prev[outside])
            n_partial += 0 < lm.last_update.cells_recomputed < f.values.size and not lm.last_update.full
            prev = f.values.copy()
    assert n_partial >= 4  # windows smaller than the map were exercised


def test_sdf_is_conservative_and_exact_within_influence():
    static = np.zeros((100, 100), bool)
    static[40:60, 70:90] = True
    lm = LiveMap(static, 0.05, (0.0, 0.0), decay_per_s=0.0, influence_m=1.0)
    lm.sdf()
    for i in range(2):  # a box at x ~ 2.3 m seen from (1, 2.5)
        ranges = np.full(60, np.inf)
        ranges[25:35] = 1.3
        lm.integrate_scan((1.0, 2.5, 0.0), ranges, -np.pi / 6, np.pi / 180, 0.12, 3.5, t=float(i))
    f = lm.sdf()
    full = SignedDistanceField.from_cells(lm.occupied(), 0.05, (0.0, 0.0)).values
    near = np.abs(full) <= 1.0  # within influence_m of an obstacle: exact
    assert near.sum() > 1000
    assert np.allclose(f.values[near], full[near], atol=EXACT, rtol=0)
    free = ~lm.occupied()
    assert np.all(f.values[free] <= full[free] + EXACT)  # never larger than the true (unclipped) field
    assert f.optimism_m == pytest.approx(0.05 / 4)
    assert lm.sdf() is f and lm.last_update.windows == 0  # nothing changed: the same field


def test_from_world_grid_and_bundled_map():
    data = np.zeros((30, 40), np.int16)
    data[5:8, 10:20] = 100
    data[20, 30] = -1  # unknown counts as occupied (as World.sdf does)
    g = OccupancyGrid(data=data, resolution=0.1, origin=(1.0, 2.0))
    lm = LiveMap.from_world(World(bounds=g.extent, grid=g))
    assert lm.shape == (30, 40) and np.array_equal(lm.occupied(), g.occupied())
    assert np.allclose(lm.origin, (1.0, 2.0))
    # bounds beyond the grid: cells added around it (free); a primitive in a grid world is rasterised too
    w = World(bounds=(0.5, 2.0, 5.5, 5.0), grid=g, primitives=(Rectangle(center=(1.0, 4.0), size=(0.25, 0.25)),))
    lm = LiveMap.from_world(w)
    assert lm.shape == (31, 51) and np.allclose(lm.origin, (0.5, 2.0))  # x 0.5..5.5, y 2.0..5.0 at 0.1 m
    expect = np.zeros((31, 51), bool)
    expect[:30, 5:45] = g.occupied()
    expect[19:22, 4:7] = True  # centres within the 0.25 m square around (1.0, 4.0)
    assert np.array_equal(lm.occupied(), expect)
    lp = LiveMap.from_world(WITH_BOX, 0.1)  # primitives only: World.rasterise
    assert np.array_equal(lp.occupied(), WITH_BOX.rasterise(0.1).occupied())
    m = read_map(__import__("maps").__path__[0] + "/data/maps/arena5.yaml")
    lm = LiveMap.from_world(World(bounds=m.grid.extent, grid=m.grid))
    assert np.array_equal(lm.occupied(), m.grid.occupied())
    assert np.allclose(lm.sdf().values, _clipped_rebuild(lm), atol=EXACT, rtol=0)


# --------------------------------------------------------------------------- hostile input
@pytest.mark.parametrize("kwargs", [
    dict(static_occupied=np.zeros(10, bool)),
    dict(static_occupied=np.full((5, 5), 0.5)),
    dict(resolution=-0.05),
    dict(resolution=float("nan")),
    dict(origin=(0.0, float("nan"))),
    dict(origin=(1.0,)),
    dict(tile=0),
    dict(influence_m=0.01),
    dict(threshold=-0.1),
    dict(l_free=0.4),
    dict(decay_per_s=-1.0),
])
def test_bad_construction_raises(kwargs):
    args = dict(static_occupied=np.zeros((10, 10), bool), resolution=0.05, origin=(0.0, 0.0))
    args.update(kwargs)
    s, r, o = args.pop("static_occupied"), args.pop("resolution"), args.pop("origin")
    with pytest.raises(MapValueError):
        LiveMap(s, r, o, **args)


@pytest.mark.parametrize("pose, ranges, extra", [
    ((np.nan, 0.0, 0.0), [1.0], {}),
    ((0.0, 0.0), [1.0], {}),
    ("abc", [1.0], {}),
    ((0.0, 0.0, 0.0), [[1.0, 2.0]], {}),
    ((0.0, 0.0, 0.0), ["x"], {}),
    ((0.0, 0.0, 0.0), [], {}),
    ((0.0, 0.0, 0.0), [1.0], dict(range_min=2.0, range_max=1.0)),
    ((0.0, 0.0, 0.0), [1.0], dict(angle_increment=np.inf)),
    ((0.0, 0.0, 0.0), [1.0], dict(t=np.nan)),
    ((1e12, 0.0, 0.0), [1.0], {}),
    ((0.0, 0.0, 0.0), [1.0], dict(exclude=(np.zeros((5000, 2)), np.ones(5000)))),
    ((0.0, 0.0, 0.0), [1.0], dict(exclude=(np.zeros((2, 2)), np.ones(3)))),
    ((0.0, 0.0, 0.0), [1.0], dict(exclude="mates")),
])
def test_bad_scan_raises(pose, ranges, extra):
    lm = LiveMap(np.zeros((10, 10), bool), 0.05, (0.0, 0.0))
    a = dict(angle_min=0.0, angle_increment=0.01, range_min=0.1, range_max=3.0, t=0.0)
    a.update(extra)
    with pytest.raises(MapValueError) as exc:
        lm.integrate_scan(pose, ranges, **a)
    assert isinstance(exc.value, (MapError, ValueError))
    assert not np.any(lm.log_odds)  # nothing half-applied


def test_persistent_cells_are_those_occupied_without_a_break():
    """persistent(min_age): a cell hit at every scan for 4 s is persistent at min_age 3 s; one hit for 1 s and then
    seen free again (a person walking on) is not, and its 'since' time restarts when it is hit again."""
    from maps.live_map import LiveMap, add_boxes

    lm = LiveMap(np.zeros((40, 40), bool), 0.05, (0.0, 0.0), decay_per_s=0.0)
    ranges_hit = np.full(360, np.inf)
    ranges_hit[0] = 1.0  # beam 0 (+x) hits at x = 1.0 from (0.05, 1.0)
    free = np.full(360, np.inf)
    for k in range(6):  # 0 … 1 s: hit
        lm.integrate_scan((0.05, 1.0, 0.0), ranges_hit, 0.0, np.pi / 180, 0.12, 3.5, 0.2 * k)
    assert lm.persistent(0.5).any() and not lm.persistent(3.0).any()
    for k in range(6, 16):  # seen free for 2 s: cleared
        lm.integrate_scan((0.05, 1.0, 0.0), free, 0.0, np.pi / 180, 0.12, 3.5, 0.2 * k)
    assert not lm.observed().any() and not lm.persistent(0.0).any()
    for k in range(16, 37):  # hit again from 3.2 s to 7.2 s
        lm.integrate_scan((0.05, 1.0, 0.0), ranges_hit, 0.0, np.pi / 180, 0.12, 3.5, 0.2 * k)
    assert lm.persistent(3.0).any() and not lm.persistent(4.5).any()  # since restarted at 3.2 s
    d = lm.distance_to_persistent([[1.05, 1.0], [3.0, 1.0]], 3.0)
    assert d[0] <= 0.05 + 1e-9 and d[1] == pytest.approx(2.0, abs=0.06)  # one cell of tolerance (0.05 m lattice)
