import numpy as np
import pytest

from dat_mesh.errors import GraphError
from dat_mesh.model.graph import Topology

FIG2A = [(1, 2), (1, 3), (2, 4), (3, 4), (4, 5), (4, 6), (5, 6)]

PAPER_L = np.array([
    [2, -1, -1, 0, 0, 0],
    [-1, 2, 0, -1, 0, 0],
    [-1, 0, 2, -1, 0, 0],
    [0, -1, -1, 4, -1, -1],
    [0, 0, 0, -1, 2, -1],
    [0, 0, 0, -1, -1, 2],
])
PAPER_B = np.array([
    [1, 1, 0, 0, 0, 0, 0],
    [-1, 0, 1, 0, 0, 0, 0],
    [0, -1, 0, 1, 0, 0, 0],
    [0, 0, -1, -1, 1, 1, 0],
    [0, 0, 0, 0, -1, 0, 1],
    [0, 0, 0, 0, 0, -1, -1],
])


def test_fig2a_matrices_match_the_paper():
    g = Topology.from_edges(6, FIG2A)
    np.testing.assert_array_equal(g.laplacian(), PAPER_L)
    np.testing.assert_array_equal(g.incidence(), PAPER_B)
    np.testing.assert_array_equal(g.incidence() @ g.incidence().T, g.laplacian())  # Lemma 1
    np.testing.assert_array_equal(g.incidence_sparse().toarray(), PAPER_B)
    assert abs(g.lambda2() - 0.7639) < 1e-4


def test_edge_order_in_the_file_does_not_matter():
    g = Topology.from_edges(6, [(6, 5), (4, 6), (5, 4), (4, 3), (4, 2), (3, 1), (2, 1)])
    np.testing.assert_array_equal(g.incidence(), PAPER_B)


def test_fig2b_agent6_disconnected_induced_graph():
    g = Topology.from_edges(6, FIG2A)
    live = np.array([1, 1, 1, 1, 1, 0], bool)
    sub = g.induced(live)
    assert sub.edges_one_based() == [[1, 2], [1, 3], [2, 4], [3, 4], [4, 5]]
    assert g.components(live) == [[0, 1, 2, 3, 4]]
    assert g.induced_lambda2(live) > 0
    assert g.neighbours(3) == [1, 2, 4, 5]


def test_hub_leaving_splits_the_graph():
    g = Topology.from_edges(6, FIG2A)
    live = np.array([1, 1, 1, 0, 1, 1], bool)
    assert g.components(live) == [[0, 1, 2], [4, 5]]
    assert not g.is_connected(live)


@pytest.mark.parametrize("edges, words", [
    ([(3, 9)], "edge (3, 9) names agent 9, but the network has 6 agents"),
    ([(2, 2)], "self loop"),
    ([(1, 2), (2, 1)], "listed twice"),
])
def test_bad_edges_are_named(edges, words):
    with pytest.raises(GraphError, match=words.replace("(", r"\(").replace(")", r"\)")):
        Topology.from_edges(6, edges)
