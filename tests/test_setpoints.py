"""Setpoint generation against hand-built MAVLink messages, frames and limits."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from controllers import so3
from swarm_bridge import setpoint_messages as spm
from swarm_bridge import setpoints as sp
from swarm_bridge.mavlink_link import mavlink


def _mav(sysid=7, compid=191):
    m = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    m.seq = 0
    return m


def _random_R(rng, n=None):
    w = rng.normal(size=(3,) if n is None else (n, 3))
    return so3.exp(w)


def _payload(buf: bytes) -> bytes:
    """MAVLink 2 frame: 10-byte header, payload (trailing zeros stripped), 2-byte CRC."""
    assert buf[0] == 0xFD
    assert buf[1] == len(buf) - 12
    return buf[10:-2]


def _strip(b: bytes) -> bytes:
    n = len(b)
    while n > 1 and b[n - 1] == 0:
        n -= 1
    return b[:n]


def test_type_mask_constants():
    assert spm.TYPE_MASK_VELOCITY == 3527 == 0x0DC7
    assert spm.TYPE_MASK_VELOCITY_YAW_RATE == 1479 == 0x05C7
    assert spm.MAV_FRAME_LOCAL_NED == 1
    assert spm.ATTITUDE_IGNORE == 128
    # velocity bits are the only position/velocity/accel bits not ignored
    assert spm.TYPE_MASK_VELOCITY & (8 | 16 | 32) == 0
    assert spm.TYPE_MASK_VELOCITY & 2048 and not spm.TYPE_MASK_VELOCITY_YAW_RATE & 2048


def test_position_target_bytes_velocity_only():
    v = (1.25, -0.5, 0.125)
    msg = spm.position_target_message(123456, 7, 1, v)
    buf = msg.pack(_mav())
    # wire order: time_boot_ms, x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate, type_mask,
    # target_system, target_component, coordinate_frame
    want = struct.pack("<IfffffffffffHBBB", 123456, 0, 0, 0, *v, 0, 0, 0, 0, 0, 3527, 7, 1, 1)
    assert _payload(buf) == _strip(want)
    assert buf[5] == 7 and buf[6] == 191  # our sysid / compid
    assert int.from_bytes(buf[7:10], "little") == 84
    d = mavlink.MAVLink(None).decode(bytearray(buf))
    assert d.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert (d.coordinate_frame, d.type_mask, d.target_system, d.target_component) == (1, 3527, 7, 1)
    assert (d.vx, d.vy, d.vz, d.yaw_rate) == (1.25, -0.5, 0.125, 0.0)


def test_position_target_bytes_with_yaw_rate():
    msg = spm.position_target_message(42, 3, 1, (0.5, 0.25, -1.0), yaw_rate=-0.375)
    buf = msg.pack(_mav(3))
    want = struct.pack("<IfffffffffffHBBB", 42, 0, 0, 0, 0.5, 0.25, -1.0, 0, 0, 0, 0, -0.375, 1479, 3, 1, 1)
    assert _payload(buf) == _strip(want)
    d = mavlink.MAVLink(None).decode(bytearray(buf))
    assert (d.type_mask, d.yaw_rate, d.coordinate_frame) == (1479, -0.375, 1)


def test_attitude_target_bytes():
    msg = spm.attitude_target_message(99, 2, 1, (0.125, -0.25, 0.5), thrust=0.5)
    buf = msg.pack(_mav(2))
    # wire order: time_boot_ms, q[4], roll, pitch, yaw rates, thrust, target_system, target_component, type_mask
    want = struct.pack("<I4fffffBBB", 99, 1.0, 0, 0, 0, 0.125, -0.25, 0.5, 0.5, 2, 1, 128)
    assert _payload(buf) == _strip(want)
    d = mavlink.MAVLink(None).decode(bytearray(buf))
    assert d.get_type() == "SET_ATTITUDE_TARGET"
    assert d.type_mask == 128 and list(d.q) == [1.0, 0.0, 0.0, 0.0]
    assert (d.body_roll_rate, d.body_pitch_rate, d.body_yaw_rate, d.thrust) == (0.125, -0.25, 0.5, 0.5)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_rigid_body_messages_both_autopilots(autopilot):
    rng = np.random.default_rng(1)
    R = _random_R(rng)
    v_body = np.array([0.3, -0.2, 0.1])
    w_body = np.array([0.05, 0.02, -0.1])
    s = sp.rigid_body_setpoint(R, v_body, w_body, max_speed=2.0, max_rate=1.0)
    np.testing.assert_allclose(s.v_ned, R @ v_body, rtol=0, atol=1e-15)
    msgs = spm.setpoint_messages(s, 10, 1, 1, autopilot)
    assert [m.get_type() for m in msgs] == ["SET_POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET"]
    m84, m82 = (mavlink.MAVLink(None).decode(bytearray(m.pack(_mav(1)))) for m in msgs)
    assert (m84.coordinate_frame, m84.type_mask) == (1, 3527)
    np.testing.assert_allclose([m84.vx, m84.vy, m84.vz], R @ v_body, rtol=0, atol=1e-7)  # float32 wire
    assert m82.type_mask == 128 and m82.thrust == spm.HOLD_THRUST[autopilot] == 0.5
    np.testing.assert_allclose([m82.body_roll_rate, m82.body_pitch_rate, m82.body_yaw_rate], w_body, atol=1e-7)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_multirotor_messages_both_autopilots(autopilot):
    psi = 0.7
    v_level = np.array([0.4, 0.1, -0.2])
    s = sp.multirotor_setpoint(psi, v_level, 0.3, max_speed=2.0, max_rate=1.0)
    msgs = spm.setpoint_messages(s, 10, 1, 1, autopilot)
    assert len(msgs) == 1
    d = mavlink.MAVLink(None).decode(bytearray(msgs[0].pack(_mav(1))))
    assert (d.coordinate_frame, d.type_mask) == (1, 1479)
    c, s_ = math.cos(psi), math.sin(psi)
    want = [c * 0.4 - s_ * 0.1, s_ * 0.4 + c * 0.1, -0.2]
    np.testing.assert_allclose([d.vx, d.vy, d.vz], want, atol=1e-7)
    assert d.yaw_rate == pytest.approx(0.3, abs=1e-7)


def test_hold_setpoints():
    h = sp.hold_setpoint("rigid-body")
    assert h.is_hold and np.all(h.v_ned == 0) and np.all(h.w_body == 0) and h.yaw_rate is None
    h = sp.hold_setpoint("multirotor")
    assert h.is_hold and np.all(h.v_ned == 0) and h.yaw_rate == 0.0 and h.w_body is None
    m = spm.setpoint_messages(h, 0, 1, 1)
    assert len(m) == 1 and m[0].type_mask == 1479 and (m[0].vx, m[0].vy, m[0].vz, m[0].yaw_rate) == (0, 0, 0, 0)


def test_level_frame_split_and_bearings():
    rng = np.random.default_rng(2)
    roll, pitch, yaw = rng.uniform(-0.5, 0.5, 20), rng.uniform(-0.5, 0.5, 20), rng.uniform(-3, 3, 20)
    R = so3.euler_zyx_to_matrix(roll, pitch, yaw)
    psi, R_tilt = sp.level_frame(R)
    np.testing.assert_allclose(psi, yaw, atol=1e-12)
    np.testing.assert_allclose(so3.yaw_matrix(psi) @ R_tilt, R, atol=1e-12)
    # R_tilt has no yaw: its body x axis projects onto the level x axis (R_tilt[1, 0] = 0)
    np.testing.assert_allclose(R_tilt[:, 1, 0], 0.0, atol=1e-12)
    # a bearing measured in the tilted body equals the level-frame bearing Rz^T pbar
    pbar = rng.normal(size=(5, 3))
    pbar /= np.linalg.norm(pbar, axis=1, keepdims=True)
    b_body = pbar @ R[0]  # R^T pbar, row-wise
    np.testing.assert_allclose(sp.level_bearings(R[0], b_body), pbar @ so3.yaw_matrix(yaw[0]), atol=1e-12)


def test_earth_yaw_rate_matches_euler_kinematics_fd():
    """psi_dot = (q sin phi + r cos phi) / cos theta, checked against finite differences of
    yaw along dR/dt = R hat(w) (central difference, h = 1e-6: error O(h^2))."""
    rng = np.random.default_rng(3)
    for _ in range(10):
        R = so3.euler_zyx_to_matrix(*rng.uniform(-1.0, 1.0, 3))
        w = rng.normal(size=3)
        h = 1e-6
        _, _, y1 = so3.matrix_to_euler_zyx(R @ so3.exp(w * h))
        _, _, y0 = so3.matrix_to_euler_zyx(R @ so3.exp(-w * h))
        fd = (y1 - y0) / (2 * h)
        assert sp.earth_yaw_rate(R, w) == pytest.approx(float(fd), abs=1e-6)
    roll, pitch = 0.3, -0.2
    R = so3.euler_zyx_to_matrix(roll, pitch, 1.0)
    q, r = 0.4, -0.7
    want = (q * math.sin(roll) + r * math.cos(roll)) / math.cos(pitch)
    assert sp.earth_yaw_rate(R, (0.9, q, r)) == pytest.approx(want, abs=1e-12)


def test_saturation():
    v, s = sp.saturate_norm([3.0, 4.0, 0.0], 2.0)
    np.testing.assert_allclose(v, [1.2, 1.6, 0.0], atol=1e-15)
    assert s
    v, s = sp.saturate_norm([0.3, 0.4, 0.0], 2.0)
    assert not s and np.allclose(v, [0.3, 0.4, 0.0])
    v, s = sp.saturate_norm([np.nan, 0.0, 0.0], 2.0)
    assert s and np.all(v == 0)
    v, s = sp.saturate_norm([1e9, 0, 0], math.inf)
    assert not s
    out = sp.rigid_body_setpoint(np.eye(3), [10.0, 0, 0], [0, 0, 5.0], max_speed=2.0, max_rate=1.0)
    assert out.flags & sp.FLAG_SATURATED
    assert np.linalg.norm(out.v_ned) == pytest.approx(2.0) and np.linalg.norm(out.w_body) == pytest.approx(1.0)
    out = sp.multirotor_setpoint(0.0, [0, 0, 0], -4.0, max_speed=2.0, max_rate=1.0)
    assert out.yaw_rate == -1.0 and out.flags & sp.FLAG_SATURATED


def test_min_separation_removes_closing_component_only():
    d = np.array([[1.0, 0.0, 0.0]])  # neighbour straight north
    v, act = sp.min_separation_filter([1.0, 0.5, 0.0], d, [0.2], 0.3)
    assert act and np.allclose(v, [0.0, 0.5, 0.0])
    v, act = sp.min_separation_filter([-1.0, 0.5, 0.0], d, [0.2], 0.3)  # opening: untouched
    assert act and np.allclose(v, [-1.0, 0.5, 0.0])
    v, act = sp.min_separation_filter([1.0, 0.5, 0.0], d, [0.5], 0.3)  # far enough: untouched
    assert not act and np.allclose(v, [1.0, 0.5, 0.0])
    v, act = sp.min_separation_filter([1.0, 0.5, 0.0], d, [np.nan], 0.3)  # no range: unknown
    assert not act
    # two neighbours at 45 deg either side of north: no closing toward either afterwards
    rng = np.random.default_rng(4)
    for _ in range(50):
        dirs = rng.normal(size=(3, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        v0 = rng.normal(size=3)
        v, act = sp.min_separation_filter(v0, dirs, [0.1, 0.2, 0.25], 0.3)
        assert np.all(dirs @ v <= 1e-9)
        assert np.linalg.norm(v) <= np.linalg.norm(v0) + 1e-12


def test_geofence():
    lo, hi = (-10.0, -10.0, -20.0), (10.0, 10.0, 0.0)
    v, act = sp.geofence_filter([1.0, -1.0, 1.0], [10.0, -10.0, -5.0], lo, hi)
    assert act and np.allclose(v, [0.0, 0.0, 1.0])  # north and west faces reached
    v, act = sp.geofence_filter([-1.0, 1.0, 1.0], [10.0, -10.0, -5.0], lo, hi)  # moving back in
    assert not act and np.allclose(v, [-1.0, 1.0, 1.0])
    v, act = sp.geofence_filter([0.0, 0.0, 2.0], [0.0, 0.0, 0.5], lo, hi)  # below ground (z > 0): no descent
    assert act and np.allclose(v, 0.0)
    v, act = sp.geofence_filter([1.0, 0, 0], None, lo, hi)
    assert not act
    out = sp.rigid_body_setpoint(np.eye(3), [1.0, 0, 0], [0, 0, 0], 2.0, 1.0, p_ned=[11.0, 0, -5], box_min=lo, box_max=hi)
    assert out.flags & sp.FLAG_GEOFENCE and np.allclose(out.v_ned, 0.0)


def test_limits_combined_never_violate_either():
    rng = np.random.default_rng(5)
    lo, hi = np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 1.0])
    for _ in range(100):
        p = rng.uniform(-1.5, 1.5, 3)
        dirs = rng.normal(size=(2, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        v, flags = sp.apply_limits(rng.normal(size=3), p, dirs, [0.1, 0.1], 0.3, lo, hi)
        assert np.all(dirs @ v <= 1e-9)
        assert not np.any((p >= hi) & (v > 0)) and not np.any((p <= lo) & (v < 0))


def test_position_integrator_integrates_the_velocity_and_keeps_its_leash():
    from swarm_bridge.setpoints import PositionIntegrator

    pi = PositionIntegrator(leash_m=0.5, max_dt_s=0.1)
    pi.reset([0.0, 0.0, -10.0])
    v = np.array([0.2, -0.1, 0.05])
    for _ in range(50):  # 1 s at 50 Hz, the vehicle on the path: exact integral
        p_sp = pi.step(v, pi.p_sp, 0.02)
    np.testing.assert_allclose(p_sp, [0.2, -0.1, -9.95], atol=1e-12)
    # a vehicle that does not move: the target stops leash_m away, in the command's direction
    p = np.array([0.0, 0.0, -10.0])
    for _ in range(500):
        p_sp = pi.step(v, p, 0.02)
    assert abs(np.linalg.norm(p_sp - p) - 0.5) < 1e-12
    np.testing.assert_allclose((p_sp - p) / 0.5, v / np.linalg.norm(v), atol=0.05)
    # a pause of the sender does not throw the target ahead by more than max_dt_s of travel
    pi.reset(p)
    np.testing.assert_allclose(pi.step(v, p, 5.0), p + 0.1 * v, atol=1e-12)


def test_position_velocity_message_type_mask_uses_position_velocity_and_yaw_rate():
    from swarm_bridge.setpoint_messages import position_velocity_target_message

    m = position_velocity_target_message(5, 1, 1, [1.0, 2.0, -3.0], [0.1, 0.2, 0.3], 0.05)
    assert m.type_mask == 1472 and m.coordinate_frame == 1
    assert (m.x, m.y, m.z, m.vx, m.vy, m.vz, m.yaw_rate) == pytest.approx((1, 2, -3, 0.1, 0.2, 0.3, 0.05))
    assert not m.type_mask & 0b111 and not m.type_mask & 0b111000 and m.type_mask & (1 << 10)
