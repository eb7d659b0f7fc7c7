"""`swarm-bridge fly` against ArduCopter SITL instances already running at homes it is not told.

The test plays the user: it starts 4 ArduCopter SITL processes itself (one working directory
each, distinct -I and --sysid, homes on a 12 m square about a point fly does not know, headings
0/90/180/270), then runs the real CLI with only their SERIAL0 URLs. fly must find them (both
links answer, one system id each), put the shared origin over the centroid of their homes, take
off, fly tetra4 to within [mission] tolerance (level-frame max |b - b*|), land and disarm every
vehicle, 0 failsafe events, exit 0, and leave none of its processes behind. Instance numbers are
reserved like `rehearse --sitl-binary` reserves them (a lock file per instance, ports free), so
this test cannot collide with a flight or another test; the instances are stopped even on failure.

Needs the build: $SWARM_BRIDGE_ARDUCOPTER or ../shared/autopilots/ardupilot/arducopter (skipped
with that reason otherwise).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from child_procs import communicate_and_stop

from controllers.geodesy import Geodetic, geodetic_to_ned, ned_to_geodetic
from swarm_bridge import procs
from swarm_bridge.autopilot_sitl import AutopilotFleet, Home, default_binary

CLI = [sys.executable, "-c", "import sys; from swarm_bridge.cli import main; sys.exit(main(sys.argv[1:]))"]
ARDUCOPTER = default_binary("ardupilot")
need_ardupilot = pytest.mark.skipif(ARDUCOPTER is None, reason="no ArduCopter SITL build (../shared/autopilots/ardupilot/"
                                    "arducopter or $SWARM_BRIDGE_ARDUCOPTER)")

FIELD = Geodetic(-35.363261, 149.165230, 584.0)  # where the "user" put the vehicles; fly is not told
HOMES_NE = np.array([[0.0, 0.0], [0.0, 12.0], [12.0, 0.0], [12.0, 12.0]])  # metres north, east of FIELD
YAWS = (0.0, 90.0, 180.0, 270.0)


def _run(args, tmp_path, timeout):
    env = dict(os.environ, HOME=str(tmp_path))
    proc = subprocess.Popen(CLI + ["fly", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True)
    out, err = communicate_and_stop(proc, timeout)
    time.sleep(0.5)
    try:  # nothing fly started may outlive it (its children share its session's process group)
        os.killpg(proc.pid, 0)
        left = True
    except ProcessLookupError:
        left = False
    assert not left, f"processes of fly's group {proc.pid} left behind"
    return proc.returncode, out, err


@need_ardupilot
@pytest.mark.timeout(600)
def test_fly_four_arducopters_started_by_hand(tmp_path):
    p = np.column_stack([HOMES_NE, np.zeros(len(HOMES_NE))])
    lat, lon, alt = ned_to_geodetic(p, FIELD)
    homes = [Home(float(lat[i]), float(lon[i]), float(alt[i]), YAWS[i]) for i in range(len(YAWS))]
    with procs.Supervisor(tmp_path / "sitl") as sup:
        fleet = AutopilotFleet(["ardupilot"] * 4, homes, {"ardupilot": ARDUCOPTER}, tmp_path / "sitl", sup)
        try:
            fleet.start()
            vehicles = sum((["--vehicle", f"{i}={fleet.agent_url(i)}"] for i in range(4)), [])
            rrd = tmp_path / "fly.rrd"
            code, out, err = _run(["tetra4", *vehicles, "--until-converged", "--duration", "120", "--json",
                                   "--rrd", str(rrd), "--run-dir", str(tmp_path / "run")], tmp_path, timeout=540)
            alive = [fleet.alive(i) for i in range(4)]
        finally:
            fleet.close()
    lines = out.strip().splitlines()
    assert lines, f"no stdout; stderr:\n{err[-3000:]}"
    s = json.loads(lines[-1])
    assert all(alive), f"an ArduCopter instance died during the flight: {alive}"
    # the origin fly found: above the centroid of the homes (the EKF puts each within ~0.2 m of
    # its --home; SITL GPS), at their altitude
    o = Geodetic.parse(s["origin"])
    d = geodetic_to_ned(o.lat_deg, o.lon_deg, o.alt_m, FIELD)
    np.testing.assert_allclose(d[:2], HOMES_NE.mean(axis=0), atol=0.5)
    assert abs(o.alt_m - FIELD.alt_m) < 1.0
    assert s["landed"], (s, err[-2000:])
    assert s["converged"] and s["bearing_error"] < s["tolerance"] == 0.01, s
    assert s["metrics_mode"] == "r3s1"
    assert s["failsafe_events"] == 0 and not s["flight_failed"], s
    assert set(s["phase_times_s"]) >= {"preflight", "arm", "takeoff", "wait_swarm", "formation", "landing"}, s
    assert rrd.is_file() and rrd.stat().st_size > 0 and s["recorder_lost"] == 0
    assert code == 0, (s, err[-2000:])
    assert "flight tetra4 (n=4" in err  # the table's title names a flight, not a rehearsal


def test_fly_bad_input_is_one_line(tmp_path):
    env = dict(os.environ, HOME=str(tmp_path))
    four = sum((["--vehicle", f"{i}=tcp:127.0.0.1:{1 + i}"] for i in range(4)), [])
    cases = [
        (["tetra4", "--vehicle", "0"], 2, "expected I=URL"),
        (["tetra4", "--vehicle", "0=tcp:127.0.0.1:1", "--vehicle", "0=tcp:127.0.0.1:2"], 2, "vehicle 0 given twice"),
        (["tetra4", *four, "--vehicle", "7=tcp:127.0.0.1:9"], 2, "--vehicle 7: scenario tetra4 has vehicles 0..3"),
        (["tetra4", "--vehicle", "0=tcp:127.0.0.1:1"], 2, "none given for 1"),
        (["tetra4", *four[:-2], "--vehicle", "3=serial:/dev/ttyS9"], 2, "give its --sensor-link 3=URL"),
        (["tetra4", *four, "--sensor-link", "5=tcp:127.0.0.1:9"], 2, "--sensor-link 5: no --vehicle 5"),
        (["tetra4", *four, "--origin", "91,0,0"], 2, "--origin"),
        (["tetra4", *four, "--rt-priority", "98"], 2, "--rt-priority"),
        # nothing listens on these ports: one line naming the vehicle, exit 1
        (["tetra4", *four, "--connect-timeout", "1"], 1, "--vehicle 0 (tcp:127.0.0.1:1): cannot connect within 1 s"),
    ]
    for args, want_code, text in cases:
        p = subprocess.run(CLI + ["fly", *args], capture_output=True, text=True, timeout=60, env=env)
        assert p.returncode == want_code and text in p.stderr, (args, p.returncode, p.stderr)
        assert "Traceback" not in p.stderr and p.stderr.strip().count("\n") <= 1, p.stderr
