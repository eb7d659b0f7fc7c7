"""The one adapter around pymavlink: MAVLink 2, the `common` dialect, a vehicle link.

pymavlink's `mavutil` picks its wire protocol from the environment (MAVLINK20) and keeps the
dialect in a module global, and sets MAVLINK_DIALECT when imported; importing this package does
none of that. `use_mavlink2()` does it, once, for whoever opens a connection (`VehicleLink` and the
ground-sensor endpoint call it in their constructors). Everything else in swarm_bridge goes
through this package: `from swarm_bridge.mavlink_link import mavlink` for message classes and
constants (the generated `common` dialect, imported directly), `VehicleLink` for a connection.

VehicleLink(url): any pymavlink connection string (`udpout:127.0.0.1:14540` to a SITL vehicle,
`udpin:0.0.0.0:14540`, `/dev/ttyACM0` or `serial:/dev/ttyUSB0:921600`). Its parts, one job each:
- `port.py`: `MavPort`, the connection (opening, signing, sending, our HEARTBEAT as an onboard
  controller, our boot clock), `use_mavlink2`, `LinkError`;
- `receiver.py`: `Receiver`, what the vehicle sends (`Telemetry`) and which vehicle it is
  (system id, autopilot profile, from its HEARTBEAT);
- `commands.py`: `Commands`, COMMAND_LONG/ACK, PARAM_SET/VALUE, modes via the autopilot profile, arming;
- `vehicle_link.py`: `VehicleLink`, the three together behind the agent's `Link` contract.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink  # message classes, MAV_* constants

from .commands import Commands
from .port import COMP_ID_ONBOARD_COMPUTER, LinkError, MavPort, use_mavlink2
from .receiver import _WANTED, _WANTED_FLIGHT, MAV_MODE_FLAG_SAFETY_ARMED, Receiver, Telemetry  # noqa: F401 (_WANTED*: the framing tests and bench)
from .vehicle_link import VehicleLink

__all__ = [
    "mavlink",
    "use_mavlink2",
    "VehicleLink",
    "Telemetry",
    "LinkError",
    "MavPort",
    "Receiver",
    "Commands",
    "COMP_ID_ONBOARD_COMPUTER",
    "MAV_MODE_FLAG_SAFETY_ARMED",
]


def __getattr__(name: str):
    if name == "mavutil":  # `from swarm_bridge.mavlink_link import mavutil`: set up on first use
        return use_mavlink2()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
