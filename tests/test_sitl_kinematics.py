"""Exact kinematics of the SITL, driven over real UDP by a pymavlink peer, stepped by hand so sim
time is exact: body rates -> SO(3) exponential, LOCAL_NED straight line, frame 8 yaw-only
rotation, frame 12 body velocity, setpoint loss -> hold within COM_OF_LOSS_T + one tick, the
multirotor's tilt = atan(a/g), ArduCopter's GUID_TIMEOUT decay."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers import so3
from sitl.world import GRAVITY, World, WorldConfig
from sitl_peer import command, offboard, pump, rates_sp, run_for, settle, sitl_and_peers, velocity_sp

DT = 0.005


def _random_R(rng, n):
    return so3.exp(rng.normal(size=(n, 3)) * 0.8)


@pytest.fixture
def rng():
    return np.random.default_rng(42)


def test_constant_body_rate_matches_so3_exp(rng):
    R0 = _random_R(rng, 2)
    with sitl_and_peers(2, R0=R0, max_rate=10.0) as (sitl, peer):
        w = np.array([0.3, -0.2, 0.5]).astype(np.float32).astype(float)  # rates travel as float32
        rates_sp(peer, w)
        velocity_sp(peer, 1, (0, 0, 0))
        pump(sitl)
        offboard(peer, sitl)
        p0 = sitl.world.p_ned.copy()
        run_for(sitl, 1.0)
        R_expected = R0[0] @ so3.exp(w * 1.0)
        assert np.max(np.abs(sitl.world.R_ned_body[0] - R_expected)) < 1e-9
        # the other vehicle got nothing: it has not moved
        np.testing.assert_array_equal(sitl.world.R_ned_body[1], so3.orthonormalize(R0[1]))
        np.testing.assert_allclose(sitl.world.p_ned, p0, atol=1e-12)
        # reported ATTITUDE_QUATERNION agrees (float32 on the wire)
        q = peer.of_type("ATTITUDE_QUATERNION")[-1]
        tb = q.time_boot_ms
        assert abs(tb - 1000) <= 100  # sent at the 10 Hz default within the last 0.1 s
        R_wire = so3.quat_wxyz_to_matrix([q.q1, q.q2, q.q3, q.q4])
        k = int(round(tb / 1000 / DT))
        R_at = R0[0] @ so3.exp(w * k * DT)
        assert np.max(np.abs(R_wire - R_at)) < 1e-6


def test_local_ned_velocity_is_a_straight_line(rng):
    R0 = _random_R(rng, 2)
    with sitl_and_peers(2, R0=R0) as (sitl, peer):
        v = np.array([1.2, -0.7, 0.4]).astype(np.float32).astype(float)
        velocity_sp(peer, 1, v)
        pump(sitl)
        offboard(peer, sitl)
        p0 = sitl.world.p_ned[0].copy()
        for k in range(1, 101):
            sitl.step()
            if k % 25 == 0:
                np.testing.assert_allclose(sitl.world.p_ned[0], p0 + v * k * DT, rtol=0, atol=1e-12)
        # attitude untouched by a velocity-only setpoint
        np.testing.assert_allclose(sitl.world.R_ned_body[0], so3.orthonormalize(R0[0]), atol=1e-15)
        lp = peer.of_type("LOCAL_POSITION_NED")[-1]
        assert np.allclose([lp.vx, lp.vy, lp.vz], v, atol=1e-6)


def test_frame8_is_rotated_by_yaw_only(rng):
    roll, pitch, yaw = 0.3, -0.25, 1.1
    R0 = np.stack([so3.euler_zyx_to_matrix(roll, pitch, yaw), np.eye(3)])
    with sitl_and_peers(2, R0=R0) as (sitl, peer):
        v_body = np.array([1.0, 0.5, 0.2]).astype(np.float32).astype(float)
        velocity_sp(peer, 8, v_body)
        pump(sitl)
        offboard(peer, sitl)
        p0 = sitl.world.p_ned[0].copy()
        run_for(sitl, 0.5)
        d = sitl.world.p_ned[0] - p0
        expected = so3.yaw_matrix(yaw) @ v_body * 0.5
        np.testing.assert_allclose(d, expected, atol=1e-12)
        full = R0[0] @ v_body * 0.5  # the spec's full-attitude reading: not what autopilots do
        assert np.linalg.norm(d - full) > 0.05


def test_frame12_body_frd_follows_the_body_while_rotating(rng):
    with sitl_and_peers(2, max_rate=10.0) as (sitl, peer):
        v_body = np.array([1.0, 0.0, 0.0])
        w = np.array([0.0, 0.0, 0.8]).astype(np.float32).astype(float)
        velocity_sp(peer, 12, v_body)
        rates_sp(peer, w)
        pump(sitl)
        offboard(peer, sitl)
        p0 = sitl.world.p_ned[0].copy()
        T = 0.5
        run_for(sitl, T)
        # p_{k+1} = p_k + R_k v dt with R_k = exp(w k dt): the discrete sum, exactly
        k = np.arange(int(round(T / DT)))
        Rk = so3.exp(w[None, :] * (k * DT)[:, None])
        expected = p0 + DT * np.einsum("kij,j->i", Rk, v_body)
        np.testing.assert_allclose(sitl.world.p_ned[0], expected, atol=1e-12)


@pytest.mark.parametrize("loss_t", [1.0, 0.37])
def test_setpoint_loss_holds_within_com_of_loss_t_plus_one_tick(loss_t):
    with sitl_and_peers(2) as (sitl, peer):
        if loss_t != 1.0:
            peer.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", loss_t, mavutil_real32())
            msgs = settle(peer, sitl)
            pv = [m for m in msgs if m.get_type() == "PARAM_VALUE"]
            assert pv and abs(pv[-1].param_value - loss_t) < 1e-6
        v = np.array([2.0, 0.0, 0.0])
        velocity_sp(peer, 1, v)
        pump(sitl)
        offboard(peer, sitl)
        t_sp = sitl.world.t  # the last setpoint arrived at this sim time
        x0 = sitl.world.p_ned[0, 0]
        veh = sitl.fleet.vehicles[0]
        t_hold = None
        for _ in range(int((loss_t + 0.5) / DT)):
            sitl.step()
            if veh.mode != "OFFBOARD" and t_hold is None:
                t_hold = sitl.world.t - DT  # the check at the start of this tick switched to hold
        assert t_hold is not None
        assert loss_t <= t_hold - t_sp <= loss_t + DT + 1e-12
        assert veh.mode == "POSCTL"
        # it moved at v until the hold, then stopped (no lag configured)
        moved = sitl.world.p_ned[0, 0] - x0
        assert loss_t * 2.0 - 1e-9 <= moved <= (loss_t + DT) * 2.0 + 1e-9
        assert np.all(sitl.world.v_ned[0] == 0.0)
        texts = [m.text for m in peer.of_type("STATUSTEXT")]
        assert any("offboard lost" in t for t in texts)
        hb = peer.of_type("HEARTBEAT")[-1]
        sitl.step()
        run_for(sitl, 1.0)
        hb = peer.of_type("HEARTBEAT")[-1]
        assert hb.custom_mode == (3 << 16)  # POSCTL, visible in the next HEARTBEAT


def mavutil_real32() -> int:
    return 9  # MAV_PARAM_TYPE_REAL32


def test_offboard_refused_until_setpoints_streamed():
    with sitl_and_peers(2) as (sitl, peer):
        assert command(peer, sitl, 400, 1) == 0
        assert command(peer, sitl, 176, 1, 6, 0) == 2  # DENIED: no setpoints yet
        velocity_sp(peer, 1, (0.5, 0, 0))
        pump(sitl)
        run_for(sitl, 1.2)  # older than COM_OF_LOSS_T: still not streaming
        assert command(peer, sitl, 176, 1, 6, 0) == 2
        velocity_sp(peer, 1, (0.5, 0, 0))
        pump(sitl)
        assert command(peer, sitl, 176, 1, 6, 0) == 0
        run_for(sitl, 1.0)
        hb = peer.of_type("HEARTBEAT")[-1]
        assert hb.custom_mode == (6 << 16) and hb.autopilot == 12 and hb.base_mode & 128
        # arming in OFFBOARD needs streaming setpoints too
        assert command(peer, sitl, 400, 0) == 0
        run_for(sitl, 1.5)
        assert sitl.fleet.vehicles[0].mode == "OFFBOARD"
        assert command(peer, sitl, 400, 1) == 2
        velocity_sp(peer, 1, (0.5, 0, 0))
        pump(sitl)
        assert command(peer, sitl, 400, 1) == 0


def test_multirotor_tilt_follows_acceleration_through_lag():
    tau = 0.4
    with sitl_and_peers(2, airframe="multirotor", response_time=tau) as (sitl, peer):
        velocity_sp(peer, 1, (2.0, 1.0, 0.0), yaw_rate=0.0)
        pump(sitl)
        offboard(peer, sitl)
        w = sitl.world
        worst = 0.0
        for k in range(100):
            v_before = w.v_ned[0].copy()
            sitl.step()
            a = (w.v_ned[0] - v_before) / DT
            # first-order lag: a = (v_cmd - v) (1 - exp(-dt/tau)) / dt
            tilt = math.acos(np.clip(w.R_ned_body[0, 2, 2], -1, 1))  # angle of body z from NED down
            worst = max(worst, abs(tilt - math.atan(np.hypot(a[0], a[1]) / GRAVITY)))
            # nose down and right wing down when accelerating north-east
            if k == 0:
                roll, pitch, _ = so3.matrix_to_euler_zyx(w.R_ned_body[0])
                assert pitch < -0.05 and roll > 0.02
        assert worst < 1e-9
        assert np.hypot(*w.v_ned[0, :2]) < math.hypot(2.0, 1.0)  # still converging through the lag
        # multirotor refuses body rates (#82) and frame 12
        rates_sp(peer, (0.1, 0.1, 0.1))
        velocity_sp(peer, 12, (1.0, 0, 0))
        pump(sitl)
        assert sitl.fleet.vehicles[0].bad_setpoints == {"type_mask": 1, "frame": 1}


def test_multirotor_yaw_rate_is_earth_frame_psi_dot():
    with sitl_and_peers(2, airframe="multirotor", response_time=0.0) as (sitl, peer):
        velocity_sp(peer, 1, (0.0, 0.0, 0.0), yaw_rate=0.5)
        pump(sitl)
        offboard(peer, sitl)
        run_for(sitl, 1.0)
        _, _, yaw = so3.matrix_to_euler_zyx(sitl.world.R_ned_body[0])
        assert abs(yaw - 0.5) < 1e-9  # 0.5 is exact in float32


def test_rigid_body_yaw_rate_keeps_roll_and_pitch():
    roll, pitch, yaw = 0.2, 0.1, -0.4
    R0 = np.stack([so3.euler_zyx_to_matrix(roll, pitch, yaw), np.eye(3)])
    with sitl_and_peers(2, R0=R0) as (sitl, peer):
        velocity_sp(peer, 1, (0, 0, 0), yaw_rate=0.6)
        pump(sitl)
        offboard(peer, sitl)
        run_for(sitl, 0.5)
        r, p, y = so3.matrix_to_euler_zyx(sitl.world.R_ned_body[0])
        yr = float(np.float32(0.6))  # travels as float32
        np.testing.assert_allclose([r, p, y], [roll, pitch, yaw + yr * 0.5], atol=1e-9)


def test_ardupilot_guided_timeout_decays_to_a_stop():
    with sitl_and_peers(2, autopilot="ardupilot") as (sitl, peer):
        offboard(peer, sitl, "ardupilot")  # GUIDED
        velocity_sp(peer, 9, (2.0, 0.0, 0.0))  # BODY_OFFSET_NED: yaw-rotated velocity
        pump(sitl)
        x0 = sitl.world.p_ned[0, 0]
        run_for(sitl, 3.0)  # GUID_TIMEOUT default 3 s: still moving at 2 m/s
        assert abs(sitl.world.v_ned[0, 0] - 2.0) < 1e-12
        assert abs(sitl.world.p_ned[0, 0] - x0 - 6.0) < 2.0 * DT + 1e-9
        run_for(sitl, 0.4)
        v = sitl.world.v_ned[0, 0]
        assert 0.0 < v < 2.0 - 0.3 * 2.5  # decaying at 2.5 m/s^2
        run_for(sitl, 1.0)
        assert sitl.world.v_ned[0, 0] == 0.0
        assert sitl.fleet.vehicles[0].mode == "GUIDED"
        run_for(sitl, 1.0)
        hb = peer.of_type("HEARTBEAT")[-1]
        assert hb.autopilot == 3 and hb.custom_mode == 4
        # ArduCopter frames: 7 accepted, 12 rejected (ignored, counted)
        velocity_sp(peer, 7, (0.0, 1.0, 0.0))
        velocity_sp(peer, 12, (1.0, 0.0, 0.0))
        pump(sitl)
        assert sitl.fleet.vehicles[0].bad_setpoints == {"frame": 1}
        np.testing.assert_array_equal(sitl.world.cmd_v[0], [0.0, 1.0, 0.0])


def test_world_direct_api_matches_seed_integration(rng):
    """The World used in-process: p_{k+1} = p_k + R_k v dt, R_{k+1} = R_k exp(w dt)."""
    n = 5
    p0 = rng.normal(size=(n, 3))
    R0 = _random_R(rng, n)
    w = World(p0, R0, WorldConfig(dt=DT, max_speed=np.inf, max_rate=np.inf))
    v_body = rng.normal(size=(n, 3))
    w_body = rng.normal(size=(n, 3)) * 0.5
    w.armed[:] = True
    w.follow[:] = True
    w.cmd_v[:] = v_body
    w.cmd_v_body[:] = True
    w.cmd_w[:] = w_body
    w.cmd_w_mode[:] = 1
    calls = []
    w.tick_hooks.append(lambda t, p_ned, R_ned_body: calls.append((t, p_ned, R_ned_body)))
    p, R = p0.copy(), so3.orthonormalize(R0)
    for _ in range(50):
        w.step()
        p = p + np.einsum("nij,nj->ni", R, v_body) * DT
        R = R @ so3.exp(w_body * DT)
    P, RR = w.poses()
    np.testing.assert_allclose(P, p, atol=1e-12)
    np.testing.assert_allclose(RR, R, atol=1e-12)
    P[0] = 99.0  # poses() are copies
    assert w.p_ned[0, 0] != 99.0
    # the sensor hook: once per tick, after the step, with copies of the true poses
    assert [c[0] for c in calls] == [k * DT for k in range(1, 51)]
    np.testing.assert_array_equal(calls[-1][1], w.p_ned)
    np.testing.assert_array_equal(calls[-1][2], w.R_ned_body)
    assert calls[-1][1] is not w.p_ned and not np.shares_memory(calls[-2][1], calls[-1][1])


@pytest.mark.parametrize("airframe", ["multirotor", "rigid-body"])
def test_ardupilot_faces_direction_of_travel_unless_yaw_rate_sent(airframe):
    kw = dict(autopilot="ardupilot", airframe=airframe, response_time=0.0, max_rate=1.0)
    with sitl_and_peers(3, range(3), **kw) as (sitl, *peers):
        for i, p in enumerate(peers):
            offboard(p, sitl, "ardupilot", target=i + 1)
        peers[2].mav.param_set_send(3, 1, b"WP_YAW_BEHAVIOR", 0, 2)
        settle(peers[2], sitl)
        velocity_sp(peers[0], 1, (0.0, 2.0, 0.0), target=1)  # yaw ignored: turns east
        velocity_sp(peers[1], 1, (0.0, 2.0, 0.0), yaw_rate=0.0, target=2)  # 1479, yaw rate 0: keeps north
        velocity_sp(peers[2], 1, (0.0, 2.0, 0.0), target=3)  # WP_YAW_BEHAVIOR = 0: keeps north
        pump(sitl)
        # 1 rad/s until the error is 0.5 rad (t = 1.07 s), then err' = -2 err: 0.5 exp(-2 * 1.83) = 0.013 rad
        # left at 2.9 s (before GUID_TIMEOUT = 3 s stops the setpoint, and the turn with it)
        run_for(sitl, 2.9)
        yaw = np.array(so3.matrix_to_euler_zyx(sitl.world.R_ned_body)[2])
        assert 0.005 < math.pi / 2 - yaw[0] < 0.02
        assert abs(yaw[1]) < 1e-12 and abs(yaw[2]) < 1e-12
        # every vehicle still went east at 2 m/s (LOCAL_NED velocity, independent of heading)
        np.testing.assert_allclose(sitl.world.v_ned[:, 1], 2.0, atol=1e-12)


def test_rigid_body_step_is_bit_identical_to_the_plain_integration(rng):
    """World.step reuses exp(hat(w dt)) for rows whose rates did not change and skips the
    body-frame rotation when no row commands frame 12: the attitudes, positions and velocities
    must equal, bit for bit, the plain integration R_{k+1} = R_k so3.exp(w dt) with the limits
    (norm clipping as np.linalg.norm computes it), while some rows change their commands on
    some ticks (as setpoints arrive), some never do, one disarms, and frame 12 comes and goes."""
    n, max_speed, max_rate = 7, 1.0, 0.5
    p0, R0 = rng.normal(size=(n, 3)), _random_R(rng, n)
    w = World(p0, R0, WorldConfig(dt=DT, max_speed=max_speed, max_rate=max_rate))
    w.armed[:] = w.follow[:] = True
    w.cmd_w_mode[:] = 1
    w.cmd_v[:] = rng.normal(size=(n, 3))
    w.cmd_w[:] = rng.normal(size=(n, 3))
    p, R = p0.copy(), so3.orthonormalize(R0)

    def clip(x, lim):
        nrm = np.linalg.norm(x, axis=-1, keepdims=True)
        return x * np.minimum(1.0, lim / np.maximum(nrm, 1e-300))

    reused = 0
    for k in range(400):
        if k % 4 == 0:  # a few vehicles get a new setpoint
            rows = rng.random(n) < 0.4
            w.cmd_w[rows] = rng.normal(size=(rows.sum(), 3))
            w.cmd_v[rows] = rng.normal(size=(rows.sum(), 3))
        w.cmd_v_body[:] = (k // 50) % 2 == 1 and np.arange(n) < 2
        if k == 200:
            w.armed[3] = False
        v_cmd = np.where(w.cmd_v_body[:, None], np.einsum("nij,nj->ni", R, w.cmd_v), w.cmd_v)
        v = np.where(w.armed[:, None], clip(v_cmd, max_speed), 0.0)
        om = np.where(w.armed[:, None], clip(w.cmd_w, max_rate), 0.0)
        reused += not (om * DT != w._wdt_last).any(axis=1).all()
        w.step()
        p = p + v * DT
        R = R @ so3.exp(om * DT)
        if (k + 1) % 2000 == 0:
            R = so3.orthonormalize(R)
        np.testing.assert_array_equal(w.v_ned, v)
        np.testing.assert_array_equal(w.w_body, om)
        np.testing.assert_array_equal(w.p_ned, p)
        np.testing.assert_array_equal(w.R_ned_body, R)
    assert reused > 300  # the reuse path was exercised
