"""SO(3) helpers: group properties over batch shapes, edge cases near 0 and pi, against scipy."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from controllers import so3

SHAPES = [(), (1,), (7,), (3, 1, 2)]


def _rotvecs(rng, shape, scale=1.0):
    return rng.normal(size=shape + (3,)) * scale


@pytest.mark.parametrize("shape", SHAPES)
def test_hat_vee_roundtrip_and_cross_product(shape):
    rng = np.random.default_rng(1)
    w, x = _rotvecs(rng, shape), _rotvecs(rng, shape)
    np.testing.assert_allclose(so3.vee(so3.hat(w)), w, atol=1e-15)
    np.testing.assert_allclose(np.einsum("...ij,...j->...i", so3.hat(w), x), np.cross(w, x), atol=1e-14)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("scale", [1e-9, 1e-5, 1.0, 3.0])
def test_exp_matches_scipy_and_is_a_rotation(shape, scale):
    rng = np.random.default_rng(2)
    w = _rotvecs(rng, shape, scale)
    R = so3.exp(w)
    ref = Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(R.shape)
    np.testing.assert_allclose(R, ref, atol=1e-14)
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-14)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-6, 1e-4, 0.5, 2.0, np.pi - 1e-3, np.pi - 1e-6, np.pi - 1e-9])
def test_log_inverts_exp_including_near_pi(angle):
    rng = np.random.default_rng(3)
    axis = rng.normal(size=(20, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    w = axis * angle
    np.testing.assert_allclose(so3.log(so3.exp(w)), w, atol=1e-12)


def test_log_at_exactly_pi_gives_an_equivalent_rotation():
    axis = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]]) / np.array([[1], [1], [1], [np.sqrt(2)]])
    R = so3.exp(axis * np.pi)
    w = so3.log(R)
    np.testing.assert_allclose(np.linalg.norm(w, axis=1), np.pi, atol=1e-12)
    np.testing.assert_allclose(so3.exp(w), R, atol=1e-12)


def test_orthonormalize_projects_a_perturbed_rotation():
    rng = np.random.default_rng(4)
    R = so3.exp(_rotvecs(rng, (10,)))
    Rn = so3.orthonormalize(R + 1e-6 * rng.normal(size=R.shape))
    np.testing.assert_allclose(np.swapaxes(Rn, -1, -2) @ Rn, np.broadcast_to(np.eye(3), Rn.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(Rn), 1.0, atol=1e-14)
    assert np.abs(Rn - R).max() < 1e-5


def test_quaternion_conversions_match_scipy_order():
    R = Rotation.random(50, random_state=5)
    q_xyzw = R.as_quat()
    q_wxyz = so3.quat_xyzw_to_wxyz(q_xyzw)
    np.testing.assert_allclose(so3.quat_wxyz_to_matrix(q_wxyz), R.as_matrix(), atol=1e-14)
    back = so3.matrix_to_quat_wxyz(R.as_matrix())
    np.testing.assert_allclose(np.abs(np.sum(back * q_wxyz, axis=1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(so3.quat_wxyz_to_xyzw(q_wxyz), q_xyzw, atol=0)


def test_matrix_to_quat_on_every_shepperd_branch():
    """Each of the four pivots (w, x, y, z largest), the half-turns where two of them tie, and
    batch shapes: q is unit, w >= 0, and rebuilds R; same rotation as scipy's."""
    rng = np.random.default_rng(11)
    axes = np.concatenate([np.eye(3), rng.normal(size=(20, 3))])
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-9, np.pi / 2, np.pi - 1e-9, np.pi], rng.uniform(0, np.pi, 15)])
    rv = (axes[:, None, :] * angles[None, :, None]).reshape(-1, 3)
    R = Rotation.from_rotvec(rv).as_matrix()
    q = so3.matrix_to_quat_wxyz(R)
    pivots = np.argmax(np.abs(q), axis=1)
    assert set(pivots.tolist()) == {0, 1, 2, 3}
    assert np.all(q[:, 0] >= 0.0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(so3.quat_wxyz_to_matrix(q), R, atol=1e-14)
    ref = so3.quat_xyzw_to_wxyz(Rotation.from_matrix(R).as_quat())
    np.testing.assert_allclose(np.abs(np.sum(q * ref, axis=1)), 1.0, atol=1e-14)
    np.testing.assert_allclose(so3.matrix_to_quat_wxyz(R[7]), q[7], atol=0)
    np.testing.assert_allclose(so3.matrix_to_quat_wxyz(R[:12].reshape(3, 4, 3, 3)), q[:12].reshape(3, 4, 4), atol=0)


def test_euler_zyx_matches_scipy_intrinsic_ZYX():
    rng = np.random.default_rng(6)
    roll, pitch, yaw = rng.uniform(-1.5, 1.5, (3, 30))
    R = so3.euler_zyx_to_matrix(roll, pitch, yaw)
    ref = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=1)).as_matrix()
    np.testing.assert_allclose(R, ref, atol=1e-14)
    r2, p2, y2 = so3.matrix_to_euler_zyx(R)
    np.testing.assert_allclose(np.stack([r2, p2, y2]), np.stack([roll, pitch, yaw]), atol=1e-12)
