"""FormationGraph: incidence matrices, neighbour arrays, validation messages."""

import numpy as np
import pytest

from controllers.graph import FormationGraph
from controllers.scenario import load_scenario


def test_incidence_matrices_stack_relative_positions():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(5, 3))
    be = np.array([[0, 1], [1, 2], [2, 0], [3, 4], [4, 1], [0, 3]])
    g = FormationGraph.from_edges(5, be, [[0, 2], [4, 3]], p)
    E, Eo = g.incidence, g.incidence_out
    assert E.shape == Eo.shape == (5, 6)
    np.testing.assert_array_equal(E.T @ p, p[be[:, 0]] - p[be[:, 1]])  # (E^T kron I3) p
    np.testing.assert_array_equal(Eo.T @ p, p[be[:, 0]])
    assert np.all(E.sum(axis=0) == 0) and np.all(Eo.sum(axis=0) == 1)
    np.testing.assert_array_equal(g.distance_incidence.T @ p, p[[0, 4]] - p[[2, 3]])
    assert (g.m_bearing, g.m_distance) == (6, 2)


def test_neighbour_arrays_match_the_edge_list():
    sc = load_scenario("cube8")
    g = FormationGraph.from_scenario(sc)
    be = sc.bearing_edges
    for a in range(g.n):
        assert sorted(g.out_neighbors(a).tolist()) == sorted(be[be[:, 0] == a, 1].tolist())
        assert sorted(g.in_neighbors(a).tolist()) == sorted(be[be[:, 1] == a, 0].tolist())
        assert np.all(be[g.out_edge_ids(a), 0] == a) and np.all(be[g.in_edge_ids(a), 1] == a)
    assert g.out_ptr[-1] == g.in_ptr[-1] == len(be)
    g2 = FormationGraph.from_edges(3, [[0, 1]], [[2, 0]])
    assert g2.distance_neighbors(0).tolist() == [2] and g2.in_neighbors(2).tolist() == []
    with pytest.raises(ValueError):
        g.bearing_edges[0, 0] = 3  # read-only


@pytest.mark.parametrize("n,be,de,p,match", [
    (3, [[0, 3]], None, None, r"bearing_edges\[0\] = \[0, 3\]: agent id out of range"),
    (3, [[0, -1]], None, None, "out of range"),
    (3, [[1, 1]], None, None, r"bearing_edges\[0\] = \[1, 1\]: self-loop"),
    (3, [[0, 1], [1, 2], [0, 1]], None, None, r"bearing_edges\[2\] = \[0, 1\]: duplicate of bearing_edges\[0\]"),
    (3, [[0, 1]], [[0, 2], [2, 0]], None, r"distance_edges\[1\] = \[2, 0\]: duplicate.*unordered"),
    (3, [[0, 1]], [[2, 2]], None, r"distance_edges\[0\].*self-loop"),
    (3, [[0, 1.5]], None, None, "integers"),
    (3, [[0, 1, 2]], None, None, r"shape \(m, 2\)"),
    (3, [[0, 1], [1, 2]], None, [[0, 0, 0], [1, 0, 0], [1, 0, 0]], r"bearing_edges\[1\] = \[1, 2\]: agents 1 and 2 have coincident"),
    (3, [[0, 1]], None, [[0, 0, 0], [1, 0, 0]], r"p_target: expected shape \(3, 3\)"),
    (0, [], None, None, "positive integer"),
])
def test_validation_names_the_problem(n, be, de, p, match):
    with pytest.raises(ValueError, match=match):
        FormationGraph.from_edges(n, be, de, p)


def test_reversed_bearing_edge_is_not_a_duplicate():
    g = FormationGraph.from_edges(2, [[0, 1], [1, 0]])
    assert g.m_bearing == 2 and g.incidence.tolist() == [[1, -1], [-1, 1]]
