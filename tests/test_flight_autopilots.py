"""Whole flights of real autopilot SITL builds: `swarm-bridge rehearse ... --sitl-binary`.

ArduCopter (../shared/autopilots/ardupilot/arducopter, or $SWARM_BRIDGE_ARDUCOPTER): skipped,
naming the missing build, where it does not exist. Kept bounded for CI: tetra4 (4 vehicles) in multirotor
mode, 40 s of formation. What must hold is what a user checks after a flight: exit 0, every
vehicle took off, flew the formation to within [mission] tolerance (level-frame max |b - b*|),
landed and disarmed, no failsafe, and no autopilot process is left behind.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest
from child_procs import autopilot_pids, communicate_and_stop

from swarm_bridge.autopilot_sitl import default_binary

CLI = [sys.executable, "-c", "import sys; from swarm_bridge.cli import main; sys.exit(main(sys.argv[1:]))"]
ARDUCOPTER = default_binary("ardupilot")
need_ardupilot = pytest.mark.skipif(ARDUCOPTER is None, reason="no ArduCopter SITL build (../shared/autopilots/ardupilot/"
                                    "arducopter or $SWARM_BRIDGE_ARDUCOPTER)")
pytestmark = pytest.mark.timeout(600)


def _sensors_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("swarm_bridge.commands.sensors") is not None


need_sensors = pytest.mark.skipif(not _sensors_available(), reason="swarm-bridge sensors (the ground-station sensors, "
                                  "#11 part 1) is not in this tree")


def _fly(tmp_path, *args, timeout=540):
    env = dict(os.environ, HOME=str(tmp_path))
    before = autopilot_pids()
    proc = subprocess.Popen(CLI + ["rehearse", *args, "--json", "--no-record", "--run-dir", str(tmp_path / "run")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
    out, err = communicate_and_stop(proc, timeout)
    time.sleep(0.5)
    left = autopilot_pids() - before
    assert not left, f"autopilot processes left behind: {left}"
    lines = out.strip().splitlines()
    assert lines, f"no stdout; stderr:\n{err[-3000:]}"
    return proc.returncode, json.loads(lines[-1]), err


def _assert_whole_flight(code, s, err):
    assert s["landed"], (s, err[-2000:])
    assert s["converged"] and s["bearing_error"] < s["tolerance"], s
    assert s["failsafe_events"] == 0 and not s["flight_failed"], s
    assert set(s["phase_times_s"]) >= {"preflight", "arm", "takeoff", "wait_swarm", "formation", "landing"}, s
    assert code == 0, (s, err[-2000:])


@need_sensors
@need_ardupilot
def test_arducopter_whole_flight(tmp_path):
    code, s, err = _fly(tmp_path, "tetra4", "--airframe", "multirotor", "--autopilot", "ardupilot",
                        "--sitl-binary", str(ARDUCOPTER), "--duration", "40")
    _assert_whole_flight(code, s, err)


def test_bad_autopilot_lists_are_one_line_errors(tmp_path):
    for args, text in ((["--autopilot", "px4,inav"], "'inav' is not one of"),
                       (["--autopilot", "px4,ardupilot"], "2 names for 4 vehicles"),
                       (["--autopilot", "px4,ardupilot,px4,px4"], "needs --sitl-binary")):
        p = subprocess.run(CLI + ["rehearse", "tetra4", "--airframe", "multirotor", *args,
                                  *(["--sitl-binary", "/nonexistent/px4"] if "inav" in args[1] or args[1].count(",") == 1 else [])],
                           capture_output=True, text=True, timeout=60, env=dict(os.environ, HOME=str(tmp_path)))
        assert p.returncode == 2 and text in p.stderr and "Traceback" not in p.stderr, p.stderr
