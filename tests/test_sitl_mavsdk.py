"""A real MAVSDK 4 client (in-process native library) flies a swarm-sitl vehicle: connect over
udpout, see the vehicle and its telemetry, arm, offboard set_velocity_body for 3 s, the position
changes by the commanded amount within 5 %, stop offboard -> hold. Real time (speedup 1):
MAVSDK paces its setpoints on the wall clock."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

mavsdk = pytest.importorskip("mavsdk")

from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.offboard import Offboard, VelocityBodyYawspeed  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, Telemetry  # noqa: E402

from controllers import so3  # noqa: E402
from controllers.scenario import load_scenario  # noqa: E402
from sitl.testing import SitlProcess, free_udp_base  # noqa: E402
from waits import wait_for  # noqa: E402


def _ned(tel):
    p = tel.position_velocity_ned()
    return np.array([p.position.north_m, p.position.east_m, p.position.down_m]), \
        np.array([p.velocity.north_m_s, p.velocity.east_m_s, p.velocity.down_m_s])


def test_mavsdk_offboard_velocity_body_and_hold():
    base = free_udp_base(8)
    vehicle = 2
    _, R0 = load_scenario("cube8").initial_state(0)
    yaw0 = float(so3.matrix_to_euler_zyx(R0[vehicle])[2])
    with SitlProcess("cube8", "--base-port", str(base)):
        mav = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            assert int(mav.add_any_connection(f"udpout://127.0.0.1:{base + vehicle}")) == 0  # SUCCESS
            system = mav.first_autopilot(10.0)
            assert system is not None, "MAVSDK did not discover the vehicle"
            assert system.get_system_id() == vehicle + 1
            tel, act, off = Telemetry(system), Action(system), Offboard(system)
            p_start = wait_for(lambda: (lambda pv: pv[0] if abs(pv[0][2]) > 1.0 else None)(_ned(tel)), 5.0, step=0.05)
            assert p_start is not None, "no LOCAL_POSITION_NED telemetry"
            assert not tel.armed()
            act.arm()
            assert wait_for(tel.armed, 3.0, step=0.05)
            off.set_velocity_body(VelocityBodyYawspeed(1.0, 0.0, 0.0, 0.0))
            time.sleep(0.2)  # PX4 wants setpoints streaming before OFFBOARD
            p0, _ = _ned(tel)
            off.start()
            t_start = time.monotonic()
            time.sleep(1.5)
            assert tel.flight_mode() == FlightMode.OFFBOARD  # from the HEARTBEAT's custom_mode
            time.sleep(t_start + 3.0 - time.monotonic())
            off.stop()
            flown = time.monotonic() - t_start
            assert wait_for(lambda: tel.flight_mode() == FlightMode.HOLD, 2.5, step=0.05)
            time.sleep(0.3)
            p1, v1 = _ned(tel)
            d = p1 - p0
            # 1 m/s body-forward for ~3 s: 3 m along the heading (frame 8: yaw-only rotation)
            assert abs(np.linalg.norm(d) - 3.0) < 0.05 * 3.0, d
            assert abs(np.linalg.norm(d) - flown) < 0.05 * flown, (d, flown)
            heading = math.atan2(d[1], d[0])
            assert abs(math.remainder(heading - yaw0, 2 * math.pi)) < 0.02 and abs(d[2]) < 1e-3
            # hold: stopped where it is
            assert np.linalg.norm(v1) < 1e-6
            time.sleep(0.5)
            p2, _ = _ned(tel)
            assert np.linalg.norm(p2 - p1) < 1e-6
            assert tel.armed()
        finally:
            mav.destroy() if hasattr(mav, "destroy") else None


def test_mavsdk_udpin_with_push():
    """Clients that listen: swarm-sitl --push sends vehicle i's traffic to PORT + i."""
    base = free_udp_base(8)
    listen = free_udp_base(8)
    with SitlProcess("cube8", "--base-port", str(base), "--push", f"127.0.0.1:{listen}", "--speedup", "2"):
        mav = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            assert int(mav.add_any_connection(f"udpin://127.0.0.1:{listen + 5}")) == 0
            system = mav.first_autopilot(10.0)
            assert system is not None and system.get_system_id() == 6
            act, tel = Action(system), Telemetry(system)
            act.arm()
            assert wait_for(tel.armed, 3.0, step=0.05)
        finally:
            mav.destroy() if hasattr(mav, "destroy") else None


def test_mavsdk_with_the_ardupilot_flavour():
    """MAVSDK drives the ArduCopter flavour too: offboard -> GUIDED (4), stop -> a hold mode."""
    base = free_udp_base(8)
    with SitlProcess("cube8", "--base-port", str(base), "--autopilot", "ardupilot", "--speedup", "2"):
        mav = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            mav.add_any_connection(f"udpout://127.0.0.1:{base}")
            system = mav.first_autopilot(10.0)
            assert system is not None
            tel, act, off = Telemetry(system), Action(system), Offboard(system)
            act.arm()
            assert wait_for(tel.armed, 3.0, step=0.05)
            off.set_velocity_body(VelocityBodyYawspeed(1.0, 0.0, 0.0, 0.0))
            off.start()
            assert wait_for(lambda: tel.flight_mode() == FlightMode.OFFBOARD, 2.0, step=0.05)
            v = _ned(tel)[1]
            assert abs(np.linalg.norm(v) - 1.0) < 1e-3 and abs(v[2]) < 1e-6
            off.stop()
            assert wait_for(lambda: tel.flight_mode() == FlightMode.HOLD, 2.0, step=0.05)
            assert np.linalg.norm(_ned(tel)[1]) < 1e-6
        finally:
            mav.destroy() if hasattr(mav, "destroy") else None
