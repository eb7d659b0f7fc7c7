"""The command lines, bus settings and vehicle parameters of a rehearsal's children.
"""

from __future__ import annotations

from pathlib import Path

from controllers.scenario import load_scenario
from swarm_bridge import autopilot_profiles

from .rehearsal_children import child_argv
from .rehearsal_config import dump_toml, scenario_toml


class RehearsalArgv:
    """What `Rehearsal` hands its children (a mixin: it reads the configuration, scenario, run
    directory and bus security `Rehearsal.__init__` sets up).
    """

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

    def mavlink_url(self, i: int) -> str:
        """Agent i's MAVLink connection string (the bench overrides it to put a tap in between)."""
        return f"udpout:127.0.0.1:{self.base_port + i}"

    def agent_stop_grace(self) -> float | None:
        """A whole flight lands on the stop request: the mission's land timeout (else the default)."""
        flying = self.scenario.mission.takeoff or "--flight" in self.cfg.extra_agent_args
        return self.scenario.mission.land_timeout_s + 10.0 if flying else None
