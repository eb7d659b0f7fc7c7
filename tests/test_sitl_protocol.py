"""MAVLink protocol behaviour of the SITL against a real pymavlink peer over UDP: command acks
addressed to the sender, modes in HEARTBEAT, message intervals, REQUEST_MESSAGE, parameters,
PING / TIMESYNC / SYSTEM_TIME in sim time, geodetic position, multirotor takeoff and land."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from sitl.autopilot import GeoOrigin, R_EARTH, px4_custom_mode
from sitl_peer import Peer, command, offboard, pump, run_for, settle, sitl_and_peers, velocity_sp

DT = 0.005


@pytest.fixture
def px4():
    with sitl_and_peers(3, (1,)) as (sitl, peer):  # vehicle 1: sysid 2
        yield sitl, peer


def test_default_telemetry_rates_and_identity(px4):
    sitl, peer = px4
    run_for(sitl, 0.01)  # becomes a client only after sending something valid
    assert peer.drain() == []
    peer.mav.heartbeat_send(6, 8, 0, 0, 0)
    pump(sitl)
    run_for(sitl, 2.0)
    msgs = peer.drain()
    count = {}
    for m in msgs:
        count[m.get_type()] = count.get(m.get_type(), 0) + 1
        assert m.get_srcSystem() == 2 and m.get_srcComponent() == 1
    assert count["HEARTBEAT"] == 2 and count["ATTITUDE"] == 40 and count["ATTITUDE_QUATERNION"] == 20
    assert count["LOCAL_POSITION_NED"] == 20 and count["GLOBAL_POSITION_INT"] == 10
    assert count["SYS_STATUS"] == 2 and count["EXTENDED_SYS_STATE"] == 2 and count["SYSTEM_TIME"] == 2
    assert count["HOME_POSITION"] == 1
    hb = [m for m in msgs if m.get_type() == "HEARTBEAT"][-1]
    assert hb.autopilot == 12 and hb.type == 2 and hb.custom_mode == px4_custom_mode(4, 3)
    assert hb.custom_mode == (4 << 16) | (3 << 24) and not hb.base_mode & 128
    st = [m for m in msgs if m.get_type() == "SYSTEM_TIME"][-1]
    # sim time, not wall time: every stream runs on the grid of its interval, whenever the
    # client appeared (tick 3): 1 Hz -> ticks 200, 400 (402 ticks run)
    assert sitl.world.tick == 402 and st.time_boot_ms == 400 * 5


def test_command_acks_go_to_the_sender_with_truthful_results(px4):
    sitl, peer = px4
    assert command(peer, sitl, 400, 1, target=2) == 0  # ACCEPTED
    assert sitl.world.armed.tolist() == [False, True, False]
    assert command(peer, sitl, 22, 0, 0, 0, 0, 0, 0, 10, target=2) == 3  # takeoff: UNSUPPORTED on rigid-body
    assert command(peer, sitl, 31000, target=2) == 3  # unknown command: UNSUPPORTED
    assert command(peer, sitl, 176, 1, 1, 0, target=2) == 2  # MANUAL: DENIED (no RC)
    assert command(peer, sitl, 176, 0, 3, 0, target=2) == 2  # custom-mode flag missing: DENIED
    assert command(peer, sitl, 176, 1, 3, 0, target=2) == 0  # POSCTL
    run_for(sitl, 1.0)
    hb = peer.of_type("HEARTBEAT")[-1]
    assert hb.custom_mode == 3 << 16 and hb.base_mode & 128
    assert command(peer, sitl, 400, 0, target=2) == 0  # disarm
    assert not sitl.world.armed[1]
    # commands for another system are not answered by this vehicle
    assert command(peer, sitl, 400, 1, target=3) == -1
    assert sitl.fleet.vehicles[1].not_for_me == 1


def test_other_sender_ids_get_their_own_acks(px4):
    sitl, _ = px4
    other = Peer(sitl.base_port + 1, sysid=17, compid=42)
    try:
        assert command(other, sitl, 400, 1, target=2) == 0  # asserts the ack targets 17/42
    finally:
        other.close()


def test_set_message_interval_and_request_message(px4):
    sitl, peer = px4
    assert command(peer, sitl, 511, 32, 20000, target=2) == 0  # LOCAL_POSITION_NED at 50 Hz
    assert command(peer, sitl, 511, 30, -1, target=2) == 0  # ATTITUDE off
    assert command(peer, sitl, 511, 9999, 1000, target=2) == 3  # unknown message: UNSUPPORTED
    peer.drain()
    peer.got.clear()
    run_for(sitl, 1.0)
    assert len(peer.of_type("LOCAL_POSITION_NED")) == 50
    assert peer.of_type("ATTITUDE") == []
    assert command(peer, sitl, 511, 32, 0, target=2) == 0  # back to the default 10 Hz
    peer.got.clear()
    run_for(sitl, 1.0)
    assert len(peer.of_type("LOCAL_POSITION_NED")) == 10
    assert command(peer, sitl, 512, 148, target=2) == 0
    av = peer.of_type("AUTOPILOT_VERSION")
    assert av and av[-1].capabilities & 8192 and av[-1].capabilities & 128
    assert command(peer, sitl, 512, 242, target=2) == 0
    hp = peer.of_type("HOME_POSITION")[-1]
    o = GeoOrigin()
    assert hp.latitude == round(o.lat_deg * 1e7) and hp.altitude == round(o.alt_m * 1000)
    assert command(peer, sitl, 512, 12345, target=2) == 3


def test_each_client_gets_at_least_the_rate_it_asked_for(px4):
    """Two clients of one port (a GCS 255/190 and a companion 1/191): a stream runs at the
    fastest rate either asked for, and stops only when both turned it off."""
    sitl, gcs = px4
    companion = Peer(sitl.base_port + 1, sysid=1, compid=191)
    try:
        def count(name: str) -> int:
            gcs.drain()
            gcs.got.clear()
            run_for(sitl, 1.0)
            return len(gcs.of_type(name))

        assert command(gcs, sitl, 511, 33, 20000, target=2) == 0  # GLOBAL_POSITION_INT 50 Hz
        assert command(companion, sitl, 511, 33, 100000, target=2) == 0  # the other wants 10 Hz
        assert count("GLOBAL_POSITION_INT") == 50
        assert command(gcs, sitl, 511, 33, -1, target=2) == 0  # one turns it off: the other's 10 Hz
        assert count("GLOBAL_POSITION_INT") == 10
        companion.drain()  # every client hears every ACK: skip the one addressed to the GCS
        assert command(companion, sitl, 511, 33, -1, target=2) == 0
        assert count("GLOBAL_POSITION_INT") == 0
    finally:
        companion.close()


def test_params_list_read_set(px4):
    sitl, peer = px4
    peer.mav.param_request_list_send(2, 1)
    pv = [m for m in settle(peer, sitl) if m.get_type() == "PARAM_VALUE"]
    names = {m.param_id: m for m in pv}
    assert {"COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MIS_TAKEOFF_ALT"} <= set(names)
    assert all(m.param_count == len(pv) for m in pv)
    assert names["COM_OF_LOSS_T"].param_value == 1.0
    # PX4 INT32 params are bytewise-encoded in the float field
    raw = struct.unpack("<i", struct.pack("<f", names["COM_OBL_RC_ACT"].param_value))[0]
    assert raw == 0 and names["COM_OBL_RC_ACT"].param_type == 6
    peer.mav.param_set_send(2, 1, b"COM_OF_LOSS_T", 0.5, 9)
    pv = [m for m in settle(peer, sitl) if m.get_type() == "PARAM_VALUE"]
    assert pv[-1].param_id == "COM_OF_LOSS_T" and pv[-1].param_value == 0.5
    assert sitl.fleet.timeout.tolist() == [1.0, 0.5, 1.0]
    peer.mav.param_set_send(2, 1, b"COM_OF_LOSS_T", 99.0, 9)  # out of range 0..60: unchanged
    pv = [m for m in settle(peer, sitl) if m.get_type() == "PARAM_VALUE"]
    assert pv[-1].param_value == 0.5
    peer.mav.param_request_read_send(2, 1, b"COM_OF_LOSS_T", -1)
    pv = [m for m in settle(peer, sitl) if m.get_type() == "PARAM_VALUE"]
    assert pv[-1].param_value == 0.5


def test_ping_timesync_in_sim_time(px4):
    sitl, peer = px4
    run_for(sitl, 0.25)
    peer.mav.ping_send(123456, 7, 0, 0)
    peer.mav.timesync_send(0, 987654321)
    msgs = settle(peer, sitl)
    ping = [m for m in msgs if m.get_type() == "PING"][-1]
    assert (ping.time_usec, ping.seq, ping.target_system, ping.target_component) == (123456, 7, 255, 190)
    ts = [m for m in msgs if m.get_type() == "TIMESYNC"][-1]
    assert ts.ts1 == 987654321 and ts.tc1 == 250_000_000  # ns of sim time


def test_global_position_from_the_geodetic_origin(px4):
    sitl, peer = px4
    peer.mav.heartbeat_send(6, 8, 0, 0, 0)
    pump(sitl)
    run_for(sitl, 0.2)
    g = peer.of_type("GLOBAL_POSITION_INT")[-1]
    o = GeoOrigin()
    p = sitl.world.p_ned[1]
    lat = o.lat_deg + math.degrees(p[0] / R_EARTH)
    lon = o.lon_deg + math.degrees(p[1] / (R_EARTH * math.cos(math.radians(o.lat_deg))))
    assert abs(g.lat - lat * 1e7) <= 1 and abs(g.lon - lon * 1e7) <= 1
    assert g.relative_alt == round(-p[2] * 1000) and g.alt == round((o.alt_m - p[2]) * 1000)
    assert p[1] == 0.0 and p[0] == 3.0 and g.lon == round(o.lon_deg * 1e7)


def test_multirotor_takeoff_and_land():
    n = 2
    p0 = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])  # on the ground
    with sitl_and_peers(n, p0=p0, airframe="multirotor", response_time=0.1) as (sitl, peer):
        assert command(peer, sitl, 22, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == 2  # disarmed: DENIED
        assert command(peer, sitl, 400, 1) == 0
        assert command(peer, sitl, 22, 0, 0, 0, math.nan, math.nan, math.nan, 488.0 + 4.0) == 0  # AMSL
        assert sitl.fleet.vehicles[0].mode == "AUTO.TAKEOFF"
        run_for(sitl, 1.0)
        es = peer.of_type("EXTENDED_SYS_STATE")[-1]
        assert es.landed_state == 3  # TAKEOFF
        run_for(sitl, 5.0)
        assert abs(sitl.world.p_ned[0, 2] + 4.0) < 0.1
        assert sitl.fleet.vehicles[0].mode == "AUTO.LOITER"
        assert command(peer, sitl, 400, 0) == 2  # disarm in the air: DENIED
        assert command(peer, sitl, 21) == 0  # land
        run_for(sitl, 1.0)
        assert peer.of_type("EXTENDED_SYS_STATE")[-1].landed_state == 4  # LANDING
        run_for(sitl, 7.0)
        assert sitl.world.p_ned[0, 2] == 0.0 and not sitl.world.armed[0]
        run_for(sitl, 1.0)
        assert peer.of_type("EXTENDED_SYS_STATE")[-1].landed_state == 1  # ON_GROUND
        assert sitl.world.p_ned[1].tolist() == [5.0, 0.0, 0.0]


def test_ardupilot_modes_and_setpoints_only_in_guided():
    with sitl_and_peers(2, autopilot="ardupilot") as (sitl, peer):
        assert command(peer, sitl, 400, 1) == 0
        velocity_sp(peer, 1, (1.0, 0, 0))  # STABILIZE: ignored, not an error
        pump(sitl)
        assert sitl.fleet.setpoints_accepted == 0 and sitl.fleet.vehicles[0].bad_setpoints == {}
        assert command(peer, sitl, 176, 1, 4) == 0  # GUIDED without prior setpoints is fine
        assert command(peer, sitl, 176, 1, 77) == 2  # no such mode
        assert command(peer, sitl, 176, 1, 3) == 4  # AUTO: FAILED (no mission)
        velocity_sp(peer, 1, (1.0, 0, 0))
        pump(sitl)
        run_for(sitl, 1.0)
        assert abs(sitl.world.p_ned[0, 0] - 1.0) < 1e-9
        peer.mav.param_request_list_send(1, 1)
        names = {m.param_id for m in settle(peer, sitl) if m.get_type() == "PARAM_VALUE"}
        assert "GUID_TIMEOUT" in names and "COM_OF_LOSS_T" not in names
        assert peer.of_type("HEARTBEAT")[-1].custom_mode == 4


def test_fast_encoder_is_byte_identical_to_pymavlink():
    from sitl.mav import FAST, Codec, mavlink as mav

    rng = np.random.default_rng(3)
    a, b = Codec(7), Codec(7)
    for _ in range(50):
        vals = {
            30: [int(rng.integers(0, 2**32))] + rng.normal(size=6).astype(np.float32).tolist(),
            31: [int(rng.integers(0, 2**32))] + rng.normal(size=7).astype(np.float32).tolist() + [0.0] * 4,
            32: [0] + [0.0] * 5 + [float(np.float32(rng.normal()))],  # trailing zeros get truncated
            33: [int(rng.integers(0, 2**32))] + rng.integers(-2**31, 2**31, size=4).tolist()
                + rng.integers(-32767, 32767, size=3).tolist() + [int(rng.integers(0, 36000))],
        }
        for msg_id, v in vals.items():
            fm = FAST[msg_id]
            ref_args = v if msg_id != 31 else v[:8] + [v[8:]]
            assert a.encode_fast(fm, *v) == b.encode(fm.cls(*ref_args))
    # all-zero payload keeps one byte, as pymavlink does
    assert a.encode_fast(FAST[32], 0, 0, 0, 0, 0, 0, 0) == b.encode(mav.MAVLink_local_position_ned_message(0, 0, 0, 0, 0, 0, 0))
    # signed frames verify in an independent pymavlink receiver with the same key
    key = bytes(range(32))
    s = Codec(7, secret_key=key)
    rx = mav.MAVLink(None, 255, 190)
    rx.signing.secret_key = key
    frames = [s.encode_fast(FAST[30], k, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0) for k in range(5)]
    msgs = [rx.parse_char(f) for f in frames]
    assert [m.time_boot_ms for m in msgs] == list(range(5)) and rx.signing.goodsig_count == 5


def test_px4_offboard_loss_action_land_for_multirotor():
    with sitl_and_peers(2, airframe="multirotor", response_time=0.0) as (sitl, peer):
        as_float = struct.unpack("<f", struct.pack("<i", 4))[0]  # PX4 INT32, bytewise in the float
        peer.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", as_float, 6)
        pv = [m for m in settle(peer, sitl) if m.get_type() == "PARAM_VALUE"]
        assert struct.unpack("<i", struct.pack("<f", pv[-1].param_value))[0] == 4
        velocity_sp(peer, 1, (1.0, 0.0, 0.0), yaw_rate=0.0)
        pump(sitl)
        offboard(peer, sitl)
        run_for(sitl, 1.1)
        assert sitl.fleet.vehicles[0].mode == "AUTO.LAND"
        assert any("landing" in m.text for m in peer.of_type("STATUSTEXT"))
        z = sitl.world.p_ned[0, 2]
        run_for(sitl, 1.0)
        assert abs(sitl.world.p_ned[0, 2] - (z + 0.7)) < 1e-9  # descending at the land speed


def test_in_process_sitl_thread_runs_paced_and_stops():
    """`SitlThread`: the paced loop in a background thread answers a real peer; stop() ends it."""
    import time

    from sitl.testing import SitlThread

    with sitl_and_peers(2, speedup=4.0) as (sitl, peer):
        with SitlThread(sitl) as st:
            peer.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            t_end = time.monotonic() + 5.0
            ack = None
            while ack is None and time.monotonic() < t_end:
                ack = next((m for m in peer.drain() if m.get_type() == "COMMAND_ACK"), None)
                time.sleep(0.01)
            assert ack is not None and ack.result == 0
            t_end = time.monotonic() + 5.0
            while sitl.world.t < 1.0 and time.monotonic() < t_end:
                time.sleep(0.02)
            assert sitl.world.t >= 1.0 and sitl.world.armed[0]
        assert not st.thread.is_alive()
        assert sitl.stats.ticks == sitl.world.tick and sitl.socks == []
