"""What a vehicle's flight checks before and during it: preflight readiness (streams, the
autopilot's own estimate, home, pre-arm checks), the vehicle's local frame in the shared frame,
and the estimate kept valid in the air. A failed check raises `FlightFailure`.

The estimate: PX4's ESTIMATOR_STATUS.flags / ArduPilot's EKF_STATUS_REPORT.flags (same bit
layout) must hold attitude, horizontal and vertical velocity, absolute horizontal and vertical
position, and none of the flavour's bad bits (autopilot_profiles: estimator_bad_flags). An
autopilot that sends neither (a generic one, the stub) is judged by its streams only.
"""

from __future__ import annotations

import time

import numpy as np

from controllers.geodesy import geodetic_to_ned

from .autopilot_profiles import PROFILES
from .bus.schema import EventCode

__all__ = ["FlightFailure", "Preflight", "estimate_ok", "ESTIMATE_NEEDED", "ESTIMATE_BAD"]

# ESTIMATOR_STATUS_FLAGS (common) and EKF_STATUS_FLAGS (ardupilotmega) share bits 0-10
ESTIMATE_NEEDED = 1 | 2 | 4 | 16 | 32  # attitude, vel horiz, vel vert, pos horiz abs, pos vert abs
# the bits that say an estimate is bad, per flavour (autopilot_profiles: estimator_bad_flags)
ESTIMATE_BAD = {p.name: p.estimator_bad_flags for p in PROFILES}
MAV_SYS_STATUS_PREARM_CHECK = 1 << 28
MSG_ESTIMATOR_STATUS, MSG_EKF_STATUS_REPORT = 230, 193
MSG_GLOBAL_POSITION_INT, MSG_HOME_POSITION, MSG_EXTENDED_SYS_STATE, MSG_SYS_STATUS = 33, 242, 245, 1
ESTIMATOR_STALE_S = 3.0  # no estimator status this long: the estimate counts as not valid


class FlightFailure(Exception):
    """This vehicle cannot go on with the mission (one line: what failed)."""


def estimate_ok(autopilot: str, flags: int) -> bool:
    """The autopilot's own estimator flags say: attitude, velocities and absolute position valid."""
    return (flags & ESTIMATE_NEEDED) == ESTIMATE_NEEDED and not flags & ESTIMATE_BAD.get(autopilot, 128 | 1024)


class Preflight:
    """The checks of one vehicle's `Flight` (its link, agent, plan, origin and service waits)."""

    ESTIMATE_GRACE_S = 1.0  # a bad estimate this long in the air ends the formation
    LINK_SILENT_S = 1.5  # no HEARTBEAT (1 Hz) this long: a stale estimator status is the link's, not the EKF's

    def __init__(self, flight) -> None:
        self.f = flight
        self.estimator = True  # the autopilot streams its estimator status (else: streams only)
        self._t_bad_estimate: float | None = None

    def run(self) -> None:
        """The PREFLIGHT phase: ask for the streams, wait until the vehicle may arm, place its frame."""
        from .mavlink_link import LinkError, mavlink

        f = self.f
        link, plan = f.link, f.plan
        f.enter("preflight", f"vehicle sysid {link.target_system} ({link.autopilot}): waiting for a valid "
                             f"position estimate and home")
        est = {"px4": MSG_ESTIMATOR_STATUS, "ardupilot": MSG_EKF_STATUS_REPORT}.get(link.autopilot)
        for msg_id, hz in ((MSG_GLOBAL_POSITION_INT, 10.0), (MSG_HOME_POSITION, 1.0), (MSG_EXTENDED_SYS_STATE, 2.0),
                           (MSG_SYS_STATUS, 2.0)) + (((est, 2.0),) if est else ()):
            try:
                res = link.request_message_interval(msg_id, hz)
            except LinkError:
                res = None
            if msg_id == est and res != mavlink.MAV_RESULT_ACCEPTED:
                self.estimator = False
            f._wait(0.0)
        if est is None or not self.estimator:
            self.estimator = False
            f.a.event(EventCode.GENERIC, "preflight: no estimator status: judged by its position streams and home")
        t0 = time.monotonic()
        while True:
            why = self.not_ready()
            if not why:
                break
            if time.monotonic() - t0 > plan.preflight_timeout_s:
                raise FlightFailure(f"not ready after {plan.preflight_timeout_s:g} s: {why}")
            f._wait(0.1)
        self.set_offset()
        home = link.tel.home
        f.a.event(EventCode.GENERIC, f"preflight: ready after {time.monotonic() - t0:.1f} s (home "
                                     f"{home[0]:.7f}, {home[1]:.7f}, {home[2]:.2f} m; offset to the shared frame "
                                     f"{np.round(f.a.p_offset_ned, 3).tolist()} m)")

    def estimator_flags(self) -> int | None:
        """The autopilot's newest estimator flags (EKF_STATUS_REPORT or ESTIMATOR_STATUS, per profile)."""
        link = self.f.link
        return link.tel.ekf_flags if link.profile.estimator_from_ekf_report else link.tel.estimator_flags

    def not_ready(self) -> str:
        """'' when the vehicle may arm, else what is missing."""
        link = self.f.link
        tel = link.tel
        now = time.monotonic()
        if tel.q_ned_body is None or now - tel.t_attitude > 1.0:
            return "no attitude stream"
        if tel.p_ned is None or now - tel.t_position > 1.0:
            return "no local position stream"
        if tel.global_position is None or now - tel.t_global > 2.0:
            return "no global position stream"
        if tel.home is None:
            return "no home position"
        if self.estimator:
            flags = self.estimator_flags()
            if flags is None or now - tel.t_estimator > ESTIMATOR_STALE_S:
                return "no estimator status"
            if not estimate_ok(link.autopilot, flags):
                return f"estimate not valid (flags 0x{flags:x})"
        if tel.sensors_health is not None and tel.sensors_present & MAV_SYS_STATUS_PREARM_CHECK \
                and not tel.sensors_health & MAV_SYS_STATUS_PREARM_CHECK:
            return "pre-arm checks failing"
        return ""

    def set_offset(self) -> None:
        """p_shared = p_local + offset: the vehicle's local frame (its EKF origin) placed in the
        shared NED frame about `origin` from HOME_POSITION (home geodetic and home local)."""
        f = self.f
        lat, lon, alt, x, y, z = f.link.tel.home
        if f.origin is None:
            f.a.p_offset_ned = np.zeros(3)
            return
        f.a.p_offset_ned = geodetic_to_ned(lat, lon, alt, f.origin) - np.array([x, y, z])

    def check_estimate(self) -> None:
        """In the air: FlightFailure once the estimate has been bad for ESTIMATE_GRACE_S (autopilots
        without an estimator status are not judged here)."""
        if not self.estimator:
            return
        link = self.f.link
        now = time.monotonic()
        if now - link.tel.t_heartbeat > self.LINK_SILENT_S:
            return  # the whole link is silent, not the estimate: the heartbeat timeout decides (exit 3)
        flags = self.estimator_flags()
        bad = flags is None or not estimate_ok(link.autopilot, flags) or now - link.tel.t_estimator > ESTIMATOR_STALE_S
        if not bad:
            self._t_bad_estimate = None
            return
        if self._t_bad_estimate is None:
            self._t_bad_estimate = now
        elif now - self._t_bad_estimate > self.ESTIMATE_GRACE_S:
            raise FlightFailure(f"position estimate lost (flags {'none' if flags is None else hex(flags)})")
