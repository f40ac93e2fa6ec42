"""Signed distance field: EDT reference values, analytic distances, gradients, outside-grid behaviour."""
import numpy as np
import pytest

from maps import Circle, MapValueError, Rectangle, SignedDistanceField, World
from tests.tolerances import EXACT, FD_JACOBIAN


def test_7x7_block_exact_edt_values():
    occ = np.zeros((7, 7), bool)
    occ[2:5, 2:5] = True
    sdf = SignedDistanceField.from_occupancy(occ, 1.0, (0.0, 0.0))
    v = sdf.values
    assert v[0, 0] == pytest.approx(2.8284271, abs=1e-6)  # corner: sqrt(8) to cell (2, 2)
    assert v[3, 3] == pytest.approx(-2.0, abs=EXACT)  # centre of the block
    assert v[1, 3] == pytest.approx(1.0, abs=EXACT)  # free, edge-adjacent
    assert v[2, 3] == pytest.approx(-1.0, abs=EXACT)  # occupied, edge-adjacent
    # rows = y: querying the world point of cell (row 1, col 3) = (x 3, y 1) gives that value
    assert sdf.distance([[3.0, 1.0]])[0] == pytest.approx(1.0, abs=EXACT)


def test_resolution_and_origin_scale_values():
    occ = np.zeros((7, 7), bool)
    occ[2:5, 2:5] = True
    sdf = SignedDistanceField.from_occupancy(occ, 0.1, (-1.0, 2.0))
    assert sdf.values[3, 3] == pytest.approx(-0.2, abs=EXACT)
    assert sdf.distance([[-1.0 + 0.3, 2.0 + 0.3]])[0] == pytest.approx(-0.2, abs=EXACT)


@pytest.mark.parametrize("prim", [
    Circle(center=(2.0, 2.5), radius=0.7),
    Rectangle(center=(2.5, 2.0), size=(1.2, 0.6), angle=0.4),
])
def test_edt_sdf_matches_analytic_distance(prim):
    """EDT error is bounded by about one cell; we test away from medial axes (|d| > 0.2 m)."""
    res = 0.02
    world = World(bounds=(0, 0, 5, 5), primitives=(prim,))
    sdf = world.sdf(res, method="edt")
    rng = np.random.default_rng(0)
    pts = rng.uniform(0.3, 4.7, size=(4000, 2))
    exact = prim.signed_distance(pts)
    # keep points where the nearest-surface point is unique enough (away from the skeleton of the shape)
    keep = exact > -0.15 if prim.kind == "rectangle" else np.ones(len(pts), bool)
    err = np.abs(sdf.distance(pts[keep]) - exact[keep])
    assert err.max() <= 1.0 * res + 1e-9  # one cell: EDT measures centre-to-centre, half a cell each side


def test_exact_world_sdf_equals_analytic_at_cell_centres():
    c = Circle(center=(1.0, 1.0), radius=0.4)
    sdf = World(bounds=(0, 0, 2, 2), primitives=(c,)).sdf(0.1, method="exact")
    centres = sdf.origin + np.array([[0.3, 0.7]])
    assert sdf.distance(centres)[0] == pytest.approx(c.signed_distance(centres)[0], abs=EXACT)


def test_gradient_matches_finite_differences(rng):
    c = Circle(center=(2.0, 2.0), radius=0.5)
    sdf = World(bounds=(0, 0, 4, 4), primitives=(c,)).sdf(0.05)
    pts = rng.uniform(0.2, 3.8, size=(300, 2))
    # avoid cell boundaries where the bilinear interpolant has kinks
    frac = ((pts - sdf.origin) / sdf.resolution) % 1.0
    pts = pts[np.all((frac > 0.01) & (frac < 0.99), axis=1)]
    h = 1e-6
    g = sdf.gradient(pts)
    fd = np.column_stack([(sdf.distance(pts + [h, 0]) - sdf.distance(pts - [h, 0])) / (2 * h),
                          (sdf.distance(pts + [0, h]) - sdf.distance(pts - [0, h])) / (2 * h)])
    assert np.max(np.abs(g - fd)) < FD_JACOBIAN
    # and it approximates the true gradient (unit vector away from the circle) where far from the centre
    far = np.hypot(*(pts - c.center).T) > 0.8
    true = (pts[far] - c.center) / np.hypot(*(pts[far] - c.center).T)[:, None]
    assert np.max(np.abs(g[far] - true)) < 0.05  # bilinear of an exact field: O(res / distance)


def test_outside_grid_is_extended_and_consistent():
    sdf = SignedDistanceField(np.full((5, 5), 1.0), 1.0, (0.0, 0.0))
    p = np.array([[-2.0, 2.0], [6.0, 6.0], [2.0, 2.0]])
    d, g = sdf.distance_and_gradient(p)
    assert d[0] == pytest.approx(1.0 - 2.0)
    assert d[1] == pytest.approx(1.0 - np.hypot(2.0, 2.0))
    assert d[2] == pytest.approx(1.0)
    assert g[0] == pytest.approx([1.0, 0.0])  # pointing back into the grid
    assert g[1] == pytest.approx([-1 / np.sqrt(2), -1 / np.sqrt(2)])
    assert list(sdf.contains(p)) == [False, False, True]
    h = 1e-6
    fd = (sdf.distance(p + [h, 0]) - sdf.distance(p - [h, 0])) / (2 * h)
    assert np.allclose(fd, g[:, 0], atol=FD_JACOBIAN)


def test_vectorised_shapes():
    sdf = SignedDistanceField(np.zeros((3, 4)), 0.5, (0, 0))
    assert sdf.distance(np.zeros((10, 2))).shape == (10,)
    assert sdf.gradient(np.zeros((10, 2))).shape == (10, 2)
    assert sdf.distance([0.1, 0.1]).shape == (1,)


def test_empty_and_full_occupancy_are_finite():
    e = SignedDistanceField.from_occupancy(np.zeros((4, 4), bool), 0.5, (0, 0))
    f = SignedDistanceField.from_occupancy(np.ones((4, 4), bool), 0.5, (0, 0))
    assert np.all(e.values > 0) and np.all(np.isfinite(e.values))
    assert np.all(f.values < 0)


@pytest.mark.parametrize("values,res,origin,match", [
    (np.zeros((1, 5)), 1.0, (0, 0), "2x2"),
    (np.zeros((3, 3)), 0.0, (0, 0), "resolution"),
    (np.zeros((3, 3)), -1.0, (0, 0), "resolution"),
    (np.full((3, 3), np.nan), 1.0, (0, 0), "finite"),
    (np.zeros((3, 3)), 1.0, (0, np.nan), "origin"),
    (np.zeros((3, 3)), 1.0, (0, 0, 0), "origin"),
])
def test_bad_sdf_input(values, res, origin, match):
    with pytest.raises(MapValueError, match=match):
        SignedDistanceField(values, res, origin)


def test_bad_points_shape():
    sdf = SignedDistanceField(np.zeros((3, 3)), 1.0, (0, 0))
    with pytest.raises(MapValueError, match=r"\(N, 2\)"):
        sdf.distance(np.zeros((4, 3)))


def test_window_answers_as_the_whole_field_inside_its_extent():
    """SignedDistanceField.window: the samples over a box (widened to whole cells, clipped to the grid) as a field of
    their own, which gives the same distance and gradient inside its extent (1e-12: the same bilinear cells) and
    keeps the optimism; a box with too few samples gives None."""
    sdf = World(bounds=(0, 0, 6, 4), primitives=(Rectangle(center=[3.0, 2.0], size=[1.0, 0.6]),)).sdf(0.05)
    win = sdf.window([2.03, 1.01], [4.47, 2.99])
    x0, y0, x1, y1 = win.extent
    assert x0 <= 2.03 and y0 <= 1.01 and x1 >= 4.47 and y1 >= 2.99 and x1 - x0 < 2.6
    assert win.optimism_m == sdf.optimism_m and win.resolution == sdf.resolution
    P = np.random.default_rng(1).uniform([x0, y0], [x1, y1], size=(500, 2))
    np.testing.assert_allclose(win.distance(P), sdf.distance(P), atol=1e-12, rtol=0)
    np.testing.assert_allclose(win.gradient(P), sdf.gradient(P), atol=1e-12, rtol=0)
    clipped = sdf.window([-5.0, -5.0], [0.5, 0.5])
    assert np.allclose(clipped.extent[:2], sdf.extent[:2]) and clipped.extent[2] < 0.6  # clipped at the grid's corner
    assert sdf.window([10.0, 10.0], [11.0, 11.0]) is None and sdf.window([1.0, 1.0], [1.04, 1.04]) is None


def test_distance_at_is_distance_for_one_point():
    """The scalar lookup of the control loops (a tracker's clearance every step) is the vectorised one's value
    exactly (0 difference: the same floating-point operations), on the grid, on its edges and outside it."""
    from maps import Rectangle, World

    sdf = World(bounds=(0, 0, 10, 6), primitives=(Rectangle(center=[4.0, 3.0], size=[1.0, 2.0]),)).sdf(0.05)
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(sdf.extent[:2]), np.asarray(sdf.extent[2:])
    P = np.vstack([rng.uniform(lo - 1.0, hi + 1.0, size=(3000, 2)), [lo, hi, [lo[0], hi[1]], [4.0, 3.0]]])
    np.testing.assert_array_equal(np.array([sdf.distance_at(x, y) for x, y in P]), sdf.distance(P))
