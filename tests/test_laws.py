"""Formation laws against central finite differences of `laws.cost`, descent / non-descent,
invariances, the measurement form and the R^3 x S^1 reduction.

FD tolerance: central differences with h = 1e-6 have truncation error ~h^2 |phi'''| ~ 1e-12 and
round-off ~eps |phi| / h ~ 1e-10, so relative 1e-6 (the issue's bar) leaves a wide margin.
"""

import numpy as np
import pytest
from finite_differences import central_differences_se3

from controllers import agent_law, laws, so3

H = 1e-6
LAW_NAMES = ["gradient", "bearing_only", "paper_literal"]


@pytest.fixture(autouse=True, params=["dense", "bincount"])
def kernel_path(request, monkeypatch):
    """Run every test through both kernels: small graphs use dense incidence products, large
    ones the bincount kernel (laws._SMALL is the switch)."""
    if request.param == "bincount":
        monkeypatch.setattr(laws, "_SMALL", 0)
    return request.param


def _random_config(seed, n=6, density=0.6, with_distance=True):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3)) * 2.5
    R = so3.exp(rng.normal(size=(n, 3)) * 1.5)
    pairs = np.array([(i, j) for i in range(n) for j in range(n) if i != j])
    be = pairs[rng.random(len(pairs)) < density]
    bt = rng.normal(size=(len(be), 3))
    bt /= np.linalg.norm(bt, axis=1, keepdims=True)
    if with_distance:
        de = pairs[rng.choice(len(pairs), 4, replace=False)]
        dt = rng.uniform(1.0, 4.0, len(de))
    else:
        de, dt = None, None
    return p, R, be, bt, de, dt


def _fd_gradient(p, R, be, bt, de, dt, h=H):
    """Central FD of phi: world positions, and body rotations R_i exp(hat(eps_i)). -> (n, 3) each"""
    return central_differences_se3(lambda pp, RR: laws.cost(pp, RR, be, bt, de, dt), p, R, h)


def _descent_velocity(R, g_p, g_eps):
    """Body-frame descent direction: v_i = -R_i^T grad_{p_i} phi, w_i = -grad_{eps_i} phi."""
    return -np.einsum("nji,nj->ni", R, g_p), -g_eps


def _dphi_dt(R, g_p, g_eps, v_body, w_body):
    """d phi/dt = sum grad_p . R v + grad_eps . w along dp/dt = R v, dR/dt = R hat(w)."""
    return float(np.sum(g_p * np.einsum("nij,nj->ni", R, v_body)) + np.sum(g_eps * w_body))


def _rel_err(got, want):
    return float(np.max(np.abs(got - want)) / np.max(np.abs(want)))


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("with_distance", [False, True])
def test_gradient_stacked_and_per_agent_match_finite_differences(seed, with_distance):
    p, R, be, bt, de, dt = _random_config(seed, with_distance=with_distance)
    v_fd, w_fd = _descent_velocity(R, *_fd_gradient(p, R, be, bt, de, dt))
    v, w = laws.gradient(p, R, be, bt, de, dt)
    assert _rel_err(v, v_fd) < 1e-6 and _rel_err(w, w_fd) < 1e-6
    for i in range(len(p)):
        x = agent_law.agent_inputs_from_state(p, R, be, bt, de, dt, i=i)
        vi, wi = agent_law.agent_velocity(x, "gradient")
        assert np.max(np.abs(vi - v_fd[i])) < 1e-6 * np.max(np.abs(v_fd))
        assert np.max(np.abs(wi - w_fd[i])) < 1e-6 * np.max(np.abs(w_fd))


def test_gains_scale_the_two_terms_separately():
    p, R, be, bt, de, dt = _random_config(4)
    vb, wb = laws.gradient(p, R, be, bt)
    vd, wd = laws.gradient(p, R, np.zeros((0, 2), int), np.zeros((0, 3)), de, dt)
    v, w = laws.gradient(p, R, be, bt, de, dt, k_bearing=0.3, k_distance=2.0)
    np.testing.assert_allclose(v, 0.3 * vb + 2.0 * vd, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(w, 0.3 * wb, rtol=1e-12, atol=1e-12)
    assert np.all(wd == 0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bearing_only_is_gradient_without_one_over_r_and_descends(seed):
    p, R, be, bt, de, dt = _random_config(seed)
    b, r = laws.bearing_measurements(p, R, be)
    bd, rd = laws.bearing_measurements(p, R, de)
    v, w = laws.bearing_only(p, R, be, bt, de, dt)
    # the gradient law fed unit ranges on the bearing edges is exactly the bearing-only law
    v1, w1 = laws.from_measurements("gradient", R, be, b, np.ones(len(be)), bt, de, bd * rd[:, None], dt)
    np.testing.assert_allclose(v, v1, rtol=0, atol=1e-12 * np.max(np.abs(v)))
    np.testing.assert_allclose(w, w1, rtol=0, atol=1e-12)
    g = _fd_gradient(p, R, be, bt, de, dt)
    assert _dphi_dt(R, *g, v, w) < 0
    # bearing part alone too (each edge's term is the gradient's times r > 0)
    vb, wb = laws.bearing_only(p, R, be, bt)
    assert _dphi_dt(R, *_fd_gradient(p, R, be, bt, None, None), vb, wb) < 0


def test_gradient_flow_rate_is_minus_squared_gradient_norm():
    p, R, be, bt, de, dt = _random_config(5)
    g_p, g_eps = _fd_gradient(p, R, be, bt, de, dt)
    v, w = laws.gradient(p, R, be, bt, de, dt)
    rate = _dphi_dt(R, g_p, g_eps, v, w)
    assert rate == pytest.approx(-(np.sum(g_p**2) + np.sum(g_eps**2)), rel=1e-6)


def test_paper_literal_one_edge_sign_example():
    # theory note: one edge, p0 = 0, p1 = x, b* = +y, R = I: the descent step for p0 is +y,
    # the seed's Eq. (4) gives -y.
    p = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    R = np.stack([np.eye(3)] * 2)
    be, bt = np.array([[0, 1]]), np.array([[0.0, 1.0, 0.0]])
    v_fd, _ = _descent_velocity(R, *_fd_gradient(p, R, be, bt, None, None))
    v, _ = laws.gradient(p, R, be, bt)
    v_lit, _ = laws.paper_literal(p, R, be, bt)
    np.testing.assert_allclose(v_fd[0], [0, 1, 0], atol=1e-9)
    np.testing.assert_allclose(v[0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(v_lit[0], [0, -1, 0], atol=1e-15)


def test_paper_literal_is_not_a_descent_direction():
    # Three collinear agents, agent 0 in the middle measuring both: b_01 = -x, b_02 = +x, both
    # targets +y. The rotation terms cancel (b x b* = -z + z), so d phi/dt is the position part:
    # the seed's flipped tail-only step gives +4 exactly, the gradient a negative rate.
    p = np.array([[0.0, 0, 0], [1.0, 0, 0], [-1.0, 0, 0]])
    R = np.stack([np.eye(3)] * 3)
    be = np.array([[0, 1], [0, 2]])
    bt = np.array([[0.0, 1, 0], [0.0, 1, 0]])
    g = _fd_gradient(p, R, be, bt, None, None)
    assert _dphi_dt(R, *g, *laws.paper_literal(p, R, be, bt)) == pytest.approx(4.0, rel=1e-8)
    assert _dphi_dt(R, *g, *laws.gradient(p, R, be, bt)) < -4.0
    # and on a random SE(3) configuration (complete 4-agent graph, seed 9): frame mixing makes
    # even the rotation part ascend.
    rng = np.random.default_rng(9)
    p = rng.normal(size=(4, 3)) * 2
    R = so3.exp(rng.normal(size=(4, 3)))
    be = np.array([(i, j) for i in range(4) for j in range(4) if i != j])
    bt = rng.normal(size=(len(be), 3))
    bt /= np.linalg.norm(bt, axis=1, keepdims=True)
    g = _fd_gradient(p, R, be, bt, None, None)
    assert _dphi_dt(R, *g, *laws.paper_literal(p, R, be, bt)) > 1.0
    assert _dphi_dt(R, *g, *laws.gradient(p, R, be, bt)) < 0


def test_paper_literal_distance_term_ascends():
    # Eq. (20) as printed: at R = I its distance term is exactly minus the gradient's.
    rng = np.random.default_rng(3)
    p = rng.normal(size=(5, 3))
    R = np.stack([np.eye(3)] * 5)
    de = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [4, 0]])
    dt = rng.uniform(1, 2, 5)
    none_e, none_t = np.zeros((0, 2), int), np.zeros((0, 3))
    v_lit, _ = laws.paper_literal(p, R, none_e, none_t, de, dt)
    v, _ = laws.gradient(p, R, none_e, none_t, de, dt)
    np.testing.assert_allclose(v_lit, -v, rtol=0, atol=1e-13 * np.max(np.abs(v)))
    g = _fd_gradient(p, R, none_e, none_t, de, dt)
    assert _dphi_dt(R, *g, v_lit, np.zeros((5, 3))) > 0


@pytest.mark.parametrize("law", LAW_NAMES)
@pytest.mark.parametrize("with_distance", [False, True])
def test_from_measurements_equals_state_form(law, with_distance):
    p, R, be, bt, de, dt = _random_config(6, with_distance=with_distance)
    b, r = laws.bearing_measurements(p, R, be)
    u_d = None
    if with_distance:
        bd, rd = laws.bearing_measurements(p, R, de)
        u_d = bd * rd[:, None]  # R_i^T (p_i - p_j) = r b_ij
    v, w = laws.LAWS[law](p, R, be, bt, de, dt, k_bearing=0.7, k_distance=1.3)
    for weights in [None, np.ones(len(be))]:
        v1, w1 = laws.from_measurements(law, R, be, b, r, bt, de, u_d, dt, 0.7, 1.3, weights,
                                        None if de is None else np.ones(len(de)))
        np.testing.assert_allclose(v1, v, rtol=0, atol=1e-12 * np.max(np.abs(v)))
        np.testing.assert_allclose(w1, w, rtol=0, atol=1e-12 * np.max(np.abs(w)))


@pytest.mark.parametrize("law", LAW_NAMES)
def test_dropout_weight_zero_equals_removing_the_edge(law):
    p, R, be, bt, de, dt = _random_config(7)
    b, r = laws.bearing_measurements(p, R, be)
    bd, rd = laws.bearing_measurements(p, R, de)
    keep = np.ones(len(be), bool)
    keep[::3] = False
    keep_d = np.array([True, False, True, False])
    v1, w1 = laws.from_measurements(law, R, be, b, r, bt, de, bd * rd[:, None], dt,
                                    bearing_weight=keep.astype(float), distance_weight=keep_d.astype(float))
    v2, w2 = laws.LAWS[law](p, R, be[keep], bt[keep], de[keep_d], dt[keep_d])
    np.testing.assert_allclose(v1, v2, rtol=0, atol=1e-12 * np.max(np.abs(v2)))
    np.testing.assert_allclose(w1, w2, rtol=0, atol=1e-12 * np.max(np.abs(w2)))


@pytest.mark.parametrize("with_distance", [False, True])
def test_loop_reference_equals_stacked_gradient(with_distance):
    p, R, be, bt, de, dt = _random_config(8, n=9, with_distance=with_distance)
    v, w = laws.gradient(p, R, be, bt, de, dt, k_bearing=1.4, k_distance=0.6)
    v1, w1 = laws.gradient_loop_reference(p, R, be, bt, de, dt, k_bearing=1.4, k_distance=0.6)
    np.testing.assert_allclose(v1, v, rtol=0, atol=1e-12 * np.max(np.abs(v)))
    np.testing.assert_allclose(w1, w, rtol=0, atol=1e-12 * np.max(np.abs(w)))


@pytest.mark.parametrize("law", ["gradient", "bearing_only"])
def test_centroid_and_scale_invariance_of_bearing_part(law):
    # world velocities R_i v_i sum to zero (centroid fixed) and are orthogonal to p - c in sum
    # (d/dt 1/2 sum |p_i - c|^2 = 0): exact up to round-off.
    p, R, be, bt, _, _ = _random_config(9, n=8)
    v, _ = laws.LAWS[law](p, R, be, bt)
    v_world = np.einsum("nij,nj->ni", R, v)
    scale = np.max(np.abs(v_world))
    assert np.max(np.abs(v_world.sum(axis=0))) < 1e-13 * len(p) * scale
    c = p.mean(axis=0)
    assert abs(np.sum((p - c) * v_world)) < 1e-13 * len(p) * scale * np.max(np.abs(p - c))
    # the distance term keeps the centroid but changes the scale (its purpose: Theorem 1 is false)
    de, dt = np.array([[0, 1], [2, 5]]), np.array([9.0, 9.0])
    v, _ = laws.LAWS[law](p, R, be, bt, de, dt)
    v_world = np.einsum("nij,nj->ni", R, v)
    assert np.max(np.abs(v_world.sum(axis=0))) < 1e-13 * len(p) * np.max(np.abs(v_world))
    assert np.sum((p - p.mean(axis=0)) * v_world) > 1.0  # targets far beyond: scale grows


def test_r3s1_law_matches_fd_of_yaw_restricted_cost():
    rng = np.random.default_rng(10)
    n = 6
    p = rng.normal(size=(n, 3)) * 2.0
    yaw = rng.uniform(-np.pi, np.pi, n)
    pairs = np.array([(i, j) for i in range(n) for j in range(n) if i != j])
    be = pairs[rng.random(len(pairs)) < 0.6]
    bt = laws.level_bearing_targets(rng.normal(size=(n, 3)) * 2.0, rng.uniform(-np.pi, np.pi, n), be)
    de, dt = pairs[[0, 7, 13]], np.array([1.5, 2.0, 3.0])

    def phi(pp, yy):
        return laws.cost(pp, so3.yaw_matrix(yy), be, bt, de, dt)

    g_p, g_psi = np.zeros((n, 3)), np.zeros(n)
    for a in range(n):
        e = np.zeros(n)
        e[a] = H
        g_psi[a] = (phi(p, yaw + e) - phi(p, yaw - e)) / (2 * H)
        for c in range(3):
            d = np.zeros((n, 3))
            d[a, c] = H
            g_p[a, c] = (phi(p + d, yaw) - phi(p - d, yaw)) / (2 * H)
    Rz = so3.yaw_matrix(yaw)
    v_fd = -np.einsum("nji,nj->ni", Rz, g_p)  # level-frame descent velocity
    v, yaw_rate = laws.gradient_r3s1(p, yaw, be, bt, de, dt)
    assert _rel_err(v, v_fd) < 1e-6
    assert _rel_err(yaw_rate, -g_psi) < 1e-6
    v2, r2 = laws.bearing_only_r3s1(p, yaw, be, bt, de, dt)
    rate = np.sum(g_p * np.einsum("nij,nj->ni", Rz, v2)) + np.sum(g_psi * r2)
    assert rate < 0


def test_bad_edges_and_law_names_are_rejected():
    p, R, be, bt, _, _ = _random_config(11)
    with pytest.raises(IndexError, match="bearing_edges"):
        laws.gradient(p, R, np.vstack([be, [[0, len(p)]]]), np.vstack([bt, [[1.0, 0, 0]]]))
    with pytest.raises(IndexError, match="distance_edges"):
        laws.gradient(p, R, be, bt, np.array([[-1, 2]]), np.array([1.0]))
    with pytest.raises(ValueError, match="unknown law"):
        laws.from_measurements("nope", R, be, *laws.bearing_measurements(p, R, be), bt)


def test_empty_graph_and_repeated_calls_with_changing_sizes():
    # scratch buffers are reused across calls of different sizes: results must not leak
    p, R, be, bt, de, dt = _random_config(12, n=7)
    v_ref, w_ref = laws.gradient(p, R, be, bt, de, dt)
    big = _random_config(13, n=20, density=0.9)
    laws.gradient(*big)
    v0, w0 = laws.gradient(p, R, np.zeros((0, 2), int), np.zeros((0, 3)))
    assert np.all(v0 == 0) and np.all(w0 == 0)
    v, w = laws.gradient(p, R, be, bt, de, dt)
    np.testing.assert_array_equal(v, v_ref)
    np.testing.assert_array_equal(w, w_ref)


def test_bearing_noise_biases_the_tail_term_outward():
    # theory note: for b ~ b*, E[P(b~)] b* ~ 2 sigma^2 (b . b*) b with tangent-plane noise of
    # std sigma per axis (E|delta|^2 = 2 sigma^2); next term O(sigma^4) ~ 1e-5 relative.
    rng = np.random.default_rng(0)
    sigma, N = 0.05, 200_000
    b = np.array([0.6, 0.0, 0.8])
    xi = rng.normal(size=(N, 3))
    b_noisy = b + sigma * (xi - np.outer(xi @ b, b))
    b_noisy /= np.linalg.norm(b_noisy, axis=1, keepdims=True)
    mean = np.mean(b - b_noisy * (b_noisy @ b)[:, None], axis=0)  # E[P(b~) b*], b* = b
    assert mean @ b == pytest.approx(2 * sigma**2, rel=0.03)  # MC std error ~0.5 %
    # no tangential bias: the tangential part is -delta, std sigma per axis -> 5 standard errors
    assert np.linalg.norm(mean - (mean @ b) * b) < 5 * np.sqrt(2) * sigma / np.sqrt(N)


@pytest.mark.parametrize("law", LAW_NAMES)
def test_coincident_agents_drop_their_bearing_edge_instead_of_nan(law):
    p, R, be, bt, de, dt = _random_config(14)
    p[1] = p[0]  # agents 0 and 1 coincide
    v, w = laws.LAWS[law](p, R, be, bt, de, dt)
    assert np.all(np.isfinite(v)) and np.all(np.isfinite(w))
    keep = ~np.isin(be[:, 0], [0, 1]) | ~np.isin(be[:, 1], [0, 1])
    assert not keep.all()  # the configuration has such an edge
    v2, w2 = laws.LAWS[law](p, R, be[keep], bt[keep], de, dt)
    np.testing.assert_allclose(v, v2, rtol=0, atol=1e-12 * np.max(np.abs(v2)))
    np.testing.assert_allclose(w, w2, rtol=0, atol=1e-12 * np.max(np.abs(w2)))
