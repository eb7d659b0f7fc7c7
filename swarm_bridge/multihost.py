"""A rehearsal spread over several hosts: a ground station and k agent hosts, each with its router.

    with NetnsLab(k=2) as lab, MultiHostRehearsal(HostsConfig("cube8"), lab) as mh:
        mh.run()                       # until `duration` sim s after the first metrics row
    mh.summary()                       # the rehearsal's summary keys + per-host figures

Placement (what runs where; `plan()` lists every process with its host and argv):

    ground station  router  (swarm-bridge router, listens on 127.0.0.1 and on its address on
                             every network link; the agent hosts' routers connect to it)
                    recorder, monitor, SITL world (zenoh clients of that router)
    agent host h    router  (listens on 127.0.0.1 only; --connect to the ground station's router)
                    its agents (zenoh clients of their host's router), MAVLink to their vehicles

Zenoh's recommended topology for this: clients on each machine talk to a router on the same
machine; routers are linked with explicit endpoints (scouting off), so a machine's internal
traffic (the Shares between two agents of one host) never crosses the network and each host
has exactly one link over it. Router links use the fast lease (a lost host is declared gone
in ~1 s) and zenoh re-establishes them when the peer router is back (either side may restart).

The vehicles: the SITL world runs on the ground station (it simulates every vehicle and every
camera from the true poses); agent i's MAVLink goes to it over its host's *vehicle link*, a
separate veth standing for the companion computer's serial line to its autopilot (see
swarm_bridge.netns), so a partition of the network takes the bus away, not MAVLink, as in the
field. The same binary messages on the same keys as on one host; the monitor is the standalone
`swarm-bridge monitor` (its summary is this rehearsal's), the recorder `swarm-bridge record`.

Security (`HostsConfig.secure`, the default): every link is mutual TLS from a per-run CA and
every router enforces its access control (swarm_bridge.bus.router_links: each process may put
only its role's keys; an agent host's router may forward only its own agents'), as on one host.

The orchestrator (this process) runs outside the hosts and has no bus session: it sees the run
through the monitor's status file and the processes' logs, as an operator sees a field run
through the ground station. Every process runs in its host's namespace (`ip netns exec`), in a
process group of its own (swarm_bridge.procs), stopped in `stop()` even on failure.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from controllers.scenario import load_scenario
from swarm_bridge import autopilot_profiles, procs
from swarm_bridge.bus import keys
from swarm_bridge.bus.session import make_zid
from swarm_bridge.errors import UserError
from swarm_bridge.monitor_node import MONITOR_READY
from swarm_bridge.relay import READY as RELAY_READY
from swarm_bridge.rehearsal import (RECORDER_READY, SITL_READY, RehearsalError, agent_ready_line, child_argv,
                                    parse_recorder_counts, parse_sitl_stats, sitl_figures)

__all__ = ["HostsConfig", "MultiHostRehearsal", "ROUTER_READY", "split_agents"]

ROUTER_READY = "swarm-bridge router: listening"


def split_agents(n: int, k: int) -> list[list[int]]:
    """Agents 0..n-1 in k contiguous blocks, sizes differing by at most one."""
    base, extra = divmod(n, k)
    out, lo = [], 0
    for h in range(k):
        hi = lo + base + (1 if h < extra else 0)
        out.append(list(range(lo, hi)))
        lo = hi
    return out


@dataclass
class HostsConfig:
    """What `swarm-bridge rehearse --hosts K` takes. duration None = the scenario's [sim] duration."""

    scenario: str = "cube8"
    agent_hosts: int = 2
    duration: float | None = None
    speedup: float = 1.0
    autopilot: str = "px4"
    airframe: str = "rigid-body"
    seed: int = 0
    run_dir: str | None = None
    run_id: str | None = None
    record: bool = True
    rrd: str | None = None
    router_port: int = 7447
    sitl_base_port: int = 14540
    sitl_clock_hz: float = 10.0
    sitl_max_catchup_s: float | None = 0.1
    ready_timeout: float = 60.0
    stop_grace: float = 5.0
    heartbeat_timeout_s: float = 4.0
    # agent host -> one-way delay (ms) added to its network link by a user-space relay on the
    # ground station (swarm_bridge.relay) between its router and the ground station's
    link_delay_ms: dict[str, float] = field(default_factory=dict)
    # mutual TLS on every link (clients and router to router) and each router's access
    # control, from a per-run CA (swarm_bridge.bus.router_links); False: plain tcp
    secure: bool = True
    table_stream: Any = None


@dataclass
class _Proc:
    name: str
    host: str
    argv: list[str]
    ready: str | None


class MultiHostRehearsal(procs.StartStop):
    """The processes of a several-host rehearsal on a NetnsLab (see the module docstring)."""

    def __init__(self, cfg: HostsConfig, lab, stop_event: threading.Event | None = None):
        if cfg.agent_hosts != lab.k:
            raise UserError(f"--hosts {cfg.agent_hosts}: the lab has {lab.k} agent hosts")
        if not (cfg.speedup > 0 and math.isfinite(cfg.speedup)):
            raise UserError(f"--speedup {cfg.speedup!r}: must be a positive number")
        if cfg.autopilot not in autopilot_profiles.NAMES:
            raise UserError(f"--autopilot {cfg.autopilot!r}: one of {', '.join(autopilot_profiles.NAMES)}")
        prof = autopilot_profiles.profile(cfg.autopilot)
        if (prof.setpoint_loss_failsafe and cfg.speedup > 2.0) or (prof.yaw_behavior_param and cfg.airframe == "rigid-body"):
            # these need vehicle parameters set over MAVLink before flight (swarm_bridge.rehearsal_params)
            raise UserError("--hosts: PX4 above --speedup 2 and ArduPilot rigid-body need vehicle parameters; "
                            "not supported across hosts yet")
        self.cfg = cfg
        self.lab = lab
        self.stop_event = stop_event or threading.Event()
        self.scenario = load_scenario(cfg.scenario)
        self.n = self.scenario.n
        if self.n < cfg.agent_hosts:
            raise UserError(f"--hosts {cfg.agent_hosts}: more hosts than the {self.n} agents")
        self.duration = float(cfg.duration if cfg.duration is not None else self.scenario.sim.duration)
        self.run_id = cfg.run_id or f"mh{os.getpid()}-{int(time.time() * 1000) % 100000000}"
        keys.check_run_id(self.run_id)
        self.run_dir = Path(cfg.run_dir) if cfg.run_dir else Path(tempfile.mkdtemp(prefix="swarm-hosts-"))
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.status_path = self.run_dir / "monitor-status.json"
        self.summary_path = self.run_dir / "monitor-summary.json"
        self.placement = dict(zip(lab.agent_hosts, split_agents(self.n, cfg.agent_hosts)))
        self.host_of = {i: h for h, ids in self.placement.items() for i in ids}
        self.recorder_zid = make_zid() if cfg.record else None  # named by the ground router's QoS rule
        self.scheme = "tls" if cfg.secure else "tcp"
        self.client_configs: dict[str, Path] = {}  # role -> zenoh json5 (secure)
        self.router_configs: dict[str, Path] = {}  # host -> router json5 (secure)
        if cfg.secure:
            from swarm_bridge.bus.router_links import write_tree

            tree = write_tree(self.run_dir / "bus", self.run_id, self.n, self.placement,
                              [lab.gs_addr(h) for h in lab.agent_hosts])
            self.client_configs, self.router_configs = dict(tree), dict(tree.router)
        self.sup: procs.Supervisor | None = None
        self.wall_start = time.monotonic()
        self.cpu: dict[str, float] = {}  # name -> CPU seconds used (read before the stop)
        self.stopped_codes: dict[str, int | None] = {}
        self.error: str | None = None
        self.interrupted = False
        self.killed: set[str] = set()
        self._stopped = False

    # ------------------------------------------------------------ the plan

    def _ep_local(self) -> str:
        return f"{self.scheme}/127.0.0.1:{self.cfg.router_port}"

    def _client_args(self, role: str) -> list[str]:
        conf = self.client_configs.get(role)
        return ["--zenoh-connect", self._ep_local(), *(["--zenoh-config", conf] if conf else []), "--run-id", self.run_id]

    def router_argv(self, host: str) -> list[str]:
        p = self.cfg.router_port
        if host == "gs":
            listen = [self._ep_local()] + [f"{self.scheme}/{self.lab.gs_addr(h)}:{p}" for h in self.lab.agent_hosts]
            connect = []
            conf = self.router_configs.get("gs")
        else:
            gs_port = p + 1 if host in self.cfg.link_delay_ms else p  # through the relay
            listen, connect = [self._ep_local()], [f"{self.scheme}/{self.lab.gs_addr(host)}:{gs_port}"]
            conf = self.router_configs.get(host)
        args = [x for ep in listen for x in ("--listen", ep)] + [x for ep in connect for x in ("--connect", ep)]
        if host == "gs" and self.recorder_zid:
            args += ["--recorder-zid", self.recorder_zid]
        return child_argv("swarm-bridge", "router", *args, "--fast-lease", *(["--config", conf] if conf else []))

    @property
    def rrd_path(self) -> Path:
        return Path(self.cfg.rrd) if self.cfg.rrd else self.run_dir / "rehearsal.rrd"

    def plan(self) -> list[_Proc]:
        """Every process in start order: (name, host, argv, ready line)."""
        c, sc = self.cfg, self.cfg.scenario
        out = [_Proc("router-gs", "gs", self.router_argv("gs"), ROUTER_READY)]
        if c.record:
            out.append(_Proc("recorder", "gs", child_argv("swarm-bridge", "record", "--rrd", str(self.rrd_path),
                                                          *self._client_args("recorder"), "--scenario", sc,
                                                          "--zenoh-id", self.recorder_zid), RECORDER_READY))
        out.append(_Proc("monitor", "gs", child_argv(
            "swarm-bridge", "monitor", "--scenario", sc, *self._client_args("monitor"), "--airframe", c.airframe,
            "--status", str(self.status_path), "--summary", str(self.summary_path)), MONITOR_READY))
        for h, ms in self.cfg.link_delay_ms.items():
            out.append(_Proc(f"relay-{h}", "gs", procs.python_argv(
                "swarm_bridge.relay", "--listen", f"{self.lab.gs_addr(h)}:{c.router_port + 1}",
                "--to", f"127.0.0.1:{c.router_port}", "--delay-ms", repr(float(ms))), RELAY_READY))
        for h in self.lab.agent_hosts:
            out.append(_Proc(f"router-{h}", h, self.router_argv(h), ROUTER_READY))
            for i in self.placement[h]:
                out.append(_Proc(f"agent{i}", h, self.agent_argv(i), None))
        out.append(_Proc("sitl", "gs", child_argv(
            "swarm-sitl", sc, "--host", "0.0.0.0", "--base-port", str(c.sitl_base_port), "--autopilot", c.autopilot,
            "--airframe", c.airframe, "--speedup", repr(float(c.speedup)), "--seed", str(c.seed), "--stats",
            *self._client_args("sensors"), *(["--max-catchup", repr(float(c.sitl_max_catchup_s))] if c.sitl_max_catchup_s else []),
            "--clock-hz", repr(float(c.sitl_clock_hz))), SITL_READY))
        return out

    def agent_argv(self, i: int) -> list[str]:
        h = self.host_of[i]
        mav = f"udpout:{self.lab.gs_vehicle_addr(h)}:{self.cfg.sitl_base_port + i}"
        return child_argv("swarm-bridge", "agent", "--scenario", self.cfg.scenario, "--id", str(i), "--mavlink", mav,
                          *self._client_args(f"agent-{i}"), "--mode", self.cfg.airframe, "--arm",
                          "--heartbeat-timeout", repr(float(self.cfg.heartbeat_timeout_s)),
                          "--connect-timeout", repr(float(self.cfg.ready_timeout) + 30.0))

    # ------------------------------------------------------------ start

    def _start(self, p: _Proc, wait: bool = True) -> procs.Child:
        return self.sup.start(p.name, self.lab.wrap(p.host, p.argv), ready=p.ready if wait else None,
                              ready_timeout=self.cfg.ready_timeout)

    def start(self) -> "MultiHostRehearsal":
        """Ground station, agent hosts, then the SITL once every agent is on the bus (as seen by the
        monitor), then every agent's ready line. RehearsalError on any failure."""
        self.sup = procs.Supervisor(self.run_dir, grace=self.cfg.stop_grace)
        plan = self.plan()
        try:
            for p in plan:
                if p.name != "sitl":
                    self._start(p)
            if not self.wait_status(lambda st: len(st.get("agents_alive", [])) == self.n, self.cfg.ready_timeout,
                                    watch=tuple(p.name for p in plan if p.name != "sitl")):
                raise procs.ChildError("monitor", f"not every agent on the bus after {self.cfg.ready_timeout:g} s "
                                                  f"(alive: {self.status().get('agents_alive')})")
            self._start(plan[-1])
            deadline = time.monotonic() + self.cfg.ready_timeout
            for i in range(self.n):
                self.sup.get(f"agent{i}").wait_ready(agent_ready_line(i), max(1.0, deadline - time.monotonic()))
        except procs.ChildError as e:
            self.error = str(e)
            raise RehearsalError(str(e)) from None
        return self

    # ------------------------------------------------------------ observing

    def status(self) -> dict:
        """The monitor's last status (see `swarm-bridge monitor --status`); {} before the first."""
        try:
            return json.loads(self.status_path.read_text())
        except (OSError, ValueError):
            return {}

    def wait_status(self, predicate: Callable[[dict], bool], timeout: float,
                    watch: tuple[str, ...] = ("sitl", "monitor", "router-gs")) -> bool:
        """Poll the status until predicate(status) or `timeout` s; ChildError if a watched child died."""
        deadline = time.monotonic() + timeout
        while True:
            st = self.status()
            if st and predicate(st):
                return True
            if self.stop_event.is_set() or time.monotonic() >= deadline:
                return False
            self.sup.check([w for w in watch if w not in self.killed])
            time.sleep(0.1)

    def run(self, duration: float | None = None) -> None:
        """Until `duration` sim s after the first metrics row (or a stop request); a wall guard of
        3x the expected wall time + 60 s ends a stalled run. A SITL, router-gs or monitor exit ends it."""
        duration = self.duration if duration is None else duration
        guard = 3.0 * duration / self.cfg.speedup + 60.0
        try:
            ok = self.wait_status(lambda st: st.get("rows", 0) > 0 and st.get("sim_elapsed", 0.0) >= duration - 1e-9,
                                  guard)
        except procs.ChildError as e:
            self.error = str(e)
            return
        if self.stop_event.is_set():
            self.interrupted = True
        elif not ok:
            self.error = f"sim clock stalled: {self.status().get('sim_elapsed')} of {duration:g} sim s"

    # ------------------------------------------------------------ faults (tests)

    def kill_host(self, host: str) -> list[str]:
        """SIGKILL every process of agent host `host` (a machine lost); -> their names."""
        import signal

        names = [c.name for c in self.sup.running() if c.name == f"router-{host}" or
                 (c.name.startswith("agent") and self.host_of.get(int(c.name[5:])) == host)]
        for c in self.sup.children:
            if c.name in names and c.running:
                c.stopping = True
                c.signal_group(signal.SIGKILL)
        self.killed.update(names)
        return names

    def restart_router(self, host: str = "gs", down_s: float = 1.0) -> None:
        """Stop `host`'s router (SIGTERM), wait `down_s`, start it again on the same endpoints."""
        name = f"router-{host}"
        self.sup.stop([self.sup.get(name)], grace=2.0, first=__import__("signal").SIGTERM)
        time.sleep(down_s)
        p = next(p for p in self.plan() if p.name == name)
        self._start(p)

    # ------------------------------------------------------------ stop

    def _cpu_seconds(self, c: procs.Child) -> float | None:
        try:
            f = Path(f"/proc/{c.pid}/stat").read_text().rsplit(")", 1)[1].split()
            return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, IndexError, ValueError):
            return None

    def stop(self) -> None:
        """Agents (hold) -> SITL -> monitor (prints its summary) -> recorder -> routers. Idempotent."""
        if self._stopped or self.sup is None:
            self._stopped = True
            return
        self._stopped = True
        sup = self.sup
        try:
            for c in sup.running():
                cpu = self._cpu_seconds(c)
                if cpu is not None:
                    self.cpu[c.name] = cpu
            by = lambda pred: [c for c in sup.children if pred(c.name)]  # noqa: E731
            self.stopped_codes.update(sup.stop(by(lambda n: n.startswith("agent"))))
            self.stopped_codes.update(sup.stop(by(lambda n: n == "sitl")))
            time.sleep(0.3)  # the agents' last States and Events reach the monitor and the recorder
            self.stopped_codes.update(sup.stop(by(lambda n: n == "monitor")))
            self.stopped_codes.update(sup.stop(by(lambda n: n == "recorder"), grace=max(self.cfg.stop_grace, 30.0)))
            sup.stop_all()
        finally:
            sup.stop_all()

    # ------------------------------------------------------------ results

    def monitor_summary(self) -> dict | None:
        try:
            return json.loads(self.summary_path.read_text())
        except (OSError, ValueError):
            return None

    def summary(self) -> dict[str, Any]:
        """The monitor's summary (the rehearsal's keys) + recorder counts, SITL figures, per-host
        placement and the routers' CPU."""
        out: dict[str, Any] = dict(self.monitor_summary() or {"converged": False, "steps": 0})
        out["wall_time_s"] = round(time.monotonic() - self.wall_start, 3)
        out.update({"autopilot": self.cfg.autopilot, "airframe": self.cfg.airframe, "speedup": self.cfg.speedup})
        out["bus_links"] = "mutual TLS + access control" if self.cfg.secure else "tcp"
        out["hosts"] = {"gs": ["router", "recorder", "monitor", "sitl"],
                        **{h: ["router", *(f"agent{i}" for i in ids)] for h, ids in self.placement.items()}}
        if self.sup is not None:
            try:
                rc = parse_recorder_counts(self.sup.get("recorder").log_path)
                if rc:
                    out.update({f"recorder_{k}": v for k, v in rc.items()})
            except KeyError:
                pass
            try:
                out.update(sitl_figures(parse_sitl_stats(self.sup.get("sitl").log_path)))
            except KeyError:
                pass
        wall = max(out["wall_time_s"], 1e-9)
        out["router_cpu_s"] = {k: round(v, 3) for k, v in self.cpu.items() if k.startswith("router")}
        out["router_cpu_frac"] = {k: round(v / wall, 4) for k, v in out["router_cpu_s"].items()}
        if self.cfg.record:
            out["rrd"] = str(self.rrd_path)
        out["run_dir"] = str(self.run_dir)
        out["exit_codes"] = dict(self.stopped_codes)
        out["killed"] = sorted(self.killed)
        out["interrupted"] = self.interrupted
        if self.error:
            out["error"] = self.error.splitlines()[0]
            out["converged"] = False
        return out
