"""Formation-control laws on SE(3) (and their R^3 x S^1 reductions), stacked over edges.

Notation (see docs/theory.md): directed bearing edge (i, j): agent i measures agent j.
    u_ij = p_i - p_j (world NED),  r_ij = |u_ij|,  pbar_ij = u_ij / r_ij,
    b_ij = R_i^T pbar_ij           (body FRD frame of i; points from j to i, the seed's sign),
    P(x) = I - x x^T / |x|^2,       R P(x) R^T = P(R x).
Cost:
    phi = 1/2 sum_{E_B} |b_ij - b*_ij|^2 + 1/2 sum_{E_D} (r_ij^2/2 - d*_ij^2/2)^2
(the seed's distance function is z^2/2; its target is d*^2/2 with d* in metres).
Kinematics: dp_i/dt = R_i v_i, dR_i/dt = R_i hat(w_i), so the descent direction in body
coordinates is v_i = -R_i^T grad_{p_i} phi, w_i = -grad_{eps_i} phi for R_i exp(hat(eps_i)).

Every law has the signature
    law(p, R, bearing_edges, bearing_targets, distance_edges=None, distance_targets=None,
        k_bearing=1.0, k_distance=1.0) -> (v_body (n, 3), w_body (n, 3))
with p (n, 3) world positions, R (n, 3, 3) attitudes body -> world, bearing_edges (m, 2) int,
bearing_targets (m, 3) unit b*_ij in the body frame of i, distance_edges (k, 2) int,
distance_targets (k,) metres.

Implementation: per-edge terms are formed in the world frame (so the head term needs no
relative-attitude product), summed per agent with `np.bincount`, and rotated into each
agent's body frame once at the end. No Python loop over agents or edges.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from . import so3

__all__ = [
    "LAWS",
    "bearing_measurements",
    "cost",
    "gradient",
    "bearing_only",
    "paper_literal",
    "from_measurements",
    "gradient_r3s1",
    "bearing_only_r3s1",
    "paper_literal_r3s1",
    "LAWS_R3S1",
    "level_bearing_targets",
]


# ------------------------------------------------------------------ small array kernels

def _matvec(M: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(..., 3, 3) @ (..., 3) -> (..., 3). einsum beats batched matmul for 3x3 stacks."""
    return np.einsum("...ij,...j->...i", M, x)


def _matTvec(M: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(..., 3, 3)^T @ (..., 3) -> (..., 3)."""
    return np.einsum("...ji,...j->...i", M, x)


def _gather(R: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """R[idx] for (n, 3, 3) stacks; np.take on the flattened rows is ~3x faster than fancy indexing."""
    return np.take(R.reshape(-1, 9), idx, axis=0).reshape(-1, 3, 3)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a x b for (m, 3) arrays (np.cross has a large fixed overhead)."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=1)


def _scatter(n: int, idx: np.ndarray, vec: np.ndarray) -> np.ndarray:
    """out[a] = sum_{k: idx[k] = a} vec[k]; idx (m,), vec (m, 3) -> (n, 3)."""
    out = np.empty((n, 3))
    for c in range(3):  # 3 components, not a loop over edges
        out[:, c] = np.bincount(idx, weights=vec[:, c], minlength=n)
    return out


def _edges(e: np.ndarray | None) -> np.ndarray:
    if e is None:
        return np.zeros((0, 2), dtype=np.intp)
    e = np.asarray(e)
    if e.dtype != np.intp:
        e = e.astype(np.intp)
    return e.reshape(-1, 2)


def bearing_measurements(p: np.ndarray, R: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """b_ij = R_i^T (p_i - p_j) / r_ij and r_ij for each edge. -> (b (m, 3) body of i, r (m,))."""
    e = _edges(edges)
    u = p[e[:, 0]] - p[e[:, 1]]
    r = np.sqrt(np.einsum("mk,mk->m", u, u))
    return _matTvec(_gather(R, e[:, 0]), u / r[:, None]), r


def cost(p, R, bearing_edges, bearing_targets, distance_edges=None, distance_targets=None) -> float:
    """phi = 1/2 sum |b_ij - b*_ij|^2 + 1/2 sum (r_ij^2/2 - d*_ij^2/2)^2 (no gains)."""
    b, _ = bearing_measurements(p, R, bearing_edges)
    phi = 0.5 * float(np.sum((b - np.asarray(bearing_targets)) ** 2))
    de = _edges(distance_edges)
    if len(de):
        u = p[de[:, 0]] - p[de[:, 1]]
        d = np.asarray(distance_targets, dtype=float)
        phi += 0.5 * float(np.sum((0.5 * np.sum(u * u, axis=1) - 0.5 * d * d) ** 2))
    return phi


# ------------------------------------------------------------------ the shared kernel

def _kernel(
    law: str,
    R: np.ndarray,
    be: np.ndarray,
    pbar_w: np.ndarray,
    r: np.ndarray,
    bstar_body: np.ndarray,
    de: np.ndarray,
    u_dist_w: np.ndarray,
    d_star: np.ndarray,
    k_bearing: float,
    k_distance: float,
    w_bearing: np.ndarray | None,
    w_distance: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-edge world-frame terms -> per-agent body velocities.

    pbar_w (m, 3): world unit vector p_i - p_j (measured: R_i b_ij); r (m,) ranges;
    u_dist_w (k, 3): world p_i - p_j on distance edges; weights (m,) / (k,) 0..1 (dropout).
    """
    n = R.shape[0]
    i, j = be[:, 0], be[:, 1]
    Ri = _gather(R, i)
    # b*_ij expressed in the world frame: R_i b*_ij  (so that R_i P(b) b* = P(pbar) R_i b*).
    bstar_w = _matvec(Ri, bstar_body)
    v_world = np.zeros((n, 3))
    w_world = np.zeros((n, 3))
    if len(be):
        if law == "paper_literal":
            # Eq. (4) as printed, tail edges only, frames mixed as in the seed:
            #   v_i = sum -(1/r) R_i^T P(pbar_ij) b*_ij,  w_i = sum -R_i^T hat(pbar_ij) b*_ij
            # with b*_ij (body) fed to world-frame matrices. Returned directly in body coords.
            g = bstar_body - pbar_w * np.einsum("mk,mk->m", pbar_w, bstar_body)[:, None]
            g = -k_bearing * _matTvec(Ri, g / r[:, None])
            h = -k_bearing * _matTvec(Ri, _cross(pbar_w, bstar_body))
            if w_bearing is not None:
                g, h = g * w_bearing[:, None], h * w_bearing[:, None]
            v_body = _scatter(n, i, g)
            w_body = _scatter(n, i, h)
            if len(de):
                # Eq. (20)'s distance term as printed: + E^T J(e)^T (d - d*), sign of ascent,
                # world-frame vector added to the body-frame velocity.
                c = k_distance * (0.5 * np.sum(u_dist_w * u_dist_w, axis=1) - 0.5 * d_star * d_star)
                t = c[:, None] * u_dist_w
                if w_distance is not None:
                    t = t * w_distance[:, None]
                v_body += _scatter(n, de[:, 0], t) - _scatter(n, de[:, 1], t)
            return v_body, w_body
        # P(pbar) R_i b*: the world-frame image of P(b_ij) b*_ij.
        g = bstar_w - pbar_w * np.einsum("mk,mk->m", pbar_w, bstar_w)[:, None]
        if law == "gradient":
            g = g / r[:, None]  # d b / d p_i = R_i^T P(pbar) / r
        elif law != "bearing_only":
            raise ValueError(f"unknown law {law!r}")
        g = k_bearing * g
        # w_i = -k sum b_ij x b*_ij  <=>  R_i w_i = -k sum pbar_ij x (R_i b*_ij)
        h = -k_bearing * _cross(pbar_w, bstar_w)
        if w_bearing is not None:
            g, h = g * w_bearing[:, None], h * w_bearing[:, None]
        # tail term +g at i, head term -g at j (the head's velocity is the opposite world vector)
        v_world = _scatter(n, np.concatenate([i, j]), np.concatenate([g, -g]))
        w_world = _scatter(n, i, h)
    elif law not in LAWS:
        raise ValueError(f"unknown law {law!r}")
    if len(de):
        # -grad_{p_i} 1/2 (z^2/2 - d*^2/2)^2 = -(z^2/2 - d*^2/2) (p_i - p_j), opposite at j.
        c = -k_distance * (0.5 * np.sum(u_dist_w * u_dist_w, axis=1) - 0.5 * d_star * d_star)
        t = c[:, None] * u_dist_w
        if w_distance is not None:
            t = t * w_distance[:, None]
        v_world += _scatter(n, np.concatenate([de[:, 0], de[:, 1]]), np.concatenate([t, -t]))
    return _matTvec(R, v_world), _matTvec(R, w_world)


def _law(name: str):
    def law(p, R, bearing_edges, bearing_targets, distance_edges=None, distance_targets=None,
            k_bearing=1.0, k_distance=1.0):
        p = np.asarray(p, dtype=float)
        R = np.asarray(R, dtype=float)
        be = _edges(bearing_edges)
        de = _edges(distance_edges)
        u = p[be[:, 0]] - p[be[:, 1]]
        r = np.sqrt(np.einsum("mk,mk->m", u, u))
        pbar_w = u / r[:, None]
        u_d = p[de[:, 0]] - p[de[:, 1]]
        d_star = np.zeros(0) if distance_targets is None else np.asarray(distance_targets, dtype=float)
        return _kernel(name, R, be, pbar_w, r, np.asarray(bearing_targets, dtype=float).reshape(-1, 3),
                       de, u_d, d_star, k_bearing, k_distance, None, None)

    law.__name__ = name
    law.__qualname__ = name
    return law


gradient = _law("gradient")
gradient.__doc__ = """Exact negative gradient of phi (tail and head terms, with 1/r).

    w_i = -k_b sum_{(i,j) in E_B} b_ij x b*_ij
    v_i =  k_b [ sum_{(i,j) in E_B} (1/r_ij) P(b_ij) b*_ij
               - sum_{(j,i) in E_B} (1/r_ji) (R_i^T R_j) P(b_ji) b*_ji ]
         - k_d R_i^T sum_{edges touching i} (r^2/2 - d*^2/2) (p_i - p_other)
Shapes: see the module docstring. Returns (v_body (n, 3), w_body (n, 3)).
"""

bearing_only = _law("bearing_only")
bearing_only.__doc__ = """`gradient` without the 1/r factors (Zhao-Zelazo style): needs no range.

    v_i = k_b [ sum_{(i,j)} P(b_ij) b*_ij - sum_{(j,i)} (R_i^T R_j) P(b_ji) b*_ji ] + distance term
    w_i = -k_b sum_{(i,j)} b_ij x b*_ij
Each edge's term is the gradient's scaled by r > 0, so it is still a descent direction.
"""

paper_literal = _law("paper_literal")
paper_literal.__doc__ = """The seed's Eq. (4) and Eq. (20) as printed, kept to document their errors.

    v_i = sum_{(i,j)} -(1/r_ij) R_i^T P(pbar_ij) b*_ij  + sum (d - d*) e  (Eq. 20's sign)
    w_i = sum_{(i,j)} -R_i^T hat(pbar_ij) b*_ij
Tail edges only, sign flipped, world-frame matrices applied to body-frame b*. Not a descent
direction (see tests/test_laws.py and docs/theory.md).
"""

LAWS: dict[str, Callable] = {"gradient": gradient, "bearing_only": bearing_only, "paper_literal": paper_literal}


def from_measurements(
    law: str,
    R: np.ndarray,
    bearing_edges: np.ndarray,
    b_body: np.ndarray,
    r: np.ndarray,
    bearing_targets: np.ndarray,
    distance_edges: np.ndarray | None = None,
    u_dist_body: np.ndarray | None = None,
    distance_targets: np.ndarray | None = None,
    k_bearing: float = 1.0,
    k_distance: float = 1.0,
    bearing_weight: np.ndarray | None = None,
    distance_weight: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The stacked law from (possibly noisy) measurements instead of true positions.

    b_body (m, 3): measured unit bearings b_ij in the body frame of i; r (m,) measured ranges
    (ignored by `bearing_only`, may be NaN there); u_dist_body (k, 3): measured relative
    position R_i^T (p_i - p_j) on distance edges, in the body frame of the tail i;
    bearing_weight / distance_weight: per-edge 0/1 (dropout) or None. R (n, 3, 3).
    With exact measurements this equals `LAWS[law](p, R, ...)` to round-off.
    """
    R = np.asarray(R, dtype=float)
    be = _edges(bearing_edges)
    de = _edges(distance_edges)
    pbar_w = _matvec(_gather(R, be[:, 0]), np.asarray(b_body, dtype=float))
    r = np.asarray(r, dtype=float)
    if law == "bearing_only":
        r = np.ones(len(be))
    u_d = np.zeros((0, 3)) if u_dist_body is None else _matvec(_gather(R, de[:, 0]), np.asarray(u_dist_body, dtype=float))
    d_star = np.zeros(0) if distance_targets is None else np.asarray(distance_targets, dtype=float)
    return _kernel(law, R, be, pbar_w, r, np.asarray(bearing_targets, dtype=float).reshape(-1, 3),
                   de, u_d, d_star, k_bearing, k_distance, bearing_weight, distance_weight)


# ------------------------------------------------------------------ R^3 x S^1 (multirotors)

def level_bearing_targets(p_target: np.ndarray, yaw_target: np.ndarray, bearing_edges: np.ndarray) -> np.ndarray:
    """b*_ij in the yaw-aligned level frame of i: Rz(psi*_i)^T (p*_i - p*_j) / |.|. -> (m, 3)."""
    b, _ = bearing_measurements(np.asarray(p_target, float), so3.yaw_matrix(yaw_target), bearing_edges)
    return b


def _law_r3s1(name: str):
    se3_law = LAWS[name]

    def law(p, yaw, bearing_edges, bearing_targets, distance_edges=None, distance_targets=None,
            k_bearing=1.0, k_distance=1.0):
        # The R^3 x S^1 cost is phi restricted to R_i = Rz(psi_i); a yaw perturbation is
        # R_i exp(hat(eps e3)), so d phi / d psi_i = e3 . grad_eps_i and the position part is
        # unchanged. The law is the SE(3) law at yaw-only attitudes, keeping w's z component.
        v_level, w_level = se3_law(p, so3.yaw_matrix(np.asarray(yaw, dtype=float)), bearing_edges,
                                   bearing_targets, distance_edges, distance_targets, k_bearing, k_distance)
        return v_level, w_level[:, 2]

    law.__name__ = f"{name}_r3s1"
    law.__qualname__ = law.__name__
    law.__doc__ = f"""R^3 x S^1 reduction of `{name}`: yaw-only attitudes, level-frame bearings.

    p (n, 3) world NED positions, yaw (n,) radians (about NED down), bearing_targets (m, 3) in
    the yaw-aligned level frame of i (see `level_bearing_targets`). Returns
    (v_level (n, 3) velocity in the level frame of each agent, yaw_rate (n,) rad/s, NED down).
    """
    return law


gradient_r3s1 = _law_r3s1("gradient")
bearing_only_r3s1 = _law_r3s1("bearing_only")
paper_literal_r3s1 = _law_r3s1("paper_literal")
LAWS_R3S1: dict[str, Callable] = {"gradient": gradient_r3s1, "bearing_only": bearing_only_r3s1,
                                  "paper_literal": paper_literal_r3s1}
