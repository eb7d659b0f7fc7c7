"""COMMAND_LONG / COMMAND_INT of the SITL stub's autopilots: parameter ranges, MAV_RESULT values and
the handler of one vehicle's commands, answered per its autopilot profile.

Each handled command declares the range of every parameter it uses (`Arg`); `check_params`
validates the seven parameters before the handler runs (DENIED when one is out of range).

Commands: 400, 176, 511, 512, 520, 22 / 21 (multirotor) answered with a COMMAND_ACK addressed to
the sender's system/component; everything else UNSUPPORTED. Enums and ids are rounded as the
autopilots cast them, NaN only where it means "default", never inf. HEARTBEAT cannot be stopped or
slowed below 1 Hz (DENIED): it is the link's liveness.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from typing import TYPE_CHECKING

from controllers.scenario import POSITION_LIMIT_M

from .flight_modes import AUTO_NONE
from .mav import mavlink

if TYPE_CHECKING:
    from .autopilot import Vehicle

__all__ = ["Arg", "check_params", "spec", "U8", "MSG_ID", "INTERVAL_US", "ALT_M", "ACCEPTED", "TEMP_REJECTED",
           "DENIED", "UNSUPPORTED", "FAILED", "CommandHandler", "COMMANDS"]

ACCEPTED, TEMP_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4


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


def check_params(spec: tuple, p) -> tuple | None:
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


U8 = Arg(0, 255, integer=True)
MSG_ID = Arg(0, (1 << 24) - 1, integer=True)  # MAVLink 2 message ids are 24 bits
INTERVAL_US = Arg(-1.0, 3.6e9)  # -1 off, 0 default, else up to an hour between messages
ALT_M = Arg(-POSITION_LIMIT_M, POSITION_LIMIT_M, nan=True)  # NaN: the autopilot's default altitude


def spec(**used: Arg) -> tuple:
    """A 7-parameter spec from p1=..., p7=... (unused parameters: None, ignored as autopilots do)."""
    return tuple(used.get(f"p{k}") for k in range(1, 8))


CMD_ARM, CMD_SET_MODE, CMD_MSG_INTERVAL, CMD_REQ_MSG, CMD_REQ_CAPS = 400, 176, 511, 512, 520
CMD_TAKEOFF, CMD_LAND = 22, 21
_FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: disarm even in the air
_MSG_AUTOPILOT_VERSION = 148


class CommandHandler:
    """COMMAND_LONG / COMMAND_INT of one vehicle: parameters checked against `COMMANDS`, then the
    command's handler, then the COMMAND_ACK (module docstring)."""

    def __init__(self, vehicle: "Vehicle"):
        self.vehicle = vehicle
        self.fleet = vehicle.fleet
        self.i = vehicle.i
        self.profile = vehicle.profile
        self.modes = vehicle.modes
        self.params = vehicle.params
        self.received: dict[int, int] = {}  # command id -> how many arrived
        # stream -> {(sysid, compid) of a requester: its interval in us (-1 off, 0 default)}
        self.intervals: dict[int, dict[tuple[int, int], float]] = {}
        self._src = (0, 0)  # the sender of the command being handled

    def on_command_long(self, m) -> None:
        self.handle(m, m.command, (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7))

    def on_command_int(self, m) -> None:
        self.handle(m, m.command, (m.param1, m.param2, m.param3, m.param4, m.x, m.y, m.z))

    def handle(self, m, cmd: int, p) -> None:
        self.received[cmd] = self.received.get(cmd, 0) + 1
        v = self.vehicle
        entry = COMMANDS.get(cmd)
        if entry is None or (cmd in (CMD_TAKEOFF, CMD_LAND) and not self.fleet.world.multirotor):
            v.ack(m, cmd, UNSUPPORTED)
            return
        fn, ranges = entry
        self._src = (m.get_srcSystem(), m.get_srcComponent())
        args = check_params(ranges, p)
        if args is None:  # a parameter out of its range: MAV_RESULT_DENIED ("invalid parameters")
            v.ack(m, cmd, DENIED)
            return
        result, after = fn(self, args)
        v.ack(m, cmd, result)
        if after is not None:
            after()

    # commands: take the checked params (see COMMANDS), return (result, optional callable run
    # after the ACK)
    def arm(self, p):
        fl, w, i, modes = self.fleet, self.fleet.world, self.i, self.modes
        arm = p[0] == 1
        force = abs(p[1] - _FORCE_MAGIC) < 0.5
        if arm:
            if w.armed[i]:
                return ACCEPTED, None
            if self.profile.offboard_needs_setpoints and modes.following() and not modes.setpoint_fresh():
                return DENIED, None
            if fl.refuse_arm[i]:
                self.vehicle.statustext(mavlink.MAV_SEVERITY_CRITICAL, "PreArm: fault injected (--refuse-arm)")
                return self.profile.refusal, None
            w.armed[i] = True
            w.follow[i] = modes.following()
            return ACCEPTED, None
        if not w.armed[i]:
            return ACCEPTED, None
        if w.multirotor and fl.in_air(i) and not force:
            return self.profile.refusal, None
        w.armed[i] = False
        w.follow[i] = False
        fl.auto_kind[i] = AUTO_NONE
        return ACCEPTED, None

    def set_mode(self, p):
        fl, prof, modes = self.fleet, self.profile, self.modes
        if not p[0] & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return DENIED, None
        name = prof.mode_by_number(p[1], 0 if math.isnan(p[2]) else p[2])
        if name is None:
            return DENIED, None
        if name == prof.offboard_mode:
            if prof.offboard_needs_setpoints and not modes.setpoint_fresh():
                return DENIED, None
        elif name in (prof.takeoff_mode, prof.land_mode):
            if not fl.world.multirotor:
                return prof.refusal, None
            if name == prof.takeoff_mode:
                return self.takeoff((math.nan,) * 7)
        elif name not in prof.hold_modes:
            return prof.refusal, None
        if name != modes.mode:
            modes.set_mode(name)
        return ACCEPTED, None

    def message_interval(self, p):
        tm = self.fleet.telemetry
        s = tm.stream_index.get(p[0])
        if s is None:
            return UNSUPPORTED, None
        if p[0] == 0 and not 0 <= p[1] <= 1e6:
            # HEARTBEAT is the link's liveness (peers declare a vehicle lost after ~5 missed):
            # one command must not silence it or slow it below 1 Hz
            return DENIED, None
        # One port serves every client (the agent, the ground-station sensors): each stream runs at
        # the fastest rate any of them asked for, as if each had a link of its own, so one
        # client's slower request never starves another.
        asked = self.intervals.setdefault(s, {})
        asked[self._src] = p[1]
        default_us = 1e6 / tm.streams[s].default_hz
        us = min((default_us if a == 0 else math.inf if a < 0 else a) for a in asked.values())
        tm.set_interval(s, self.i, -1 if us == math.inf else us)
        return ACCEPTED, None

    def request_message(self, p):
        builder = self.fleet.telemetry.one_shot(p[0])
        if builder is None:
            return UNSUPPORTED, None
        return ACCEPTED, lambda: builder(self.vehicle)

    def request_caps(self, p):
        return ACCEPTED, lambda: self.fleet.telemetry.one_shot(_MSG_AUTOPILOT_VERSION)(self.vehicle)

    def takeoff(self, p):
        fl, w, i, prof = self.fleet, self.fleet.world, self.i, self.profile
        if not w.armed[i]:
            return prof.refusal, None
        if prof.takeoff_in_offboard_only and self.modes.mode != prof.offboard_mode:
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
        self.modes.start_takeoff(rel)
        return ACCEPTED, None

    def land(self, p):
        if not self.fleet.world.armed[self.i]:
            return self.profile.refusal, None
        self.modes.set_mode(self.profile.land_mode)
        return ACCEPTED, None


# command -> (handler, parameter ranges)
COMMANDS = {
    CMD_ARM: (CommandHandler.arm, spec(p1=Arg(0, 1, integer=True))),
    CMD_SET_MODE: (CommandHandler.set_mode, spec(p1=U8, p2=U8, p3=Arg(0, 255, integer=True, nan=True))),
    CMD_MSG_INTERVAL: (CommandHandler.message_interval, spec(p1=MSG_ID, p2=INTERVAL_US)),
    CMD_REQ_MSG: (CommandHandler.request_message, spec(p1=MSG_ID)),
    CMD_REQ_CAPS: (CommandHandler.request_caps, spec()),
    CMD_TAKEOFF: (CommandHandler.takeoff, spec(p7=ALT_M)),
    CMD_LAND: (CommandHandler.land, spec()),
}
