"""Setpoint generation: the law's body-frame command -> limits -> plain setpoint values.

Pure: numbers in, numbers out (`Setpoint`: v_ned, yaw rate, body rates, flags; `PositionIntegrator`:
p_sp). The MAVLink messages that carry them (#84, #82) are built by the link's side,
`swarm_bridge.setpoint_messages`.

Frames: world = local NED, body = FRD, R_ned_body maps body -> NED (MAVLink quaternion w, x, y, z
from ATTITUDE_QUATERNION). The level frame of an agent is its yaw-aligned frame:
    R_ned_body = Rz(psi) R_tilt,   R_tilt = Ry(theta) Rx(phi)     (Z-Y-X Euler)
so a bearing b_body measured in the tilted body frame is b_level = R_tilt b_body in the level
frame, and a level-frame vector v_level is v_ned = Rz(psi) v_level in NED.

Two modes (see /work/shared/reference/mavlink.md for what the autopilots accept):
- rigid-body: v_ned = R_ned_body v_body sent as SET_POSITION_TARGET_LOCAL_NED (#84), frame 1
  (LOCAL_NED), type_mask 3527 (velocity only); body rates as SET_ATTITUDE_TARGET (#82) with
  type_mask 128 (ATTITUDE_IGNORE: rates + thrust), q = identity (ignored but unit length, which
  ArduCopter requires), thrust = the autopilot profile's `hold_thrust`:
    ardupilot: 0.5 = zero climb rate (thrust is a climb-rate demand unless GUID_OPTIONS bit 3);
    px4: 0.5 = normalized collective thrust at MPC_THR_HOVER's default (a fully actuated airframe
    takes its translation from #84; the value only matters to a real multirotor, which should
    use multirotor mode instead).
- multirotor (R^3 x S^1): v_ned = Rz(psi) v_level plus an earth-frame yaw rate psi_dot in one
  #84, frame 1, type_mask 1479 (velocity + yaw rate). ArduPilot needs the yaw rate present to
  keep its heading (it otherwise turns into the direction of travel).

PX4 in a whole flight (multirotor): velocity-only setpoints leave PX4's position loop without a
target (it is NaN in OFFBOARD), so the vehicle's slow velocity loop alone tracks the command and
nothing holds the altitude or the position the command implies. Instead each #84 carries the
integrated position with the velocity as feed-forward, type_mask 1472 (position + velocity + yaw
rate): p_sp(t_k) = p_sp(t_k-1) + v_ned (t_k - t_k-1), kept within `leash_m` of the vehicle's
position (`PositionIntegrator`), in the vehicle's own LOCAL_NED. PX4's position loop then
commands v_ff + MPC_XY_P (p_sp - p) (MPC_Z_P vertically): a lagging vehicle is pulled onto the
path the law asked for, and a hold (v = 0) holds position and altitude. ArduCopter keeps the
velocity setpoints (its GUIDED velocity control tracks them within ~3 %).

Limits (applied in this order by `apply_limits`): norm saturation of the command (speed, rate),
then min-separation (no velocity component toward a neighbour nearer than min_separation_m),
then the geofence box (no component leaving the box at/over its boundary). Both filters only
remove components; if after both the min-separation constraint is still violated the result is
zero velocity (always safe). Hold = zero velocity, zero rates, zero yaw rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controllers import so3
from controllers.agent_law import rotate

__all__ = [
    "Setpoint",
    "velocity_ned_from_body",
    "level_frame",
    "level_bearings",
    "earth_yaw_rate",
    "saturate_norm",
    "min_separation_filter",
    "geofence_filter",
    "apply_limits",
    "rigid_body_command",
    "multirotor_command",
    "rigid_body_setpoint",
    "multirotor_setpoint",
    "hold_setpoint",
    "PositionIntegrator",
]

# flags: the bus State bitfield is the one definition (swarm_bridge.bus.schema)
from .bus.schema import (  # noqa: E402
    STATE_ARMED as FLAG_ARMED,
    STATE_GEOFENCE as FLAG_GEOFENCE,
    STATE_HEARTBEAT_LOST as FLAG_HEARTBEAT_LOST,
    STATE_HOLD as FLAG_HOLD,
    STATE_MIN_SEPARATION as FLAG_MIN_SEPARATION,
    STATE_OFFBOARD as FLAG_OFFBOARD,
    STATE_SATURATED as FLAG_SATURATED,
    STATE_STALE as FLAG_STALE,
)


@dataclass(frozen=True)
class Setpoint:
    """What one tick sends.

    v_ned (3,) m/s, local NED. yaw_rate: earth-frame psi_dot rad/s (multirotor) or None
    (rigid-body: not sent in #84). w_body (3,) body FRD rates rad/s (rigid-body) or None.
    flags: FLAG_* bits raised by the limits (SATURATED, MIN_SEPARATION, GEOFENCE, HOLD).
    """

    v_ned: np.ndarray
    yaw_rate: float | None
    w_body: np.ndarray | None
    flags: int = 0

    @property
    def is_hold(self) -> bool:
        return bool(self.flags & FLAG_HOLD)


# ------------------------------------------------------------------ frame kernels

def velocity_ned_from_body(R_ned_body: np.ndarray, v_body: np.ndarray) -> np.ndarray:
    """v_ned = R_ned_body v_body. (..., 3, 3), (..., 3) -> (..., 3)."""
    return np.einsum("...ij,...j->...i", R_ned_body, v_body)


def level_frame(R_ned_body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split R_ned_body = Rz(psi) R_tilt. -> (psi (...,) rad, R_tilt (..., 3, 3)).

    psi = so3.yaw_of(R) (its singularity: see there).
    """
    R = np.asarray(R_ned_body, dtype=float)
    psi = so3.yaw_of(R)
    R_tilt = np.einsum("...ji,...jk->...ik", so3.yaw_matrix(psi), R)  # Rz(psi)^T R
    return psi, R_tilt


def level_bearings(R_ned_body: np.ndarray, b_body: np.ndarray) -> np.ndarray:
    """Bearings de-rotated by roll and pitch: b_level = R_tilt b_body. R (3,3), b (m,3) -> (m,3)."""
    _, R_tilt = level_frame(R_ned_body)
    return np.asarray(b_body, dtype=float) @ R_tilt.T


def earth_yaw_rate(R_ned_body: np.ndarray, w_body: np.ndarray) -> float:
    """psi_dot = (q sin(phi) + r cos(phi)) / cos(theta) from body rates w_body = (p, q, r).

    Z-Y-X kinematics; singular at |theta| = 90 deg, where cos(theta) is clamped to 1e-9 in
    magnitude (a finite, large value instead of inf: the saturation that follows bounds it).
    """
    roll, pitch, _ = so3.matrix_to_euler_zyx(np.asarray(R_ned_body, dtype=float))
    c = math.cos(float(pitch))
    c = math.copysign(max(abs(c), 1e-9), c)
    _, q, r = (float(x) for x in w_body)
    return (q * math.sin(float(roll)) + r * math.cos(float(roll))) / c


# ------------------------------------------------------------------ limits

def saturate_norm(x: np.ndarray, limit: float) -> tuple[np.ndarray, bool]:
    """x * min(1, limit / |x|): direction kept. -> (x_sat, saturated). limit may be inf."""
    x = np.asarray(x, dtype=float)
    if x.shape == (3,):
        x0, x1, x2 = x.tolist()
        nrm = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    else:
        nrm = math.sqrt(float(x @ x))
    if not math.isfinite(nrm):
        return np.zeros_like(x), True  # a NaN/inf command never reaches the wire
    if nrm > limit:
        return x * (limit / nrm), True
    return x, False


def min_separation_filter(v_ned: np.ndarray, dir_ned: np.ndarray, r: np.ndarray,
                          min_separation_m: float) -> tuple[np.ndarray, bool]:
    """Remove the closing component toward every neighbour nearer than min_separation_m.

    dir_ned (k, 3): unit vectors from this agent toward each neighbour (NED); r (k,) ranges
    (NaN = unknown: ignored). For an active neighbour d with v . d > 0: v <- v - (v . d) d.
    Sequential projections onto several half-spaces can re-open an earlier one; after a few
    passes a still-violated set gives v = 0. -> (v, active).
    """
    if len(r) == 0:
        return np.array(v_ned, dtype=float), False
    v = np.array(v_ned, dtype=float)
    d = np.asarray(dir_ned, dtype=float).reshape(-1, 3)
    r = np.asarray(r, dtype=float).reshape(-1)
    near = d[r < min_separation_m]  # NaN compares False: unknown ranges are ignored
    if len(near) == 0:
        return v, False
    for _ in range(4):  # passes over the (few) near neighbours
        closing = near @ v
        if np.all(closing <= 1e-12):
            return v, True
        for dk in near[closing > 1e-12]:
            c = float(dk @ v)
            if c > 0:
                v = v - c * dk
    if np.any(near @ v > 1e-12):
        v = np.zeros(3)
    return v, True


def geofence_filter(v_ned: np.ndarray, p_ned: np.ndarray | None, box_min, box_max) -> tuple[np.ndarray, bool]:
    """Zero each velocity component that would leave the box [box_min, box_max] (NED metres)
    while at or beyond that face: (p >= max and v > 0) or (p <= min and v < 0). -> (v, active).
    No box or unknown position -> unchanged."""
    v = np.asarray(v_ned, dtype=float)
    if box_min is None or box_max is None or p_ned is None:
        return v, False
    # three components: plain floats (NaN compares False either way, as in the array form)
    vs = v.tolist()
    out = [(float(pk) >= float(hi) and vk > 0) or (float(pk) <= float(lo) and vk < 0)
           for vk, pk, lo, hi in zip(vs, p_ned, box_min, box_max)]
    if not any(out):
        return v, False
    return np.array([0.0 if o else vk for o, vk in zip(out, vs)]), True


def apply_limits(v_ned: np.ndarray, p_ned, dir_ned, r, min_separation_m: float, box_min, box_max) -> tuple[np.ndarray, int]:
    """min-separation, then geofence, then a final min-separation check. -> (v_ned, flags)."""
    flags = 0
    v, sep = min_separation_filter(v_ned, dir_ned, r, min_separation_m)
    if sep:
        flags |= FLAG_MIN_SEPARATION
    v, fence = geofence_filter(v, p_ned, box_min, box_max)
    if fence:
        flags |= FLAG_GEOFENCE
        if sep:
            v2, _ = min_separation_filter(v, dir_ned, r, min_separation_m)
            if not np.allclose(v2, v, rtol=0.0, atol=1e-12):
                v = np.zeros(3)  # the two filters disagree: stop (satisfies both)
    return v, flags


# ------------------------------------------------------------------ setpoints

def rigid_body_command(R_ned_body: np.ndarray, v_body: np.ndarray, w_body: np.ndarray, max_speed: float,
                       max_rate: float) -> tuple[np.ndarray, np.ndarray, bool]:
    """Rigid-body mode before the limits: saturate |v_body|, |w_body|; v_ned = R v_body.
    -> (v_ned (3,), w_body (3,) saturated, saturated)."""
    v_b, sat_v = saturate_norm(v_body, max_speed)
    w_b, sat_w = saturate_norm(w_body, max_rate)
    v_ned = np.array(rotate(np.asarray(R_ned_body, float).tolist(), v_b.tolist()))
    return v_ned, w_b, sat_v or sat_w


def multirotor_command(psi: float, v_level: np.ndarray, yaw_rate: float, max_speed: float,
                       max_rate: float) -> tuple[np.ndarray, float, bool]:
    """Multirotor mode before the limits: saturate |v_level| and |psi_dot|; v_ned = Rz(psi) v_level.
    -> (v_ned (3,), yaw rate, saturated)."""
    v_l, sat_v = saturate_norm(v_level, max_speed)
    yr = float(yaw_rate)
    sat_w = False
    if not math.isfinite(yr):
        yr, sat_w = 0.0, True
    elif abs(yr) > max_rate:
        yr, sat_w = math.copysign(max_rate, yr), True
    c, s = math.cos(float(psi)), math.sin(float(psi))
    x, y, z = v_l.tolist()
    return np.array([c * x - s * y, s * x + c * y, z]), yr, sat_v or sat_w


def rigid_body_setpoint(R_ned_body: np.ndarray, v_body: np.ndarray, w_body: np.ndarray, max_speed: float,
                        max_rate: float, p_ned=None, dir_ned=np.zeros((0, 3)), r=np.zeros(0),
                        min_separation_m: float = 0.0, box_min=None, box_max=None) -> Setpoint:
    """Rigid-body mode: saturate |v_body|, |w_body|; v_ned = R v_body; limits on v_ned."""
    v_ned, w_b, sat = rigid_body_command(R_ned_body, v_body, w_body, max_speed, max_rate)
    v_ned, flags = apply_limits(v_ned, p_ned, dir_ned, r, min_separation_m, box_min, box_max)
    return Setpoint(v_ned=v_ned, yaw_rate=None, w_body=w_b, flags=flags | (FLAG_SATURATED if sat else 0))


def multirotor_setpoint(psi: float, v_level: np.ndarray, yaw_rate: float, max_speed: float, max_rate: float,
                        p_ned=None, dir_ned=np.zeros((0, 3)), r=np.zeros(0), min_separation_m: float = 0.0,
                        box_min=None, box_max=None) -> Setpoint:
    """Multirotor mode: saturate |v_level| and |psi_dot|; v_ned = Rz(psi) v_level; limits on v_ned."""
    v_ned, yr, sat = multirotor_command(psi, v_level, yaw_rate, max_speed, max_rate)
    v_ned, flags = apply_limits(v_ned, p_ned, dir_ned, r, min_separation_m, box_min, box_max)
    return Setpoint(v_ned=v_ned, yaw_rate=yr, w_body=None, flags=flags | (FLAG_SATURATED if sat else 0))


def hold_setpoint(mode: str, flags: int = 0) -> Setpoint:
    """Zero velocity, zero body rates (rigid-body) or zero yaw rate (multirotor)."""
    if mode == "multirotor":
        return Setpoint(v_ned=np.zeros(3), yaw_rate=0.0, w_body=None, flags=flags | FLAG_HOLD)
    return Setpoint(v_ned=np.zeros(3), yaw_rate=None, w_body=np.zeros(3), flags=flags | FLAG_HOLD)


class PositionIntegrator:
    """The integrated position of a velocity command: p_sp += v_ned dt, |p_sp - p| <= leash_m.

    `reset(p)` anchors it at the vehicle's position (entering OFFBOARD, or a position that went
    missing); `step(v_ned, p, dt)` -> p_sp (3,). dt is capped at max_dt_s (a pause of this process
    must not throw the target ahead). The leash bounds what the position loop adds on top of the
    feed-forward to MPC_XY_P * leash_m (0.95 * 0.5 m = 0.48 m/s at PX4's defaults).
    """

    def __init__(self, leash_m: float = 0.5, max_dt_s: float = 0.1) -> None:
        self.leash_m = float(leash_m)
        self.max_dt_s = float(max_dt_s)
        self.p_sp: np.ndarray | None = None

    def reset(self, p_ned) -> None:
        self.p_sp = np.array(p_ned, dtype=float)

    def step(self, v_ned, p_ned, dt: float) -> np.ndarray:
        p = np.asarray(p_ned, dtype=float)
        if self.p_sp is None or not np.all(np.isfinite(self.p_sp)):
            self.reset(p)
        self.p_sp = self.p_sp + np.asarray(v_ned, dtype=float) * min(max(float(dt), 0.0), self.max_dt_s)
        d = self.p_sp - p
        nd = math.sqrt(float(d @ d))
        if nd > self.leash_m:
            self.p_sp = p + d * (self.leash_m / nd)
        return self.p_sp
