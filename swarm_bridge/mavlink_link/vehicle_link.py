"""`VehicleLink`: one MAVLink connection to one vehicle, made of its three parts.

- `port` (`port.MavPort`): the connection, what we send, our HEARTBEAT and boot clock;
- `receiver` (`receiver.Receiver`): what the vehicle sends (`tel`) and who it is (system id,
  autopilot profile);
- `commands` (`commands.Commands`): COMMAND_LONG/ACK, PARAM_SET, modes through the profile, arming.

The methods here are the agent's `Link` contract (`swarm_bridge.agent.link.Link`), each the
part's that owns it; anything else is called on the part (`link.commands.set_mode("LAND")`,
`link.port.send_heartbeat()`).
"""

from __future__ import annotations

from contextlib import AbstractContextManager

from swarm_bridge.autopilot_profiles import PROFILES, AutopilotProfile

from .commands import Commands
from .port import MavPort
from .receiver import Receiver

__all__ = ["VehicleLink"]


class VehicleLink(AbstractContextManager):
    """One MAVLink connection to one vehicle, used from one thread.

    Context manager: `with VehicleLink(url) as link: link.wait_heartbeat(); ...`. `poll()` is
    non-blocking and drains everything pending, keeping the latest attitude, position and
    heartbeat; `fileno()` exposes the socket for `select` (None on links without one).
    `signing_key`: this link's own 32-byte key (for a vehicle of a fleet:
    `mavlink_signing.derive_key(fleet_secret, sysid)`); None: unsigned. `profiles`: the autopilot
    flavours a vehicle's HEARTBEAT.autopilot is matched against. `flight`: also keep what a whole
    flight checks (position fix, home, landed state, estimator status).
    """

    def __init__(self, url: str, source_system: int = 1, signing_key: bytes | None = None,
                 heartbeat_period_s: float = 1.0, flight: bool = False,
                 profiles: tuple[AutopilotProfile, ...] = PROFILES) -> None:
        self.port = MavPort(url, source_system, signing_key, heartbeat_period_s)
        self.receiver = Receiver(self.port, flight, profiles)
        self.commands = Commands(self.port, self.receiver)
        self.url = url
        self.conn = self.port.conn
        self.mav = self.port.mav
        self.signing = self.port.signing
        self.tel = self.receiver.tel

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ who the vehicle is
    @property
    def target_system(self) -> int:
        """The vehicle's system id (0 until its first HEARTBEAT)."""
        return self.receiver.target_system

    @property
    def target_component(self) -> int:
        return self.receiver.target_component

    @property
    def autopilot(self) -> str | None:
        """Its profile's name, "generic" for an autopilot no profile knows, None before its HEARTBEAT."""
        return self.receiver.autopilot

    @property
    def profile(self):
        """How it is commanded (`autopilot_profiles.AutopilotProfile`; PX4's for a generic autopilot)."""
        return self.receiver.profile

    # ------------------------------------------------------------------ the connection
    def close(self) -> None:
        self.port.close()

    def fileno(self) -> int | None:
        return self.port.fileno()

    def time_boot_ms(self) -> int:
        return self.port.time_boot_ms()

    def send_batch(self, msgs) -> None:
        self.port.send_batch(msgs)

    def send_payloads(self, payloads) -> bool:
        return self.port.send_payloads(payloads)

    def heartbeat_due(self, now: float | None = None) -> None:
        self.port.heartbeat_due(now)

    # ------------------------------------------------------------------ receiving
    def poll(self, wait_s: float = 0.0) -> int:
        return self.receiver.poll(wait_s)

    def wait_heartbeat(self, timeout_s: float = 10.0, stop=None) -> str:
        return self.receiver.wait_heartbeat(timeout_s, stop)

    # ------------------------------------------------------------------ commands
    def command_long(self, command: int, params: tuple[float, ...] = (), timeout_s: float = 1.5,
                     retries: int = 3, between=None) -> int:
        return self.commands.command_long(command, params, timeout_s, retries, between)

    def set_param(self, name: str, value: float, param_type: int, timeout_s: float = 1.0, retries: int = 3) -> float:
        return self.commands.set_param(name, value, param_type, timeout_s, retries)

    def request_message_interval(self, msg_id: int, rate_hz: float) -> int:
        return self.commands.request_message_interval(msg_id, rate_hz)

    def mode_is_offboard(self) -> bool:
        return self.commands.mode_is_offboard()

    def mode_name(self) -> str:
        return self.commands.mode_name()

    def request_offboard(self, between=None) -> int:
        return self.commands.request_offboard(between)

    def send_offboard_request(self, confirmation: int = 0) -> None:
        self.commands.send_offboard_request(confirmation)

    def arm(self, arm: bool = True, between=None) -> int:
        return self.commands.arm(arm, between)
