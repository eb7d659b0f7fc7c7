"""Infinitesimal rigidity of bearing(+distance) formations on SE(3) and R^3 x S^1, in closed form.

Functions (directed bearing edge (i, j): agent i measures j; u = p_i - p_j, r = |u|, pbar = u/r):
    bearing function   b_ij = R_i^T pbar            (m, 3), body frame of i
    distance function  z_ij^2 / 2 = |u|^2 / 2      (k,)
Rigidity matrix (`rigidity_matrix`), the layout of the issue and the theory note:
    rows    = k distance rows of z^2/2, then 3 m bearing rows (edge e -> rows k + 3e .. k + 3e + 2)
    columns = 3n world-frame position perturbations p_a + delta_a (agent a -> cols 3a .. 3a + 2),
              then 3n body rotation perturbations R_a exp(hat(eps_a)) (cols 3n + 3a .. 3n + 3a + 2)
    blocks  d b_ij / d p_i = R_i^T P(pbar) / r = -d b_ij / d p_j,   d b_ij / d eps_i = hat(b_ij),
            d (z^2/2) / d p_i = u^T = -d (z^2/2) / d p_j.
(d b / d eps: R_i exp(hat(eps)) gives b' = exp(-hat(eps)) b = b + b x eps = b + hat(b) eps.)

Trivial motions (always in the null space): translations (3), the coordinated rotation of all
positions and attitudes (3: delta_a = w x p_a, eps_a = R_a^T w), and the scaling delta_a = p_a - c
(1, removed by any distance edge). Infinitesimally rigid iff rank = 6n - 7 (bearings only) or
6n - 6 (with a distance). R^3 x S^1 (`rigidity_matrix_r3s1`): yaw-only attitudes Rz(psi_a),
columns 3n positions then n yaws, d b_ij / d psi_i = hat(b_ij) e3; trivial motions 3 + 1 yaw + 1
scaling, so rigid iff rank = 4n - 5 (4n - 4 with a distance).

Rank tolerance: max(shape) * eps_float64 * s_max (numpy's matrix_rank rule), and the gap between
the smallest singular value kept and the largest dropped is reported, so a borderline verdict is
visible rather than hidden behind a fixed 1e-6.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from . import so3

__all__ = [
    "bearing_function",
    "distance_function",
    "rigidity_matrix",
    "rigidity_matrix_r3s1",
    "rank_info",
    "trivial_motions",
    "flexible_motions",
    "minimal_edge_set",
    "required_rank",
    "analyze",
    "rigidity_report",
]

_E3 = np.array([0.0, 0.0, 1.0])


def _edges(e) -> np.ndarray:
    if e is None:
        return np.zeros((0, 2), dtype=np.intp)
    return np.asarray(e, dtype=np.intp).reshape(-1, 2)


def bearing_function(p: np.ndarray, R: np.ndarray, bearing_edges) -> np.ndarray:
    """b_ij = R_i^T (p_i - p_j) / |p_i - p_j| for each edge: (m, 3), body frame of i."""
    be = _edges(bearing_edges)
    p = np.asarray(p, dtype=float)
    u = p[be[:, 0]] - p[be[:, 1]]
    r = np.linalg.norm(u, axis=1)
    return np.einsum("mba,mb->ma", np.asarray(R, dtype=float)[be[:, 0]], u / r[:, None])


def distance_function(p: np.ndarray, distance_edges) -> np.ndarray:
    """z_ij^2 / 2 = |p_i - p_j|^2 / 2 for each edge: (k,)."""
    de = _edges(distance_edges)
    p = np.asarray(p, dtype=float)
    u = p[de[:, 0]] - p[de[:, 1]]
    return 0.5 * np.einsum("kc,kc->k", u, u)


def _bearing_blocks(p, R, be):
    """Per-edge Jacobian blocks: J = R_i^T P(pbar) / r (m, 3, 3) and b (m, 3)."""
    u = p[be[:, 0]] - p[be[:, 1]]
    r = np.linalg.norm(u, axis=1)
    if np.any(r == 0):
        k = int(np.flatnonzero(r == 0)[0])
        raise ValueError(f"bearing edge {be[k].tolist()}: agents {be[k, 0]} and {be[k, 1]} coincide")
    pbar = u / r[:, None]
    P = np.eye(3) - pbar[:, :, None] * pbar[:, None, :]
    Ri = R[be[:, 0]]
    J = np.einsum("mba,mbc->mac", Ri, P) / r[:, None, None]  # R_i^T P(pbar) / r
    b = np.einsum("mba,mb->ma", Ri, pbar)
    return J, b


def rigidity_matrix(p: np.ndarray, R: np.ndarray, bearing_edges, distance_edges=None) -> np.ndarray:
    """SE(3) rigidity matrix, (k + 3m, 6n): see the module docstring for the exact layout."""
    p = np.asarray(p, dtype=float)
    R = np.asarray(R, dtype=float)
    n = p.shape[0]
    be, de = _edges(bearing_edges), _edges(distance_edges)
    m, k = len(be), len(de)
    M = np.zeros((k + 3 * m, 6 * n))
    if k:
        Md = M[:k].reshape(k, 2 * n, 3)  # column blocks: agent a's position = block a
        u = p[de[:, 0]] - p[de[:, 1]]
        e = np.arange(k)
        Md[e, de[:, 0], :] = u  # d (z^2/2) / d p_i = u^T
        Md[e, de[:, 1], :] = -u
    if m:
        J, b = _bearing_blocks(p, R, be)
        Mb = M[k:].reshape(m, 3, 2 * n, 3)  # (edge, row comp, column block, col comp)
        e = np.arange(m)
        Mb[e, :, be[:, 0], :] = J  # d b_ij / d p_i
        Mb[e, :, be[:, 1], :] = -J  # d b_ij / d p_j
        Mb[e, :, n + be[:, 0], :] = so3.hat(b)  # d b_ij / d eps_i
    return M


def _yaw_only(R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Rz(psi), psi) with psi the ZYX yaw of each R: the yaw-aligned level frames."""
    psi = so3.yaw_of(R)
    return so3.yaw_matrix(psi), psi


def rigidity_matrix_r3s1(p: np.ndarray, yaw: np.ndarray, bearing_edges, distance_edges=None) -> np.ndarray:
    """R^3 x S^1 rigidity matrix, (k + 3m, 4n): rows as `rigidity_matrix` (level-frame bearings
    b_ij = Rz(psi_i)^T pbar), columns 3n positions then n yaws (d b_ij / d psi_i = hat(b_ij) e3).
    It is the SE(3) matrix at yaw-only attitudes restricted to the e3 rotation columns."""
    p = np.asarray(p, dtype=float)
    n = p.shape[0]
    M = rigidity_matrix(p, so3.yaw_matrix(np.asarray(yaw, dtype=float)), bearing_edges, distance_edges)
    return np.concatenate([M[:, : 3 * n], M[:, 3 * n + 2 :: 3]], axis=1)


def _svd_v(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Singular values and a full right basis Vt (cols, cols) of M, without the (rows, rows) U."""
    if M.size == 0:
        return np.zeros(0), np.eye(M.shape[1])
    _, s, Vt = np.linalg.svd(M, full_matrices=M.shape[0] < M.shape[1])
    return s, Vt


def rank_info(M: np.ndarray, s: np.ndarray | None = None) -> dict[str, float | int]:
    """rank with tol = max(shape) * eps * s_max, and the singular values around the cut.
    s: M's singular values if already computed."""
    if M.size == 0:
        return {"rank": 0, "tolerance": 0.0, "sigma_min_kept": None, "sigma_max_dropped": None, "gap": None}
    if s is None:
        s = np.linalg.svd(M, compute_uv=False)
    tol = float(max(M.shape) * np.finfo(float).eps * s[0])
    rank = int(np.sum(s > tol))
    kept = float(s[rank - 1]) if rank else None
    dropped = float(s[rank]) if rank < len(s) else (0.0 if rank < M.shape[1] else None)
    gap = None if kept is None or dropped is None else (float("inf") if dropped == 0 else kept / dropped)
    return {"rank": rank, "tolerance": tol, "sigma_min_kept": kept, "sigma_max_dropped": dropped, "gap": gap}


def required_rank(n: int, setting: str, has_distance: bool) -> int:
    """6n - 7 / 6n - 6 on SE(3), 4n - 5 / 4n - 4 on R^3 x S^1 (bearings only / with distance)."""
    if setting == "se3":
        return 6 * n - (6 if has_distance else 7)
    if setting == "r3s1":
        return 4 * n - (4 if has_distance else 5)
    raise ValueError(f"unknown setting {setting!r}; expected 'se3' or 'r3s1'")


def trivial_motions(p: np.ndarray, R: np.ndarray | None, setting: str = "se3", scaling: bool = True) -> np.ndarray:
    """Basis (columns) of the trivial infinitesimal motions, (6n or 4n, 7 / 6 / 5 / 4).

    se3: translations e_c; coordinated rotations delta_a = w x p_a, eps_a = R_a^T w; scaling
    delta_a = p_a - c. r3s1: translations, yaw rotation delta_a = e3 x p_a, dpsi_a = 1; scaling.
    """
    p = np.asarray(p, dtype=float)
    n = p.shape[0]
    c = p.mean(axis=0)
    cols = []
    rot_dim = 3 if setting == "se3" else 1
    width = 3 * n + rot_dim * n
    for a in range(3):
        v = np.zeros((width,))
        v[a : 3 * n : 3] = 1.0
        cols.append(v)
    axes = np.eye(3) if setting == "se3" else _E3[None]
    for w in axes:
        v = np.zeros((width,))
        v[: 3 * n] = np.cross(w, p - c).ravel()
        if setting == "se3":
            v[3 * n :] = np.einsum("nba,b->na", np.asarray(R, dtype=float), w).ravel()  # R_a^T w
        else:
            v[3 * n :] = 1.0
        cols.append(v)
    if scaling:
        v = np.zeros((width,))
        v[: 3 * n] = (p - c).ravel()
        cols.append(v)
    return np.stack(cols, axis=1)


def flexible_motions(M: np.ndarray, T: np.ndarray, n: int, rot_dim: int, rank: int,
                     share: float = 0.1, Vt: np.ndarray | None = None) -> list[dict[str, Any]]:
    """Null-space motions of M beyond the trivial ones (columns of T), as an orthonormal basis.

    For each basis motion: `agents` = those whose motion (|delta_a|^2 + |eps_a|^2)^(1/2) is at
    least `share` of the largest, and `magnitude` per agent. The basis is orthogonal to the
    trivial motions (the minimum-norm representative), so the listed agents are those that
    move relative to the rest.
    """
    if Vt is None:
        Vt = _svd_v(M)[1]
    N = Vt[rank:].T  # null space basis, (cols, nullity)
    Q, sq, _ = np.linalg.svd(T, full_matrices=False)
    Q = Q[:, sq > max(T.shape) * np.finfo(float).eps * sq[0]]
    F = N - Q @ (Q.T @ N)
    if F.shape[1] == 0:
        return []
    U, sf, _ = np.linalg.svd(F, full_matrices=False)
    # trivial motions lie in the null space, so F = (I - Q Q^T) N has singular values 1 (flexible
    # directions) and 0 (trivial ones): 0.5 separates them.
    n_flex = int(np.sum(sf > 0.5))
    out = []
    for q in range(n_flex):
        x = U[:, q]
        mag = np.sqrt(np.sum(x[: 3 * n].reshape(n, 3) ** 2, axis=1)
                      + np.sum(x[3 * n :].reshape(n, rot_dim) ** 2, axis=1))
        agents = [int(a) for a in np.flatnonzero(mag >= share * mag.max())]
        out.append({"agents": agents, "magnitude": [float(v) for v in mag]})
    return out


def _matrix(setting, p, R, be, de):
    if setting == "se3":
        return rigidity_matrix(p, R, be, de)
    Rz, psi = _yaw_only(np.asarray(R, dtype=float))
    return rigidity_matrix_r3s1(p, psi, be, de)


def minimal_edge_set(p: np.ndarray, R: np.ndarray, bearing_edges, distance_edges=None,
                     setting: str = "se3") -> tuple[np.ndarray, np.ndarray, int]:
    """Greedy removal keeping the rank: try each distance edge (last first), then each bearing
    edge, and drop it if the rank of the rest is unchanged (distances go first, so a bearing
    formation keeps just what fixes the scale). The result is irredundant (removing any one
    remaining edge lowers the rank), not necessarily of minimum size.
    -> (bearing_edges (m', 2), distance_edges (k', 2), rank).

    Each test is cheap: with U (rows x r) an orthonormal basis of the column space of the
    current matrix (removed rows zeroed), removing the row block e keeps the rank iff no
    singular value of U[e] is 1 (U_rest^T U_rest = I - U_e^T U_e stays invertible); after a
    removal U is re-orthonormalized in closed form, U <- U + (U W) diag((1 - s^2)^(-1/2) - 1) W^T
    with U_e = S W^T, and recomputed by SVD every 256 removals against drift. The final set's
    rank is checked with `rank_info`.
    """
    be, de = _edges(bearing_edges), _edges(distance_edges)
    M = _matrix(setting, p, R, be, de)
    k, m = len(de), len(be)
    target = rank_info(M)["rank"]
    active = np.ones(M.shape[0], bool)
    keep_b, keep_d = np.ones(m, bool), np.ones(k, bool)

    def basis() -> np.ndarray:
        U = np.zeros((M.shape[0], target))
        if target:
            Ua, _, _ = np.linalg.svd(M[active], full_matrices=False)
            U[active] = Ua[:, :target]
        return U

    U = basis()
    removed = 0
    candidates = [(keep_d, e, [e]) for e in range(k - 1, -1, -1)]
    candidates += [(keep_b, e, [k + 3 * e, k + 3 * e + 1, k + 3 * e + 2]) for e in range(m - 1, -1, -1)]
    for keep, e, rows in candidates:
        Ue = U[rows]
        _, sv, Wt = np.linalg.svd(Ue, full_matrices=False)
        one_minus = 1.0 - sv * sv
        if np.any(one_minus < 1e-9):
            continue  # the rest would lose rank: this edge is needed
        keep[e] = False
        active[rows] = False
        U[rows] = 0.0
        U += ((U @ Wt.T) * (1.0 / np.sqrt(one_minus) - 1.0)) @ Wt
        removed += 1
        if removed % 256 == 0:
            U = basis()
    final = rank_info(M[active])["rank"] if target else 0
    if final != target:  # numerically borderline configuration: fall back to plain SVD tests
        keep_b[:], keep_d[:] = True, True
        for keep in (keep_d, keep_b):
            for e in range(len(keep) - 1, -1, -1):
                keep[e] = False
                if rank_info(_matrix(setting, p, R, be[keep_b], de[keep_d]))["rank"] < target:
                    keep[e] = True
    return be[keep_b], de[keep_d], target


def analyze(p: np.ndarray, R: np.ndarray, bearing_edges, distance_edges=None, setting: str = "auto",
            minimal: bool = False) -> dict[str, Any]:
    """Rigidity verdict as a JSON-serialisable dict.

    setting: "se3" (rigid bodies, the seed's setting), "r3s1" (multirotors: yaw-only attitudes,
    the yaw of each R is used) or "auto" (= "se3"). Keys: n, setting, m_bearing, m_distance,
    rank, required_rank, infinitesimally_rigid, trivial_motions, n_flexible, flexible_motions
    (list of {agents, magnitude}), rank_tolerance, sigma_min_kept, sigma_max_dropped, gap, and
    with minimal=True: minimal_bearing_edges, minimal_distance_edges, minimal_rank.
    """
    if setting == "auto":
        setting = "se3"
    p = np.asarray(p, dtype=float)
    R = np.asarray(R, dtype=float)
    n = p.shape[0]
    be, de = _edges(bearing_edges), _edges(distance_edges)
    has_d = len(de) > 0
    req = required_rank(n, setting, has_d)
    M = _matrix(setting, p, R, be, de)
    sv, Vt = _svd_v(M)
    info = rank_info(M, sv)
    if setting == "se3":
        T, rot_dim = trivial_motions(p, R, "se3", scaling=not has_d), 3
    else:
        T, rot_dim = trivial_motions(p, _yaw_only(R)[0], "r3s1", scaling=not has_d), 1
    flex = flexible_motions(M, T, n, rot_dim, info["rank"], Vt=Vt)
    out: dict[str, Any] = {
        "n": int(n),
        "setting": setting,
        "m_bearing": int(len(be)),
        "m_distance": int(len(de)),
        "rank": info["rank"],
        "required_rank": int(req),
        "infinitesimally_rigid": bool(info["rank"] == req),
        "trivial_motions": int(T.shape[1]),
        "n_flexible": len(flex),
        "flexible_motions": flex,
        "rank_tolerance": info["tolerance"],
        "sigma_min_kept": info["sigma_min_kept"],
        "sigma_max_dropped": info["sigma_max_dropped"],
        "gap": None if info["gap"] is None or not np.isfinite(info["gap"]) else info["gap"],
    }
    if minimal:
        mb, md, mr = minimal_edge_set(p, R, be, de, setting)
        out["minimal_bearing_edges"] = mb.tolist()
        out["minimal_distance_edges"] = md.tolist()
        out["minimal_rank"] = int(mr)
    return out


def rigidity_report(scenario, setting: str = "auto", minimal: bool = False) -> dict[str, Any]:
    """`analyze` at a scenario's target configuration (p_target, R_target, its edges)."""
    return analyze(scenario.p_target, scenario.R_target, scenario.bearing_edges, scenario.distance_edges,
                   setting=setting, minimal=minimal)
