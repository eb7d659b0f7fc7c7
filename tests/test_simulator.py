"""Batch simulator and metrics: convergence facts of docs/theory.md, invariants, exact integration.

Tolerances: invariants that hold exactly along the discrete flow (centroid: the world-frame
velocities of each edge's tail and head cancel) at round-off; the scale, which explicit Euler
inflates by O(dt), through the ratio of its change at dt and dt/2.
"""

import math

import numpy as np
import pytest

from controllers import laws, metrics, simulator, so3
from controllers.scenario import load_scenario


@pytest.fixture(scope="module")
def cube8():
    return load_scenario("cube8")


# ------------------------------------------------------------------ metrics

def test_shape_error_is_zero_exactly_up_to_similarity_and_positive_otherwise():
    rng = np.random.default_rng(0)
    p_t = rng.normal(size=(7, 3))
    Q = so3.exp(rng.normal(size=(4, 3)))
    p = 2.5 * np.einsum("rij,nj->rni", Q, p_t) + rng.normal(size=(4, 1, 3))
    assert np.all(metrics.shape_error(p, p_t) < 1e-12)
    s, Q_fit, t = metrics.similarity_fit(p_t, p[0])
    np.testing.assert_allclose(s, 2.5, rtol=1e-12)
    np.testing.assert_allclose(Q_fit, Q[0], atol=1e-12)
    # a reflection is not a similarity in SE(3): the mirror image keeps an error
    assert metrics.shape_error(p_t * [1, 1, -1], p_t) > 0.1
    # small perturbation -> error of the same order (RMS / RMS radius)
    e = metrics.shape_error(p[0] + rng.normal(size=(7, 3)) * 1e-4, p_t)
    assert 1e-6 < e < 1e-3


def test_scale_is_eq19_and_centroid_the_mean():
    p = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 3.0, 0], [0, -3.0, 0]]) + [5, 6, 7]
    np.testing.assert_allclose(metrics.scale(p), math.sqrt((1 + 1 + 9 + 9) / 4))
    np.testing.assert_allclose(metrics.centroid(p), [5, 6, 7])


def test_evaluate_matches_the_single_metric_functions(cube8):
    p, R = cube8.initial_states(3)
    s = cube8
    m = metrics.evaluate(p, R, s.bearing_edges, s.bearing_targets, s.distance_edges, s.distance_targets, s.p_target)
    np.testing.assert_allclose(m["bearing_error"], metrics.max_bearing_error(p, R, s.bearing_edges, s.bearing_targets))
    for r in range(3):
        np.testing.assert_allclose(m["cost"][r], laws.cost(p[r], R[r], s.bearing_edges, s.bearing_targets), rtol=1e-12)
    np.testing.assert_allclose(m["shape_error"], metrics.shape_error(p, s.p_target))


def test_summarize_keys_and_never_converged():
    t = np.linspace(0, 1, 11)
    err = np.linspace(1, 0.5, 11)
    out = metrics.summarize(t, err, np.zeros(11), err, err, np.ones(11), np.zeros((11, 3)), tolerance=0.1)
    assert set(metrics.SUMMARY_KEYS) <= set(out)
    assert out["converged"] is False and out["time_to_converge"] is None and out["steps"] == 10
    out = metrics.summarize(t, err, np.zeros(11), err, err, np.ones(11), np.zeros((11, 3)), tolerance=0.8)
    assert out["converged"] is True and out["time_to_converge"] == pytest.approx(0.5)


# ------------------------------------------------------------------ integration

def test_constant_body_rate_gives_the_exponential_exactly():
    rng = np.random.default_rng(1)
    w = rng.normal(size=(3, 3))
    v = rng.normal(size=(3, 3))

    def constant(p, R, *args):
        return v.copy(), w.copy()

    p0 = rng.normal(size=(3, 3)) * 5
    R0 = so3.exp(rng.normal(size=(3, 3)))
    res = simulator.simulate(p0, R0, [[0, 1], [1, 2]], np.zeros((2, 3)), law=constant, duration=2.0, dt=0.01)
    np.testing.assert_allclose(res.R[0], R0 @ so3.exp(w * 2.0), atol=1e-12)
    # p_{k+1} = p_k + R_k v dt: the explicit Euler sum over the exact rotations
    ks = np.arange(200)[:, None, None] * 0.01
    Rk = R0[None] @ so3.exp(ks * w[None])
    np.testing.assert_allclose(res.p[0], p0 + 0.01 * np.einsum("knij,nj->ni", Rk, v), atol=1e-11)


def test_fast_exponential_equals_so3_exp():
    rng = np.random.default_rng(2)
    for N in (50, 300):  # the small-batch and the large-batch series forms
        for scale in (0.0, 1e-9, 1e-5, 1e-3, 0.03, 0.06, 1.0, 3.0):  # both sides of the series cut-off
            w = rng.normal(size=(N, 3)) * scale
            np.testing.assert_allclose(simulator._exp_so3(w), so3.exp(w), atol=2e-15)
    w = np.concatenate([rng.normal(size=(5, 3)) * 1e-7, rng.normal(size=(5, 3))])  # mixed branches
    np.testing.assert_allclose(simulator._exp_so3(w), so3.exp(w), atol=2e-15)


def test_saturation_limits_every_agent_and_uniform_keeps_direction():
    rng = np.random.default_rng(3)
    v = rng.normal(size=(2 * 5, 3)) * 4
    w = rng.normal(size=(2 * 5, 3)) * 4
    v_u, w_u = simulator._saturate(v.copy(), w.copy(), 2, 1.0, 0.5, per_agent=False)
    assert np.linalg.norm(v_u, axis=1).max() <= 1.0 + 1e-12 and np.linalg.norm(w_u, axis=1).max() <= 0.5 + 1e-12
    ratio = (v_u / v).reshape(2, -1)  # one factor per run, for v and w alike
    np.testing.assert_allclose(ratio, ratio[:, :1].repeat(ratio.shape[1], axis=1))
    np.testing.assert_allclose((w_u / w).reshape(2, -1)[:, 0], ratio[:, 0])
    v_a, w_a = simulator._saturate(v.copy(), w.copy(), 2, 1.0, 0.5, per_agent=True)
    np.testing.assert_allclose(np.linalg.norm(v_a, axis=1), np.minimum(np.linalg.norm(v, axis=1), 1.0))
    np.testing.assert_allclose(np.linalg.norm(w_a, axis=1), np.minimum(np.linalg.norm(w, axis=1), 0.5))


def test_batch_equals_runs_simulated_one_at_a_time(cube8):
    kw = dict(law="gradient", duration=2.0, dt=0.01)
    batch = simulator.simulate_scenario(cube8, runs=3, **kw)
    chunked = simulator.simulate(*cube8.initial_states(3), cube8.bearing_edges, cube8.bearing_targets,
                                 law="gradient", duration=2.0, dt=0.01, chunk_runs=2, p_target=cube8.p_target,
                                 max_speed=cube8.control.max_speed, max_rate=cube8.control.max_rate)
    np.testing.assert_allclose(chunked.p, batch.p, atol=1e-12)
    for r in range(3):
        one = simulator.simulate_scenario(cube8, runs=1, first_run=r, **kw)
        np.testing.assert_allclose(batch.p[r], one.p[0], atol=1e-12)
        np.testing.assert_allclose(batch.R[r], one.R[0], atol=1e-12)
        np.testing.assert_allclose(batch.bearing_error[r], one.bearing_error[0], atol=1e-12)
        assert batch.summary(r)["time_to_converge"] == one.summary()["time_to_converge"]


# ------------------------------------------------------------------ the facts of docs/theory.md

@pytest.mark.parametrize("law,duration", [("bearing_only", 20.0), ("gradient", 60.0)])
def test_cube8_converges_from_random_starts(cube8, law, duration):
    res = simulator.simulate_scenario(cube8, law=law, runs=3, duration=duration, dt=0.01)
    assert np.all(res.shape_error[:, -1] < 1e-3), res.shape_error[:, -1]
    assert np.all(res.bearing_error[:, -1] < cube8.sim.tolerance)
    drift = np.linalg.norm(res.centroid - res.centroid[:, :1], axis=2).max()
    assert drift < 1e-9
    # started 1.3x too large: bearings carry no scale, so it stays (up to O(dt))
    np.testing.assert_allclose(res.scale[:, -1], res.scale[:, 0], rtol=2e-3)
    assert res.summary()["fraction_converged"] == 1.0


def test_scale_change_is_first_order_in_dt(cube8):
    # no saturation: the pure Euler discretisation of a flow that keeps the scale exactly
    changes = []
    for dt in (0.01, 0.005):
        res = simulator.simulate_scenario(cube8, law="bearing_only", duration=5.0, dt=dt, saturation="none",
                                          record_every=10 ** 6)
        changes.append(res.scale[0, -1] - res.scale[0, 0])
    assert changes[0] > 0 and changes[1] > 0  # Euler inflates
    assert 1.7 < changes[0] / changes[1] < 2.3  # halves with dt
    assert changes[0] / res.scale[0, 0] < 0.2 * 0.01  # and stays small: bound ~ 0.2 dt (relative)


def test_tetra4_mixed_recovers_the_target_scale():
    s = load_scenario("tetra4-mixed")
    res = simulator.simulate_scenario(s, dt=0.01)
    target = metrics.scale(s.p_target)
    assert abs(res.scale[0, 0] / target - 1) > 0.2  # it starts far off
    assert abs(res.scale[0, -1] / target - 1) < 0.01
    assert res.shape_error[0, -1] < 1e-2


def test_cube8_paper_literal_does_not_converge(cube8):
    res = simulator.simulate_scenario(cube8, law="paper_literal", duration=15.0, dt=0.01)
    out = res.summary()
    assert not out["converged"] and out["time_to_converge"] is None
    assert out["bearing_error"] > 0.1
    assert res.cost[0, -1] > res.cost[0, 0]  # the printed law is not a descent direction


def test_r3s1_mode_converges_with_yaw_only_attitudes():
    s = load_scenario("pyramid5")
    res = simulator.simulate_scenario(s, mode="r3s1", law="bearing_only", duration=15.0, dt=0.01)
    assert res.shape_error[0, -1] < 1e-3 and res.bearing_error[0, -1] < 1e-3
    e3 = np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(res.R[0] @ e3, np.broadcast_to(e3, (5, 3)), atol=1e-12)  # level: no tilt


def test_sensor_noise_is_seeded_and_dropout_still_converges(cube8):
    noisy = cube8.with_overrides(sensors=type(cube8.sensors)(bearing_noise_deg=0.5, dropout=0.2))
    a = simulator.simulate_scenario(noisy, law="bearing_only", duration=12.0, dt=0.02, seed=5)
    b = simulator.simulate_scenario(noisy, law="bearing_only", duration=12.0, dt=0.02, seed=5)
    c = simulator.simulate_scenario(noisy, law="bearing_only", duration=12.0, dt=0.02, seed=6)
    np.testing.assert_array_equal(a.p, b.p)
    assert not np.allclose(a.p, c.p)
    # 0.5 deg noise: the formation gets close to the target shape, not exactly onto it
    assert 1e-4 < a.shape_error[0, -1] < 5e-2


@pytest.mark.parametrize("law", ["gradient", "bearing_only", "paper_literal"])
def test_measurement_path_with_exact_sensors_equals_the_exact_law(law):
    s = load_scenario("tetra4-mixed")  # bearings and a distance edge
    # a cone of 359.99 deg sees everything, but sends the law through the sensor model
    # (laws.from_measurements with measured b, r, r b); a far range limit takes the exact path
    wide = s.with_overrides(sensors=type(s.sensors)(fov_deg=359.99))
    exact = simulator.simulate_scenario(s.with_overrides(sensors=type(s.sensors)()), law=law, duration=3.0, dt=0.01)
    measured = simulator.simulate_scenario(wide, law=law, duration=3.0, dt=0.01)
    ranged = simulator.simulate_scenario(s, law=law, duration=3.0, dt=0.01)  # max_range_m = 50
    np.testing.assert_allclose(measured.p, exact.p, rtol=0, atol=1e-9)
    np.testing.assert_allclose(measured.R, exact.R, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(ranged.p, exact.p)
