"""The law's per-edge terms (controllers/law_terms.py) in both layouts, against plain formulas."""

import numpy as np
import pytest

from controllers import law_registry as LR
from controllers import law_terms as T


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


@pytest.mark.parametrize("seed", range(3))
def test_terms_agree_in_both_layouts_with_the_plain_formulas(seed):
    rng = np.random.default_rng(seed)
    m = 17
    b, bs = _unit(rng.normal(size=(m, 3))), _unit(rng.normal(size=(m, 3)))
    gain = rng.uniform(0.5, 2.0, m)
    P = np.eye(3) - b[:, :, None] * b[:, None, :]  # P(b) per edge
    want_proj = gain[:, None] * np.einsum("mab,mb->ma", P, bs)
    want_cross = np.cross(b, bs)
    np.testing.assert_allclose(T.project(b, bs, gain), want_proj, atol=1e-15)
    np.testing.assert_allclose(T.project(b, bs), want_proj / gain[:, None], atol=1e-15)
    np.testing.assert_allclose(T.cross(b, bs), want_cross, atol=1e-15)
    np.testing.assert_allclose(T.dot(b, bs), np.sum(b * bs, axis=1), atol=1e-15)
    # component-major, into caller buffers
    bc, bsc = np.ascontiguousarray(b.T), np.ascontiguousarray(bs.T)
    out, dot, tmp = np.empty((3, m)), np.empty(m), np.empty((3, m))
    assert T.project(bc, bsc, gain, axis=0, out=out, dot_out=dot, tmp=tmp) is out
    np.testing.assert_allclose(out.T, want_proj, atol=1e-15)
    np.testing.assert_allclose(T.cross(bc, bsc, axis=0, tmp=np.empty(m)).T, want_cross, atol=1e-15)
    np.testing.assert_allclose(T.dot(bc, bsc, axis=0), np.sum(b * bs, axis=1), atol=1e-15)
    # the rotation term summed before its contraction: sum of outer products, then cross_of_outer
    np.testing.assert_allclose(T.cross_of_outer((b.T @ bs).ravel()), want_cross.sum(axis=0), atol=1e-14)
    np.testing.assert_allclose(T.cross_of_outer(T.outer(b, bs)), want_cross, atol=1e-15)
    # P(b) b* is orthogonal to b: the bearing term moves an agent across its line of sight
    np.testing.assert_allclose(np.sum(T.project(b, bs) * b, axis=1), 0.0, atol=1e-15)


def test_gains_and_the_distance_factor():
    descent = LR.spec("gradient")
    seed = LR.spec("paper_literal")
    assert T.gains(descent, 2.0, 3.0) == (2.0, -2.0, -3.0)
    assert T.gains(seed, 2.0, 3.0) == (-2.0, -2.0, 3.0)  # Eq. (4)'s flipped sign, Eq. (20)'s ascent
    w = np.array([1.0, 0.0, 0.5])
    np.testing.assert_array_equal(T.edge_gain(2.0, None, w), [2.0, 0.0, 1.0])
    np.testing.assert_array_equal(T.edge_gain(2.0, np.array([1.0, 2.0, 4.0]), w), [2.0, 0.0, 4.0])
    assert T.edge_gain(2.0) == 2.0
    # c = (|u|^2 - d*^2) / 2: zero at the target distance, the sign of |u| - d*
    np.testing.assert_allclose(T.distance_factor(np.array([4.0, 1.0, 9.0]), np.array([2.0, 2.0, 2.0]), -1.0),
                               [0.0, 1.5, -2.5])
