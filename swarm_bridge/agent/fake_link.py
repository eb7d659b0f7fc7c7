"""A vehicle link whose vehicle tracks every setpoint perfectly (the `Link` contract, no MAVLink).

As Crazyswarm2's crazyflie_sim has a `none` backend: the reference vehicle and a test double.
Between two sends the vehicle moves exactly as the last setpoint says:

    p_ned <- p_ned + v_ned dt                                   # dot{p} = v (NED)
    R_ned_body <- R_ned_body exp(hat(w_body) dt)                # #82 body rates (rigid-body)
    R_ned_body <- Rz(psi_dot dt) R_ned_body                     # #84 earth-frame yaw rate (multirotor)

Time is injected (`clock()` -> s, the world's sim time; default time.monotonic), so a test steps
the world itself. The setpoints it reads are the MAVLink messages the agent built (the same
#84/#82 objects that go on a real wire); commands are accepted at once, mode and arming follow.
`state()` returns copies (p_ned (3,), R_ned_body (3, 3)).
"""

from __future__ import annotations

import threading
import time
from typing import Callable

import numpy as np

from controllers import so3
from controllers.so3_rows import rows_to_quat

__all__ = ["PerfectLink"]

_YAW_RATE_IGNORED = 1 << 11  # SET_POSITION_TARGET_LOCAL_NED type_mask bit
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_RESULT_ACCEPTED = 0
CMD_DO_SET_MODE, CMD_ARM_DISARM = 176, 400


class PerfectLink:
    """Vehicle `system` (MAVLink system id) at p_ned (3,) NED m with attitude R_ned_body (3, 3)."""

    def __init__(self, p_ned, R_ned_body=None, clock: Callable[[], float] = time.monotonic, system: int = 1,
                 autopilot: str = "px4", offboard: bool = False) -> None:
        from ..autopilot_profiles import profile
        from ..mavlink_link import Telemetry

        self.clock = clock
        self.target_system = int(system)
        self.target_component = 1
        self.autopilot = autopilot
        self.profile = profile(autopilot)  # the flavour's modes and parameters (autopilot_profiles)
        self.tel = Telemetry()
        self.offboard = bool(offboard)
        self.armed = False
        self.sent = 0  # setpoints received (one per send_batch)
        self._p = np.array(p_ned, dtype=float)
        self._R = np.eye(3) if R_ned_body is None else so3.orthonormalize(np.asarray(R_ned_body, dtype=float))
        self._v_ned = np.zeros(3)
        self._w_body = np.zeros(3)
        self._yaw_rate = 0.0
        self._t = clock()
        self._t_open = time.monotonic()
        self._lock = threading.Lock()  # a test's world thread reads the state while the agent sends
        self._q_of = None  # the R tel.q_ned_body was computed from
        self._report()

    # ------------------------------------------------------------------ the vehicle
    def _advance(self) -> None:
        t = self.clock()
        dt = t - self._t
        if dt > 0:
            self._p = self._p + self._v_ned * dt
            if np.any(self._w_body):
                self._R = so3.orthonormalize(self._R @ so3.exp(self._w_body * dt))
            if self._yaw_rate:
                self._R = so3.yaw_matrix(np.array(self._yaw_rate * dt)) @ self._R
        self._t = max(t, self._t)

    def _report(self) -> None:
        mono = time.monotonic()
        tel = self.tel
        if self._q_of is not self._R:  # the attitude moved (this runs at every poll: the scalar conversion)
            tel.q_ned_body = rows_to_quat(self._R.tolist())
            self._q_of = self._R
        tel.p_ned = tuple(float(c) for c in self._p)
        tel.v_ned = tuple(float(c) for c in self._v_ned)
        tel.t_attitude = tel.t_position = tel.t_heartbeat = mono
        tel.heartbeats += 1
        tel.base_mode = (tel.base_mode | MAV_MODE_FLAG_SAFETY_ARMED) if self.armed else (tel.base_mode & ~MAV_MODE_FLAG_SAFETY_ARMED)

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """(p_ned (3,), R_ned_body (3, 3)) now: copies."""
        with self._lock:
            self._advance()
            return self._p.copy(), self._R.copy()

    # ------------------------------------------------------------------ the Link contract
    def fileno(self) -> int | None:
        return None

    def poll(self, wait_s: float = 0.0) -> int:
        with self._lock:
            self._advance()
            self._report()
        return 1

    def heartbeat_due(self, now: float | None = None) -> None:
        pass

    def time_boot_ms(self) -> int:
        return int((time.monotonic() - self._t_open) * 1000.0) & 0xFFFFFFFF

    def send_batch(self, msgs) -> None:
        with self._lock:
            self._advance()
            for m in msgs:
                kind = m.get_type()
                if kind == "SET_POSITION_TARGET_LOCAL_NED":
                    self._v_ned = np.array([m.vx, m.vy, m.vz], dtype=float)
                    self._yaw_rate = 0.0 if m.type_mask & _YAW_RATE_IGNORED else float(m.yaw_rate)
                    self._w_body = np.zeros(3)
                elif kind == "SET_ATTITUDE_TARGET":
                    self._w_body = np.array([m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate], dtype=float)
            self.sent += 1

    def wait_heartbeat(self, timeout_s: float = 10.0, stop=None) -> str:
        self.poll()
        return self.autopilot

    def mode_is_offboard(self) -> bool:
        return self.offboard

    def mode_name(self) -> str:
        return self.profile.offboard_mode if self.offboard else self.profile.initial_mode

    def command_long(self, command: int, params: tuple = (), timeout_s: float = 1.5, retries: int = 3,
                     between=None) -> int:
        self.poll()
        if between is not None:
            between()
        if command == CMD_DO_SET_MODE:
            self.offboard = True
        elif command == CMD_ARM_DISARM:
            self.armed = bool(params and params[0] >= 0.5)
        self.tel.acks[command] = (MAV_RESULT_ACCEPTED, time.monotonic())
        self.poll()
        return MAV_RESULT_ACCEPTED

    def request_message_interval(self, msg_id: int, rate_hz: float) -> int:
        return self.command_long(511, (float(msg_id), 1e6 / rate_hz))

    def request_offboard(self, between=None) -> int:
        return self.command_long(CMD_DO_SET_MODE, (1.0, 6.0), between=between)

    def send_offboard_request(self, confirmation: int = 0) -> None:
        self.command_long(CMD_DO_SET_MODE, (1.0, 6.0))  # it answers at once: the ACK is in tel.acks

    def arm(self, arm: bool = True, between=None) -> int:
        return self.command_long(CMD_ARM_DISARM, (1.0 if arm else 0.0,), between=between)

    def set_param(self, name: str, value: float, param_type: int, timeout_s: float = 1.0, retries: int = 3) -> float:
        self.tel.params[name] = (float(value), time.monotonic())
        return float(value)

    def close(self) -> None:
        pass

