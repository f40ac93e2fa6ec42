"""controllers.graph: local errors against the definition, spanning-tree validation."""
import numpy as np
import pytest

from controllers.errors import GraphError
from controllers.graph import CommGraph, local_errors
from tests.tolerances import EXACT


def test_local_errors_match_the_sum_definition(rng):
    n = 7
    A = (rng.random((n, n)) < 0.4).astype(float)
    np.fill_diagonal(A, 0)
    b = np.zeros(n)
    b[0] = 1
    A[1:, 0] = 1  # everyone hears agent 0 -> spanning tree
    g = CommGraph(ids=[f"a{i}" for i in range(n)], adjacency=A, pinning=b)
    x = rng.normal(size=(n, 2))
    delta = rng.normal(size=(n, 2))
    xvl = rng.normal(size=2)
    e = local_errors(g.M, g.pinning, x - delta, xvl)
    for i in range(n):
        ref = sum(A[i, j] * (x[i] - x[j] - (delta[i] - delta[j])) for j in range(n)) + b[i] * (x[i] - xvl - delta[i])
        assert np.allclose(e[i], ref, atol=EXACT)
    assert np.allclose(g.gamma, A.sum(1) + b)


def test_spanning_tree_error_names_unreachable_agents():
    with pytest.raises(GraphError, match="c, d") as ei:
        CommGraph.from_neighbours(["a", "b", "c", "d"], {"b": ["a"], "c": ["d"], "d": ["c"]}, pinned=["a"])
    assert ei.value.unreachable == ("c", "d")
    assert isinstance(ei.value, ValueError)
    with pytest.raises(GraphError, match="no directed spanning tree"):
        CommGraph.from_neighbours(["a", "b"], {"a": ["b"], "b": ["a"]}, pinned=[])


def test_directed_chain_is_valid_but_reverse_is_not():
    CommGraph.from_neighbours(["a", "b", "c"], {"b": ["a"], "c": ["b"]}, ["a"])
    CommGraph.from_neighbours(["a", "b", "c"], {"a": ["b"], "b": ["c"]}, ["c"])  # VL -> c -> b -> a
    with pytest.raises(GraphError, match="b, c"):  # VL -> a only; b hears c, c hears nobody
        CommGraph.from_neighbours(["a", "b", "c"], {"a": ["b"], "b": ["c"]}, ["a"])


def test_bad_graph_inputs():
    with pytest.raises(GraphError, match="a_ii"):
        CommGraph(ids=["a", "b"], adjacency=[[1, 0], [1, 0]], pinning=[1, 0])
    with pytest.raises(GraphError, match="shape|must be"):
        CommGraph(ids=["a", "b"], adjacency=np.zeros((3, 3)), pinning=[1, 0])
    with pytest.raises(GraphError, match="non-negative"):
        CommGraph(ids=["a"], adjacency=[[0]], pinning=[-1])
    with pytest.raises(GraphError, match="unknown agent"):
        CommGraph.from_neighbours(["a"], {"z": ["a"]}, ["a"])
    with pytest.raises(GraphError, match="itself"):
        CommGraph.from_neighbours(["a", "b"], {"b": ["b"]}, ["a"])


def test_constructors_and_round_trip():
    g = CommGraph.complete(["a", "b", "c"], pinned=["b"])
    assert g.neighbours("a") == ("b", "c") and g.pinning.tolist() == [0, 1, 0]
    d = g.to_dict()
    g2 = CommGraph.from_neighbours(d["ids"], d["receives"], d["pinned"])
    assert np.array_equal(g2.adjacency, g.adjacency) and np.array_equal(g2.pinning, g.pinning)
    assert np.all(CommGraph.independent(["x", "y"]).gamma == 1)
