"""WGS-84 geodesy: geodetic <-> ECEF <-> local NED about a geodetic origin (exact, closed form).

Frames
- geodetic: latitude phi, longitude lambda [deg], height h above the WGS-84 ellipsoid [m].
  MAVLink's GLOBAL_POSITION_INT.alt is AMSL (geoid); every vehicle of a swarm reports it against
  the same geoid model, so using it as h gives a common vertical datum: the geoid undulation
  (tens of metres, nearly constant over a flight area) shifts all vehicles alike and cancels in
  relative positions.
- ECEF: Earth-centred, Earth-fixed cartesian [m].
- local NED about an origin (phi0, lambda0, h0): the tangent frame of the ellipsoid at the origin,
  x north, y east, z down (the world frame of this project). It is exact, not flat-earth: a point
  km away lies below the tangent plane (z > 0 at h = h0) by d^2 / (2 R).

Equations (a = 6378137 m, f = 1 / 298.257223563, e^2 = f (2 - f), b = a (1 - f)):
    N(phi) = a / sqrt(1 - e^2 sin^2 phi)
    x = (N + h) cos phi cos lambda,  y = (N + h) cos phi sin lambda,  z = (N (1 - e^2) + h) sin phi
    p_ned = R_ned_ecef(phi0, lambda0) (x_ecef - x0_ecef)
    R_ned_ecef = [[-sin phi cos lambda, -sin phi sin lambda,  cos phi],
                  [-sin lambda,          cos lambda,          0      ],
                  [-cos phi cos lambda, -cos phi sin lambda, -sin phi]]
ECEF -> geodetic is Heikkinen's exact closed form (Zhu 1994, IEEE TAES 30(3)), sub-millimetre
at any height a vehicle flies; no iteration.

A vehicle's attitude is reported relative to its own local NED (the tangent frame where it is).
In the shared frame about the origin it is R_origin_body = R_ned_ecef(origin) R_ned_ecef(here)^T
R_here_body (`ned_rotation`): about d / R radians apart for vehicles d apart (1.6e-4 rad at 1 km).

Shapes: lat, lon, alt broadcast together ((...,)); positions (..., 3).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["WGS84_A", "WGS84_F", "Geodetic", "geodetic_to_ecef", "ecef_to_geodetic", "R_ned_ecef",
           "geodetic_to_ned", "ned_to_geodetic", "ned_rotation", "ned_point_and_rotation"]

WGS84_A = 6378137.0  # m, equatorial radius
WGS84_F = 1.0 / 298.257223563  # flattening
_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared
_B = WGS84_A * (1.0 - WGS84_F)  # polar radius
_EP2 = (WGS84_A ** 2 - _B ** 2) / _B ** 2  # second eccentricity squared


@dataclass(frozen=True)
class Geodetic:
    """A geodetic point: latitude, longitude [deg] (WGS-84), altitude [m] (MAVLink AMSL)."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self):
        if not (np.isfinite(self.lat_deg) and -90.0 <= self.lat_deg <= 90.0):
            raise ValueError(f"latitude must be in [-90, 90] deg, got {self.lat_deg}")
        if not (np.isfinite(self.lon_deg) and -180.0 <= self.lon_deg <= 180.0):
            raise ValueError(f"longitude must be in [-180, 180] deg, got {self.lon_deg}")
        if not np.isfinite(self.alt_m):
            raise ValueError(f"altitude must be finite, got {self.alt_m}")

    @classmethod
    def parse(cls, text: str) -> "Geodetic":
        """'LAT,LON,ALT' (deg, deg, m), as ArduPilot's `--home` (a fourth field, yaw, is allowed
        and ignored). Raises ValueError with a one-line message."""
        parts = [s.strip() for s in str(text).split(",")]
        if len(parts) not in (3, 4):
            raise ValueError(f"expected LAT,LON,ALT, got {text!r}")
        try:
            lat, lon, alt = (float(x) for x in parts[:3])
        except ValueError:
            raise ValueError(f"expected LAT,LON,ALT numbers, got {text!r}") from None
        return cls(lat, lon, alt)


def geodetic_to_ecef(lat_deg, lon_deg, alt_m) -> np.ndarray:
    """(...,) deg, deg, m -> (..., 3) ECEF metres."""
    phi, lam = np.radians(lat_deg), np.radians(lon_deg)
    h = np.asarray(alt_m, dtype=float)
    s, c = np.sin(phi), np.cos(phi)
    N = WGS84_A / np.sqrt(1.0 - _E2 * s * s)
    return np.stack(np.broadcast_arrays((N + h) * c * np.cos(lam), (N + h) * c * np.sin(lam),
                                        (N * (1.0 - _E2) + h) * s), axis=-1)


def ecef_to_geodetic(x_ecef) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(..., 3) ECEF metres -> (lat_deg, lon_deg, alt_m), each (...,). Heikkinen's closed form."""
    x_ecef = np.asarray(x_ecef, dtype=float)
    x, y, z = x_ecef[..., 0], x_ecef[..., 1], x_ecef[..., 2]
    a, b, e2 = WGS84_A, _B, _E2
    r2 = x * x + y * y
    r = np.sqrt(r2)
    F = 54.0 * b * b * z * z
    G = r2 + (1.0 - e2) * z * z - e2 * (a * a - b * b)
    c = e2 * e2 * F * r2 / (G * G * G)
    s = np.cbrt(1.0 + c + np.sqrt(c * c + 2.0 * c))
    k = s + 1.0 + 1.0 / s
    P = F / (3.0 * k * k * G * G)
    Q = np.sqrt(1.0 + 2.0 * e2 * e2 * P)
    r0 = -(P * e2 * r) / (1.0 + Q) + np.sqrt(np.maximum(
        0.5 * a * a * (1.0 + 1.0 / Q) - P * (1.0 - e2) * z * z / (Q * (1.0 + Q)) - 0.5 * P * r2, 0.0))
    t = r - e2 * r0
    U = np.sqrt(t * t + z * z)
    V = np.sqrt(t * t + (1.0 - e2) * z * z)
    z0 = b * b * z / (a * V)
    h = U * (1.0 - b * b / (a * V))
    lat = np.degrees(np.arctan2(z + _EP2 * z0, r))
    lon = np.degrees(np.arctan2(y, x))
    return lat, lon, h


def R_ned_ecef(lat_deg, lon_deg) -> np.ndarray:
    """Rotation ECEF -> local NED at (lat, lon): (...,) -> (..., 3, 3); v_ned = R v_ecef."""
    phi, lam = np.radians(lat_deg), np.radians(lon_deg)
    sp, cp, sl, cl = np.sin(phi), np.cos(phi), np.sin(lam), np.cos(lam)
    R = np.empty(np.broadcast(sp, sl).shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 0, 2] = -sp * cl, -sp * sl, cp
    R[..., 1, 0], R[..., 1, 1], R[..., 1, 2] = -sl, cl, 0.0
    R[..., 2, 0], R[..., 2, 1], R[..., 2, 2] = -cp * cl, -cp * sl, -sp
    return R


@functools.lru_cache(maxsize=64)
def _origin_frame(origin: Geodetic) -> tuple[np.ndarray, np.ndarray]:
    """(R_ned_ecef (3, 3), ECEF position (3,)) of `origin`, computed once per origin (read-only):
    the telemetry of every vehicle converts about the same origin at every tick."""
    R = R_ned_ecef(origin.lat_deg, origin.lon_deg)
    x = geodetic_to_ecef(origin.lat_deg, origin.lon_deg, origin.alt_m)
    R.setflags(write=False)
    x.setflags(write=False)
    return R, x


def geodetic_to_ned(lat_deg, lon_deg, alt_m, origin: Geodetic) -> np.ndarray:
    """Points (...,) geodetic -> (..., 3) NED metres about `origin` (exact)."""
    R0, x0 = _origin_frame(origin)
    d = geodetic_to_ecef(lat_deg, lon_deg, alt_m) - x0
    return np.einsum("ij,...j->...i", R0, d)


def ned_to_geodetic(p_ned, origin: Geodetic) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(..., 3) NED metres about `origin` -> (lat_deg, lon_deg, alt_m), each (...,) (exact)."""
    R0, x0 = _origin_frame(origin)
    x = x0 + np.einsum("ji,...j->...i", R0, p_ned)
    return ecef_to_geodetic(x)


def ned_rotation(lat_deg, lon_deg, origin: Geodetic) -> np.ndarray:
    """R_origin_here (..., 3, 3): maps vectors in the local NED at (lat, lon) into the NED about
    `origin`: R_ned_ecef(origin) R_ned_ecef(lat, lon)^T. Identity at the origin."""
    R_here = R_ned_ecef(lat_deg, lon_deg)
    return np.einsum("ij,...kj->...ik", _origin_frame(origin)[0], R_here)


@functools.lru_cache(maxsize=64)
def _origin_frame_floats(origin: Geodetic) -> tuple[tuple, tuple]:
    """`_origin_frame` as float tuples: (R_ned_ecef rows, ECEF position)."""
    R, x = _origin_frame(origin)
    return tuple(tuple(r) for r in R.tolist()), tuple(x.tolist())


def ned_point_and_rotation(lat_deg: float, lon_deg: float, alt_m: float, origin: Geodetic) -> tuple[tuple, list]:
    """One point in Python floats: -> (p_ned (3,) = geodetic_to_ned, R_origin_here (3 x 3 nested)
    = ned_rotation), the same formulas in the same order (equal to them to round-off), the
    trigonometry shared: what a per-message telemetry conversion needs without numpy's per-call
    cost on (3,) arrays."""
    R0, (x0, y0, z0) = _origin_frame_floats(origin)
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = R0
    phi, lam = math.radians(lat_deg), math.radians(lon_deg)
    h = float(alt_m)
    sp, cp, sl, cl = math.sin(phi), math.cos(phi), math.sin(lam), math.cos(lam)
    N = WGS84_A / math.sqrt(1.0 - _E2 * sp * sp)
    dx, dy, dz = (N + h) * cp * cl - x0, (N + h) * cp * sl - y0, (N * (1.0 - _E2) + h) * sp - z0
    p = (a0 * dx + a1 * dy + a2 * dz, b0 * dx + b1 * dy + b2 * dz, c0 * dx + c1 * dy + c2 * dz)
    # R_ned_ecef(here) rows; R_origin_here = R0 R_here^T
    here = ((-sp * cl, -sp * sl, cp), (-sl, cl, 0.0), (-cp * cl, -cp * sl, -sp))
    return p, [[r0 * e0 + r1 * e1 + r2 * e2 for e0, e1, e2 in here] for r0, r1, r2 in R0]
