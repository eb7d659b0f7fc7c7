"""SO(3) helpers for one rotation in Python floats: the formulas of controllers/so3.py for a
single quaternion or matrix, where numpy's per-call cost on (4,) and (3, 3) arrays dominates
(a process handling a few hundred telemetry messages a second, one vehicle at a time).

Rotations are nested lists (3 x 3), body FRD -> world NED (`x_world = R x_body`); quaternions
w, x, y, z (body -> world); rotation vectors (3,) body frame. Each function equals its so3
counterpart to round-off (tests/test_pose_tracks_floats.py).
"""

from __future__ import annotations

import math

__all__ = ["I3", "rotate", "rotate_t", "quat_to_rows", "rows_to_quat", "matmul_rows", "exp_rows", "quat_normalized"]

_SMALL_ANGLE = 1e-4  # so3._SMALL_ANGLE: below it the series of sin t / t, (1 - cos t) / t^2
I3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def rotate(R, v) -> list:
    """R v for R as nested lists (3 x 3) and a 3-sequence of floats."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    x, y, z = v
    return [r00 * x + r01 * y + r02 * z, r10 * x + r11 * y + r12 * z, r20 * x + r21 * y + r22 * z]


def rotate_t(R, v) -> list:
    """R^T v for R as nested lists (3 x 3) and a 3-sequence of floats."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    x, y, z = v
    return [r00 * x + r10 * y + r20 * z, r01 * x + r11 * y + r21 * z, r02 * x + r12 * y + r22 * z]


def quat_normalized(q) -> tuple[float, float, float, float] | None:
    """q / |q| as floats, or None when |q| is not within 1e-3 of 1 (or not finite): the check
    the ground station applies to a telemetry quaternion (float32 on the wire)."""
    w, x, y, z = (float(c) for c in q)
    nq = math.sqrt(w * w + x * x + y * y + z * z)
    if not (math.isfinite(nq) and abs(nq - 1.0) < 1e-3):
        return None
    return w / nq, x / nq, y / nq, z / nq


def quat_to_rows(q) -> list:
    """Unit quaternion w, x, y, z (body -> NED, normalized here) -> R as nested lists (3 x 3):
    the formulas of controllers.so3.quat_wxyz_to_matrix for one quaternion, in floats."""
    w, x, y, z = (float(c) for c in q)
    s = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w * s, x * s, y * s, z * s
    return [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]


def rows_to_quat(R) -> tuple[float, float, float, float]:
    """R (3 x 3 nested) -> unit quaternion w, x, y, z with w >= 0: Shepperd's method as in
    so3.matrix_to_quat_wxyz (K = 4 q q^T, the row of K's largest diagonal entry)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    k00 = r00 + r11 + r22 + 1.0
    k11 = r00 - r11 - r22 + 1.0
    k22 = -r00 + r11 - r22 + 1.0
    k33 = -r00 - r11 + r22 + 1.0
    k01, k02, k03 = r21 - r12, r02 - r20, r10 - r01
    k12, k13, k23 = r01 + r10, r02 + r20, r12 + r21
    m = max(k00, k11, k22, k33)
    if k00 == m:
        row, d = (k00, k01, k02, k03), k00
    elif k11 == m:
        row, d = (k01, k11, k12, k13), k11
    elif k22 == m:
        row, d = (k02, k12, k22, k23), k22
    else:
        row, d = (k03, k13, k23, k33), k33
    f = 2.0 * math.sqrt(d)
    w, x, y, z = row[0] / f, row[1] / f, row[2] / f, row[3] / f
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(w * w + x * x + y * y + z * z)  # R a little off SO(3): still a unit q
    return w / s, x / s, y / s, z / s


def matmul_rows(A, B) -> list:
    """A B for two nested-list 3 x 3 matrices."""
    (b00, b01, b02), (b10, b11, b12), (b20, b21, b22) = B
    return [[a0 * b00 + a1 * b10 + a2 * b20, a0 * b01 + a1 * b11 + a2 * b21, a0 * b02 + a1 * b12 + a2 * b22]
            for a0, a1, a2 in A]


def exp_rows(w) -> list:
    """exp(hat(w)) (Rodrigues, as so3.exp) for one rotation vector w (3,) -> 3 x 3 nested:
    I + (sin t / t) hat(w) + ((1 - cos t) / t^2) hat(w)^2, t = |w|."""
    x, y, z = (float(c) for c in w)
    t2 = x * x + y * y + z * z
    t = math.sqrt(t2)
    if t < _SMALL_ANGLE:
        a = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
        b = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
    else:
        a = math.sin(t) / t
        b = (1.0 - math.cos(t)) / (t * t)
    # hat(w)^2 = w w^T - t^2 I
    xy, xz, yz = b * x * y, b * x * z, b * y * z
    return [[1.0 - b * (y * y + z * z), -a * z + xy, a * y + xz],
            [a * z + xy, 1.0 - b * (x * x + z * z), -a * x + yz],
            [-a * y + xz, a * x + yz, 1.0 - b * (x * x + y * y)]]
