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
`swarm-sitl: ready`), vehicle parameters (`vehicle_params`), then each agent is waited for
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

import contextlib
import dataclasses
import json
import math
import os
import sys
import tempfile
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

from controllers.scenario import load_scenario
from swarm_bridge import procs
from swarm_bridge.agent_hosts import ReadyLines, agent_groups, child_name
from swarm_bridge.bus import keys
from swarm_bridge.bus import schema as S
from swarm_bridge.bus.timegate import TimeGate
from swarm_bridge.errors import UserError
from swarm_bridge.monitor import LiveTable, MonitorCore, converged_for
from swarm_bridge.monitor_node import StateFeed

from .rehearsal_argv import RehearsalArgv
# the configuration, the children's start lines and log figures: importable from here as before
from .rehearsal_children import (  # noqa: F401
    RECORDER_READY, SITL_READY, _check_tcp_port_free, _file_scheme, agent_ready_line, child_argv,
    parse_recorder_counts, parse_sitl_stats, sitl_figures)
from .rehearsal_config import (  # noqa: F401
    AIRFRAMES, AUTOPILOTS, LAWS, ZENOH_RUNTIME_LEAN, RehearsalConfig, RehearsalError, dump_toml,
    scenario_toml)
from .rehearsal_monitoring import RehearsalMonitoring

__all__ = ["RehearsalConfig", "Rehearsal", "RehearsalError", "scenario_toml", "child_argv"]


@contextlib.contextmanager
def _zenoh_runtime(spec: str | None):
    """ZENOH_RUNTIME=spec while zenoh starts its runtime pools in this process (read once, at
    the first session), then the environment as it was, so children do not inherit it. An
    existing ZENOH_RUNTIME is left alone."""
    if spec is None or "ZENOH_RUNTIME" in os.environ:
        yield
        return
    os.environ["ZENOH_RUNTIME"] = spec
    try:
        yield
    finally:
        os.environ.pop("ZENOH_RUNTIME", None)


class Rehearsal(RehearsalArgv, RehearsalMonitoring, procs.StartStop):
    """One rehearsal's processes, hub and monitor. Use as a context manager (stop in __exit__)."""

    def __init__(self, cfg: RehearsalConfig, stop_event: threading.Event | None = None):
        if cfg.autopilot not in AUTOPILOTS:
            raise UserError(f"--autopilot {cfg.autopilot!r}: one of {', '.join(AUTOPILOTS)}")
        if cfg.airframe not in AIRFRAMES:
            raise UserError(f"--airframe {cfg.airframe!r}: one of {', '.join(AIRFRAMES)}")
        if cfg.law is not None and cfg.law not in LAWS:
            raise UserError(f"--law {cfg.law!r}: one of {', '.join(LAWS)}")
        if not (cfg.speedup > 0 and math.isfinite(cfg.speedup)):
            raise UserError(f"--speedup {cfg.speedup!r}: must be a positive number")
        if cfg.duration is not None and not (cfg.duration > 0 and math.isfinite(cfg.duration)):
            raise UserError(f"--duration {cfg.duration!r}: must be a positive number of sim seconds")
        if cfg.until_converged_s is not None and not (cfg.until_converged_s > 0 and math.isfinite(cfg.until_converged_s)):
            raise UserError(f"--until-converged {cfg.until_converged_s!r}: must be a positive number of sim seconds")
        from swarm_bridge.bus.security import AUTH_MODES

        if cfg.bus_auth not in AUTH_MODES:
            raise UserError(f"--bus-auth {cfg.bus_auth!r}: one of {', '.join(AUTH_MODES)}")
        if cfg.zenoh_config is not None:
            from swarm_bridge.bus.session import zenoh_config

            conf = zenoh_config(mode="router", config_file=cfg.zenoh_config)  # BusError (one line) before anything starts
            usrpwd = json.loads(conf.get_json("transport/auth/usrpwd"))
            if cfg.bus_auth == "none" and usrpwd.get("user") and not usrpwd.get("dictionary_file"):
                # the hub (a router) would refuse every client: nothing would flow
                raise UserError(f"--zenoh-config {cfg.zenoh_config}: transport/auth/usrpwd has a user but no "
                                "dictionary_file, so the hub could authenticate no client (add one, or use --bus-auth)")
        if cfg.record and cfg.rrd is not None:
            parent = Path(cfg.rrd).resolve().parent
            if not parent.is_dir() or not os.access(parent, os.W_OK):
                raise UserError(f"--rrd {cfg.rrd}: directory {parent} does not exist or is not writable")
        self.cfg = cfg
        self.stop_event = stop_event or threading.Event()
        self.scenario = load_scenario(cfg.scenario)
        if cfg.law is not None:
            self.scenario = self.scenario.with_overrides(
                control=dataclasses.replace(self.scenario.control, law=cfg.law))
        self.duration = float(cfg.duration if cfg.duration is not None else self.scenario.sim.duration)
        self.run_id = cfg.run_id or f"rh{os.getpid()}-{int(time.time() * 1000) % 100000000}"
        try:
            keys.check_run_id(self.run_id)
        except ValueError as e:
            raise UserError(f"--run-id: {e}") from None
        self._own_run_dir = cfg.run_dir is None
        if cfg.serve_port is not None:
            _check_tcp_port_free(cfg.serve_port, "--serve")
        if cfg.run_dir and (Path(cfg.run_dir).exists() and not Path(cfg.run_dir).is_dir()):
            raise UserError(f"--run-dir {cfg.run_dir}: exists and is not a directory")
        self.run_dir = Path(cfg.run_dir) if cfg.run_dir else Path(tempfile.mkdtemp(prefix="swarm-rehearse-"))
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise UserError(f"--run-dir {cfg.run_dir}: cannot create: {e.strerror or e}") from None
        if not os.access(self.run_dir, os.W_OK | os.X_OK):
            raise UserError(f"--run-dir {cfg.run_dir}: not writable")
        self.scenario_arg = self._scenario_file()
        # multirotor: the formation lives in R^3 x S^1 (level-frame bearings), as simulate --mode r3s1
        self.metrics_mode = "r3s1" if cfg.airframe == "multirotor" else "se3"
        self.core = MonitorCore(self.scenario, grid_dt=cfg.grid_dt, mode=self.metrics_mode,
                                quorum=self.scenario.mission.quorum)
        self.table = LiveTable(cfg.table_stream, period_s=cfg.table_period_s) if cfg.table_stream is not None else None
        self.sup: procs.Supervisor | None = None
        self.hub = None
        self.hub_endpoint: str | None = None
        self.creds = None  # RunCredentials of this run's bus (None: bus_auth "none")
        self._bus_configs: dict[str, str] = {}  # role -> its client config file
        self.recorder_zid: str | None = None  # its zenoh id, named by the hub's batching rule
        self.base_port: int | None = None
        self._subs: list = []
        self._pub_metrics = None
        self._pub_event = None
        self.events: list[S.Event] = []
        self.feed = StateFeed(self.core)  # States decoded at the hub (the monitor may skip pose-less ones)
        self.last_state: dict[int, S.State] = self.feed.last_state
        # (receipt wall time, agent, setpoints_sent, t_sim) and (state t_wall, loop_latency) per State (bench)
        # (benches only: cfg.keep_state_log; else empty, so the hub's memory stays flat over long runs)
        keep = 2_000_000 if cfg.keep_state_log else 0
        self.state_log: deque = deque(maxlen=keep)
        self.all_states: deque = deque(maxlen=keep)
        self._rejected_by_subs = 0  # schema rejections of the hub's subscribers, kept after they close
        self.agent_restarts = 0
        self.agent_groups = agent_groups(self.scenario.n, cfg.agents_per_process)
        self._group_of = {i: g for g in self.agent_groups for i in g}
        self._ready_lines = ReadyLines()
        self.dead_agents: dict[str, int | None] = {}  # agents that exited on their own (not restarted): exit code
        self._dead_seen: set[tuple[str, int]] = set()
        self.params_set: dict[str, float] = {}
        self.metrics_published = 0
        self.t_first_row: float | None = None
        self.t_sim_clock = -math.inf
        self._clock_gate = TimeGate(self.core.time_gate.max_jump_s, confirm=3, sources=False)
        self.wall_start = time.monotonic()
        self.wall_control_start: float | None = None
        self.stopped_codes: dict[str, int | None] = {}
        self.recorder_counts: dict[str, Any] | None = None
        self.error: str | None = None
        self.interrupted = False
        self.ended_converged = False  # --until-converged ended the run
        self._stopped = False

    # ------------------------------------------------------------ setup

    def _open_hub(self) -> None:
        from swarm_bridge.bus.session import BusError, batch_towards, make_zid, open_session

        overrides = {}
        if self.cfg.record and self.cfg.recorder_batched:
            self.recorder_zid = make_zid()
            overrides["qos/network"] = batch_towards([self.recorder_zid], f"{keys.prefix(self.run_id)}/**")
        scheme = "tcp"
        if self.cfg.bus_auth != "none":
            from swarm_bridge.bus import security

            hosts = [security.host_role(g) for g in self.agent_groups if len(g) > 1]
            self.creds = security.RunCredentials.make(self.run_dir / "bus", self.run_id,
                                                      security.roles(self.scenario.n) + hosts, auth=self.cfg.bus_auth)
            overrides.update(security.router_overrides(self.creds))
            scheme = self.creds.scheme
        elif self.cfg.zenoh_config is not None:
            scheme = _file_scheme(self.cfg.zenoh_config)
        last: Exception | None = None
        for _ in range(5):
            ep = scheme + procs.free_tcp_endpoint()[3:]
            try:
                with _zenoh_runtime(self.cfg.hub_zenoh_runtime):
                    self.hub = open_session(mode="router", listen=[ep], config_file=self.cfg.zenoh_config,
                                            fast_lease=True, overrides=overrides)
                self.hub_endpoint = ep
                break
            except BusError as e:  # the port was taken between probe and bind: try another
                last = e
        if self.hub is None:
            raise RehearsalError(f"cannot open the zenoh hub: {last}")
        # pull mode: zenoh queues the raw samples; the monitor loop (pump) decodes them in
        # batches, so the router's threads never wait for the GIL and no Python thread wakes
        # up per message
        from swarm_bridge.bus.session import BusSubscriber

        n = self.scenario.n
        for key in (keys.all_agents(self.run_id, "state"), keys.all_agents(self.run_id, "event"),
                    keys.source_event(self.run_id, "*"), keys.clock(self.run_id)):
            self._subs.append(BusSubscriber(self.hub, key, n=n, pull=True))
        from swarm_bridge.bus.session import declare_publisher

        self._pub_metrics = declare_publisher(self.hub, keys.metrics(self.run_id))
        self._pub_event = declare_publisher(self.hub, keys.source_event(self.run_id, "rehearsal"))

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
        self.sup = procs.Supervisor(self.run_dir, grace=self.cfg.stop_grace)
        try:
            self._open_hub()
            self.emit(S.Level.INFO, S.EventCode.STARTED,
                      f"rehearsal {self.scenario.name} n={self.scenario.n} hub={self.hub_endpoint} run={self.run_id}")
            if self.cfg.record:
                # niced: when the cores are saturated the flight (SITL, agents, hub) gets the CPU
                # first; the recorder lags and catches up (it queues, nothing is dropped)
                self.sup.start("recorder", self.recorder_argv(), ready=RECORDER_READY,
                               ready_timeout=self.cfg.ready_timeout, env=self.recorder_env() or None)
            self.base_port = procs.free_udp_block(self.scenario.n)
        except procs.ChildError as e:
            self.error = str(e)
            raise RehearsalError(str(e)) from None

    def _wait_alive(self, ids: list[int], timeout: float) -> None:
        """Wait for the liveliness tokens of agents `ids` (their bus sessions are open)."""
        from swarm_bridge.bus.session import LivelinessWatcher

        want = {keys.alive_agent(self.run_id, i) for i in ids}
        with LivelinessWatcher(self.hub, keys.alive_all(self.run_id)) as w:
            deadline = time.monotonic() + timeout
            while not want <= w.alive:
                if time.monotonic() > deadline:
                    missing = sorted(keys.agent_from_key(k) for k in want - w.alive)
                    c = self.agent(missing[0])
                    raise procs.ChildError(c.name, f"no bus liveliness token after {timeout:g} s", c.tail())
                for i in ids:
                    c = self.agent(i)
                    if c.poll() is not None:
                        raise procs.ChildError(c.name, f"exited with code {c.poll()} during start-up", c.tail())
                if self.stop_event.is_set():
                    return
                w.wait(lambda alive: want <= alive, 0.1)

    def start_agents(self) -> None:
        """Every agent process, then the SITL once all agents are on the bus, then wait for
        each agent's ready line (its control loop runs)."""
        n = self.scenario.n
        try:
            for g in self.agent_groups:
                self.start_agent(g[0], wait=False)
            self._wait_alive(list(range(n)), self.cfg.ready_timeout)
            self.sup.start("sitl", self.sitl_argv(), ready=SITL_READY, ready_timeout=self.cfg.ready_timeout)
            self.configure_vehicles()
            deadline = time.monotonic() + self.cfg.ready_timeout
            for i in range(n):
                child = self.agent(i)
                retries = self.cfg.agent_start_retries
                while True:  # keep the monitor pumping while agents come up
                    self.pump(0.0)
                    try:
                        if len(self._group_of[i]) > 1:
                            self._ready_lines.wait(child, i, timeout=0.05)
                        else:
                            child.wait_ready(agent_ready_line(i), timeout=0.05)
                        break
                    except procs.ChildError as e:
                        code = child.poll()
                        if code == 1 and retries > 0 and time.monotonic() < deadline:
                            # its lifecycle failed (mode or arming refused: a CPU stall at high speedup
                            # lets PX4's offboard timeout lapse): a fresh process tries again
                            retries -= 1
                            self.agent_restarts += 1
                            self.emit(S.Level.WARNING, S.EventCode.STARTED,
                                      f"{child.name} failed to start ({e.log_tail.splitlines()[-1] if e.log_tail else code}): restarting")
                            child = self.start_agent(i, wait=False)
                            continue
                        if code is not None or time.monotonic() > deadline:
                            raise procs.ChildError(e.name, e.problem if code is not None else
                                                   f"not ready after {self.cfg.ready_timeout:g} s", e.log_tail) from None
                    self.sup.check(["sitl", "recorder"])
                    if self.stop_event.is_set():
                        self.interrupted = True
                        return
        except procs.ChildError as e:
            self.error = str(e)
            raise RehearsalError(str(e)) from None

    def configure_vehicles(self, timeout: float = 5.0) -> None:
        """PARAM_SET `vehicle_params()` on every vehicle and wait for each PARAM_VALUE echo."""
        params = self.vehicle_params()
        if not params:
            return
        from swarm_bridge.mavlink_link import VehicleLink, mavlink

        n = self.scenario.n
        links = [VehicleLink(f"udpout:127.0.0.1:{self.base_port + i}", source_system=250) for i in range(n)]
        try:
            pending = {(i, name) for i in range(n) for name in params}
            deadline = time.monotonic() + timeout
            next_send = 0.0
            while pending:
                now = time.monotonic()
                if now > deadline:
                    i, name = sorted(pending)[0]
                    raise procs.ChildError("sitl", f"vehicle {i}: no PARAM_VALUE for {name} within {timeout:g} s")
                if now >= next_send:  # (re)send what is still unconfirmed
                    for i, name in pending:
                        links[i].conn.mav.param_set_send(i + 1, 1, name.encode(), float(params[name]),
                                                         mavlink.MAV_PARAM_TYPE_REAL32)
                    next_send = now + 0.5
                for i, link in enumerate(links):
                    while True:
                        m = link.conn.recv_match(type="PARAM_VALUE", blocking=False)
                        if m is None:
                            break
                        name = m.param_id.split("\x00", 1)[0] if isinstance(m.param_id, str) else m.param_id
                        if (i, name) in pending and abs(m.param_value - params[name]) < 1e-6:
                            pending.discard((i, name))
                time.sleep(0.01)
            self.params_set = dict(params)
            self.emit(S.Level.INFO, S.EventCode.GENERIC,
                      "vehicle parameters set: " + ", ".join(f"{k}={v:g}" for k, v in params.items()))
        finally:
            for link in links:
                link.close()

    def start_agent(self, i: int, wait: bool = True, timeout: float | None = None) -> procs.Child:
        """(Re)start the process of agent i (and of the agents hosted with it); wait for its
        ready line if `wait`."""
        ids = self._group_of[i]
        name = child_name(ids)
        ready = agent_ready_line(i) if wait and len(ids) == 1 else None
        self.dead_agents.pop(name, None)
        for c in self.sup.children:  # an exited predecessor is superseded, not "unexpected" any more
            if c.name == name and c.poll() is not None:
                c.stopping = True
        child = self.sup.start(name, self.agent_argv(i), ready=ready, ready_timeout=timeout or self.cfg.ready_timeout)
        if wait and len(ids) > 1:
            for j in ids:
                self._ready_lines.wait(child, j, timeout or self.cfg.ready_timeout)
        return child

    def agent(self, i: int) -> procs.Child:
        """The process running agent i (its own, or its host's)."""
        return self.sup.get(child_name(self._group_of[i]))

    # ------------------------------------------------------------ running

    def convergence_tolerance(self) -> float:
        """The max bearing error below which the formation counts as converged (--until-converged)."""
        return self.scenario.sim.tolerance

    def run(self, duration: float | None = None) -> None:
        """Monitor until `duration` sim seconds after the first row (or a stop request).

        A wall-clock guard (3x the expected wall time + 60 s) ends a run whose sim clock stalls.
        An agent that exits on its own is reported as an event and the run goes on; a SITL exit
        ends the run (RehearsalError after the stop path).
        """
        duration = self.duration if duration is None else duration
        wall_guard = time.monotonic() + 3.0 * duration / self.cfg.speedup + 60.0
        reported: set[str] = set()
        while not self.stop_event.is_set():
            self.pump(0.0)
            if self.t_first_row is not None and self.sim_elapsed() >= duration - 1e-9:
                break
            if self.cfg.until_converged_s is not None and converged_for(
                    self.core.rows, self.convergence_tolerance(), self.scenario.n,
                    1.5 * self.cfg.grid_dt) >= self.cfg.until_converged_s - 1e-9:
                self.ended_converged = True
                break
            for c in self.sup.exited_unexpectedly():
                if id(c) in reported:
                    continue
                reported.add(id(c))
                self._note_dead(c)
                if c.name in ("sitl", "recorder") or all(
                        not x.running for x in self.sup.children if x.name.startswith("agent")):
                    self.error = f"{c.name}: exited unexpectedly with code {c.poll()}\n{c.tail(15)}"
                    return
            if time.monotonic() > wall_guard:
                self.error = (f"sim clock stalled: {self.sim_elapsed():.1f} of {duration:g} sim s after "
                              f"{time.monotonic() - self.wall_start:.0f} s wall")
                return
            time.sleep(0.01)
        if self.stop_event.is_set():
            self.interrupted = True

    # ------------------------------------------------------------ stopping

    def _note_dead(self, c: procs.Child) -> None:
        """A child exited on its own: an error event, one line on stderr (also with --quiet), and
        (an agent) an entry in `dead_agents` until it is restarted."""
        if c.name in self.dead_agents or (c.name, c.pid) in self._dead_seen:
            return
        self._dead_seen.add((c.name, c.pid))
        self.emit(S.Level.ERROR, S.EventCode.STOPPED, f"{c.name} exited unexpectedly with code {c.poll()}")
        stream = self.table.stream if self.table is not None else sys.stderr
        print(f"rehearse: {c.name} exited unexpectedly with code {c.poll()}", file=stream, flush=True)
        if c.name.startswith("agent"):
            self.dead_agents[c.name] = c.poll()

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
                agents = [c for c in self.sup.children if c.name.startswith("agent")]
                self.emit(S.Level.INFO, S.EventCode.STOPPING, "stopping agents")
                self.stopped_codes.update(self.sup.stop(agents, grace=self.agent_stop_grace()))
                self.pump(0.0)
                self.stopped_codes.update(self.sup.stop([c for c in self.sup.children if c.name == "sitl"]))
                self.emit(S.Level.INFO, S.EventCode.STOPPED, "rehearsal stopped")
                time.sleep(0.2)  # let the last events reach the recorder before it stops
                self.pump(0.0)
                rec = [c for c in self.sup.children if c.name == "recorder"]
                self.stopped_codes.update(self.sup.stop(rec, grace=max(self.cfg.stop_grace, 120.0)))  # it drains its queue
                if rec:
                    self.recorder_counts = parse_recorder_counts(rec[-1].log_path)
                self.sup.stop_all()  # anything else, never leaves a child behind
        finally:
            self._rejected_by_subs = sum(s.rejected for s in self._subs)
            for s in self._subs:
                s.close()
            self._subs.clear()
            from swarm_bridge.bus.session import release

            release(self.hub)  # never raises: teardown reaches the end
            self.hub = None

