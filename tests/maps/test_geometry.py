"""Primitives: exact signed distances, validation, rasterisation."""
import numpy as np
import pytest

from maps import Circle, MapValueError, Polygon, Rectangle, Wall, World, wrap_angle
from tests.tolerances import EXACT


def test_wrap_angle_range():
    a = np.linspace(-20, 20, 2001)
    w = wrap_angle(a)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    assert np.allclose(np.sin(w), np.sin(a)) and np.allclose(np.cos(w), np.cos(a))
    assert wrap_angle(-np.pi) == pytest.approx(np.pi)


def test_circle_distance():
    c = Circle(center=(1, 2), radius=0.5)
    assert c.signed_distance([[1, 2], [2.5, 2]]) == pytest.approx([-0.5, 1.0])


def test_rectangle_rotated_distance():
    r = Rectangle(center=(0, 0), size=(2, 1), angle=np.pi / 2)  # now 1 wide in x, 2 tall in y
    d = r.signed_distance([[0, 0], [0, 2], [1, 0], [1.5, 2.0]])
    assert d == pytest.approx([-0.5, 1.0, 0.5, np.hypot(1.0, 1.0)], abs=EXACT)


def test_concave_polygon_inside_outside():
    L = Polygon(vertices=[(0, 0), (2, 0), (2, 1), (1, 1), (1, 2), (0, 2)])
    d = L.signed_distance([[0.5, 0.5], [1.5, 1.5], [1.5, 0.5]])
    assert d[0] < 0 and d[2] < 0
    assert d[1] == pytest.approx(0.5, abs=EXACT)  # in the notch: 0.5 from the inner corner edges


def test_wall_is_thick_segment():
    w = Wall(start=(0, 0), end=(2, 0), thickness=0.2)
    assert w.signed_distance([[1, 0], [1, 1], [3, 0]]) == pytest.approx([-0.1, 0.9, 1.0], abs=EXACT)


@pytest.mark.parametrize("make,match", [
    (lambda: Circle(center=(0, 0), radius=0), "radius"),
    (lambda: Circle(center=(0, np.nan), radius=1), "center"),
    (lambda: Polygon(vertices=[(0, 0), (1, 1)]), "vertices"),
    (lambda: Polygon(vertices=[(0, 0), (1, 1), (2, 2)]), "zero area"),
    (lambda: Rectangle(center=(0, 0), size=(1, -1)), "size"),
    (lambda: Wall(start=(0, 0), end=(0, 0)), "coincide"),
    (lambda: World(bounds=(0, 0, -1, 1)), "bounds"),
])
def test_bad_primitives(make, match):
    with pytest.raises(MapValueError, match=match):
        make()


def test_rasterise_marks_cells_whose_centre_is_inside():
    w = World(bounds=(0, 0, 1, 1), primitives=(Rectangle(center=(0.5, 0.5), size=(0.41, 0.41)),))
    g = w.rasterise(0.1)
    assert g.shape == (11, 11)
    occ = g.occupied()
    assert occ[5, 5] and not occ[0, 0]
    assert occ.sum() == 25  # centres at 0.3..0.7 inclusive in both axes (boundary counts as inside)


def test_world_distance_is_min_over_primitives():
    w = World(bounds=(0, 0, 10, 10), primitives=(Circle(center=(2, 2), radius=1), Wall(start=(6, 0), end=(6, 10), thickness=0.2)))
    assert w.distance([[4, 2], [5, 8]]) == pytest.approx([1.0, 0.9])
