"""Rigidity: closed-form matrix vs finite differences, and the facts of the theory note exactly."""

import itertools
import json

import numpy as np
import pytest
from finite_differences import central_differences_se3

from controllers import rigidity, so3
from controllers.scenario import load_scenario

DIAGONALS = {(0, 7), (7, 0), (1, 6), (6, 1), (2, 5), (5, 2), (3, 4), (4, 3)}


def _generic(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, 3)) * 2.0, so3.exp(rng.normal(size=(n, 3)) * 1.5)


def _rank(p, R, be, de=None):
    return rigidity.rank_info(rigidity.rigidity_matrix(p, R, be, de))["rank"]


COMPLETE4 = np.array([(i, j) for i in range(4) for j in range(4) if i != j])
UNDIRECTED4 = np.array(list(itertools.combinations(range(4), 2)))


def _cube():
    sc = load_scenario("cube8")
    cube24 = np.array([e for e in sc.bearing_edges.tolist() if tuple(e) not in DIAGONALS])
    return sc, cube24


def test_rigidity_matrix_matches_finite_differences():
    # layout: k distance rows of z^2/2, then 3 m bearing rows; columns 3n positions, 3n body eps
    p, R = _generic(5, seed=1)
    be = np.array([[0, 1], [1, 2], [2, 0], [3, 4], [4, 1], [0, 3]])
    de = np.array([[0, 2], [3, 1]])
    M = rigidity.rigidity_matrix(p, R, be, de)
    assert M.shape == (2 + 18, 30)

    def f(pp, RR):
        return np.concatenate([rigidity.distance_function(pp, de), rigidity.bearing_function(pp, RR, be).ravel()])

    h = 1e-6
    d_p, d_eps = central_differences_se3(f, p, R, h)  # (rows, 5, 3) each
    M_fd = np.hstack([d_p.reshape(len(M), 15), d_eps.reshape(len(M), 15)])
    assert np.max(np.abs(M - M_fd)) < 1e-8 * np.max(np.abs(M))


def test_r3s1_matrix_matches_finite_differences_in_yaw():
    rng = np.random.default_rng(2)
    p, yaw = rng.normal(size=(4, 3)), rng.uniform(-3, 3, 4)
    be = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [0, 2]])
    M = rigidity.rigidity_matrix_r3s1(p, yaw, be)
    assert M.shape == (15, 16)
    h = 1e-6
    for a in range(4):
        e = np.zeros(4)
        e[a] = h
        fd = (rigidity.bearing_function(p, so3.yaw_matrix(yaw + e), be)
              - rigidity.bearing_function(p, so3.yaw_matrix(yaw - e), be)).ravel() / (2 * h)
        np.testing.assert_allclose(M[:, 12 + a], fd, atol=1e-8)


def test_trivial_motions_are_in_the_null_space():
    p, R = _generic(6, seed=3)
    be = np.array([(i, j) for i in range(6) for j in range(6) if i != j])
    M = rigidity.rigidity_matrix(p, R, be)
    T = rigidity.trivial_motions(p, R, "se3")
    assert T.shape == (36, 7)
    assert np.max(np.abs(M @ T)) < 1e-12
    Md = rigidity.rigidity_matrix(p, R, be, [[0, 1]])
    assert np.max(np.abs(Md @ rigidity.trivial_motions(p, R, "se3", scaling=False))) < 1e-12
    yaw = np.arange(6.0)
    Mz = rigidity.rigidity_matrix_r3s1(p, yaw, be)
    assert np.max(np.abs(Mz @ rigidity.trivial_motions(p, None, "r3s1"))) < 1e-12


def test_four_agents_complete_graph_and_one_distance():
    p, R = _generic(4)
    assert _rank(p, R, COMPLETE4) == 17 == 6 * 4 - 7
    assert _rank(p, R, COMPLETE4, [[0, 1]]) == 18 == 6 * 4 - 6
    rep = rigidity.analyze(p, R, COMPLETE4, [[0, 1]])
    assert rep["infinitesimally_rigid"] and rep["required_rank"] == 18 and rep["n_flexible"] == 0


def test_four_agents_nine_edges_reach_17_eight_never():
    p, R = _generic(4)
    M = rigidity.rigidity_matrix(p, R, COMPLETE4)
    ranks9 = _batched_ranks(M, [[3 * b + c for b in bs for c in range(3)] for bs in itertools.combinations(range(12), 9)])
    assert ranks9.max() == 17
    # a well-chosen 9: every agent has two outgoing bearings, plus one more
    nine = np.array([[0, 1], [0, 2], [1, 2], [1, 3], [2, 3], [2, 0], [3, 0], [3, 1], [0, 3]])
    assert _rank(p, R, nine) == 17
    # each directed bearing adds at most rank 2 (b^T db = 0), so 8 edges give at most 16:
    # checked over all C(12, 8) = 495 choices
    ranks8 = _batched_ranks(M, [[3 * b + c for b in bs for c in range(3)] for bs in itertools.combinations(range(12), 8)])
    assert ranks8.max() == 16
    for e in COMPLETE4:
        assert _rank(p, R, e[None]) == 2


def _batched_ranks(M_full, row_sets):
    """Ranks of many row selections of one rigidity matrix, with the module's tolerance rule."""
    s = np.linalg.svd(M_full[np.asarray(row_sets)], compute_uv=False)
    tol = max(len(row_sets[0]), M_full.shape[1]) * np.finfo(float).eps * s[:, :1]
    return np.sum(s > tol, axis=1)


@pytest.mark.parametrize("nb,nd,best", [(3, 4, 10), (3, 3, 9), (5, 1, 11)])
def test_seed_mixed_examples_cannot_be_rigid(nb, nd, best):
    # every choice of nb directed bearings and nd distances among 4 agents, at a generic pose:
    # rows of the full matrix (6 distance rows, then 3 rows per bearing edge) selected per choice
    p, R = _generic(4, seed=5)
    M = rigidity.rigidity_matrix(p, R, COMPLETE4, UNDIRECTED4)
    rows = [list(d) + [6 + 3 * b + c for b in bs for c in range(3)]
            for bs in itertools.combinations(range(12), nb) for d in itertools.combinations(range(6), nd)]
    ranks = _batched_ranks(M, rows)
    assert ranks.max() == best < 18
    # spot-check the batched rule against rank_info on a few choices
    for q in (0, len(rows) // 2, int(np.argmax(ranks))):
        assert rigidity.rank_info(M[rows[q]])["rank"] == ranks[q]


def test_cube_24_edges_flexible_32_rigid():
    sc, cube24 = _cube()
    assert len(cube24) == 24 and len(sc.bearing_edges) == 32
    rep = rigidity.analyze(sc.p_target, sc.R_target, cube24)
    assert (rep["rank"], rep["required_rank"], rep["infinitesimally_rigid"]) == (39, 41, False)
    # two flexible motions (axis-wise stretches that keep every axis-aligned bearing), moving all
    assert rep["n_flexible"] == 2
    assert all(fm["agents"] == list(range(8)) for fm in rep["flexible_motions"])
    assert rep["gap"] > 1e10
    rep = rigidity.analyze(sc.p_target, sc.R_target, sc.bearing_edges)
    assert (rep["rank"], rep["infinitesimally_rigid"], rep["n_flexible"]) == (41, True, 0)
    # rank does not depend on the attitudes (rows and columns transform by rotations)
    _, R = _generic(8, seed=7)
    assert _rank(sc.p_target, R, cube24) == 39 and _rank(sc.p_target, R, sc.bearing_edges) == 41


def test_cube_stretch_is_a_flexible_motion_of_the_24_edge_cube():
    sc, cube24 = _cube()
    p = sc.p_target
    M = rigidity.rigidity_matrix(p, sc.R_target, cube24)
    stretch = np.zeros(48)
    stretch[:24] = ((p - p.mean(axis=0)) * [1.0, 0.0, 0.0]).ravel()  # stretch along x only
    assert np.max(np.abs(M @ stretch)) < 1e-12
    M32 = rigidity.rigidity_matrix(p, sc.R_target, sc.bearing_edges)
    assert np.max(np.abs(M32 @ stretch)) > 0.1  # the diagonals forbid it


def test_minimal_edge_set_keeps_the_rank_and_is_irredundant():
    sc, _ = _cube()
    p, R = sc.p_target, sc.R_target
    mb, md, r = rigidity.minimal_edge_set(p, R, sc.bearing_edges)
    assert r == 41 and _rank(p, R, mb) == 41
    assert len(mb) == 21 == 3 * 8 - 3  # the counting bound: 2 per edge, 6n - 7 = 41 -> 21 edges
    for e in range(len(mb)):
        assert _rank(p, R, np.delete(mb, e, axis=0)) < 41
    # with distances: the minimal set keeps exactly one distance (to fix the scale)
    p4, R4 = _generic(4)
    mb, md, r = rigidity.minimal_edge_set(p4, R4, COMPLETE4, UNDIRECTED4)
    assert r == 18 and len(md) == 1 and _rank(p4, R4, mb, md) == 18


def test_r3s1_ranks():
    sc, cube24 = _cube()
    rep = rigidity.analyze(sc.p_target, sc.R_target, sc.bearing_edges, setting="r3s1")
    assert (rep["rank"], rep["required_rank"], rep["infinitesimally_rigid"]) == (27, 27, True)
    p, R = _generic(4)
    rep = rigidity.analyze(p, R, COMPLETE4, setting="r3s1")
    assert rep["required_rank"] == 11 and rep["rank"] == 11
    rep = rigidity.analyze(p, R, COMPLETE4, [[0, 1]], setting="r3s1")
    assert rep["required_rank"] == 12 and rep["rank"] == 12


def test_analyze_is_json_serialisable_and_reports_minimal_set():
    sc, cube24 = _cube()
    rep = rigidity.rigidity_report(sc, minimal=True)
    text = json.dumps(rep)
    back = json.loads(text)
    for key in ("n", "setting", "rank", "required_rank", "infinitesimally_rigid", "flexible_motions",
                "minimal_bearing_edges", "minimal_distance_edges"):
        assert key in back
    assert back["setting"] == "se3" and back["n"] == 8 and len(back["minimal_bearing_edges"]) == 21


def test_coincident_agents_and_bad_setting_are_rejected():
    p, R = _generic(3)
    p[1] = p[0]
    with pytest.raises(ValueError, match="coincide"):
        rigidity.rigidity_matrix(p, R, [[0, 1]])
    with pytest.raises(ValueError, match="setting"):
        rigidity.analyze(*_generic(3), [[0, 1]], setting="se2")
