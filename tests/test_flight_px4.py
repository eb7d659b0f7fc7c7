"""Whole flights of PX4 SIH (`rehearse --autopilot px4 --sitl-binary ...`), alone and in a mixed fleet with ArduCopter.

The builds: ../shared/autopilots/px4/bin/px4 (or $SWARM_BRIDGE_PX4) and, for the mixed fleet,
../shared/autopilots/ardupilot/arducopter (or $SWARM_BRIDGE_ARDUCOPTER); each test is skipped,
naming the missing build, where one does not exist. One flight per fleet (tetra4, 40 s of
formation; 93 s wall for PX4, 119 s mixed) serves two tests:

- the flight itself: every vehicle took off, waited for the swarm, flew the formation, landed
  and disarmed, no vehicle failed, every agent exited 0, no autopilot process is left behind,
  and the formation law reduced the level-frame bearing error (a gradient flow of the bearing
  potential decreases it);
- convergence to [mission] tolerance with 0 failsafes and exit 0 (the issue's bar). On PX4 SIH
  this is not reached (docs/flying.md, "PX4 SIH: its IMU noise, and the RTK receiver a formation
  needs"): marked xfail strict, so it reports as an expected failure until a change makes it
  pass, and then fails until the mark is removed.
"""

from __future__ import annotations

import json

import pytest

from swarm_bridge.autopilot_sitl import default_binary
from test_flight_autopilots import ARDUCOPTER, _fly, need_ardupilot, need_sensors

PX4 = default_binary("px4")
need_px4 = pytest.mark.skipif(PX4 is None, reason="no PX4 SITL build (../shared/autopilots/px4/bin/px4 or $SWARM_BRIDGE_PX4)")
pytestmark = pytest.mark.timeout(600)

MIXED = "px4,ardupilot,px4,ardupilot"
_PX4_LIMIT = ("PX4 v1.16.2 SIH's IMU noise under thrust (gyro 0.14 rad/s, accelerometer 1.7 m/s^2 per 4 ms sample) and "
              "its GPS model (0.9 m, 0.4 m/s) leave EKF2's tilt off by 31-49 mrad: a vehicle holding a position wanders "
              "0.4-0.6 m, and level-frame max |b - b*| stays at 0.2-0.3 (docs/flying.md)")
_flights: dict[str, tuple] = {}


def _flight(tmp_path_factory, kinds: str) -> tuple:
    """The tetra4 whole flight of `kinds`, flown once per test session: (exit code, summary, stderr)."""
    if kinds not in _flights:
        tmp = tmp_path_factory.mktemp("flight")
        bins = [f"px4={PX4}"] + ([f"ardupilot={ARDUCOPTER}"] if "ardupilot" in kinds else [])
        args = ["tetra4", "--airframe", "multirotor", "--autopilot", kinds, "--duration", "40"]
        for b in bins:
            args += ["--sitl-binary", b]
        _flights[kinds] = _fly(tmp, *args)  # asserts no autopilot process is left behind
        print(kinds, json.dumps(_flights[kinds][1]))  # the numbers docs/flying.md quotes (pytest -s)
    return _flights[kinds]


def _assert_flown(code, s, err, kinds: str):
    assert s["autopilot"] == (kinds if "," in kinds else ",".join([kinds] * 4)), s
    assert s["landed"], (s, err[-2000:])  # every vehicle's last State LANDED, disarmed, not airborne
    assert not s["flight_failed"], s
    assert set(s["phase_times_s"]) >= {"preflight", "arm", "takeoff", "wait_swarm", "formation", "landing"}, s
    assert s["phase_times_s"]["formation"] >= 40.0 - 1.0, s  # the whole --duration (State period slack)
    assert all(c == 0 for name, c in s["exit_codes"].items() if name.startswith("agent")), s["exit_codes"]
    assert s["bearing_error_initial"] > s["bearing_error"], s
    assert {k for k in s["cpu_per_vehicle"]} >= set(kinds.split(",")) | {"agent", "sensors"}, s


def _assert_converged(code, s, err):
    assert s["converged"] and s["bearing_error"] < s["tolerance"], s
    assert s["failsafe_events"] == 0, s
    assert code == 0, (s, err[-2000:])


@need_sensors
@need_px4
def test_px4_whole_flight(tmp_path_factory):
    _assert_flown(*_flight(tmp_path_factory, "px4"), "px4")


@need_sensors
@need_px4
@pytest.mark.xfail(strict=True, reason=_PX4_LIMIT)
def test_px4_flight_converges(tmp_path_factory):
    _assert_converged(*_flight(tmp_path_factory, "px4"))


@need_sensors
@need_ardupilot
@need_px4
def test_mixed_px4_ardupilot_whole_flight(tmp_path_factory):
    _assert_flown(*_flight(tmp_path_factory, MIXED), MIXED)


@need_sensors
@need_ardupilot
@need_px4
@pytest.mark.xfail(strict=True, reason=_PX4_LIMIT)
def test_mixed_px4_ardupilot_flight_converges(tmp_path_factory):
    _assert_converged(*_flight(tmp_path_factory, MIXED))
