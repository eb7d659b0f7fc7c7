"""The ground sensors' float paths against the numpy ones they replace, on seeded inputs:
PoseTracks.at (controllers.tracks bracket_one/slerp_one/extrapolate_q_one) against the (n, L)
numpy sampling (tracks.bracket/lerp/slerp/extrapolate_q), controllers/so3_rows.py against
controllers/so3.py, the per-message telemetry conversion against geodesy/so3 in numpy, and the
exposures GroundSensors publishes against SensorModel.sample_wire on the numpy poses."""

from __future__ import annotations

import dataclasses
import types

import numpy as np
import pytest

from controllers import geodesy, so3, so3_rows, tracks
from controllers.geodesy import Geodetic
from controllers.scenario import load_scenario
from swarm_bridge.bus.schema import Camera, Range, decode
from swarm_bridge.bus.sensor_model import SensorModel
from swarm_bridge.sensors import GroundSensors, PoseTracks, SensorsOptions

TOL = 1e-12


def _at_numpy(tr: PoseTracks, t_q, max_gap, max_extrapolation):
    """PoseTracks.at as numpy on the (n, L) arrays: the vectorized reference."""
    ts_p, P, V, ts_q, Q, W = tr.arrays()
    n, L = ts_p.shape
    rows = np.arange(n)
    kp, sp, st_p = tracks.bracket(ts_p, t_q, max_gap, max_extrapolation)
    kq, sq, st_q = tracks.bracket(ts_q, t_q, max_gap, max_extrapolation)
    k1p, k1q = np.minimum(kp + 1, L - 1), np.minimum(kq + 1, L - 1)
    ip, iq = st_p == tracks.INTERPOLATED, st_q == tracks.INTERPOLATED
    p0, v0 = P[rows, kp], V[rows, kp]
    p = np.where(ip[:, None], tracks.lerp(p0, P[rows, k1p], np.where(ip, sp, 0.0)), p0 + v0 * np.where(ip, 0.0, sp)[:, None])
    v = np.where(ip[:, None], tracks.lerp(v0, V[rows, k1p], np.where(ip, sp, 0.0)), v0)
    q0 = Q[rows, kq]
    q = np.where(iq[:, None], tracks.slerp(q0, Q[rows, k1q], np.where(iq, sq, 0.0)),
                 tracks.extrapolate_q(q0, W[rows, kq], np.where(iq, 0.0, sq)))
    q = q * np.where(q[:, :1] < 0, -1.0, 1.0)
    return p, so3.quat_wxyz_to_matrix(q), q, v, np.maximum(st_p, st_q)


def _unit_quats(rng, m):
    q = rng.normal(size=(m, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q * np.where(q[:, :1] < 0, -1.0, 1.0)


def _random_tracks(rng, n, max_gap):
    """Seeded histories: 0..40 samples (past L = 32: the oldest fall off), steps of ~20 ms with
    some gaps wider than max_gap, position and attitude at separate times, out-of-order pushes."""
    tr = PoseTracks(n)
    for i in range(n):
        for push, dim in ((tr.push_position, 3), (tr.push_attitude, 4)):
            m = int(rng.integers(0, 41)) if i else 0  # vehicle 0: an empty track
            t = rng.uniform(0, 0.05)
            for _ in range(m):
                t += rng.choice([0.02, rng.uniform(0.001, 0.03), 1.5 * max_gap + rng.uniform(0, 0.1)], p=[0.6, 0.3, 0.1])
                a = rng.normal(size=dim) if dim == 3 else _unit_quats(rng, 1)[0]
                push(i, t, a, rng.normal(size=3))
                if rng.random() < 0.05:
                    push(i, t - rng.uniform(0, 0.05), a, rng.normal(size=3))  # not newer: dropped
    return tr


def _check_equal(tr, t_q, max_gap, max_ext):
    p, R, q, v, st = tr.at(t_q, max_gap, max_ext)
    p0, R0, q0, v0, st0 = _at_numpy(tr, t_q, max_gap, max_ext)
    np.testing.assert_array_equal(st, st0)
    ok = st0 != tracks.UNAVAILABLE
    for a, b in ((p, p0), (R, R0), (q, q0), (v, v0)):
        np.testing.assert_allclose(a[ok], b[ok], rtol=0, atol=TOL)
    return st0


def test_pose_tracks_at_equals_the_numpy_sampling_on_seeded_histories():
    rng = np.random.default_rng(14)
    max_gap, max_ext = 0.08, 0.05
    seen = set()
    for _ in range(40):
        tr = _random_tracks(rng, 6, max_gap)
        times = [t for ts in tr.ts_p + tr.ts_q for t in ts]
        lo, hi = (min(times), max(times)) if times else (0.0, 1.0)
        queries = list(rng.uniform(lo - 0.05, hi + 0.1, 25)) + list(rng.choice(times, 5) if times else [])
        for t_q in queries:  # scalar times, and exactly at samples
            seen.update(_check_equal(tr, float(t_q), max_gap, max_ext).tolist())
        _check_equal(tr, rng.uniform(lo, hi + 0.06, tr.n), max_gap, max_ext)  # one time per vehicle
    assert seen == {tracks.INTERPOLATED, tracks.EXTRAPOLATED, tracks.UNAVAILABLE}


def test_pose_tracks_edge_cases_empty_out_of_order_and_gap():
    tr = PoseTracks(3, L=4)
    q = so3.matrix_to_quat_wxyz(so3.yaw_matrix(np.array(0.3)))
    w = np.array([0.1, -0.2, 0.7])
    for k in range(6):  # vehicle 1: past L samples, one gap of 0.2 s between the last two
        t = 0.02 * k if k < 5 else 0.3
        tr.push_position(1, t, [t, 2 * t, -t], [1.0, 2.0, -1.0])
        tr.push_attitude(1, t, q, w)
    tr.push_position(1, 0.25, [0, 0, 0], [0, 0, 0])  # older than the newest: dropped, counted
    tr.push_attitude(1, 0.3, q, w)  # as old as the newest: dropped too
    assert tr.out_of_order.tolist() == [0, 2, 0] and len(tr.ts_p[1]) == 4
    tr.push_position(2, 0.0, [1, 1, 1], [0, 0, 0])  # vehicle 2: a position but no attitude
    for t_q, st1 in ((0.05, tracks.INTERPOLATED), (0.08, tracks.INTERPOLATED), (0.1, tracks.EXTRAPOLATED),
                     (0.2, tracks.UNAVAILABLE), (0.3, tracks.INTERPOLATED), (0.33, tracks.EXTRAPOLATED),
                     (0.36, tracks.UNAVAILABLE), (0.01, tracks.UNAVAILABLE)):  # 0.01: fell off (L = 4)
        st = _check_equal(tr, t_q, 0.08, 0.05)
        assert st.tolist() == [tracks.UNAVAILABLE, st1, tracks.UNAVAILABLE], t_q
    p, R, qq, v, st = tr.at(0.2, 0.08, 0.05)
    assert np.all(p == 0) and np.all(R == np.eye(3)) and np.all(qq == [1, 0, 0, 0])  # unavailable: the stated fill
    assert np.isneginf(tr.newest()[[0, 2]]).all() and tr.newest()[1] == 0.3
    p1, q1, v1, t1 = tr.last(1)
    assert t1 == 0.3 and p1 == (0.3, 0.6, -0.3)


def test_so3_rows_equal_so3():
    rng = np.random.default_rng(3)
    q = _unit_quats(rng, 200)
    R = so3.quat_wxyz_to_matrix(q)
    for k in range(200):
        np.testing.assert_allclose(so3_rows.quat_to_rows(q[k] * 1.5), R[k], rtol=0, atol=TOL)
        np.testing.assert_allclose(so3_rows.rows_to_quat(R[k].tolist()), so3.matrix_to_quat_wxyz(R[k]), rtol=0, atol=TOL)
        np.testing.assert_allclose(so3_rows.matmul_rows(R[k].tolist(), R[k - 1].tolist()), R[k] @ R[k - 1], rtol=0, atol=TOL)
        u = rng.normal(size=3)
        np.testing.assert_allclose(so3_rows.rotate(R[k].tolist(), u.tolist()), R[k] @ u, rtol=0, atol=TOL)
        np.testing.assert_allclose(so3_rows.rotate_t(R[k].tolist(), u.tolist()), R[k].T @ u, rtol=0, atol=TOL)
        w = rng.normal(size=3) * [1e-6, 1e-5, 1e-4, 0.1, 1.0, 3.0][k % 6]  # both sides of the series switch
        np.testing.assert_allclose(so3_rows.exp_rows(w), so3.exp(w), rtol=0, atol=TOL)
    # the 180-degree rotations: each diagonal branch of Shepperd's method
    for axis in np.eye(3):
        Rpi = so3.exp(np.pi * axis)
        np.testing.assert_allclose(so3_rows.rows_to_quat(Rpi.tolist()), so3.matrix_to_quat_wxyz(Rpi), rtol=0, atol=TOL)
    assert so3_rows.quat_normalized((1.0, 0, 0, 0.05)) is None and so3_rows.quat_normalized((np.nan, 0, 0, 0)) is None


def _gpi(boot_ms, lat, lon, alt, v):
    return types.SimpleNamespace(get_type=lambda: "GLOBAL_POSITION_INT", time_boot_ms=boot_ms, lat=lat, lon=lon,
                                 alt=alt, vx=v[0], vy=v[1], vz=v[2])


def _attq(boot_ms, q, w):
    return types.SimpleNamespace(get_type=lambda: "ATTITUDE_QUATERNION", time_boot_ms=boot_ms, q1=q[0], q2=q[1], q3=q[2],
                                 q4=q[3], rollspeed=w[0], pitchspeed=w[1], yawspeed=w[2])


@pytest.fixture(params=["exact", "noisy"])
def sensors(request):
    sc = load_scenario("pyramid5")
    if request.param == "noisy":  # every branch of the model: noise, field of view, max range, dropout
        sc = dataclasses.replace(sc, sensors=dataclasses.replace(sc.sensors, bearing_noise_deg=0.5, range_noise_m=0.02,
                                                                 fov_deg=150.0, max_range_m=3.0, dropout=0.1))
    sink = []
    origin = Geodetic(47.397742, 8.545594, 488.0)
    opts = SensorsOptions(scenario=sc, vehicles={i: f"udpout:127.0.0.1:{9 + i}" for i in range(sc.n)}, origin=origin,
                          sink=lambda k, p: sink.append((k, p)), seed=5)
    return GroundSensors(opts), sc, origin


def _feed(gs, sc, origin, rng, seconds):
    """Seeded telemetry as an autopilot sends it (float32 quaternions, int lat/lon/alt, cm/s),
    some of it late, one vehicle silent after a while; -> the messages, in feed order."""
    msgs = []
    p0, _ = sc.initial_state(0)
    for k in range(int(seconds * 50)):
        for i in range(sc.n):
            if i == 3 and k > 60:
                continue  # vehicle 3 goes silent: stale, then nobody's entry
            boot = 1000 + 20 * k + 3 * i
            lat, lon, alt = geodesy.ned_to_geodetic(np.asarray(p0[i]) + 0.01 * k * np.array([1.0, -0.5, 0.2]), origin)
            yaw = 0.3 * i + 0.01 * k
            q = np.float32(so3.matrix_to_quat_wxyz(so3.euler_zyx_to_matrix(0.05, -0.02, yaw)))
            t_recv = 0.02 * k + 0.001 * i + rng.exponential(0.002)
            msgs.append((i, _gpi(boot, int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)),
                                 int(round(float(alt) * 1e3)), (100, -50, 20)), t_recv))
            msgs.append((i, _attq(boot, q, np.float32([0.01, 0.0, 0.5])), t_recv))
    return msgs


def test_telemetry_conversion_equals_geodesy_and_so3_in_numpy(sensors):
    gs, sc, origin = sensors
    rng = np.random.default_rng(9)
    for i, m, t_recv in _feed(gs, sc, origin, rng, 0.5):
        gs._on_message(i, m, t_recv)
        tr = gs.tracks
        if m.get_type() == "GLOBAL_POSITION_INT":
            lat, lon, alt = m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3
            R_ol = geodesy.ned_rotation(lat, lon, origin)
            np.testing.assert_allclose(tr.pv[i][-1][0], geodesy.geodetic_to_ned(lat, lon, alt, origin), rtol=0, atol=TOL)
            np.testing.assert_allclose(tr.pv[i][-1][1], R_ol @ np.array([m.vx, m.vy, m.vz], dtype=float) * 0.01,
                                       rtol=0, atol=TOL)
        else:
            q = np.array([m.q1, m.q2, m.q3, m.q4], dtype=float)
            R = R_ol @ so3.quat_wxyz_to_matrix(q / np.linalg.norm(q))
            np.testing.assert_allclose(tr.qw[i][-1][0], so3.matrix_to_quat_wxyz(R), rtol=0, atol=TOL)
            assert tr.qw[i][-1][1] == (m.rollspeed, m.pitchspeed, m.yawspeed)


def test_exposures_equal_sample_wire_on_the_numpy_poses(sensors):
    """GroundSensors' exposures (its poses only where the model reads them) against the model on
    every vehicle's numpy pose, with an RNG of the same seed: same agents, seqs, entries; bearings,
    ranges and exposure attitudes to 1e-12."""
    gs, sc, origin = sensors
    rng = np.random.default_rng(4)
    feed = _feed(gs, sc, origin, rng, 3.0)
    ref_model = SensorModel(sc, gs.opts.seed)
    captured = []
    real_expose = gs._expose

    def expose(due, t_s, now):
        status_before = gs.tracks.status_at(t_s, gs.max_gap, gs.opts.max_extrapolation_s)
        p, R, _q, _v, st = _at_numpy(gs.tracks, t_s, gs.max_gap, gs.opts.max_extrapolation_s)
        assert st.tolist() == status_before
        n_q = len(gs._queue)
        real_expose(due, t_s, now)
        if len(gs._queue) > n_q:
            _, obs, cams, rngs = gs._queue[-1]
            fresh = (st != tracks.UNAVAILABLE) & (now - np.array(gs._t_rx) <= gs.opts.stale_after_s)
            ref = ref_model.sample_wire(t_s, p, R, gs.grid.seq[obs].tolist(), agents=np.array(obs), valid=fresh)
            captured.append((cams, rngs, ref))

    gs._expose = expose
    gs.origin = origin
    k = 0
    for t in np.arange(0.0, 3.0, 0.002):
        while k < len(feed) and feed[k][2] <= t:
            i, m, t_recv = feed[k]
            gs._on_message(i, m, t_recv)
            gs._t_rx[i] = t_recv
            k += 1
        gs._measure(float(t))
    assert len(captured) > 200 and sum(gs.counts["stale"]) > 0 and sum(gs.counts["extrapolated"]) > 0
    stamp = b"\0" * 8
    for cams, rngs, (ref_cams, ref_rngs) in captured:
        for (pre, cols), (rpre, rcols) in zip(cams + rngs, ref_cams + ref_rngs):
            m, r = decode(pre + stamp + cols, sc.n), decode(rpre + stamp + rcols, sc.n)
            assert type(m) is type(r) and (m.agent, m.seq, m.t_sim) == (r.agent, r.seq, r.t_sim)
            np.testing.assert_array_equal(m.ids, r.ids)
            if isinstance(m, Camera):
                np.testing.assert_allclose(m.b_body, r.b_body, rtol=0, atol=TOL)
                np.testing.assert_allclose(m.q_ned_body, r.q_ned_body, rtol=0, atol=TOL)
            else:
                assert isinstance(m, Range)
                np.testing.assert_allclose(m.r_m, r.r_m, rtol=0, atol=TOL)
    assert gs.model.counts == ref_model.counts
    if gs.model.spec.dropout > 0:
        c = ref_model.counts
        assert min(c["camera_out_of_view"], c["out_of_range"], c["camera_dropped"], c["range_dropped"]) > 0, c
