"""sitl/px4_gnss.py: PX4 SIH's RTK receiver against a fake PX4 SIH link on loopback (free ports).

The fake plays PX4 instance k (system k + 1): it streams HIL_STATE_QUATERNION, answers the stream
requests with COMMAND_ACK, and reads what the relay sends back.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time

import pytest

from sitl.mav import Codec, mavlink
from sitl.px4_gnss import MSG_HIL_ACTUATOR_CONTROLS, MSG_HIL_STATE_QUATERNION, GnssRelay
from sitl.testing import free_udp_base


def _state(lat=-353632610, lon=1491652300, alt=594000, vx=37, vy=-12, vz=5):
    return mavlink.MAVLink_hil_state_quaternion_message(
        123456, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, lat, lon, alt, vx, vy, vz, 0, 0, 0, 0, 0)


def _recv(sock: socket.socket, codec: Codec, timeout: float = 2.0) -> list:
    out, deadline = [], time.monotonic() + timeout
    sock.settimeout(0.05)
    while time.monotonic() < deadline:
        try:
            out += codec.parse_datagram(sock.recv(65535))
        except socket.timeout:
            if out:
                return out
    return out


@pytest.fixture
def fake_px4():
    k = 3
    truth_base = free_udp_base(k + 1)
    px4_base = free_udp_base(k + 1)
    px4 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    px4.bind(("127.0.0.1", px4_base + k))
    stop = threading.Event()
    relay = GnssRelay([k], accuracy_m=0.02, rate_hz=40.0, truth_base=truth_base, px4_base=px4_base)
    relay.start()
    t = threading.Thread(target=relay.run, args=(stop,), daemon=True)
    t.start()
    try:
        yield k, px4, Codec(k + 1, 1), ("127.0.0.1", truth_base + k), relay
    finally:
        stop.set()
        t.join(2.0)
        relay.close()
        px4.close()


def test_truth_becomes_a_hil_gps_fix_of_the_same_position_and_velocity(fake_px4):
    k, px4, codec, to_relay, relay = fake_px4
    px4.sendto(codec.encode(_state()), to_relay)
    fixes = [m for m in _recv(px4, codec) if m.get_type() == "HIL_GPS"]
    assert len(fixes) == 1, fixes
    f = fixes[0]
    assert f.get_srcSystem() == k + 1  # PX4 takes HIL_GPS outside HIL mode only from its own system id
    assert (f.lat, f.lon, f.alt, f.vn, f.ve, f.vd) == (-353632610, 1491652300, 594000, 37, -12, 5)
    assert f.vel == round((37 ** 2 + 12 ** 2) ** 0.5) and f.fix_type == 3 and f.eph == f.epv == 2
    # another system's truth on the port is not this vehicle's
    px4.sendto(Codec(k + 2, 1).encode(_state()), to_relay)
    assert not [m for m in _recv(px4, codec, 0.5) if m.get_type() == "HIL_GPS"]
    assert relay.counters()[str(k)]["fixes"] == 1


def test_streams_are_asked_for_until_acknowledged(fake_px4):
    k, px4, codec, to_relay, relay = fake_px4
    asked = {}
    deadline = time.monotonic() + 3.0
    while len(asked) < 2 and time.monotonic() < deadline:
        for m in _recv(px4, codec, 0.3):
            if m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                assert (m.target_system, m.target_component) == (k + 1, 1)
                asked[int(m.param1)] = m.param2
    assert asked == {MSG_HIL_STATE_QUATERNION: pytest.approx(1e6 / 40.0), MSG_HIL_ACTUATOR_CONTROLS: -1.0}
    for _ in range(2):
        px4.sendto(codec.encode(mavlink.MAVLink_command_ack_message(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0)), to_relay)
    time.sleep(0.3)
    n = relay.counters()[str(k)]["requests"]
    time.sleep(1.3)  # past the 1 s re-ask period
    assert relay.counters()[str(k)]["requests"] == n


def test_bad_flags_are_one_line_errors():
    for args, word in ((["--instance", "12"], "--instance"), (["--instance", "1", "--rate-hz", "0"], "--rate-hz"),
                       (["--instance", "1", "--accuracy-m", "nan"], "--accuracy-m")):
        r = subprocess.run([sys.executable, "-m", "sitl.px4_gnss", *args], capture_output=True, text=True, timeout=30)
        assert r.returncode == 2 and word in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1


def test_the_fleet_starts_px4_with_the_receivers_parameters_only_when_asked(tmp_path):
    from swarm_bridge.autopilot_sitl import PX4_RTK_PARAMS, AutopilotFleet, Home

    binary = tmp_path / "px4" / "bin" / "px4"
    binary.parent.mkdir(parents=True)
    binary.write_text("")
    (tmp_path / "px4" / "etc").mkdir()

    class Reservation:
        kind, k = "px4", 7

    for rtk in (False, True):
        fleet = AutopilotFleet(["px4"], [Home(-35.36, 149.16, 584.0, 0.0)], {"px4": binary}, tmp_path / f"run{rtk}",
                               sup=None, px4_rtk=rtk)
        fleet.res = [Reservation()]
        _, env, _ = fleet.argv_env(0)
        params = {k[len("PX4_PARAM_"):]: v for k, v in env.items() if k.startswith("PX4_PARAM_")}
        assert params == (PX4_RTK_PARAMS if rtk else {})
    assert PX4_RTK_PARAMS["MAV_USEHILGPS"] == "1" and PX4_RTK_PARAMS["SENS_EN_GPSSIM"] != "1"
