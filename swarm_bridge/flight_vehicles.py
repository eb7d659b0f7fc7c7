"""The vehicles of a whole flight and their links (`FlightVehicles`), one of:

- the stub playing PX4 or ArduPilot the way a real autopilot runs (`stub`: one `swarm-sitl` on
  the ground, disarmed, each vehicle's local frame about its own home, no truth-fed sensors and
  no Clock), reached on its UDP ports like a rehearsal's stub;
- N autopilot SITL processes (`binaries`: swarm_bridge.autopilot_sitl.AutopilotFleet:
  ArduCopter, PX4 SIH, or a mix, one per vehicle at its home below its [initial] position
  about the shared origin);
- vehicles already running (`urls`, `sensor_urls`: `swarm-bridge fly`).

Each vehicle has two links: the agent's (`agent_url`) and the ground-station sensors'
(`sensors_url`). Also the CPU each vehicle's processes used (`cpu_per_vehicle`).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Callable

from controllers.geodesy import Geodetic
from controllers.scenario import Scenario
from swarm_bridge import procs

from .autopilot_sitl import AutopilotFleet, cpu_seconds, homes_from_scenario
from .errors import UserError
from .rehearsal_argv import ChildArgs, stub_url
from .rehearsal_children import SITL_READY


class FlightVehicles:
    """kinds: autopilot per vehicle; binaries: kind -> SITL build (launch them) or urls: agent i
    -> MAVLink URL of a running vehicle and sensor_urls: its second link; stub: the stub."""

    def __init__(self, scenario: Scenario, kinds: list[str], binaries: dict | None = None,
                 urls: dict[int, str] | None = None, sensor_urls: dict[int, str] | None = None, stub: bool = False,
                 px4_rtk: bool = False):
        n = scenario.n
        if urls is not None and sorted(urls) != list(range(n)):
            extra = sorted(set(urls) - set(range(n)))
            if extra:
                raise UserError(f"--vehicle {extra[0]}: scenario {scenario.name} has vehicles 0..{n - 1}")
            missing = sorted(set(range(n)) - set(urls))
            raise UserError(f"--vehicle: scenario {scenario.name} has {n} vehicles; none given for {missing[0]} "
                            f"(give --vehicle I=URL for I in 0..{n - 1})")
        self.scenario = scenario
        self.kinds = kinds
        self.binaries = binaries or {}
        self.urls = urls
        self.sensor_urls = sensor_urls or {}
        self.stub = stub
        self.px4_rtk = px4_rtk  # PX4 SIH with the RTK receiver of its ground truth (AutopilotFleet)
        self.fleet: AutopilotFleet | None = None
        self.base_port: int | None = None  # the stub's

    def agent_url(self, i: int) -> str:
        if self.stub:
            return stub_url(self.base_port, i)
        return self.urls[i] if self.urls is not None else self.fleet.agent_url(i)

    def sensors_url(self, i: int) -> str:
        """The ground-station sensors' own link to vehicle i (the stub answers every client of a port)."""
        if self.stub:
            return stub_url(self.base_port, i)
        return self.sensor_urls[i] if self.urls is not None else self.fleet.sensors_url(i)

    def start(self, sup: procs.Supervisor, args: ChildArgs, origin: Geodetic, base_port: int, run_dir: Path,
              ready_timeout: float, note: Callable[[str], None]) -> None:
        """Launch the stub or the autopilots (nothing for running vehicles) and wait until they
        are ready; note(text): the autopilots' instances."""
        self.base_port = base_port
        if self.stub:
            sup.start("sitl", args.sitl(base_port, on_ground_about=origin), ready=SITL_READY, ready_timeout=ready_timeout)
        elif self.urls is None:
            self.fleet = AutopilotFleet(self.kinds, homes_from_scenario(self.scenario, origin), self.binaries, run_dir, sup,
                                        px4_rtk=self.px4_rtk)
            self.fleet.start()
            self.fleet.wait_ready(ready_timeout)
            note("autopilots: " + ", ".join(f"{i}:{k}#{self.fleet.instance(i)}" for i, k in enumerate(self.kinds)))

    def lost(self) -> set[int]:
        """Vehicles whose autopilot SITL process exited while the run was not stopping it."""
        if self.fleet is None:
            return set()
        return {i for i, c in enumerate(self.fleet.children) if not c.stopping and c.poll() is not None}

    def watch(self) -> list[str]:
        """The children whose exit ends the start-up: the stub (an autopilot's is one vehicle lost)."""
        return ["sitl"] if self.stub else []

    def label(self) -> str:
        """The summary's `autopilot`."""
        if not self.kinds:
            return "running vehicles"
        return f"{self.kinds[0]} (stub)" if self.stub else ",".join(self.kinds)

    def instances(self) -> list[int] | None:
        """The autopilot SITL instance number per vehicle (None unless this run launched them)."""
        return None if self.fleet is None else [self.fleet.instance(i) for i in range(len(self.kinds))]

    def close(self) -> None:
        if self.fleet is not None:
            self.fleet.close()


def cpu_per_vehicle(children: list[procs.Child], kinds: list[str]) -> dict[str, Any]:
    """Cores used per process (over its lifetime so far), averaged per kind of process: each
    autopilot kind (`ap<i>` children), the agents, the sensors, the stub (one process for every
    vehicle)."""
    now = time.time()
    by: dict[str, list[float]] = {}
    for c in children:
        if c.poll() is not None:
            continue
        if c.name.startswith("ap"):
            key = kinds[int(c.name[2:])]
        elif c.name.startswith("agent"):
            key = "agent"
        elif c.name in ("sensors", "sitl"):
            key = "stub" if c.name == "sitl" else "sensors"
        elif c.name == "gnss":
            key = "px4_gnss"  # one process for every PX4 vehicle
        else:
            continue
        cpu = cpu_seconds(c.pid)
        if math.isfinite(cpu) and now > c.started_wall:
            by.setdefault(key, []).append(cpu / (now - c.started_wall))
    return {k: round(sum(v) / len(v), 4) for k, v in by.items()}
