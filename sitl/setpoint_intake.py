"""Setpoint intake of one simulated vehicle: SET_POSITION_TARGET_LOCAL_NED (#84, velocity) and
SET_ATTITUDE_TARGET (#82, body rates) checked against its autopilot profile and written into its
row of the shared `World`.

- Setpoints are followed only in the offboard mode; PX4 (`setpoints_outside_offboard`) stores them
  in any mode, ArduCopter drops them outside GUIDED.
- #84: the profile's frames (BODY_NED / BODY_OFFSET_NED velocity rotated by the current yaw only,
  at receipt; frame 12: body velocity of the rigid-body airframe); velocity only, or PX4's
  position + velocity feed-forward (type_mask 1472) of which the kinematic vehicle follows the
  velocity. Yaw rate used when not ignored; ArduCopter with yaw and yaw rate ignored faces its
  direction of travel (WP_YAW_BEHAVIOR != 0).
- #82 (rigid-body airframe only): body rates, attitude ignored; ArduCopter also needs thrust and a
  unit quaternion (`attitude_strict`).
- A bad setpoint (NaN/inf in a used field, unknown frame, a type_mask the airframe cannot follow)
  is ignored, counted per reason in `Vehicle.bad_setpoints` and reported once per reason in a
  STATUSTEXT; the last valid command stays.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from .mav import mavlink
from .world import W_BODY, W_YAW_RATE

if TYPE_CHECKING:
    from .autopilot import Vehicle

__all__ = ["SetpointIntake"]

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (IGNORE flags)
_POS_IGN, _VEL_IGN, _ACC_IGN, _FORCE, _YAW_IGN, _YAW_RATE_IGN = 0x7, 0x38, 0x1C0, 0x200, 0x400, 0x800
# SET_ATTITUDE_TARGET type_mask bits
_RATES_IGN, _THROTTLE_IGN, _ATT_IGN = 0x7, 0x40, 0x80

_BAD_TEXT = {
    "nan": "setpoint ignored: NaN/inf in a used field",
    "frame": "setpoint ignored: unsupported coordinate_frame",
    "type_mask": "setpoint ignored: unsupported type_mask",
    "quaternion": "setpoint ignored: quaternion not unit length",
}


class SetpointIntake:
    """#84 / #82 handling of one vehicle (module docstring)."""

    def __init__(self, vehicle: "Vehicle"):
        self.vehicle = vehicle
        self.fleet = vehicle.fleet
        self.world = vehicle.fleet.world
        self.i = vehicle.i
        self.profile = vehicle.profile
        self.modes = vehicle.modes
        self.params = vehicle.params

    def _reject(self, reason: str) -> None:
        bad = self.vehicle.bad_setpoints
        n = bad.get(reason, 0)
        bad[reason] = n + 1
        if n == 0:
            self.vehicle.statustext(mavlink.MAV_SEVERITY_WARNING, _BAD_TEXT[reason])

    def _accepted(self, velocity: bool, rates: bool) -> None:
        """Stamp the setpoint's parts with the sim time (the fleet's timeout checks age them)."""
        fl, i, t = self.fleet, self.i, self.world.t
        if rates:
            fl.last_w_t[i] = t
            fl.has_w[i] = True
        if velocity:
            fl.last_v_t[i] = t
            fl.has_v[i] = True
        fl.setpoints_accepted += 1

    def on_position_target(self, m) -> None:
        fl = self.fleet
        prof = self.profile
        if not prof.setpoints_outside_offboard and self.modes.mode != prof.offboard_mode:
            return  # ArduCopter uses guided setpoints in GUIDED only
        frame = m.coordinate_frame
        if frame not in fl.frames:
            self._reject("frame")
            return
        mask = m.type_mask
        w = self.world
        # velocity, or PX4's position + velocity feed-forward (1472): a kinematic vehicle follows the
        # feed-forward, so the position (the integral of the same velocities) is not needed here
        pos = (mask & _POS_IGN) == 0 and prof.position_feedforward and w.multirotor
        vel_only = ((mask & _POS_IGN) == _POS_IGN or pos) and (mask & _VEL_IGN) == 0 and (mask & _ACC_IGN) == _ACC_IGN \
            and (mask & _FORCE) == 0 and (mask & _YAW_IGN) and mask < 0x1000
        if not vel_only:
            self._reject("type_mask")
            return
        use_yaw_rate = not (mask & _YAW_RATE_IGN)
        i = self.i
        if prof.yaw_behavior_param is not None:
            # ArduCopter: yaw and yaw rate ignored -> turn to face the direction of travel
            fl.face_travel[i] = not use_yaw_rate and self.params[prof.yaw_behavior_param].value != 0
        v = (m.vx, m.vy, m.vz)
        if not all(math.isfinite(x) for x in v) or (use_yaw_rate and not math.isfinite(m.yaw_rate)):
            self._reject("nan")
            return
        if frame in (8, 9):
            # BODY_NED / BODY_OFFSET_NED: rotated by the current heading only (PX4 and ArduCopter)
            c, s = math.cos(w.yaw[i]), math.sin(w.yaw[i])
            v = (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])
        w.cmd_v[i] = v
        w.cmd_v_body[i] = frame == 12
        w.decay[i] = False
        if use_yaw_rate:
            w.cmd_yaw_rate[i] = m.yaw_rate
            w.cmd_w_mode[i] = W_YAW_RATE
        elif w.multirotor:
            w.cmd_yaw_rate[i] = 0.0  # yaw and yaw rate ignored: hold the heading
            w.cmd_w_mode[i] = W_YAW_RATE
        self._accepted(velocity=True, rates=use_yaw_rate)

    def on_attitude_target(self, m) -> None:
        prof = self.profile
        if not prof.setpoints_outside_offboard and self.modes.mode != prof.offboard_mode:
            return
        mask = m.type_mask
        w = self.world
        if w.multirotor or not (mask & _ATT_IGN) or (mask & _RATES_IGN):
            self._reject("type_mask")
            return
        if prof.attitude_strict and (mask & _THROTTLE_IGN):
            self._reject("type_mask")  # ArduCopter: thrust must not be ignored
            return
        rates = (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate)
        if not all(math.isfinite(x) for x in rates):
            self._reject("nan")
            return
        if prof.attitude_strict:
            q = m.q
            nq = math.sqrt(sum(x * x for x in q)) if all(math.isfinite(x) for x in q) else float("nan")
            if not abs(nq - 1.0) < 1e-3:
                self._reject("quaternion")
                return
        i = self.i
        w.cmd_w[i] = rates
        w.cmd_w_mode[i] = W_BODY
        w.decay[i] = False
        self._accepted(velocity=False, rates=True)
