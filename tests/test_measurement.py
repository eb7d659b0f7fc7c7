"""The pure measurement model (controllers/measurement.py): geometry against the laws' bearings,
field-of-view and range edges, noise statistics, dropout, determinism, exposure attitude."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers import measurement as ms
from controllers import so3
from controllers.laws import bearing_measurements


def _poses(rng, n):
    p = rng.uniform(-20, 20, (n, 3))
    R = so3.exp(rng.normal(size=(n, 3)) * 1.5)
    return p, R


def test_geometry_matches_the_laws_bearings_on_seeded_poses():
    rng = np.random.default_rng(1)
    p, R = _poses(rng, 12)
    pairs = np.array([(i, j) for i in range(12) for j in range(12) if i != j])
    b, r, coincident = ms.geometry(p, R, pairs[:, 0], pairs[:, 1])
    b_ref, r_ref = bearing_measurements(p, R, pairs)
    np.testing.assert_allclose(b, b_ref, atol=1e-15)
    np.testing.assert_allclose(r, r_ref, rtol=1e-15)
    assert not coincident.any()
    np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1.0, atol=1e-15)
    # the bearing is in the observer's body frame: R_i b_ij is the NED direction from j to i
    u = (p[pairs[:, 0]] - p[pairs[:, 1]]) / r[:, None]
    np.testing.assert_allclose(np.einsum("pij,pj->pi", R[pairs[:, 0]], b), u, atol=1e-14)


def _ring(angle_deg, r=5.0):
    """Observer 0 at the origin, level, heading north; target 1 at `angle_deg` off +x in the
    horizontal plane, r metres away."""
    a = math.radians(angle_deg)
    p = np.array([[0.0, 0.0, 0.0], [r * math.cos(a), r * math.sin(a), 0.0]])
    return p, np.broadcast_to(np.eye(3), (2, 3, 3)).copy()


@pytest.mark.parametrize("fov, angle, seen", [(90.0, 44.99, True), (90.0, 45.01, False), (180.0, 89.99, True),
                                              (180.0, 90.01, False), (360.0, 180.0, True), (10.0, 0.0, True)])
def test_field_of_view_edges(fov, angle, seen):
    p, R = _ring(angle)
    spec = ms.SensorSpec(cos_half_fov=-math.inf if fov >= 360 else math.cos(math.radians(fov) / 2))
    b, r, cam_ok, rng_ok, in_range, in_view = ms.measure(p, R, np.array([0]), np.array([1]), spec,
                                                         np.random.default_rng(0))
    assert bool(cam_ok[0]) == seen and bool(in_view[0]) == seen
    assert rng_ok[0] and in_range[0]  # ranges are omnidirectional


def test_max_range_edge_and_coincident_vehicles():
    spec = ms.SensorSpec(max_range_m=5.0)
    for r_m, ok in ((4.999999, True), (5.0, True), (5.000001, False)):
        p, R = _ring(0.0, r_m)
        _, _, cam_ok, rng_ok, _, _ = ms.measure(p, R, np.array([0]), np.array([1]), spec, np.random.default_rng(0))
        assert bool(cam_ok[0]) == ok and bool(rng_ok[0]) == ok
    p = np.zeros((2, 3))
    R = np.broadcast_to(np.eye(3), (2, 3, 3))
    _, _, cam_ok, rng_ok, in_range, _ = ms.measure(p, R, np.array([0]), np.array([1]), ms.SensorSpec(),
                                                   np.random.default_rng(0))
    assert not cam_ok[0] and not rng_ok[0] and not in_range[0]


def test_noise_statistics():
    # angle(b', b) = |t| with t = sigma P(b) n: |t|^2 / sigma^2 ~ chi^2 with 2 degrees of freedom,
    # mean 2, variance 4; over N samples the mean is within 5 standard errors 5 * 2 / sqrt(N)
    N = 40000
    rng = np.random.default_rng(7)
    p = np.vstack([np.zeros((1, 3)), rng.normal(size=(N, 3)) * 10])
    R = np.broadcast_to(np.eye(3), (N + 1, 3, 3)).copy()
    sigma = math.radians(2.0)
    sigma_r = 0.05
    spec = ms.SensorSpec(sigma_rad=sigma, sigma_m=sigma_r)
    ii, jj = np.zeros(N, int), np.arange(1, N + 1)
    b0, r0, _ = ms.geometry(p, R, ii, jj)
    b, r, *_ = ms.measure(p, R, ii, jj, spec, rng)
    np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1.0, atol=1e-15)
    ang2 = np.arccos(np.clip(np.einsum("pk,pk->p", b, b0), -1, 1)) ** 2 / sigma ** 2
    assert abs(ang2.mean() - 2.0) < 5 * 2.0 / math.sqrt(N)
    # isotropic in the tangent plane: the error has no component along b (to second order)
    assert abs(np.einsum("pk,pk->p", b - b0, b0).mean()) < 5 * sigma ** 2
    e = (r - r0) / sigma_r
    assert abs(e.mean()) < 5 / math.sqrt(N) and abs(e.var() - 1.0) < 5 * math.sqrt(2 / N)


def test_dropout_fraction_and_determinism():
    N = 20000
    rng = np.random.default_rng(3)
    p, R = _poses(rng, N + 1)
    ii, jj = np.zeros(N, int), np.arange(1, N + 1)
    spec = ms.SensorSpec(sigma_rad=0.01, dropout=0.3)
    out1 = ms.measure(p, R, ii, jj, spec, np.random.default_rng(42))
    out2 = ms.measure(p, R, ii, jj, spec, np.random.default_rng(42))
    for a, b in zip(out1, out2):
        np.testing.assert_array_equal(a, b)
    kept_cam, kept_rng = out1[2].mean(), out1[3].mean()
    sd = math.sqrt(0.3 * 0.7 / N)  # binomial
    assert abs(kept_cam - 0.7) < 5 * sd and abs(kept_rng - 0.7) < 5 * sd
    # bearings and ranges are dropped independently
    both = (out1[2] & out1[3]).mean()
    assert abs(both - 0.49) < 5 * math.sqrt(0.49 * 0.51 / N)


def test_exposure_quats_are_unit_with_nonnegative_w_and_round_trip():
    rng = np.random.default_rng(9)
    R = so3.exp(rng.normal(size=(500, 3)) * 2.0)
    q = ms.exposure_quats(R)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(so3.quat_wxyz_to_matrix(q), R, atol=1e-13)


def test_sensor_pairs_union_sorted():
    pairs = ms.sensor_pairs(np.array([[2, 0], [0, 1]]), np.array([[0, 1], [1, 2]]))
    assert pairs.tolist() == [[0, 1], [1, 2], [2, 0]]
    assert ms.sensor_pairs(np.zeros((0, 2)), np.zeros((0, 2))).shape == (0, 2)


def test_exact_spec_is_the_default_and_any_effect_makes_it_inexact():
    assert ms.SensorSpec().exact
    for kw in ({"sigma_rad": 0.01}, {"sigma_m": 0.1}, {"cos_half_fov": 0.0}, {"max_range_m": 5.0}, {"dropout": 0.1}):
        assert not ms.SensorSpec(**kw).exact, kw
