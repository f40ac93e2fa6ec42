"""Formation shapes, widths, formation sets and the formation parameter section."""
import math

import numpy as np
import pytest

from controllers.errors import ControllerError, ControllerValueError
from controllers.formation import (FormationParams, FormationSet, FormationShape, custom, formation_from_scenario,
                                   formation_length, formation_width, grid, hexagon, line, regular_polygon,
                                   rotate_offsets, scale_offsets, shape_offsets, square, triangle)
from maps.scenario import list_scenarios, load_scenario
from tests.tolerances import EXACT


def _pairwise(P):
    d = np.hypot(*(P[:, None] - P[None]).transpose(2, 0, 1))
    return d[np.triu_indices(len(P), 1)]


def test_named_shapes_are_centred_with_the_requested_size():
    for sh in (line(5, 0.4), triangle(1.2), square(1.0), hexagon(1.0), grid(4, 4, 0.5), regular_polygon(5, 2.0)):
        assert np.allclose(sh.centroid, 0.0, atol=EXACT), sh.name
    assert np.allclose(_pairwise(triangle(1.2).offsets), 1.2, atol=EXACT)
    assert np.allclose(np.hypot(*hexagon(1.0).offsets.T), 1.0, atol=EXACT)
    assert np.allclose(hexagon(1.0).offsets[1], [0.5, math.sqrt(3) / 2], atol=EXACT)  # counter-clockwise from +x
    sq = square(1.0).offsets
    assert np.allclose(sq, [[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]], atol=EXACT)
    ln = line(3, 0.5, heading=math.pi / 2).offsets
    assert np.allclose(ln, [[0, 0.5], [0, 0], [0, -0.5]], atol=EXACT)  # front first along the heading
    g = grid(2, 3, 1.0, spacing_y=2.0).offsets
    assert np.allclose(g[0], [-1.0, 1.0]) and np.allclose(g[5], [1.0, -1.0])  # row-major from the top-left
    assert grid(4, 4, 0.5).n == 16


def test_width_is_measured_perpendicular_to_travel():
    sq = square(1.0)
    assert sq.width(0.0) == pytest.approx(1.0, abs=EXACT)
    assert sq.width(math.pi / 4) == pytest.approx(math.sqrt(2), abs=EXACT)  # diagonal across the travel
    assert sq.width(0.0, body_radius=0.105) == pytest.approx(1.21, abs=EXACT)
    ln = line(4, 0.5)  # a column along x
    assert ln.width(0.0) == pytest.approx(0.0, abs=EXACT)
    assert ln.width(math.pi / 2) == pytest.approx(1.5, abs=EXACT)
    assert ln.length(0.0) == pytest.approx(1.5, abs=EXACT)
    w = formation_width(sq.offsets, np.array([0.0, math.pi / 4, math.pi / 2]))
    assert np.allclose(w, [1.0, math.sqrt(2), 1.0], atol=EXACT)
    assert formation_length(sq.offsets, math.pi / 4) == pytest.approx(math.sqrt(2), abs=EXACT)
    assert sq.min_width(0.0, body_radius=0.1, clearance=0.3) == pytest.approx(1.5, abs=EXACT)


def test_scale_rotate_and_shape_in_the_travel_frame():
    sq = square(1.0)
    r = sq.rotated(math.pi / 2)
    assert np.allclose(r.offsets, np.roll(sq.offsets, -1, axis=0), atol=EXACT)  # corner k -> corner k+1
    assert np.allclose(rotate_offsets(r.offsets, -math.pi / 2), sq.offsets, atol=EXACT)
    assert np.allclose(sq.scaled(2.0).offsets, 2 * sq.offsets)
    assert np.allclose(scale_offsets(sq.offsets, (1.0, 0.5)), sq.offsets * [1.0, 0.5])
    # heading +x: lateral is y, along-track is x
    s = shape_offsets(sq.offsets, 0.0, 0.5, 0.8)
    assert np.allclose(s, sq.offsets * [0.8, 0.5], atol=EXACT)
    # heading +y: lateral is -x, along-track y
    s = shape_offsets(sq.offsets, math.pi / 2, 0.5, 0.8)
    assert np.allclose(s, sq.offsets * [0.5, 0.8], atol=EXACT)
    assert sq.shaped(0.0, 0.5, 0.8).width(0.0) == pytest.approx(0.5, abs=EXACT)


def test_invalid_shapes_raise_controller_errors():
    with pytest.raises(ControllerValueError, match="share the slot"):
        FormationShape(offsets=[[0, 0], [1, 0], [0, 0]])
    with pytest.raises(ControllerValueError, match="finite"):
        FormationShape(offsets=[[0, 0], [np.nan, 0]])
    with pytest.raises(ControllerValueError, match=r"\(n, 2\)"):
        FormationShape(offsets=[[0, 0, 0]])
    with pytest.raises(ControllerValueError):
        square(-1.0)
    with pytest.raises(ControllerValueError):
        grid(0, 3, 1.0)
    with pytest.raises(ControllerValueError):
        regular_polygon(2, 1.0)
    with pytest.raises(ControllerError):  # the package base catches it too
        line(3, float("inf"))
    with pytest.raises(ValueError):  # and so does the built-in
        scale_offsets(square(1).offsets, -1.0)


def test_custom_offsets_are_kept_unless_centred():
    off = [[0.0, 0.0], [-0.8, 0.8], [-0.8, -0.8]]
    assert np.allclose(custom(off).offsets, off)
    assert np.allclose(custom(off, centre=True).centroid, 0.0, atol=EXACT)
    assert custom(off).offsets.flags.writeable is False


def test_formation_set_orders_widest_first():
    sq, ln = square(1.0), line(4, 0.5, heading=0.0)
    fs = FormationSet(shapes=(sq, ln), min_widths=(1.5, 0.5))
    assert fs.n_formations == 2 and fs.n_agents == 4 and fs.stack.shape == (2, 4, 2)
    with pytest.raises(ControllerValueError, match="strictly decrease"):
        FormationSet(shapes=(sq, ln), min_widths=(0.5, 1.5))
    with pytest.raises(ControllerValueError, match="strictly decrease"):
        FormationSet(shapes=(sq, ln), min_widths=(1.0, 1.0))
    with pytest.raises(ControllerValueError, match="same number"):
        FormationSet(shapes=(sq, triangle(1.0)), min_widths=(1.5, 0.5))
    with pytest.raises(ControllerValueError, match="one value per formation"):
        FormationSet(shapes=(sq, ln), min_widths=(1.5,))
    with pytest.raises(ControllerValueError, match="at least two"):
        FormationSet(shapes=(sq,), min_widths=(1.5,))
    auto = FormationSet.from_shapes((sq, ln), heading=0.0, body_radius=0.105, clearance=0.3)
    assert np.allclose(auto.min_widths, [1.0 + 0.21 + 0.3, 0.21 + 0.3], atol=EXACT)
    with pytest.raises(ControllerValueError, match="strictly decrease"):  # a line across the travel is not narrower
        FormationSet.from_shapes((sq, ln), heading=math.pi / 2, body_radius=0.105, clearance=0.3)


def test_formations_from_the_bundled_scenarios():
    sc = load_scenario("ch6_hetero")
    ids, shape, fset = formation_from_scenario(sc)
    assert ids == ("r1", "r2", "r3", "r4")  # the quadrotor is not a formation member
    assert np.allclose(fset.min_widths, [1.5, 0.5])
    assert np.allclose(shape.offsets, fset.shapes[0].offsets)
    assert np.allclose(fset.shapes[1].offsets[:, 1], 0.0)  # the line
    ids, shape, fset = formation_from_scenario(load_scenario("ch5_gap"))
    assert fset is None and shape.n == 4 and shape.name == "square"


@pytest.mark.parametrize("name", list_scenarios())
def test_every_bundled_formation_section_is_accepted(name):
    sc = load_scenario(name)
    p = FormationParams.from_section(sc.section("formation"))
    for k, v in sc.section("formation").items():
        assert getattr(p, k) == v


def test_formation_params_validation():
    with pytest.raises(ControllerValueError, match="unknown formation parameter"):
        FormationParams.from_section({"clerance": 0.3})
    with pytest.raises(ControllerValueError, match=r"p must be in \(0, 1\]"):
        FormationParams(p=1.5)
    with pytest.raises(ControllerValueError):
        FormationParams(clearance=float("nan"))
    with pytest.raises(ControllerValueError, match="height_min"):
        FormationParams(height_min=2.0, height_max=1.0)
    with pytest.raises(ControllerValueError, match="true or false"):
        FormationParams(share_weights=1)
    assert FormationParams(scale_rate=math.inf).scale_rate == math.inf
    p = FormationParams(body_radius=0.1, clearance=0.3)
    assert p.separation == pytest.approx(0.2) and p.min_gap == pytest.approx(0.5)
