"""Autopilot behaviour of one simulated vehicle at the MAVLink level (PX4 or ArduCopter flavour).

A `Vehicle` owns its MAVLink codec, parameters, mode, counters and an outbox of encoded frames;
it writes commands into the shared vectorized `World` (row `i`). The per-tick checks over all
vehicles (setpoint timeouts, takeoff/land progress) are vectorized in `sitl.fleet.Fleet.tick_checks`;
telemetry streams are built in `sitl.telemetry`, command parameter ranges are in `sitl.commands`.

Rules implemented (see /work/shared/reference/mavlink.md):
- PX4: HEARTBEAT autopilot MAV_AUTOPILOT_PX4, custom_mode = main << 16 | sub << 24. OFFBOARD is
  refused (DENIED) unless a valid setpoint arrived within COM_OF_LOSS_T; in OFFBOARD, no setpoint
  for COM_OF_LOSS_T -> failsafe (COM_OBL_RC_ACT: 0 POSCTL hold, 4 AUTO.LAND for the multirotor,
  anything else AUTO.LOITER hold) and a STATUSTEXT. Setpoints are stored in any mode, followed only in OFFBOARD. Frames 1, 8
  (+ 12 for the rigid-body airframe); frame 8 velocity is rotated by the current yaw only, at
  receipt.
- ArduCopter: MAV_AUTOPILOT_ARDUPILOTMEGA, custom_mode = mode number, GUIDED = 4. Setpoints are
  used only in GUIDED; frames 1, 7 (velocity as 1), 8, 9 (velocity rotated by yaw). After
  GUID_TIMEOUT without velocity setpoints the velocity decays to a stop; body rates stop. A
  velocity setpoint that ignores yaw and yaw rate turns the vehicle to face its direction of
  travel (WP_YAW_BEHAVIOR != 0, default 2), as seen in ArduCopter SITL; send yaw rate (1479) or
  set WP_YAW_BEHAVIOR = 0 to own the heading.
- Bad setpoints (NaN/inf used field, unknown frame, type_mask the airframe cannot follow) are
  ignored, counted per reason, reported once per reason in a STATUSTEXT; the last valid command
  stays.
- Commands: 400, 176, 511, 512, 520, 22 / 21 (multirotor) answered with a COMMAND_ACK addressed
  to the sender's system/component; everything else UNSUPPORTED. Every parameter a command uses
  has a range (`_COMMANDS`, checked before the handler runs: enums and ids rounded as the
  autopilots cast them, NaN only where it means "default", never inf); out of range -> DENIED.
  HEARTBEAT cannot be stopped or slowed below 1 Hz (DENIED): it is the link's liveness.
- Every other handled field is bounded by construction (setpoint vectors are finite-checked and
  then limited by the World's max_speed / max_rate; PARAM_SET by each parameter's range). A
  handler that still raised would be a bug: the message is dropped and counted
  (`Vehicle.handler_errors`), the vehicle keeps serving.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import TYPE_CHECKING

from controllers import geodesy
from swarm_bridge.autopilot_profiles import NAMES as AUTOPILOTS
from swarm_bridge.autopilot_profiles import px4_custom_mode

from .commands import (ACCEPTED, ALT_M, DENIED, INTERVAL_US, MSG_ID, U8, UNSUPPORTED, Arg, check_params,
                       spec)
from .mav import Codec, derive_key, mavlink
from .params import _param_id, _params  # noqa: F401  (_params: tests/test_sitl_fuzz.py)
from .world import W_BODY, W_YAW_RATE

if TYPE_CHECKING:
    from .fleet import Fleet

__all__ = ["Vehicle", "AUTOPILOTS", "px4_custom_mode", "GeoOrigin"]

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (IGNORE flags)
_POS_IGN, _VEL_IGN, _ACC_IGN, _FORCE, _YAW_IGN, _YAW_RATE_IGN = 0x7, 0x38, 0x1C0, 0x200, 0x400, 0x800
# SET_ATTITUDE_TARGET type_mask bits
_RATES_IGN, _THROTTLE_IGN, _ATT_IGN = 0x7, 0x40, 0x80

_CMD_ARM, _CMD_SET_MODE, _CMD_MSG_INTERVAL, _CMD_REQ_MSG, _CMD_REQ_CAPS = 400, 176, 511, 512, 520
_CMD_TAKEOFF, _CMD_LAND = 22, 21
_FORCE_MAGIC = 21196
R_EARTH = geodesy.WGS84_A  # m, WGS-84 equatorial radius
CLIMB_SPEED, LAND_SPEED = 1.5, 0.7  # m/s (PX4 MPC_TKO_SPEED, MPC_LAND_SPEED defaults)



@dataclass(frozen=True)
class GeoOrigin(geodesy.Geodetic):
    """Geodetic origin of the world's local NED (0, 0, 0): latitude, longitude [deg], altitude
    AMSL [m] (PX4 SITL's default home)."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_m: float = 488.0


LOCAL_FRAMES = ("shared", "home")


_BAD_TEXT = {
    "nan": "setpoint ignored: NaN/inf in a used field",
    "frame": "setpoint ignored: unsupported coordinate_frame",
    "type_mask": "setpoint ignored: unsupported type_mask",
    "quaternion": "setpoint ignored: quaternion not unit length",
}


class Vehicle:
    """One simulated autopilot: MAVLink handling for row `i` of the fleet's World."""

    def __init__(self, fleet: "Fleet", i: int, fleet_secret: bytes | None):
        self.fleet = fleet
        self.i = i
        self.sysid = i + 1
        # its own signing key: a frame signed for another vehicle does not verify here
        self.codec = Codec(self.sysid, 1, None if fleet_secret is None else derive_key(fleet_secret, self.sysid))
        self.outbox: list[bytes] = []
        self.clients: dict[tuple, float] = {}  # addr -> last heard (wall, monotonic s)
        self.profile = fleet.profile
        self.params = _params(fleet.profile, self.sysid, fleet.world.config.max_speed)
        self.param_names = list(self.params)
        self.mode = fleet.profile.initial_mode
        self.bad_setpoints: dict[str, int] = {}
        self.not_for_me = 0
        self.handler_errors = 0
        self.commands: dict[int, int] = {}
        self.statustexts: list[str] = []

    # -- output ------------------------------------------------------------------------------
    def send(self, msg) -> None:
        self.outbox.append(self.codec.encode(msg))

    def send_fast(self, fm, *wire_values) -> None:
        self.outbox.append(self.codec.encode_fast(fm, *wire_values))

    def statustext(self, severity: int, text: str) -> None:
        self.statustexts.append(text)
        self.send(mavlink.MAVLink_statustext_message(severity, text.encode()[:50], 0, 0))

    def ack(self, msg, command: int, result: int) -> None:
        self.send(mavlink.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    # -- mode --------------------------------------------------------------------------------
    @property
    def custom_mode(self) -> int:
        return self.profile.custom_mode(self.mode)

    def _following(self) -> bool:
        return self.mode == self.profile.offboard_mode

    def set_mode(self, mode: str) -> None:
        fl = self.fleet
        i = self.i
        w = fl.world
        fl.auto_kind[i] = 0
        fl.face_travel[i] = False
        self.mode = mode
        prof = self.profile
        if mode == prof.offboard_mode:
            w.follow[i] = bool(w.armed[i])
            if prof.setpoints_outside_offboard:
                # re-apply the stored setpoints; stale parts get zeroed by the tick checks
                w.decay[i] = False
        elif mode == prof.takeoff_mode:
            pass
        else:
            w.hold(i)
            w.follow[i] = False
            fl.has_v[i] = fl.has_w[i] = False
        if mode == prof.land_mode:
            self._start_land()

    def setpoint_fresh(self) -> bool:
        fl = self.fleet
        t = fl.world.t
        T = self.params[self.profile.setpoint_timeout_param].value
        return (t - fl.last_v_t[self.i] <= T) or (t - fl.last_w_t[self.i] <= T)

    # -- input -------------------------------------------------------------------------------
    def handle_datagram(self, data: bytes, addr, now_wall: float) -> None:
        msgs = self.codec.parse_datagram(data)
        if not msgs:
            # a datagram with nothing valid in it does not make its sender a client
            return
        if addr not in self.clients:
            self.fleet.has_client[self.i] = True
        self.clients[addr] = now_wall
        for m in msgs:
            h = _HANDLERS.get(m.get_msgId())
            if h is not None:
                try:
                    h(self, m)
                except Exception:  # a bug, not the sender's problem: drop, count, keep serving
                    self.handler_errors += 1

    def _for_me(self, msg) -> bool:
        ts = msg.target_system
        tc = getattr(msg, "target_component", 0)
        if ts in (0, self.sysid) and tc in (0, 1):
            return True
        self.not_for_me += 1
        return False

    def _reject(self, reason: str) -> None:
        n = self.bad_setpoints.get(reason, 0)
        self.bad_setpoints[reason] = n + 1
        if n == 0:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, _BAD_TEXT[reason])

    def on_position_target(self, m) -> None:
        if not self._for_me(m):
            return
        fl = self.fleet
        prof = self.profile
        if not prof.setpoints_outside_offboard and self.mode != prof.offboard_mode:
            return  # ArduCopter uses guided setpoints in GUIDED only
        frame = m.coordinate_frame
        if frame not in fl.frames:
            self._reject("frame")
            return
        mask = m.type_mask
        # velocity, or PX4's position + velocity feed-forward (1472): a kinematic vehicle follows the
        # feed-forward, so the position (the integral of the same velocities) is not needed here
        pos = (mask & _POS_IGN) == 0 and prof.position_feedforward and fl.world.multirotor
        vel_only = ((mask & _POS_IGN) == _POS_IGN or pos) and (mask & _VEL_IGN) == 0 and (mask & _ACC_IGN) == _ACC_IGN \
            and (mask & _FORCE) == 0 and (mask & _YAW_IGN) and mask < 0x1000
        if not vel_only:
            self._reject("type_mask")
            return
        use_yaw_rate = not (mask & _YAW_RATE_IGN)
        if prof.yaw_behavior_param is not None:
            # ArduCopter: yaw and yaw rate ignored -> turn to face the direction of travel
            fl.face_travel[self.i] = not use_yaw_rate and self.params[prof.yaw_behavior_param].value != 0
        v = (m.vx, m.vy, m.vz)
        if not all(math.isfinite(x) for x in v) or (use_yaw_rate and not math.isfinite(m.yaw_rate)):
            self._reject("nan")
            return
        w = fl.world
        i = self.i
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
            fl.last_w_t[i] = w.t
            fl.has_w[i] = True
        elif w.multirotor:
            w.cmd_yaw_rate[i] = 0.0  # yaw and yaw rate ignored: hold the heading
            w.cmd_w_mode[i] = W_YAW_RATE
        fl.last_v_t[i] = w.t
        fl.has_v[i] = True
        fl.setpoints_accepted += 1

    def on_attitude_target(self, m) -> None:
        if not self._for_me(m):
            return
        fl = self.fleet
        prof = self.profile
        if not prof.setpoints_outside_offboard and self.mode != prof.offboard_mode:
            return
        mask = m.type_mask
        w = fl.world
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
        fl.last_w_t[i] = w.t
        fl.has_w[i] = True
        fl.setpoints_accepted += 1

    def on_command_long(self, m) -> None:
        if not self._for_me(m):
            return
        p = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        self._command(m, m.command, p)

    def on_command_int(self, m) -> None:
        if not self._for_me(m):
            return
        p = (m.param1, m.param2, m.param3, m.param4, m.x, m.y, m.z)
        self._command(m, m.command, p)

    def _command(self, m, cmd: int, p) -> None:
        self.commands[cmd] = self.commands.get(cmd, 0) + 1
        entry = _COMMANDS.get(cmd)
        if entry is None or (cmd in (_CMD_TAKEOFF, _CMD_LAND) and not self.fleet.world.multirotor):
            self.ack(m, cmd, UNSUPPORTED)
            return
        fn, spec = entry
        args = check_params(spec, p)
        if args is None:  # a parameter out of its range: MAV_RESULT_DENIED ("invalid parameters")
            self.ack(m, cmd, DENIED)
            return
        result, after = fn(self, args)
        self.ack(m, cmd, result)
        if after is not None:
            after()

    # commands: take the checked params (see _COMMANDS), return (result, optional callable run
    # after the ACK)
    def _cmd_arm(self, p):
        fl, w, i = self.fleet, self.fleet.world, self.i
        arm = p[0] == 1
        force = abs(p[1] - _FORCE_MAGIC) < 0.5
        if arm:
            if w.armed[i]:
                return ACCEPTED, None
            if self.profile.offboard_needs_setpoints and self._following() and not self.setpoint_fresh():
                return DENIED, None
            if fl.refuse_arm[i]:
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "PreArm: fault injected (--refuse-arm)")
                return self.profile.refusal, None
            w.armed[i] = True
            w.follow[i] = self._following()
            return ACCEPTED, None
        if not w.armed[i]:
            return ACCEPTED, None
        if w.multirotor and fl.in_air(i) and not force:
            return self.profile.refusal, None
        w.armed[i] = False
        w.follow[i] = False
        fl.auto_kind[i] = 0
        return ACCEPTED, None

    def _cmd_set_mode(self, p):
        fl, prof = self.fleet, self.profile
        if not p[0] & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return DENIED, None
        name = prof.mode_by_number(p[1], 0 if math.isnan(p[2]) else p[2])
        if name is None:
            return DENIED, None
        if name == prof.offboard_mode:
            if prof.offboard_needs_setpoints and not self.setpoint_fresh():
                return DENIED, None
        elif name in (prof.takeoff_mode, prof.land_mode):
            if not fl.world.multirotor:
                return prof.refusal, None
            if name == prof.takeoff_mode:
                return self._cmd_takeoff((math.nan,) * 7)
        elif name not in prof.hold_modes:
            return prof.refusal, None
        if name != self.mode:
            self.set_mode(name)
        return ACCEPTED, None

    def _cmd_message_interval(self, p):
        fl = self.fleet
        s = fl.stream_index.get(p[0])
        if s is None:
            return UNSUPPORTED, None
        if p[0] == 0 and not 0 <= p[1] <= 1e6:
            # HEARTBEAT is the link's liveness (peers declare a vehicle lost after ~5 missed):
            # one command must not silence it or slow it below 1 Hz
            return DENIED, None
        fl.set_interval(s, self.i, p[1])
        return ACCEPTED, None

    def _cmd_request_message(self, p):
        builder = self.fleet.one_shot(p[0])
        if builder is None:
            return UNSUPPORTED, None
        return ACCEPTED, lambda: builder(self)

    def _cmd_request_caps(self, p):
        return ACCEPTED, lambda: self.fleet.one_shot(148)(self)

    def _cmd_takeoff(self, p):
        fl, w, i, prof = self.fleet, self.fleet.world, self.i, self.profile
        if not w.armed[i]:
            return prof.refusal, None
        if prof.takeoff_in_offboard_only and self.mode != prof.offboard_mode:
            return prof.refusal, None
        alt = p[6]
        # param7: AMSL (PX4) or metres above home (ArduCopter); NaN -> the profile's default
        # takeoff altitude parameter above home, or none (refused)
        if math.isfinite(alt):
            rel = alt - fl.home_alt_m[i] if prof.takeoff_alt_amsl else alt
        else:
            rel = self.params[prof.takeoff_alt_param].value if prof.takeoff_alt_param else 0.0
        if not rel > 0:
            return prof.refusal, None
        if prof.takeoff_mode is not None:
            self.mode = prof.takeoff_mode
        w.hold(i)
        w.follow[i] = True
        fl.has_v[i] = fl.has_w[i] = False
        fl.auto_kind[i] = 1
        fl.auto_z[i] = fl.home_ned[i, 2] - rel
        return ACCEPTED, None

    def _cmd_land(self, p):
        if not self.fleet.world.armed[self.i]:
            return self.profile.refusal, None
        self.set_mode(self.profile.land_mode)
        return ACCEPTED, None

    def _start_land(self) -> None:
        fl, w, i = self.fleet, self.fleet.world, self.i
        w.hold(i)
        w.follow[i] = bool(w.armed[i])
        fl.auto_kind[i] = 2
        fl.auto_z[i] = 0.0

    # -- small messages ------------------------------------------------------------------------
    def on_ping(self, m) -> None:
        if m.target_system == 0 and m.target_component == 0:
            self.send(mavlink.MAVLink_ping_message(m.time_usec, m.seq, m.get_srcSystem(), m.get_srcComponent()))

    def on_timesync(self, m) -> None:
        if m.tc1 == 0:
            t_ns = self.fleet.world.tick * self.fleet.dt_ns
            self.send(mavlink.MAVLink_timesync_message(t_ns, m.ts1))

    def on_param_request_list(self, m) -> None:
        if not self._for_me(m):
            return
        for k in range(len(self.param_names)):
            self._send_param(k)

    def on_param_request_read(self, m) -> None:
        if not self._for_me(m):
            return
        if m.param_index >= 0:
            if m.param_index < len(self.param_names):
                self._send_param(m.param_index)
            return
        name = _param_id(m.param_id)
        if name in self.params:
            self._send_param(self.param_names.index(name))

    def on_param_set(self, m) -> None:
        if not self._for_me(m):
            return
        name = _param_id(m.param_id)
        par = self.params.get(name)
        if par is None:
            return
        fl = self.fleet
        if par.ptype == 6 and self.profile.param_bytewise:
            val = float(struct.unpack("<i", struct.pack("<f", m.param_value))[0])  # bytewise INT32
        else:
            val = float(m.param_value)
        if math.isfinite(val) and par.lo <= val <= par.hi:
            par.value = int(round(val)) if par.ptype == 6 else val
            fl.param_changed(self, name)
        else:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"param {name}: value out of range")
        self._send_param(self.param_names.index(name))

    def _send_param(self, k: int) -> None:
        name = self.param_names[k]
        par = self.params[name]
        if par.ptype == 6 and self.profile.param_bytewise:
            v = struct.unpack("<f", struct.pack("<i", int(par.value)))[0]
        else:
            v = float(par.value)
        self.send(mavlink.MAVLink_param_value_message(name.encode(), v, par.ptype, len(self.param_names), k))


_HANDLERS = {
    84: Vehicle.on_position_target,
    82: Vehicle.on_attitude_target,
    76: Vehicle.on_command_long,
    75: Vehicle.on_command_int,
    4: Vehicle.on_ping,
    111: Vehicle.on_timesync,
    21: Vehicle.on_param_request_list,
    20: Vehicle.on_param_request_read,
    23: Vehicle.on_param_set,
}


# command -> (handler, parameter ranges)
_COMMANDS = {
    _CMD_ARM: (Vehicle._cmd_arm, spec(p1=Arg(0, 1, integer=True))),
    _CMD_SET_MODE: (Vehicle._cmd_set_mode, spec(p1=U8, p2=U8, p3=Arg(0, 255, integer=True, nan=True))),
    _CMD_MSG_INTERVAL: (Vehicle._cmd_message_interval, spec(p1=MSG_ID, p2=INTERVAL_US)),
    _CMD_REQ_MSG: (Vehicle._cmd_request_message, spec(p1=MSG_ID)),
    _CMD_REQ_CAPS: (Vehicle._cmd_request_caps, spec()),
    _CMD_TAKEOFF: (Vehicle._cmd_takeoff, spec(p7=ALT_M)),
    _CMD_LAND: (Vehicle._cmd_land, spec()),
}
