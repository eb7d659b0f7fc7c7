"""The SITL stub's fleet: every vehicle of one process, their World, and the per-tick checks
(setpoint timeouts, takeoff/land progress), vectorized over vehicles. Telemetry is the fleet's
`telemetry` (`sitl.telemetry.Telemetry`).
"""

from __future__ import annotations

import numpy as np

from controllers import geodesy
from swarm_bridge.autopilot_profiles import AutopilotProfile, profile

from .autopilot import LOCAL_FRAMES, GeoOrigin, Vehicle
from .flight_modes import AUTO_NONE, AUTO_TAKEOFF, CLIMB_SPEED, LAND_SPEED
from .mav import mavlink
from .telemetry import Telemetry
from .world import W_BODY, W_YAW_RATE, World

__all__ = ["Fleet"]


class Fleet:
    """All vehicles of one SITL process: their World, per-vehicle `Vehicle`s, vectorized timers
    (setpoint ages, takeoff/land progress) and their `Telemetry` (streams in sim-time ticks).

    `secret_key`: the fleet's signing secret; vehicle i signs with derive_key(secret, i + 1)."""

    def __init__(self, world: World, autopilot: str | AutopilotProfile = "px4", secret_key: bytes | None = None,
                 origin: geodesy.Geodetic = GeoOrigin(), unix_start: float = 0.0,
                 homes_ned: np.ndarray | None = None, local_frame: str = "shared"):
        prof = profile(autopilot)  # ValueError naming the flavours
        if local_frame not in LOCAL_FRAMES:
            raise ValueError(f"local_frame must be one of {LOCAL_FRAMES}, got {local_frame!r}")
        self.world = world
        self.profile = prof
        self.autopilot = prof.name
        self.origin = origin
        # each vehicle's home (its EKF origin on a real autopilot): world NED (n, 3) and geodetic;
        # LOCAL_POSITION_NED is world NED ("shared") or relative to the own home ("home": as real
        # PX4 / ArduPilot, whose local frames cannot be subtracted across vehicles)
        self.home_ned = np.zeros((world.n, 3)) if homes_ned is None else np.array(homes_ned, dtype=float).reshape(world.n, 3)
        self.home_lat, self.home_lon, self.home_alt_m = geodesy.ned_to_geodetic(self.home_ned, origin)
        self.home_geo = [geodesy.Geodetic(float(a), float(b), float(c))
                         for a, b, c in zip(self.home_lat, self.home_lon, self.home_alt_m)]
        self.local_frame = local_frame
        self.unix_start_us = int(unix_start * 1e6)
        n = world.n
        self.dt_ns = int(round(world.dt * 1e9))
        self.frames = set(prof.frames) | (set() if world.multirotor else set(prof.frames_rigid_body))
        self.last_v_t = np.full(n, -np.inf)
        self.last_w_t = np.full(n, -np.inf)
        self.has_v = np.zeros(n, dtype=bool)
        self.has_w = np.zeros(n, dtype=bool)
        self.timeout = np.full(n, prof.param(prof.setpoint_timeout_param).default)
        self.auto_kind = np.zeros(n, dtype=np.int8)  # AUTO_NONE, AUTO_TAKEOFF, AUTO_LAND
        self.face_travel = np.zeros(n, dtype=bool)  # ArduCopter WP_YAW_BEHAVIOR on velocity setpoints
        self.has_client = np.zeros(n, dtype=bool)  # telemetry is encoded only for vehicles someone hears
        self.refuse_arm = np.zeros(n, dtype=bool)  # fault injection (swarm-sitl --refuse-arm): arming denied
        self.auto_z = np.zeros(n)
        self.setpoints_accepted = 0
        self.vehicles = [Vehicle(self, i, secret_key) for i in range(n)]
        self.telemetry = Telemetry(self)

    def param_changed(self, v: Vehicle, name: str) -> None:
        if name == self.profile.setpoint_timeout_param:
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
        if self.profile.ground_ignores_setpoints and w.multirotor:
            # ArduCopter GUIDED on the ground (land complete) ignores velocity setpoints until a
            # MAV_CMD_NAV_TAKEOFF (ModeGuided: is_disarmed_or_landed -> ground handling)
            grounded = f & (w.p_ned[:, 2] >= 0.0) & (self.auto_kind == AUTO_NONE)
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
        if not veh.modes.following():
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
        prof = self.profile
        if prof.setpoint_loss_failsafe:
            if not self.has_v[i] and not self.has_w[i]:
                # offboard lost: the failsafe action's mode (PX4 COM_OBL_RC_ACT: 0 position mode,
                # 4 land for a multirotor); every other action holds here
                act = int(veh.params[prof.failsafe_action_param].value) if prof.failsafe_action_param else None
                mode = dict(prof.failsafe_modes).get(act, prof.failsafe_default_mode)
                if mode == prof.land_mode and not w.multirotor:
                    mode = prof.failsafe_default_mode
                veh.modes.set_mode(mode)
                if mode == prof.land_mode:
                    veh.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: offboard lost, landing")
                else:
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
            if self.auto_kind[i] == AUTO_TAKEOFF:
                if abs(err) < 0.05:
                    self.auto_kind[i] = AUTO_NONE
                    w.hold(i)
                    veh = self.vehicles[i]
                    if self.profile.after_takeoff_mode is not None:
                        veh.modes.set_mode(self.profile.after_takeoff_mode)
                    else:
                        w.follow[i] = True
                else:
                    w.cmd_v[i] = (0.0, 0.0, float(np.clip(2.0 * err, -CLIMB_SPEED, CLIMB_SPEED)))
                    w.cmd_v_body[i] = False
                    w.follow[i] = bool(w.armed[i])
            else:
                if z[i] >= 0.0:  # the world clamps at the ground z = 0
                    self.auto_kind[i] = AUTO_NONE
                    w.hold(i)
                    w.armed[i] = False  # landed: auto-disarm
                    w.follow[i] = False
                else:
                    w.cmd_v[i] = (0.0, 0.0, LAND_SPEED)
                    w.cmd_v_body[i] = False
                    w.follow[i] = bool(w.armed[i])

