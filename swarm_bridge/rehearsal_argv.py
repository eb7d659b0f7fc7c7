"""The command lines of a rehearsal's children and their bus settings: `ChildArgs`, pure (it
starts nothing; the only files it writes are the children's bus config files and the scenario
with overrides, in the run directory).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

from controllers.geodesy import Geodetic
from controllers.scenario import Scenario, load_scenario

from .agent_hosts import agent_groups
from .realtime import AGENT_STAGE, SITL_STAGE, pipeline_priority
from .rehearsal_children import child_argv
from .rehearsal_config import RehearsalConfig, dump_toml, scenario_overrides, scenario_toml


def scenario_file(cfg: RehearsalConfig, scenario: Scenario, run_dir: Path) -> str:
    """The scenario argument for children: as given, or a TOML with the command line's overrides
    (--law, --control-hz, --camera-hz) applied."""
    over = scenario_overrides(cfg)
    if not over:
        return cfg.scenario
    from controllers.scenario import tomllib  # tomli on Python 3.10

    doc = tomllib.loads(scenario_toml(scenario))
    for table, kv in over.items():
        doc.setdefault(table, {}).update(kv)
    path = run_dir / f"{scenario.name}-overrides.toml"
    path.write_text(dump_toml(doc))
    load_scenario(path)  # the children must parse it exactly as we do
    return str(path)


def stub_url(base_port: int, i: int) -> str:
    """The MAVLink connection string of the stub's vehicle i (every client of its port is answered)."""
    return f"udpout:127.0.0.1:{base_port + i}"


def origin_text(o: Geodetic) -> str:
    """`lat,lon,alt` as the children's --origin takes it."""
    return f"{o.lat_deg:.8f},{o.lon_deg:.8f},{o.alt_m:.3f}"


class ChildArgs:
    """The argv of every child of one rehearsal: agents (alone, or k hosted in one process),
    the stub SITL, the recorder and the ground-station sensors, each with its bus role's
    settings (`hub_endpoint`, `creds` and `recorder_zid` are the hub's, set when it opens)."""

    def __init__(self, cfg: RehearsalConfig, scenario: Scenario, scenario_arg: str, run_id: str, run_dir: Path):
        self.cfg = cfg
        self.scenario = scenario
        self.scenario_arg = scenario_arg
        self.run_id = run_id
        self.run_dir = run_dir
        self.groups = agent_groups(scenario.n, cfg.agents_per_process)
        self.group_of = {i: g for g in self.groups for i in g}
        self.hub_endpoint: str | None = None
        self.creds = None  # RunCredentials of this run's bus (None: bus_auth "none")
        self.recorder_zid: str | None = None  # the recorder's zenoh id (the hub batches towards it)
        from swarm_bridge.bus.session import make_zid

        # each agent host's zenoh id (the hub batches towards them), keyed by its first agent
        self.host_zids: dict[int, str] = {g[0]: make_zid() for g in self.groups if len(g) > 1} if cfg.hosts_batched else {}
        self._bus_configs: dict[str, str] = {}  # role -> its client config file

    # ------------------------------------------------------------ bus
    def bus_args(self, role: str) -> list[str]:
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

    def rt_args(self, stage: int) -> list[str]:
        """--rt-priority of a process `stage` steps down the camera -> setpoint path (SITL 0,
        agents 2: swarm_bridge.realtime.pipeline_priority)."""
        prio = pipeline_priority(self.cfg.rt_priority, stage)
        return [] if prio is None else ["--rt-priority", str(prio)]

    # ------------------------------------------------------------ children
    def agent(self, i: int, url_of: Callable[[int], str]) -> list[str]:
        """The process of agent i's group: `swarm-bridge agent --id I`, or `--ids A-B` for a host;
        url_of(j): agent j's MAVLink connection string."""
        ids = self.group_of[i]
        if len(ids) > 1:
            from swarm_bridge.bus.security import host_role

            who = ["--ids", f"{ids[0]}-{ids[-1]}", *(a for j in ids for a in ("--mavlink", url_of(j))),
                   *self.bus_args(host_role(ids))]
            if ids[0] in self.host_zids:
                who += ["--zenoh-id", self.host_zids[ids[0]]]
        else:
            who = ["--id", str(i), "--mavlink", url_of(i), *self.bus_args(f"agent-{i}")]
        return child_argv("swarm-bridge", "agent", "--scenario", self.scenario_arg, *who,
                          "--mode", self.cfg.airframe, "--arm",
                          "--connect-timeout", repr(float(self.cfg.ready_timeout) + 30.0), *self.rt_args(AGENT_STAGE),
                          *self.cfg.extra_agent_args)

    def flight_agent(self, i: int, url: str, origin: Geodetic) -> list[str]:
        """Agent i flying the whole mission (swarm_bridge.flight) from the ground, about `origin`."""
        return child_argv("swarm-bridge", "agent", "--scenario", self.scenario_arg, "--id", str(i),
                          "--mavlink", url, *self.bus_args(f"agent-{i}"), "--mode", self.cfg.airframe,
                          "--flight", f"--origin={origin_text(origin)}",
                          "--connect-timeout", repr(float(self.cfg.ready_timeout)), *self.rt_args(AGENT_STAGE),
                          *self.cfg.extra_agent_args)

    def sitl(self, base_port: int, on_ground_about: Geodetic | None = None) -> list[str]:
        """The stub SITL; `on_ground_about`: playing a real autopilot the way it runs (on the
        ground, disarmed, each vehicle's local frame about its own home, no truth-fed sensors and
        no Clock: every measurement comes from its telemetry) about that shared origin."""
        c = self.cfg
        argv = child_argv("swarm-sitl", self.scenario_arg, "--base-port", str(base_port),
                          "--autopilot", c.autopilot, "--airframe", c.airframe,
                          "--speedup", repr(float(c.speedup)), "--seed", str(c.seed), "--stats",
                          *self.bus_args("sensors"),
                          *(["--max-catchup", repr(float(c.sitl_max_catchup_s))] if c.sitl_max_catchup_s else []),
                          "--clock-hz", repr(float(c.sitl_clock_hz)),
                          *(["--camera-group", str(c.agents_per_process)] if c.agents_per_process > 1 else []),
                          *self.rt_args(SITL_STAGE), *c.extra_sitl_args)
        if on_ground_about is not None:
            argv += ["--on-ground", "--local-frame", "home", "--no-sensors", "--no-clock",
                     f"--origin={origin_text(on_ground_about)}"]
        return argv

    def sensors(self, urls: Sequence[str], origin: Geodetic, prefix: list[str] | None = None) -> list[str]:
        """The ground-station sensors (`swarm-bridge sensors`): vehicle i's pose from its own
        link urls[i], in one NED frame about `origin`. prefix: a different command (tests)."""
        vehicles = [a for i, url in enumerate(urls) for a in ("--vehicle", f"{i}={url}")]
        return [*(prefix or child_argv("swarm-bridge", "sensors")), self.scenario_arg, *vehicles,
                f"--origin={origin_text(origin)}", *self.bus_args("sensors"), "--seed", str(self.cfg.seed),
                *self.rt_args(SITL_STAGE)]  # the cameras' source, as the stub's sensors are

    def recorder(self) -> list[str]:
        extra = (["--viewer"] if self.cfg.viewer else []) + (
            ["--serve", str(self.cfg.serve_port)] if self.cfg.serve_port is not None else [])
        if self.recorder_zid is not None:
            extra += ["--zenoh-id", self.recorder_zid]
        return child_argv("swarm-bridge", "record", "--rrd", str(self.rrd_path), *self.bus_args("recorder"),
                          "--scenario", self.scenario_arg, *extra)

    def recorder_env(self, inherited: dict[str, str]) -> dict[str, str]:
        """Extra environment of the recorder: its nice increment, its ZENOH_RUNTIME (unless the
        children's `inherited` environment sets one)."""
        env = {}
        if self.cfg.recorder_nice:
            env["SWARM_BRIDGE_NICE"] = str(self.cfg.recorder_nice)
        if self.cfg.recorder_zenoh_runtime and "ZENOH_RUNTIME" not in inherited:
            env["ZENOH_RUNTIME"] = self.cfg.recorder_zenoh_runtime
        return env

    @property
    def rrd_path(self) -> Path:
        return Path(self.cfg.rrd) if self.cfg.rrd else self.run_dir / "rehearsal.rrd"

    def agent_stop_grace(self) -> float | None:
        """A whole flight lands on the stop request: the mission's land timeout (else the default)."""
        flying = self.scenario.mission.takeoff or "--flight" in self.cfg.extra_agent_args
        return self.scenario.mission.land_timeout_s + 10.0 if flying else None
