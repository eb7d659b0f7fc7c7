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
[control]
max_speed = inf
max_rate = inf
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
