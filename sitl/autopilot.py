"""One simulated autopilot at the MAVLink level (PX4 or ArduCopter flavour), composed of parts
with one job each.

A `Vehicle` owns its identity (system id, signing key, MAVLink codec), the outbox of encoded
frames, the clients it answers and its counters, and dispatches every received message to the
part that handles it, after checking the message's target ids where it has them:

- `modes` (`sitl.flight_modes.FlightModes`): the flight mode and the takeoff / landing it starts;
- `setpoints` (`sitl.setpoint_intake.SetpointIntake`): #84 / #82 setpoints into the World;
- `commands` (`sitl.commands.CommandHandler`): COMMAND_LONG / COMMAND_INT, parameter ranges, ACKs;
- `param_protocol` (`sitl.params.ParamProtocol`): PARAM_REQUEST_LIST / _READ / PARAM_SET;
- PING and TIMESYNC, answered here.

The parts write into row `i` of the shared vectorized `World` and the fleet's per-vehicle arrays.
The per-tick checks over all vehicles (setpoint timeouts, takeoff/land progress) are vectorized in
`sitl.fleet.Fleet.tick_checks`; telemetry streams are the fleet's `sitl.telemetry.Telemetry`.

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
  has a range (`sitl.commands.COMMANDS`, checked before the handler runs: enums and ids rounded as
  the autopilots cast them, NaN only where it means "default", never inf); out of range -> DENIED.
  HEARTBEAT cannot be stopped or slowed below 1 Hz (DENIED): it is the link's liveness.
  SET_MESSAGE_INTERVAL is kept per requester (source system/component): a stream runs at the
  fastest rate any client of the port asked for, off only when every requester turned it off.
- Every other handled field is bounded by construction (setpoint vectors are finite-checked and
  then limited by the World's max_speed / max_rate; PARAM_SET by each parameter's range). A
  handler that still raised would be a bug: the message is dropped and counted
  (`Vehicle.handler_errors`), the vehicle keeps serving.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from controllers import geodesy
from swarm_bridge.autopilot_profiles import NAMES as AUTOPILOTS
from swarm_bridge.autopilot_profiles import px4_custom_mode

from .commands import COMMANDS as _COMMANDS  # noqa: F401  (tests/test_sitl_fuzz.py)
from .commands import CommandHandler
from .flight_modes import FlightModes
from .mav import Codec, derive_key, mavlink
from .params import ParamProtocol, _params
from .setpoint_intake import SetpointIntake

if TYPE_CHECKING:
    from .fleet import Fleet

__all__ = ["Vehicle", "AUTOPILOTS", "px4_custom_mode", "GeoOrigin"]

R_EARTH = geodesy.WGS84_A  # m, WGS-84 equatorial radius


@dataclass(frozen=True)
class GeoOrigin(geodesy.Geodetic):
    """Geodetic origin of the world's local NED (0, 0, 0): latitude, longitude [deg], altitude
    AMSL [m] (PX4 SITL's default home)."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_m: float = 488.0


LOCAL_FRAMES = ("shared", "home")

# msg id -> (the part that handles it, its method, addressed: dropped unless target_system is 0 or
# this vehicle and target_component 0 or 1)
_HANDLERS = {
    84: ("setpoints", "on_position_target", True),
    82: ("setpoints", "on_attitude_target", True),
    76: ("commands", "on_command_long", True),
    75: ("commands", "on_command_int", True),
    4: (None, "on_ping", False),
    111: (None, "on_timesync", False),
    21: ("param_protocol", "on_request_list", True),
    20: ("param_protocol", "on_request_read", True),
    23: ("param_protocol", "on_set", True),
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
        self.bad_setpoints: dict[str, int] = {}
        self.not_for_me = 0
        self.handler_errors = 0
        self.statustexts: list[str] = []
        self.modes = FlightModes(fleet, i, self.params)
        self.setpoints = SetpointIntake(self)
        self.commands = CommandHandler(self)
        self.param_protocol = ParamProtocol(self)
        # msg id -> (bound handler, addressed)
        self.handlers = {mid: (getattr(self if part is None else getattr(self, part), name), addressed)
                         for mid, (part, name, addressed) in _HANDLERS.items()}

    @property
    def mode(self) -> str:
        """The current flight mode (a name of the vehicle's autopilot profile)."""
        return self.modes.mode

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

    # -- input -------------------------------------------------------------------------------
    def handle_datagram(self, data: bytes, addr, now_wall: float) -> None:
        msgs = self.codec.parse_datagram(data)
        if not msgs:
            # a datagram with nothing valid in it does not make its sender a client
            return
        if addr not in self.clients:
            self.fleet.has_client[self.i] = True
        self.clients[addr] = now_wall
        handlers = self.handlers
        for m in msgs:
            h = handlers.get(m.get_msgId())
            if h is not None:
                fn, addressed = h
                try:
                    if not addressed or self.for_me(m):
                        fn(m)
                except Exception:  # a bug, not the sender's problem: drop, count, keep serving
                    self.handler_errors += 1

    def for_me(self, msg) -> bool:
        """Addressed to this vehicle (or broadcast) and its autopilot component; else counted."""
        ts = msg.target_system
        tc = getattr(msg, "target_component", 0)
        if ts in (0, self.sysid) and tc in (0, 1):
            return True
        self.not_for_me += 1
        return False

    # -- small messages ------------------------------------------------------------------------
    def on_ping(self, m) -> None:
        if m.target_system == 0 and m.target_component == 0:
            self.send(mavlink.MAVLink_ping_message(m.time_usec, m.seq, m.get_srcSystem(), m.get_srcComponent()))

    def on_timesync(self, m) -> None:
        if m.tc1 == 0:
            t_ns = self.fleet.world.tick * self.fleet.dt_ns
            self.send(mavlink.MAVLink_timesync_message(t_ns, m.ts1))
