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
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Callable

from controllers.scenario import Scenario, load_scenario
from swarm_bridge import autopilot_profiles, procs
from swarm_bridge.agent_hosts import ReadyLines, agent_groups, child_name
from swarm_bridge.bus import keys
from swarm_bridge.bus import schema as S
from swarm_bridge.bus.timegate import JUMP, TimeGate
from swarm_bridge.errors import UserError
from swarm_bridge.monitor import (LiveTable, MonitorCore, converged_for, metrics_message,
                                  summarize_rows)
from swarm_bridge.monitor_node import StateFeed

__all__ = ["RehearsalConfig", "Rehearsal", "RehearsalError", "scenario_toml", "child_argv"]

AUTOPILOTS = autopilot_profiles.NAMES
AIRFRAMES = ("rigid-body", "multirotor")
LAWS = ("gradient", "bearing_only", "paper_literal")

SITL_READY = "swarm-sitl: ready"
RECORDER_READY = "swarm-bridge record: ready"


def agent_ready_line(i: int) -> str:
    return f"swarm-bridge agent {i}: ready"


class RehearsalError(RuntimeError):
    """The rehearsal could not run (a child failed to start, the SITL died, ...). One message,
    possibly followed by the failing child's log tail."""


ZENOH_RUNTIME_LEAN = ("(rx: (worker_threads: 1), tx: (worker_threads: 1), app: (worker_threads: 1), "
                      "acc: (handover: app), net: (handover: app))")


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


@dataclass
class RehearsalConfig:
    """Everything `swarm-bridge rehearse` takes. duration None = the scenario's [sim] duration."""

    scenario: str = "cube8"
    duration: float | None = None
    until_converged_s: float | None = None  # end once converged (every agent reporting) for this many sim s
    speedup: float = 1.0
    rrd: str | None = None
    record: bool = True
    viewer: bool = False  # recorder: also spawn a rerun viewer (where a display exists)
    serve_port: int | None = None  # recorder: also serve gRPC on 127.0.0.1:PORT for a viewer
    autopilot: str = "px4"
    airframe: str = "rigid-body"
    law: str | None = None
    run_dir: str | None = None
    run_id: str | None = None
    seed: int = 0
    grid_dt: float = 0.1
    ready_timeout: float = 60.0
    stop_grace: float = 5.0
    scale_offboard_timeout: bool = True  # PX4 COM_OF_LOSS_T = speedup / 2 above speedup 2 (see vehicle_params)
    sitl_max_catchup_s: float | None = 0.1  # SITL --max-catchup: slip instead of bursting sim time
    # SITL --clock-hz: agents extrapolate sim time between Clocks (for at most 1.5 of their
    # periods) to pace their control slots, so 10 Hz is enough and saves every agent 40
    # messages per sim second against one Clock per slot.
    sitl_clock_hz: float = 10.0
    recorder_nice: int = 10  # os.nice() increment of the recorder process (0: same priority)
    # ZENOH_RUNTIME of the hub (this process) and of the recorder: one worker thread per pool,
    # accept/net work handed over to app (~15 % less CPU per message; a full hand-over deadlocks).
    # None: zenoh's defaults. An explicit ZENOH_RUNTIME in the environment always wins.
    hub_zenoh_runtime: str | None = ZENOH_RUNTIME_LEAN
    recorder_zenoh_runtime: str | None = ZENOH_RUNTIME_LEAN
    # the hub forwards to the recorder without the express flag (batched: fewer frames, less CPU
    # on both sides per message; the recorder needs throughput, not latency). Agents unaffected.
    recorder_batched: bool = True
    agent_start_retries: int = 2  # restarts of an agent whose lifecycle failed (exit 1 before ready)
    agents_per_process: int = 1  # k agents hosted per process (swarm_bridge.agent_hosts); 1: one per vehicle
    table_stream: Any = None  # None: no live table; else a text stream
    table_period_s: float = 0.5
    extra_agent_args: tuple[str, ...] = ()
    # bus security (swarm_bridge.bus.security): "mtls" (default: a per-run CA, one certificate
    # per process, access control per role), "usrpwd" (per-process passwords + the same access
    # control, plain tcp), "none" (zenoh_config's own settings, or an open bus)
    bus_auth: str = "mtls"
    zenoh_config: str | None = None  # a zenoh json5 file every session starts from (hub: router, children: client)
    keep_state_log: bool = False  # keep every State's receipt in state_log / all_states (benches)
    extra_sitl_args: tuple[str, ...] = ()


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dump_toml(doc: dict) -> str:
    """A scenario dict (scalars at the top, one level of tables of scalars/arrays) as TOML text."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in doc.items() if not isinstance(v, dict)]
    for k, v in doc.items():
        if isinstance(v, dict):
            lines.append(f"\n[{k}]")
            lines += [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"


def scenario_toml(scn: Scenario) -> str:
    """The TOML text the scenario was loaded from."""
    if scn.source.startswith("<builtin "):
        name = scn.source[len("<builtin "):-1]
        return (resources.files("controllers") / "scenarios" / f"{name}.toml").read_text()
    return Path(scn.source).read_text()


# Children run in their own sessions (so a terminal's Ctrl-C reaches only the rehearsal, which
# stops them in order); if the rehearsal itself dies without its stop path (SIGKILL, crash), a
# watcher thread in each child sees its parent change and sends the child SIGTERM: its own clean
# stop path runs, nothing is orphaned.
_BOOT = """\
import os, signal, sys, threading, time
if os.environ.get("SWARM_BRIDGE_NICE"):
    os.nice(int(os.environ["SWARM_BRIDGE_NICE"]))
_parent = os.getppid()
def _watch_parent():
    while True:
        time.sleep(0.5)
        if os.getppid() != _parent:
            os.kill(os.getpid(), signal.SIGTERM)
            return
threading.Thread(target=_watch_parent, name="parent-watch", daemon=True).start()
from {module} import main
sys.exit(main(sys.argv[1:]))
"""


def child_argv(program: str, *args: str) -> list[str]:
    """argv running a console script's entry point with this interpreter (no PATH lookup), with a
    parent-death watcher (see _BOOT)."""
    modules = {"swarm-sitl": "sitl.cli", "swarm-bridge": "swarm_bridge.cli"}
    if program not in modules:
        raise ValueError(program)
    return [sys.executable, "-c", _BOOT.format(module=modules[program]), *args]


def _check_tcp_port_free(port: int, flag: str) -> None:
    """UserError unless 127.0.0.1:port (TCP) can be bound now (checked before any child starts)."""
    import socket

    if not 0 < port < 65536:
        raise UserError(f"{flag} {port}: port must be 1..65535")
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as a server binds: TIME_WAIT is free
    try:
        s.bind(("127.0.0.1", port))
    except OSError as e:
        raise UserError(f"{flag} {port}: cannot listen on 127.0.0.1:{port}: {e.strerror or e}") from None
    finally:
        s.close()


class Rehearsal:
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

    def _scenario_file(self) -> str:
        """The scenario argument for children: as given, or a TOML with the overrides applied."""
        if self.cfg.law is None:
            return self.cfg.scenario
        from controllers.scenario import tomllib  # tomli on Python 3.10

        doc = tomllib.loads(scenario_toml(self.scenario))
        doc.setdefault("control", {})["law"] = self.cfg.law
        path = self.run_dir / f"{self.scenario.name}-{self.cfg.law}.toml"
        path.write_text(dump_toml(doc))
        load_scenario(path)  # the children must parse it exactly as we do
        return str(path)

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

    def _common_bus_args(self, role: str) -> list[str]:
        """--zenoh-connect, --run-id and (with bus security or a user config) --zenoh-config of
        the child with bus `role` (see swarm_bridge.bus.security)."""
        args = ["--zenoh-connect", self.hub_endpoint, "--run-id", self.run_id]
        path = self.bus_config(role)
        return args + (["--zenoh-config", path] if path else [])

    def bus_config(self, role: str) -> str | None:
        """The zenoh config file of a client with `role` (written once, 0600), or None when the
        bus is open and no --zenoh-config was given."""
        if role in self._bus_configs:
            return self._bus_configs[role]
        path = self.run_dir / "bus" / f"{role}.json5"
        if self.creds is not None:
            from swarm_bridge.bus.security import write_client_config

            write_client_config(self.creds, role, path, base_config=self.cfg.zenoh_config)
        elif self.cfg.zenoh_config is not None:
            from swarm_bridge.bus.session import zenoh_config

            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(str(zenoh_config(mode="client", config_file=self.cfg.zenoh_config)))
        else:
            return None
        self._bus_configs[role] = str(path)
        return str(path)

    def agent_argv(self, i: int) -> list[str]:
        """The process of agent i's group: `swarm-bridge agent --id I`, or `--ids A-B` for a host."""
        ids = self._group_of[i]
        if len(ids) > 1:
            from swarm_bridge.bus.security import host_role

            who = ["--ids", f"{ids[0]}-{ids[-1]}", *(a for j in ids for a in ("--mavlink", self.mavlink_url(j))),
                   *self._common_bus_args(host_role(ids))]
        else:
            who = ["--id", str(i), "--mavlink", self.mavlink_url(i), *self._common_bus_args(f"agent-{i}")]
        return child_argv("swarm-bridge", "agent", "--scenario", self.scenario_arg, *who,
                          "--mode", self.cfg.airframe, "--arm",
                          "--connect-timeout", repr(float(self.cfg.ready_timeout) + 30.0), *self.cfg.extra_agent_args)

    def sitl_argv(self) -> list[str]:
        return child_argv("swarm-sitl", self.scenario_arg, "--base-port", str(self.base_port),
                          "--autopilot", self.cfg.autopilot, "--airframe", self.cfg.airframe,
                          "--speedup", repr(float(self.cfg.speedup)), "--seed", str(self.cfg.seed), "--stats",
                          *self._common_bus_args("sensors"),
                          *(["--max-catchup", repr(float(self.cfg.sitl_max_catchup_s))] if self.cfg.sitl_max_catchup_s else []),
                          "--clock-hz", repr(float(self.cfg.sitl_clock_hz)),
                          *self.cfg.extra_sitl_args)

    def recorder_argv(self) -> list[str]:
        extra = (["--viewer"] if self.cfg.viewer else []) + (
            ["--serve", str(self.cfg.serve_port)] if self.cfg.serve_port is not None else [])
        if self.recorder_zid is not None:
            extra += ["--zenoh-id", self.recorder_zid]
        return child_argv("swarm-bridge", "record", "--rrd", str(self.rrd_path), *self._common_bus_args("recorder"),
                          "--scenario", self.scenario_arg, *extra)

    def recorder_env(self) -> dict[str, str]:
        """Extra environment of the recorder: its nice increment, its ZENOH_RUNTIME."""
        env = {}
        if self.cfg.recorder_nice:
            env["SWARM_BRIDGE_NICE"] = str(self.cfg.recorder_nice)
        if self.cfg.recorder_zenoh_runtime and "ZENOH_RUNTIME" not in self.sup.env:
            env["ZENOH_RUNTIME"] = self.cfg.recorder_zenoh_runtime
        return env

    @property
    def rrd_path(self) -> Path:
        return Path(self.cfg.rrd) if self.cfg.rrd else self.run_dir / "rehearsal.rrd"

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

    def vehicle_params(self) -> dict[str, float]:
        """Parameters the rehearsal sets on every simulated vehicle before flight (as an operator
        would with a ground station): ArduCopter with the rigid-body airframe gets
        WP_YAW_BEHAVIOR = 0, so its heading follows the agent's body rates instead of turning to
        face the direction of travel (velocity setpoints with yaw ignored, type_mask 3527). PX4 at
        --speedup X > 2 gets COM_OF_LOSS_T = X / 2 s (0.5 s of wall time at the nominal speedup)
        unless cfg.scale_offboard_timeout is False."""
        params: dict[str, float] = {}
        prof = autopilot_profiles.profile(self.cfg.autopilot)
        if prof.yaw_behavior_param is not None and self.cfg.airframe == "rigid-body":
            params[prof.yaw_behavior_param] = 0.0
        if prof.setpoint_loss_failsafe and self.cfg.scale_offboard_timeout and self.cfg.speedup > 2.0:
            # PX4's offboard-loss timeout (1 s sim) shrinks to 0.2 s of wall time at speedup 5, less
            # than a loaded host stalls a process: keep the wall-clock tolerance of speedup 2
            params[prof.setpoint_timeout_param] = self.cfg.speedup / 2.0
        return params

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

    def mavlink_url(self, i: int) -> str:
        """Agent i's MAVLink connection string (the bench overrides it to put a tap in between)."""
        return f"udpout:127.0.0.1:{self.base_port + i}"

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

    # ------------------------------------------------------------ bus I/O

    def emit(self, level: int, code: int, text: str) -> None:
        """Publish a rehearsal Event (source -2)."""
        if self._pub_event is None:
            return
        t = self.t_sim_clock if math.isfinite(self.t_sim_clock) else math.nan
        try:
            self._pub_event.put(S.Event(S.SOURCE_REHEARSAL, t, int(level), int(code), text, time.time()).encode())
        except Exception:
            pass

    def publish_raw(self, key: str, payload: bytes) -> None:
        """Put raw bytes on the bus through the hub (fault injection in tests)."""
        self.hub.put(key, payload)

    def pump(self, timeout: float = 0.0) -> int:
        """Decode what arrived, feed the monitor, publish completed rows; returns messages handled."""
        if timeout > 0:
            time.sleep(timeout)
        handled = 0
        for sub in self._subs:
            for msg, key in sub.poll():
                handled += 1
                self._handle(msg, key)
        if self.table is not None:
            self.table.maybe_render(self.core, self.t_sim_clock)
        return handled

    def _handle(self, msg, key: str) -> None:
        """One decoded message from the hub's subscriptions: State -> monitor, Event, Clock."""
        if isinstance(msg, S.State):
            rows = self.feed.on_state(msg, key)
            if rows is None:  # on another agent's key: counted
                return
            self.state_log.append((time.time(), msg.agent, msg.setpoints_sent, msg.t_sim))
            self.all_states.append((msg.t_wall, msg.loop_latency))
            for row in rows:
                self._publish_row(row)
        elif isinstance(msg, S.Event):
            self.events.append(msg)
            self.core.on_event(msg.level)
        elif isinstance(msg, S.Clock):
            if self._clock_gate.check(msg.t_sim) != JUMP:
                self.t_sim_clock = max(self.t_sim_clock, msg.t_sim)

    @property
    def states_seen(self) -> int:
        return self.feed.states_seen

    @property
    def rejected_at_monitor(self) -> int:
        """States decoded at the hub but inconsistent (on another agent's key)."""
        return self.feed.rejected

    @property
    def payloads_rejected_at_hub(self) -> int:
        """Malformed payloads the hub's subscribers and the monitor dropped (counted, never raised)."""
        return self.rejected_at_monitor + self._rejected_by_subs + sum(s.rejected for s in self._subs)

    def _publish_row(self, row) -> None:
        if self.t_first_row is None:
            self.t_first_row = row.t_sim
            self.wall_control_start = time.monotonic()
        try:
            self._pub_metrics.put(metrics_message(row, self.metrics_published).encode())
        except Exception:
            pass
        self.metrics_published += 1

    # ------------------------------------------------------------ running

    def wait_until(self, predicate: Callable[[], bool], timeout: float, poll: float = 0.01,
                   watch: tuple[str, ...] = ("sitl",)) -> bool:
        """Pump the monitor until predicate() or `timeout` wall seconds; raise if a watched child died."""
        deadline = time.monotonic() + timeout
        while True:
            self.pump(0.0)
            if predicate():
                return True
            if self.stop_event.is_set() or time.monotonic() >= deadline:
                return False
            if watch:
                self.sup.check(watch)
            time.sleep(poll)

    def sim_elapsed(self) -> float:
        """Sim seconds flown since the first monitor row (0 before it); a time jump the monitor
        skipped over does not count."""
        if self.t_first_row is None or not self.core.rows:
            return 0.0
        return self.core.rows[-1].t_sim - self.t_first_row - self.core.skipped_s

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
                    self.core.rows, self.scenario.sim.tolerance, self.scenario.n,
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
            if self.hub is not None:
                try:
                    self.hub.close()
                except Exception:
                    pass
                self.hub = None

    def agent_stop_grace(self) -> float | None:
        """A whole flight lands on the stop request: the mission's land timeout (else the default)."""
        flying = self.scenario.mission.takeoff or "--flight" in self.cfg.extra_agent_args
        return self.scenario.mission.land_timeout_s + 10.0 if flying else None

    def __enter__(self) -> "Rehearsal":
        try:
            return self.start()
        except BaseException:
            self.stop()
            raise

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------ results

    def sitl_stats(self) -> dict[str, Any] | None:
        if self.sup is None:
            return None
        try:
            return parse_sitl_stats(self.sup.get("sitl").log_path)
        except KeyError:
            return None

    def summary(self) -> dict[str, Any]:
        """simulate's keys (over the published metrics series) + link figures + recorder counts."""
        out: dict[str, Any]
        if self.core.rows:
            out = summarize_rows(self.core)
        else:
            out = {"converged": False, "time_to_converge": None, "bearing_error": None, "distance_error": None,
                   "cost": None, "shape_error": None, "scale_initial": None, "scale_final": None,
                   "centroid_drift": None, "steps": 0}
        lf = self.core.link()
        out["wall_time_s"] = round(time.monotonic() - self.wall_start, 3)
        out.update(lf.as_dict())
        out["payloads_rejected"] += self.payloads_rejected_at_hub
        out["scenario"] = self.scenario.name
        out["n"] = self.scenario.n
        out["law"] = self.scenario.control.law
        out["autopilot"] = self.cfg.autopilot
        out["airframe"] = self.cfg.airframe
        out["metrics_mode"] = self.metrics_mode
        out["speedup"] = self.cfg.speedup
        out["t_control_start"] = self.t_first_row
        out["sim_duration"] = round(self.sim_elapsed(), 6)
        out["ended_converged"] = self.ended_converged
        out["metrics_published"] = self.metrics_published
        out["agent_restarts"] = self.agent_restarts
        out["vehicle_params"] = dict(self.params_set)
        out["states_received"] = self.states_seen
        out["states_used"] = lf.states_received
        out["time_jumps"] = self.core.time_jumps + self._clock_gate.jumps  # timestamps dropped as jumps
        out["time_jumps_adopted"] = len(self.core.jumps)
        # what the agents published, from their State sequence numbers (seq counts from 0 per process)
        out["states_published"] = self.feed.states_published()
        out["loop_period_p50_ms"] = lf.loop_period_p50_ms if math.isfinite(lf.loop_period_p50_ms) else None
        out["failsafe_by_agent"] = [int(x) for x in self.core.failsafe_by_agent]
        if self.recorder_counts is not None:
            out.update({f"recorder_{k}": v for k, v in self.recorder_counts.items()})
        out.update(sitl_figures(self.sitl_stats()))
        if self.cfg.record:
            out["rrd"] = str(self.rrd_path)
        out["run_dir"] = str(self.run_dir)
        out["exit_codes"] = dict(self.stopped_codes)
        out["dead_agents"] = {k: self.dead_agents[k] for k in sorted(self.dead_agents)}
        out["agent_loss_allowed"] = bool(self.scenario.sim.allow_agent_loss)
        out["interrupted"] = self.interrupted
        if self.error:
            out["error"] = self.error.splitlines()[0]
            out["converged"] = False
        return out


def _file_scheme(path: str) -> str:
    """`tls` when a zenoh config file sets TLS certificates, else `tcp` (the hub's endpoint)."""
    import zenoh

    try:
        tls = json.loads(zenoh.Config.from_file(path).get_json("transport/link/tls"))
    except Exception:
        return "tcp"
    return "tls" if tls.get("root_ca_certificate") or tls.get("listen_certificate") else "tcp"


def parse_sitl_stats(log_path: Path) -> dict[str, Any] | None:
    """The SITL's `--stats` JSON line (ticks, wall_s, sim_s, lag, max_behind_s, ...) from its log."""
    try:
        lines = Path(log_path).read_text(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        if line.startswith("{") and '"sim_s"' in line:
            try:
                return json.loads(line)
            except ValueError:
                continue
    return None


def sitl_figures(st: dict[str, Any] | None) -> dict[str, Any]:
    """The summary's SITL keys from its `--stats` (parse_sitl_stats); {} without them."""
    if not st:
        return {}
    wall, sim = st.get("wall_s"), st.get("sim_s")
    return {"sitl_effective_speedup": round(sim / wall, 4) if wall else None,
            "sitl_max_behind_s": st.get("max_behind_s"), "sitl_slipped_s": st.get("slipped_s")}


def parse_recorder_counts(log_path: Path) -> dict[str, Any] | None:
    """The recorder's counts from its exit line `{"recorder_summary": {...}}` in its log.

    -> {received, rejected, logged, lost} totals over message kinds, plus `<kind>_received` /
    `<kind>_logged` for state and metrics; None if the recorder printed no summary.
    """
    try:
        lines = Path(log_path).read_text(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        start = line.find('{"recorder_summary"')
        if start < 0:
            continue
        try:
            doc = json.loads(line[start:])["recorder_summary"]
        except (ValueError, KeyError, TypeError):
            continue
        out: dict[str, Any] = {}
        for k in ("received", "rejected", "logged", "lost"):
            d = doc.get(k) or {}
            out[k] = int(sum(v for kind, v in d.items() if kind != "liveliness"))
        for kind in ("state", "metrics", "event"):
            for k in ("received", "logged"):
                if kind in (doc.get(k) or {}):
                    out[f"{kind}_{k}"] = int(doc[k][kind])
        return out
    return None
