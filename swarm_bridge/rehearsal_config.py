"""What a rehearsal takes: `RehearsalConfig` (everything `swarm-bridge rehearse` accepts), the choices
it validates (`check_config`), its run directory (`open_run_dir`), the scenario written back as TOML
for the children, and `RehearsalError`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from controllers.law_registry import LAW_SPECS
from controllers.scenario import Scenario
from swarm_bridge import autopilot_profiles
from swarm_bridge.errors import UserError
from swarm_bridge.realtime import BASE_RANGE


AUTOPILOTS = autopilot_profiles.NAMES
AIRFRAMES = ("rigid-body", "multirotor")
LAWS = LAW_SPECS  # the law names (controllers/law_registry.py)

class RehearsalError(RuntimeError):
    """The rehearsal could not run (a child failed to start, the SITL died, ...). One message,
    possibly followed by the failing child's log tail."""


ZENOH_RUNTIME_LEAN = ("(rx: (worker_threads: 1), tx: (worker_threads: 1), app: (worker_threads: 1), "
                      "acc: (handover: app), net: (handover: app))")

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
    control_hz: float | None = None  # override [control] rate_hz
    camera_hz: float | None = None  # override [sensors] rate_hz (cameras and ranges)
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
    # accept/net work handed over to app (less CPU per message: tests/bench/bench_hub.py; a full
    # hand-over deadlocks).
    # None: zenoh's defaults. An explicit ZENOH_RUNTIME in the environment always wins.
    hub_zenoh_runtime: str | None = ZENOH_RUNTIME_LEAN
    recorder_zenoh_runtime: str | None = ZENOH_RUNTIME_LEAN
    # the hub forwards to the recorder without the express flag (batched: fewer frames, less CPU
    # on both sides per message; the recorder needs throughput, not latency). Agents unaffected.
    recorder_batched: bool = True
    # ... and to each process hosting several agents (DROP kept): its many express frames, one
    # per message, would otherwise overflow the router's queue towards it in a busy moment
    hosts_batched: bool = True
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
    # SCHED_FIFO priority (swarm_bridge.realtime) of the latency path: the agents, the SITL and the
    # hub's router threads (not the monitor, the recorder or the sensors of a flight). None: normal
    rt_priority: int | None = None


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


MAX_RATE_HZ = 1000.0  # --control-hz / --camera-hz


def scenario_overrides(cfg: RehearsalConfig) -> dict[str, dict[str, Any]]:
    """{TOML table: {key: value}} of what --law, --control-hz and --camera-hz override."""
    out: dict[str, dict[str, Any]] = {}
    if cfg.law is not None:
        out.setdefault("control", {})["law"] = cfg.law
    if cfg.control_hz is not None:
        out.setdefault("control", {})["rate_hz"] = float(cfg.control_hz)
    if cfg.camera_hz is not None:
        out.setdefault("sensors", {})["rate_hz"] = float(cfg.camera_hz)
    return out


def with_overrides(cfg: RehearsalConfig, scn: Scenario) -> Scenario:
    """The scenario with the command line's overrides applied (the same ones the children's
    TOML gets: `scenario_overrides`)."""
    over = scenario_overrides(cfg)
    parts = {table: dataclasses.replace(getattr(scn, table), **kv) for table, kv in over.items()}
    return scn.with_overrides(**parts) if parts else scn


def _positive(value: Any) -> bool:
    return value > 0 and math.isfinite(value)


def check_config(cfg: RehearsalConfig) -> None:
    """UserError (one line naming the option) for a configuration no rehearsal can run, before
    anything starts."""
    if cfg.autopilot not in AUTOPILOTS:
        raise UserError(f"--autopilot {cfg.autopilot!r}: one of {', '.join(AUTOPILOTS)}")
    if cfg.airframe not in AIRFRAMES:
        raise UserError(f"--airframe {cfg.airframe!r}: one of {', '.join(AIRFRAMES)}")
    if cfg.law is not None and cfg.law not in LAWS:
        raise UserError(f"--law {cfg.law!r}: one of {', '.join(LAWS)}")
    for flag, hz in (("--control-hz", cfg.control_hz), ("--camera-hz", cfg.camera_hz)):
        if hz is not None and not (_positive(hz) and hz <= MAX_RATE_HZ):
            raise UserError(f"{flag} {hz!r}: must be a rate in Hz, above 0 and at most {MAX_RATE_HZ:g}")
    if not _positive(cfg.speedup):
        raise UserError(f"--speedup {cfg.speedup!r}: must be a positive number")
    if cfg.duration is not None and not _positive(cfg.duration):
        raise UserError(f"--duration {cfg.duration!r}: must be a positive number of sim seconds")
    if cfg.until_converged_s is not None and not _positive(cfg.until_converged_s):
        raise UserError(f"--until-converged {cfg.until_converged_s!r}: must be a positive number of sim seconds")
    if cfg.rt_priority is not None and not (isinstance(cfg.rt_priority, int)
                                            and BASE_RANGE[0] <= cfg.rt_priority <= BASE_RANGE[1]):
        raise UserError(f"--rt-priority {cfg.rt_priority!r}: must be an integer in {BASE_RANGE[0]}..{BASE_RANGE[1]}")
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
    if cfg.serve_port is not None:
        from .rehearsal_children import _check_tcp_port_free

        _check_tcp_port_free(cfg.serve_port, "--serve")


def open_run_dir(cfg: RehearsalConfig) -> Path:
    """cfg.run_dir, created if needed, or a fresh temporary directory; UserError if unusable."""
    if cfg.run_dir and (Path(cfg.run_dir).exists() and not Path(cfg.run_dir).is_dir()):
        raise UserError(f"--run-dir {cfg.run_dir}: exists and is not a directory")
    run_dir = Path(cfg.run_dir) if cfg.run_dir else Path(tempfile.mkdtemp(prefix="swarm-rehearse-"))
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"--run-dir {cfg.run_dir}: cannot create: {e.strerror or e}") from None
    if not os.access(run_dir, os.W_OK | os.X_OK):
        raise UserError(f"--run-dir {cfg.run_dir}: not writable")
    return run_dir
