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

An edge whose two agents coincide (r = 0) has no bearing: the laws drop it (weight 0) instead of
returning NaN; distance terms are regular there.

Every law has the signature
    law(p, R, bearing_edges, bearing_targets, distance_edges=None, distance_targets=None,
        k_bearing=1.0, k_distance=1.0) -> (v_body (n, 3), w_body (n, 3))
with p (n, 3) world positions, R (n, 3, 3) attitudes body -> world, bearing_edges (m, 2) int,
bearing_targets (m, 3) unit b*_ij in the body frame of i, distance_edges (k, 2) int,
distance_targets (k,) metres.

Implementation: the law's per-edge terms (written once, in controllers/law_terms.py) are formed in
the world frame (so the head term needs no relative-attitude product), summed per agent, and
rotated into each agent's body frame once at the end. No Python loop over agents or edges. Two
equivalent kernels (both tested), which differ only in how they sum the terms: small graphs
(n (m + k) < _SMALL) sum with dense one-hot incidence products (fewest numpy calls), larger ones
with one np.bincount per component over component-major edge arrays (layout rules in
controllers/edge_arrays.py). `gradient_loop_reference` (controllers/law_reference.py) is the plain
per-edge loop used as the benchmark baseline. Which terms a law has (edge scale, head terms) is
its `LawSpec` in controllers/law_registry.py.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Callable

import numpy as np

from . import law_registry as LR
from . import law_terms as T
from . import so3
from .edge_arrays import (
    _NO_IDS, _NO_VEC, _buf, _check_ids, _edges, _ends, _gather, _matTvec, _rel, _rows, _transpose)
from .law_reference import gradient_loop_reference  # noqa: F401  (importable from here)
from .law_registry import LawSpec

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
    "gradient_loop_reference",
]


# ------------------------------------------------------------------ measurements and cost

def bearing_measurements(p: np.ndarray, R: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """b_ij = R_i^T (p_i - p_j) / r_ij and r_ij for each edge. -> (b (m, 3) body of i, r (m,))."""
    e = _edges(edges)
    p = np.asarray(p, dtype=float)
    u = p[e[:, 0]] - p[e[:, 1]]
    r = np.sqrt(np.einsum("mk,mk->m", u, u))
    return _matTvec(_gather(np.asarray(R, dtype=float), e[:, 0]), u / r[:, None]), r


def cost(p, R, bearing_edges, bearing_targets, distance_edges=None, distance_targets=None) -> float:
    """phi = 1/2 sum |b_ij - b*_ij|^2 + 1/2 sum (r_ij^2/2 - d*_ij^2/2)^2 (no gains)."""
    b, _ = bearing_measurements(p, R, bearing_edges)
    phi = 0.5 * float(np.sum((b - np.asarray(bearing_targets)) ** 2))
    de = _edges(distance_edges)
    if len(de):
        p = np.asarray(p, dtype=float)
        u = p[de[:, 0]] - p[de[:, 1]]
        d = np.asarray(distance_targets, dtype=float)
        phi += 0.5 * float(np.sum((0.5 * np.sum(u * u, axis=1) - 0.5 * d * d) ** 2))
    return phi


# ------------------------------------------------------------------ the shared kernel

def _kernel(
    spec: LawSpec,
    R: np.ndarray,
    i: np.ndarray,
    j: np.ndarray,
    pbar_w: np.ndarray,
    inv_r: np.ndarray | None,
    bstar_body: np.ndarray,
    RiT: np.ndarray | None,
    di: np.ndarray,
    dj: np.ndarray,
    u_dist_w: np.ndarray,
    d_star: np.ndarray,
    k_bearing: float,
    k_distance: float,
    w_bearing: np.ndarray | None,
    w_distance: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """The law's terms (controllers/law_terms.py) summed per agent with np.bincount, component-major.

    spec: the law (controllers.law_registry). i, j (m,) contiguous tails/heads; pbar_w (3, m)
    world unit vectors p_i - p_j (measured: R_i b_ij); inv_r (m,) 1 / r_ij (None if the law
    reads no range); bstar_body (3, m) b*_ij in the body of i; RiT (9, m) entries of R_i
    (row-major), or None to gather here; di, dj (k,); u_dist_w (3, k) world p_i - p_j on
    distance edges; d_star (k,); weights (m,) / (k,) in 0..1 (dropout) or None. May overwrite
    inv_r. -> (v_body (n, 3), w_body (n, 3)).
    """
    n = R.shape[0]
    m = i.shape[0]
    k = di.shape[0]
    literal = spec.seed_printed
    # W[c] holds every edge's component c: [tail g | head g | rotation h | dist f tail | dist f
    # head] (no head block without head terms); bins: [0, n) tail g and f, [n, 2n) head g and f
    # (subtracted), [2n, 3n) rotation; the seed's printed distance terms, added to the body
    # velocity unrotated, go to [3n, 4n) and [4n, 5n) (subtracted) instead.
    nb = 2 if spec.head_terms else 1  # number of g blocks before the rotation block
    k_pos, k_rot, k_dist = T.gains(spec, k_bearing, k_distance)
    L = (nb + 1) * m + 2 * k
    W = _buf("W", (3, L))
    base = _buf("base", (L,), np.intp)
    if m:
        if literal:
            bstar = bstar_body  # the seed's frame mixing: world P(pbar), hat(pbar) on body b*
        else:
            if RiT is None:
                RiT = _transpose("RiT", _rows("Ri", R.reshape(n, 9), i, 9))
            # R_i b*_ij: the world image of the terms is P(pbar) R_i b* and pbar x R_i b*
            bstar = np.einsum("abm,bm->am", RiT.reshape(3, 3, m), bstar_body, out=_buf("bstar_w", (3, m)))
        sg = T.edge_gain(k_pos, spec.edge_scale(inv_r), w_bearing)
        T.project(pbar_w, bstar, sg, axis=0, out=W[:, :m],
                  dot_out=_buf("dot", (m,)), tmp=_buf("tmp3", (3, m)))
        base[:m] = i
        if spec.head_terms:
            W[:, m : 2 * m] = W[:, :m]  # the head's g: the same world vector, its bins subtracted
            np.add(j, n, out=base[m : 2 * m])
        h = T.cross(pbar_w, bstar, axis=0, out=W[:, nb * m : (nb + 1) * m], tmp=_buf("tmp1", (m,)))
        h *= T.edge_gain(k_rot, None, w_bearing)
        np.add(i, 2 * n, out=base[nb * m : (nb + 1) * m])
    if k:
        c = T.distance_factor(T.dot(u_dist_w, u_dist_w, axis=0), d_star,
                              T.edge_gain(k_dist, None, w_distance))
        o = (nb + 1) * m
        np.multiply(u_dist_w, c, out=W[:, o : o + k])
        W[:, o + k :] = W[:, o : o + k]
        np.add(di, 3 * n if literal else 0, out=base[o : o + k])
        np.add(dj, 4 * n if literal else n, out=base[o + k :])
    # VW[0] = world v sums (tail - head), VW[1] = world rotation sums; component-major (2, 3, n)
    VW = np.empty((2, 3, n))
    dist_lit = np.empty((3, n)) if literal and k else None
    for comp in range(3):  # 3 components, not a loop over edges
        S = np.bincount(base, W[comp], minlength=(5 if dist_lit is not None else 3) * n)
        np.subtract(S[:n], S[n : 2 * n], out=VW[0, comp])
        VW[1, comp] = S[2 * n : 3 * n]
        if dist_lit is not None:
            np.subtract(S[3 * n : 4 * n], S[4 * n :], out=dist_lit[comp])
    # body = R^T world, for both at once, component-major: out[q, a, :] = sum_b R[:, b, a] VW[q, b, :]
    # (an elementwise einsum over contiguous rows: a batched matmul of 1000 3x3 blocks would go
    # through BLAS once per block, with its threading overhead)
    R_cm = _transpose("R_cm", R.reshape(n, 9)).reshape(3, 3, n)
    out = np.einsum("ban,qbn->qan", R_cm, VW)
    if dist_lit is not None:
        out[0] += dist_lit
    v_body, w_body = np.ascontiguousarray(out[0].T), np.ascontiguousarray(out[1].T)
    return v_body, w_body


# ------------------------------------------------------------------ small graphs

# Below this many incidence entries (n * (m + k)) a dense one-hot incidence product beats the
# bincount kernel: every numpy call costs ~1 us, and a simulation step of a small formation is
# dominated by call count (cube8: n = 8, m = 32).
_SMALL = 5_000


def _small_kernel(spec, R, be, pbar_w, inv_r, bstar_body, Ri, de, u_dist_w, d_star, k_bearing, k_distance,
                  w_bearing, w_distance):
    """The law's terms (controllers/law_terms.py) summed per agent with dense incidence products.

    Same result as `_kernel`, row-major: be (m, 2), pbar_w (m, 3) world, inv_r (m,) 1 / r or
    None (no range read; may be overwritten), bstar_body (m, 3), Ri (m, 3, 3) or None, de (k, 2),
    u_dist_w (k, 3) world, d_star (k,).
    """
    n = R.shape[0]
    m, k = be.shape[0], de.shape[0]
    literal = spec.seed_printed
    k_pos, k_rot, k_dist = T.gains(spec, k_bearing, k_distance)
    VW = np.zeros((n, 2, 3))  # world sums: [:, 0] velocity, [:, 1] rotation
    if m:
        # R_i b*_ij (the seed's printed law: b*_ij as it is, its frame mixing)
        bstar = bstar_body if literal else np.einsum("mab,mb->ma", R[be[:, 0]] if Ri is None else Ri, bstar_body)
        g = T.project(pbar_w, bstar, T.edge_gain(k_pos, spec.edge_scale(inv_r), w_bearing))
        # rotation: per-agent sums of the outer products pbar b*^T, contracted once
        O = T.outer(pbar_w, bstar)
        wr = T.edge_gain(k_rot, None, w_bearing)
        weighted = isinstance(wr, np.ndarray)
        if weighted:
            O *= wr[:, None]
        E = np.zeros((n, m))
        ar = np.arange(m)
        E[be[:, 0], ar] = 1.0
        VW[:, 1] = T.cross_of_outer(E @ O)
        if not weighted:
            VW[:, 1] *= wr
        if spec.head_terms:
            E[be[:, 1], ar] = -1.0
        VW[:, 0] = E @ g
    dist_lit = None
    if k:
        c = T.distance_factor(T.dot(u_dist_w, u_dist_w), d_star,
                              T.edge_gain(k_dist, None, w_distance))
        ED = np.zeros((n, k))
        ar = np.arange(k)
        ED[de[:, 0], ar] = 1.0
        ED[de[:, 1], ar] = -1.0
        f = ED @ (c[:, None] * u_dist_w)
        if literal:
            dist_lit = f  # the seed's Eq. (20): a world vector added to the body velocity
        else:
            VW[:, 0] += f
    out = np.matmul(VW, R)  # out[a, q] = (R_a^T VW[a, q])^T
    v_body, w_body = out[:, 0], out[:, 1]
    if dist_lit is not None:
        v_body += dist_lit
    return v_body, w_body


def _law(spec: LawSpec):
    def law(p, R, bearing_edges, bearing_targets, distance_edges=None, distance_targets=None,
            k_bearing=1.0, k_distance=1.0):
        p = np.asarray(p, dtype=float)
        R = np.asarray(R, dtype=float)
        n = p.shape[0]
        be, de = _edges(bearing_edges), _edges(distance_edges)
        if n * (be.shape[0] + de.shape[0]) < _SMALL:
            _check_ids(be, n, "bearing_edges")
            _check_ids(de, n, "distance_edges")
            u = p[be[:, 0]] - p[be[:, 1]]
            r = np.sqrt(T.dot(u, u))
            wb = None
            if not r.all():  # coincident agents: no bearing; drop the edge (weight 0), never 0/0
                wb = (r > 0).astype(float)
                r = np.where(r > 0, r, 1.0)
            d_star = np.zeros(0) if distance_targets is None else np.asarray(distance_targets, dtype=float).reshape(-1)
            u_d = p[de[:, 0]] - p[de[:, 1]] if len(de) else _NO_VEC.T
            return _small_kernel(spec, R, be, u / r[:, None], 1.0 / r if spec.needs_range else None,
                                 np.asarray(bearing_targets, dtype=float).reshape(-1, 3), None, de,
                                 u_d, d_star, k_bearing, k_distance, wb, None)
        i, j = _ends(be, n, "bearing_edges")
        if distance_edges is None:
            di = dj = _NO_IDS
            u_dist = _NO_VEC
        else:
            di, dj = _ends(distance_edges, n, "distance_edges")
            u_dist = _rel("u_dist", p, di, dj)
        u = _rel("u", p, i, j)  # (3, m) world p_i - p_j
        m = i.shape[0]
        inv_r = np.einsum("km,km->m", u, u, out=_buf("inv_r", (m,)))
        np.sqrt(inv_r, out=inv_r)
        wb = None
        if not inv_r.all():  # coincident agents: no bearing; drop the edge (weight 0), never 0/0
            wb = (inv_r > 0).astype(float)
            inv_r[inv_r == 0] = 1.0  # u = 0 there, so pbar = 0 too
        np.divide(1.0, inv_r, out=inv_r)
        pbar_w = np.multiply(u, inv_r, out=u)
        bt = _transpose("bstar_body", np.asarray(bearing_targets, dtype=float).reshape(-1, 3))
        d_star = np.zeros(0) if distance_targets is None else np.asarray(distance_targets, dtype=float).reshape(-1)
        return _kernel(spec, R, i, j, pbar_w, inv_r, bt,
                       None, di, dj, u_dist, d_star, k_bearing, k_distance, wb, None)

    law.__name__ = spec.name
    law.__qualname__ = spec.name
    law.__doc__ = f"The stacked `{spec.name}` law ({spec.summary}); see controllers/law_registry.py."
    law.spec = spec
    return law


class _LawTable(Mapping):
    """name -> law function for every law in controllers.law_registry (built on first use, so
    a law registered later is here too)."""

    def __init__(self, make: Callable[[LawSpec], Callable]) -> None:
        self._make = make
        self._built: dict[str, Callable] = {}

    def __getitem__(self, name: str) -> Callable:
        spec = LR.LAW_SPECS[name]
        fn = self._built.get(name)
        if fn is None or fn.spec is not spec:
            fn = self._built[name] = self._make(spec)
        return fn

    def __iter__(self):
        return iter(LR.LAW_SPECS)

    def __len__(self) -> int:
        return len(LR.LAW_SPECS)


LAWS: Mapping[str, Callable] = _LawTable(_law)

gradient = LAWS["gradient"]
gradient.__doc__ = """Exact negative gradient of phi (tail and head terms, with 1/r).

    w_i = -k_b sum_{(i,j) in E_B} b_ij x b*_ij
    v_i =  k_b [ sum_{(i,j) in E_B} (1/r_ij) P(b_ij) b*_ij
               - sum_{(j,i) in E_B} (1/r_ji) (R_i^T R_j) P(b_ji) b*_ji ]
         - k_d R_i^T sum_{edges touching i} (r^2/2 - d*^2/2) (p_i - p_other)
Shapes: see the module docstring. Returns (v_body (n, 3), w_body (n, 3)).
"""

bearing_only = LAWS["bearing_only"]
bearing_only.__doc__ = """`gradient` without the 1/r factors (Zhao-Zelazo style): needs no range.

    v_i = k_b [ sum_{(i,j)} P(b_ij) b*_ij - sum_{(j,i)} (R_i^T R_j) P(b_ji) b*_ji ] + distance term
    w_i = -k_b sum_{(i,j)} b_ij x b*_ij
Each edge's term is the gradient's scaled by r > 0, so it is still a descent direction.
"""

paper_literal = LAWS["paper_literal"]
paper_literal.__doc__ = """The seed's Eq. (4) and Eq. (20) as printed, kept to document their errors.

    v_i = sum_{(i,j)} -(1/r_ij) R_i^T P(pbar_ij) b*_ij  + sum (d - d*) e  (Eq. 20's sign)
    w_i = sum_{(i,j)} -R_i^T hat(pbar_ij) b*_ij
Tail edges only, sign flipped, world-frame matrices applied to body-frame b*. Not a descent
direction (see tests/test_laws.py and docs/theory.md).
"""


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
    (not read by a law that needs no range, may be NaN there); u_dist_body (k, 3): measured relative
    position R_i^T (p_i - p_j) on distance edges, in the body frame of the tail i;
    bearing_weight / distance_weight: per-edge 0/1 (dropout) or None. R (n, 3, 3).
    With exact measurements this equals `LAWS[law](p, R, ...)` to round-off.
    """
    spec = LR.spec(law)
    R = np.asarray(R, dtype=float)
    n = R.shape[0]
    wb = None if bearing_weight is None else np.asarray(bearing_weight, dtype=float).reshape(-1)
    wd = None if distance_weight is None else np.asarray(distance_weight, dtype=float).reshape(-1)
    d_star = np.zeros(0) if distance_targets is None else np.asarray(distance_targets, dtype=float).reshape(-1)
    be, de = _edges(bearing_edges), _edges(distance_edges)
    if n * (be.shape[0] + de.shape[0]) < _SMALL:
        _check_ids(be, n, "bearing_edges")
        _check_ids(de, n, "distance_edges")
        Ri = R[be[:, 0]]
        pbar_w = np.einsum("mab,mb->ma", Ri, np.asarray(b_body, dtype=float).reshape(-1, 3))  # R_i b_ij
        inv_r = 1.0 / np.asarray(r, dtype=float).reshape(-1) if spec.needs_range else None
        if u_dist_body is None or len(de) == 0:
            u_d = np.zeros((len(de), 3))
        else:
            u_d = np.einsum("kab,kb->ka", R[de[:, 0]], np.asarray(u_dist_body, dtype=float).reshape(-1, 3))
        return _small_kernel(spec, R, be, pbar_w, inv_r, np.asarray(bearing_targets, dtype=float).reshape(-1, 3), Ri,
                             de, u_d, d_star, k_bearing, k_distance, wb, wd)
    i, j = _ends(be, n, "bearing_edges")
    di, dj = _ends(de, n, "distance_edges")
    m, k = i.shape[0], di.shape[0]
    R9 = R.reshape(n, 9)
    RiT = _transpose("RiT", _rows("Ri", R9, i, 9))
    b_cm = _transpose("b_body", np.asarray(b_body, dtype=float).reshape(-1, 3))
    pbar_w = np.einsum("abm,bm->am", RiT.reshape(3, 3, m), b_cm, out=_buf("pbar", (3, m)))  # R_i b_ij
    inv_r = 1.0 / np.asarray(r, dtype=float).reshape(-1) if spec.needs_range else None
    if u_dist_body is None or k == 0:
        u_d = np.zeros((3, k))
    else:
        Rd = np.ascontiguousarray(np.take(R9, di, axis=0).T).reshape(3, 3, k)
        u_d = np.einsum("abk,bk->ak", Rd, np.asarray(u_dist_body, dtype=float).reshape(-1, 3).T)
    bt = _transpose("bstar_body", np.asarray(bearing_targets, dtype=float).reshape(-1, 3))
    return _kernel(spec, R, i, j, pbar_w, inv_r, bt, RiT, di, dj, u_d, d_star, k_bearing, k_distance, wb, wd)


# ------------------------------------------------------------------ R^3 x S^1 (multirotors)

def level_bearing_targets(p_target: np.ndarray, yaw_target: np.ndarray, bearing_edges: np.ndarray) -> np.ndarray:
    """b*_ij in the yaw-aligned level frame of i: Rz(psi*_i)^T (p*_i - p*_j) / |.|. -> (m, 3)."""
    b, _ = bearing_measurements(np.asarray(p_target, float), so3.yaw_matrix(yaw_target), bearing_edges)
    return b


def _law_r3s1(spec: LawSpec):
    name = spec.name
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
    law.spec = spec
    law.__doc__ = f"""R^3 x S^1 reduction of `{name}`: yaw-only attitudes, level-frame bearings.

    p (n, 3) world NED positions, yaw (n,) radians (about NED down), bearing_targets (m, 3) in
    the yaw-aligned level frame of i (see `level_bearing_targets`). Returns
    (v_level (n, 3) velocity in the level frame of each agent, yaw_rate (n,) rad/s, NED down).
    """
    return law


LAWS_R3S1: Mapping[str, Callable] = _LawTable(_law_r3s1)
gradient_r3s1 = LAWS_R3S1["gradient"]
bearing_only_r3s1 = LAWS_R3S1["bearing_only"]
paper_literal_r3s1 = LAWS_R3S1["paper_literal"]
