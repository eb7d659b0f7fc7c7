"""The agent's side of its vehicle: the link contract and the setpoint stream sent over it.

`Link` is what an agent uses of `swarm_bridge.mavlink_link.VehicleLink` (the real MAVLink
connection); `swarm_bridge.agent.fake_link.PerfectLink` implements the same contract with a
vehicle that tracks every setpoint perfectly, so a whole agent runs in a unit test.

`SetpointStream` sends the setpoints and watches the stream's own gaps: a pause of this
process (stopped, starved) long enough to trip an autopilot's offboard timeout is remembered, so
that a mode loss right after it can be told from a pilot's or a GCS's mode change.
"""

from __future__ import annotations

import math
import time
from typing import Callable, Protocol

import numpy as np

from .. import setpoint_messages as spm
from .. import setpoints as sp
from .core import quat_to_matrix

__all__ = ["Link", "SetpointStream", "attitude_of"]


def attitude_of(tel) -> np.ndarray | None:
    """R (3, 3) body FRD -> NED from the link's newest ATTITUDE_QUATERNION (w, x, y, z), None
    before the first or when it is not a usable rotation (|q| far from 1: not normalized here)."""
    q = tel.q_ned_body
    if q is None:
        return None
    qa = np.asarray(q, dtype=float)
    nrm = float(np.linalg.norm(qa))
    if not (math.isfinite(nrm) and nrm > 0.5):
        return None
    return quat_to_matrix(qa)


class Link(Protocol):
    """One vehicle, used from one thread. Times are monotonic seconds (ours).

    tel: the newest telemetry (`mavlink_link.Telemetry`: q_ned_body w,x,y,z body FRD -> NED,
    p_ned local NED m, heartbeats, t_heartbeat, armed, custom_mode, acks, ...). `poll()` drains
    everything pending without blocking; `fileno()` is the socket to wait on (None: none).
    Commands wait for the vehicle's COMMAND_ACK and call `between()` while they wait (the caller
    keeps its setpoint stream going there); they return MAV_RESULT or raise LinkError."""

    tel: object
    target_system: int
    target_component: int
    autopilot: str | None

    def fileno(self) -> int | None: ...
    def poll(self, wait_s: float = 0.0) -> int: ...
    def heartbeat_due(self, now: float | None = None) -> None: ...
    def time_boot_ms(self) -> int: ...
    def send_batch(self, msgs) -> None: ...
    # optional: send_payloads([(msg_id, payload bytes), ...]) -> bool, the same messages without
    # message objects (VehicleLink; False: not on this link, e.g. signed: send_batch is used)
    def wait_heartbeat(self, timeout_s: float = 10.0, stop=None) -> str: ...
    def mode_is_offboard(self) -> bool: ...
    def mode_name(self) -> str: ...
    def command_long(self, command: int, params: tuple = (), timeout_s: float = 1.5, retries: int = 3,
                     between: Callable[[], None] | None = None) -> int: ...
    def request_message_interval(self, msg_id: int, rate_hz: float) -> int: ...
    def request_offboard(self, between: Callable[[], None] | None = None) -> int: ...
    # the same DO_SET_MODE without the wait: the COMMAND_ACK shows in tel.acks at a later poll
    def send_offboard_request(self, confirmation: int = 0) -> None: ...
    def arm(self, arm: bool = True, between: Callable[[], None] | None = None) -> int: ...
    def set_param(self, name: str, value: float, param_type: int, timeout_s: float = 1.0, retries: int = 3) -> float: ...
    def close(self) -> None: ...


class SetpointStream:
    """The setpoints one agent sends to its vehicle, and the gaps in that stream."""

    GAP_S = 0.8  # a setpoint gap this long (autopilot time) can trip PX4 COM_OF_LOSS_T = 1 s

    def __init__(self, mode: str) -> None:
        self.mode = mode
        self.sent = 0
        self.t_last = math.inf  # sim (or monotonic) time of the last send
        self.mono_last = math.inf
        self.mono_gap = -math.inf  # when our own stream last paused longer than GAP_S
        self.gap_len = 0.0
        self.position_target: sp.PositionIntegrator | None = None  # PX4 flights: set by swarm_bridge.flight

    def send(self, link: Link, setp: sp.Setpoint, t_sim: float | None, speedup: float) -> None:
        """One setpoint. t_sim: now in the autopilot's time base (None: no sim clock, monotonic)."""
        pi = self.position_target
        if pi is not None and setp.yaw_rate is not None and link.tel.p_ned is not None:
            # PX4 in a flight: integrated position + velocity feed-forward (swarm_bridge.setpoints)
            mono = time.monotonic()
            dt = mono - self.mono_last if math.isfinite(self.mono_last) else 0.0
            p_sp = pi.step(setp.v_ned, link.tel.p_ned, dt * max(speedup, 1.0))
            args = (link.time_boot_ms(), link.target_system, link.target_component, p_sp, setp.v_ned, setp.yaw_rate)
            send_payloads = getattr(link, "send_payloads", None)
            if send_payloads is None or not send_payloads([spm.position_velocity_target_payload(*args)]):
                link.send_batch([spm.position_velocity_target_message(*args)])
        else:
            args = (setp, link.time_boot_ms(), link.target_system, link.target_component, link.autopilot or "px4")
            send_payloads = getattr(link, "send_payloads", None)
            if send_payloads is None or not send_payloads(spm.setpoint_payloads(*args)):
                link.send_batch(spm.setpoint_messages(*args))
        self.sent += 1
        mono = time.monotonic()
        t = t_sim if t_sim is not None else mono
        gap = t - self.t_last  # in the autopilot's time base (sim time under a SITL)
        # a pause of this process (stopped, starved) also shows on the wall clock, scaled to the
        # autopilot's time base: the sim clock's own messages may still be queued behind it
        gap = max(gap, (mono - self.mono_last) * max(speedup, 1.0))
        if gap > self.GAP_S and math.isfinite(gap):
            self.mono_gap = mono  # our own stream paused long enough to trip an offboard timeout
            self.gap_len = gap
        self.t_last = t
        self.mono_last = mono

    def hold(self, link: Link, t_sim: float | None, speedup: float) -> None:
        self.send(link, sp.hold_setpoint(self.mode), t_sim, speedup)

    def check_pause(self, speedup: float, mono: float) -> None:
        """A pause since the last send (this process stopped between the send and now)."""
        pause = (mono - self.mono_last) * max(speedup, 1.0)
        if pause > self.GAP_S:
            self.mono_gap, self.gap_len = mono, pause
