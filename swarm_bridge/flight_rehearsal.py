"""A whole flight of real autopilots (or of vehicles already running), run like a rehearsal.

`FlightRehearsal` is the `Rehearsal` (hub, recorder, one agent process per vehicle, monitor,
live table, summary) with, in place of the stub SITL and its truth-fed sensors, these parts:

- the vehicles: N autopilot SITL processes (`swarm_bridge.autopilot_sitl`: ArduCopter, PX4 SIH, or
  a mix, one per vehicle at its home below its [initial] position about the shared origin) for
  `rehearse --sitl-binary`; the MAVLink URLs of vehicles already running for `fly`; or the stub
  playing PX4 or ArduPilot (`stub=True`: `rehearse` of a `[mission] takeoff = true` scenario)
  the way a real autopilot runs: on the ground, disarmed, each vehicle's local frame about its
  own home, its truth-fed sensors and its Clock off (`swarm-sitl --on-ground --local-frame home
  --no-sensors --no-clock`), so every measurement comes from its MAVLink telemetry
  (`vehicles`: swarm_bridge.flight_vehicles.FlightVehicles);
- the ground-station sensors (`swarm-bridge sensors`, its argv `ChildArgs.sensors`): every
  vehicle's pose from its own telemetry in one NED frame about the shared origin, Camera/Range on
  the bus, and the Clock;
- agents flying the whole mission (`swarm-bridge agent --flight --origin ...`, swarm_bridge.flight);
- how each vehicle's flight went, and the flight's summary keys and exit code (`status`:
  swarm_bridge.flight_status.FlightStatus, `flight_exit_code`).

Sequence: vehicles, sensors, agents (each: preflight, arm, takeoff, wait for the swarm); the
monitor's rows start when [mission] quorum agents (default all) fly the formation (States outside
the formation phase are recorded, not measured); `duration` sim seconds later the stop path asks
every agent to land (SIGINT) and waits up to [mission] land_timeout_s for it, then stops the
sensors and the autopilots. The summary adds `landed` (every vehicle's last State LANDED and
disarmed), the per-phase wall times (`phase_times_s`: the slowest vehicle's, per phase) and the
CPU per vehicle of each autopilot and of the agents; convergence is judged against [mission]
tolerance, on the vehicles that fly the formation.

Faults: a vehicle that fails (FLIGHT_FAILED: a command refused, a phase timeout, its estimate
lost, measurements stale too long) or is lost (its HEARTBEAT: HEARTBEAT_LOST, agent exit 3; its
autopilot process gone) leaves the formation's metrics at once (`MonitorCore.exclude`) and is
listed in `flight_failed` / `vehicles_lost`; the others go on. The run waits for the agents that
can still fly, and fails (RehearsalError) only when fewer than the quorum can. Exit codes
(`flight_exit_code`): 0 a clean flight; 3 completed with faults (the vehicles that flew
converged and every vehicle not lost is on the ground, disarmed, but a vehicle failed or was lost
or a failsafe fired); 1 the flight failed.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from controllers.geodesy import Geodetic
from swarm_bridge import procs
from swarm_bridge.bus import schema as S
from swarm_bridge.rehearsal import Rehearsal, RehearsalConfig, RehearsalError

from .autopilot_sitl import DEFAULT_ORIGIN
from .errors import UserError
from .flight import takeoff_heights
from .flight_status import EXIT_DEGRADED, FlightStatus, flight_exit_code, fly_ok
from .flight_vehicles import FlightVehicles, cpu_per_vehicle
from .rehearsal_argv import origin_text

__all__ = ["FlightRehearsal", "SENSORS_READY", "fly_ok", "flight_exit_code", "EXIT_DEGRADED"]

SENSORS_READY = "swarm-bridge sensors: ready"


class FlightRehearsal(Rehearsal):
    """kinds: autopilot per vehicle; binaries: kind -> SITL build (launch them) or urls: agent i ->
    MAVLink URL of a running vehicle and sensor_urls: its second link (fly); stub: the stub plays
    cfg.autopilot. origin: the shared origin (None: found before start, or the default)."""

    def __init__(self, cfg: RehearsalConfig, kinds: list[str] | None = None, binaries: dict | None = None,
                 urls: dict[int, str] | None = None, sensor_urls: dict[int, str] | None = None,
                 origin: Geodetic | None = None, stop_event=None, sensors_argv_prefix: list[str] | None = None,
                 stub: bool = False, px4_gnss: str = "sih"):
        if cfg.agents_per_process != 1:
            raise UserError("--agents-per-process: a whole flight runs one agent per process")
        super().__init__(dataclasses.replace(cfg, autopilot=(kinds or [cfg.autopilot])[0]), stop_event=stop_event)
        sc = self.scenario
        try:
            takeoff_heights(sc)
        except ValueError as e:
            raise UserError(str(e)) from None
        kinds = list(kinds or ([self.cfg.autopilot] * sc.n if stub else []))
        self.vehicles = FlightVehicles(sc, kinds, binaries, urls, sensor_urls, stub=stub, px4_rtk=px4_gnss == "rtk")
        self.status = FlightStatus(sc.n, self.events, self.last_state, self.vehicles.lost)
        self.origin = origin
        self.sensors_argv_prefix = sensors_argv_prefix
        self.agents.argv = lambda i: self.args.flight_agent(i, self.mavlink_url(i), self.origin)
        m = sc.mission
        self.tolerance = m.tolerance
        self.agent_grace = m.land_timeout_s + 10.0  # the agents land on the stop request
        self.flight_timeout = m.preflight_timeout_s + m.takeoff_timeout_s + m.wait_timeout_s + 30.0
        self.cpu: dict[str, Any] = {}

    def mavlink_url(self, i: int) -> str:
        return self.vehicles.agent_url(i)

    def sensors_url(self, i: int) -> str:
        """The ground-station sensors' own link to vehicle i."""
        return self.vehicles.sensors_url(i)

    def start_agents(self) -> None:
        """The vehicles, the ground-station sensors, then every agent; each agent is ready once it
        flies the formation (or the run goes on without the vehicles that failed, down to the
        [mission] quorum)."""
        sc = self.scenario
        try:
            if self.origin is None:
                if self.vehicles.urls is not None:
                    raise UserError("fly: the shared origin is found from the vehicles (swarm_bridge.commands.fly)")
                self.origin = DEFAULT_ORIGIN
            self.vehicles.start(self.sup, self.args, self.origin, self.base_port, self.run_dir, self.cfg.ready_timeout,
                                lambda text: self.emit(S.Level.INFO, S.EventCode.STARTED, text))
            self.sup.start("sensors", self.args.sensors([self.sensors_url(i) for i in range(sc.n)], self.origin,
                                                        self.sensors_argv_prefix),
                           ready=SENSORS_READY, ready_timeout=self.cfg.ready_timeout)
            for i in range(sc.n):
                self.agents.start(i, wait=False)
            self.agents.wait_alive(self.hub, self.run_id, list(range(sc.n)), self.cfg.ready_timeout,
                                   self.stop_event.is_set)

            def idle() -> bool:
                self.monitor.pump(0.0)
                self.status.check_quorum(sc.mission.quorum or sc.n)
                self.sup.check(["sensors", "recorder", *self.vehicles.watch()])
                return self.stop_event.is_set()

            if not self.agents.wait_flying(self.flight_timeout, self.status.failed, idle):
                self.interrupted = True
        except procs.ChildError as e:
            self.error = str(e)
            raise RehearsalError(str(e)) from None

    def _note_dead(self, c: procs.Child) -> None:
        """A vehicle's autopilot or agent died: it leaves the formation's metrics at once."""
        super()._note_dead(c)
        for prefix in ("ap", "agent"):
            if c.name.startswith(prefix) and c.name[len(prefix):].isdigit():
                i = int(c.name[len(prefix):])
                if self.core.exclude(i):
                    self.emit(S.Level.ERROR, S.EventCode.FLIGHT_FAILED,
                              f"vehicle {i} out of the formation: {c.name} exited with code {c.poll()}")

    def stop(self) -> None:
        """The CPU per vehicle while everything still runs, then the rehearsal's stop path (the
        agents land within the flight's grace), then the autopilots."""
        if self._stopped:
            return
        if self.sup is not None:
            self.cpu = cpu_per_vehicle(self.sup.children, self.vehicles.kinds)
        try:
            super().stop()
        finally:
            self.vehicles.close()

    def summary(self) -> dict[str, Any]:
        out = super().summary()
        out.update(self.status.summary(self.core, self.tolerance, self.error))
        out["autopilot"] = self.vehicles.label()
        out["cpu_per_vehicle"] = dict(self.cpu)
        if self.origin is not None:
            out["origin"] = origin_text(self.origin)
        if self.vehicles.instances() is not None:
            out["instances"] = self.vehicles.instances()
        return out


def stub_flight_from_args(cfg: RehearsalConfig, stop_event) -> FlightRehearsal | None:
    """`rehearse` of a `[mission] takeoff = true` scenario without --sitl-binary: the whole flight
    against the stub playing cfg.autopilot through telemetry (FlightRehearsal(stub=True)); None
    for an in-air start (today's rehearsal)."""
    from controllers.scenario import load_scenario

    if not load_scenario(cfg.scenario).mission.takeoff:
        return None
    if cfg.airframe != "multirotor":
        raise UserError("[mission] takeoff: the whole flight (takeoff and landing) needs --airframe multirotor")
    if cfg.speedup != 1.0:
        raise UserError("--speedup: a whole flight runs in real time (its phase timeouts are wall seconds)")
    return FlightRehearsal(cfg, stub=True, stop_event=stop_event)


def flight_rehearsal_from_args(cfg: RehearsalConfig, autopilot: str, sitl_binaries: list[str], stop_event,
                               px4_gnss: str = "sih") -> FlightRehearsal:
    """`rehearse --sitl-binary`: the FlightRehearsal of real autopilot SITL processes."""
    from controllers.scenario import load_scenario

    from .autopilot_sitl import parse_autopilots, resolve_binaries

    n = load_scenario(cfg.scenario).n
    kinds = parse_autopilots(autopilot, n)
    if cfg.airframe != "multirotor":
        raise UserError("--sitl-binary: ArduCopter and PX4 SIH are multirotors: use --airframe multirotor")
    if cfg.speedup != 1.0:
        raise UserError("--speedup: real autopilot SITL runs in real time (speedup 1)")
    return FlightRehearsal(cfg, kinds=kinds, binaries=resolve_binaries(sitl_binaries, kinds), stop_event=stop_event,
                           px4_gnss=px4_gnss)
