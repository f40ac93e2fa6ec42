"""maps.topology.topology_adjacency and maps.world.has_obstacles: the one builder / the one test (issue 12)."""
import numpy as np
import pytest

from maps import Circle, OccupancyGrid, World
from maps.errors import MapValueError
from maps.topology import topology_adjacency
from maps.world import has_obstacles


class E(ValueError):
    pass


def test_adjacency_rows_receive_from_columns_and_pinning():
    A, b = topology_adjacency(["a", "b", "c"], {"b": ["a"], "c": ["a", "b"]}, ["a"], strict=True)
    assert np.array_equal(A, [[0, 0, 0], [1, 0, 0], [1, 1, 0]]) and A.dtype == float
    assert np.array_equal(b, [1, 0, 0]) and b.dtype == float


def test_sub_team_skips_outsiders_strict_refuses_them():
    A, b = topology_adjacency(["b", "c"], {"a": ["b"], "c": ["a", "b"]}, ["a", "c"])
    assert np.array_equal(A, [[0, 0], [1, 0]]) and np.array_equal(b, [0, 1])
    with pytest.raises(E, match="topology names unknown agent 'x'; agents are a, b"):
        topology_adjacency(["a", "b"], {"x": ["a"]}, strict=True, error=E)
    with pytest.raises(E, match="agent 'a' receives from unknown agent 'x'"):
        topology_adjacency(["a", "b"], {"a": ["x"]}, strict=True, error=E)
    with pytest.raises(E, match="agent 'a' cannot receive from itself"):
        topology_adjacency(["a", "b"], {"a": ["a"]}, strict=True, error=E)
    with pytest.raises(MapValueError, match=r"pinned agent 'x' is not in the team \(a, b\)"):
        topology_adjacency(["a", "b"], {}, ["x"], strict=True)


def test_comm_graph_uses_the_builder():
    from controllers.errors import GraphError
    from controllers.graph import CommGraph

    g = CommGraph.from_neighbours(("a", "b"), {"b": ["a"]}, ["a"])
    assert np.array_equal(g.adjacency, [[0, 0], [1, 0]]) and np.array_equal(g.pinning, [1, 0])
    with pytest.raises(GraphError, match="cannot receive from itself"):
        CommGraph.from_neighbours(("a", "b"), {"b": ["b"]}, ["a"])


def test_has_obstacles():
    b = (0.0, 0.0, 2.0, 2.0)
    assert not has_obstacles(None) and not has_obstacles(World(bounds=b)) and not World(bounds=b).has_obstacles
    assert World(bounds=b, primitives=(Circle(center=(1.0, 1.0), radius=0.2),)).has_obstacles
    empty = OccupancyGrid(data=np.zeros((4, 4), dtype=np.int8), resolution=0.5, origin=(0.0, 0.0))
    assert World(bounds=b, grid=empty).has_obstacles  # a grid counts even with no occupied cell (as before)
    assert not has_obstacles(object())  # duck-typed: no primitives, no grid
