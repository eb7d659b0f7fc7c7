"""A whole flight of one vehicle, run by its agent: an explicit state machine around the formation.

    PREFLIGHT -> ARM -> TAKEOFF -> WAIT_SWARM -> FORMATION -> LANDING -> LANDED
         \\________\\________\\___________\\____________\\-> (failure) LANDING or stay on the ground

Each phase raises its State flag (bus.schema STATE_PREFLIGHT ... STATE_LANDED, one at a time;
STATE_AIRBORNE from the autopilot's landed state) and publishes an Event when it begins
(EventCode.PHASE_*; the text says what the phase waits for or did). The agent keeps its
heartbeat, its bus and its State going in every phase.

- PREFLIGHT (flight_checks.Preflight): the vehicle's HEARTBEAT (the agent's lifecycle has it), then a position estimate
  the autopilot itself calls valid, a home, position and attitude streams. The estimate: PX4's
  ESTIMATOR_STATUS.flags / ArduPilot's EKF_STATUS_REPORT.flags (same bit layout) must hold
  attitude, horizontal and vertical velocity, absolute horizontal and vertical position, and
  none of constant-position mode, uninitialized / GPS glitch / accelerometer error. An
  autopilot that sends neither (a generic one, the stub) is judged by its streams: position
  (LOCAL_POSITION_NED and GLOBAL_POSITION_INT) and HOME_POSITION. Where SYS_STATUS reports a
  pre-arm check, it must pass.
- ARM + TAKEOFF to the vehicle's start altitude above home ([mission] takeoff_altitude_m, else
  -z of its [initial] position):
    ArduPilot: GUIDED, arm, MAV_CMD_NAV_TAKEOFF (param7 = metres above home), no setpoints
      during the climb (a velocity setpoint would end the takeoff), then hold setpoints.
    PX4: arm, MAV_CMD_NAV_TAKEOFF (AUTO.TAKEOFF; param7 = AMSL altitude = home + climb), then
      hold setpoints for hold_before_mode_s and OFFBOARD (it needs a live setpoint stream).
  Done when the height above home is within max(0.3 m, 5 %) of the target.
- WAIT_SWARM: hold until `quorum` vehicles (this one included) report AIRBORNE with WAIT_SWARM
  or FORMATION in a State received within the last PEER_FRESH_S (the others' States on the
  bus): every vehicle, or [mission] quorum of them.
- FORMATION: the agent's control loop (the formation law), until the agent is stopped (SIGINT /
  SIGTERM: the end of the mission) or the estimate is lost.
- LANDING (land_at_end, or after a failure in the air): MAV_CMD_NAV_LAND (PX4 AUTO.LAND,
  ArduPilot LAND; DO_SET_MODE to those as a fallback), then wait for the HEARTBEAT to say
  disarmed (both autopilots disarm themselves on touchdown). land_at_end = false: hold.

A vehicle that fails (refuses a command after retries, overruns a phase timeout, loses its
estimate) reports FLIGHT_FAILED and lands if it is in the air, or disarms and stays on the
ground; the others go on (they see it as one vehicle fewer: its measurements stop). A lost
HEARTBEAT cannot be acted on from here: the agent reports it and exits (code 3) and the
autopilot's own failsafe (offboard / guided timeout) takes over.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from controllers.geodesy import Geodetic
from controllers.scenario import Scenario

from .agent.lifecycle import Phases, Stopped
from .bus.schema import (
    STATE_AIRBORNE, STATE_FLIGHT_FAILED, STATE_FORMATION, STATE_HEARTBEAT_LOST, STATE_HOLD, STATE_LANDED, STATE_LANDING, STATE_PHASES,
    STATE_PREFLIGHT, STATE_TAKEOFF, STATE_WAIT_SWARM, EventCode, Level,
)
from .flight_checks import ESTIMATE_BAD, ESTIMATE_NEEDED, FlightFailure, Preflight, estimate_ok

__all__ = ["PHASES", "FlightPlan", "FlightFailure", "Flight", "estimate_ok", "takeoff_heights", "count_ready",
           "ESTIMATE_NEEDED", "ESTIMATE_BAD"]

PHASES = ("preflight", "arm", "takeoff", "wait_swarm", "formation", "landing", "landed")
_PHASE_FLAG = {"preflight": STATE_PREFLIGHT, "arm": STATE_TAKEOFF, "takeoff": STATE_TAKEOFF,
               "wait_swarm": STATE_WAIT_SWARM, "formation": STATE_FORMATION, "landing": STATE_LANDING,
               "landed": STATE_LANDED}
_PHASE_EVENT = {"preflight": EventCode.PHASE_PREFLIGHT, "arm": EventCode.PHASE_ARM, "takeoff": EventCode.PHASE_TAKEOFF,
                "wait_swarm": EventCode.PHASE_WAIT_SWARM, "formation": EventCode.PHASE_FORMATION,
                "landing": EventCode.PHASE_LANDING, "landed": EventCode.PHASE_LANDED}

MAV_LANDED_STATE_ON_GROUND, MAV_LANDED_STATE_IN_AIR, MAV_LANDED_STATE_TAKEOFF, MAV_LANDED_STATE_LANDING = 1, 2, 3, 4
CMD_NAV_TAKEOFF, CMD_NAV_LAND = 22, 21


def takeoff_heights(sc: Scenario) -> np.ndarray:
    """Metres above home each vehicle climbs to: [mission] takeoff_altitude_m, else -z of its
    [initial] position (the scenario's start). (n,)"""
    if sc.mission.takeoff_altitude_m is not None:
        return np.full(sc.n, float(sc.mission.takeoff_altitude_m))
    p0, _ = sc.initial_state(0)
    h = -p0[:, 2]
    if np.any(h <= 0.5):
        k = int(np.argmin(h))
        raise ValueError(f"[mission] takeoff: vehicle {k} starts at z = {p0[k, 2]:g} m (NED), not above its home; "
                         f"give [mission] takeoff_altitude_m")
    return h


def count_ready(peers: dict, now: float, fresh_s: float) -> int:
    """Vehicles airborne and waiting or flying the formation, from their newest States:
    peers j -> (flags, monotonic receive time). A State older than fresh_s does not count."""
    want = STATE_WAIT_SWARM | STATE_FORMATION
    return sum(1 for flags, t in peers.values() if now - t <= fresh_s and flags & STATE_AIRBORNE and flags & want)


def failed_peers(peers: dict, i: int) -> frozenset[int]:
    """The vehicles other than i whose newest State says FLIGHT_FAILED or HEARTBEAT_LOST:
    peers j -> (flags, monotonic receive time)."""
    return frozenset(j for j, (flags, _) in peers.items() if j != i and flags & (STATE_FLIGHT_FAILED | STATE_HEARTBEAT_LOST))


@dataclass(frozen=True)
class FlightPlan:
    """What one vehicle's flight needs from the scenario and the command line."""

    height_m: float  # climb, metres above home
    quorum: int
    land_at_end: bool
    preflight_timeout_s: float
    takeoff_timeout_s: float
    wait_timeout_s: float
    land_timeout_s: float

    @classmethod
    def from_scenario(cls, sc: Scenario, i: int) -> "FlightPlan":
        m = sc.mission
        return cls(height_m=float(takeoff_heights(sc)[i]), quorum=int(m.quorum or sc.n), land_at_end=m.land_at_end,
                   preflight_timeout_s=m.preflight_timeout_s, takeoff_timeout_s=m.takeoff_timeout_s,
                   wait_timeout_s=m.wait_timeout_s, land_timeout_s=m.land_timeout_s)


class Flight(Phases):
    """The phases of one vehicle's flight, driving an `Agent` (its link, bus and control loop).

    `run()` returns the agent's exit code: 0 when the mission ended as planned (landed and
    disarmed after the stop request, or held with land_at_end = false), 1 when the vehicle
    failed (it then landed or stayed on the ground, and waited for the stop request)."""

    PEER_FRESH_S = 2.0  # a vehicle whose State is older than this is not counted as ready
    STATE_IDLE_PERIOD_S = 0.2  # State rate outside the control loop

    PHASES = PHASES

    def __init__(self, agent, plan: FlightPlan, origin: Geodetic | None = None) -> None:
        super().__init__()
        self.a = agent
        self.plan = plan
        self.origin = origin
        self.failed = ""
        self._t_state = -math.inf
        self._t_hold = -math.inf
        self.checks = Preflight(self)

    # ------------------------------------------------------------------ bookkeeping
    @property
    def link(self):
        return self.a.link

    def enter(self, phase: str, text: str = "") -> None:
        super().enter(phase)
        self.a.flight_flags = (self.a.flight_flags & ~STATE_PHASES) | _PHASE_FLAG[phase]
        self.a.event(_PHASE_EVENT[phase], f"{phase}: {text}")
        self._publish(force=True)

    def airborne(self) -> bool:
        tel = self.link.tel
        if math.isfinite(tel.t_landed_state) and tel.landed_state:
            return tel.landed_state in (MAV_LANDED_STATE_IN_AIR, MAV_LANDED_STATE_LANDING)
        return self.height() > 0.5  # no EXTENDED_SYS_STATE: from the height above home

    def height(self) -> float:
        """Metres above home from the local position (home's local z from HOME_POSITION)."""
        tel = self.link.tel
        if tel.p_ned is None:
            return math.nan
        z_home = tel.home[5] if tel.home is not None else 0.0
        return z_home - tel.p_ned[2]

    def _update_flags(self) -> None:
        a = self.a
        f = a.flight_flags & ~STATE_AIRBORNE
        if self.airborne():
            f |= STATE_AIRBORNE
        if self.failed:
            f |= STATE_FLIGHT_FAILED
        a.flight_flags = f
        if self.phase != "formation":  # the control loop sets the rest of its flags itself
            a.flags = f | self._link_flags() | (STATE_HOLD if self.phase == "wait_swarm" else 0)

    def _link_flags(self) -> int:
        from .bus.schema import STATE_ARMED, STATE_OFFBOARD

        f = STATE_ARMED if self.link.tel.armed else 0
        return f | (STATE_OFFBOARD if self.link.mode_is_offboard() else 0)

    def _publish(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._t_state >= self.STATE_IDLE_PERIOD_S:
            self._update_flags()
            self._t_state = now
            self.a.reporter.publish_state(None)

    def _wait(self, dt: float = 0.05, stop_ok: bool = False, hold: bool = False) -> None:
        """One service step of a phase outside the control loop: link, bus, heartbeat, State,
        and hold setpoints at 20 Hz when `hold`. stop_ok: a stop request does not interrupt."""
        a = self.a
        t_end = time.monotonic() + dt
        while True:
            if hold and time.monotonic() - self._t_hold >= a._hold_gap():
                a._send_hold()
                self._t_hold = time.monotonic()
            a._service(wait_s=max(0.0, min(t_end - time.monotonic(), a._hold_gap() if hold else 0.05)),
                       check_stop=not stop_ok)
            self._publish()
            if time.monotonic() >= t_end:
                return

    def _command(self, what: str, command: int, params: tuple = (), hold: bool = False, tries: int = 3) -> None:
        """COMMAND_LONG until ACCEPTED (`tries` times, 1 s apart) or FlightFailure."""
        from .mavlink_link import LinkError, mavlink

        res = None
        for _ in range(tries):
            try:
                if hold:
                    res = self.a.commander.command(lambda between: self.link.command_long(command, params, between=between),
                                          what)
                else:
                    res = self.link.command_long(command, params)
            except LinkError as e:
                res = str(e)
            if res == mavlink.MAV_RESULT_ACCEPTED:
                return
            self._wait(1.0, hold=hold)
        texts = "; ".join(t for _, _, t in self.link.tel.statustexts[-2:])
        raise FlightFailure(f"{what} refused (result {res}){': ' + texts if texts else ''}")

    # ------------------------------------------------------------------ the machine
    def run(self) -> int:
        a = self.a
        try:
            self.checks.run()
            if not (self.airborne() and self.link.tel.armed):
                self.arm_and_takeoff()
            else:
                self.take_control()
            self.wait_swarm()
            self.enter("formation", f"formation control ({self._count()} vehicles ready)")
            a._control_loop()
        except Stopped:
            pass
        except FlightFailure as e:
            self.failed = str(e)
            a.event(EventCode.FLIGHT_FAILED, f"{self.phase}: {e}", Level.ERROR)
        return self.finish()

    def _count(self) -> int:
        peers = dict(self.a.peer_states)
        peers[self.a.i] = (self.a.flight_flags | (STATE_AIRBORNE if self.airborne() else 0), time.monotonic())
        return count_ready(peers, time.monotonic(), self.PEER_FRESH_S)

    def arm_and_takeoff(self) -> None:
        from .mavlink_link import mavlink

        a, link, plan = self.a, self.link, self.plan
        self.enter("arm", "mode and arming")
        prof = link.profile
        if prof.takeoff_in_offboard_only and not link.mode_is_offboard():  # ArduCopter: takeoff in GUIDED
            self._command(prof.offboard_mode, mavlink.MAV_CMD_DO_SET_MODE, prof.set_mode_params(prof.offboard_mode))
            self._confirm(link.mode_is_offboard, prof.offboard_mode)
        if not link.tel.armed:
            self._command("arm", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,))
            self._confirm(lambda: link.tel.armed, "arming")
        a.event(EventCode.ARMED, "armed (confirmed by HEARTBEAT)")
        h = plan.height_m
        self.enter("takeoff", f"climbing to {h:.2f} m above home")
        home_alt = link.tel.home[2]
        alt = home_alt + h if prof.takeoff_alt_amsl else h  # PX4: AMSL; ArduCopter: above home
        self._command("takeoff", CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, alt))
        t0 = time.monotonic()
        tol = max(0.3, 0.05 * h)
        while not (self.height() >= h - tol):
            if time.monotonic() - t0 > plan.takeoff_timeout_s:
                raise FlightFailure(f"takeoff: {self.height():.2f} of {h:.2f} m after {plan.takeoff_timeout_s:g} s")
            if not link.tel.armed and time.monotonic() - t0 > 2.0:
                raise FlightFailure("takeoff: the vehicle disarmed")
            self._wait(0.1)
        self.take_control()

    def take_control(self) -> None:
        """Hold setpoints, then OFFBOARD / GUIDED (PX4 needs the stream before the switch).
        PX4 multirotor: from here on the setpoints carry the integrated position (setpoints.py)."""
        a, link = self.a, self.link
        if link.profile.position_feedforward and a.opts.mode == "multirotor" and a.opts.px4_position_setpoints:
            from .setpoints import PositionIntegrator

            a.stream.position_target = PositionIntegrator()
            a.stream.position_target.reset(link.tel.p_ned)
        self._wait(a.opts.hold_before_mode_s, hold=True)
        if not link.mode_is_offboard():
            self._command("mode", 176, link.profile.set_mode_params(link.profile.offboard_mode), hold=True)
            self._confirm(link.mode_is_offboard, "mode", hold=True)
        a.event(EventCode.MODE_CHANGE, f"mode {link.mode_name()} confirmed at {self.height():.2f} m")

    def _confirm(self, pred, what: str, hold: bool = False, timeout_s: float = 5.0) -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            if self.link.tel.t_heartbeat >= t0 and pred():
                return
            self._wait(0.05, hold=hold)
        raise FlightFailure(f"{what} not confirmed by HEARTBEAT")

    def wait_swarm(self) -> None:
        plan = self.plan
        self.enter("wait_swarm", f"holding until {plan.quorum} of {self.a.core.tab.n} vehicles are airborne")
        t0 = time.monotonic()
        n = self.a.core.tab.n
        while self._count() < plan.quorum:
            failed = len(failed_peers(self.a.peer_states, self.a.i))
            if n - failed < plan.quorum:
                raise FlightFailure(f"quorum {plan.quorum} out of reach: {failed} of {n} vehicles failed")
            if time.monotonic() - t0 > plan.wait_timeout_s:
                raise FlightFailure(f"only {self._count()} of {plan.quorum} vehicles ready after {plan.wait_timeout_s:g} s")
            self.check()
            self._wait(0.05, hold=True)

    def check(self) -> None:
        """Called every control-loop iteration: a lost estimate in the air ends the formation;
        peers that report FLIGHT_FAILED or HEARTBEAT_LOST leave this vehicle's formation (their
        edges drop: the law goes on with the others)."""
        self._update_flags()
        self._drop_failed_peers()
        self.checks.check_estimate()

    def _drop_failed_peers(self) -> None:
        core = self.a.core
        out = failed_peers(self.a.peer_states, self.a.i)
        if out != core.out_of_formation:
            core.out_of_formation = out
            self.a.event(EventCode.GENERIC, f"formation without vehicle(s) {sorted(out)}: they failed or were lost",
                         Level.WARNING)

    def finish(self) -> int:
        """After the formation, a stop request or a failure: land (or hold), confirm disarmed."""
        a, link = self.a, self.link
        try:
            climbing = self.phase == "takeoff" and link.tel.armed  # stopped before it counts as airborne
            if (self.airborne() or climbing) and (self.plan.land_at_end or self.failed):
                self.land()
            elif not self.airborne() and link.tel.armed and (self.failed or self.plan.land_at_end):
                try:
                    link.arm(False)
                except Exception:
                    pass
            if self.failed:  # report until the mission is stopped
                while True:
                    self._wait(0.1)
        except Stopped:
            pass
        return 1 if self.failed else 0

    def land(self) -> None:
        from .mavlink_link import LinkError, mavlink

        link, plan = self.link, self.plan
        self.enter("landing", f"from {self.height():.2f} m")
        ok = False
        for cmd, params in ((CMD_NAV_LAND, (0.0, 0.0, 0.0, math.nan, 0.0, 0.0, 0.0)),
                            (mavlink.MAV_CMD_DO_SET_MODE, link.profile.set_mode_params(link.profile.land_mode))):
            try:
                ok = link.command_long(cmd, params) == mavlink.MAV_RESULT_ACCEPTED
            except LinkError:
                ok = False
            if ok:
                break
        if not ok:
            self.a.event(EventCode.FLIGHT_FAILED, "landing: land command refused; holding", Level.ERROR)
            self.failed = self.failed or "land refused"
            return
        t0 = time.monotonic()
        while link.tel.armed or self.airborne():
            if time.monotonic() - t0 > plan.land_timeout_s:
                self.a.event(EventCode.FLIGHT_FAILED, f"landing: still {'armed' if link.tel.armed else 'airborne'} "
                                                      f"after {plan.land_timeout_s:g} s", Level.ERROR)
                self.failed = self.failed or "land timeout"
                return
            self._wait(0.1, stop_ok=True)
        self.enter("landed", f"landed and disarmed after {time.monotonic() - t0:.1f} s")
        self._update_flags()
        self._publish(force=True)
