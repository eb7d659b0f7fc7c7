"""Whole flights (swarm_bridge.flight): the pure parts, and every phase against the stub SITL.

The stub flight: `Rehearsal` with the agents' `--flight` and the stub's `--on-ground` (vehicles landed,
disarmed below their start), so each agent goes through preflight
(no estimator status from the stub: judged by its position streams and home), arm, NAV_TAKEOFF
to its start height, waits until all vehicles are airborne, flies the formation, and lands and
disarms when the rehearsal stops it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers.scenario import load_scenario, parse_scenario
from swarm_bridge.bus import schema as S
from swarm_bridge.flight import ESTIMATE_NEEDED, FlightPlan, count_ready, estimate_ok, takeoff_heights


def test_estimate_needs_absolute_position_and_no_bad_bits():
    assert estimate_ok("px4", ESTIMATE_NEEDED) and estimate_ok("ardupilot", ESTIMATE_NEEDED | 8 | 256)
    assert not estimate_ok("ardupilot", ESTIMATE_NEEDED & ~16)  # no absolute horizontal position
    assert not estimate_ok("ardupilot", ESTIMATE_NEEDED | 128)  # constant-position mode (no GPS yet)
    assert not estimate_ok("ardupilot", ESTIMATE_NEEDED | 32768)  # GPS glitching
    assert not estimate_ok("px4", ESTIMATE_NEEDED | 2048)  # accelerometer error
    assert estimate_ok("px4", ESTIMATE_NEEDED | 32768)  # not a PX4 bit
    assert estimate_ok("px4", 0x3FF)  # what PX4 v1.16 SIH reports once aligned


def test_takeoff_heights_follow_the_initial_positions_or_the_mission():
    sc = load_scenario("pyramid5")
    p0, _ = sc.initial_state(0)
    np.testing.assert_allclose(takeoff_heights(sc), -p0[:, 2])
    sc5 = sc.with_overrides(mission=sc.mission.__class__(takeoff=True, takeoff_altitude_m=5.0, quorum=3))
    np.testing.assert_allclose(takeoff_heights(sc5), 5.0)
    plan = FlightPlan.from_scenario(sc5, 4)
    assert plan.height_m == 5.0 and plan.quorum == 3
    ground = parse_scenario('[formation]\npositions = [[0, 0, 0], [1, 0, 0]]\nbearing_edges = [[0, 1]]\n')
    with pytest.raises(ValueError, match="takeoff_altitude_m"):
        takeoff_heights(ground)


def test_quorum_counts_fresh_airborne_vehicles_waiting_or_flying():
    A, W, F = S.STATE_AIRBORNE, S.STATE_WAIT_SWARM, S.STATE_FORMATION
    now = 100.0
    peers = {0: (A | W, now), 1: (A | F, now - 1.0), 2: (W, now), 3: (A | W, now - 5.0), 4: (A | S.STATE_TAKEOFF, now)}
    assert count_ready(peers, now, fresh_s=2.0) == 2  # 2 on the ground, 3 stale, 4 still climbing


def _phases(events, agent):
    codes = [e.code for e in events if e.source == agent and 50 <= e.code <= 57]
    return codes


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_whole_flight_against_the_stub(tmp_path, autopilot):
    from swarm_bridge.rehearsal import Rehearsal, RehearsalConfig

    cfg = RehearsalConfig(scenario="tetra4", autopilot=autopilot, airframe="multirotor", duration=15.0,
                          extra_agent_args=("--flight",), extra_sitl_args=("--on-ground",), record=False,
                          run_dir=str(tmp_path / "run"))
    rh = Rehearsal(cfg)
    try:
        rh.start()
        rh.run()
    finally:
        rh.stop()
    s = rh.summary()
    n = rh.scenario.n
    order = [S.EventCode.PHASE_PREFLIGHT, S.EventCode.PHASE_ARM, S.EventCode.PHASE_TAKEOFF,
             S.EventCode.PHASE_WAIT_SWARM, S.EventCode.PHASE_FORMATION, S.EventCode.PHASE_LANDING,
             S.EventCode.PHASE_LANDED]
    for i in range(n):
        assert _phases(rh.events, i) == order, f"agent {i}: {[e.text for e in rh.events if e.source == i]}"
        last = rh.last_state[i]
        assert last.flags & S.STATE_LANDED and not last.flags & (S.STATE_ARMED | S.STATE_AIRBORNE)
    assert all(s["exit_codes"][f"agent{i}"] == 0 for i in range(n)), s["exit_codes"]
    assert s["failsafe_events"] == 0
    # the formation metrics cover the formation phase only (not the takeoff or the landing)
    assert s["bearing_error"] < 1e-2, s


def test_ekf_status_report_is_decoded_outside_the_common_dialect():
    """ArduPilot's EKF_STATUS_REPORT (193, ardupilotmega) reaches the link as pymavlink's
    UNKNOWN_193 without a header: its flags come from the payload, its system id from the frame."""
    import os

    os.environ["MAVLINK20"] = "1"
    from pymavlink.dialects.v20 import ardupilotmega as apm

    from swarm_bridge.mavlink_link import VehicleLink

    for sysid, expect in ((3, 0x237), (4, None)):
        m = apm.MAVLink(None, srcSystem=sysid, srcComponent=1)
        buf = apm.MAVLink_ekf_status_report_message(flags=0x237, velocity_variance=0.1, pos_horiz_variance=0.2,
                                                   pos_vert_variance=0.3, compass_variance=0.0,
                                                   terrain_alt_variance=0.0).pack(m)
        with VehicleLink("udpout:127.0.0.1:9", flight=True) as link:
            link.receiver.target_system = 3
            for msg in link.mav.parse_buffer(buf):
                link.receiver.handle(msg)
            assert link.tel.ekf_flags == expect  # another system's report is not ours
