"""The camera / range measurement model: poses -> what each observer's sensors report.

One model for every source of poses: the stub's true poses (sitl/sensors.py) and the poses the
ground station reconstructs from the vehicles' telemetry (swarm_bridge/sensors.py).

Geometry, for every observed pair (i, j) (the union of E_B and E_D, `sensor_pairs`):

    u_ij = p_i - p_j [NED],  r_ij = |u_ij|,  b_ij = R_i^T u_ij / r_ij   [unit, body FRD of i]

b_ij points from j to i (the laws' sign); the camera looks along body +x, so j is in view when
the direction to it, -b_ij, lies in the cone of full angle fov about +x:

    -b_ij . e_x >= cos(fov / 2)            (fov = 360 deg: omnidirectional, no cone test at all)

and r_ij <= max_range. Range sensors are omnidirectional (max range only). Coincident vehicles
(r < 1e-12) have no bearing and are neither in view nor in range.

Noise (sigma = bearing std in radians): b_ij is rotated on the sphere by the exponential map of
the tangent vector t = sigma P(b_ij) n, n ~ N(0, I3), P(b) = I - b b^T:

    b' = cos|t| b + sin|t| t / |t|         (angle(b', b) = |t|;  E[angle^2] = 2 sigma^2)

then renormalized; ranges r' = max(r + sigma_r n, 1e-6). Each bearing and each range is dropped
independently with probability `dropout`. The draws are made in a fixed order and amount
(n_b (P, 3), drop_b (P,), n_r (P,), drop_r (P,)) whatever is in view, so a seeded run repeats
exactly.

The exposure attitude a Camera carries is R_i at the exposure as a unit quaternion w, x, y, z
with w >= 0 (`exposure_quats`).

Shapes: p_ned (n, 3) world NED positions; R_ned_body (n, 3, 3) body FRD -> NED; pairs (P, 2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import so3
from .so3_rows import rotate_t

__all__ = ["SensorSpec", "sensor_pairs", "geometry", "perturb_bearings", "measure", "exposure_quats", "MIN_RANGE_M",
           "measure_floats"]

MIN_RANGE_M = 1e-6  # keeps noisy ranges > 0 (the bus schema rejects r <= 0)


@dataclass(frozen=True)
class SensorSpec:
    """The sensor model's parameters: sigma_rad (bearing std, rad), sigma_m (range std, m),
    cos_half_fov (-inf: omnidirectional), max_range_m, dropout (probability per measurement)."""

    sigma_rad: float = 0.0
    sigma_m: float = 0.0
    cos_half_fov: float = -math.inf
    max_range_m: float = math.inf
    dropout: float = 0.0

    @property
    def exact(self) -> bool:
        """Noise-free, omnidirectional, unlimited range, no dropout: every measurement, exact."""
        return (self.sigma_rad == 0 and self.sigma_m == 0 and self.cos_half_fov == -math.inf
                and self.max_range_m == math.inf and self.dropout == 0)

    @classmethod
    def from_config(cls, s) -> "SensorSpec":
        """From a scenario's [sensors] (controllers.scenario.SensorConfig)."""
        # 360: every direction, with no cone test at all (j exactly behind gives -b . e_x = -1 -
        # an ulp, which a >= -1 test rejected at random)
        cos_half = -math.inf if s.fov_deg >= 360.0 else math.cos(math.radians(s.fov_deg) / 2.0)
        return cls(math.radians(s.bearing_noise_deg), float(s.range_noise_m), cos_half, float(s.max_range_m),
                   float(s.dropout))


def sensor_pairs(bearing_edges: np.ndarray, distance_edges: np.ndarray) -> np.ndarray:
    """Observed pairs (i, j): the union of E_B and E_D, sorted by (i, j). -> (P, 2) int."""
    e = np.concatenate([np.asarray(bearing_edges).reshape(-1, 2), np.asarray(distance_edges).reshape(-1, 2)])
    return np.unique(e.astype(np.int64), axis=0) if len(e) else np.zeros((0, 2), dtype=np.int64)


def geometry(p_ned: np.ndarray, R_ned_body: np.ndarray, ii: np.ndarray, jj: np.ndarray):
    """Noise-free b_ij (P, 3) body FRD of i, r_ij (P,) and the coincident mask (P,) bool (their
    bearing is undefined: b = R_i^T u_ij with r taken as 1)."""
    u_ned = p_ned[ii] - p_ned[jj]  # u_ij = p_i - p_j
    r = np.sqrt(np.einsum("pk,pk->p", u_ned, u_ned))
    coincident = r < 1e-12
    r_safe = np.where(coincident, 1.0, r)
    b = np.einsum("pki,pk->pi", R_ned_body[ii], u_ned / r_safe[:, None])  # b_ij = R_i^T u_ij / r_ij
    return b, r, coincident


def perturb_bearings(b: np.ndarray, n_b: np.ndarray, sigma_rad: float) -> np.ndarray:
    """b' = cos|t| b + sin|t| t / |t|, t = sigma P(b) n, renormalized. b, n_b (P, 3) -> (P, 3)."""
    t = sigma_rad * (n_b - np.einsum("pk,pk->p", n_b, b)[:, None] * b)  # sigma P(b) n
    ang = np.sqrt(np.einsum("pk,pk->p", t, t))
    # sin|t| / |t| -> 1 as |t| -> 0 (np.sinc(x/pi) = sin x / x, finite at 0)
    b = np.cos(ang)[:, None] * b + np.sinc(ang / np.pi)[:, None] * t
    return b / np.sqrt(np.einsum("pk,pk->p", b, b))[:, None]


def measure(p_ned: np.ndarray, R_ned_body: np.ndarray, ii: np.ndarray, jj: np.ndarray, spec: SensorSpec,
            rng: np.random.Generator):
    """Noisy bearings and ranges of the pairs (ii[p], jj[p]) and what is delivered.

    -> (b_body (P, 3), r_m (P,), camera_ok (P,) bool, range_ok (P,) bool, in_range (P,) bool,
    in_view (P,) bool). camera_ok = in_range & in_view & kept; range_ok = in_range & kept.
    """
    P = len(ii)
    b, r, coincident = geometry(p_ned, R_ned_body, ii, jj)
    # random draws: always the same amount in the same order (determinism under a seed)
    n_b = rng.standard_normal((P, 3))
    drop_b = rng.random(P)
    n_r = rng.standard_normal(P)
    drop_r = rng.random(P)
    if spec.sigma_rad > 0.0:
        b = perturb_bearings(b, n_b, spec.sigma_rad)
    r_meas = np.maximum(r + spec.sigma_m * n_r, MIN_RANGE_M) if spec.sigma_m > 0.0 else r
    in_range = (r <= spec.max_range_m) & ~coincident
    in_view = -b[:, 0] >= spec.cos_half_fov  # direction to j is -b_ij
    cam_ok = in_range & in_view & (drop_b >= spec.dropout)
    rng_ok = in_range & (drop_r >= spec.dropout)
    return b, r_meas, cam_ok, rng_ok, in_range, in_view


def exposure_quats(R_ned_body: np.ndarray) -> np.ndarray:
    """Each camera's attitude at the exposure (the Camera extension), R (m, 3, 3) -> q (m, 4)
    w, x, y, z, w >= 0, exactly unit in f64 (the schema's 1e-6 holds)."""
    q = so3.matrix_to_quat_wxyz(R_ned_body)
    return q / np.sqrt(np.einsum("ki,ki->k", q, q))[:, None]


def measure_floats(p_ned, R_ned_body, ii: list, jj: list, spec: SensorSpec, rng: np.random.Generator):
    """`measure` in Python floats for a few pairs (the same draws from `rng`, the same formulas;
    equal to it to round-off): p_ned[i] (3,) and R_ned_body[i] (3 x 3 nested) indexable by the
    vehicle ids in ii, jj (lists). -> lists (b_body (P,) of (3,), r_m, camera_ok, range_ok,
    in_range, in_view)."""
    P = len(ii)
    n_b = rng.standard_normal((P, 3)).tolist()
    drop_b = rng.random(P).tolist()
    n_r = rng.standard_normal(P).tolist()
    drop_r = rng.random(P).tolist()
    sigma, sigma_m, cos_half, max_r, dropout = spec.sigma_rad, spec.sigma_m, spec.cos_half_fov, spec.max_range_m, spec.dropout
    bs, rs, cam_ok, rng_ok, in_range, in_view = [], [], [], [], [], []
    for k in range(P):
        pi, pj = p_ned[ii[k]], p_ned[jj[k]]
        u0, u1, u2 = pi[0] - pj[0], pi[1] - pj[1], pi[2] - pj[2]  # u_ij = p_i - p_j
        r = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
        coincident = r < 1e-12
        r_safe = 1.0 if coincident else r
        u0, u1, u2 = u0 / r_safe, u1 / r_safe, u2 / r_safe
        b0, b1, b2 = rotate_t(R_ned_body[ii[k]], (u0, u1, u2))  # b_ij = R_i^T u_ij
        if sigma > 0.0:  # perturb_bearings
            n0, n1, n2 = n_b[k]
            d = n0 * b0 + n1 * b1 + n2 * b2
            t0, t1, t2 = sigma * (n0 - d * b0), sigma * (n1 - d * b1), sigma * (n2 - d * b2)
            ang = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
            c, sc = math.cos(ang), (math.sin(ang) / ang if ang > 0.0 else 1.0)
            b0, b1, b2 = c * b0 + sc * t0, c * b1 + sc * t1, c * b2 + sc * t2
            nb = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
            b0, b1, b2 = b0 / nb, b1 / nb, b2 / nb
        bs.append((b0, b1, b2))
        rs.append(max(r + sigma_m * n_r[k], MIN_RANGE_M) if sigma_m > 0.0 else r)
        ok_r = r <= max_r and not coincident
        ok_v = -b0 >= cos_half
        in_range.append(ok_r)
        in_view.append(ok_v)
        cam_ok.append(ok_r and ok_v and drop_b[k] >= dropout)
        rng_ok.append(ok_r and drop_r[k] >= dropout)
    return bs, rs, cam_ok, rng_ok, in_range, in_view
