"""A whole flight of real autopilots (or of vehicles already running), run like a rehearsal.

`FlightRehearsal` is the `Rehearsal` (hub, recorder, one agent process per vehicle, monitor,
live table, summary) with, in place of the stub SITL and its truth-fed sensors:

- the vehicles: N autopilot SITL processes (`swarm_bridge.autopilot_sitl`: ArduCopter, PX4 SIH, or
  a mix, one per vehicle at its home below its [initial] position about the shared origin) for
  `rehearse --sitl-binary`; the MAVLink URLs of vehicles already running for `fly`; or the stub
  playing PX4 or ArduPilot (`stub=True`: `rehearse` of a `[mission] takeoff = true` scenario)
  the way a real autopilot runs: on the ground, disarmed, each vehicle's local frame about its
  own home, its truth-fed sensors and its Clock off (`swarm-sitl --on-ground --local-frame home
  --no-sensors --no-clock`), so every measurement comes from its MAVLink telemetry;
- the ground-station sensors (`swarm-bridge sensors`): every vehicle's pose from its own
  telemetry in one NED frame about the shared origin, Camera/Range on the bus, and the Clock;
- agents flying the whole mission (`swarm-bridge agent --flight --origin ...`, swarm_bridge.flight).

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
import json
import math
import time

from typing import Any

import numpy as np

from controllers.geodesy import Geodetic
from swarm_bridge import procs
from swarm_bridge.bus import schema as S
from swarm_bridge.monitor import summarize_rows
from swarm_bridge.rehearsal import SITL_READY, Rehearsal, RehearsalConfig, RehearsalError, agent_ready_line, child_argv

from .agent import EXIT_HEARTBEAT_LOST
from .autopilot_sitl import DEFAULT_ORIGIN, AutopilotFleet, cpu_seconds, homes_from_scenario
from .errors import UserError
from .flight import PHASES, takeoff_heights

__all__ = ["FlightRehearsal", "SENSORS_READY", "fly_ok", "flight_exit_code", "EXIT_DEGRADED"]

EXIT_DEGRADED = 3  # the mission completed without some vehicles, or after a failsafe

SENSORS_READY = "swarm-bridge sensors: ready"
_PHASE_OF_CODE = {int(getattr(S.EventCode, "PHASE_" + p.upper())): p for p in PHASES}


class FlightRehearsal(Rehearsal):
    """kinds: autopilot per vehicle; binaries: kind -> SITL build (launch them) or urls: agent i ->
    MAVLink URL of a running vehicle and sensor_urls: its second link (fly)."""

    def __init__(self, cfg: RehearsalConfig, kinds: list[str] | None = None, binaries: dict | None = None,
                 urls: dict[int, str] | None = None, sensor_urls: dict[int, str] | None = None,
                 origin: Geodetic | None = None, stop_event=None, sensors_argv_prefix: list[str] | None = None,
                 stub: bool = False):
        super().__init__(dataclasses.replace(cfg, autopilot=(kinds or [cfg.autopilot])[0]), stop_event=stop_event)
        sc = self.scenario
        try:
            takeoff_heights(sc)
        except ValueError as e:
            raise UserError(str(e)) from None
        self.stub = stub
        self.kinds = list(kinds or ([self.cfg.autopilot] * sc.n if stub else []))
        self.binaries = binaries or {}
        self.urls = urls
        self.sensor_urls = sensor_urls or {}
        if urls is not None and sorted(urls) != list(range(sc.n)):
            extra = sorted(set(urls) - set(range(sc.n)))
            if extra:
                raise UserError(f"--vehicle {extra[0]}: scenario {sc.name} has vehicles 0..{sc.n - 1}")
            missing = sorted(set(range(sc.n)) - set(urls))
            raise UserError(f"--vehicle: scenario {sc.name} has {sc.n} vehicles; none given for {missing[0]} "
                            f"(give --vehicle I=URL for I in 0..{sc.n - 1})")
        self.origin = origin
        self.fleet: AutopilotFleet | None = None
        self.sensors_argv_prefix = sensors_argv_prefix
        m = sc.mission
        self.flight_timeout = m.preflight_timeout_s + m.takeoff_timeout_s + m.wait_timeout_s + 30.0
        self.cpu: dict[str, Any] = {}
        self._t_sitl_start: float | None = None

    # ------------------------------------------------------------ processes
    def mavlink_url(self, i: int) -> str:
        if self.stub:
            return super().mavlink_url(i)
        return self.urls[i] if self.urls is not None else self.fleet.agent_url(i)

    def sensors_url(self, i: int) -> str:
        """The ground-station sensors' own link to vehicle i (the stub answers every client of a port)."""
        if self.stub:
            return super().mavlink_url(i)
        return self.sensor_urls[i] if self.urls is not None else self.fleet.sensors_url(i)

    def sitl_argv(self) -> list[str]:
        return [*super().sitl_argv(), "--on-ground", "--local-frame", "home", "--no-sensors", "--no-clock",
                f"--origin={self.origin_text()}"]

    def origin_text(self) -> str:
        o = self.origin
        return f"{o.lat_deg:.8f},{o.lon_deg:.8f},{o.alt_m:.3f}"

    def agent_argv(self, i: int) -> list[str]:
        return child_argv("swarm-bridge", "agent", "--scenario", self.scenario_arg, "--id", str(i),
                          "--mavlink", self.mavlink_url(i), *self._common_bus_args(f"agent-{i}"), "--mode", self.cfg.airframe,
                          "--flight", f"--origin={self.origin_text()}",
                          "--connect-timeout", repr(float(self.cfg.ready_timeout)), *self.cfg.extra_agent_args)

    def sensors_argv(self) -> list[str]:
        vehicles = []
        for i in range(self.scenario.n):
            vehicles += ["--vehicle", f"{i}={self.sensors_url(i)}"]
        prefix = self.sensors_argv_prefix or child_argv("swarm-bridge", "sensors")
        return [*prefix, self.scenario_arg, *vehicles, f"--origin={self.origin_text()}", *self._common_bus_args("sensors"),
                "--seed", str(self.cfg.seed)]

    def configure_vehicles(self, timeout: float = 5.0) -> None:
        return  # the vehicles keep their own parameters (a multirotor flight sets none on the stub either)

    def start_agents(self) -> None:
        sc = self.scenario
        try:
            if self.stub:
                if self.origin is None:
                    self.origin = DEFAULT_ORIGIN
                self.sup.start("sitl", self.sitl_argv(), ready=SITL_READY, ready_timeout=self.cfg.ready_timeout)
            elif self.urls is None:
                if self.origin is None:
                    self.origin = DEFAULT_ORIGIN
                self.fleet = AutopilotFleet(self.kinds, homes_from_scenario(sc, self.origin), self.binaries,
                                            self.run_dir, self.sup)
                self._t_sitl_start = time.monotonic()
                self.fleet.start()
                self.fleet.wait_ready(self.cfg.ready_timeout)
                self.emit(S.Level.INFO, S.EventCode.STARTED, "autopilots: " + ", ".join(
                    f"{i}:{k}#{self.fleet.instance(i)}" for i, k in enumerate(self.kinds)))
            elif self.origin is None:
                raise UserError("fly: the shared origin is found from the vehicles (swarm_bridge.commands.fly)")
            self.sup.start("sensors", self.sensors_argv(), ready=SENSORS_READY, ready_timeout=self.cfg.ready_timeout)
            for i in range(sc.n):
                self.start_agent(i, wait=False)
            self._wait_alive(list(range(sc.n)), self.cfg.ready_timeout)
            deadline = time.monotonic() + self.flight_timeout
            pending = set(range(sc.n))
            while pending:  # each agent is ready once it flies the formation
                self.pump(0.0)
                for i in sorted(pending):
                    child = self.sup.get(f"agent{i}")
                    try:
                        child.wait_ready(agent_ready_line(i), timeout=0.0)
                        pending.discard(i)
                    except procs.ChildError as e:
                        if child.poll() is not None:
                            raise procs.ChildError(e.name, e.problem, e.log_tail) from None
                failed = self._failed_agents()
                able = sc.n - len(failed)
                if able < (sc.mission.quorum or sc.n):
                    raise procs.ChildError(f"agent{min(failed)}", f"only {able} of {sc.n} vehicles can fly "
                                           f"([mission] quorum {sc.mission.quorum or sc.n}); failed: "
                                           f"{self._failure_text(min(failed))}", "")
                if pending <= failed:
                    break  # every vehicle that can fly does: the run goes on without the failed ones
                if time.monotonic() > deadline:
                    i = min(pending)
                    raise procs.ChildError(f"agent{i}", f"not flying the formation after {self.flight_timeout:g} s",
                                           self.sup.get(f"agent{i}").tail())
                self.sup.check(["sensors", "recorder", *(["sitl"] if self.stub else [])])
                if self.stop_event.is_set():
                    self.interrupted = True
                    return
                time.sleep(0.05)
        except procs.ChildError as e:
            self.error = str(e)
            raise RehearsalError(str(e)) from None

    def convergence_tolerance(self) -> float:
        return self.scenario.mission.tolerance

    def agent_stop_grace(self) -> float:
        return self.scenario.mission.land_timeout_s + 10.0

    def _failed_agents(self) -> set[int]:
        """Vehicles out of the mission: FLIGHT_FAILED or HEARTBEAT_LOST (an Event or their State),
        or their autopilot process gone."""
        out = {e.source for e in self.events
               if e.code in (S.EventCode.FLIGHT_FAILED, S.EventCode.HEARTBEAT_LOST) and e.source >= 0}
        out |= {i for i, st in self.last_state.items() if st.flags & (S.STATE_FLIGHT_FAILED | S.STATE_HEARTBEAT_LOST)}
        return out | self._lost_autopilots()

    def _lost_autopilots(self) -> set[int]:
        """Vehicles whose autopilot SITL process exited while the run was not stopping it."""
        if self.fleet is None:
            return set()
        return {i for i, c in enumerate(self.fleet.children) if not c.stopping and c.poll() is not None}

    def vehicles_lost(self) -> list[int]:
        """Vehicles whose HEARTBEAT was lost (their agent said so) or whose autopilot process died."""
        out = {e.source for e in self.events if e.code == S.EventCode.HEARTBEAT_LOST and e.source >= 0}
        out |= {i for i, st in self.last_state.items() if st.flags & S.STATE_HEARTBEAT_LOST}
        return sorted(out | self._lost_autopilots())

    def _failure_text(self, i: int) -> str:
        texts = [e.text for e in self.events if e.source == i
                 and e.code in (S.EventCode.FLIGHT_FAILED, S.EventCode.HEARTBEAT_LOST)]
        return f"vehicle {i}: {texts[0]}" if texts else f"vehicle {i}"

    def _note_dead(self, c) -> None:
        """A vehicle's autopilot or agent died: it leaves the formation's metrics at once."""
        super()._note_dead(c)
        for prefix in ("ap", "agent"):
            if c.name.startswith(prefix) and c.name[len(prefix):].isdigit():
                i = int(c.name[len(prefix):])
                if self.core.exclude(i):
                    self.emit(S.Level.ERROR, S.EventCode.FLIGHT_FAILED,
                              f"vehicle {i} out of the formation: {c.name} exited with code {c.poll()}")

    def stop(self) -> None:
        if self._stopped:
            return
        self._sample_cpu()
        try:
            super().stop()  # agents land (flight grace), the rest in reverse start order
        finally:
            if self.fleet is not None:
                self.fleet.close()

    def _sample_cpu(self) -> None:
        """CPU per vehicle (cores) of each autopilot and of the agents, over their lifetime so far."""
        if self.sup is None:
            return
        now = time.time()
        by: dict[str, list[float]] = {}
        for c in self.sup.children:
            if c.poll() is not None:
                continue
            if c.name.startswith("ap"):
                key = self.kinds[int(c.name[2:])]
            elif c.name.startswith("agent"):
                key = "agent"
            elif c.name == "sensors":
                key = "sensors"
            elif c.name == "sitl":
                key = "stub"  # one process for every vehicle
            else:
                continue
            cpu = cpu_seconds(c.pid)
            if math.isfinite(cpu) and now > c.started_wall:
                by.setdefault(key, []).append(cpu / (now - c.started_wall))
        self.cpu = {k: round(sum(v) / len(v), 4) for k, v in by.items()}

    # ------------------------------------------------------------ results
    def phase_times(self) -> dict[str, float]:
        """Per phase, the slowest vehicle's wall seconds in it (from the PHASE_* events)."""
        starts: dict[int, list[tuple[float, str]]] = {}
        for e in self.events:
            p = _PHASE_OF_CODE.get(int(e.code))
            if p is not None and e.source >= 0:
                starts.setdefault(e.source, []).append((e.t_wall, p))
        out: dict[str, float] = {}
        for seq in starts.values():
            seq.sort()
            for (t0, p), (t1, _) in zip(seq, seq[1:]):
                out[p] = max(out.get(p, 0.0), round(t1 - t0, 3))
        return out

    def landed(self) -> bool:
        n = self.scenario.n
        return len(self.landed_vehicles()) == n

    def landed_vehicles(self) -> list[int]:
        """Vehicles whose last State is LANDED and disarmed."""
        return sorted(i for i, st in self.last_state.items()
                      if st.flags & S.STATE_LANDED and not st.flags & (S.STATE_ARMED | S.STATE_AIRBORNE))

    def on_ground(self) -> list[int]:
        """Vehicles whose last State (its autopilot still heard) says disarmed and not airborne."""
        return sorted(i for i, st in self.last_state.items()
                      if not st.flags & (S.STATE_ARMED | S.STATE_AIRBORNE | S.STATE_HEARTBEAT_LOST))

    def summary(self) -> dict[str, Any]:
        out = super().summary()
        if self.core.rows:
            tol = self.scenario.mission.tolerance
            conv = summarize_rows(self.core, tolerance=tol)
            out["converged"] = bool(conv["converged"]) and not self.error
            out["time_to_converge"] = conv["time_to_converge"]
            out["tolerance"] = tol
            out["bearing_error_initial"] = float(self.core.rows[0].bearing_error)  # at the formation's start
        out["autopilot"] = (f"{self.kinds[0]} (stub)" if self.stub else ",".join(self.kinds)) if self.kinds \
            else "running vehicles"
        out["landed"] = self.landed()
        out["landed_vehicles"] = self.landed_vehicles()
        out["on_ground"] = self.on_ground()
        out["flight_failed"] = sorted(self._failed_agents())
        out["vehicles_lost"] = self.vehicles_lost()
        out["formation_vehicles"] = np.flatnonzero(self.core.members()).tolist()
        out["stale_ticks_by_agent"] = [int(self.last_state[i].stale) if i in self.last_state else 0
                                       for i in range(self.scenario.n)]
        sensors = self.sensors_counters()
        if sensors is not None:
            out["sensors"] = sensors
        out["phase_times_s"] = self.phase_times()
        out["cpu_per_vehicle"] = dict(self.cpu)
        if self.origin is not None:
            out["origin"] = self.origin_text()
        if self.fleet is not None:
            out["instances"] = [self.fleet.instance(i) for i in range(len(self.kinds))]
        return out


    def sensors_counters(self) -> dict | None:
        """The ground-station sensors' newest counters (their periodic and final 'counters' Event)."""
        for e in reversed(self.events):
            if e.source == S.SOURCE_SENSORS and e.text.startswith("counters "):
                try:
                    c = json.loads(e.text[len("counters "):])
                except ValueError:
                    return None
                return {k: c[k] for k in ("exposures", "measured", "stale", "extrapolated", "telemetry",
                                          "publish_errors", "rate_reasserts") if k in c}
        return None


def fly_ok(summary: dict) -> bool:
    """The exit status of a whole flight: converged, landed, no failsafe, no failed vehicle."""
    return bool(summary.get("converged")) and bool(summary.get("landed")) and not summary.get("failsafe_events") \
        and not summary.get("flight_failed")


def flight_exit_code(summary: dict) -> int:
    """0 a clean flight (fly_ok); EXIT_DEGRADED (3) the mission completed with faults: the
    vehicles that flew the formation converged, every vehicle not lost is on the ground and
    disarmed, no rehearsal error and no agent died other than of a lost vehicle (exit 3), but a
    vehicle failed or was lost or a failsafe fired; 1 otherwise (the flight failed)."""
    if fly_ok(summary) and not summary.get("dead_agents"):
        return 0
    n = int(summary.get("n") or 0)
    lost = set(summary.get("vehicles_lost") or ())
    on_ground = set(summary.get("on_ground") or ())
    crashed = any(code != EXIT_HEARTBEAT_LOST for code in (summary.get("dead_agents") or {}).values())
    if summary.get("converged") and not summary.get("error") and not crashed \
            and on_ground | lost >= set(range(n)) and summary.get("formation_vehicles"):
        return EXIT_DEGRADED
    return 1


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


def flight_rehearsal_from_args(cfg: RehearsalConfig, autopilot: str, sitl_binaries: list[str], stop_event) -> FlightRehearsal:
    """`rehearse --sitl-binary`: the FlightRehearsal of real autopilot SITL processes."""
    from controllers.scenario import load_scenario

    from .autopilot_sitl import parse_autopilots, resolve_binaries

    n = load_scenario(cfg.scenario).n
    kinds = parse_autopilots(autopilot, n)
    if cfg.airframe != "multirotor":
        raise UserError("--sitl-binary: ArduCopter and PX4 SIH are multirotors: use --airframe multirotor")
    if cfg.speedup != 1.0:
        raise UserError("--speedup: real autopilot SITL runs in real time (speedup 1)")
    return FlightRehearsal(cfg, kinds=kinds, binaries=resolve_binaries(sitl_binaries, kinds), stop_event=stop_event)
