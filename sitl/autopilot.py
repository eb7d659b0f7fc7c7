"""Autopilot behaviour of one simulated vehicle at the MAVLink level (PX4 or ArduCopter flavour).

A `Vehicle` owns its MAVLink codec, parameters, mode, counters and an outbox of encoded frames;
it writes commands into the shared vectorized `World` (row `i`). The per-tick checks over all
vehicles (setpoint timeouts, takeoff/land progress) are vectorized in `Fleet.tick_checks`.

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

import numpy as np

from controllers import geodesy, so3
from controllers.scenario import POSITION_LIMIT_M

from .mav import FAST, Codec, derive_key, mavlink
from .world import W_BODY, W_YAW_RATE, World

__all__ = ["Vehicle", "Fleet", "AUTOPILOTS", "px4_custom_mode", "PX4_MODES", "APM_MODES", "GeoOrigin"]

AUTOPILOTS = ("px4", "ardupilot")

# PX4 (main, sub) modes
PX4_MODES = {
    "MANUAL": (1, 0), "ALTCTL": (2, 0), "POSCTL": (3, 0), "AUTO.READY": (4, 1), "AUTO.TAKEOFF": (4, 2),
    "AUTO.LOITER": (4, 3), "AUTO.MISSION": (4, 4), "AUTO.RTL": (4, 5), "AUTO.LAND": (4, 6),
    "ACRO": (5, 0), "OFFBOARD": (6, 0), "STABILIZED": (7, 0),
}
_PX4_BY_NUM = {v: k for k, v in PX4_MODES.items()}
# ArduCopter mode numbers
APM_MODES = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6,
             "CIRCLE": 7, "LAND": 9, "POSHOLD": 16, "BRAKE": 17, "GUIDED_NOGPS": 20}
_APM_BY_NUM = {v: k for k, v in APM_MODES.items()}

# modes that simply hold position here (no RC, no mission in a kinematic SITL)
_PX4_HOLD = {"POSCTL", "ALTCTL", "AUTO.LOITER"}
_APM_HOLD = {"STABILIZE", "ALT_HOLD", "LOITER", "POSHOLD", "BRAKE"}

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (IGNORE flags)
_POS_IGN, _VEL_IGN, _ACC_IGN, _FORCE, _YAW_IGN, _YAW_RATE_IGN = 0x7, 0x38, 0x1C0, 0x200, 0x400, 0x800
# SET_ATTITUDE_TARGET type_mask bits
_RATES_IGN, _THROTTLE_IGN, _ATT_IGN = 0x7, 0x40, 0x80

_CMD_ARM, _CMD_SET_MODE, _CMD_MSG_INTERVAL, _CMD_REQ_MSG, _CMD_REQ_CAPS = 400, 176, 511, 512, 520
_CMD_TAKEOFF, _CMD_LAND = 22, 21
_FORCE_MAGIC = 21196
R_EARTH = geodesy.WGS84_A  # m, WGS-84 equatorial radius
CLIMB_SPEED, LAND_SPEED = 1.5, 0.7  # m/s (PX4 MPC_TKO_SPEED, MPC_LAND_SPEED defaults)

ACCEPTED, TEMP_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
_I32 = 2**31 - 1


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4 HEARTBEAT.custom_mode: main mode in bits 16-23, sub mode in bits 24-31."""
    return (int(main) << 16) | (int(sub) << 24)


@dataclass(frozen=True)
class GeoOrigin(geodesy.Geodetic):
    """Geodetic origin of the world's local NED (0, 0, 0): latitude, longitude [deg], altitude
    AMSL [m] (PX4 SITL's default home)."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_m: float = 488.0


LOCAL_FRAMES = ("shared", "home")


@dataclass
class Param:
    value: float
    ptype: int  # MAV_PARAM_TYPE: 6 INT32, 9 REAL32
    lo: float
    hi: float


def _params(autopilot: str, sysid: int, max_speed: float) -> dict[str, Param]:
    if autopilot == "px4":
        return {
            "COM_OF_LOSS_T": Param(1.0, 9, 0.0, 60.0),
            "COM_OBL_RC_ACT": Param(0, 6, 0, 7),
            "MIS_TAKEOFF_ALT": Param(2.5, 9, 0.0, 1000.0),
            "MPC_XY_VEL_MAX": Param(max_speed, 9, max_speed, max_speed),  # read-only: --max-speed
            "MAV_SYS_ID": Param(sysid, 6, sysid, sysid),
        }
    return {
        "GUID_TIMEOUT": Param(3.0, 9, 0.1, 5.0),
        "WP_YAW_BEHAVIOR": Param(2, 2, 0, 3),  # != 0: face the direction of travel when yaw is ignored
        "WPNAV_SPEED": Param(max_speed * 100.0, 9, max_speed * 100.0, max_speed * 100.0),  # read-only, cm/s
        "SYSID_THISMAV": Param(sysid, 9, sysid, sysid),
    }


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
        self.params = _params(fleet.autopilot, self.sysid, fleet.world.config.max_speed)
        self.param_names = list(self.params)
        self.mode = "AUTO.LOITER" if fleet.px4 else "STABILIZE"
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
        if self.fleet.px4:
            return px4_custom_mode(*PX4_MODES[self.mode])
        return APM_MODES[self.mode]

    def _following(self) -> bool:
        return self.mode == ("OFFBOARD" if self.fleet.px4 else "GUIDED")

    def set_mode(self, mode: str) -> None:
        fl = self.fleet
        i = self.i
        w = fl.world
        fl.auto_kind[i] = 0
        fl.face_travel[i] = False
        self.mode = mode
        if mode in ("OFFBOARD", "GUIDED"):
            w.follow[i] = bool(w.armed[i])
            if fl.px4:
                # re-apply the stored setpoints; stale parts get zeroed by the tick checks
                w.decay[i] = False
        elif mode in ("AUTO.TAKEOFF",):
            pass
        else:
            w.hold(i)
            w.follow[i] = False
            fl.has_v[i] = fl.has_w[i] = False
        if mode == "AUTO.LAND" or mode == "LAND":
            self._start_land()

    def setpoint_fresh(self) -> bool:
        fl = self.fleet
        t = fl.world.t
        T = self.params["COM_OF_LOSS_T"].value if fl.px4 else self.params["GUID_TIMEOUT"].value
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
        if not fl.px4 and self.mode != "GUIDED":
            return  # ArduCopter uses guided setpoints in GUIDED only
        frame = m.coordinate_frame
        if frame not in fl.frames:
            self._reject("frame")
            return
        mask = m.type_mask
        # velocity, or PX4's position + velocity feed-forward (1472): a kinematic vehicle follows the
        # feed-forward, so the position (the integral of the same velocities) is not needed here
        pos = (mask & _POS_IGN) == 0 and fl.px4 and fl.world.multirotor
        vel_only = ((mask & _POS_IGN) == _POS_IGN or pos) and (mask & _VEL_IGN) == 0 and (mask & _ACC_IGN) == _ACC_IGN \
            and (mask & _FORCE) == 0 and (mask & _YAW_IGN) and mask < 0x1000
        if not vel_only:
            self._reject("type_mask")
            return
        use_yaw_rate = not (mask & _YAW_RATE_IGN)
        if not fl.px4:
            # ArduCopter: yaw and yaw rate ignored -> turn to face the direction of travel
            fl.face_travel[self.i] = not use_yaw_rate and self.params["WP_YAW_BEHAVIOR"].value != 0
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
        if not fl.px4 and self.mode != "GUIDED":
            return
        mask = m.type_mask
        w = fl.world
        if w.multirotor or not (mask & _ATT_IGN) or (mask & _RATES_IGN):
            self._reject("type_mask")
            return
        if not fl.px4 and (mask & _THROTTLE_IGN):
            self._reject("type_mask")  # ArduCopter: thrust must not be ignored
            return
        rates = (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate)
        if not all(math.isfinite(x) for x in rates):
            self._reject("nan")
            return
        if not fl.px4:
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
        args = _check_params(spec, p)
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
            if fl.px4 and self.mode == "OFFBOARD" and not self.setpoint_fresh():
                return DENIED, None
            w.armed[i] = True
            w.follow[i] = self._following()
            return ACCEPTED, None
        if not w.armed[i]:
            return ACCEPTED, None
        if w.multirotor and fl.in_air(i) and not force:
            return (DENIED if fl.px4 else FAILED), None
        w.armed[i] = False
        w.follow[i] = False
        fl.auto_kind[i] = 0
        return ACCEPTED, None

    def _cmd_set_mode(self, p):
        fl = self.fleet
        if not p[0] & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return DENIED, None
        if fl.px4:
            key = (p[1], 0 if math.isnan(p[2]) else p[2])
            name = _PX4_BY_NUM.get(key) or (_PX4_BY_NUM.get((key[0], 0)) if key[0] != 4 else None)
            if name is None:
                return DENIED, None
            if name == "OFFBOARD":
                if not self.setpoint_fresh():
                    return DENIED, None
            elif name in ("AUTO.TAKEOFF", "AUTO.LAND"):
                if not fl.world.multirotor:
                    return DENIED, None
                if name == "AUTO.TAKEOFF":
                    return self._cmd_takeoff((math.nan,) * 7)
            elif name not in _PX4_HOLD:
                return DENIED, None
        else:
            name = _APM_BY_NUM.get(p[1])
            if name is None:
                return DENIED, None
            if name == "LAND" and not fl.world.multirotor:
                return FAILED, None
            if name not in _APM_HOLD and name not in ("GUIDED", "LAND"):
                return FAILED, None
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
        fl, w, i = self.fleet, self.fleet.world, self.i
        if not w.armed[i]:
            return (DENIED if fl.px4 else FAILED), None
        if not fl.px4 and self.mode != "GUIDED":
            return FAILED, None
        alt = p[6]
        if fl.px4:
            # PX4: param7 is AMSL; NaN -> MIS_TAKEOFF_ALT above home
            rel = (alt - fl.home_alt_m[i]) if math.isfinite(alt) else self.params["MIS_TAKEOFF_ALT"].value
        else:
            rel = alt if math.isfinite(alt) else 0.0  # ArduCopter: metres above home
        if not rel > 0:
            return (DENIED if fl.px4 else FAILED), None
        if fl.px4:
            self.mode = "AUTO.TAKEOFF"
        w.hold(i)
        w.follow[i] = True
        fl.has_v[i] = fl.has_w[i] = False
        fl.auto_kind[i] = 1
        fl.auto_z[i] = fl.home_ned[i, 2] - rel
        return ACCEPTED, None

    def _cmd_land(self, p):
        fl, w, i = self.fleet, self.fleet.world, self.i
        if not w.armed[i]:
            return (DENIED if fl.px4 else FAILED), None
        self.set_mode("AUTO.LAND" if fl.px4 else "LAND")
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
        if par.ptype == 6 and fl.px4:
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
        if par.ptype == 6 and self.fleet.px4:
            v = struct.unpack("<f", struct.pack("<i", int(par.value)))[0]
        else:
            v = float(par.value)
        self.send(mavlink.MAVLink_param_value_message(name.encode(), v, par.ptype, len(self.param_names), k))


def _param_id(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode(errors="replace")
    return raw.split("\x00", 1)[0]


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


@dataclass(frozen=True)
class Arg:
    """The range of one used COMMAND_LONG / COMMAND_INT parameter (a float on the wire).

    `integer`: an enum or id, rounded to the nearest integer first (as PX4's `lroundf` and
    ArduPilot's casts take it), then checked against [lo, hi]. `nan`: NaN is allowed and passed
    through (MAVLink's "unset: use the default"). Infinite values are never in range.
    """

    lo: float
    hi: float
    integer: bool = False
    nan: bool = False


def _check_params(spec: tuple, p) -> tuple | None:
    """The 7 params with each used one (spec[k] an Arg) checked and, if integer, converted to
    int; unused ones (spec[k] None) pass unchanged. -> None if any used param is out of range."""
    out = list(p)
    for k, a in enumerate(spec):
        if a is None:
            continue
        x = p[k]
        if math.isnan(x):
            if not a.nan:
                return None
            continue
        if not math.isfinite(x):
            return None
        if a.integer:
            x = int(round(x))
        if not a.lo <= x <= a.hi:
            return None
        out[k] = x
    return tuple(out)


_U8 = Arg(0, 255, integer=True)
_MSG_ID = Arg(0, (1 << 24) - 1, integer=True)  # MAVLink 2 message ids are 24 bits
_INTERVAL_US = Arg(-1.0, 3.6e9)  # -1 off, 0 default, else up to an hour between messages
_ALT_M = Arg(-POSITION_LIMIT_M, POSITION_LIMIT_M, nan=True)  # NaN: the autopilot's default altitude


def _spec(**used: Arg) -> tuple:
    """A 7-parameter spec from p1=..., p7=... (unused parameters: None, ignored as autopilots do)."""
    return tuple(used.get(f"p{k}") for k in range(1, 8))


# command -> (handler, parameter ranges)
_COMMANDS = {
    _CMD_ARM: (Vehicle._cmd_arm, _spec(p1=Arg(0, 1, integer=True))),
    _CMD_SET_MODE: (Vehicle._cmd_set_mode, _spec(p1=_U8, p2=_U8, p3=Arg(0, 255, integer=True, nan=True))),
    _CMD_MSG_INTERVAL: (Vehicle._cmd_message_interval, _spec(p1=_MSG_ID, p2=_INTERVAL_US)),
    _CMD_REQ_MSG: (Vehicle._cmd_request_message, _spec(p1=_MSG_ID)),
    _CMD_REQ_CAPS: (Vehicle._cmd_request_caps, _spec()),
    _CMD_TAKEOFF: (Vehicle._cmd_takeoff, _spec(p7=_ALT_M)),
    _CMD_LAND: (Vehicle._cmd_land, _spec()),
}


@dataclass(frozen=True)
class Stream:
    msg_id: int
    name: str
    default_hz: float


# PX4-like default rates (Hz)
STREAMS = (
    Stream(0, "HEARTBEAT", 1.0),
    Stream(1, "SYS_STATUS", 1.0),
    Stream(2, "SYSTEM_TIME", 1.0),
    Stream(245, "EXTENDED_SYS_STATE", 1.0),
    Stream(242, "HOME_POSITION", 0.5),
    Stream(30, "ATTITUDE", 20.0),
    Stream(31, "ATTITUDE_QUATERNION", 10.0),
    Stream(32, "LOCAL_POSITION_NED", 10.0),
    Stream(33, "GLOBAL_POSITION_INT", 5.0),
)

_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
            | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY)


class Fleet:
    """All vehicles of one SITL process: their World, per-vehicle `Vehicle`s, vectorized timers
    (setpoint ages, takeoff/land progress) and telemetry scheduling in sim-time ticks.

    `secret_key`: the fleet's signing secret; vehicle i signs with derive_key(secret, i + 1)."""

    def __init__(self, world: World, autopilot: str = "px4", secret_key: bytes | None = None,
                 origin: geodesy.Geodetic = GeoOrigin(), unix_start: float = 0.0,
                 homes_ned: np.ndarray | None = None, local_frame: str = "shared"):
        if autopilot not in AUTOPILOTS:
            raise ValueError(f"autopilot must be one of {AUTOPILOTS}, got {autopilot!r}")
        if local_frame not in LOCAL_FRAMES:
            raise ValueError(f"local_frame must be one of {LOCAL_FRAMES}, got {local_frame!r}")
        self.world = world
        self.autopilot = autopilot
        self.px4 = autopilot == "px4"
        self.origin = origin
        # each vehicle's home (its EKF origin on a real autopilot): world NED (n, 3) and geodetic;
        # LOCAL_POSITION_NED is world NED ("shared") or relative to the own home ("home": as real
        # PX4 / ArduPilot, whose local frames cannot be subtracted across vehicles)
        self.home_ned = np.zeros((world.n, 3)) if homes_ned is None else np.array(homes_ned, dtype=float).reshape(world.n, 3)
        self.home_lat, self.home_lon, self.home_alt_m = geodesy.ned_to_geodetic(self.home_ned, origin)
        self.home_geo = [geodesy.Geodetic(float(a), float(b), float(c))
                         for a, b, c in zip(self.home_lat, self.home_lon, self.home_alt_m)]
        self.local_frame = local_frame
        self._geo_tick = -1
        self._geo = None
        self.unix_start_us = int(unix_start * 1e6)
        n = world.n
        self.dt_ns = int(round(world.dt * 1e9))
        if self.px4:
            self.frames = {1, 8} | ({12} if not world.multirotor else set())
        else:
            self.frames = {1, 7, 8, 9}
        self.last_v_t = np.full(n, -np.inf)
        self.last_w_t = np.full(n, -np.inf)
        self.has_v = np.zeros(n, dtype=bool)
        self.has_w = np.zeros(n, dtype=bool)
        self.timeout = np.full(n, 1.0 if self.px4 else 3.0)
        self.auto_kind = np.zeros(n, dtype=np.int8)  # 0 none, 1 takeoff, 2 land
        self.face_travel = np.zeros(n, dtype=bool)  # ArduCopter WP_YAW_BEHAVIOR on velocity setpoints
        self.has_client = np.zeros(n, dtype=bool)  # telemetry is encoded only for vehicles someone hears
        self.auto_z = np.zeros(n)
        self.setpoints_accepted = 0
        self.vehicles = [Vehicle(self, i, secret_key) for i in range(n)]
        # telemetry schedule: interval [ticks] (0 = off) and next due tick, per stream and vehicle
        self.streams = STREAMS
        self.stream_index = {s.msg_id: k for k, s in enumerate(STREAMS)}
        self.interval = np.zeros((len(STREAMS), n), dtype=np.int64)
        for k, s in enumerate(STREAMS):
            self.interval[k] = self._ticks(1e6 / s.default_hz)
        self.next_due = np.zeros((len(STREAMS), n), dtype=np.int64)
        self._builders = [getattr(self, "_tm_" + s.name.lower()) for s in STREAMS]

    # -- scheduling -------------------------------------------------------------------------------
    def _ticks(self, interval_us: float) -> int:
        return max(1, int(round(interval_us * 1e-6 / self.world.dt)))

    def set_interval(self, s: int, i: int, interval_us: float) -> None:
        """SET_MESSAGE_INTERVAL semantics: -1 off, 0 default, else microseconds."""
        if interval_us < 0:
            self.interval[s, i] = 0
        elif interval_us == 0:
            self.interval[s, i] = self._ticks(1e6 / self.streams[s].default_hz)
        else:
            self.interval[s, i] = self._ticks(interval_us)
        self.next_due[s, i] = self.world.tick

    def param_changed(self, v: Vehicle, name: str) -> None:
        if name in ("COM_OF_LOSS_T", "GUID_TIMEOUT"):
            self.timeout[v.i] = v.params[name].value

    def in_air(self, i: int) -> bool:
        return self.world.p_ned[i, 2] < -0.05

    # -- per tick ---------------------------------------------------------------------------------
    def tick_checks(self) -> None:
        """Before each physics step: setpoint timeouts and auto takeoff/land progress (vectorized)."""
        w = self.world
        t = w.t
        f = w.follow
        stale_v = f & self.has_v & (t - self.last_v_t > self.timeout)
        stale_w = f & self.has_w & (t - self.last_w_t > self.timeout)
        if stale_v.any() or stale_w.any():
            for i in np.nonzero(stale_v | stale_w)[0]:
                self._on_stale(int(i), bool(stale_v[i]), bool(stale_w[i]))
        if self.auto_kind.any():
            self._auto_progress()
        if not self.px4 and w.multirotor:
            # ArduCopter GUIDED on the ground (land complete) ignores velocity setpoints until a
            # MAV_CMD_NAV_TAKEOFF (ModeGuided: is_disarmed_or_landed -> ground handling)
            grounded = f & (w.p_ned[:, 2] >= 0.0) & (self.auto_kind == 0)
            if grounded.any():
                f[grounded] = False
        ft = self.face_travel & f & ~w.decay
        if ft.any():
            self._face_travel(np.nonzero(ft)[0])

    FACE_GAIN = 2.0  # 1/s: yaw rate = gain * heading error, clipped to max_rate
    FACE_MIN_SPEED = 0.5  # m/s: below this horizontal speed the heading is kept

    def _face_travel(self, idx: np.ndarray) -> None:
        """psi_dot = clip(k wrap(atan2(v_e, v_n) - psi), +-max_rate) for a fast enough NED velocity command."""
        w = self.world
        v = w.cmd_v[idx]
        err = np.mod(np.arctan2(v[:, 1], v[:, 0]) - w.yaw[idx] + np.pi, 2 * np.pi) - np.pi
        rate = np.clip(self.FACE_GAIN * err, -w.config.max_rate, w.config.max_rate)
        rate = np.where(np.hypot(v[:, 0], v[:, 1]) >= self.FACE_MIN_SPEED, rate, 0.0)
        w.cmd_yaw_rate[idx] = rate
        w.cmd_w_mode[idx] = W_YAW_RATE

    def _on_stale(self, i: int, sv: bool, sw: bool) -> None:
        w = self.world
        veh = self.vehicles[i]
        if not veh._following():
            # setpoints streamed outside OFFBOARD/GUIDED (e.g. during a takeoff) just age out
            self.has_v[i] = self.has_v[i] and not sv
            self.has_w[i] = self.has_w[i] and not sw
            return
        if sv:
            self.has_v[i] = False
        if sw:
            self.has_w[i] = False
            if w.multirotor or w.cmd_w_mode[i] == W_BODY:
                w.cmd_w[i] = 0.0
                w.cmd_yaw_rate[i] = 0.0
        if self.px4:
            if not self.has_v[i] and not self.has_w[i]:
                # offboard lost: failsafe hold
                # COM_OBL_RC_ACT: 0 position mode, 4 land (multirotor); every other action holds here
                act = int(veh.params["COM_OBL_RC_ACT"].value)
                if act == 4 and w.multirotor:
                    veh.set_mode("AUTO.LAND")
                    veh.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: offboard lost, landing")
                else:
                    veh.set_mode("POSCTL" if act == 0 else "AUTO.LOITER")
                    veh.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: offboard lost, holding position")
            elif sv:
                w.cmd_v[i] = 0.0
                w.cmd_v_body[i] = False
            elif sw and w.cmd_w_mode[i] == W_YAW_RATE:
                w.cmd_yaw_rate[i] = 0.0
        else:
            if sv:
                w.decay[i] = True  # GUID_TIMEOUT: velocity slows to a stop
                veh.statustext(mavlink.MAV_SEVERITY_WARNING, "Guided: setpoint timeout, stopping")
            if sw:
                w.cmd_yaw_rate[i] = 0.0

    def _auto_progress(self) -> None:
        w = self.world
        z = w.p_ned[:, 2]
        for i in np.nonzero(self.auto_kind)[0]:
            i = int(i)
            err = self.auto_z[i] - z[i]  # NED: negative -> climb
            if self.auto_kind[i] == 1:
                if abs(err) < 0.05:
                    self.auto_kind[i] = 0
                    w.hold(i)
                    veh = self.vehicles[i]
                    if self.px4:
                        veh.set_mode("AUTO.LOITER")
                    else:
                        w.follow[i] = True
                else:
                    w.cmd_v[i] = (0.0, 0.0, float(np.clip(2.0 * err, -CLIMB_SPEED, CLIMB_SPEED)))
                    w.cmd_v_body[i] = False
                    w.follow[i] = bool(w.armed[i])
            else:
                if z[i] >= 0.0:  # the world clamps at the ground z = 0
                    self.auto_kind[i] = 0
                    w.hold(i)
                    w.armed[i] = False  # landed: auto-disarm
                    w.follow[i] = False
                else:
                    w.cmd_v[i] = (0.0, 0.0, LAND_SPEED)
                    w.cmd_v_body[i] = False
                    w.follow[i] = bool(w.armed[i])

    def telemetry(self) -> None:
        """Encode every stream due at the current tick into the vehicles' outboxes."""
        tick = self.world.tick
        due_all = (self.next_due <= tick) & (self.interval > 0) & self.has_client
        if not due_all.any():
            return
        for s in np.nonzero(due_all.any(axis=1))[0]:
            idx = np.nonzero(due_all[s])[0]
            self.next_due[s, idx] = tick + self.interval[s, idx]
            self._builders[s](idx)

    # -- telemetry builders (vectorized per stream over the due vehicles) ---------------------------
    def _time_boot_ms(self) -> int:
        return (self.world.tick * self.dt_ns // 1_000_000) & 0xFFFFFFFF

    def _tm_heartbeat(self, idx) -> None:
        w = self.world
        ap = mavlink.MAV_AUTOPILOT_PX4 if self.px4 else mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        for i in idx:
            v = self.vehicles[i]
            armed = bool(w.armed[i])
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED \
                | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
            if v.mode.startswith("AUTO"):
                base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
            if armed:
                base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            status = mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY
            v.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, ap, base, v.custom_mode, status, 3))

    def _tm_sys_status(self, idx) -> None:
        for i in idx:
            self.vehicles[i].send(mavlink.MAVLink_sys_status_message(
                _SENSORS, _SENSORS, _SENSORS, 100, 16200, -1, 100, 0, 0, 0, 0, 0, 0, 0, 0, 0))

    def _tm_system_time(self, idx) -> None:
        tb = self._time_boot_ms()
        unix_us = self.unix_start_us + self.world.tick * self.dt_ns // 1000
        for i in idx:
            self.vehicles[i].send(mavlink.MAVLink_system_time_message(unix_us, tb))

    def _tm_extended_sys_state(self, idx) -> None:
        z = self.world.p_ned[:, 2]
        for i in idx:
            if self.auto_kind[i] == 1:
                ls = mavlink.MAV_LANDED_STATE_TAKEOFF
            elif self.auto_kind[i] == 2:
                ls = mavlink.MAV_LANDED_STATE_LANDING
            else:
                ls = mavlink.MAV_LANDED_STATE_IN_AIR if z[i] < -0.05 else mavlink.MAV_LANDED_STATE_ON_GROUND
            self.vehicles[i].send(mavlink.MAVLink_extended_sys_state_message(0, ls))

    def geo(self):
        """Per vehicle, at the current tick (cached): (lat_deg, lon_deg, alt_m) (n,) of the true
        position and R_here_world (n, 3, 3), world NED -> the vehicle's own local NED (the frame a
        real autopilot reports attitude and velocity in; identity at the origin)."""
        w = self.world
        if self._geo_tick != w.tick:
            lat, lon, alt = geodesy.ned_to_geodetic(w.p_ned, self.origin)
            R = np.swapaxes(geodesy.ned_rotation(lat, lon, self.origin), -1, -2)
            self._geo, self._geo_tick = (lat, lon, alt, R), w.tick
        return self._geo

    def R_local_body(self, idx) -> np.ndarray:
        """(len(idx), 3, 3) attitude body FRD -> the vehicle's own local NED."""
        return self.geo()[3][idx] @ self.world.R_ned_body[idx]

    def _tm_home_position(self, idx) -> None:
        tu = self.world.tick * self.dt_ns // 1000
        for i in idx:
            x, y, z = (0.0, 0.0, 0.0) if self.local_frame == "home" else self.home_ned[i].tolist()
            self.vehicles[i].send(mavlink.MAVLink_home_position_message(
                int(round(self.home_lat[i] * 1e7)), int(round(self.home_lon[i] * 1e7)),
                int(round(self.home_alt_m[i] * 1000)), x, y, z, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, tu))

    def _tm_attitude(self, idx) -> None:
        w = self.world
        roll, pitch, yaw = so3.matrix_to_euler_zyx(self.R_local_body(idx))
        rows = np.column_stack([roll, pitch, yaw, w.w_body[idx]]).tolist()
        tb = self._time_boot_ms()
        fm = FAST[30]
        vs = self.vehicles
        for k, i in enumerate(idx.tolist()):
            vs[i].send_fast(fm, tb, *rows[k])

    def _tm_attitude_quaternion(self, idx) -> None:
        w = self.world
        q = so3.matrix_to_quat_wxyz(self.R_local_body(idx))
        rows = np.column_stack([q, w.w_body[idx]]).tolist()  # q1..q4 = w, x, y, z; body rates
        tb = self._time_boot_ms()
        fm = FAST[31]
        vs = self.vehicles
        for k, i in enumerate(idx.tolist()):
            vs[i].send_fast(fm, tb, *rows[k], 0.0, 0.0, 0.0, 0.0)

    def _tm_local_position_ned(self, idx) -> None:
        w = self.world
        if self.local_frame == "home":
            lat, lon, alt, _ = self.geo()
            p = np.stack([geodesy.geodetic_to_ned(lat[i], lon[i], alt[i], self.home_geo[i]) for i in idx])
            o = self.origin
            v = np.stack([geodesy.ned_rotation(o.lat_deg, o.lon_deg, self.home_geo[i]) @ w.v_ned[i] for i in idx])
            rows = np.column_stack([p, v]).tolist()
        else:
            rows = np.column_stack([w.p_ned[idx], w.v_ned[idx]]).tolist()
        tb = self._time_boot_ms()
        fm = FAST[32]
        vs = self.vehicles
        for k, i in enumerate(idx.tolist()):
            vs[i].send_fast(fm, tb, *rows[k])

    def _tm_global_position_int(self, idx) -> None:
        w = self.world
        lat, lon, alt, R = self.geo()
        v_local = np.einsum("nij,nj->ni", R[idx], w.v_ned[idx])
        # int32 fields: lat/lon in 1e-7 deg, altitudes in mm (a vehicle 2147 km up would not fit)
        cols = [np.clip(np.round(lat[idx] * 1e7), -900_000_000, 900_000_000),
                np.round((np.mod(lon[idx] + 180.0, 360.0) - 180.0) * 1e7),
                np.clip(np.round(alt[idx] * 1000), -_I32, _I32),
                np.clip(np.round((alt[idx] - self.home_alt_m[idx]) * 1000), -_I32, _I32)]
        vcm = np.clip(np.round(v_local * 100), -32767, 32767)
        _, _, yaw = so3.matrix_to_euler_zyx(self.R_local_body(idx))
        hdg = np.round(np.degrees(yaw) * 100) % 36000
        rows = np.column_stack(cols + [vcm, hdg]).astype(np.int64).tolist()
        tb = self._time_boot_ms()
        fm = FAST[33]
        vs = self.vehicles
        for k, i in enumerate(idx.tolist()):
            vs[i].send_fast(fm, tb, *rows[k])

    def one_shot(self, msg_id: int):
        """A builder for REQUEST_MESSAGE of `msg_id` (callable(vehicle)), or None if unsupported."""
        if msg_id == 148:
            return self._autopilot_version
        s = self.stream_index.get(msg_id)
        if s is None:
            return None
        b = self._builders[s]
        return lambda v: b(np.array([v.i]))

    def _autopilot_version(self, v: Vehicle) -> None:
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED)
        if self.px4:
            caps |= mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            sw = (1 << 24) | (15 << 16) | (0 << 8) | 255  # 1.15.0 release
        else:
            caps |= mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
            sw = (4 << 24) | (5 << 16) | (0 << 8) | 255
        v.send(mavlink.MAVLink_autopilot_version_message(
            caps, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x5B000000 + v.sysid, [0] * 18))
