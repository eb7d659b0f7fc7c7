"""Central finite differences on SE(3) configurations for the derivative checks."""

from __future__ import annotations

import numpy as np

from controllers import so3


def central_differences_se3(f, p: np.ndarray, R: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Central differences (error O(h^2)) of f(p, R) in each world position p_a (n, 3) and each
    body rotation R_a exp(hat(eps_a)), R (n, 3, 3). -> (d_p, d_eps), each of shape
    f(p, R).shape + (n, 3): d_p[..., a, c] = df/dp_ac, d_eps[..., a, c] = df/deps_ac."""
    n = len(p)
    shape = np.shape(f(p, R)) + (n, 3)
    d_p, d_eps = np.zeros(shape), np.zeros(shape)
    for a in range(n):
        for c in range(3):
            e = np.zeros(3)
            e[c] = h
            pp, pm = p.copy(), p.copy()
            pp[a] += e
            pm[a] -= e
            d_p[..., a, c] = (f(pp, R) - f(pm, R)) / (2 * h)
            Rp, Rm = R.copy(), R.copy()
            Rp[a] = R[a] @ so3.exp(e)
            Rm[a] = R[a] @ so3.exp(-e)
            d_eps[..., a, c] = (f(p, Rp) - f(p, Rm)) / (2 * h)
    return d_p, d_eps
