"""Autopilot profiles: the PX4 and ArduPilot numbers against the MAVLink reference, and a third
flavour defined only here that the SITL stub plays and the bridge's link flies (a new flavour is
one `AutopilotProfile`, nothing else)."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from swarm_bridge import autopilot_profiles as ap
from swarm_bridge.autopilot_profiles import ARDUPILOT, PROFILES, PX4, AutopilotProfile, Mode, ParamSpec


def test_px4_numbers_are_mavlinks():
    # /work/shared/reference/mavlink.md: main mode in bits 16-23, sub mode in bits 24-31
    assert PX4.custom_mode("OFFBOARD") == 6 << 16
    assert PX4.custom_mode("AUTO.LOITER") == (4 << 16) | (3 << 24)
    assert PX4.set_mode_params("OFFBOARD") == (1.0, 6.0, 0.0)
    assert PX4.set_mode_params("AUTO.LAND") == (1.0, 4.0, 6.0)
    assert PX4.mav_autopilot == 12 and PX4.mode_name(PX4.custom_mode("AUTO.LAND")) == "AUTO"
    assert PX4.is_offboard(6 << 16) and not PX4.is_offboard(4 << 16 | 3 << 24)
    assert PX4.param(PX4.setpoint_timeout_param).default == 1.0  # COM_OF_LOSS_T
    assert PX4.frames == {1, 8}


def test_ardupilot_numbers_are_mavlinks():
    assert ARDUPILOT.custom_mode("GUIDED") == 4 and ARDUPILOT.custom_mode("GUIDED_NOGPS") == 20
    assert ARDUPILOT.set_mode_params("LAND") == (1.0, 9.0, 0.0)
    assert ARDUPILOT.mav_autopilot == 3 and ARDUPILOT.is_offboard(4) and not ARDUPILOT.is_offboard(20)
    assert ARDUPILOT.param("GUID_TIMEOUT").default == 3.0 and ARDUPILOT.frames == {1, 7, 8, 9}
    assert ARDUPILOT.mode_name(9) == "LAND" and ARDUPILOT.mode_name(99) == "MODE99"


def test_mode_by_number_fallbacks():
    # a sub mode that does not exist: the main mode alone, except PX4 AUTO (only its sub modes exist)
    assert PX4.mode_by_number(6, 3) == "OFFBOARD" and PX4.mode_by_number(4, 7) is None
    assert PX4.mode_by_number(4, 3) == "AUTO.LOITER" and PX4.mode_by_number(8, 0) is None
    assert ARDUPILOT.mode_by_number(4, 3) == "GUIDED" and ARDUPILOT.mode_by_number(8, 0) is None


def test_every_mode_round_trips():
    for prof in PROFILES:
        for m in prof.modes:
            assert prof.mode_by_number(*m.number) == m.name
            assert prof.custom_mode(m.name) == m.custom_mode
        assert prof.is_offboard(prof.custom_mode(prof.offboard_mode))
        assert ap.profile(prof.name) is prof and ap.profile_for_heartbeat(prof.mav_autopilot) is prof


def test_a_profile_naming_an_undefined_mode_is_refused():
    with pytest.raises(ValueError, match="not defined"):
        dataclasses.replace(PX4, name="bad", offboard_mode="NOPE")
    with pytest.raises(ValueError, match="autopilot must be one of"):
        ap.profile("nope")


# A third flavour, defined only in this test: its own HEARTBEAT.autopilot, unpacked mode numbers,
# its own offboard mode and timeout parameter, frame 1 only, and a failsafe that holds.
TOY = AutopilotProfile(
    name="toy", mav_autopilot=0, mav_type=2,  # MAV_AUTOPILOT_GENERIC, MAV_TYPE_QUADROTOR
    modes=(Mode("IDLE", (1, 0), 1), Mode("HOLD", (2, 0), 2), Mode("DESCEND", (3, 0), 3), Mode("EXTERNAL", (7, 0), 7)),
    offboard_mode="EXTERNAL", initial_mode="IDLE", hold_modes=frozenset({"HOLD", "IDLE"}), land_mode="DESCEND",
    takeoff_mode=None, after_takeoff_mode=None, takeoff_in_offboard_only=False, takeoff_alt_amsl=False,
    takeoff_alt_param=None, frames=frozenset({1}), frames_rigid_body=frozenset(), position_feedforward=False,
    setpoints_outside_offboard=False, offboard_needs_setpoints=False, setpoint_timeout_param="EXT_TIMEOUT",
    setpoint_loss_failsafe=True, failsafe_action_param=None, failsafe_modes=(), failsafe_default_mode="HOLD",
    yaw_behavior_param=None, attitude_strict=False, ground_ignores_setpoints=False, refusal=4, param_bytewise=False,
    sw_version=1 << 24, params=(ParamSpec("EXT_TIMEOUT", 0.5, 9, 0.1, 2.0),), estimator_bad_flags=1024,
    estimator_from_ekf_report=False,
)


def _wait(pred, timeout_s: float, link, between=None) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        link.poll(wait_s=0.02)
        if between is not None:
            between()
        if pred():
            return True
    return False


@pytest.mark.timeout(60)
def test_a_third_flavour_is_played_by_the_stub_and_flown_by_the_link():
    from sitl.server import Sitl
    from sitl.testing import SitlThread, free_udp_base
    from swarm_bridge.mavlink_link import VehicleLink, mavlink
    from swarm_bridge.setpoint_messages import position_target_message

    base = free_udp_base(1)
    physics_hz = 200.0
    sitl = Sitl.create(np.array([[0.0, 0.0, -3.0]]), np.eye(3)[None], autopilot=TOY, airframe="multirotor", response_time=0.0,
                       physics_hz=physics_hz, base_port=base)
    v_ned = np.array([1.0, -0.5, 0.0])
    with SitlThread(sitl), VehicleLink(f"udpout:127.0.0.1:{base}", profiles=PROFILES + (TOY,)) as link:
        assert link.wait_heartbeat(10) == "toy"
        assert link.tel.autopilot_type == 0 and link.mode_name() == "IDLE" and not link.mode_is_offboard()
        assert link.set_param("EXT_TIMEOUT", 0.8, mavlink.MAV_PARAM_TYPE_REAL32) == pytest.approx(0.8)
        assert link.set_param("EXT_TIMEOUT", 9.0, mavlink.MAV_PARAM_TYPE_REAL32) == pytest.approx(0.8)  # out of range

        def stream(v=v_ned):
            link.send_batch([position_target_message(link.time_boot_ms(), link.target_system, link.target_component,
                                                     v, 0.0)])

        assert link.request_offboard() == mavlink.MAV_RESULT_ACCEPTED  # DO_SET_MODE(1, 7)
        assert _wait(lambda: link.mode_is_offboard() and link.tel.custom_mode == 7, 5.0, link)
        assert link.mode_name() == "EXTERNAL"
        assert link.arm() == mavlink.MAV_RESULT_ACCEPTED
        assert _wait(lambda: link.tel.armed, 5.0, link)
        # flown by the link: the velocity setpoints move the vehicle at v_ned (response_time 0: no lag)
        assert _wait(lambda: link.tel.v_ned is not None and np.allclose(link.tel.v_ned, v_ned), 5.0, link, stream)
        p0, t0 = np.array(link.tel.p_ned), link.tel.position_boot_ms
        _wait(lambda: link.tel.position_boot_ms - t0 >= 1500, 3.0, link, stream)
        p1, t1 = np.array(link.tel.p_ned), link.tel.position_boot_ms
        dt = (t1 - t0) * 1e-3
        assert dt >= 1.0
        # p1 - p0 = v dt up to time_boot_ms' 1 ms floor at each end and one physics tick
        tol = float(np.linalg.norm(v_ned)) * (2e-3 + 1.0 / physics_hz)
        assert np.linalg.norm((p1 - p0) - v_ned * dt) <= tol, (p1 - p0, v_ned * dt)
        # the setpoint timeout is the profile's parameter (0.8 s now): silence -> its failsafe mode
        t_stop = time.monotonic()
        assert _wait(lambda: link.mode_name() == "HOLD", 5.0, link)
        # sim clock = wall clock at speedup 1; the last setpoint left up to one poll (20 ms) before t_stop
        assert time.monotonic() - t_stop >= 0.8 - 0.05
        assert not link.mode_is_offboard() and link.tel.armed
        assert "Failsafe: offboard lost, holding position" in sitl.fleet.vehicles[0].statustexts
        # its land mode descends and disarms on the ground
        assert link.commands.set_mode("DESCEND") == mavlink.MAV_RESULT_ACCEPTED
        assert _wait(lambda: not link.tel.armed, 3.0 / 0.7 + 5.0, link)
        assert link.tel.p_ned[2] == pytest.approx(0.0, abs=1e-9) and link.mode_name() == "DESCEND"
