"""The MAVLink messages of a setpoint (`swarm_bridge.setpoints` values -> #84 / #82), as the link sends them.

- #84 SET_POSITION_TARGET_LOCAL_NED, frame 1 (LOCAL_NED): velocity only (type_mask 3527),
  velocity + earth-frame yaw rate (1479), or PX4's position + velocity feed-forward + yaw rate (1472).
- #82 SET_ATTITUDE_TARGET, type_mask 128 (ATTITUDE_IGNORE: body rates + thrust), q = identity
  (ignored but unit length, which ArduCopter requires), thrust = the profile's `hold_thrust`.
Ignored fields are sent as 0. See /work/shared/reference/mavlink.md.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

from .autopilot_profiles import PROFILES
from .mavlink_fast import payload_82, payload_84
from .setpoints import Setpoint

__all__ = ["MAV_FRAME_LOCAL_NED", "TYPE_MASK_VELOCITY", "TYPE_MASK_VELOCITY_YAW_RATE",
           "TYPE_MASK_POSITION_VELOCITY_YAW_RATE", "ATTITUDE_IGNORE", "HOLD_THRUST", "position_target_message",
           "position_velocity_target_message", "attitude_target_message", "setpoint_messages",
           "setpoint_payloads", "position_velocity_target_payload"]

MAV_FRAME_LOCAL_NED = 1
# SET_POSITION_TARGET_LOCAL_NED type_mask bits are IGNORE flags.
_X, _Y, _Z, _VX, _VY, _VZ, _AX, _AY, _AZ, _FORCE, _YAW, _YAW_RATE = (1 << k for k in range(12))
TYPE_MASK_VELOCITY = _X | _Y | _Z | _AX | _AY | _AZ | _YAW | _YAW_RATE  # 3527 = 0x0DC7 (FORCE bit clear)
TYPE_MASK_VELOCITY_YAW_RATE = _X | _Y | _Z | _AX | _AY | _AZ | _YAW  # 1479 = 0x05C7
TYPE_MASK_POSITION_VELOCITY_YAW_RATE = _AX | _AY | _AZ | _YAW  # 1472 = 0x05C0
assert TYPE_MASK_VELOCITY == 3527 and TYPE_MASK_VELOCITY_YAW_RATE == 1479 and TYPE_MASK_POSITION_VELOCITY_YAW_RATE == 1472
ATTITUDE_IGNORE = 128  # SET_ATTITUDE_TARGET: body rates + thrust, attitude ignored
# thrust that holds altitude with SET_ATTITUDE_TARGET, per flavour (an unknown autopilot: 0.5)
HOLD_THRUST = {**{p.name: p.hold_thrust for p in PROFILES}, "generic": 0.5}
_Q_IDENTITY = (1.0, 0.0, 0.0, 0.0)


def position_target_message(time_boot_ms: int, target_system: int, target_component: int, v_ned,
                            yaw_rate: float | None = None):
    """#84 SET_POSITION_TARGET_LOCAL_NED, frame 1: velocity only (type_mask 3527) or velocity +
    earth-frame yaw rate (type_mask 1479). Ignored fields are sent as 0."""
    vx, vy, vz = (float(x) for x in v_ned)
    mask = TYPE_MASK_VELOCITY if yaw_rate is None else TYPE_MASK_VELOCITY_YAW_RATE
    return mavlink.MAVLink_set_position_target_local_ned_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system, target_component, MAV_FRAME_LOCAL_NED, mask,
        0.0, 0.0, 0.0, vx, vy, vz, 0.0, 0.0, 0.0, 0.0, 0.0 if yaw_rate is None else float(yaw_rate))


def position_velocity_target_message(time_boot_ms: int, target_system: int, target_component: int, p_ned, v_ned,
                                     yaw_rate: float):
    """#84, frame 1, type_mask 1472: position (local NED of the vehicle) + velocity feed-forward + yaw rate."""
    x, y, z = (float(c) for c in p_ned)
    vx, vy, vz = (float(c) for c in v_ned)
    return mavlink.MAVLink_set_position_target_local_ned_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system, target_component, MAV_FRAME_LOCAL_NED,
        TYPE_MASK_POSITION_VELOCITY_YAW_RATE, x, y, z, vx, vy, vz, 0.0, 0.0, 0.0, 0.0, float(yaw_rate))


def attitude_target_message(time_boot_ms: int, target_system: int, target_component: int, w_body,
                            thrust: float = 0.5):
    """#82 SET_ATTITUDE_TARGET with ATTITUDE_IGNORE (128): body rates (FRD, rad/s) + thrust."""
    p, q, r = (float(x) for x in w_body)
    return mavlink.MAVLink_set_attitude_target_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system, target_component, ATTITUDE_IGNORE, list(_Q_IDENTITY),
        p, q, r, float(thrust))


def setpoint_messages(sp: Setpoint, time_boot_ms: int, target_system: int, target_component: int,
                      autopilot: str = "px4") -> list:
    """The messages one tick sends: [#84] (multirotor) or [#84, #82] (rigid-body)."""
    msgs = [position_target_message(time_boot_ms, target_system, target_component, sp.v_ned, sp.yaw_rate)]
    if sp.w_body is not None:
        msgs.append(attitude_target_message(time_boot_ms, target_system, target_component, sp.w_body,
                                            HOLD_THRUST.get(autopilot, 0.5)))
    return msgs


def setpoint_payloads(sp: Setpoint, time_boot_ms: int, target_system: int, target_component: int,
                      autopilot: str = "px4") -> list:
    """`setpoint_messages` as (msg id, payload bytes) pairs, packed without message objects
    (`MavPort.send_payloads` frames them): the same fields, the same bytes on the wire."""
    tb = int(time_boot_ms) & 0xFFFFFFFF
    vx, vy, vz = sp.v_ned.tolist() if hasattr(sp.v_ned, "tolist") else (float(x) for x in sp.v_ned)
    if sp.yaw_rate is None:
        out = [(84, payload_84(tb, target_system, target_component, MAV_FRAME_LOCAL_NED, TYPE_MASK_VELOCITY,
                               0.0, 0.0, 0.0, vx, vy, vz, 0.0))]
    else:
        out = [(84, payload_84(tb, target_system, target_component, MAV_FRAME_LOCAL_NED, TYPE_MASK_VELOCITY_YAW_RATE,
                               0.0, 0.0, 0.0, vx, vy, vz, float(sp.yaw_rate)))]
    if sp.w_body is not None:
        p, q, r = sp.w_body.tolist() if hasattr(sp.w_body, "tolist") else (float(x) for x in sp.w_body)
        out.append((82, payload_82(tb, target_system, target_component, ATTITUDE_IGNORE, _Q_IDENTITY, p, q, r,
                                   float(HOLD_THRUST.get(autopilot, 0.5)))))
    return out


def position_velocity_target_payload(time_boot_ms: int, target_system: int, target_component: int, p_ned, v_ned,
                                     yaw_rate: float) -> tuple:
    """`position_velocity_target_message` as a (msg id, payload bytes) pair."""
    x, y, z = (float(c) for c in p_ned)
    vx, vy, vz = (float(c) for c in v_ned)
    return 84, payload_84(int(time_boot_ms) & 0xFFFFFFFF, target_system, target_component, MAV_FRAME_LOCAL_NED,
                          TYPE_MASK_POSITION_VELOCITY_YAW_RATE, x, y, z, vx, vy, vz, float(yaw_rate))
