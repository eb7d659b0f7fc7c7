"""The agent: one tick equals the stacked law; the process lifecycle against real MAVLink/zenoh peers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers import laws, so3
from controllers.scenario import load_scenario, parse_scenario
from swarm_bridge.agent import AgentCore
from swarm_bridge.bus.schema import Camera, Range, Share, decode

MIXED = """
name = "mixed5"
[formation]
positions = [[0, 0, -10], [2, 0, -10], [0, 2, -11], [2, 2, -12], [1, 1, -13]]
attitudes = [[1, 0, 0, 0], [0.9238795325112867, 0, 0, 0.3826834323650898], [1, 0, 0, 0], [0.7071067811865476, 0, 0, -0.7071067811865476], [1, 0, 0, 0]]
bearing_edges = [[0, 1], [1, 0], [0, 2], [2, 3], [3, 1], [4, 0], [4, 3], [1, 4], [2, 4]]
distance_edges = [[0, 3], [2, 1], [4, 2]]
[initial]
seed = 3
position_noise = 0.5
attitude_noise_deg = 20.0
"""


def _bus(msg):
    """Through the wire format, as the bus delivers it."""
    return decode(msg.encode())


def _messages(sc, p, R, i, t=1.0):
    """Agent i's Camera and Range as the SITL sensors would publish them (noise-free)."""
    core = AgentCore(sc, i)
    ids = core.tab.share_ids
    u = p[i] - p[ids]
    r = np.linalg.norm(u, axis=1)
    b = (u / r[:, None]) @ R[i]  # R_i^T (p_i - p_j) / r
    cam = Camera(agent=i, seq=5, t_sim=t, t_wall_pub=0.0, ids=ids, b_body=b, std_rad=np.zeros(len(ids)))
    rng = Range(agent=i, seq=5, t_sim=t, t_wall_pub=0.0, ids=ids, r_m=r, std_m=np.zeros(len(ids)))
    return _bus(cam), _bus(rng)


def _tick_all(sc, p, R, mode, law):
    n = sc.n
    cams = [_messages(sc, p, R, j) for j in range(n)]
    shares = {}
    for j in range(n):
        s = AgentCore(sc, j, mode, law).share_message(3, 1.0, so3.matrix_to_quat_wxyz(R[j]), *cams[j])
        shares[j] = _bus(s)
    out = []
    for i in range(n):
        core = AgentCore(sc, i, mode, law, max_speed=math.inf, max_rate=math.inf, min_separation_m=0.0, geofence=False)
        res = core.tick(R[i], p[i], cams[i][0], cams[i][1], {j: shares[j] for j in core.tab.neighbours})
        assert res.dropped == 0 and not res.setpoint.flags
        out.append(res)
    return out


@pytest.mark.parametrize("law", ["gradient", "bearing_only", "paper_literal"])
@pytest.mark.parametrize("name", ["cube8", "mixed5"])
def test_rigid_body_tick_equals_stacked_law(name, law):
    sc = load_scenario(name) if name == "cube8" else parse_scenario(MIXED)
    p, R = sc.initial_state(0)
    v_body, w_body = laws.LAWS[law](p, R, sc.bearing_edges, sc.bearing_targets, sc.distance_edges,
                                    sc.distance_targets, sc.control.k_bearing, sc.control.k_distance)
    assert np.max(np.abs(v_body)) > 1e-3 and np.max(np.abs(w_body)) > 1e-3  # a non-trivial state
    for i, res in enumerate(_tick_all(sc, p, R, "rigid-body", law)):
        np.testing.assert_allclose(res.setpoint.v_ned, R[i] @ v_body[i], rtol=0, atol=1e-12)
        np.testing.assert_allclose(res.setpoint.w_body, w_body[i], rtol=0, atol=1e-12)
        assert res.setpoint.yaw_rate is None


@pytest.mark.parametrize("law", ["gradient", "bearing_only"])
@pytest.mark.parametrize("name", ["cube8", "mixed5"])
def test_multirotor_tick_equals_stacked_r3s1_law(name, law):
    """Tilted vehicles: the tick de-rotates bearings by roll/pitch; result = R^3 x S^1 law at (p, yaw)."""
    sc = load_scenario(name) if name == "cube8" else parse_scenario(MIXED)
    p, _ = sc.initial_state(0)
    rng = np.random.default_rng(11)
    n = sc.n
    roll, pitch, yaw = rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n), rng.uniform(-np.pi, np.pi, n)
    R = so3.euler_zyx_to_matrix(roll, pitch, yaw)
    yaw_t = so3.matrix_to_euler_zyx(sc.R_target)[2]
    bt_level = laws.level_bearing_targets(sc.p_target, yaw_t, sc.bearing_edges)
    v_level, yaw_rate = laws.LAWS_R3S1[law](p, yaw, sc.bearing_edges, bt_level, sc.distance_edges,
                                            sc.distance_targets, sc.control.k_bearing, sc.control.k_distance)
    assert np.max(np.abs(yaw_rate)) > 1e-3
    for i, res in enumerate(_tick_all(sc, p, R, "multirotor", law)):
        np.testing.assert_allclose(res.setpoint.v_ned, so3.yaw_matrix(yaw[i]) @ v_level[i], rtol=0, atol=1e-12)
        assert res.setpoint.yaw_rate == pytest.approx(yaw_rate[i], abs=1e-12)
        assert res.setpoint.w_body is None


def test_tick_holds_when_stale_or_without_attitude():
    sc = load_scenario("cube8")
    p, R = sc.initial_state(0)
    cam, rng = _messages(sc, p, R, 0)
    core = AgentCore(sc, 0)
    res = core.tick(R[0], p[0], cam, rng, {}, stale=True)
    assert res.setpoint.is_hold and np.all(res.setpoint.v_ned == 0) and res.hold_reason == "stale"
    res = core.tick(None, p[0], cam, rng, {})
    assert res.setpoint.is_hold and res.hold_reason == "no attitude"


def test_tick_drops_missing_edges_and_applies_limits():
    sc = load_scenario("cube8")
    p, R = sc.initial_state(0)
    cam, rng = _messages(sc, p, R, 0)
    keep = cam.ids != cam.ids[0]
    cam2 = Camera(0, 6, 1.0, 0.0, cam.ids[keep], cam.b_body[keep], cam.std_rad[keep])
    core = AgentCore(sc, 0)  # cube8 limits: 2 m/s, 1 rad/s, min separation 0.3 m
    res = core.tick(R[0], p[0], cam2, rng, {})
    n_in = len(core.tab.in_ids)
    assert res.dropped == 1 + n_in  # one camera edge, and every head edge (no shares)
    assert np.linalg.norm(res.v_body_cmd) <= 2.0 + 1e-12 and np.linalg.norm(res.setpoint.w_body) <= 1.0 + 1e-12
    # a neighbour 0.1 m away in the direction of travel: no closing velocity toward it
    j = int(cam.ids[0])
    d_toward = -(R[0] @ cam.b_body[0])
    rng2 = Range(0, 7, 1.0, 0.0, np.array([j]), np.array([0.1]), np.zeros(1))
    res = core.tick(R[0], p[0], cam, rng2, {})
    assert res.setpoint.flags & 8  # FLAG_MIN_SEPARATION
    assert float(res.setpoint.v_ned @ d_toward) <= 1e-12


@pytest.mark.parametrize("mode", ["rigid-body", "multirotor"])
def test_fill_tick_reuses_the_law_but_not_the_limits(mode):
    """A fill tick (same messages, same exposure attitude) gives the law's output of the camera
    tick again, with the limits of its own position; any new message or attitude recomputes."""
    sc = load_scenario("cube8")
    p, R = sc.initial_state(0)
    cams = [_messages(sc, p, R, j) for j in range(sc.n)]
    shares = {j: _bus(AgentCore(sc, j).share_message(3, 1.0, so3.matrix_to_quat_wxyz(R[j]), *cams[j])) for j in range(sc.n)}
    core = AgentCore(sc, 0, mode, geofence=False)
    mine = {j: shares[j] for j in core.tab.neighbours}
    cam, rng = cams[0]
    first = core.tick(R[0], p[0], cam, rng, mine)
    again = core.tick(R[0], p[0], cam, rng, mine)
    assert np.array_equal(again.setpoint.v_ned, first.setpoint.v_ned) and again.max_bearing_error == first.max_bearing_error
    # the limits still see this tick's position: at the geofence the outward velocity goes
    fenced = AgentCore(sc, 0, mode)
    v0 = fenced.tick(R[0], p[0], cam, rng, mine).setpoint.v_ned
    k = int(np.argmax(np.abs(v0)))
    edge = np.array(p[0], float)
    edge[k] = (sc.safety.geofence_max if v0[k] > 0 else sc.safety.geofence_min)[k]
    v_edge = fenced.tick(R[0], edge, cam, rng, mine).setpoint.v_ned
    assert abs(v0[k]) > 1e-3 and abs(v_edge[k]) < 1e-12
    # a new attitude (another object, other values) is a new law run, equal to a fresh core's
    R2 = so3.exp(np.array([0.0, 0.0, 0.3])) @ R[0]
    got = core.tick(R2, p[0], cam, rng, mine).setpoint.v_ned
    want = AgentCore(sc, 0, mode, geofence=False).tick(R2, p[0], cam, rng, mine).setpoint.v_ned
    assert np.array_equal(got, want) and not np.allclose(got, first.setpoint.v_ned)


def test_share_message_round_trip_and_contents():
    sc = parse_scenario(MIXED)
    p, R = sc.initial_state(0)
    cam, rng = _messages(sc, p, R, 2)
    core = AgentCore(sc, 2)
    s = _bus(core.share_message(1, 1.0, so3.matrix_to_quat_wxyz(R[2]), cam, rng))
    assert isinstance(s, Share) and s.agent == 2
    # agent 2: bearing edges (2,3), (2,4); distance edge (2,1)
    assert sorted(s.ids.tolist()) == [1, 3, 4]
    flags = dict(zip(s.ids.tolist(), s.flags.tolist()))
    assert flags == {3: 1, 4: 1, 1: 2}
    k = s.ids.tolist().index(1)
    assert s.dstar_m[k] == pytest.approx(np.linalg.norm(sc.p_target[2] - sc.p_target[1]), abs=1e-12)


# ====================================================================== process tests
# A real pymavlink udpin endpoint acts as the vehicle (PX4-like modes and acks) and a real
# zenoh peer session publishes the clock and the measurements; the agent is a separate process.

import os  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

from swarm_bridge.bus import keys  # noqa: E402
from swarm_bridge.bus.schema import (  # noqa: E402
    STATE_OFFBOARD, STATE_STALE, Clock, Event, EventCode, State,
)
from swarm_bridge.mavlink_link import mavlink, mavutil  # noqa: E402

PAIR = """
name = "pair2"
[formation]
positions = [[0, 0, -10], [2, 0, -10]]
bearing_edges = [[0, 1], [1, 0]]
[control]
law = "bearing_only"
rate_hz = 50.0
[sensors]
rate_hz = 30.0
[safety]
stale_after_s = 0.2
"""

PX4_LOITER = (4 << 16) | (3 << 24)
PX4_OFFBOARD = 6 << 16
PX4_POSCTL = 3 << 16


class UdpinVehicle:
    """A pymavlink `udpin` endpoint answering like a PX4 vehicle: HEARTBEAT, telemetry at 50 Hz,
    COMMAND_ACK addressed to the sender, DO_SET_MODE / ARM applied to its HEARTBEAT."""

    def __init__(self):
        self.conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=1, source_component=1)
        self.port = self.conn.port.getsockname()[1]
        self.custom_mode = PX4_LOITER
        self.armed = False
        self.heartbeat = True
        self.t_setpoint = -math.inf  # PX4's offboard loss: no setpoint for 1 s in OFFBOARD -> POSCTL
        self.deny_offboard = 0  # refuse this many more OFFBOARD requests (DENIED, as PX4 without a fresh stream)
        self.ignore_offboard = 0  # leave this many more OFFBOARD requests unanswered (no COMMAND_ACK)
        self.log: list[tuple[float, str, object]] = []  # (monotonic, type, msg)
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        t_tel = t_hb = 0.0
        t0 = time.monotonic()
        while not self._stop.is_set():
            self.conn.select(0.005)
            while True:
                m = self.conn.recv_msg()
                if m is None:
                    break
                self._handle(m)
            now = time.monotonic()
            if self.custom_mode == PX4_OFFBOARD and now - self.t_setpoint > 1.0:
                self.custom_mode = PX4_POSCTL
            if not self.conn.clients:
                continue
            ms = int((now - t0) * 1000)
            if now - t_tel >= 0.02:
                t_tel = now
                self.conn.mav.attitude_quaternion_send(ms, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
                self.conn.mav.local_position_ned_send(ms, 0.0, 0.0, -10.0, 0.0, 0.0, 0.0)
            if self.heartbeat and now - t_hb >= 0.25:
                t_hb = now
                base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
                self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                                             self.custom_mode, mavlink.MAV_STATE_ACTIVE)

    def _handle(self, m):
        t = m.get_type()
        if t in ("SET_POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET", "COMMAND_LONG"):
            self.log.append((time.monotonic(), t, m))
        if t == "SET_POSITION_TARGET_LOCAL_NED":
            self.t_setpoint = time.monotonic()
        if t == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_DO_SET_MODE and self.ignore_offboard > 0:
            self.ignore_offboard -= 1
            return
        if t == "COMMAND_LONG":
            result = mavlink.MAV_RESULT_ACCEPTED
            if m.command == mavlink.MAV_CMD_DO_SET_MODE:
                if int(m.param1) & 1 and int(m.param2) == 6 and self.deny_offboard > 0:
                    self.deny_offboard -= 1
                    result = mavlink.MAV_RESULT_DENIED
                elif int(m.param1) & 1 and int(m.param2) == 6:
                    self.custom_mode = PX4_OFFBOARD
                else:
                    result = mavlink.MAV_RESULT_DENIED
            elif m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed = m.param1 >= 0.5
            self.conn.mav.command_ack_send(m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())

    def setpoints(self, since=0.0):
        return [(t, m) for t, k, m in list(self.log) if k == "SET_POSITION_TARGET_LOCAL_NED" and t >= since]

    def commands(self, cmd):
        return [(t, m) for t, k, m in list(self.log) if k == "COMMAND_LONG" and m.command == cmd]

    def close(self):
        self._stop.set()
        self._t.join(2.0)
        self.conn.close()


class BusFeed:
    """A zenoh peer (listening on a free port) publishing the sim clock (100 Hz, real time),
    agent 0's camera and range (30 Hz) and agent 1's share; collects agent 0's state and events."""

    def __init__(self, sc, run_id):
        from swarm_bridge.bus.session import BusSubscriber, declare_publisher, free_tcp_endpoint, open_session

        self.endpoint = free_tcp_endpoint()
        self.session = open_session(mode="peer", listen=[self.endpoint])
        self.sc, self.run = sc, run_id
        self.pub = {k: declare_publisher(self.session, key) for k, key in
                    (("clock", keys.clock(run_id)), ("cam", keys.camera(run_id, 0)), ("rng", keys.range_(run_id, 0)),
                     ("share", keys.share(run_id, 1)))}
        self.states: list[State] = []
        self.events: list[Event] = []
        self.subs = [BusSubscriber(self.session, keys.state(run_id, 0), lambda m, k: self.states.append(m)),
                     BusSubscriber(self.session, keys.event(run_id, 0), lambda m, k: self.events.append(m))]
        self.camera_on = True
        self.cam_q = False  # True: agent 0's Camera carries its exposure attitude R[0]
        p = np.array([[0.0, 0.0, -10.0], [2.5, 0.5, -10.0]])  # off target: nonzero law output
        self.R = np.broadcast_to(np.eye(3), (2, 3, 3)).copy()
        self.p = p
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        t0 = time.monotonic()
        k = 0
        seq = 0
        while not self._stop.is_set():
            k += 1
            t_next = t0 + k * 0.01
            time.sleep(max(0.0, t_next - time.monotonic()))
            t_sim = k * 0.01
            self.pub["clock"].put(Clock(seq=k, t_sim=t_sim, t_wall=time.time(), speedup=1.0).encode())
            if k % 3 == 0 and self.camera_on:
                seq += 1
                cam, rng = _messages(self.sc, self.p, self.R, 0, t=t_sim)
                cam.seq = rng.seq = seq
                if self.cam_q:
                    cam.q_ned_body = so3.matrix_to_quat_wxyz(self.R[0])
                cam.t_wall_pub = time.time()
                self.pub["cam"].put(cam.encode())
                self.pub["rng"].put(rng.encode())
                c1, r1 = _messages(self.sc, self.p, self.R, 1, t=t_sim)
                s = AgentCore(self.sc, 1).share_message(seq, t_sim, np.array([1.0, 0, 0, 0]), c1, r1)
                self.pub["share"].put(s.encode())

    def garbage(self):
        self.pub["cam"].put(b"not a bus message")
        self.pub["cam"].put(Camera(0, 1, 0.0, 0.0, np.array([1]), np.array([[1.0, 0, 0]]), np.zeros(1)).encode()[:-3])

    def close(self):
        self._stop.set()
        self._t.join(2.0)
        for s in self.subs:
            s.close()
        self.session.close()


def _wait(pred, timeout, what, diag=None):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}" + (f": {diag()}" if diag else ""))


def _start_agent(tmp_path, scenario_file, vehicle, feed, run_id, *extra):
    env = dict(os.environ, HOME=str(tmp_path))
    out = open(tmp_path / "agent.log", "w")
    cmd = [sys.executable, "-m", "swarm_bridge.cli", "agent", "--scenario", str(scenario_file), "--id", "0",
           "--mavlink", f"udpout:127.0.0.1:{vehicle.port}", "--zenoh-connect", feed.endpoint, "--run-id", run_id,
           "--connect-timeout", "20", *extra]
    proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    out.close()
    return proc


def _stop(proc):
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait(5)


def _log(tmp_path):
    return (tmp_path / "agent.log").read_text()


@pytest.fixture
def rig(tmp_path):
    f = tmp_path / "pair2.toml"
    f.write_text(PAIR)
    sc = parse_scenario(PAIR)
    run_id = f"t{os.getpid()}"
    vehicle = UdpinVehicle()
    feed = BusFeed(sc, run_id)
    procs = []
    try:
        yield tmp_path, f, vehicle, feed, run_id, procs
    finally:
        for p in procs:
            _stop(p)
        feed.close()
        vehicle.close()


@pytest.mark.timeout(60)
def test_agent_process_lifecycle_stale_malformed_sigterm(rig):
    tmp_path, f, vehicle, feed, run_id, procs = rig
    proc = _start_agent(tmp_path, f, vehicle, feed, run_id, "--arm")
    procs.append(proc)
    _wait(lambda: "swarm-bridge agent 0: ready" in _log(tmp_path) or proc.poll() is not None, 30, "ready line")
    assert proc.poll() is None, _log(tmp_path)

    # hold setpoints streamed for >= 1 s (>= 10 messages) before the mode request
    (t_mode, m_mode), = vehicle.commands(mavlink.MAV_CMD_DO_SET_MODE)[:1]
    assert (m_mode.param1, m_mode.param2) == (1.0, 6.0)
    before = [m for t, m in vehicle.setpoints() if t < t_mode]
    assert len(before) >= 10
    assert all((m.vx, m.vy, m.vz) == (0.0, 0.0, 0.0) and m.type_mask == 3527 and m.coordinate_frame == 1 for m in before)
    assert t_mode - vehicle.setpoints()[0][0] >= 0.95
    arm = vehicle.commands(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
    assert arm and arm[0][0] > t_mode and vehicle.armed

    # mode confirmed, setpoints flowing from the law (nonzero: the pair is off target)
    _wait(lambda: any(s.flags & STATE_OFFBOARD for s in feed.states), 5, "OFFBOARD in State flags")
    _wait(lambda: len(vehicle.setpoints(time.monotonic() - 0.2)) >= 5, 5, "setpoints flowing")
    recent = vehicle.setpoints(time.monotonic() - 0.3)
    assert any(abs(m.vy) > 1e-3 for _, m in recent)
    assert any(e.code == EventCode.MODE_CHANGE for e in feed.events)
    # pacing: one setpoint per control slot, rate_hz = 50 per sim second (camera at 33 Hz here)
    s0 = feed.states[-1]
    _wait(lambda: feed.states[-1].t_sim > s0.t_sim + 2.0, 10, "2 s of sim time")
    s1 = feed.states[-1]
    rate = (s1.setpoints_sent - s0.setpoints_sent) / (s1.t_sim - s0.t_sim)
    assert 45.0 <= rate <= 55.0, rate

    # malformed payloads on its camera key: dropped and counted
    feed.garbage()
    _wait(lambda: feed.states and feed.states[-1].rejected >= 2, 5, "rejected count in State")
    assert proc.poll() is None

    # stale measurements -> hold (zero setpoints), STALE flag and event
    feed.camera_on = False
    _wait(lambda: feed.states and feed.states[-1].flags & STATE_STALE, 5, "STALE flag")
    t_stale = time.monotonic()
    time.sleep(0.2)
    held = vehicle.setpoints(t_stale)
    assert len(held) >= 5 and all((m.vx, m.vy, m.vz) == (0.0, 0.0, 0.0) for _, m in held)
    assert any(e.code == EventCode.STALE for e in feed.events)
    feed.camera_on = True
    _wait(lambda: feed.states and not feed.states[-1].flags & STATE_STALE, 5, "resume")

    # SIGTERM -> hold setpoints, then exit 0
    t_term = time.monotonic()
    os.killpg(proc.pid, signal.SIGTERM)
    assert proc.wait(10) == 0, _log(tmp_path)
    last = vehicle.setpoints(t_term)
    assert last and all((m.vx, m.vy, m.vz) == (0.0, 0.0, 0.0) for _, m in last[-3:])
    assert any(e.code == EventCode.STOPPED for e in feed.events)


@pytest.mark.timeout(60)
def test_agent_process_heartbeat_loss_exits_3(rig):
    tmp_path, f, vehicle, feed, run_id, procs = rig
    proc = _start_agent(tmp_path, f, vehicle, feed, run_id, "--heartbeat-timeout", "1.0")
    procs.append(proc)
    _wait(lambda: "swarm-bridge agent 0: ready" in _log(tmp_path) or proc.poll() is not None, 30, "ready line")
    assert proc.poll() is None, _log(tmp_path)
    vehicle.heartbeat = False
    t0 = time.monotonic()
    assert proc.wait(10) == 3, _log(tmp_path)
    assert 0.9 < time.monotonic() - t0 < 4.0
    assert any(e.code == EventCode.HEARTBEAT_LOST for e in feed.events)
    assert any(s.flags & 4 for s in feed.states)  # STATE_HEARTBEAT_LOST reported before exit


# ---------------------------------------------------------------------- against the real SITL

TRIO = """
name = "trio3"
[formation]
positions = [[0, 0, -10], [3, 0, -10], [0, 3, -11]]
bearing_edges = [[0, 1], [1, 0], [0, 2], [2, 0], [1, 2], [2, 1]]
distance_edges = [[0, 1]]
[initial]
seed = 2
position_noise = 0.6
[control]
law = "gradient"
rate_hz = 50.0
max_speed = 2.0
[sensors]
rate_hz = 30.0
"""


@pytest.mark.timeout(90)
@pytest.mark.parametrize("autopilot,mode", [("ardupilot", "multirotor"), ("px4", "rigid-body")])
def test_agents_fly_the_real_sitl_then_report_its_loss(tmp_path, autopilot, mode):
    """swarm-sitl (its own sensors on the bus) + one agent process per vehicle: GUIDED/OFFBOARD
    confirmed, the bearing error falls; the SITL killed -> every agent reports and exits 3."""
    from sitl.testing import SitlProcess, free_udp_base
    from swarm_bridge.bus.session import BusSubscriber, free_tcp_endpoint, open_session

    f = tmp_path / "trio3.toml"
    f.write_text(TRIO)
    n = 3
    run_id = f"s{os.getpid()}"
    ep = free_tcp_endpoint()
    hub = open_session(mode="router", listen=[ep])
    states: dict[int, list[State]] = {i: [] for i in range(n)}
    events: list[Event] = []
    subs = [BusSubscriber(hub, keys.all_agents(run_id, "state"), lambda m, k: states[m.agent].append(m)),
            BusSubscriber(hub, keys.all_agents(run_id, "event"), lambda m, k: events.append(m))]
    base = free_udp_base(n)
    airframe = "multirotor" if mode == "multirotor" else "rigid-body"
    env = dict(os.environ, HOME=str(tmp_path))
    agents = []
    sitl = SitlProcess(str(f), "--base-port", str(base), "--autopilot", autopilot, "--airframe", airframe,
                       "--speedup", "1", "--zenoh-connect", ep, "--run-id", run_id, env=env)
    try:
        sitl.__enter__()
        for i in range(n):
            log = open(tmp_path / f"agent{i}.log", "w")
            agents.append(subprocess.Popen(
                [sys.executable, "-m", "swarm_bridge.cli", "agent", "--scenario", str(f), "--id", str(i),
                 "--mavlink", f"udpout:127.0.0.1:{base + i}", "--zenoh-connect", ep, "--run-id", run_id,
                 "--mode", mode, "--arm", "--heartbeat-timeout", "3"],
                stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True))
            log.close()
        logs = lambda: [(tmp_path / f"agent{i}.log").read_text() for i in range(n)]  # noqa: E731
        _wait(lambda: all("ready" in t for t in logs()) or any(a.poll() is not None for a in agents), 40,
              "every agent ready")
        assert all(a.poll() is None for a in agents), logs()
        want = "GUIDED" if autopilot == "ardupilot" else "OFFBOARD"
        _wait(lambda: all(s and s[-1].flight_mode == want and s[-1].flags & STATE_OFFBOARD and s[-1].flags & 128
                          for s in states.values()), 10, f"{want} + ARMED in every State",
              lambda: [(s[-1].flight_mode, hex(s[-1].flags)) for s in states.values() if s])
        err0 = max(s[-1].max_bearing_error for s in states.values())
        t_sim0 = min(s[-1].t_sim for s in states.values())
        _wait(lambda: min(s[-1].t_sim for s in states.values()) > t_sim0 + 4.0, 20, "4 s of sim time")
        err1 = max(s[-1].max_bearing_error for s in states.values())
        assert err1 < 0.75 * err0, (err0, err1, [(s[-1].max_bearing_error, hex(s[-1].flags), s[-1].t_sim, s[-1].sp_v_ned) for s in states.values()])
        assert all(np.all(np.isfinite(s[-1].sp_v_ned)) for s in states.values())
        # the SITL dies: agents see the heartbeat go, report it, exit 3
        os.killpg(sitl.proc.pid, signal.SIGKILL)
        codes = [a.wait(15) for a in agents]
        assert codes == [3] * n, logs()
        assert {e.source for e in events if e.code == EventCode.HEARTBEAT_LOST} == set(range(n))
    finally:
        for a in agents:
            _stop(a)
        sitl.stop()
        for s in subs:
            s.close()
        hub.close()


# ---------------------------------------------------------------------- MAVLink link: signing

def test_read_signing_key_formats(tmp_path):
    from swarm_bridge.errors import UserError
    from swarm_bridge.mavlink_signing import read_key_file as read_signing_key

    key = bytes(range(32))
    (tmp_path / "raw").write_bytes(key)
    (tmp_path / "hex").write_text(key.hex() + "\n")
    (tmp_path / "bad").write_text("abc")
    assert read_signing_key(tmp_path / "raw") == key
    assert read_signing_key(tmp_path / "hex") == key
    with pytest.raises(UserError, match="32 raw bytes or 64 hex"):
        read_signing_key(tmp_path / "bad")
    with pytest.raises(UserError, match="cannot read"):
        read_signing_key(tmp_path / "missing")


@pytest.mark.timeout(60)
def test_vehicle_link_signed_against_sitl(tmp_path):
    """The vehicle's key derived from the fleet secret on both sides: heartbeat, ACKed
    SET_MESSAGE_INTERVAL, telemetry. Wrong key, no key, the underived secret or another
    vehicle's key: the SITL drops our frames, so no HEARTBEAT ever comes back (LinkError)."""
    from sitl.testing import SitlProcess, free_udp_base
    from swarm_bridge.mavlink_link import LinkError, VehicleLink
    from swarm_bridge.mavlink_signing import read_key_file as read_signing_key
    from swarm_bridge.mavlink_signing import derive_key

    f = tmp_path / "pair2.toml"
    f.write_text(PAIR)
    kf = tmp_path / "key.hex"
    kf.write_text(os.urandom(32).hex() + "\n")
    key = derive_key(read_signing_key(kf), 2)  # vehicle 1 is system 2
    base = free_udp_base(2)
    with SitlProcess(str(f), "--base-port", str(base), "--signing-key-file", str(kf)):
        with VehicleLink(f"udpout:127.0.0.1:{base + 1}", signing_key=key) as link:
            assert link.wait_heartbeat(10) == "px4"
            assert link.target_system == 2 and link.mav.srcSystem == 2
            assert link.request_message_interval(mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 50.0) == mavlink.MAV_RESULT_ACCEPTED
            _wait(lambda: link.poll(0.02) >= 0 and link.tel.q_ned_body is not None, 5, "signed telemetry")
            assert not link.mode_is_offboard()
        # another key, none, the fleet secret itself, or vehicle 1's key on vehicle 0's link
        for wrong in (bytes(32), None, read_signing_key(kf), key):
            with VehicleLink(f"udpout:127.0.0.1:{base}", signing_key=wrong) as link:
                with pytest.raises(LinkError, match="no vehicle HEARTBEAT"):
                    link.wait_heartbeat(1.5)


def test_link_keeps_only_wanted_frames_of_a_datagram():
    from swarm_bridge.mavlink_fast import split_frames

    def _keep_frames(data, wanted):  # the signed link's filter: nothing parsed here
        return split_frames(data, wanted, {})[1]

    m = mavlink.MAVLink(None, 1, 1)
    hb = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(m)
    att = mavlink.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0, 0, 0).pack(m)
    q = mavlink.MAVLink_attitude_quaternion_message(5, 1, 0, 0, 0, 0, 0, 0).pack(m)
    assert _keep_frames(hb + att + q, frozenset({0, 31})) == hb + q
    r = mavlink.MAVLink(None)
    r.robust_parsing = True
    got = r.parse_buffer(_keep_frames(b"\x01\x02junk" + hb, frozenset({0})))
    assert [x.get_type() for x in got] == ["BAD_DATA", "HEARTBEAT"]  # garbage still reaches the parser
    m.signing.secret_key, m.signing.sign_outgoing, m.signing.timestamp = bytes(32), True, 1
    s_att = mavlink.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0, 0, 0).pack(m)
    s_hb = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(m)
    assert _keep_frames(s_att + s_hb, frozenset({0})) == s_hb  # 13-byte signature skipped with its frame


@pytest.mark.parametrize("signed", [False, True])
def test_send_batch_puts_both_setpoint_frames_in_one_datagram(signed):
    """One tick's #84 + #82 go out as ONE UDP datagram whose frames a MAVLink parser reads back
    in order, with consecutive sequence numbers (and valid signatures when signing is on)."""
    import socket as _socket

    from swarm_bridge import setpoint_messages as spm
    from swarm_bridge import setpoints as sp
    from swarm_bridge.mavlink_link import VehicleLink

    key = os.urandom(32) if signed else None
    rx = _socket.socket(_socket.AF_INET, _socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    try:
        with VehicleLink(f"udpout:127.0.0.1:{rx.getsockname()[1]}", source_system=3, signing_key=key) as link:
            setp = sp.rigid_body_setpoint(np.eye(3), np.array([0.5, -0.2, 0.1]), np.array([0.0, 0.0, 0.3]), 2.0, 1.0)
            msgs = spm.setpoint_messages(setp, 1234, 3, 1, "px4")
            assert len(msgs) == 2
            link.send_batch(msgs)
            data = rx.recv(65535)
            assert link.port.sent == 2
        r = mavlink.MAVLink(None)
        r.robust_parsing = True
        if signed:
            r.signing.secret_key = key
        got = r.parse_buffer(data)
        assert [m.get_type() for m in got] == ["SET_POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET"]
        assert got[1].get_seq() == (got[0].get_seq() + 1) % 256
        assert got[0].type_mask == spm.TYPE_MASK_VELOCITY == 3527 and got[0].coordinate_frame == 1
        assert np.allclose([got[0].vx, got[0].vy, got[0].vz], setp.v_ned, atol=1e-6)
        assert np.allclose([got[1].body_roll_rate, got[1].body_pitch_rate, got[1].body_yaw_rate], setp.w_body, atol=1e-6)
        assert all(m.get_signed() == signed for m in got)
    finally:
        rx.close()


def test_send_payloads_puts_the_bytes_send_batch_puts():
    """The stream's message-free path (setpoint_payloads -> MavPort.send_payloads) sends the very
    datagram send_batch sends for the same setpoint and sequence number, for every setpoint kind
    and autopilot flavour; a signed link refuses it (pymavlink signs message objects)."""
    import socket as _socket

    from swarm_bridge import setpoint_messages as spm
    from swarm_bridge import setpoints as sp
    from swarm_bridge.mavlink_link import VehicleLink

    rx = _socket.socket(_socket.AF_INET, _socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    rng = np.random.default_rng(4)
    try:
        with VehicleLink(f"udpout:127.0.0.1:{rx.getsockname()[1]}", source_system=3) as link:
            kinds = [sp.rigid_body_setpoint(so3.exp(rng.normal(size=3)), rng.normal(size=3), rng.normal(size=3), 2.0, 1.0),
                     sp.multirotor_setpoint(0.7, rng.normal(size=3), -0.4, 2.0, 1.0), sp.hold_setpoint("rigid-body")]
            for setp in kinds:
                for autopilot in ("px4", "ardupilot", "generic"):
                    args = (setp, 4000123, 3, 1, autopilot)
                    link.mav.seq = 250
                    link.send_batch(spm.setpoint_messages(*args))
                    want = rx.recv(65535)
                    link.mav.seq = 250
                    assert link.send_payloads(spm.setpoint_payloads(*args))
                    assert rx.recv(65535) == want and link.mav.seq == (250 + len(spm.setpoint_messages(*args))) % 256
            args = (99, 3, 1, rng.normal(size=3), rng.normal(size=3), 0.3)
            link.mav.seq = 7
            link.send_batch([spm.position_velocity_target_message(*args)])
            want = rx.recv(65535)
            link.mav.seq = 7
            assert link.send_payloads([spm.position_velocity_target_payload(*args)]) and rx.recv(65535) == want
        with VehicleLink(f"udpout:127.0.0.1:{rx.getsockname()[1]}", source_system=3, signing_key=os.urandom(32)) as link:
            assert not link.send_payloads(spm.setpoint_payloads(kinds[0], 1, 3, 1))
            assert link.port.sent == 0
    finally:
        rx.close()


def _ready_then_offboard_lost(rig, vehicle_then):
    """Agent 0 started and ready, then stopped (SIGSTOP) until its vehicle's offboard loss drops
    it to POSCTL; `vehicle_then(vehicle)` runs before the agent continues. -> (proc, DO_SET_MODE
    commands the vehicle had before the stop)."""
    tmp_path, f, vehicle, feed, run_id, procs = rig
    proc = _start_agent(tmp_path, f, vehicle, feed, run_id)
    procs.append(proc)
    _wait(lambda: "swarm-bridge agent 0: ready" in _log(tmp_path) or proc.poll() is not None, 30, "ready line")
    n_mode = len(vehicle.commands(mavlink.MAV_CMD_DO_SET_MODE))
    os.killpg(proc.pid, signal.SIGSTOP)
    try:
        _wait(lambda: vehicle.custom_mode == PX4_POSCTL, 5, "offboard loss on the vehicle")
        vehicle_then(vehicle)
    finally:
        os.killpg(proc.pid, signal.SIGCONT)
    return proc, n_mode


@pytest.mark.timeout(60)
def test_agent_reengages_only_after_its_own_setpoint_gap(rig):
    """Agent stopped (SIGSTOP) 1.5 s: the vehicle's offboard loss drops it to POSCTL; the agent
    sees its own gap and asks for OFFBOARD again, and once more after the vehicle refused the
    first request. A mode change without a gap (a pilot) stays."""
    vehicle, feed = rig[2], rig[3]

    def deny_one(v):
        time.sleep(0.3)
        v.deny_offboard = 1

    proc, n_mode = _ready_then_offboard_lost(rig, deny_one)
    _wait(lambda: len(vehicle.commands(mavlink.MAV_CMD_DO_SET_MODE)) == n_mode + 2 and vehicle.custom_mode == PX4_OFFBOARD,
          10, "re-engaged OFFBOARD at the second request")
    _wait(lambda: any("re-engage 2/" in e.text for e in feed.events), 5, "re-engage events")
    texts = [e.text for e in feed.events if "re-engage" in e.text]
    assert texts[:2] == ["re-engage 1/5: mode request failed (2)", "re-engage 2/5: mode request accepted"], texts
    t1, t2 = (t for t, _ in vehicle.commands(mavlink.MAV_CMD_DO_SET_MODE)[n_mode:])
    assert t2 - t1 >= 0.9  # 1 s of flowing setpoints between the requests
    # a pilot switches to POSCTL while setpoints keep flowing: respected
    time.sleep(2.0)
    n_mode = len(vehicle.commands(mavlink.MAV_CMD_DO_SET_MODE))
    vehicle.custom_mode = PX4_POSCTL
    _wait(lambda: any(e.code == EventCode.MODE_CHANGE and "POSCTL" in e.text and "gap" not in e.text
                      for e in feed.events), 5, "mode change reported")
    time.sleep(1.5)
    assert len(vehicle.commands(mavlink.MAV_CMD_DO_SET_MODE)) == n_mode
    assert vehicle.custom_mode == PX4_POSCTL and proc.poll() is None


@pytest.mark.timeout(60)
def test_agent_keeps_streaming_while_its_reengage_request_waits(rig):
    """The vehicle leaves the agent's first re-engage request unanswered: the control loop does
    not wait for the COMMAND_ACK (its setpoints keep flowing at the control rate), sends the
    request again 1.5 s later (confirmation 1), and the vehicle is back in OFFBOARD."""
    vehicle, feed = rig[2], rig[3]
    _, n_mode = _ready_then_offboard_lost(rig, lambda v: setattr(v, "ignore_offboard", 1))
    _wait(lambda: vehicle.custom_mode == PX4_OFFBOARD, 10, "re-engaged OFFBOARD")
    (t1, m1), (t2, m2) = vehicle.commands(mavlink.MAV_CMD_DO_SET_MODE)[n_mode:n_mode + 2]
    assert (m1.confirmation, m2.confirmation) == (0, 1) and 1.4 <= t2 - t1 <= 2.5
    during = [(t, m) for t, m in vehicle.setpoints(t1) if t <= t2]
    sent = [t for t, _ in during]
    assert len(sent) >= 20 and max(b - a for a, b in zip(sent, sent[1:])) < 0.25, "the stream paused"
    # the law's setpoints, not hold setpoints streamed by a loop waiting for the ACK
    moving = [m for _, m in during if math.hypot(m.vx, m.vy, m.vz) > 1e-3]
    assert len(moving) >= 0.8 * len(during), (len(moving), len(during))
    _wait(lambda: any("re-engage 1/5: mode request accepted" in e.text for e in feed.events), 5, "re-engage event")


@pytest.mark.timeout(60)
@pytest.mark.parametrize("mode", ["rigid-body", "multirotor"])
def test_agent_measures_in_the_cameras_exposure_attitude(rig, mode):
    """The Camera says agent 0 was yawed 60 deg at the exposure; the autopilot reports level and
    north (a stale attitude). The setpoint is the law in the exposure's frame, and agent 0's Share
    carries the exposure attitude: bearings and their frame always travel together."""
    from swarm_bridge.bus.session import BusSubscriber

    tmp_path, f, vehicle, feed, run_id, procs = rig
    sc = feed.sc
    R_exp = so3.yaw_matrix(np.radians(60.0))
    feed.R[0] = R_exp
    feed.cam_q = True
    shares0 = []
    sub = BusSubscriber(feed.session, keys.share(run_id, 0), lambda m, k: shares0.append(m))
    try:
        proc = _start_agent(tmp_path, f, vehicle, feed, run_id, "--mode", mode)
        procs.append(proc)
        _wait(lambda: "swarm-bridge agent 0: ready" in _log(tmp_path) or proc.poll() is not None, 30, "ready line")
        time.sleep(0.3)
        recent = vehicle.setpoints(time.monotonic() - 0.3)
        cam, rng = _messages(sc, feed.p, feed.R, 0)
        cam.q_ned_body = so3.matrix_to_quat_wxyz(R_exp)
        c1, r1 = _messages(sc, feed.p, feed.R, 1)
        share1 = {1: _bus(AgentCore(sc, 1).share_message(1, 1.0, np.array([1.0, 0, 0, 0]), c1, r1))}
        p_ned = np.array([0.0, 0.0, -10.0])  # the vehicle's LOCAL_POSITION_NED
        want = AgentCore(sc, 0, mode).tick(R_exp, p_ned, cam, rng, share1).setpoint.v_ned
        wrong = AgentCore(sc, 0, mode).tick(np.eye(3), p_ned, cam, rng, share1).setpoint.v_ned
        assert np.linalg.norm(want - wrong) > 0.5 * np.linalg.norm(want) > 0.05
        assert len(recent) >= 5
        for _, m in recent:  # float32 on the wire
            np.testing.assert_allclose([m.vx, m.vy, m.vz], want, rtol=0, atol=1e-6 * (1 + np.linalg.norm(want)))
        _wait(lambda: shares0, 5, "agent 0's Share")
        np.testing.assert_allclose(shares0[-1].q_ned_body, cam.q_ned_body, rtol=0, atol=1e-12)
    finally:
        sub.close()


@pytest.mark.parametrize("args,needle", [
    (["--scenario", "nope-no-such"], "nope-no-such"),
    (["--scenario", "cube8", "--id", "99"], "--id 99"),
    (["--scenario", "cube8", "--mavlink", "/dev/ttyNOPE"], "--mavlink /dev/ttyNOPE"),
    (["--scenario", "cube8", "--signing-key-file", "/nonexistent/key"], "--signing-key-file"),
    (["--scenario", "cube8", "--run-id", "a/b"], "--run-id"),
    (["--scenario", "cube8", "--mode", "plane"], "--mode"),
    (["--mavlink", "udpout:127.0.0.1:9"], "--scenario"),
])
def test_agent_cli_bad_input_one_line_exit_2(args, needle, capsys, tmp_path, monkeypatch):
    from swarm_bridge.cli import main

    monkeypatch.setenv("HOME", str(tmp_path))
    base = {"--id": "0", "--mavlink": "udpout:127.0.0.1:9"}
    argv = list(args)
    for k, v in base.items():
        if k not in argv:
            argv += [k, v]
    assert main(["agent", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("swarm-bridge agent: error:") and needle in err and len(err.splitlines()) == 1, err


@pytest.mark.timeout(60)
def test_vehicle_link_param_set_on_ardupilot_sitl(tmp_path):
    """PARAM_SET WP_YAW_BEHAVIOR = 0 (what a rigid-body agent does on ArduPilot) is echoed by
    PARAM_VALUE; GUIDED is custom mode 4 and confirmed from HEARTBEAT."""
    from sitl.testing import SitlProcess, free_udp_base
    from swarm_bridge.mavlink_link import VehicleLink

    f = tmp_path / "pair2.toml"
    f.write_text(PAIR)
    base = free_udp_base(2)
    with SitlProcess(str(f), "--base-port", str(base), "--autopilot", "ardupilot"):
        with VehicleLink(f"udpout:127.0.0.1:{base}") as link:
            assert link.wait_heartbeat(10) == "ardupilot"
            assert link.set_param("WP_YAW_BEHAVIOR", 0, mavlink.MAV_PARAM_TYPE_INT8) == 0.0
            assert link.request_offboard() == mavlink.MAV_RESULT_ACCEPTED
            assert link.commands.wait_heartbeat_state(lambda c: c.mode_is_offboard(), 5.0)
            assert link.tel.custom_mode == 4 and link.mode_name() == "GUIDED"
