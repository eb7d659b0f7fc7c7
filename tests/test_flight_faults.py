"""Faults in whole flights (swarm_bridge.flight_rehearsal): a vehicle that refuses to arm, an
autopilot killed mid-formation, one vehicle's telemetry stalled.

- Quorum (the stub SITL, its sensors and clock off, `swarm-bridge sensors` reading its MAVLink
  telemetry: the `fly` path of FlightRehearsal): vehicle 3 of tetra4 refuses to arm (`swarm-sitl
  --refuse-arm 3`). With [mission] quorum = 3 the other three take off, fly the formation, are
  measured alone (the monitor's sub-formation) and land: exit 3 (completed with faults). With the
  default quorum (all 4) the run fails at once instead of waiting: exit 1, nothing airborne left.
- Real ArduCopter (../shared/autopilots/ardupilot/arducopter or $SWARM_BRIDGE_ARDUCOPTER; skipped
  naming the missing build): one flight of tetra4, in order
  1. vehicle 1's telemetry to the ground-station sensors stalled (a TCP relay this test puts
     between the sensors and its SERIAL1, paused): it is not measured and measures nothing (the
     sensors' stale counter), its agent holds (STALE) instead of acting on old data, and resumes;
  2. vehicle 2's ArduCopter SIGKILLed: its agent reports HEARTBEAT_LOST and exits 3, it leaves
     the formation's metrics, the others converge and land; the run ends with exit 3 and no
     autopilot process left.
"""

from __future__ import annotations

import os
import signal
import socket
import threading
import time

import numpy as np
import pytest

from controllers.geodesy import Geodetic
from swarm_bridge.autopilot_sitl import default_binary
from swarm_bridge.bus import schema as S
from swarm_bridge.commands.rehearse import exit_code
from swarm_bridge.flight_rehearsal import EXIT_DEGRADED, FlightRehearsal
from swarm_bridge.rehearsal import RehearsalConfig, RehearsalError, scenario_toml

pytestmark = pytest.mark.timeout(600)

ARDUCOPTER = default_binary("ardupilot")
need_ardupilot = pytest.mark.skipif(ARDUCOPTER is None, reason="no ArduCopter SITL build (../shared/autopilots/ardupilot/"
                                    "arducopter or $SWARM_BRIDGE_ARDUCOPTER)")
STUB_ORIGIN = Geodetic(47.397742, 8.545594, 488.0)  # swarm-sitl's default --origin


def _scenario(tmp_path, mission: str = "") -> str:
    from controllers.scenario import load_scenario

    path = tmp_path / "tetra4.toml"
    path.write_text(scenario_toml(load_scenario("tetra4")) + ("\n[mission]\n" + mission if mission else ""))
    return str(path)


def _autopilot_pids() -> set[int]:
    out = set()
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                if os.readlink(f"/proc/{d}/exe").endswith("/arducopter"):
                    out.add(int(d))
            except OSError:
                pass
    return out


# ------------------------------------------------------------------ the monitor's sub-formation

def test_monitor_judges_the_vehicles_that_fly():
    """Vehicle 3 is far off its target; excluded (failed), the rows are the sub-formation of
    0, 1, 2 at their targets: bearing error 0 to rounding. With quorum 3 the rows start without it."""
    from controllers.scenario import load_scenario
    from swarm_bridge.monitor import AgentSample, MonitorCore

    sc = load_scenario("tetra4")
    p = np.array(sc.p_target, dtype=float)
    p[3] += [3.0, -2.0, 1.0]
    R = np.asarray(sc.R_target)

    def feed(core, t, agents):
        for i in agents:
            core.on_state(AgentSample(agent=i, t_sim=t, p_ned=p[i], R_ned_body=R[i]))

    core = MonitorCore(sc, grid_dt=0.1)
    for k in range(5):
        feed(core, 0.1 * k, range(4))
    assert core.rows and core.rows[-1].bearing_error > 0.1 and core.rows[-1].worst_agent in range(4)
    assert core.exclude(3) and not core.exclude(3)
    for k in range(5, 10):
        feed(core, 0.1 * k, range(4))
    assert core.rows[-1].bearing_error < 1e-12 and core.rows[-1].n_reporting == 3
    assert core.rows[-1].worst_agent in (0, 1, 2)

    late = MonitorCore(sc, grid_dt=0.1, quorum=3)  # vehicle 3 never reports
    for k in range(5):
        feed(late, 0.1 * k, range(3))
    assert late.rows and late.rows[-1].bearing_error < 1e-12
    assert not MonitorCore(sc, grid_dt=0.1).on_state(AgentSample(agent=0, t_sim=0.0, p_ned=p[0], R_ned_body=R[0]))


# ------------------------------------------------------------------ quorum (stub)

def _stub_flight(tmp_path, mission: str, duration: float):
    from sitl.testing import SitlProcess, free_udp_base

    scen = _scenario(tmp_path, mission)
    base = free_udp_base(4)
    urls = {i: f"udpout:127.0.0.1:{base + i}" for i in range(4)}
    with SitlProcess(scen, "--base-port", str(base), "--autopilot", "ardupilot", "--airframe", "multirotor",
                     "--on-ground", "--local-frame", "home", "--refuse-arm", "3") as sp:
        cfg = RehearsalConfig(scenario=scen, airframe="multirotor", duration=duration, record=False,
                              run_dir=str(tmp_path / "run"))
        rh = FlightRehearsal(cfg, kinds=["ardupilot"] * 4, urls=urls, sensor_urls=dict(urls), origin=STUB_ORIGIN)
        error = None
        try:
            rh.start()
            rh.run()
        except RehearsalError as e:
            error = str(e)
        finally:
            rh.stop()
        assert sp.proc.poll() is None, sp.stderr_text[-2000:]
    s = rh.summary()
    if error and "error" not in s:
        s["error"] = error
    assert all(c.poll() is not None for c in rh.sup.children)
    return rh, s


def test_quorum_three_of_four_fly_without_the_one_that_refuses_to_arm(tmp_path):
    rh, s = _stub_flight(tmp_path, "quorum = 3\n", duration=25.0)
    refused = [e.text for e in rh.events if e.source == 3 and e.code == S.EventCode.FLIGHT_FAILED]
    assert refused and "arm refused" in refused[0], [e.text for e in rh.events if e.source == 3]
    assert s["flight_failed"] == [3] and s["vehicles_lost"] == [], s
    assert s["formation_vehicles"] == [0, 1, 2], s
    # judged on the three that fly: their sub-formation (6 bearing edges) converged
    assert s["converged"] and s["bearing_error"] < s["tolerance"], s
    assert s["landed_vehicles"] == [0, 1, 2] and not s["landed"], s
    assert s["on_ground"] == [0, 1, 2, 3], s  # vehicle 3 never left the ground, disarmed
    assert s["failsafe_events"] == 0, s
    assert exit_code(s) == EXIT_DEGRADED
    for i in range(3):
        phases = [e.code for e in rh.events if e.source == i and e.code == S.EventCode.PHASE_FORMATION]
        assert phases, f"agent {i} never flew the formation"


def test_default_quorum_fails_at_once_when_a_vehicle_cannot_fly(tmp_path):
    t0 = time.monotonic()
    rh, s = _stub_flight(tmp_path, "", duration=25.0)
    assert "only 3 of 4 vehicles can fly" in s.get("error", ""), s
    assert "arm refused" in s["error"], s
    assert exit_code(s) == 1
    assert time.monotonic() - t0 < rh.scenario.mission.wait_timeout_s  # it did not wait for the swarm
    assert s["on_ground"] == [0, 1, 2, 3], s  # the ones that had taken off landed on the stop path


def test_flight_exit_codes():
    from swarm_bridge.flight_rehearsal import flight_exit_code

    clean = {"n": 3, "converged": True, "landed": True, "failsafe_events": 0, "flight_failed": [], "vehicles_lost": [],
             "on_ground": [0, 1, 2], "formation_vehicles": [0, 1, 2], "dead_agents": {}}
    assert flight_exit_code(clean) == 0
    lost = dict(clean, landed=False, flight_failed=[2], vehicles_lost=[2], on_ground=[0, 1], failsafe_events=1,
                formation_vehicles=[0, 1], dead_agents={"agent2": 3})
    assert flight_exit_code(lost) == EXIT_DEGRADED  # the others converged and landed without it
    assert flight_exit_code(dict(clean, failsafe_events=1)) == EXIT_DEGRADED  # a stall that recovered
    assert flight_exit_code(dict(lost, converged=False)) == 1
    assert flight_exit_code(dict(lost, on_ground=[0])) == 1  # a survivor still in the air
    assert flight_exit_code(dict(lost, dead_agents={"agent2": 1})) == 1  # an agent crashed, its vehicle flies on
    assert flight_exit_code(dict(lost, error="sensors: exited")) == 1
