"""Ground-station sensors (swarm_bridge/sensors.py): the boot-clock mapping, interpolation limits,
and the process against the stub's MAVLink telemetry on loopback: its bearings agree with the
truth within what telemetry quantization allows; a stalled vehicle is counted, not measured."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from controllers import so3, tracks
from controllers.laws import bearing_measurements
from controllers.scenario import load_scenario
from sitl.autopilot import GeoOrigin
from sitl.server import Sitl
from sitl.testing import SitlProcess, SitlThread, free_udp_base
from swarm_bridge.bus import keys
from swarm_bridge.bus.schema import Camera, Clock, Event, EventCode, Pose, Range, decode
from swarm_bridge.sensors import BootClock, GroundSensors, PoseTracks, SensorsOptions
from swarm_bridge.telemetry_link import TelemetryLink

RUN = "gs"


# ------------------------------------------------------------------ pure parts

def test_boot_clock_takes_the_least_delayed_receipt_and_follows_a_reboot():
    bc = BootClock(window=5.0)
    rng = np.random.default_rng(2)
    offset = 100.0  # bus = boot + 100 s
    for k in range(200):
        boot_s = 1.0 + 0.02 * k
        bc.update(int(round(boot_s * 1000)), boot_s + offset + 0.001 + rng.exponential(0.004))
    # the minimum of 1 ms + Exp(4 ms) over 200 draws is within 1 ms + 0.1 ms of the true delay
    assert abs(bc.to_bus(5000) - (5.0 + offset)) < 1.2e-3
    for k in range(10):  # rebooted: boot time starts again at 0.5 s
        bc.update(500 + 20 * k, 200.0 + 0.02 * k + 0.001)
    assert bc.resets == 1 and abs(bc.to_bus(500) - 200.0) < 1.5e-3


def test_boot_clock_window_forgets_old_minimum():
    bc = BootClock(window=1.0)
    bc.update(0, 10.0)  # offset 10 (as if received with no delay)
    for k in range(1, 100):
        bc.update(20 * k, 10.5 + 0.02 * k)  # the clocks drifted by 0.5 s
    assert abs(bc.to_bus(2000) - 12.5) < 1e-9


def test_tracks_interpolate_exactly_and_never_extrapolate_past_the_limit():
    tr = PoseTracks(2, L=8)
    v = np.array([1.0, -2.0, 0.5])
    w = np.array([0.0, 0.0, 0.8])  # yaw rate
    for k in range(6):
        t = 0.02 * k
        tr.push_position(0, t, v * t, v)
        tr.push_attitude(0, t, so3.matrix_to_quat_wxyz(so3.yaw_matrix(np.array(0.8 * t))), w)
    # vehicle 1 has nothing: unavailable
    for t_q, status in ((0.031, tracks.INTERPOLATED), (0.1, tracks.INTERPOLATED), (0.12, tracks.EXTRAPOLATED),
                        (0.1 + 0.0499, tracks.EXTRAPOLATED), (0.1 + 0.0501, tracks.UNAVAILABLE), (-0.001, tracks.UNAVAILABLE)):
        p, R, q, vv, st = tr.at(t_q, max_gap=0.08, max_extrapolation=0.05)
        assert st[0] == status and st[1] == tracks.UNAVAILABLE, t_q
        if status != tracks.UNAVAILABLE:
            # constant velocity and rate: interpolation and extrapolation are exact
            np.testing.assert_allclose(p[0], v * t_q, atol=1e-12)
            np.testing.assert_allclose(R[0], so3.yaw_matrix(np.array(0.8 * t_q)), atol=1e-12)
    # a gap wider than max_gap is not interpolated across
    tr.push_position(0, 0.5, v * 0.5, v)
    tr.push_attitude(0, 0.5, so3.matrix_to_quat_wxyz(so3.yaw_matrix(np.array(0.4))), w)
    assert tr.at(0.3, 0.08, 0.05)[4][0] == tracks.UNAVAILABLE
    assert tr.at(0.13, 0.08, 0.05)[4][0] == tracks.EXTRAPOLATED
    tr.push_position(0, 0.4, v, v)  # older than the newest: dropped, counted
    assert tr.out_of_order[0] == 1


def test_slerp_halfway_and_shorter_arc():
    q0 = so3.matrix_to_quat_wxyz(so3.yaw_matrix(np.array([0.2])))
    q1 = -so3.matrix_to_quat_wxyz(so3.yaw_matrix(np.array([1.0])))  # same rotation, other sign
    q = tracks.slerp(q0, q1, np.array([0.5]))
    np.testing.assert_allclose(so3.quat_wxyz_to_matrix(q), so3.yaw_matrix(np.array([0.6])), atol=1e-12)


# ------------------------------------------------------------------ against the stub

def _stub(sc, base, origin=GeoOrigin(), **kw) -> Sitl:
    p0, R0 = sc.initial_state(0)
    return Sitl.create(p0, R0, base_port=base, origin=origin, homes_ned=np.asarray(p0) * [1, 1, 0], **kw)


class _Collect:
    def __init__(self):
        self.lock = threading.Lock()
        self.msgs: list[tuple[str, object]] = []

    def __call__(self, key, payload):
        m = decode(payload, 64)  # every payload must decode (schema-valid)
        with self.lock:
            self.msgs.append((key, m))

    def of(self, cls):
        with self.lock:
            return [(k, m) for k, m in self.msgs if isinstance(m, cls)]


def _run_sensors(opts, seconds):
    gs = GroundSensors(opts)
    th = threading.Thread(target=lambda: gs.run(), daemon=True)
    with gs:
        th.start()
        time.sleep(seconds)
        gs.request_stop()
        th.join(10.0)
    assert not th.is_alive()
    return gs


def _quantization_tolerance(p_ned, pairs, origin):
    """Largest bearing error GLOBAL_POSITION_INT's rounding allows: each position is off by at
    most 0.5e-7 deg of latitude (x M), of longitude (x N cos lat) and 0.5 mm of altitude, and a
    bearing turns by at most (|dp_i| + |dp_j|) / r; float32 quaternions add ~2.4e-7 rad."""
    lat = math.radians(origin.lat_deg)
    a, e2 = 6378137.0, 6.69437999014e-3
    N = a / math.sqrt(1 - e2 * math.sin(lat) ** 2)
    M = N * (1 - e2) / (1 - e2 * math.sin(lat) ** 2)
    h = math.radians(0.5e-7)
    dp = math.sqrt((h * M) ** 2 + (h * N * math.cos(lat)) ** 2 + 0.0005 ** 2)
    r = np.linalg.norm(p_ned[pairs[:, 0]] - p_ned[pairs[:, 1]], axis=1)
    return 2 * dp / r.min() + 3e-7, dp


def test_bearings_from_stub_telemetry_match_the_truth_within_quantization():
    sc = load_scenario("pyramid5")
    base = free_udp_base(sc.n)
    sitl = _stub(sc, base)
    p_true, R_true = sitl.world.poses()  # disarmed: the vehicles hold still
    b_true, r_true = bearing_measurements(p_true, R_true, sc.bearing_edges)
    index = {(int(i), int(j)): k for k, (i, j) in enumerate(sc.bearing_edges)}
    tol, dp = _quantization_tolerance(p_true, sc.bearing_edges, GeoOrigin())
    assert 1e-3 < tol < 1e-2  # ~5e-3 for pyramid5's 2.6 m edges: the test can fail
    sink = _Collect()
    opts = SensorsOptions(scenario=sc, vehicles={i: f"udpout:127.0.0.1:{base + i}" for i in range(sc.n)},
                          run_id=RUN, sink=sink)
    with SitlThread(sitl):
        gs = _run_sensors(opts, 3.0)
    st = gs.stats()
    cams = [m for _, m in sink.of(Camera)]
    assert len(cams) > sc.n * 30, st  # ~30 Hz x ~2 s after the origin arrived
    assert gs.origin is not None and abs(gs.origin.lat_deg - GeoOrigin().lat_deg) < 1e-4  # vehicle 0's home
    # the shared frame: vehicle 0's home is the origin, so positions are the stub's world minus it
    worst = 0.0
    for m in cams:
        assert m.q_ned_body is not None
        # the exposure attitude is the vehicle's attitude in the shared frame (float32 telemetry)
        np.testing.assert_allclose(so3.quat_wxyz_to_matrix(m.q_ned_body), R_true[m.agent], atol=1e-6)
        for j, b in zip(m.ids, m.b_body):
            worst = max(worst, float(np.linalg.norm(b - b_true[index[(m.agent, int(j))]])))
    print(f"worst bearing error {worst:.3g} tolerance {tol:.3g}")
    assert worst <= tol, (worst, tol)
    for _, r in sink.of(Range):
        for j, rr in zip(r.ids, r.r_m):
            k = index.get((r.agent, int(j)))
            if k is not None:
                assert abs(rr - r_true[k]) <= 2 * dp
    # every agent measured every neighbour, all the time: nothing stale after the start
    assert sum(st["stale"]) <= sc.n * 2, st
    # once every vehicle's telemetry is in (each has been measured), agent 4 sees all four others
    t_all = max(min(m.t_sim for m in cams if m.agent == i) for i in range(sc.n))
    partial = [(m.t_sim, m.ids.tolist()) for m in cams if m.agent == 4 and m.t_sim > t_all and len(m.ids) != 4]
    assert not partial, partial[:5]
    poses = [m for _, m in sink.of(Pose)]
    assert poses and all(m.flags == 0 for m in poses[-sc.n:])
    clocks = [m for _, m in sink.of(Clock)]
    assert len(clocks) > 100 and all(a.t_sim < b.t_sim for a, b in zip(clocks, clocks[1:]))
    # a Clock(T) follows every camera due by T (exposure + hold): an agent judging its camera's age
    # against the newest Clock never sees one of those still in flight
    t_clock, late = -math.inf, []
    for _, m in sink.of((Clock, Camera)):
        if isinstance(m, Clock):
            t_clock = m.t_sim
        elif m.t_sim + opts.hold_s + max(sc.sensors.latency_s, 0.0) <= t_clock - 1e-9:
            late.append((m.agent, m.t_sim, t_clock))
    assert not late, late[:5]


def test_a_stalled_vehicle_is_not_measured_and_the_counters_show_it():
    sc = load_scenario("pyramid5")
    base = free_udp_base(sc.n)
    sitl = _stub(sc, base)
    sink = _Collect()
    opts = SensorsOptions(scenario=sc, vehicles={i: f"udpout:127.0.0.1:{base + i}" for i in range(sc.n)},
                          run_id=RUN, sink=sink, stale_after_s=0.3)
    stalled = 2
    gs = GroundSensors(opts)
    th = threading.Thread(target=gs.run, daemon=True)
    with SitlThread(sitl), gs:
        th.start()
        time.sleep(2.0)
        t_stall = gs.now()
        before = gs.stats()
        saved = sitl.fleet.telemetry.interval[:, stalled].copy()
        sitl.fleet.telemetry.interval[:, stalled] = 0  # vehicle 2's telemetry stops
        time.sleep(1.5)
        t_resume = gs.now()
        sitl.fleet.telemetry.interval[:, stalled] = saved
        sitl.fleet.telemetry.next_due[:, stalled] = sitl.world.tick
        time.sleep(1.0)
        gs.request_stop()
        th.join(10.0)
    st = gs.stats()
    cams = [m for _, m in sink.of(Camera)]
    # from stale_after_s after the stall until it resumes: nobody sees vehicle 2, it sees nobody
    window = [m for m in cams if t_stall + 0.3 + opts.hold_s + 0.05 < m.t_sim < t_resume - 0.05]
    assert window and all(stalled not in m.ids.tolist() and m.agent != stalled for m in window)
    assert st["stale"][stalled] >= 25  # ~1 s x 30 Hz of its exposures skipped
    # the others were measured throughout (the start-up, before 50 Hz streams, is not counted here)
    assert all(st["stale"][i] == before["stale"][i] for i in range(sc.n) if i != stalled), (before, st)
    assert st["model"]["stale_pairs"] > 0
    after = [m for m in cams if m.t_sim > t_resume + 0.5]
    assert any(m.agent == stalled for m in after) and any(stalled in m.ids.tolist() for m in after)
    codes = [(m.code, m.text) for _, m in sink.of(Event)]
    assert any(c == EventCode.STALE and "vehicle 2" in t for c, t in codes)
    assert any(c == EventCode.RESUMED and "vehicle 2" in t for c, t in codes)
    poses = [m for k, m in sink.of(Pose) if m.agent == stalled and t_stall + 0.5 < m.t_sim < t_resume - 0.1]
    assert not poses or all(m.flags & 1 for m in poses)


def test_a_stream_another_client_slowed_is_asked_for_again():
    """The stub keeps one rate per vehicle for all clients of its port: when another client (an
    agent's preflight) asks for GLOBAL_POSITION_INT at 10 Hz, the sensors' link sees it arrive
    at less than half its 50 Hz within one 2 s check window and asks for 50 Hz again."""
    sc = load_scenario("pyramid5")
    base = free_udp_base(sc.n)
    sitl = _stub(sc, base)
    opts = SensorsOptions(scenario=sc, vehicles={i: f"udpout:127.0.0.1:{base + i}" for i in range(sc.n)},
                          run_id=RUN, sink=_Collect())
    gs = GroundSensors(opts)
    th = threading.Thread(target=gs.run, daemon=True)
    s_gpi = sitl.fleet.telemetry.stream_index[33]
    with SitlThread(sitl), gs:
        th.start()
        time.sleep(2.0)
        fast = int(sitl.fleet.telemetry.interval[s_gpi, 1])
        sitl.fleet.telemetry.set_interval(s_gpi, 1, 1e5)  # what SET_MESSAGE_INTERVAL(33, 100 ms) from a second client does
        slowed = int(sitl.fleet.telemetry.interval[s_gpi, 1])
        t0 = time.monotonic()
        while time.monotonic() - t0 < 6.0 and int(sitl.fleet.telemetry.interval[s_gpi, 1]) != fast:
            time.sleep(0.05)
        back_after = time.monotonic() - t0
        gs.request_stop()
        th.join(10.0)
    assert slowed == 5 * fast  # 10 Hz against 50 Hz, in physics ticks
    assert int(sitl.fleet.telemetry.interval[s_gpi, 1]) == fast, "the 50 Hz stream was not asked for again"
    # one full check window at the slow rate, then the next request (1 s cadence) and its effect
    assert back_after < 2 * TelemetryLink.RATE_CHECK_S + 1.5, back_after
    assert gs.links[1].rate_reasserts >= 1 and all(gs.links[i].rate_reasserts == 0 for i in (0, 2, 3, 4))


def test_homes_km_apart_give_one_frame():
    """Two vehicles whose homes are 3 km apart (each its own EKF origin): the bearings between
    them come out of the geodetic positions in one frame about vehicle 0's home."""
    sc = load_scenario("pyramid5")
    base = free_udp_base(sc.n)
    p0, R0 = sc.initial_state(0)
    p0 = np.array(p0)
    p0[4, :2] += [2400.0, 1800.0]  # vehicle 4 is 3 km away (out of view of nobody: 360 deg, 50 m max range)
    sitl = Sitl.create(p0, R0, base_port=base, homes_ned=p0 * [1, 1, 0], local_frame="home")
    sink = _Collect()
    opts = SensorsOptions(scenario=sc, vehicles={i: f"udpout:127.0.0.1:{base + i}" for i in range(sc.n)},
                          run_id=RUN, sink=sink)
    with SitlThread(sitl):
        gs = _run_sensors(opts, 2.5)
    cams = [m for _, m in sink.of(Camera)]
    assert cams
    # beyond max range (50 m): nobody reports vehicle 4 and it reports nobody, yet it is fresh
    assert all(4 not in m.ids.tolist() for m in cams)
    assert all(len(m.ids) == 0 for m in cams if m.agent == 4) and any(m.agent == 4 for m in cams)
    pose4 = [m for _, m in sink.of(Pose) if m.agent == 4][-1]
    # its position in the shared frame: 3 km away and, on the curved Earth, ~0.7 m below the
    # origin's tangent plane relative to where flat-earth would put it
    expect = p0[4] - p0[0] * [1, 1, 0]
    np.testing.assert_allclose(pose4.p_ned, expect, atol=0.02)
    assert gs.stats()["stale"][4] <= 2


def test_sensors_cli_against_a_stub_process_on_zenoh():
    from swarm_bridge.bus.session import BusSubscriber, free_tcp_endpoint, open_session

    sc = load_scenario("pyramid5")
    base = free_udp_base(sc.n)
    ep = free_tcp_endpoint()
    hub = open_session("router", listen=[ep])
    proc = None
    try:
        with BusSubscriber(hub, keys.all_agents(RUN, "camera"), expect=Camera, n=sc.n) as sub, \
                SitlProcess("pyramid5", "--base-port", str(base), "--airframe", "multirotor", "--on-ground",
                            "--zenoh-connect", ep, "--run-id", RUN, "--no-sensors", "--no-clock"):
            args = [sys.executable, "-m", "swarm_bridge.cli", "sensors", "pyramid5", "--zenoh-connect", ep,
                    "--run-id", RUN, "--json"]
            for i in range(sc.n):
                args += ["--vehicle", f"{i}=udpout:127.0.0.1:{base + i}"]
            proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                    start_new_session=True)
            assert proc.stdout.readline().startswith("swarm-bridge sensors: ready n=5")
            assert sub.wait_for(lambda: sub.received >= sc.n * 20, 15.0)
            os.killpg(proc.pid, signal.SIGTERM)
            out, err = proc.communicate(timeout=10)
            assert proc.returncode == 0, err
            import json
            st = json.loads(out.strip().splitlines()[-1])
            assert sum(st["measured"]) >= sc.n * 20 and st["publish_errors"] == 0
            msgs = [m for m, _ in sub.drain()]
            assert sub.rejected == 0
            # on the ground (--on-ground): the pyramid's apex is at the base's height now, and a
            # multirotor stands level at its initial heading
            p0, R0 = sc.initial_state(0)
            p0 = np.array(p0) * [1, 1, 0]
            R0 = so3.yaw_matrix(np.asarray(so3.matrix_to_euler_zyx(R0)[2]))
            b_true, _ = bearing_measurements(p0, R0, sc.bearing_edges)
            index = {(int(i), int(j)): k for k, (i, j) in enumerate(sc.bearing_edges)}
            tol, _ = _quantization_tolerance(p0, sc.bearing_edges, GeoOrigin())
            for m in msgs:
                for j, b in zip(m.ids, m.b_body):
                    assert np.linalg.norm(b - b_true[index[(m.agent, int(j))]]) <= tol
    finally:
        if proc is not None and proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
        hub.close()


@pytest.mark.parametrize("argv, msg", [
    (["--vehicle", "0=udpout:127.0.0.1:1"], "missing [1, 2, 3, 4]"),
    (["--vehicle", "x"], "expected I=URL"),
    ([*sum((["--vehicle", f"{i}=udpout:127.0.0.1:{1 + i}"] for i in range(5)), []), "--origin", "home:9"], "no such vehicle"),
    ([*sum((["--vehicle", f"{i}=udpout:127.0.0.1:{1 + i}"] for i in range(5)), []), "--origin", "1,2"], "--origin"),
    ([*sum((["--vehicle", f"{i}=udpout:127.0.0.1:{1 + i}"] for i in range(5)), []), "--hold-s", "-1"], "--hold-s"),
    ([*sum((["--vehicle", f"{i}=udpout:127.0.0.1:{1 + i}"] for i in range(5)), []), "--rt-priority", "0"], "--rt-priority"),
])
def test_bad_input_is_one_line_exit_2(argv, msg):
    r = subprocess.run([sys.executable, "-m", "swarm_bridge.cli", "sensors", "pyramid5", *argv],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and msg in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_pose_message_round_trip_and_validation():
    from swarm_bridge.bus.schema import POSE_EXTRAPOLATED, SchemaError

    q = so3.matrix_to_quat_wxyz(so3.yaw_matrix(np.array(0.3)))
    m = Pose(3, 7, 1.25, 1.7e9, np.array([1.0, -2.0, -10.0]), q, np.array([0.1, 0.0, -0.5]), POSE_EXTRAPOLATED)
    buf = m.encode()
    assert len(buf) == 8 + 112
    back = decode(buf, 5)
    assert isinstance(back, Pose) and back.agent == 3 and back.seq == 7 and back.flags == POSE_EXTRAPOLATED
    np.testing.assert_array_equal(back.p_ned, m.p_ned)
    np.testing.assert_array_equal(back.q_ned_body, q)
    for bad, what in ((Pose(9, 0, 0.0, 0.0, np.zeros(3), q, np.zeros(3)), "out of range"),
                      (Pose(0, 0, 0.0, 0.0, np.zeros(3), q * 2, np.zeros(3)), "unit"),
                      (Pose(0, 0, 0.0, 0.0, np.array([np.nan, 0, 0]), q, np.zeros(3)), "finite"),
                      (Pose(0, 0, 0.0, 0.0, np.zeros(3), q, np.zeros(3), 4), "flags")):
        with pytest.raises(SchemaError, match=what):
            decode(bad.encode(), 5)
    with pytest.raises(SchemaError):
        decode(buf[:-1], 5)


def _telemetry_frames():
    """Frames pymavlink packs (system 1): the 50 Hz streams, one with trailing zeros, a HEARTBEAT,
    a HOME_POSITION, an ATTITUDE (not read) and a GLOBAL_POSITION_INT with a bad CRC."""
    from swarm_bridge.mavlink_link import use_mavlink2

    mavutil = use_mavlink2()
    mav = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    gpi = mav.global_position_int_encode(1234, 473977420, 85455940, 488123, 1500, -20, 35, -7, 9000)
    attq = mav.attitude_quaternion_encode(1240, 0.9, 0.1, -0.2, 0.37, 0.01, -0.02, 0.5)
    attq_zero = mav.attitude_quaternion_encode(1260, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # trailing zeros cut
    att = mav.attitude_encode(1250, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)  # not read: skipped
    home = mav.home_position_encode(473977420, 85455940, 488000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)
    hb = mav.heartbeat_encode(mavutil.mavlink.MAV_TYPE_QUADROTOR, mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4)
    frames = {name: m.pack(mav) for name, m in (("gpi", gpi), ("attq", attq), ("attq0", attq_zero), ("hb", hb),
                                                ("att", att), ("home", home))}
    bad = bytearray(frames["gpi"])
    bad[-1] ^= 0xFF
    frames["bad"] = bytes(bad)
    return mavutil, frames


def _same_as_pymavlink(mavutil, link, got, stream: bytes, n_msgs: int, n_bad: int):
    ref = mavutil.mavlink.MAVLink(None)
    ref.robust_parsing = True
    read = ("GLOBAL_POSITION_INT", "ATTITUDE_QUATERNION", "HOME_POSITION")
    parsed = ref.parse_buffer(stream) or ()
    want = [m for m in parsed if m.get_type() in read]
    if n_bad is None:  # a stream: as many BAD_DATA as pymavlink's parser of it reports
        n_bad = sum(m.get_type() == "BAD_DATA" for m in parsed)
        assert n_bad > 0
    # every message the link returned, + the HEARTBEAT it keeps; other types only where pymavlink
    # read the stream (the fast path skips them unread)
    assert link.bad_data == n_bad and link.received == len(got) + 1
    # the 50 Hz streams in stream order; HOME_POSITION may come ahead of them within one read
    got = [m for m in got if m.get_type() in read[:2]] + [m for m in got if m.get_type() == read[2]]
    want = [m for m in want if m.get_type() in read[:2]] + [m for m in want if m.get_type() == read[2]]
    assert [m.get_type() for m in got] == [m.get_type() for m in want] and len(got) == n_msgs
    for m, r in zip(got, want):
        assert (m.get_msgId(), m.get_srcSystem(), m.get_srcComponent()) == (r.get_msgId(), r.get_srcSystem(), r.get_srcComponent())
        assert {k: getattr(m, k) for k in r.fieldnames} == {k: getattr(r, k) for k in r.fieldnames}
    assert any(type(m).__module__ != type(want[0]).__module__ for m in got)  # the fast path was taken


def _poll_until(link, got, before_fn, timeout=2.0):
    deadline = time.monotonic() + timeout
    before = before_fn()
    while before_fn() == before and time.monotonic() < deadline:
        got += link.poll()
        time.sleep(0.002)


def test_telemetry_link_udp_fast_path_reads_what_pymavlink_reads():
    """GLOBAL_POSITION_INT / ATTITUDE_QUATERNION frames are read into records (mavlink_fast),
    HEARTBEAT / COMMAND_ACK / HOME_POSITION by pymavlink (first in their datagram), others skipped:
    the same messages, fields and counts as pymavlink's parser."""
    import socket

    mavutil, f = _telemetry_frames()
    datagrams = [f["gpi"], f["gpi"] + f["attq"], f["hb"] + f["gpi"], f["attq0"], f["bad"], f["attq"] + f["bad"],
                 f["att"] + f["home"] + f["gpi"]]
    base = free_udp_base(1)
    link = TelemetryLink(f"udpin:127.0.0.1:{base}", {33: 50.0, 31: 50.0})
    assert link.open(0.0) and link._udp is not None
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    got = []
    try:
        for d in datagrams:
            tx.sendto(d, ("127.0.0.1", base))
            _poll_until(link, got, lambda: (len(got), link.bad_data, link.received))
    finally:
        tx.close()
        link.close()
    _same_as_pymavlink(mavutil, link, got, b"".join(datagrams), 8, 2)


def test_telemetry_link_tcp_stream_cut_anywhere_reads_what_pymavlink_reads():
    """A TCP link's stream in chunks cut at every kind of place (inside a header, a payload, a
    CRC), with a MAVLink 1 frame and garbage bytes that pymavlink resynchronizes over: the same
    messages and fields as pymavlink's parser of the whole stream."""
    import socket

    mavutil, f = _telemetry_frames()
    mav1 = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    mav1.WIRE_PROTOCOL_VERSION = "1.0"
    v1 = mavutil.mavlink.MAVLink_attitude_message(1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(mav1, force_mavlink1=True)
    stream = b"".join([f["hb"], f["gpi"], f["attq"], f["att"], f["attq0"], f["home"], v1, b"\x00\x13\x37", f["gpi"],
                       f["attq"], f["gpi"], f["attq"], f["attq0"]] + [f["gpi"], f["attq"]] * 20)
    rng = np.random.default_rng(5)
    cuts = sorted(set(rng.integers(1, len(stream), 60).tolist()) | {3, 11, 40})
    chunks = [stream[a:b] for a, b in zip([0, *cuts], [*cuts, len(stream)])]
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    link = TelemetryLink(f"tcp:127.0.0.1:{srv.getsockname()[1]}", {33: 50.0, 31: 50.0})
    got = []
    try:
        assert link.open(0.0) and link._tcp is not None
        peer, _ = srv.accept()
        peer.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        for c in chunks:
            peer.sendall(c)
            time.sleep(0.001)
            got += link.poll()
        deadline = time.monotonic() + 2.0
        while len(got) < 5 + 4 + 40 and time.monotonic() < deadline:
            got += link.poll()
            time.sleep(0.002)
        peer.close()
    finally:
        link.close()
        srv.close()
    _same_as_pymavlink(mavutil, link, got, stream, 5 + 4 + 40, None)
