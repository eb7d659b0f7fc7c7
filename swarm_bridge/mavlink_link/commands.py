"""The command protocol with one vehicle: COMMAND_LONG until its COMMAND_ACK, PARAM_SET until
its PARAM_VALUE echo, flight modes through the vehicle's autopilot profile, arming.

Every wait polls the link (so telemetry keeps flowing in), keeps our HEARTBEAT going and calls
the caller's `between()` (e.g. to keep streaming hold setpoints; an exception it raises ends
the wait).
"""

from __future__ import annotations

import time

from pymavlink.dialects.v20 import common as mavlink

from .port import LinkError, MavPort
from .receiver import Receiver

__all__ = ["Commands"]


class Commands:
    """Commands to the vehicle `receiver` has identified, sent through `port`."""

    def __init__(self, port: MavPort, receiver: Receiver) -> None:
        self.port = port
        self.receiver = receiver

    def command_long(self, command: int, params: tuple[float, ...] = (), timeout_s: float = 1.5,
                     retries: int = 3, between=None) -> int:
        """COMMAND_LONG with COMMAND_ACK wait (confirmation counter increments on retry).

        Returns MAV_RESULT; raises LinkError when no ACK arrives after all retries.
        """
        rx, port = self.receiver, self.port
        for attempt in range(retries):
            t_sent = time.monotonic()
            self.send_command_long(command, params, attempt)
            while time.monotonic() - t_sent < timeout_s:
                rx.poll(wait_s=0.02)
                if between is not None:
                    between()
                ack = rx.tel.acks.get(command)
                if ack is not None and ack[1] >= t_sent:
                    return ack[0]
                port.heartbeat_due()
        raise LinkError(f"command {command}: no COMMAND_ACK after {retries} tries")

    def send_command_long(self, command: int, params: tuple[float, ...] = (), confirmation: int = 0) -> None:
        """One COMMAND_LONG to the vehicle, params padded with zeros to 7; no wait."""
        rx = self.receiver
        p = list(params) + [0.0] * (7 - len(params))
        self.port.mav.command_long_send(rx.target_system, rx.target_component, command, confirmation, *p)

    def set_param(self, name: str, value: float, param_type: int, timeout_s: float = 1.0, retries: int = 3) -> float:
        """PARAM_SET and wait for the vehicle's PARAM_VALUE echo. -> the value it reports.

        The value goes as a float (ArduPilot casts it; PX4 INT32 params would need the bytewise
        encoding, not used here). Raises LinkError without an echo after all retries.
        """
        rx, port = self.receiver, self.port
        for _ in range(retries):
            t_sent = time.monotonic()
            port.mav.param_set_send(rx.target_system, rx.target_component, name.encode(), float(value), param_type)
            while time.monotonic() - t_sent < timeout_s:
                rx.poll(wait_s=0.02)
                got = rx.tel.params.get(name)
                if got is not None and got[1] >= t_sent:
                    return got[0]
                port.heartbeat_due()
        raise LinkError(f"PARAM_SET {name}: no PARAM_VALUE after {retries} tries")

    def request_message_interval(self, msg_id: int, rate_hz: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL (511): param1 message id, param2 interval in us."""
        return self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), 1e6 / rate_hz))

    def mode_is_offboard(self) -> bool:
        """The profile's offboard mode (PX4 OFFBOARD, ArduPilot GUIDED) from the latest HEARTBEAT.custom_mode."""
        rx = self.receiver
        return rx.profile.is_offboard(rx.tel.custom_mode)

    def mode_name(self) -> str:
        rx = self.receiver
        return rx.profile.mode_name(rx.tel.custom_mode)

    def set_mode(self, name: str, between=None) -> int:
        """DO_SET_MODE (176) to the profile's mode `name`: param1 = 1 (custom mode enabled), param2,
        param3 its numbers (PX4 main, sub mode; ArduPilot mode number). -> MAV_RESULT of the ACK."""
        return self.command_long(mavlink.MAV_CMD_DO_SET_MODE, self.receiver.profile.set_mode_params(name),
                                 between=between)

    def request_offboard(self, between=None) -> int:
        """DO_SET_MODE to the offboard mode (PX4 param2 = 6 OFFBOARD, ArduPilot param2 = 4 GUIDED)."""
        return self.set_mode(self.receiver.profile.offboard_mode, between=between)

    def send_offboard_request(self, confirmation: int = 0) -> None:
        """That DO_SET_MODE sent without waiting: its COMMAND_ACK lands in `tel.acks` at a later
        poll (a control loop must not stop for it)."""
        profile = self.receiver.profile
        self.send_command_long(mavlink.MAV_CMD_DO_SET_MODE, profile.set_mode_params(profile.offboard_mode), confirmation)

    def arm(self, arm: bool = True, between=None) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM (400), param1 1 arm / 0 disarm. -> MAV_RESULT."""
        return self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0 if arm else 0.0,), between=between)

    def wait_heartbeat_state(self, predicate, timeout_s: float = 3.0, between=None) -> bool:
        """Poll until predicate(self) holds on a HEARTBEAT received after now (e.g.
        `lambda c: c.mode_is_offboard()`). `between()` runs each iteration."""
        rx = self.receiver
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            rx.poll(wait_s=0.02)
            if between is not None:
                between()
            if rx.tel.t_heartbeat >= t0 and predicate(self):
                return True
        return False
