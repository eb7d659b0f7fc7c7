"""The flight mode of one simulated vehicle and the takeoff / landing state a mode change starts.

`FlightModes` holds the vehicle's current mode (a name of its autopilot profile) and applies a mode
to the vehicle's row of the shared `World` and the fleet's per-vehicle arrays: the offboard mode
follows setpoints while armed, the hold modes hold, the land mode and a takeoff start the fleet's
vectorized auto progress (`sitl.fleet.Fleet.tick_checks`). Whether a mode may be entered is the
command handler's decision (`sitl.commands.CommandHandler`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .fleet import Fleet

__all__ = ["FlightModes", "CLIMB_SPEED", "LAND_SPEED", "AUTO_NONE", "AUTO_TAKEOFF", "AUTO_LAND"]

CLIMB_SPEED, LAND_SPEED = 1.5, 0.7  # m/s (PX4 MPC_TKO_SPEED, MPC_LAND_SPEED defaults)
AUTO_NONE, AUTO_TAKEOFF, AUTO_LAND = 0, 1, 2  # Fleet.auto_kind


class FlightModes:
    """Mode state of vehicle `i` (row `i` of the fleet's World), per `fleet.profile`."""

    def __init__(self, fleet: "Fleet", i: int, params: dict):
        self.fleet = fleet
        self.i = i
        self.profile = fleet.profile
        self.params = params
        self.mode = fleet.profile.initial_mode

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode of the current mode."""
        return self.profile.custom_mode(self.mode)

    def following(self) -> bool:
        """In the mode that follows external setpoints (PX4 OFFBOARD, ArduCopter GUIDED)."""
        return self.mode == self.profile.offboard_mode

    def setpoint_fresh(self) -> bool:
        """A velocity or rate setpoint arrived within the profile's setpoint timeout."""
        fl = self.fleet
        t = fl.world.t
        T = self.params[self.profile.setpoint_timeout_param].value
        return (t - fl.last_v_t[self.i] <= T) or (t - fl.last_w_t[self.i] <= T)

    def set_mode(self, mode: str) -> None:
        fl = self.fleet
        i = self.i
        w = fl.world
        fl.auto_kind[i] = AUTO_NONE
        fl.face_travel[i] = False
        self.mode = mode
        prof = self.profile
        if mode == prof.offboard_mode:
            w.follow[i] = bool(w.armed[i])
            if prof.setpoints_outside_offboard:
                # re-apply the stored setpoints; stale parts get zeroed by the tick checks
                w.decay[i] = False
        elif mode == prof.takeoff_mode:
            pass
        else:
            w.hold(i)
            w.follow[i] = False
            fl.has_v[i] = fl.has_w[i] = False
        if mode == prof.land_mode:
            self.start_land()

    def start_takeoff(self, rel_alt_m: float) -> None:
        """Climb to `rel_alt_m` above home (> 0), in the profile's takeoff mode if it has one."""
        fl, w, i, prof = self.fleet, self.fleet.world, self.i, self.profile
        if prof.takeoff_mode is not None:
            self.mode = prof.takeoff_mode
        w.hold(i)
        w.follow[i] = True
        fl.has_v[i] = fl.has_w[i] = False
        fl.auto_kind[i] = AUTO_TAKEOFF
        fl.auto_z[i] = fl.home_ned[i, 2] - rel_alt_m

    def start_land(self) -> None:
        """Descend to the ground (z = 0) and disarm there (Fleet.tick_checks)."""
        fl, w, i = self.fleet, self.fleet.world, self.i
        w.hold(i)
        w.follow[i] = bool(w.armed[i])
        fl.auto_kind[i] = AUTO_LAND
        fl.auto_z[i] = 0.0
