"""SO(3) helpers, vectorized over any leading axes.

Conventions used across `controllers` (written once here):
- A rotation matrix `R` maps body (FRD) coordinates to world (local NED) coordinates:
  `x_world = R @ x_body`. Shape `(..., 3, 3)`.
- Tangent vectors / rotation vectors are body-frame: `R_new = R @ exp(hat(w))`. Shape `(..., 3)`.
- Quaternions in `controllers` are scalar-first **w, x, y, z** (MAVLink's order), body -> world.
  scipy and rerun use x, y, z, w: convert with `quat_wxyz_to_xyzw` / `quat_xyzw_to_wxyz`.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "hat",
    "vee",
    "exp",
    "log",
    "orthonormalize",
    "quat_wxyz_to_matrix",
    "matrix_to_quat_wxyz",
    "quat_wxyz_to_xyzw",
    "quat_xyzw_to_wxyz",
    "euler_zyx_to_matrix",
    "matrix_to_euler_zyx",
    "yaw_matrix",
]

# Below this angle the Taylor series of sin(t)/t and (1-cos t)/t^2 is exact to float64
# round-off (next terms ~t^4/120 < 1e-17), and it avoids the 0/0 of the closed forms.
_SMALL_ANGLE = 1e-4


def hat(w: np.ndarray) -> np.ndarray:
    """Skew matrix: `hat(w) @ x = w x x`. w: (..., 3) -> (..., 3, 3)."""
    w = np.asarray(w, dtype=float)
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1] = -w[..., 2]
    out[..., 0, 2] = w[..., 1]
    out[..., 1, 0] = w[..., 2]
    out[..., 1, 2] = -w[..., 0]
    out[..., 2, 0] = -w[..., 1]
    out[..., 2, 1] = w[..., 0]
    return out


def vee(W: np.ndarray) -> np.ndarray:
    """Inverse of `hat` (of the skew part): (..., 3, 3) -> (..., 3)."""
    W = np.asarray(W, dtype=float)
    return 0.5 * np.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]],
        axis=-1,
    )


def exp(w: np.ndarray) -> np.ndarray:
    """Exact SO(3) exponential (Rodrigues). w: (..., 3) rotation vectors -> (..., 3, 3).

    exp(hat(w)) = I + (sin t / t) hat(w) + ((1 - cos t) / t^2) hat(w)^2,  t = |w|.
    """
    w = np.asarray(w, dtype=float)
    t2 = np.sum(w * w, axis=-1)
    t = np.sqrt(t2)
    small = t < _SMALL_ANGLE
    # Safe denominators: the untaken branch must not divide 0 by 0.
    t_safe = np.where(small, 1.0, t)
    a = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(t_safe) / t_safe)
    b = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - np.cos(t_safe)) / (t_safe * t_safe))
    W = hat(w)
    WW = W @ W
    I = np.broadcast_to(np.eye(3), W.shape)
    return I + a[..., None, None] * W + b[..., None, None] * WW


def log(R: np.ndarray) -> np.ndarray:
    """Exact SO(3) logarithm: (..., 3, 3) -> rotation vectors (..., 3) with |w| in [0, pi].

    Near 0: w = vee(R - R^T) / 2 * t / sin t (series). Near pi, sin t -> 0 and the skew part
    carries no information, so the axis is read from the symmetric part
    R + R^T = 2 cos t I + 2 (1 - cos t) a a^T, from its largest diagonal column.
    """
    R = np.asarray(R, dtype=float)
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    c = np.clip(0.5 * (tr - 1.0), -1.0, 1.0)
    s = vee(R)  # = sin(t) * axis
    # atan2 rather than arccos: arccos loses half the digits near t = 0 and t = pi.
    sin_t = np.linalg.norm(s, axis=-1)
    t = np.arctan2(sin_t, c)
    small = t < _SMALL_ANGLE
    near_pi = t > np.pi - 1e-3
    sin_safe = np.where(small | near_pi, 1.0, sin_t)
    t2 = t * t
    scale = np.where(small, 1.0 + t2 / 6.0 + 7.0 * t2 * t2 / 360.0, t / sin_safe)
    w = scale[..., None] * s

    if np.any(near_pi):
        # a a^T = (R + R^T - 2 c I) / (2 (1 - c)); pick the column with the largest diagonal.
        S = 0.5 * (R + np.swapaxes(R, -1, -2))
        one_minus_c = np.where(near_pi, 1.0 - c, 1.0)
        A = (S - c[..., None, None] * np.eye(3)) / one_minus_c[..., None, None]
        diag = np.diagonal(A, axis1=-2, axis2=-1)
        k = np.argmax(diag, axis=-1)
        col = np.take_along_axis(A, k[..., None, None].repeat(3, axis=-1), axis=-2)[..., 0, :]
        dk = np.sqrt(np.maximum(np.take_along_axis(diag, k[..., None], axis=-1), 1e-300))
        axis = col / dk
        # Sign of the axis from the (small but nonzero) skew part, when it has any.
        sign = np.where(np.sum(axis * s, axis=-1) < 0.0, -1.0, 1.0)
        w_pi = (sign * t)[..., None] * axis
        w = np.where(near_pi[..., None], w_pi, w)
    return w


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (polar decomposition via SVD), (..., 3, 3) -> (..., 3, 3)."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=float))
    d = np.sign(np.linalg.det(U @ Vt))
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternion w, x, y, z (body -> world) -> rotation matrix. (..., 4) -> (..., 3, 3).

    The quaternion is normalized first; a zero quaternion raises ValueError.
    """
    q = np.asarray(q, dtype=float)
    nrm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(nrm < 1e-12) or not np.all(np.isfinite(q)):
        raise ValueError("quaternion must be finite and non-zero")
    w, x, y, z = np.moveaxis(q / nrm, -1, 0)
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - w * z)
    out[..., 0, 2] = 2 * (x * z + w * y)
    out[..., 1, 0] = 2 * (x * y + w * z)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - w * x)
    out[..., 2, 0] = 2 * (x * z - w * y)
    out[..., 2, 1] = 2 * (y * z + w * x)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def _shepperd_table() -> np.ndarray:
    """(9, 10): kappa = 1_diag + vec(R) @ table, the 10 distinct entries of K = 4 q q^T,
    (K00, K11, K22, K33, K01, K02, K03, K12, K13, K23), each affine in R's entries."""
    terms = (((0, 0, 1), (1, 1, 1), (2, 2, 1)), ((0, 0, 1), (1, 1, -1), (2, 2, -1)),
             ((0, 0, -1), (1, 1, 1), (2, 2, -1)), ((0, 0, -1), (1, 1, -1), (2, 2, 1)),
             ((2, 1, 1), (1, 2, -1)), ((0, 2, 1), (2, 0, -1)), ((1, 0, 1), (0, 1, -1)),
             ((0, 1, 1), (1, 0, 1)), ((0, 2, 1), (2, 0, 1)), ((1, 2, 1), (2, 1, 1)))
    table = np.zeros((9, 10))
    for col, entries in enumerate(terms):
        for r, c, sign in entries:
            table[3 * r + c, col] = sign
    return table


_K_OF_R = _shepperd_table()
_K_DIAG_ONE = np.array([1.0, 1.0, 1.0, 1.0, 0, 0, 0, 0, 0, 0])
_K_ROWS = np.array([[0, 4, 5, 6], [4, 1, 7, 8], [5, 7, 2, 9], [6, 8, 9, 3]])  # row k of K in kappa


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion w, x, y, z with w >= 0. (..., 3, 3) -> (..., 4).

    Shepperd's method as K = 4 q q^T (symmetric 4 x 4, affine in R):
        diag K = (1 + tr R, 1 + R00 - R11 - R22, 1 - R00 + R11 - R22, 1 - R00 - R11 + R22),
        K01 = R21 - R12, K02 = R02 - R20, K03 = R10 - R01,
        K12 = R01 + R10, K13 = R02 + R20, K23 = R12 + R21.
    Row k of K is 4 q_k q, so q = K[k] / (2 sqrt(K_kk)); k = argmax diag K keeps K_kk >= 1
    (the four diagonal entries sum to 4), so the divisor is never small.
    """
    R = np.asarray(R, dtype=float)
    kappa = R.reshape(-1, 9) @ _K_OF_R + _K_DIAG_ONE  # (m, 10)
    k = np.argmax(kappa[:, :4], axis=1)
    m = np.arange(len(kappa))
    q = kappa[m[:, None], _K_ROWS[k]] / (2.0 * np.sqrt(kappa[m, k]))[:, None]
    q *= np.where(q[:, :1] < 0.0, -1.0, 1.0)
    q /= np.sqrt((q * q).sum(axis=1))[:, None]  # R a little off SO(3): still a unit q
    return q.reshape(R.shape[:-2] + (4,))


def quat_wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """MAVLink order (w, x, y, z) -> scipy/rerun order (x, y, z, w)."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def quat_xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    """scipy/rerun order (x, y, z, w) -> MAVLink order (w, x, y, z)."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def euler_zyx_to_matrix(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Aerospace Z-Y-X Euler angles (yaw, then pitch, then roll; radians) -> R body->NED."""
    roll, pitch, yaw = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (roll, pitch, yaw)))
    return yaw_matrix(yaw) @ _rot_y(pitch) @ _rot_x(roll)


def matrix_to_euler_zyx(R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """R body->NED -> (roll, pitch, yaw) in radians, Z-Y-X aerospace convention."""
    R = np.asarray(R, dtype=float)
    pitch = -np.arcsin(np.clip(R[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    return roll, pitch, yaw_of(R)


def yaw_of(R: np.ndarray) -> np.ndarray:
    """The Z-Y-X yaw psi = atan2(R_10, R_00) of R (..., 3, 3) body -> NED: (...,) rad about NED down.

    Well defined unless the body x axis is vertical (|pitch| = 90 deg), where the Z-Y-X split
    itself is singular; atan2(0, 0) = 0 there."""
    R = np.asarray(R)
    return np.arctan2(R[..., 1, 0], R[..., 0, 0])


def yaw_matrix(yaw: np.ndarray) -> np.ndarray:
    """Rotation about the NED down axis by `yaw` radians: (...,) -> (..., 3, 3)."""
    yaw = np.asarray(yaw, dtype=float)
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.zeros(yaw.shape + (3, 3))
    out[..., 0, 0] = c
    out[..., 0, 1] = -s
    out[..., 1, 0] = s
    out[..., 1, 1] = c
    out[..., 2, 2] = 1.0
    return out


def _rot_x(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(np.shape(a) + (3, 3))
    out[..., 0, 0] = 1.0
    out[..., 1, 1] = c
    out[..., 1, 2] = -s
    out[..., 2, 1] = s
    out[..., 2, 2] = c
    return out


def _rot_y(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(np.shape(a) + (3, 3))
    out[..., 0, 0] = c
    out[..., 0, 2] = s
    out[..., 1, 1] = 1.0
    out[..., 2, 0] = -s
    out[..., 2, 2] = c
    return out
