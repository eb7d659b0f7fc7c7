"""The batch simulator's per-step pieces: speed and rate saturation, the batched SO(3) exponential
of the attitude update, the stacked graph of many runs, and the simulated (noisy, partial)
sensors.
"""

from __future__ import annotations

import math

import numpy as np

from . import laws
from .measurement import SensorSpec


def _saturate(v: np.ndarray, w: np.ndarray, runs: int, max_speed: float, max_rate: float,
              per_agent: bool) -> tuple[np.ndarray, np.ndarray]:
    """Speed and rate limits. v (N, 3), w (N, 3) or (N,) yaw rates, N = runs * n; in place.

    per_agent: each agent's v is scaled to |v_i| <= max_speed and its w to |w_i| <= max_rate
    independently (what a vehicle does; breaks the exact centroid invariance of the laws).
    Otherwise (uniform): v and w of all agents OF ONE RUN are scaled by one factor
    alpha = min(1, max_speed / max_i |v_i|, max_rate / max_i |w_i|) > 0: a time rescaling of
    the vector field, so trajectories, centroid and scale invariants are those of the
    unsaturated law while every agent still respects both limits. Runs stay independent.
    """
    if not (math.isfinite(max_speed) or math.isfinite(max_rate)):
        return v, w
    v2 = np.einsum("nk,nk->n", v, v)
    w2 = np.einsum("nk,nk->n", w, w) if w.ndim == 2 else w * w
    if per_agent:
        for x, x2, lim in ((v, v2, max_speed), (w, w2, max_rate)):
            if math.isfinite(lim):
                over = x2 > lim * lim
                if over.any():
                    f = lim / np.sqrt(x2[over])
                    x[over] *= f[:, None] if x.ndim == 2 else f
        return v, w
    if (not len(v2) or v2.max() <= max_speed * max_speed) and (not len(w2) or w2.max() <= max_rate * max_rate):
        return v, w  # nothing to limit (inf * inf = inf compares fine)
    # alpha^2 per run = min(1, lim_v^2 / max |v|^2, lim_w^2 / max |w|^2); 1/0 -> inf is fine
    with np.errstate(divide="ignore"):
        alpha2 = np.ones(runs)
        if math.isfinite(max_speed):
            alpha2 = np.minimum(alpha2, max_speed * max_speed / v2.reshape(runs, -1).max(axis=1))
        if math.isfinite(max_rate):
            alpha2 = np.minimum(alpha2, max_rate * max_rate / w2.reshape(runs, -1).max(axis=1))
    if alpha2.min() < 1.0:
        alpha = np.repeat(np.sqrt(alpha2), v.shape[0] // runs)
        v *= alpha[:, None]
        w *= alpha[:, None] if w.ndim == 2 else alpha
    return v, w


# Rodrigues in the form exp(hat(w)) = (1 - b t^2) I + a hat(w) + b w w^T (hat(w)^2 = w w^T - t^2 I),
# with a = sin t / t, b = (1 - cos t) / t^2, written on the flattened 3x3 entries to keep the
# per-step op count low; so3.exp is the reference implementation, tests check this one against it.
_HAT = np.zeros((3, 9))  # hat(w).reshape(9) = w @ _HAT
_HAT[2, 1], _HAT[1, 2], _HAT[2, 3], _HAT[0, 5], _HAT[1, 6], _HAT[0, 7] = -1.0, 1.0, 1.0, -1.0, -1.0, 1.0
# Below t = 0.1 the Taylor series to t^8 is exact to round-off (first omitted terms t^10/11! and
# t^10/12! < 3e-18), needs no sin/cos/sqrt, and covers every step with |w| dt < 0.1 (the usual case).
_SERIES_T2 = 1e-2
_POWERS = np.arange(6.0)
# columns: sin t / t = sum_k (-1)^k t^2k / (2k+1)!, (1 - cos t) / t^2 = sum_k (-1)^k t^2k / (2k+2)!,
# cos t = sum_k (-1)^k t^2k / (2k)!
_SERIES = np.array([[(-1.0) ** k / math.factorial(2 * k + 1), (-1.0) ** k / math.factorial(2 * k + 2),
                     (-1.0) ** k / math.factorial(2 * k)] for k in range(6)])


def _exp_so3(phi: np.ndarray) -> np.ndarray:
    """exp(hat(phi)) for phi (N, 3) rotation vectors -> (N, 3, 3). Same values as so3.exp."""
    N = phi.shape[0]
    t2 = np.einsum("nk,nk->n", phi, phi)
    if N and t2.max() < _SERIES_T2:
        if N <= 256:
            # few agents: per-call overhead dominates; a, b and cos t = 1 - b t^2 from one product
            # [1, t2, .., t2^5] @ _SERIES (truncation < 1e-20 for t < 0.1)
            abc = (t2[:, None] ** _POWERS) @ _SERIES
            a, b, c = abc[:, 0], abc[:, 1], abc[:, 2]
        else:
            # sin t / t and (1 - cos t) / t^2, Horner in t^2
            a = 1.0 + t2 * (-1.0 / 6 + t2 * (1.0 / 120 + t2 * (-1.0 / 5040 + t2 * (1.0 / 362880))))
            b = 0.5 + t2 * (-1.0 / 24 + t2 * (1.0 / 720 + t2 * (-1.0 / 40320 + t2 * (1.0 / 3628800))))
            c = 1.0 - b * t2
    else:
        small = t2 < 1e-8  # so3.exp's cut-off
        t = np.sqrt(np.where(small, 1.0, t2))  # safe: the untaken branch never divides 0/0
        a = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(t) / t)
        b = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - np.cos(t)) / (t * t))
        c = 1.0 - b * t2
    E = (b[:, None] * phi)[:, :, None] * phi[:, None, :]  # b w w^T
    Ef = E.reshape(N, 9)
    Ef += (a[:, None] * phi) @ _HAT  # + a hat(w)
    Ef[:, ::4] += c[:, None]  # + (1 - b t^2) I  (entries 0, 4, 8)
    return E


def _offset_edges(e: np.ndarray, runs: int, n: int) -> np.ndarray:
    """Edges of run r shifted by r * n: the disjoint union of `runs` copies. (runs*m, 2) intp."""
    e = np.asarray(e, dtype=np.intp).reshape(-1, 2)
    return (e[None, :, :] + (n * np.arange(runs, dtype=np.intp))[:, None, None]).reshape(-1, 2)


class _Sensors:
    """Noisy / partial measurements for the stacked graph, from one seeded generator."""

    def __init__(self, rng: np.random.Generator, spec: SensorSpec):
        self.rng = rng
        self.sigma_b = float(spec.sigma_rad)
        self.sigma_r = float(spec.sigma_m)
        self.dropout = float(spec.dropout)
        self.cos_half_fov = None if spec.cos_half_fov == -math.inf else float(spec.cos_half_fov)
        self.max_range = float(spec.max_range_m)

    @property
    def active(self) -> bool:
        return (self.sigma_b > 0 or self.sigma_r > 0 or self.dropout > 0 or self.cos_half_fov is not None
                or math.isfinite(self.max_range))

    def measure(self, p: np.ndarray, R: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """-> (b~ (m, 3) body of the tail, r~ (m,), weight (m,) 0/1 or None if all seen)."""
        b, r = laws.bearing_measurements(p, R, edges)
        m = len(r)
        weight = None
        if self.cos_half_fov is not None or math.isfinite(self.max_range) or self.dropout > 0:
            seen = np.ones(m, dtype=bool)
            if self.cos_half_fov is not None:
                # the direction from i to j in the body of i is -b_ij; the camera looks along +x
                seen &= -b[:, 0] >= self.cos_half_fov
            if math.isfinite(self.max_range):
                seen &= r <= self.max_range
            if self.dropout > 0:
                seen &= self.rng.random(m) >= self.dropout
            if not seen.all():
                weight = seen.astype(float)
        if self.sigma_b > 0:
            xi = self.rng.normal(0.0, self.sigma_b, (m, 3))
            xi -= b * np.einsum("mk,mk->m", b, xi)[:, None]  # tangent plane of b
            b = b + xi
            b /= np.sqrt(np.einsum("mk,mk->m", b, b))[:, None]
        if self.sigma_r > 0:
            # a range sensor never reports a non-positive range; keep 1/r finite
            r = np.maximum(r + self.rng.normal(0.0, self.sigma_r, m), 1e-6)
        return b, r, weight
