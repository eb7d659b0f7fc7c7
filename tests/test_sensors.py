"""Simulated sensors: geometry, field of view, range, noise and dropout statistics, latency, rate, seeds."""

from __future__ import annotations

import dataclasses
import math
import struct
import time

import numpy as np
import pytest

from controllers import so3
from controllers.laws import bearing_measurements
from controllers.scenario import SensorConfig, load_scenario, parse_scenario
from sitl.sensors import SensorModel, SensorPublisher, sensor_pairs
from swarm_bridge.bus import keys
from swarm_bridge.bus.schema import Camera, Clock, Event, Range, decode

RUN = "s"


def scenario(**sensors):
    sensors.setdefault("stagger", False)  # synchronized shutters unless a test asks otherwise
    sc = load_scenario("cube8")
    return sc.with_overrides(sensors=dataclasses.replace(sc.sensors, **sensors))


def poses(sc, seed: int = 3):
    p, R = sc.initial_state()
    rng = np.random.default_rng(seed)
    return p + rng.normal(0, 0.1, p.shape), R @ so3.exp(rng.normal(0, 0.2, (sc.n, 3)))


class Capture:
    """A sink recording (sim time of the tick, key, decoded message)."""

    def __init__(self) -> None:
        self.t_tick = 0.0
        self.items: list[tuple[float, str, object]] = []

    def __call__(self, key: str, payload: bytes) -> None:
        self.items.append((self.t_tick, key, decode(payload, 8)))

    def of(self, cls) -> list[tuple[float, str, object]]:
        return [it for it in self.items if isinstance(it[2], cls)]


def run(sc, p, R, duration: float, dt: float = 0.005, seed: int = 0, clock_hz: float = 200.0, camera_group: int = 1):
    cap = Capture()
    pub = SensorPublisher(sc, run_id=RUN, seed=seed, sink=cap, clock_hz=clock_hz, camera_group=camera_group)
    for k in range(int(round(duration / dt)) + 1):
        cap.t_tick = k * dt
        pub.on_tick(k * dt, p, R)
    return cap, pub


def test_sensor_pairs_union_of_edge_sets():
    be = np.array([[0, 1], [1, 0], [2, 0]])
    de = np.array([[0, 1], [0, 2]])
    assert sensor_pairs(be, de).tolist() == [[0, 1], [0, 2], [1, 0], [2, 0]]


def test_noise_free_bearings_and_ranges_equal_geometry():
    sc = scenario()
    p, R = poses(sc)
    cams, rngs = SensorModel(sc, seed=1).sample(0.0, p, R)
    b_true, r_true = bearing_measurements(p, R, sc.bearing_edges)
    want = {(int(i), int(j)): (b_true[k], r_true[k]) for k, (i, j) in enumerate(sc.bearing_edges)}
    got = 0
    for c, r in zip(cams, rngs):
        assert set(c.ids.tolist()) == {j for (i, j) in want if i == c.agent}
        for j, b in zip(c.ids, c.b_body):
            np.testing.assert_allclose(b, want[(c.agent, int(j))][0], rtol=0, atol=1e-12)
            got += 1
        for j, rr in zip(r.ids, r.r_m):
            assert abs(rr - want[(r.agent, int(j))][1]) <= 1e-12
        assert np.all(c.std_rad == 0.0) and np.all(r.std_m == 0.0)
        # the frame the bearings are in: the observer's attitude at the exposure
        np.testing.assert_allclose(so3.quat_wxyz_to_matrix(c.q_ned_body), R[c.agent], rtol=0, atol=1e-12)
    assert got == len(sc.bearing_edges)


def test_distance_edge_tails_are_observed():
    toml = """
    [formation]
    positions = [[0, 0, -10], [3, 0, -10], [0, 4, -10]]
    bearing_edges = [[0, 1]]
    distance_edges = [[2, 0], [1, 2]]
    """
    sc = parse_scenario(toml)
    cams, rngs = SensorModel(sc).sample(0.0, sc.p_target, sc.R_target)
    assert [c.ids.tolist() for c in cams] == [[1], [2], [0]]
    assert [r.ids.tolist() for r in rngs] == [[1], [2], [0]]
    assert rngs[2].r_m[0] == pytest.approx(4.0, abs=1e-12)


def test_field_of_view_and_max_range():
    # observer 0 at the origin looking along +x (identity attitude, NED); targets around it
    toml = """
    [formation]
    positions = [[0, 0, 0], [5, 0, 0], [5, 4.9, 0], [5, 5.1, 0], [-5, 0, 0], [0, 0, 20], [30, 0, 0]]
    bearing_edges = [[0, 1], [0, 2], [0, 3], [0, 4], [0, 5], [0, 6], [1, 0]]
    """
    sc0 = parse_scenario(toml)
    sc = sc0.with_overrides(sensors=SensorConfig(fov_deg=90.0, max_range_m=25.0))
    p, R = sc.p_target, sc.R_target
    cams, rngs = SensorModel(sc).sample(0.0, p, R)
    # half angle 45 deg: atan(4.9/5) < 45 deg < atan(5.1/5); agent 4 is behind, 5 below at 90 deg; 6 beyond range
    assert cams[0].ids.tolist() == [1, 2]
    # agent 1 looks along +x too: agent 0 is behind it
    assert cams[1].ids.tolist() == []
    # ranges: omnidirectional, only max range applies
    assert rngs[0].ids.tolist() == [1, 2, 3, 4, 5]
    assert rngs[1].ids.tolist() == [0]
    # rotate agent 1 by yaw pi: now it faces agent 0
    R2 = R.copy()
    R2[1] = so3.yaw_matrix(np.array(math.pi))
    cams, _ = SensorModel(sc).sample(0.0, p, R2)
    assert cams[1].ids.tolist() == [0]
    np.testing.assert_allclose(cams[1].b_body[0], [-1.0, 0.0, 0.0], atol=1e-12)  # b_10 points 0 -> 1, behind
    # omnidirectional camera sees everything in range
    sc360 = sc0.with_overrides(sensors=SensorConfig(fov_deg=360.0, max_range_m=25.0))
    cams, _ = SensorModel(sc360).sample(0.0, p, R)
    assert cams[0].ids.tolist() == [1, 2, 3, 4, 5]


def test_omnidirectional_camera_sees_a_neighbour_exactly_behind_it():
    """fov_deg = 360 sees every direction, including j exactly behind the camera, where
    -b_ij . e_x = -1 up to rounding (|b| can exceed 1 by an ulp): a cone test there dropped
    such pairs at random (cube8's converged formation has four of them)."""
    sc = parse_scenario("""
    [formation]
    positions = [[0, 0, 0], [1, 0, 0]]
    bearing_edges = [[0, 1]]
    [sensors]
    fov_deg = 360.0
    """)
    rng = np.random.default_rng(11)
    model = SensorModel(sc)
    missed = 0
    for _ in range(500):
        R = so3.exp(rng.normal(0, 2.0, (2, 3)))
        d = rng.uniform(0.5, 30.0)
        p = np.array([[0.0, 0.0, 0.0], R[0] @ np.array([-d, 0.0, 0.0])])  # agent 1 straight behind agent 0
        cams, _ = model.sample(0.0, p, R)
        missed += len(cams[0].ids) == 0
    assert missed == 0


def test_dropout_rate_statistics():
    q = 0.3
    sc = scenario(dropout=q)
    p, R = poses(sc)
    model = SensorModel(sc, seed=5)
    trials = 300
    kept_cam = kept_rng = 0
    for _ in range(trials):
        cams, rngs = model.sample(0.0, p, R)
        kept_cam += sum(len(c.ids) for c in cams)
        kept_rng += sum(len(r.ids) for r in rngs)
    N = trials * len(model.pairs)
    tol = 5 * math.sqrt(q * (1 - q) / N)  # 5 sigma of a binomial proportion
    assert abs(1 - kept_cam / N - q) < tol
    assert abs(1 - kept_rng / N - q) < tol
    assert model.counts["camera_dropped"] == N - kept_cam


def test_noise_std_statistics():
    sigma_deg, sigma_m = 2.0, 0.05
    sc = scenario(bearing_noise_deg=sigma_deg, range_noise_m=sigma_m)
    sigma = math.radians(sigma_deg)
    p, R = poses(sc)
    b_true, r_true = bearing_measurements(p, R, sc.bearing_edges)
    truth = {(int(i), int(j)): k for k, (i, j) in enumerate(sc.bearing_edges)}
    model = SensorModel(sc, seed=11)
    ang2, dr, mean_err = [], [], np.zeros(3)
    for _ in range(200):
        cams, rngs = model.sample(0.0, p, R)
        for c, r in zip(cams, rngs):
            k = np.array([truth[(c.agent, int(j))] for j in c.ids])
            np.testing.assert_allclose(np.linalg.norm(c.b_body, axis=1), 1.0, atol=1e-14)
            cosang = np.clip(np.einsum("ki,ki->k", c.b_body, b_true[k]), -1, 1)
            ang2.extend(np.arccos(cosang) ** 2)
            dr.extend(r.r_m - r_true[k])
            assert np.all(c.std_rad == sigma) and np.all(r.std_m == sigma_m)
    ang2, dr = np.array(ang2), np.array(dr)
    N = len(ang2)
    # angle^2 = sigma^2 chi^2_2: mean 2 sigma^2, std 2 sigma^2 -> std of the mean 2 sigma^2 / sqrt(N)
    assert abs(ang2.mean() - 2 * sigma**2) < 5 * 2 * sigma**2 / math.sqrt(N)
    # ranges: mean 0 (std sigma/sqrt N), variance sigma^2 (std sqrt(2/N) sigma^2)
    assert abs(dr.mean()) < 5 * sigma_m / math.sqrt(N)
    assert abs(dr.var() - sigma_m**2) < 5 * math.sqrt(2 / N) * sigma_m**2


def test_noise_is_isotropic_about_the_true_bearing():
    # the tangent-plane error has zero mean and equal variance in the two tangent directions
    toml = """
    [formation]
    positions = [[0, 0, 0], [-3, 0, 0]]
    bearing_edges = [[0, 1]]
    [sensors]
    bearing_noise_deg = 3.0
    """
    sc = parse_scenario(toml)
    model = SensorModel(sc, seed=2)
    b = np.array([model.sample(0.0, sc.p_target, sc.R_target)[0][0].b_body[0] for _ in range(4000)])
    sigma = math.radians(3.0)
    N = len(b)
    # true b_01 = +x; the tangent components are y, z
    for axis in (1, 2):
        assert abs(b[:, axis].mean()) < 5 * sigma / math.sqrt(N)
        assert abs(b[:, axis].std() - sigma) < 5 * sigma / math.sqrt(2 * N) + 0.01 * sigma  # + small-angle sin bias


def test_rate_and_grid():
    sc = scenario(rate_hz=30.0)
    p, R = poses(sc)
    cap, pub = run(sc, p, R, duration=1.0, dt=0.005)
    t_cam = sorted({m.t_sim for _, key, m in cap.of(Camera) if m.agent == 0})
    assert len(t_cam) == 30 + 1  # t = 0 and 30 more samples in (0, 1]
    # sample k is taken on the first physics tick at or after the grid point k / rate (no drift)
    grid = np.arange(31) / 30.0
    assert np.all(t_cam >= grid - 1e-9) and np.all(t_cam < grid + 0.005 - 1e-9)
    assert pub.missed_samples == 0
    assert {key for _, key, m in cap.of(Camera) if m.agent == 3} == {keys.camera(RUN, 3)}
    assert {key for _, key, m in cap.of(Range) if m.agent == 3} == {keys.range_(RUN, 3)}
    # one Camera and one Range per agent per sample, with increasing seq
    seqs = [m.seq for _, _, m in cap.of(Camera) if m.agent == 5]
    assert seqs == list(range(31))
    # clock_hz 200 with dt 5 ms: a clock on every tick, 201 in [0, 1]
    clocks = [m for _, _, m in cap.of(Clock)]
    assert len(clocks) == 201 and [c.seq for c in clocks] == list(range(201))
    cap2, _ = run(sc, p, R, duration=1.0, dt=0.005, clock_hz=50.0)
    assert len(cap2.of(Clock)) == 51
    assert cap.of(Event) and cap.of(Event)[0][2].source == -1


def test_latency_delivers_at_measurement_time_plus_latency():
    lat = 0.05
    sc = scenario(latency_s=lat, rate_hz=20.0)
    p, R = poses(sc)
    cap, _ = run(sc, p, R, duration=0.5, dt=0.005)
    cams = cap.of(Camera)
    assert cams
    for t_tick, _, m in cams:
        assert t_tick >= m.t_sim + lat - 1e-9
        assert t_tick < m.t_sim + lat + 0.005 + 1e-9  # the first physics tick at or after it
    assert max(m.t_sim for _, _, m in cams) <= 0.5 - lat + 1e-9
    # zero latency: delivered on the sampling tick itself
    cap0, _ = run(scenario(rate_hz=20.0), p, R, duration=0.2)
    assert all(t == m.t_sim for t, _, m in cap0.of(Camera))


def _strip_wall(msgs):
    out = []
    for _, key, m in msgs:
        if hasattr(m, "t_wall_pub"):
            m.t_wall_pub = 0.0
        if hasattr(m, "t_wall"):
            m.t_wall = 0.0
        out.append((key, m.encode()))
    return out


def test_deterministic_under_a_seed():
    sc = scenario(bearing_noise_deg=1.0, range_noise_m=0.02, dropout=0.2, latency_s=0.01)
    p, R = poses(sc)
    a, _ = run(sc, p, R, duration=0.3, seed=42)
    b, _ = run(sc, p, R, duration=0.3, seed=42)
    c, _ = run(sc, p, R, duration=0.3, seed=43)
    assert _strip_wall(a.items) == _strip_wall(b.items)
    assert _strip_wall(a.items) != _strip_wall(c.items)


def test_publisher_on_a_real_session_with_liveliness_and_formation():
    from swarm_bridge.bus.session import (
        BusSubscriber, LivelinessWatcher, free_tcp_endpoint, open_session, query_formation,
    )

    ep = free_tcp_endpoint()
    hub = open_session("router", listen=[ep])
    try:
        sc = scenario()
        p, R = poses(sc)
        with BusSubscriber(hub, keys.camera(RUN, 2), expect=Camera, n=8) as sub, \
                LivelinessWatcher(hub, keys.alive_sitl(RUN)) as alive:
            pub = SensorPublisher.open(sc, connect=[ep], run_id=RUN, seed=0)
            try:
                assert alive.wait(lambda s: keys.alive_sitl(RUN) in s, 5.0)
                f = query_formation(hub, RUN, timeout=5.0, n=8)
                assert np.array_equal(f.bearing_edges, sc.bearing_edges)
                t, deadline = 0.0, time.monotonic() + 10
                while sub.received < 5:
                    assert time.monotonic() < deadline
                    pub.on_tick(t, p, R)
                    t += 0.005
                    time.sleep(0.001)
                m, key = sub.get(1.0)
                assert key == keys.camera(RUN, 2) and m.agent == 2 and len(m.ids) == 4
                assert sub.rejected == 0
            finally:
                pub.close()
            assert alive.wait(lambda s: not s, 5.0)  # token gone with the session
    finally:
        hub.close()


def test_swarm_sitl_publishes_true_bearings_end_to_end():
    """`swarm-sitl --zenoh-connect` (a separate process) -> router here: the cameras report the
    geometry of the scenario's initial state (vehicles hold still without setpoints)."""
    import os
    import signal
    import subprocess
    import sys

    from sitl.testing import free_udp_base
    from swarm_bridge.bus.session import BusSubscriber, free_tcp_endpoint, open_session

    sc = load_scenario("cube8")
    p0, R0 = sc.initial_state()
    b_true, _ = bearing_measurements(p0, R0, sc.bearing_edges)
    index = {(int(i), int(j)): k for k, (i, j) in enumerate(sc.bearing_edges)}
    ep = free_tcp_endpoint()
    hub = open_session("router", listen=[ep])
    proc = None
    try:
        with BusSubscriber(hub, keys.all_agents("e2e", "camera"), expect=Camera, n=8) as sub:
            proc = subprocess.Popen(
                [sys.executable, "-m", "sitl.cli", "cube8", "--base-port", str(free_udp_base(8)), "--zenoh-connect", ep,
                 "--run-id", "e2e", "--duration", "0.5"],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
            assert proc.stdout.readline().startswith("swarm-sitl: ready n=8")
            assert proc.wait(30) == 0, proc.stderr.read()
            assert sub.wait_for(lambda: sub.received >= 8 * 10, 5.0)  # ~15 samples (30 Hz x 0.5 s) x 8 agents
            msgs = [m for m, _ in sub.drain()]
            assert sub.rejected == 0
            for m in msgs:
                for j, b in zip(m.ids, m.b_body):
                    np.testing.assert_allclose(b, b_true[index[(m.agent, int(j))]], rtol=0, atol=1e-12)
    finally:
        if proc is not None and proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
        hub.close()


def test_publish_errors_are_counted_not_raised():
    sc = scenario()
    p, R = poses(sc)

    def broken(key, payload):
        raise RuntimeError("bus down")

    pub = SensorPublisher(sc, run_id=RUN, sink=broken)
    for k in range(10):
        pub.on_tick(k * 0.005, p, R)  # must not raise into the physics loop
    assert pub.publish_errors > 0 and pub.published == 0 and "bus down" in pub.last_error
    assert pub.stats["publish_errors"] == pub.publish_errors


def test_wire_payloads_are_byte_identical_to_the_messages():
    """sample_wire (the publisher's bulk path) == Camera/Range.encode() of sample(), with the
    same draws: two models on one seed, noise + dropout + a narrow field of view so that agents
    get empty, partial and full lists; every t_wall_pub stamp lands in the right 8 bytes."""
    sc = scenario(bearing_noise_deg=2.0, range_noise_m=0.05, dropout=0.3, fov_deg=120.0)
    p, R = poses(sc)
    ref, bulk = SensorModel(sc, seed=9), SensorModel(sc, seed=9)
    sizes = set()
    for k in range(40):
        t_sim, t_wall = 0.05 * k, 1.7e9 + 0.123 * k
        cams, rngs = ref.sample(t_sim, p, R, seq=k)
        wc, wr = bulk.sample_wire(t_sim, p, R, seq=k)
        assert len(wc) == len(wr) == sc.n
        for msg, (pre, cols) in zip(cams + rngs, wc + wr):
            msg.t_wall_pub = t_wall
            assert pre + struct.pack("<d", t_wall) + cols == msg.encode()
            sizes.add(len(msg.ids))
    assert ref.counts == bulk.counts
    assert 0 in sizes and len(sizes) >= 3


def test_publisher_payloads_decode_to_the_model_sample():
    """What the publisher puts (bulk path) decodes to sample()'s messages of the same seed."""
    sc = scenario(bearing_noise_deg=1.0, range_noise_m=0.02, dropout=0.2)
    p, R = poses(sc)
    cap, pub = run(sc, p, R, duration=0.2, seed=4)
    ref = SensorModel(sc, seed=4)
    cams = [m for _, _, m in cap.of(Camera)]
    rngs = [m for _, _, m in cap.of(Range)]
    assert cams and len(cams) == len(rngs) == sc.n * pub.stats["samples"]
    for s in range(pub.stats["samples"]):
        rc, rr = ref.sample(cams[s * sc.n].t_sim, p, R, seq=s)
        for got, want in zip(cams[s * sc.n:(s + 1) * sc.n] + rngs[s * sc.n:(s + 1) * sc.n], rc + rr):
            assert (got.agent, got.seq, got.t_sim) == (want.agent, want.seq, want.t_sim) and got.t_wall_pub > 0
            np.testing.assert_array_equal(got.ids, want.ids)
            for f in ("b_body", "std_rad") if isinstance(got, Camera) else ("r_m", "std_m"):
                np.testing.assert_array_equal(getattr(got, f), getattr(want, f))


@pytest.mark.parametrize("batch_bursts", [True, False])
def test_one_sample_reaches_a_client_subscriber_whole_without_later_puts(batch_bursts):
    """A sample's 2n messages (non-express bursts flushed by their last, express, put) all arrive
    at a client behind the router although nothing is published after them; each key once, in
    agent order per kind, with the publisher's bytes."""
    from swarm_bridge.bus.session import free_tcp_endpoint, open_session

    ep = free_tcp_endpoint()
    hub = open_session("router", listen=[ep])
    client = open_session("client", connect=[ep])
    got = []
    sub = client.declare_subscriber(f"sb/{RUN}/agent/**", lambda s: got.append((str(s.key_expr), s.payload.to_bytes())))
    try:
        sc = scenario()
        p, R = poses(sc)
        sent = []
        pub = SensorPublisher.open(sc, connect=[ep], run_id=RUN, seed=0, clock_hz=1e-3, batch_bursts=batch_bursts)
        try:
            time.sleep(0.5)  # the subscription reaches the publisher's session
            put = pub._put
            pub._put = lambda key, payload, *flush: (sent.append((key, payload)), put(key, payload, *flush))
            pub.on_tick(0.0, p, R)  # start event, the clock, one sample delivered at once (latency 0)
            deadline = time.monotonic() + 2.0
            while len(got) < 2 * sc.n and time.monotonic() < deadline:
                time.sleep(0.005)
        finally:
            pub.close()
        meas = [(k, b) for k, b in sent if "/camera" in k or "/range" in k]
        assert len(meas) == 2 * sc.n and pub.publish_errors == 0
        assert got == meas
    finally:
        sub.undeclare()
        client.close()
        hub.close()


def test_staggered_cameras_spread_over_a_period_and_keep_the_rate():
    """[sensors] stagger: agent a samples on its own grid t0 + (k + a / n) / rate (first physics
    tick at or after each point), every agent at exactly the rate, seq 0, 1, 2 ... per agent;
    the measurements are the true geometry at each agent's own sampling time."""
    sc = scenario(rate_hz=25.0, stagger=True)
    n, period, dt = sc.n, 1.0 / 25.0, 0.005
    p, R = poses(sc)
    cap, pub = run(sc, p, R, duration=1.0, dt=dt)
    cams = [m for _, _, m in cap.of(Camera)]
    rngs = [m for _, _, m in cap.of(Range)]
    for a in range(n):
        t_a = np.array([m.t_sim for m in cams if m.agent == a])
        k = np.arange(len(t_a))
        grid = a / n * period + k * period
        assert len(t_a) == int(np.floor((1.0 - a / n * period) / period + 1e-9)) + 1
        assert np.all(t_a >= grid - 1e-9) and np.all(t_a < grid + dt - 1e-9)
        assert [m.seq for m in cams if m.agent == a] == list(range(len(t_a)))
        assert [m.seq for m in rngs if m.agent == a] == list(range(len(t_a)))
    # spread: the n agents sample at distinct ticks within the first period (n = 8 < period / dt)
    first = sorted(min(m.t_sim for m in cams if m.agent == a) for a in range(n))
    assert len(set(np.round(first, 9))) == n and first[-1] < period
    assert pub.missed_samples == 0 and pub.stats["sample_instants"] == len({m.t_sim for m in cams})
    # noise-free: each message equals the geometry of its own agent (static poses here)
    ref = SensorModel(sc, seed=0)
    b_all, r_all, _, _ = ref.measure(p, R)
    for m in cams[:3 * n]:
        lo, hi = ref.bounds[m.agent], ref.bounds[m.agent + 1]
        np.testing.assert_array_equal(m.ids, ref.j[lo:hi])
        np.testing.assert_allclose(m.b_body, b_all[lo:hi], atol=1e-12)


def test_camera_groups_share_a_shutter_and_spread_the_groups():
    """camera_group K: vehicles a // K share one phase, the ceil(n / K) groups spread over the
    period; each vehicle still samples at exactly the rate."""
    sc = scenario(rate_hz=25.0, stagger=True)
    n, period, dt, k = sc.n, 1.0 / 25.0, 0.005, 3
    p, R = poses(sc)
    cap, pub = run(sc, p, R, duration=1.0, dt=dt, camera_group=k)
    cams = [m for _, _, m in cap.of(Camera)]
    n_groups = -(-n // k)
    for a in range(n):
        t_a = np.array([m.t_sim for m in cams if m.agent == a])
        grid = (a // k) / n_groups * period + np.arange(len(t_a)) * period
        assert np.all(t_a >= grid - 1e-9) and np.all(t_a < grid + dt - 1e-9)
        assert abs(len(t_a) - 1.0 / period) <= 1
    first = {a: min(m.t_sim for m in cams if m.agent == a) for a in range(n)}
    for a in range(n):
        assert (first[a] == first[a - a % k]), "a group shares its shutter"
    assert len(set(first.values())) == n_groups
    assert pub.stats["sample_instants"] == len({m.t_sim for m in cams})


def test_stagger_is_on_by_default_and_read_from_the_scenario():
    from controllers.scenario import ScenarioError

    assert load_scenario("cube8").sensors.stagger is True
    base = """
[formation]
positions = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]
bearing_edges = [[0, 1], [1, 2], [2, 0]]
[sensors]
"""
    assert parse_scenario(base).sensors.stagger is True
    assert parse_scenario(base + "stagger = false\n").sensors.stagger is False
    with pytest.raises(ScenarioError, match="sensors.stagger: must be true or false"):
        parse_scenario(base + "stagger = 1\n")
