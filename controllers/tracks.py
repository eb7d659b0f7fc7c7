"""Poses at a query time from timestamped samples: interpolation, and extrapolation only up to a limit.

Each of n vehicles has a track of its last L samples, times ts (n, L) ascending per row (empty
slots -inf, at the front). For a query time t_q (n,):

    k = the last sample with ts[k] <= t_q
    interpolated   when t_q = ts[k], or ts[k + 1] exists and ts[k + 1] - ts[k] <= max_gap:
                   s = (t_q - ts[k]) / (ts[k + 1] - ts[k]) in [0, 1]
                   p = (1 - s) p_k + s p_{k+1};   q = slerp(q_k, q_{k+1}, s)
    extrapolated   otherwise, when t_q - ts[k] <= max_extrapolation (from the newest sample <= t_q):
                   dt = t_q - ts[k];  p = p_k + v_k dt;   R = R_k exp(hat(w_body,k dt))
    unavailable    otherwise (older than every sample, a gap, or too far past the newest).

Linear interpolation of a position sampled every h seconds errs by at most |a| h^2 / 8 (0.3 mm at
50 Hz, 5 m/s^2); the slerp is exact for a constant body rate. Extrapolation errs by |a| dt^2 / 2,
hence the limit.

slerp(q0, q1, s) = q0 (q0^-1 q1)^s on the shorter arc (q1 -> -q1 when q0 . q1 < 0); quaternions
w, x, y, z.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from . import so3
from .so3_rows import exp_rows, matmul_rows, quat_to_rows, rows_to_quat

__all__ = ["INTERPOLATED", "EXTRAPOLATED", "UNAVAILABLE", "bracket", "lerp", "slerp", "extrapolate_q",
           "bracket_one", "slerp_one", "extrapolate_q_one"]

INTERPOLATED, EXTRAPOLATED, UNAVAILABLE = 0, 1, 2


def bracket(ts: np.ndarray, t_q: np.ndarray, max_gap: float, max_extrapolation: float):
    """ts (n, L) ascending rows (-inf: empty), t_q (n,) -> (k (n,) int, s (n,) in [0, 1],
    status (n,) INTERPOLATED | EXTRAPOLATED | UNAVAILABLE). For EXTRAPOLATED rows s holds dt =
    t_q - ts[k] (seconds) instead."""
    ts = np.asarray(ts, dtype=float)
    t_q = np.broadcast_to(np.asarray(t_q, dtype=float), ts.shape[:1])
    n, L = ts.shape
    k = np.count_nonzero(ts <= t_q[:, None], axis=1) - 1  # last sample at or before t_q
    rows = np.arange(n)
    kc = np.clip(k, 0, L - 1)
    t_k = ts[rows, kc]
    have = (k >= 0) & np.isfinite(t_k)
    nxt = np.minimum(kc + 1, L - 1)
    t_n = ts[rows, nxt]
    with np.errstate(invalid="ignore"):  # empty slots are -inf
        gap = np.where(have, t_n - t_k, np.inf)
        dt = np.where(have, t_q - t_k, np.inf)
    interp = have & (((k < L - 1) & (gap <= max_gap)) | (dt == 0.0))  # at a sample: exact
    extrap = have & ~interp & (dt <= max_extrapolation)
    status = np.where(interp, INTERPOLATED, np.where(extrap, EXTRAPOLATED, UNAVAILABLE))
    # unavailable rows get s = 0 (finite: callers may compute with them and mask afterwards)
    safe_gap = np.where(interp & (gap > 0) & np.isfinite(gap), gap, 1.0)
    s = np.where(interp, np.where(dt > 0, dt / safe_gap, 0.0), np.where(extrap, dt, 0.0))
    return kc, s, status


def lerp(a0: np.ndarray, a1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(1 - s) a0 + s a1; a0, a1 (n, d), s (n,)."""
    return a0 + s[:, None] * (a1 - a0)


def slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Spherical interpolation on the shorter arc. q0, q1 (n, 4) unit w, x, y, z; s (n,) -> (n, 4) unit."""
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    d = np.einsum("ni,ni->n", q0, q1)
    q1 = np.where(d[:, None] < 0, -q1, q1)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    sin_t = np.sin(theta)
    small = sin_t < 1e-9  # (nearly) the same rotation: the linear blend is exact to round-off
    safe = np.where(small, 1.0, sin_t)
    w0 = np.where(small, 1.0 - s, np.sin((1.0 - s) * theta) / safe)
    w1 = np.where(small, s, np.sin(s * theta) / safe)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def extrapolate_q(q: np.ndarray, w_body: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """R_k exp(hat(w_body dt)) as a quaternion: q (n, 4) w, x, y, z, w_body (n, 3) rad/s FRD, dt (n,) s."""
    R = so3.quat_wxyz_to_matrix(q) @ so3.exp(np.asarray(w_body, float) * np.asarray(dt, float)[:, None])
    return so3.matrix_to_quat_wxyz(R)


# ---------------------------------------------------------------- one track, in Python floats
# The same rules for one vehicle's track held as an ascending list of sample times (no empty
# slots): what a caller sampling a few vehicles at a time uses, numpy's per-call cost on (n,)
# arrays being larger than the arithmetic (equal to the functions above to round-off).

def bracket_one(ts: list, t_q: float, max_gap: float, max_extrapolation: float) -> tuple[int, float, int]:
    """ts: ascending sample times (a list, possibly empty), t_q -> (k, s, status) as `bracket`
    for one row: k the last sample at or before t_q (-1: none), s in [0, 1] (INTERPOLATED) or
    dt = t_q - ts[k] (EXTRAPOLATED) or 0 (UNAVAILABLE)."""
    k = bisect.bisect_right(ts, t_q) - 1
    if k < 0:
        return k, 0.0, UNAVAILABLE
    t_k = ts[k]
    dt = t_q - t_k
    if dt == 0.0:
        return k, 0.0, INTERPOLATED
    if k < len(ts) - 1:
        gap = ts[k + 1] - t_k
        if gap <= max_gap:
            return k, (dt / gap if gap > 0 and math.isfinite(gap) else dt), INTERPOLATED
    if dt <= max_extrapolation:
        return k, dt, EXTRAPOLATED
    return k, 0.0, UNAVAILABLE


def slerp_one(q0, q1, s: float) -> tuple[float, float, float, float]:
    """`slerp` of one pair of unit quaternions w, x, y, z (sequences of floats), s in [0, 1]."""
    a0, a1, a2, a3 = q0
    b0, b1, b2, b3 = q1
    d = a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3
    if d < 0:
        b0, b1, b2, b3, d = -b0, -b1, -b2, -b3, -d
    theta = math.acos(min(max(d, -1.0), 1.0))
    sin_t = math.sin(theta)
    if sin_t < 1e-9:  # (nearly) the same rotation: the linear blend is exact to round-off
        w0, w1 = 1.0 - s, s
    else:
        w0, w1 = math.sin((1.0 - s) * theta) / sin_t, math.sin(s * theta) / sin_t
    q = (w0 * a0 + w1 * b0, w0 * a1 + w1 * b1, w0 * a2 + w1 * b2, w0 * a3 + w1 * b3)
    nq = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return q[0] / nq, q[1] / nq, q[2] / nq, q[3] / nq


def extrapolate_q_one(q, w_body, dt: float) -> tuple[float, float, float, float]:
    """`extrapolate_q` for one quaternion: R_k exp(hat(w_body dt)) as w, x, y, z (w >= 0)."""
    wx, wy, wz = w_body
    return rows_to_quat(matmul_rows(quat_to_rows(q), exp_rows((wx * dt, wy * dt, wz * dt))))
