"""Dynamic leader selection (SPEC §5.1, Table 5.1) and the topology built from the leaders."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controllers.errors import ControllerValueError, GraphError
from controllers.formation import (TABLE_5_1_SIDES, LeaderFaces, build_topology, grid, hexagon, hull_vertices, line,
                                   select_leaders, select_leaders_batch, square, table_5_1_quadrant)
from controllers.formation.shapes import formation_from_scenario
from controllers.graph import CommGraph, unreachable_agents
from maps.scenario import load_scenario

SQ = square(1.0).offsets


def _table_leaders(offsets, g_local):
    """The corners on the side Table 5.1 names for this local goal."""
    side = np.array(TABLE_5_1_SIDES[table_5_1_quadrant(g_local)])
    proj = offsets @ side
    return np.flatnonzero(proj >= proj.max() - 1e-12)


def test_table_5_1_verbatim():
    assert table_5_1_quadrant((0.0, 1.0)) == "green"
    assert table_5_1_quadrant((-1.0, 0.0)) == "blue"
    assert table_5_1_quadrant((1.0, 0.0)) == "yellow"
    assert table_5_1_quadrant((0.0, -1.0)) == "red"
    # the '>=' puts every boundary into the quadrant with the larger y
    assert list(table_5_1_quadrant(np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]))) == ["green", "green", "blue", "yellow"]


@pytest.mark.parametrize("quadrant,angles", [
    ("yellow", np.linspace(-44, 44, 23)), ("green", np.linspace(46, 134, 23)),
    ("blue", np.linspace(136, 224, 23)), ("red", np.linspace(226, 314, 23)),
])
def test_square_leaders_match_table_5_1_in_each_quadrant(quadrant, angles):
    centre = np.array([2.0, -1.0])
    for deg in angles:
        g = 3.0 * np.array([math.cos(math.radians(deg)), math.sin(math.radians(deg))])
        assert table_5_1_quadrant(g) == quadrant
        got = select_leaders(SQ, centre, centre + g)
        assert got.tolist() == _table_leaders(SQ, g).tolist(), deg
        assert len(got) == 2
        assert select_leaders(SQ, centre, centre + g, n_leaders=2).tolist() == got.tolist()


def test_square_leaders_on_the_sector_boundaries_follow_table_5_1():
    for g in ([1, 1], [-1, 1], [-1, -1], [1, -1]):
        g = np.array(g, float)
        assert select_leaders(SQ, (0, 0), g).tolist() == _table_leaders(SQ, g).tolist()
        assert select_leaders(SQ, (0, 0), g, n_leaders=2).tolist() == _table_leaders(SQ, g).tolist()


def test_scenario_square_ordering():
    sc = load_scenario("ch5_gap")
    ids, shape, _ = formation_from_scenario(sc)
    lead = select_leaders(shape.offsets, np.zeros(2), sc.goals[0])
    assert [ids[i] for i in lead] == ["r2", "r3"]  # the right side leads towards +x (thesis Fig 5.8)


@settings(max_examples=200, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(0.5, 5.0))
def test_hexagon_front_vertices(phi, dist):
    hx = hexagon(1.0).offsets  # vertices at 60°·k
    g = dist * np.array([math.cos(phi), math.sin(phi)])
    got = select_leaders(hx, (0, 0), g)
    assert len(got) == 2
    vert = np.degrees(np.arctan2(hx[:, 1], hx[:, 0]))
    gap = np.abs((vert - math.degrees(phi) + 180) % 360 - 180)
    # the two leaders are the two vertices nearest in angle to the goal bearing (they bracket it)
    assert sorted(np.argsort(gap, kind="stable")[:2].tolist()) == got.tolist() or np.isclose(np.sort(gap)[1], np.sort(gap)[2])
    # the two rules agree away from the sector boundaries (there each breaks its tie within ~1e-9 differently)
    if np.min(np.abs((vert - math.degrees(phi) + 180) % 360 - 180)) > 1e-6:
        assert select_leaders(hx, (0, 0), g, n_leaders=2).tolist() == got.tolist()


def test_hexagon_boundaries_are_deterministic():
    hx = hexagon(1.0).offsets
    for k in range(6):  # a goal straight at vertex k ties two faces: both rules break the tie the same way
        phi = math.radians(60 * k)
        g = np.array([math.cos(phi), math.sin(phi)])
        a = select_leaders(hx, (0, 0), g).tolist()
        assert a == select_leaders(hx, (1, 1), g + 1).tolist() and k in a and len(a) == 2
        assert select_leaders(hx, (0, 0), g, n_leaders=2).tolist() == a


def test_sixteen_agent_grid_edge_and_corner_leaders():
    gr = grid(4, 4, 1.0).offsets
    corners = hull_vertices(gr)
    assert sorted(corners.tolist()) == [0, 3, 12, 15]
    for goal, edge in [((10, 0.5), [3, 7, 11, 15]), ((-0.3, 10), [0, 1, 2, 3]), ((-10, 2), [0, 4, 8, 12]),
                       ((1, -10), [12, 13, 14, 15])]:
        assert select_leaders(gr, (0, 0), goal).tolist() == edge  # all exterior agents may lead: the edge
        lead = select_leaders(gr, (0, 0), goal, candidates=corners)  # only corners may lead: its two corners
        assert lead.tolist() == [edge[0], edge[-1]]
        assert select_leaders(gr, (0, 0), goal, n_leaders=4).tolist() == edge


def test_two_by_three_grid_has_three_leaders_along_its_long_sides():
    g = grid(2, 3, 1.0).offsets  # Fig 5.4(c)
    assert len(select_leaders(g, (0, 0), (0, 5))) == 3
    assert len(select_leaders(g, (0, 0), (5, 0.2))) == 2


def test_column_is_led_by_its_front_agent():
    ln = line(4, 0.5).offsets  # along +x, agent 0 in front
    assert select_leaders(ln, (0, 0), (5, 0.3)).tolist() == [0]
    assert select_leaders(ln, (0, 0), (-5, 0.3)).tolist() == [3]
    assert select_leaders(ln, (0, 0), (0.2, 5)).tolist() == [0, 1, 2, 3]  # travelling sideways: all abreast


def test_leaders_depend_only_on_the_local_goal():
    rng = np.random.default_rng(3)
    P = rng.normal(size=(7, 2))
    for _ in range(20):
        c, g, shift = rng.normal(size=2), rng.normal(size=2) * 4, rng.normal(size=2) * 10
        assert select_leaders(P, c, g).tolist() == select_leaders(P, c + shift, g + shift).tolist()
        assert select_leaders(P, c, g, 3).tolist() == select_leaders(P, c + shift, g + shift, 3).tolist()


def test_batch_selection_matches_single_calls():
    hx = hexagon(1.0).offsets
    rng = np.random.default_rng(5)
    centres = rng.normal(size=(12, 2))
    masks = select_leaders_batch(hx, centres, (4.0, 1.0))
    for c, m in zip(centres, masks):
        assert np.flatnonzero(m).tolist() == select_leaders(hx, c, (4.0, 1.0)).tolist()
    faces = LeaderFaces.from_offsets(hx)
    assert len(faces.normals) == 6


def test_selection_input_errors():
    with pytest.raises(ControllerValueError, match="coincides"):
        select_leaders(SQ, (1, 1), (1, 1))
    with pytest.raises(ControllerValueError, match="exceeds"):
        select_leaders(SQ, (0, 0), (1, 0), n_leaders=5)
    with pytest.raises(ControllerValueError):
        select_leaders(SQ, (0, 0), (np.nan, 0))
    with pytest.raises(ControllerValueError, match="candidate"):
        select_leaders(SQ, (0, 0), (1, 0), candidates=np.zeros(4, bool))
    assert select_leaders(SQ, (0, 0), (1, 0), candidates=[1, 2]).tolist() == [1, 2]  # restricted to the left side


def test_topology_from_leaders_square():
    A, b = build_topology(SQ, [0, 3])  # leaders: the right side
    assert b.tolist() == [1, 0, 0, 1]
    assert A[0, 3] == 1 and A[3, 0] == 1  # leaders receive from each other
    assert np.all(np.diag(A) == 0)
    assert A[1].sum() >= 1 and A[2].sum() >= 1
    assert A[1, 0] == 1 and A[2, 3] == 1  # each follower receives from the leader in front of it
    CommGraph(ids=("a", "b", "c", "d"), adjacency=A, pinning=b)  # accepted by the graph layer


@settings(max_examples=100, deadline=None)
@given(st.integers(2, 16), st.integers(0, 2**31 - 1), st.integers(1, 3))
def test_topology_always_has_a_spanning_tree(n, seed, k):
    rng = np.random.default_rng(seed)
    P = rng.uniform(-3, 3, size=(n, 2))
    lead = rng.choice(n, size=rng.integers(1, n + 1), replace=False)
    A, b = build_topology(P, lead, n_neighbours=k)
    assert unreachable_agents(A, b).size == 0
    assert np.all(np.diag(A) == 0)
    fol = np.setdiff1d(np.arange(n), lead)
    assert np.all(A[fol].sum(axis=1) >= 1) and np.all(A[fol].sum(axis=1) <= k)
    assert np.all(b[lead] == 1) and np.all(b[fol] == 0)


def test_topology_errors():
    with pytest.raises(GraphError, match="no leaders"):
        build_topology(SQ, [])
    with pytest.raises(ControllerValueError):
        build_topology(SQ, [7])
    with pytest.raises(ControllerValueError):
        build_topology(SQ, [0], n_neighbours=0)
