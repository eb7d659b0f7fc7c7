"""`gradient_loop_reference`: the gradient law as a plain per-edge Python loop, the reference the
tests check the stacked kernels against and the baseline of `swarm-bridge bench`.
"""

from __future__ import annotations

import numpy as np

from .edge_arrays import _edges


def gradient_loop_reference(p, R, bearing_edges, bearing_targets, distance_edges=None, distance_targets=None,
                            k_bearing=1.0, k_distance=1.0) -> tuple[np.ndarray, np.ndarray]:
    """`gradient` as a plain per-edge Python loop: the reference and benchmark baseline.

    Deliberately straightforward (one edge at a time, body-frame formulas of the docstring of
    `gradient`, relative attitude R_i^T R_j formed per head edge): used by tests to check the
    stacked kernel and by `swarm-bridge bench` as the "per-edge loop" side of the comparison.
    Same signature and result as `gradient`.
    """
    p = np.asarray(p, dtype=float)
    R = np.asarray(R, dtype=float)
    n = p.shape[0]
    v = np.zeros((n, 3))
    w = np.zeros((n, 3))
    for (a, c), bstar in zip(_edges(bearing_edges), np.asarray(bearing_targets, dtype=float).reshape(-1, 3)):
        u = p[a] - p[c]
        r = float(np.sqrt(u @ u))
        b = R[a].T @ (u / r)  # b_ac in the body of a
        g = (bstar - b * (b @ bstar)) / r  # (1/r) P(b) b*
        v[a] += k_bearing * g  # tail term
        v[c] -= k_bearing * (R[c].T @ R[a]) @ g  # head term: -(R_c^T R_a) (1/r) P(b_ac) b*_ac
        w[a] -= k_bearing * np.cross(b, bstar)  # w_a = -k sum b x b*
    if distance_edges is not None:
        for (a, c), d in zip(_edges(distance_edges), np.asarray(distance_targets, dtype=float).reshape(-1)):
            u = p[a] - p[c]
            e = 0.5 * (u @ u) - 0.5 * d * d  # z^2/2 - d*^2/2
            v[a] -= k_distance * e * (R[a].T @ u)
            v[c] += k_distance * e * (R[c].T @ u)
    return v, w
