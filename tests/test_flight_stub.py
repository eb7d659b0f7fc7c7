"""The whole flight against the stub, through telemetry: `swarm-bridge rehearse` of a scenario with
`[mission] takeoff = true` (tetra4 plus that section), for the stub's PX4 and ArduPilot flavours.

The stub starts on the ground, disarmed, each vehicle's local frame about its own home, with its
truth-fed sensors and its Clock off; `swarm-bridge sensors` reads every vehicle's MAVLink
telemetry (a second client of its UDP port) and publishes the Camera/Range/Clock the agents use;
each agent flies preflight, arm, takeoff, wait for the swarm, formation, landing. What must hold is
what a user checks: exit 0, every phase in order, landed and disarmed, converged within
[mission] tolerance, no failsafe, and the measurements came from the ground-station sensors
(their counters: every agent's exposures measured from telemetry; the stub published none).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from importlib import resources

import pytest

CLI = [sys.executable, "-c", "import sys; from swarm_bridge.cli import main; sys.exit(main(sys.argv[1:]))"]
pytestmark = pytest.mark.timeout(300)


def _scenario(tmp_path) -> str:
    base = resources.files("controllers").joinpath("scenarios", "tetra4.toml").read_text()
    path = tmp_path / "tetra4-takeoff.toml"
    path.write_text(base + "\n[mission]\ntakeoff = true\n")
    return str(path)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_stub_whole_flight_through_telemetry(tmp_path, autopilot):
    run = tmp_path / "run"
    p = subprocess.run(CLI + ["rehearse", _scenario(tmp_path), "--airframe", "multirotor", "--autopilot", autopilot,
                              "--duration", "20", "--json", "--rrd", str(tmp_path / "flight.rrd"), "--run-dir", str(run)],
                       capture_output=True, text=True, timeout=280, env=dict(os.environ, HOME=str(tmp_path)))
    lines = p.stdout.strip().splitlines()
    assert lines, p.stderr[-3000:]
    s = json.loads(lines[-1])
    assert s["autopilot"] == f"{autopilot} (stub)", s
    assert s["landed"] and s["flight_failed"] == [], (s, p.stderr[-2000:])
    assert list(s["phase_times_s"]) == ["preflight", "arm", "takeoff", "wait_swarm", "formation", "landing"], s
    assert s["converged"] and s["bearing_error"] < s["tolerance"] == 0.01 and s["metrics_mode"] == "r3s1", s
    assert s["failsafe_events"] == 0
    # the measurements: the ground-station sensors' counters (their newest periodic counters Event,
    # at most 10 s old; the stub ran --no-sensors --no-clock): every vehicle's telemetry read, every
    # agent measured on its 30 Hz camera grid (takeoff, 20 s of formation and landing: over 30 s
    # before the last counters)
    sens = s["sensors"]
    assert min(sens["telemetry"]) > 0 and sens["publish_errors"] == 0, sens
    assert min(sens["measured"]) > 30 * 20, sens
    assert (tmp_path / "flight.rrd").stat().st_size > 0 and s["recorder_lost"] == 0
    assert p.returncode == 0, (s, p.stderr[-2000:])


def test_stub_whole_flight_needs_the_multirotor(tmp_path):
    p = subprocess.run(CLI + ["rehearse", _scenario(tmp_path), "--airframe", "rigid-body"], capture_output=True,
                       text=True, timeout=60, env=dict(os.environ, HOME=str(tmp_path)))
    assert p.returncode == 2 and "[mission] takeoff" in p.stderr and "--airframe multirotor" in p.stderr, p.stderr
    assert "Traceback" not in p.stderr
