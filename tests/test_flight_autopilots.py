"""Whole flights of real autopilot SITL builds: `swarm-bridge rehearse ... --sitl-binary`.

ArduCopter (../shared/autopilots/ardupilot/arducopter, or $SWARM_BRIDGE_ARDUCOPTER) and PX4 SIH
(../shared/autopilots/px4/bin/px4, or $SWARM_BRIDGE_PX4): each test is skipped, naming the
missing build, where it does not exist. Kept bounded for CI: tetra4 (4 vehicles) in multirotor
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

from swarm_bridge.autopilot_sitl import default_binary

CLI = [sys.executable, "-c", "import sys; from swarm_bridge.cli import main; sys.exit(main(sys.argv[1:]))"]
ARDUCOPTER = default_binary("ardupilot")
PX4 = default_binary("px4")
need_ardupilot = pytest.mark.skipif(ARDUCOPTER is None, reason="no ArduCopter SITL build (../shared/autopilots/ardupilot/"
                                    "arducopter or $SWARM_BRIDGE_ARDUCOPTER)")
need_px4 = pytest.mark.skipif(PX4 is None, reason="no PX4 SITL build (../shared/autopilots/px4/bin/px4 or $SWARM_BRIDGE_PX4)")
pytestmark = pytest.mark.timeout(600)


def _sensors_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("swarm_bridge.commands.sensors") is not None


need_sensors = pytest.mark.skipif(not _sensors_available(), reason="swarm-bridge sensors (the ground-station sensors, "
                                  "#11 part 1) is not in this tree")


def _autopilot_pids() -> set[int]:
    out = set()
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                exe = os.readlink(f"/proc/{d}/exe")
            except OSError:
                continue
            if exe.endswith("/arducopter") or exe.endswith("/px4"):
                out.add(int(d))
    return out


def _fly(tmp_path, *args, timeout=540):
    env = dict(os.environ, HOME=str(tmp_path))
    before = _autopilot_pids()
    proc = subprocess.Popen(CLI + ["rehearse", *args, "--json", "--no-record", "--run-dir", str(tmp_path / "run")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.send_signal(15)
            try:
                proc.wait(120)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, 9)
                proc.wait(10)
    time.sleep(0.5)
    left = _autopilot_pids() - before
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


@need_sensors
@need_px4
def test_px4_whole_flight(tmp_path):
    code, s, err = _fly(tmp_path, "tetra4", "--airframe", "multirotor", "--autopilot", "px4",
                        "--sitl-binary", str(PX4), "--duration", "40")
    _assert_whole_flight(code, s, err)


@need_sensors
@need_ardupilot
@need_px4
def test_mixed_fleet_whole_flight(tmp_path):
    code, s, err = _fly(tmp_path, "tetra4", "--airframe", "multirotor", "--autopilot", "px4,ardupilot,px4,ardupilot",
                        "--sitl-binary", f"ardupilot={ARDUCOPTER}", "--sitl-binary", f"px4={PX4}", "--duration", "40")
    _assert_whole_flight(code, s, err)


def test_bad_autopilot_lists_are_one_line_errors(tmp_path):
    for args, text in ((["--autopilot", "px4,inav"], "'inav' is not one of"),
                       (["--autopilot", "px4,ardupilot"], "2 names for 4 vehicles"),
                       (["--autopilot", "px4,ardupilot,px4,px4"], "needs --sitl-binary")):
        p = subprocess.run(CLI + ["rehearse", "tetra4", "--airframe", "multirotor", *args,
                                  *(["--sitl-binary", "/nonexistent/px4"] if "inav" in args[1] or args[1].count(",") == 1 else [])],
                           capture_output=True, text=True, timeout=60, env=dict(os.environ, HOME=str(tmp_path)))
        assert p.returncode == 2 and text in p.stderr and "Traceback" not in p.stderr, p.stderr


@need_sensors
@need_ardupilot
def test_one_autopilot_killed_mid_formation_the_others_fly_on_and_land(tmp_path):
    """ArduCopter vehicle 1's process is SIGKILLed 10 s into the formation: its agent reports the
    lost HEARTBEAT and exits 3; the other three keep flying the formation and land at the end."""
    import signal

    from swarm_bridge.autopilot_sitl import resolve_binaries
    from swarm_bridge.bus import schema as S
    from swarm_bridge.flight_rehearsal import FlightRehearsal
    from swarm_bridge.rehearsal import RehearsalConfig

    before = _autopilot_pids()
    cfg = RehearsalConfig(scenario="tetra4", airframe="multirotor", duration=30.0, record=False,
                          run_dir=str(tmp_path / "run"))
    rh = FlightRehearsal(cfg, kinds=["ardupilot"] * 4, binaries=resolve_binaries([str(ARDUCOPTER)], ["ardupilot"]))
    try:
        rh.start()
        rh.run(duration=10.0)
        rh.sup.get("ap1").signal_group(signal.SIGKILL)
        rh.run(duration=30.0)
    finally:
        rh.stop()
    s = rh.summary()
    assert s["exit_codes"]["agent1"] == 3, s["exit_codes"]
    assert any(e.source == 1 and e.code == S.EventCode.HEARTBEAT_LOST for e in rh.events)
    for i in (0, 2, 3):
        st = rh.last_state[i]
        assert st.flags & S.STATE_LANDED and not st.flags & S.STATE_ARMED, (i, S.STATE_FLAG_NAMES, st.flags)
        assert s["exit_codes"][f"agent{i}"] == 0
    assert not s["landed"]  # vehicle 1 never landed under our control
    time.sleep(0.5)
    assert not (_autopilot_pids() - before)


@need_sensors
@need_ardupilot
def test_fly_against_arducopter_started_by_hand_at_homes_it_is_not_told(tmp_path):
    """4 ArduCopter SITL processes started outside swarm-bridge, 1.2 km from the default origin;
    `swarm-bridge fly` finds the shared origin from vehicle 0's HOME_POSITION and flies them."""
    from controllers.geodesy import Geodetic
    from controllers.scenario import load_scenario
    from swarm_bridge import procs
    from swarm_bridge.autopilot_sitl import AutopilotFleet, homes_from_scenario, resolve_binaries

    before = _autopilot_pids()
    sc = load_scenario("tetra4")
    elsewhere = Geodetic(-35.352, 149.170, 600.0)
    with procs.Supervisor(tmp_path / "sitl") as sup:
        fleet = AutopilotFleet(["ardupilot"] * 4, homes_from_scenario(sc, elsewhere),
                               resolve_binaries([str(ARDUCOPTER)], ["ardupilot"]), tmp_path / "sitl", sup)
        try:
            fleet.start()
            env = dict(os.environ, HOME=str(tmp_path))
            args = ["fly", "tetra4", "--duration", "30", "--json", "--no-record", "--run-dir", str(tmp_path / "run")]
            for i in range(4):
                args += ["--vehicle", f"{i}={fleet.agent_url(i)}"]
            p = subprocess.run(CLI + args, capture_output=True, text=True, timeout=480, env=env)
        finally:
            fleet.close()
    lines = p.stdout.strip().splitlines()
    assert lines, p.stderr[-3000:]
    s = json.loads(lines[-1])
    lat, lon, _ = (float(v) for v in s["origin"].split(","))
    assert abs(lat - elsewhere.lat_deg) < 1e-4 and abs(lon - elsewhere.lon_deg) < 1e-4  # vehicle 0's home
    _assert_whole_flight(p.returncode, s, p.stderr)
    time.sleep(0.5)
    assert not (_autopilot_pids() - before)
