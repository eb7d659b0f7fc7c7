"""The stub's whole-flight behaviour: vehicles on the ground, ArduCopter GUIDED takeoff and LAND
with auto-disarm, per-vehicle homes, GLOBAL_POSITION_INT from exact WGS-84 geodesy, attitude in
each vehicle's own local NED, LOCAL_POSITION_NED relative to the own home (--local-frame home)."""

from __future__ import annotations

import math
import types

import numpy as np
import pytest

from controllers import geodesy, so3
from controllers.scenario import load_scenario
from sitl.autopilot import GeoOrigin
from sitl.cli import _start_state, build_parser
from swarm_bridge.errors import UserError as _ArgError
from sitl_peer import command, pump, run_for, sitl_and_peers, velocity_sp


def test_ardupilot_guided_takeoff_from_the_ground_then_land_and_disarm():
    p0 = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    with sitl_and_peers(2, p0=p0, autopilot="ardupilot", airframe="multirotor", response_time=0.1) as (sitl, peer):
        assert command(peer, sitl, 176, 1, 4) == 0  # GUIDED
        assert command(peer, sitl, 22, 0, 0, 0, 0, 0, 0, 5.0) == 4  # disarmed: FAILED
        assert command(peer, sitl, 400, 1) == 0
        # landed in GUIDED: velocity setpoints do not lift it (ArduCopter needs NAV_TAKEOFF)
        velocity_sp(peer, 1, (1.0, 0.0, -1.0), yaw_rate=0.0)
        pump(sitl)
        run_for(sitl, 1.0)
        assert sitl.world.p_ned[0].tolist() == [0.0, 0.0, 0.0]
        assert command(peer, sitl, 22, 0, 0, 0, 0, 0, 0, 5.0) == 0  # 5 m above home
        run_for(sitl, 1.0)
        assert peer.of_type("EXTENDED_SYS_STATE")[-1].landed_state == 3  # TAKEOFF
        run_for(sitl, 5.0)
        assert abs(sitl.world.p_ned[0, 2] + 5.0) < 0.05
        # in the air, GUIDED velocity setpoints are followed
        velocity_sp(peer, 1, (1.0, 0.0, 0.0), yaw_rate=0.0)
        pump(sitl)
        run_for(sitl, 1.0)
        assert sitl.world.p_ned[0, 0] > 0.5
        assert command(peer, sitl, 176, 1, 9) == 0  # LAND
        run_for(sitl, 9.0)
        assert sitl.world.p_ned[0, 2] == 0.0 and not sitl.world.armed[0]
        hb = peer.of_type("HEARTBEAT")[-1]
        assert hb.custom_mode == 9 and not hb.base_mode & 128


def _decode_global(g):
    return g.lat * 1e-7, g.lon * 1e-7, g.alt * 1e-3


def test_global_position_is_exact_geodesy_km_from_the_origin_and_attitude_is_local():
    origin = GeoOrigin()
    # vehicle 1 two km north-east: flat-earth would be off by d^2 / 2R ~ 0.6 m vertically alone
    p0 = np.array([[0.0, 0.0, -10.0], [1500.0, 1300.0, -10.0]])
    homes = p0 * [1, 1, 0]
    with sitl_and_peers(2, range(2), p0=p0, origin=origin, homes_ned=homes, local_frame="home") as (sitl, *peers):
        for i, p in enumerate(peers):
            p.mav.heartbeat_send(6, 8, 0, 0, 0)
            assert command(p, sitl, 512, 242, target=i + 1) == 0
        pump(sitl)
        run_for(sitl, 0.25)
        for i, p in enumerate(peers):
            g = p.of_type("GLOBAL_POSITION_INT")[-1]
            lat, lon, alt = _decode_global(g)
            p_back = geodesy.geodetic_to_ned(lat, lon, alt, origin)
            # quantization: 0.5e-7 deg of latitude <= 5.6 mm, of longitude <= 3.8 mm here, 0.5 mm of altitude
            np.testing.assert_allclose(p_back, sitl.world.p_ned[i], atol=7e-3)
            hp = p.of_type("HOME_POSITION")[-1]
            h_back = geodesy.geodetic_to_ned(hp.latitude * 1e-7, hp.longitude * 1e-7, hp.altitude * 1e-3, origin)
            np.testing.assert_allclose(h_back, homes[i], atol=7e-3)
            assert abs(g.relative_alt - 10_000) <= 1  # mm above its own home
            # LOCAL_POSITION_NED in the tangent frame at the own home (each EKF's origin): 10 m up
            # the origin's vertical, which leans d / R from the home's (3 mm sideways at 2 km)
            lp = p.of_type("LOCAL_POSITION_NED")[-1]
            home_geo = geodesy.Geodetic(*(float(x) for x in geodesy.ned_to_geodetic(homes[i], origin)))
            expect = geodesy.ned_rotation(origin.lat_deg, origin.lon_deg, home_geo) @ (sitl.world.p_ned[i] - homes[i])
            np.testing.assert_allclose([lp.x, lp.y, lp.z], expect, atol=1e-5)  # float32 of 10 m: 1e-6
            assert abs(lp.z + 10.0) < 1e-5 and (i == 0 or abs(lp.x) > 1e-3)
            # attitude in the vehicle's own local NED: level there, tilted ~d / R in the origin's frame
            q = p.of_type("ATTITUDE_QUATERNION")[-1]
            R_local = so3.quat_wxyz_to_matrix(np.array([q.q1, q.q2, q.q3, q.q4]))
            R_origin_local = geodesy.ned_rotation(lat, lon, origin)
            np.testing.assert_allclose(R_origin_local @ R_local, sitl.world.R_ned_body[i], atol=1e-6)
        tilt = np.arccos(np.clip(geodesy.ned_rotation(*_decode_global(peers[1].of_type("GLOBAL_POSITION_INT")[-1])[:2],
                                                      origin)[2, 2], -1, 1))
        assert abs(tilt - math.hypot(1500.0, 1300.0) / 6.37e6) < 2e-6  # d / R of the two verticals


def _args(*argv):
    return build_parser().parse_args(["pyramid5", *argv])


def test_start_state_on_the_ground_at_given_homes():
    sc = load_scenario("pyramid5")
    home = geodesy.ned_to_geodetic(np.array([800.0, -600.0, 0.0]), GeoOrigin())
    p0, R0, origin, homes = _start_state(sc, _args("--airframe", "multirotor", "--on-ground",
                                                   "--home", f"2={home[0]:.9f},{home[1]:.9f}"))
    assert origin == GeoOrigin()
    assert np.all(p0[:, 2] == 0.0) and np.all(homes[:, 2] == 0.0)
    np.testing.assert_allclose(p0[2, :2], [800.0, -600.0], atol=1e-3)
    ref = sc.initial_state(0)[0]
    np.testing.assert_allclose(p0[[0, 1, 3, 4], :2], ref[[0, 1, 3, 4], :2])
    # without --on-ground the scenario's start altitude stays
    p0, _, _, _ = _start_state(sc, _args("--origin=-35.363261,149.165230,584"))  # "=": a leading minus
    np.testing.assert_allclose(p0, ref)


@pytest.mark.parametrize("argv, msg", [
    (("--on-ground",), "--on-ground needs --airframe multirotor"),
    (("--home", "9=47.4,8.5"), "--home must be I=LAT,LON"),
    (("--home", "1=47.4"), "--home 1: expected LAT,LON,ALT"),
    (("--home", "1=47.4,8.5,600"), "off the ground"),
    (("--origin", "95,8,0"), "--origin: latitude must be in"),
])
def test_start_state_errors_are_one_line(argv, msg):
    with pytest.raises(_ArgError) as e:
        _start_state(load_scenario("pyramid5"), _args(*argv))
    assert msg in str(e.value) and "\n" not in str(e.value)
