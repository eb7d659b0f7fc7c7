"""The per-edge terms of the formation laws, written once for every path that evaluates a law.

The law (docs/theory.md; which terms a law has: its `LawSpec` in controllers/law_registry.py),
for agent i in its body frame:
    v_i = sum_{(i,j) in E_B} g_ij - [head_terms] sum_{(j,i) in E_B} (R_i^T R_j) g_ji
          + sum_{(i,j) in E_D} f_ij - sum_{(j,i) in E_D} (R_i^T R_j) f_ji
    w_i = sum_{(i,j) in E_B} h_ij
with the terms of one edge (i, j), each in the frame its inputs are given in:
    g_ij = k_b s_ij P(b_ij) b*_ij       bearing position term: +g at the tail i, -g at the head j
                                        (gain s_ij `project`), s_ij = spec.edge_scale(1/r_ij)
    h_ij = -k_b b_ij x b*_ij            rotation term, tail only (gain `cross`)
    f_ij = -k_d c_ij u_ij               distance term: +f at i, -f at j (`distance_factor` u); the gains: `gains`,
                                        c_ij = (|u_ij|^2 - d*_ij^2) / 2,  u_ij = p_i - p_j
An edge weight w_ij in 0..1 (dropout) multiplies all of an edge's terms (`edge_gain`).
Every term is frame covariant (R P(b) b* = P(R b) R b*, R (b x b*) = R b x R b*), so a path
forms it in the frame its inputs come in: the stacked kernels in the world frame (pbar_ij = R_i
b_ij with R_i b*_ij), the per-agent law in the body frame of the measuring agent. The seed's
printed Eq. (4) / Eq. (20) (spec.seed_printed) are the same terms formed from the world pbar_ij
and the body-frame b*_ij (its frame mixing), rotated by R_i^T once summed, with the opposite
sign on g and the sign of ascent on f (`gains`), f a world vector added to the body velocity
unrotated.

The evaluating paths differ only in how they gather each edge's inputs and sum the terms per
agent: controllers.laws `_kernel` (component-major arrays, one np.bincount per component),
`_small_kernel` (row-major arrays, dense incidence products), controllers.agent_law
`agent_velocity` (one agent's own edges) and `agent_velocity_small` (the same edges in plain
floats, `project3` / `cross3`: an agent has a handful of edges, where numpy's per-call cost
exceeds the arithmetic). Layouts: `axis` names the axis of the 3 vector
components, 0 for component-major (3, m) arrays, -1 for row-major (m, 3); `out` / `dot_out` / `tmp`
take caller buffers (the bincount kernel passes its scratch workspace, see edge_arrays.py).
"""

from __future__ import annotations

import numpy as np

from .law_registry import LawSpec

__all__ = [
    "gains", "edge_gain",
    "dot", "project", "cross", "outer", "cross_of_outer", "distance_factor",
    "project3", "cross3",
]

_ONES3 = np.ones(3)
_ONES3.flags.writeable = False

# (a x b)_c = a_p b_q - a_q b_p for (c, (p, q)) in enumerate(_CROSS); the same Levi-Civita
# entries as the (9, 3) matrix contracting a flattened outer product a b^T into a x b.
_CROSS = ((1, 2), (2, 0), (0, 1))
_EPS9T = np.zeros((9, 3))
for _c, (_p, _q) in enumerate(_CROSS):
    _EPS9T[3 * _p + _q, _c], _EPS9T[3 * _q + _p, _c] = 1.0, -1.0
_EPS9T.flags.writeable = False


def _along(x, axis: int):
    """A per-edge factor (m,) (or a scalar) broadcast against vectors laid out along `axis`."""
    return x[:, None] if axis and isinstance(x, np.ndarray) else x


# ------------------------------------------------------------------ gains (the law's signs)

def gains(spec: LawSpec, k_bearing: float, k_distance: float) -> tuple[float, float, float]:
    """The law's signed gains (position, rotation, distance): the factors of s_ij P(b_ij) b*_ij in
    g_ij, of b_ij x b*_ij in h_ij and of c_ij u_ij in f_ij. Descent: (k_b, -k_b, -k_d). The seed's
    printed Eq. (4) / (20): (-k_b, -k_b, +k_d), its sign flip on g and + E^T J(e)^T (d - d*) on f,
    the sign of ascent."""
    if spec.seed_printed:
        return -k_bearing, -k_bearing, k_distance
    return k_bearing, -k_bearing, -k_distance


def edge_gain(gain: float, scale: np.ndarray | None = None, weight: np.ndarray | None = None):
    """gain s_ij w_ij per edge: one of `gains` times the edge scale s (spec.edge_scale(1/r), None
    for s = 1) and the edge weight w in 0..1 (dropout; None for 1). Overwrites `scale`.
    -> float (both None) or (m,)."""
    if scale is None:
        return gain if weight is None else gain * weight
    np.multiply(scale, gain, out=scale)
    if weight is not None:
        scale *= weight
    return scale


# ------------------------------------------------------------------ per-edge terms

def dot(a: np.ndarray, b: np.ndarray, *, axis: int = -1, out=None) -> np.ndarray:
    """a . b per edge: (3, m) [axis 0] or (m, 3) [axis -1] -> (m,). Row-major arrays are few
    edges (the small-graph kernel, one agent's): a matmul with ones costs less than an einsum."""
    if axis:
        return (a * b) @ _ONES3 if out is None else np.matmul(a * b, _ONES3, out=out)
    return np.einsum("km,km->m", a, b, out=out)


def project(b: np.ndarray, bstar: np.ndarray, gain=None, *, axis: int = -1, out=None, dot_out=None,
            tmp=None) -> np.ndarray:
    """gain P(b) b* = gain (b* - b (b . b*)) per edge, for unit b.

    b, bstar: (3, m) [axis 0] or (m, 3) [axis -1], one frame (b_ij and b*_ij in the body of i,
    or pbar_ij and R_i b*_ij in the world); gain: None (1), a float or (m,). dot_out (m,) and
    tmp (shaped like b): scratch. -> the terms, shaped like b (in `out` when given).
    """
    if out is None and axis:  # row-major, fresh arrays: the fewest calls (`dot`, inlined)
        g = bstar - b * ((b * bstar) @ _ONES3)[:, None]
        if gain is not None:
            g *= gain[:, None] if isinstance(gain, np.ndarray) else gain
        return g
    d = dot(b, bstar, axis=axis, out=dot_out)
    g = np.subtract(bstar, np.multiply(b, _along(d, axis), out=tmp), out=out)
    if gain is not None:
        g *= _along(gain, axis)
    return g


def cross(a: np.ndarray, b: np.ndarray, *, axis: int = -1, out=None, tmp=None) -> np.ndarray:
    """a x b per edge: (3, m) [axis 0; tmp (m,) scratch] or (m, 3) [axis -1]. -> shaped like a."""
    if axis == 0:
        out = np.empty_like(a) if out is None else out
        for (p, q), oc in zip(_CROSS, out):  # 3 components, not a loop over edges
            np.multiply(a[p], b[q], out=oc)
            oc -= np.multiply(a[q], b[p], out=tmp)
        return out
    return np.matmul(outer(a, b), _EPS9T, out=out)


def outer(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a_k b_k^T per edge, flattened row-major: (m, 3), (m, 3) -> (m, 9). Sums of these over
    edges (an incidence product, or a.T @ b for all of them) give sums of cross products through
    `cross_of_outer`, which is linear: the rotation term summed before its contraction."""
    return (a[:, :, None] * b[:, None, :]).reshape(-1, 9)


def cross_of_outer(M: np.ndarray) -> np.ndarray:
    """sum_k a_k x b_k from M = sum_k a_k b_k^T flattened row-major: (..., 9) -> (..., 3)."""
    return M @ _EPS9T


def distance_factor(u_sq: np.ndarray, d_star: np.ndarray, gain) -> np.ndarray:
    """gain c_ij per distance edge, c = (|u|^2 - d*^2) / 2 (the seed's z^2/2 - d*^2/2); f = this * u.

    u_sq (k,) |p_i - p_j|^2 [m^2] (r_ij^2 from a range), d_star (k,) [m], gain: the distance
    gain of `gains` (per edge with a weight, `edge_gain`). The gradient: -grad_{p_i} 1/2 (|u|^2/2 - d*^2/2)^2 = -c u, opposite at j.
    """
    return (0.5 * gain) * (u_sq - d_star * d_star)


# ------------------------------------------------------------------ one edge in plain floats

def project3(b, bstar) -> tuple[float, float, float]:
    """P(b) b* = b* - b (b . b*) of one edge, for unit b: 3-sequences of floats -> 3 floats."""
    b0, b1, b2 = b
    s0, s1, s2 = bstar
    d = b0 * s0 + b1 * s1 + b2 * s2
    return s0 - b0 * d, s1 - b1 * d, s2 - b2 * d


def cross3(a, b) -> tuple[float, float, float]:
    """a x b of one edge: 3-sequences of floats -> 3 floats (the components of `_CROSS`)."""
    a0, a1, a2 = a
    b0, b1, b2 = b
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
