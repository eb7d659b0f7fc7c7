"""The rehearsal: bus hub + SITL world + one agent process per vehicle + recorder + monitor.

    with Rehearsal(RehearsalConfig("cube8", speedup=5)) as rh:   # starts everything
        rh.run()                                                 # monitor until the duration
    summary = rh.summary()                                       # after the stop path

Topology (one machine): this process hosts an in-process router-mode zenoh session (the hub) on a
free `tcp/127.0.0.1` port; `swarm-sitl`, every `swarm-bridge agent` and `swarm-bridge record`
connect to it as clients. Vehicle i of the SITL listens on UDP 127.0.0.1:(base+i); agent i talks
to it with `udpout:127.0.0.1:(base+i)`. Agents talk to each other only over zenoh.

Start order: recorder (so it sees everything), agents (started together; each waits for its
vehicle's HEARTBEAT), the SITL once every agent's liveliness token is on the bus (waits for
`swarm-sitl: ready`), vehicle parameters (`rehearsal_params`), then each agent is waited for
(`swarm-bridge agent <i>: ready`; a failed lifecycle is retried with a fresh process). Stop
order, on the normal end, on Ctrl-C / SIGTERM (the same path) and on errors: agents first
(SIGINT: each sends hold setpoints and exits), then the SITL, then the recorder last so it logs
the end. Every child runs in its own process group (swarm_bridge.procs) and is stopped in
`finally`; if this process dies without that path, the children stop themselves (`_BOOT`).

Time: `duration` is in sim seconds counted from the first monitor row, i.e. from the moment every
agent reports state (start-up time is not counted against the formation). The monitor's rows
carry absolute sim time, so time_to_converge in the summary is the SITL's sim clock.

Summary = controllers.metrics.summarize over exactly the Metrics rows published on
`sb/<run>/metrics` (what the recorder logs and review reads back), plus link figures.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from typing import Any

from controllers.scenario import load_scenario
from swarm_bridge import procs
from swarm_bridge.bus import keys
from swarm_bridge.bus import schema as S
from swarm_bridge.errors import UserError
from swarm_bridge.monitor import converged_for

from .rehearsal_agents import AgentProcesses
from .rehearsal_argv import ChildArgs, scenario_file, stub_url
# the configuration, the children's start lines and log figures: importable from here as before
from .rehearsal_children import (  # noqa: F401
    RECORDER_READY, SITL_READY, _check_tcp_port_free, _file_scheme, agent_ready_line, child_argv,
    parse_recorder_counts, parse_sitl_stats, sitl_figures)
from .rehearsal_config import (  # noqa: F401
    AIRFRAMES, AUTOPILOTS, LAWS, ZENOH_RUNTIME_LEAN, RehearsalConfig, RehearsalError, check_config, dump_toml,
    open_run_dir, scenario_toml, with_overrides)
from .rehearsal_hub import Hub, _zenoh_runtime  # noqa: F401
from .rehearsal_monitoring import RehearsalMonitor
from .rehearsal_params import set_vehicle_params, vehicle_params

__all__ = ["RehearsalConfig", "Rehearsal", "RehearsalError", "scenario_toml", "child_argv"]


class Rehearsal(procs.StartStop):
    """One rehearsal's processes, hub and monitor. Use as a context manager (stop in __exit__).

    Its parts: `args` (ChildArgs: every child's command line), `bus` (Hub: the router session, also `hub` while open),
    `monitor` (RehearsalMonitor: what the hub hears, measured), `agents` (AgentProcesses), and
    `sup`, the run's procs.Supervisor. The monitor's collections are reachable from here too
    (`core`, `events`, `last_state`, `state_log`, `all_states`)."""

    def __init__(self, cfg: RehearsalConfig, stop_event: threading.Event | None = None):
        check_config(cfg)
        self.cfg = cfg
        self.stop_event = stop_event or threading.Event()
        self.scenario = load_scenario(cfg.scenario)
        self.scenario = with_overrides(cfg, self.scenario)
        self.duration = float(cfg.duration if cfg.duration is not None else self.scenario.sim.duration)
        self.run_id = cfg.run_id or f"rh{os.getpid()}-{int(time.time() * 1000) % 100000000}"
        try:
            keys.check_run_id(self.run_id)
        except ValueError as e:
            raise UserError(f"--run-id: {e}") from None
        self.run_dir = open_run_dir(cfg)
        self.scenario_arg = scenario_file(cfg, self.scenario, self.run_dir)
        n = self.scenario.n
        self.args = ChildArgs(cfg, self.scenario, self.scenario_arg, self.run_id, self.run_dir)
        from swarm_bridge.bus import security

        roles = security.roles(n) + [security.host_role(g) for g in self.args.groups if len(g) > 1]
        self.bus = Hub(cfg, self.run_id, self.run_dir, n, roles, host_zids=list(self.args.host_zids.values()))
        # multirotor: the formation lives in R^3 x S^1 (level-frame bearings), as simulate --mode r3s1
        self.monitor = RehearsalMonitor(self.scenario, cfg, self.bus, "r3s1" if cfg.airframe == "multirotor" else "se3")
        self.agents = AgentProcesses(self.args.groups, lambda i: self.args.agent(i, self.mavlink_url), cfg.ready_timeout)
        m = self.monitor
        self.core, self.events, self.last_state = m.core, m.events, m.last_state
        self.state_log, self.all_states = m.state_log, m.all_states
        self.tolerance = self.scenario.sim.tolerance  # max bearing error of a converged formation
        self.agent_grace = self.args.agent_stop_grace()
        self.sup: procs.Supervisor | None = None
        self.hub = None  # the hub's zenoh session while it is open
        self.hub_endpoint: str | None = None
        self.creds = None
        self.base_port: int | None = None
        self.params_set: dict[str, float] = {}
        self.wall_start = time.monotonic()
        self.stopped_codes: dict[str, int | None] = {}
        self.recorder_counts: dict[str, Any] | None = None
        self.error: str | None = None
        self.interrupted = False
        self.ended_converged = False  # --until-converged ended the run
        self._dead_seen: set[tuple[str, int]] = set()
        self._stopped = False

    @property
    def t_first_row(self) -> float | None:
        """Sim time of the first monitor row (None before it): the start of the measured run."""
        return self.monitor.t_first_row

    def emit(self, level: int, code: int, text: str) -> None:
        """Publish a rehearsal Event (source -2)."""
        self.bus.emit(level, code, text, self.monitor.event_time())

    def mavlink_url(self, i: int) -> str:
        """Agent i's MAVLink connection string (the bench overrides it to put a tap in between)."""
        return stub_url(self.base_port, i)

    def agent(self, i: int) -> procs.Child:
        """The process running agent i (its own, or its host's)."""
        return self.agents.get(i)

    # ------------------------------------------------------------ setup

    def start(self) -> "Rehearsal":
        """Open the hub and start recorder, agents and SITL. RehearsalError on any failure."""
        self.start_world()
        self.start_agents()
        return self

    def start_world(self) -> None:
        """Hub, recorder, the vehicles' UDP ports; the SITL itself starts in `start_agents`.

        Agents start before the SITL: their imports and bus setup (the costly part of a start,
        n processes on few cores) happen while no sim clock runs, so the timing-sensitive
        lifecycle (hold stream -> OFFBOARD -> arm) later runs on an idle machine.
        """
        self.sup = self.agents.sup = procs.Supervisor(self.run_dir, grace=self.cfg.stop_grace)
        try:
            h = self.bus
            h.open()
            self.hub, self.hub_endpoint, self.creds = h.session, h.endpoint, h.creds
            self.args.hub_endpoint, self.args.creds, self.args.recorder_zid = h.endpoint, h.creds, h.recorder_zid
            self.emit(S.Level.INFO, S.EventCode.STARTED,
                      f"rehearsal {self.scenario.name} n={self.scenario.n} hub={self.hub_endpoint} run={self.run_id}")
            if self.cfg.record:
                # niced: when the cores are saturated the flight (SITL, agents, hub) gets the CPU
                # first; the recorder lags and catches up (it queues, nothing is dropped)
                self.sup.start("recorder", self.args.recorder(), ready=RECORDER_READY,
                               ready_timeout=self.cfg.ready_timeout, env=self.args.recorder_env(self.sup.env) or None)
            self.base_port = procs.free_udp_block(self.scenario.n)
        except procs.ChildError as e:
            self.error = str(e)
            raise RehearsalError(str(e)) from None

    def start_agents(self) -> None:
        """Every agent process, then the SITL once all agents are on the bus, the vehicles'
        parameters (`rehearsal_params`), then wait for each agent's ready line (its control
        loop runs)."""
        n = self.scenario.n
        try:
            for g in self.agents.groups:
                self.agents.start(g[0], wait=False)
            self.agents.wait_alive(self.hub, self.run_id, list(range(n)), self.cfg.ready_timeout, self.stop_event.is_set)
            self.sup.start("sitl", self.args.sitl(self.base_port), ready=SITL_READY, ready_timeout=self.cfg.ready_timeout)
            params = vehicle_params(self.cfg)
            set_vehicle_params([stub_url(self.base_port, i) for i in range(n)], params)
            self.params_set = dict(params)
            if params:
                self.emit(S.Level.INFO, S.EventCode.GENERIC,
                          "vehicle parameters set: " + ", ".join(f"{k}={v:g}" for k, v in params.items()))

            def idle() -> bool:  # keep the monitor pumping while agents come up
                self.monitor.pump(0.0)
                self.sup.check(["sitl", "recorder"])
                return self.stop_event.is_set()

            if not self.agents.wait_ready(self.cfg.agent_start_retries, idle,
                                          lambda text: self.emit(S.Level.WARNING, S.EventCode.STARTED, text)):
                self.interrupted = True
        except procs.ChildError as e:
            self.error = str(e)
            raise RehearsalError(str(e)) from None

    # ------------------------------------------------------------ running

    def run(self, duration: float | None = None) -> None:
        """Monitor until `duration` sim seconds after the first row (or a stop request).

        A wall-clock guard (3x the expected wall time + 60 s) ends a run whose sim clock stalls.
        An agent that exits on its own is reported as an event and the run goes on; a SITL exit
        ends the run (RehearsalError after the stop path).
        """
        duration = self.duration if duration is None else duration
        wall_guard = time.monotonic() + 3.0 * duration / self.cfg.speedup + 60.0
        reported: set[str] = set()
        m = self.monitor
        while not self.stop_event.is_set():
            m.pump(0.0)
            if m.t_first_row is not None and m.sim_elapsed() >= duration - 1e-9:
                break
            if self.cfg.until_converged_s is not None and converged_for(
                    m.core.rows, self.tolerance, self.scenario.n,
                    1.5 * self.cfg.grid_dt) >= self.cfg.until_converged_s - 1e-9:
                self.ended_converged = True
                break
            for c in self.sup.exited_unexpectedly():
                if id(c) in reported:
                    continue
                reported.add(id(c))
                self._note_dead(c)
                if c.name in ("sitl", "recorder") or all(not x.running for x in self.agents.children()):
                    self.error = f"{c.name}: exited unexpectedly with code {c.poll()}\n{c.tail(15)}"
                    return
            if time.monotonic() > wall_guard:
                self.error = (f"sim clock stalled: {m.sim_elapsed():.1f} of {duration:g} sim s after "
                              f"{time.monotonic() - self.wall_start:.0f} s wall")
                return
            time.sleep(0.01)
        if self.stop_event.is_set():
            self.interrupted = True

    def wait_until(self, predicate, timeout: float, poll: float = 0.01, watch: tuple[str, ...] = ("sitl",)) -> bool:
        """Pump the monitor until predicate() or `timeout` wall seconds; raise if a watched child died."""
        deadline = time.monotonic() + timeout
        while True:
            self.monitor.pump(0.0)
            if predicate():
                return True
            if self.stop_event.is_set() or time.monotonic() >= deadline:
                return False
            if watch:
                self.sup.check(watch)
            time.sleep(poll)

    # ------------------------------------------------------------ stopping

    def _note_dead(self, c: procs.Child) -> None:
        """A child exited on its own: an error event, one line on stderr (also with --quiet), and
        (an agent) an entry in `agents.dead` until it is restarted."""
        if c.name in self.agents.dead or (c.name, c.pid) in self._dead_seen:
            return
        self._dead_seen.add((c.name, c.pid))
        self.emit(S.Level.ERROR, S.EventCode.STOPPED, f"{c.name} exited unexpectedly with code {c.poll()}")
        stream = self.monitor.table.stream if self.monitor.table is not None else sys.stderr
        print(f"rehearse: {c.name} exited unexpectedly with code {c.poll()}", file=stream, flush=True)
        if c.name.startswith("agent"):
            self.agents.dead[c.name] = c.poll()

    def stop(self) -> None:
        """The one stop path: agents (hold) -> SITL -> recorder; then the hub. Idempotent."""
        if self._stopped:
            return
        self._stopped = True
        try:
            if self.sup is not None:
                for c in self.sup.exited_unexpectedly():  # died since the monitor last looked
                    if c.name.startswith("agent") and c is self.sup.get(c.name):
                        self._note_dead(c)
                self.emit(S.Level.INFO, S.EventCode.STOPPING, "stopping agents")
                self.stopped_codes.update(self.sup.stop(self.agents.children(), grace=self.agent_grace))
                self.monitor.pump(0.0)
                self.stopped_codes.update(self.sup.stop([c for c in self.sup.children if c.name == "sitl"]))
                self.emit(S.Level.INFO, S.EventCode.STOPPED, "rehearsal stopped")
                time.sleep(0.2)  # let the last events reach the recorder before it stops
                self.monitor.pump(0.0)
                rec = [c for c in self.sup.children if c.name == "recorder"]
                self.stopped_codes.update(self.sup.stop(rec, grace=max(self.cfg.stop_grace, 120.0)))  # it drains its queue
                if rec:
                    self.recorder_counts = parse_recorder_counts(rec[-1].log_path)
                self.sup.stop_all()  # anything else, never leaves a child behind
        finally:
            self.bus.close()  # never raises: teardown reaches the end
            self.hub = None

    # ------------------------------------------------------------ results

    def sitl_stats(self) -> dict[str, Any] | None:
        """The SITL's `--stats` figures from its log (None without a SITL)."""
        if self.sup is None:
            return None
        try:
            return parse_sitl_stats(self.sup.get("sitl").log_path)
        except KeyError:
            return None

    def summary(self) -> dict[str, Any]:
        """simulate's keys (over the published metrics series) + link figures + recorder counts."""
        out = self.monitor.summary()
        out["wall_time_s"] = round(time.monotonic() - self.wall_start, 3)
        out["scenario"] = self.scenario.name
        out["n"] = self.scenario.n
        out["law"] = self.scenario.control.law
        out["control_hz"] = self.scenario.control.rate_hz
        out["camera_hz"] = self.scenario.sensors.rate_hz
        out["autopilot"] = self.cfg.autopilot
        out["airframe"] = self.cfg.airframe
        out["speedup"] = self.cfg.speedup
        out["ended_converged"] = self.ended_converged
        out["agent_restarts"] = self.agents.restarts
        out["vehicle_params"] = dict(self.params_set)
        if self.recorder_counts is not None:
            out.update({f"recorder_{k}": v for k, v in self.recorder_counts.items()})
        out.update(sitl_figures(self.sitl_stats()))
        if self.cfg.record:
            out["rrd"] = str(self.args.rrd_path)
        out["run_dir"] = str(self.run_dir)
        out["exit_codes"] = dict(self.stopped_codes)
        out["dead_agents"] = {k: self.agents.dead[k] for k in sorted(self.agents.dead)}
        out["agent_loss_allowed"] = bool(self.scenario.sim.allow_agent_loss)
        out["interrupted"] = self.interrupted
        if self.error:
            out["error"] = self.error.splitlines()[0]
            out["converged"] = False
        return out
