from fractions import Fraction

import numpy as np
import pytest

from agentd.core.graph import (
    Edge,
    Graph,
    adjacency,
    is_strongly_connected,
    laplacian,
    omega,
    unreachable_pairs,
)
from agentd.core.laws.psillakis import consensus_point
from agentd.formats.topology import load

from conftest import FIRST, SECOND


@pytest.mark.parametrize("path", [FIRST, SECOND])
def test_shipped_graph_has_the_papers_omega_and_consensus_point(path):
    topo = load(path)
    w = omega(topo.graph)
    expected = [Fraction(2, 9), Fraction(2, 9), Fraction(2, 9), Fraction(3, 9)]
    assert np.allclose(w, [float(f) for f in expected], rtol=0, atol=1e-15)
    assert topo.predicted_consensus() == pytest.approx(8 / 3, abs=1e-14)


def test_omega_is_a_left_null_vector_and_graph_is_unbalanced():
    graph = load(FIRST).graph
    L = laplacian(graph)
    w = omega(graph)
    assert np.abs(w @ L).max() < 1e-14
    assert w.sum() == pytest.approx(1.0, abs=1e-15)
    assert (w > 0).all()
    # Unbalanced: column sums are not all zero, so omega is not uniform.
    assert np.abs(L.sum(axis=0)).max() > 0.5


def test_laplacian_is_d_minus_a_in_the_papers_convention():
    # a_12 = 3 means agent 1 listens to agent 2 with weight 3.
    graph = Graph(("1", "2", "3"), (Edge("1", "2", 3.0), Edge("2", "3", 1.0),
                                    Edge("3", "1", 0.5)))
    A = adjacency(graph)
    assert A[0, 1] == 3.0 and A[1, 0] == 0.0
    L = laplacian(graph)
    assert np.array_equal(L, np.diag(A.sum(axis=1)) - A)
    assert np.abs(L.sum(axis=1)).max() == 0.0                 # rows sum to zero
    assert (L - np.diag(np.diag(L)) <= 0).all()
    eig = np.linalg.eigvals(L)
    assert sorted(abs(eig))[0] < 1e-12
    assert (np.sort_complex(eig)[1:].real > 0).all()          # others in the right half-plane
    assert graph.in_neighbours("1") == (("2", 3.0),)
    assert graph.out_neighbours("1") == ("3",)


def test_strong_connectivity():
    cycle = Graph(("a", "b", "c"), (Edge("b", "a", 1), Edge("c", "b", 1), Edge("a", "c", 1)))
    assert is_strongly_connected(cycle)
    chain = Graph(("a", "b", "c"), (Edge("b", "a", 1), Edge("c", "b", 1)))
    assert not is_strongly_connected(chain)
    assert ("b", "a") in unreachable_pairs(chain)


def test_consensus_point_weights_xbar_by_omega():
    cycle = Graph(("a", "b"), (Edge("a", "b", 1.0), Edge("b", "a", 3.0)))
    w = omega(cycle)
    # a_ab = 1, a_ba = 3: L = [[1, -1], [-3, 3]], omega L = 0 gives omega = [3/4, 1/4].
    assert np.allclose(w, [0.75, 0.25], atol=1e-15)
    assert consensus_point(w, [1.0, 5.0], [0.1, 0.1]) == pytest.approx(2.0, abs=1e-14)
