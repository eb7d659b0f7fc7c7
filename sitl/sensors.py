"""Simulated cameras and range sensors: what each vehicle would measure, published on the bus.

From the true poses (p_ned (n, 3), R_ned_body (n, 3, 3) body FRD -> NED) the SITL world hands to
`SensorPublisher.on_tick` after every physics step, for every observer i and every pair (i, j)
with (i, j) in E_B or (i, j) in E_D (the sensor rule of docs/bus.md):

    u_ij = p_i - p_j [NED],  r_ij = |u_ij|,  b_ij = R_i^T u_ij / r_ij   [unit, body FRD of i]

b_ij points from j to i (the laws' sign); the camera looks along body +x, so j is in view when
the direction to it, -b_ij, lies in the cone of full angle fov_deg about +x:
    -b_ij . e_x >= cos(fov / 2)           (fov_deg = 360: omnidirectional)
and r_ij <= max_range_m. Range sensors are omnidirectional (max range only).

Noise (sigma = radians(bearing_noise_deg)): b_ij is rotated on the sphere by the exponential map
of a tangent vector t = sigma P(b_ij) n, n ~ N(0, I3):
    b' = cos|t| b + sin|t| t / |t|        (angle(b', b) = |t|, E[angle^2] = 2 sigma^2)
then renormalized; ranges r' = max(r + range_noise_m n, 1e-6). Each measurement is dropped
independently with probability `dropout`. Camera and range messages are sampled every
1 / rate_hz sim seconds on a fixed grid in sim time, per agent a at t0 + (k + a / n) / rate_hz
with [sensors] stagger = true (free-running cameras spread over a period, the default) or at
t0 + k / rate_hz for all (stagger = false: synchronized shutters), on the first physics tick at or
after each grid point; stamped with the sampling time t_sim, and delivered when the sim clock reaches
t_sim + latency_s. Random draws come from one
`numpy.random.default_rng(seed)` in a fixed order, so a run repeats exactly.

The publisher also sends the sim `Clock` (at most `clock_hz` per sim second), declares the
liveliness token `alive/sitl`, serves the `formation` queryable and publishes SITL events.
"""

from __future__ import annotations

import collections
import math
import struct
import time
from typing import Callable, Sequence

import numpy as np

from controllers import so3
from swarm_bridge.bus import keys
from swarm_bridge.bus.schema import (
    MAGIC, SCHEMA_VERSION, SOURCE_SITL, Camera, Clock, Event, EventCode, Formation, Level, MsgType, Range,
)

__all__ = ["SensorModel", "SensorPublisher", "sensor_pairs"]

_MIN_RANGE_M = 1e-6  # keeps noisy ranges > 0 (the schema rejects r <= 0)

# The wire layout of Camera / Range (docs/bus.md, swarm_bridge/bus/schema.py), split where the
# publisher stamps t_wall_pub right before the put:
#   prefix = header (magic, version, type, body_len) + agent u16, k u16, seq u64, t_sim f64
#   t_wall_pub f64
#   columns: Camera b (k, 3) f64, std (k,) f64, ids (k,) u16; Range r (k,) f64, std (k,) f64, ids u16
_PREFIX = struct.Struct("<2sBBIHHQd")  # 28 bytes
_T_WALL = struct.Struct("<d")
_MEAS_BODY = 28  # the schema's _MEAS (agent, k, seq, t_sim, t_wall_pub)


def exposure_quats(R_ned_body: np.ndarray) -> np.ndarray:
    """Each camera's attitude at the exposure (the Camera extension), R (m, 3, 3) -> q (m, 4)
    w, x, y, z, w >= 0, exactly unit in f64 (the schema's 1e-6 holds)."""
    q = so3.matrix_to_quat_wxyz(R_ned_body)
    return q / np.sqrt(np.einsum("ki,ki->k", q, q))[:, None]


def sensor_pairs(bearing_edges: np.ndarray, distance_edges: np.ndarray) -> np.ndarray:
    """Observed pairs (i, j): the union of E_B and E_D, sorted by (i, j). -> (P, 2) int."""
    e = np.concatenate([np.asarray(bearing_edges).reshape(-1, 2), np.asarray(distance_edges).reshape(-1, 2)])
    return np.unique(e.astype(np.int64), axis=0) if len(e) else np.zeros((0, 2), dtype=np.int64)


class SensorModel:
    """Stateless-per-call camera/range model for all vehicles (only the RNG advances).

    `sample(t_sim, p_ned, R_ned_body)` -> (cameras, ranges): one Camera and one Range message
    per agent (entries possibly empty), seq set by the caller. Vectorized over all pairs.
    """

    def __init__(self, scenario, seed: int = 0) -> None:
        s = scenario.sensors
        self.n = scenario.n
        self.pairs = sensor_pairs(scenario.bearing_edges, scenario.distance_edges)
        self.i, self.j = self.pairs[:, 0], self.pairs[:, 1]
        self.sigma_rad = math.radians(s.bearing_noise_deg)
        self.sigma_m = float(s.range_noise_m)
        # 360: every direction, with no cone test at all (j exactly behind gives -b . e_x = -1 -
        # an ulp, which a >= -1 test rejected at random)
        self.cos_half_fov = -math.inf if s.fov_deg >= 360.0 else math.cos(math.radians(s.fov_deg) / 2.0)
        self.max_range_m = float(s.max_range_m)
        self.dropout = float(s.dropout)
        self.rng = np.random.default_rng(seed)
        # pairs are sorted by observer: agent a's pairs are the slice bounds[a]:bounds[a + 1]
        self.bounds = np.searchsorted(self.i, np.arange(self.n + 1))
        self.counts = {"samples": 0, "camera_out_of_view": 0, "out_of_range": 0, "camera_dropped": 0, "range_dropped": 0}
        self._std_b = _T_WALL.pack(float(self.sigma_rad))  # one f64 of every Camera std column
        self._std_r = _T_WALL.pack(float(self.sigma_m))

    def pairs_of(self, agents: np.ndarray) -> np.ndarray:
        """Indices of the pairs observed by `agents` (sorted ids), in pair order. -> (P',) int"""
        b = self.bounds
        return np.concatenate([np.arange(b[a], b[a + 1]) for a in agents]) if len(agents) else np.zeros(0, np.intp)

    def measure(self, p_ned: np.ndarray, R_ned_body: np.ndarray, idx: np.ndarray | None = None):
        """Noisy bearings and ranges for every pair (or the pairs `idx`) and the masks of what is
        delivered.

        -> (b_body (P, 3), r_m (P,), camera_ok (P,) bool, range_ok (P,) bool)
        """
        ii, jj = (self.i, self.j) if idx is None else (self.i[idx], self.j[idx])
        P = len(ii)
        u_ned = p_ned[ii] - p_ned[jj]  # u_ij = p_i - p_j
        r = np.sqrt(np.einsum("pk,pk->p", u_ned, u_ned))
        # guard coincident agents: their bearing is undefined; mark them out of view
        coincident = r < 1e-12
        r_safe = np.where(coincident, 1.0, r)
        b = np.einsum("pki,pk->pi", R_ned_body[ii], u_ned / r_safe[:, None])  # b_ij = R_i^T u_ij / r_ij
        # random draws: always the same amount in the same order (determinism under a seed)
        n_b = self.rng.standard_normal((P, 3))
        drop_b = self.rng.random(P)
        n_r = self.rng.standard_normal(P)
        drop_r = self.rng.random(P)
        if self.sigma_rad > 0.0:
            t = self.sigma_rad * (n_b - np.einsum("pk,pk->p", n_b, b)[:, None] * b)  # sigma P(b) n
            ang = np.sqrt(np.einsum("pk,pk->p", t, t))
            # sin|t| / |t| -> 1 as |t| -> 0 (np.sinc(x/pi) = sin x / x, finite at 0)
            b = np.cos(ang)[:, None] * b + np.sinc(ang / np.pi)[:, None] * t
            b /= np.sqrt(np.einsum("pk,pk->p", b, b))[:, None]
        r_meas = np.maximum(r + self.sigma_m * n_r, _MIN_RANGE_M) if self.sigma_m > 0.0 else r
        in_range = (r <= self.max_range_m) & ~coincident
        in_view = -b[:, 0] >= self.cos_half_fov  # direction to j is -b_ij
        cam_ok = in_range & in_view & (drop_b >= self.dropout)
        rng_ok = in_range & (drop_r >= self.dropout)
        c = self.counts
        c["samples"] += 1
        c["out_of_range"] += int(P - np.count_nonzero(in_range))
        c["camera_out_of_view"] += int(np.count_nonzero(in_range & ~in_view))
        c["camera_dropped"] += int(np.count_nonzero(in_range & in_view & (drop_b < self.dropout)))
        c["range_dropped"] += int(np.count_nonzero(in_range & (drop_r < self.dropout)))
        return b, r_meas, cam_ok, rng_ok

    def sample_wire(self, t_sim: float, p_ned: np.ndarray, R_ned_body: np.ndarray, seq=0,
                    agents: np.ndarray | None = None):
        """The same sample as `sample` (same draws, same counts) as wire payloads, built for all
        agents (or the sorted ids `agents`, seq then one per agent) at once: -> (cams, rngs), per
        agent a pair (prefix, columns) of bytes; the payload of agent a's Camera with
        t_wall_pub = T is prefix + pack("<d", T) + columns, byte for byte Camera(...).encode() of
        `sample` (tests/test_sensors.py checks it)."""
        if agents is None:
            agents, idx = range(self.n), None
            sub_bounds = self.bounds
        else:
            idx = self.pairs_of(agents)
            sub_bounds = np.concatenate(([0], np.cumsum(self.bounds[np.asarray(agents) + 1] - self.bounds[agents])))
        seqs = [seq] * len(agents) if np.isscalar(seq) else list(seq)
        R_ned_body = np.asarray(R_ned_body, dtype=float)
        b, r, cam_ok, rng_ok = self.measure(np.asarray(p_ned, dtype=float), R_ned_body, idx)
        jj = self.j if idx is None else self.j[idx]
        q = exposure_quats(R_ned_body if idx is None else R_ned_body[np.asarray(agents)]).tobytes()
        ext = [q[32 * m:32 * m + 32] for m in range(len(agents))]
        return (self._wire(MsgType.CAMERA, agents, seqs, t_sim, cam_ok, b, 3, self._std_b, jj, sub_bounds, ext),
                self._wire(MsgType.RANGE, agents, seqs, t_sim, rng_ok, r, 1, self._std_r, jj, sub_bounds))

    def _wire(self, msg_type: int, agents, seqs: list, t_sim: float, ok: np.ndarray, values: np.ndarray, width: int,
              std_bytes: bytes, jj: np.ndarray, bounds: np.ndarray, ext: list[bytes] | None = None) -> list[tuple[bytes, bytes]]:
        """Per agent of `agents` (prefix, columns) of the pairs in `ok` (P,): values (P, width)
        f64 rows, std (one f64 repeated), ids u16 (jj (P,) observed ids; agents[m]'s pairs are
        bounds[m]:bounds[m + 1]), then ext[m] (the Camera's exposure attitude). Pairs are sorted
        by observer, so each agent's kept pairs are one contiguous run of the kept arrays: slices
        of three byte strings per agent."""
        kept = np.flatnonzero(ok)
        vals = np.ascontiguousarray(values[kept], dtype=np.float64).tobytes()
        ids = jj[kept].astype("<u2").tobytes()
        # kept pairs before each agent's first pair: agent m's run is off[m]:off[m + 1]
        off = np.concatenate(([0], np.cumsum(ok, dtype=np.int64)))[bounds].tolist()
        vw = 8 * width
        per_pair = vw + 8 + 2
        pack = _PREFIX.pack
        out = []
        for m, a in enumerate(agents):
            lo, hi = off[m], off[m + 1]
            k = hi - lo
            tail = ext[m] if ext is not None else b""
            out.append((pack(MAGIC, SCHEMA_VERSION, msg_type, _MEAS_BODY + per_pair * k + len(tail), int(a), k, seqs[m], t_sim),
                        b"".join((vals[vw * lo:vw * hi], std_bytes * k, ids[2 * lo:2 * hi], tail))))
        return out

    def sample(self, t_sim: float, p_ned: np.ndarray, R_ned_body: np.ndarray, seq: int = 0):
        """Camera and Range messages (t_wall_pub = 0, set at publish) for every agent."""
        R_ned_body = np.asarray(R_ned_body, dtype=float)
        b, r, cam_ok, rng_ok = self.measure(np.asarray(p_ned, dtype=float), R_ned_body)
        q = exposure_quats(R_ned_body)
        std_b, std_r = self.sigma_rad, self.sigma_m
        cams, rngs = [], []
        bounds = self.bounds
        for a in range(self.n):  # one message per agent: building messages, not math
            lo, hi = bounds[a], bounds[a + 1]
            j = self.j[lo:hi]
            mc, mr = cam_ok[lo:hi], rng_ok[lo:hi]
            jc, jr = j[mc], j[mr]
            cams.append(Camera(a, seq, t_sim, 0.0, jc, b[lo:hi][mc], np.full(len(jc), std_b), q[a]))
            rngs.append(Range(a, seq, t_sim, 0.0, jr, r[lo:hi][mr], np.full(len(jr), std_r)))
        return cams, rngs


class SensorPublisher:
    """Publishes the simulated sensors, the sim clock and SITL liveliness on the bus.

    `on_tick(t_sim, p_ned, R_ned_body)` after every physics step; it costs a few comparisons
    when nothing is due. `batch_bursts` (default True): see the publishers in __init__. Messages go to zenoh publishers of `session`, or to `sink(key, payload)`
    when given (tests, offline use). Use `SensorPublisher.open(...)` to get one with its own
    session; `close()` (or `with`) undeclares everything and closes an owned session.
    """

    def __init__(self, scenario, session=None, run_id: str = "default", seed: int = 0, *,
                 speedup: float = 1.0, clock_hz: float = 100.0,
                 sink: Callable[[str, bytes], None] | None = None, own_session: bool = False,
                 batch_bursts: bool = True, cameras: bool = True, clock: bool = True) -> None:
        if session is None and sink is None:
            raise ValueError("SensorPublisher needs a zenoh session or a sink")
        self.scenario = scenario
        self.run_id = keys.check_run_id(run_id)
        self.model = SensorModel(scenario, seed)
        self.n = scenario.n
        self.period = 1.0 / float(scenario.sensors.rate_hz)
        self.latency = float(scenario.sensors.latency_s)
        self.clock_period = 1.0 / float(clock_hz)
        self.speedup = float(speedup)
        # cameras / clock False: the ground-station `swarm-bridge sensors` publishes them from the
        # vehicles' telemetry (liveliness, the formation queryable and events stay here)
        self.cameras = bool(cameras)
        self.clock = bool(clock)
        self._session = session
        self._own_session = own_session
        self._sink = sink
        # per agent a: samples on the grid t0 + phase_a + k * period; phase_a = a / n * period
        # with [sensors] stagger (free-running cameras, the default), else 0 (every shutter at once)
        stagger = bool(getattr(scenario.sensors, "stagger", True))
        self.phase = (np.arange(self.n) / self.n * self.period) if stagger else np.zeros(self.n)
        self._next_sample = None  # sim time of the next sample of any agent
        self._next_a = np.zeros(self.n)  # (n,) sim time of each agent's next sample
        self._k_a = np.zeros(self.n, dtype=np.int64)  # (n,) grid index of that sample
        self._seq_a = np.zeros(self.n, dtype=np.int64)  # (n,) samples taken (the messages' seq)
        self.samples = 0  # sample instants (one burst of cameras + ranges each)
        self._next_clock = -math.inf
        self._clock_seq = 0
        self._queue: collections.deque = collections.deque()  # (deliver_at, cams, rngs)
        self.published = 0
        self.publish_errors = 0
        self.last_error: str | None = None
        self.missed_samples = 0  # grid points skipped because a physics step spanned several
        self._closed = False
        self._cam_keys = [keys.camera(run_id, a) for a in range(self.n)]
        self._rng_keys = [keys.range_(run_id, a) for a in range(self.n)]
        self._clock_key = keys.clock(run_id)
        self._event_key = keys.source_event(run_id, "sitl")
        self._pubs: dict[str, object] = {}
        self._flush_pubs: dict[str, object] = {}
        self._token = self._queryable = None
        self._started = False
        if session is not None:
            import zenoh

            from swarm_bridge.bus.session import declare_publisher, declare_token, serve_formation

            try:
                # A sample goes out as two bursts (n cameras, then n ranges). With batch_bursts the
                # burst's puts are not express, so zenoh may pack them into few TCP writes, and the
                # burst's last put goes through an express publisher of the same key, which sends
                # the whole batch at once: no message waits for a later one (measured in
                # tests/bench/bench_sitl.py --zenoh: ~25-40 % less SITL CPU, sample -> subscriber
                # not later). batch_bursts=False: every put express (one write per message).
                for k in self._cam_keys + self._rng_keys:
                    self._pubs[k] = declare_publisher(session, k, express=not batch_bursts)
                self._pubs[self._event_key] = declare_publisher(session, self._event_key)
                if batch_bursts:  # staggered: any agent's message may end a burst
                    last = (self._cam_keys + self._rng_keys) if stagger else (self._cam_keys[-1], self._rng_keys[-1])
                    for k in last:
                        self._flush_pubs[k] = declare_publisher(session, k, express=True)
                self._pubs[self._clock_key] = session.declare_publisher(
                    self._clock_key, congestion_control=zenoh.CongestionControl.DROP, express=True)
                self._queryable = serve_formation(session, run_id, Formation.from_scenario(scenario))
                self._token = declare_token(session, keys.alive_sitl(run_id))
            except BaseException:
                self.close()
                raise

    @classmethod
    def open(cls, scenario, connect: Sequence[str] = (), config_file=None, run_id: str = "default",
             seed: int = 0, *, mode: str | None = None, listen: Sequence[str] = (), speedup: float = 1.0,
             clock_hz: float = 100.0, fast_lease: bool = False, batch_bursts: bool = True,
             cameras: bool = True, clock: bool = True) -> "SensorPublisher":
        """Open an own zenoh session (client mode when `connect` is given and no mode/file says
        otherwise) and return a publisher that closes it on `close()`. BusError on failure."""
        from swarm_bridge.bus.session import open_session

        if mode is None and config_file is None:
            mode = "client" if connect and not listen else "peer"
        session = open_session(mode, listen=listen, connect=connect, config_file=config_file, fast_lease=fast_lease)
        try:
            return cls(scenario, session, run_id, seed, speedup=speedup, clock_hz=clock_hz, own_session=True,
                       batch_bursts=batch_bursts, cameras=cameras, clock=clock)
        except BaseException:
            session.close()
            raise

    # ---------------------------------------------------------------- hot path

    def on_tick(self, t_sim: float, p_ned: np.ndarray, R_ned_body: np.ndarray) -> None:
        """Call after every physics step with the true poses at sim time t_sim."""
        if t_sim >= self._next_clock and self.clock:
            self._publish_clock(t_sim)
        if not self.cameras:
            return
        nxt = self._next_sample
        if nxt is None:  # first tick: the grids start here
            self._start(t_sim)
            nxt = self._next_sample
        if t_sim >= nxt - 1e-9:  # grid points are sums of floats: the tick at a point counts
            self._sample(t_sim, p_ned, R_ned_body)
        q = self._queue
        if q and t_sim >= q[0][0]:
            self._deliver(t_sim)

    def _publish_clock(self, t_sim: float) -> None:
        self._put(self._clock_key, Clock(t_sim, self.speedup, self._clock_seq, time.time()).encode())
        self._clock_seq += 1
        # next clock on the grid of clock_period after t_sim (no burst after a long step)
        self._next_clock = (math.floor(t_sim / self.clock_period + 1e-9) + 1) * self.clock_period

    def _sample(self, t_sim: float, p_ned, R_ned_body) -> None:
        """Sample every agent whose grid point is due (all of them when not staggered)."""
        due = np.flatnonzero(t_sim >= self._next_a - 1e-9)
        every = len(due) == self.n
        cams, rngs = self.model.sample_wire(t_sim, p_ned, R_ned_body, self._seq_a[due].tolist(),
                                            agents=None if every else due)
        # advance the due grids past t_sim; grid points skipped within one step are counted
        k_next = np.floor((t_sim - self._t0 - self.phase[due]) / self.period + 1e-9).astype(np.int64) + 1
        self.missed_samples += int(np.maximum(0, k_next - self._k_a[due] - 1).sum())
        self._k_a[due] = k_next
        self._next_a[due] = self._t0 + self.phase[due] + k_next * self.period
        self._seq_a[due] += 1
        self._next_sample = float(self._next_a.min())
        self.samples += 1
        self._queue.append((t_sim + self.latency, range(self.n) if every else due.tolist(), cams, rngs))

    def _deliver(self, t_sim: float) -> None:
        q = self._queue
        while q and t_sim >= q[0][0]:
            _, agents, cams, rngs = q.popleft()
            # every message stamped right before its own put (honest latency for the last
            # agents too); all cameras first, the ranges (not latency-critical) after them; the
            # last put of each burst is express (flushes what zenoh batched of it)
            put, clock, stamp, join = self._put, time.time, _T_WALL.pack, b"".join
            last = len(agents) - 1
            for keys_, msgs in ((self._cam_keys, cams), (self._rng_keys, rngs)):
                for m, (a, (pre, cols)) in enumerate(zip(agents, msgs)):
                    put(keys_[a], join((pre, stamp(clock()), cols)), m == last)

    def _start(self, t_sim: float) -> None:
        self._t0 = t_sim
        self._next_a = t_sim + self.phase
        self._next_sample = float(self._next_a.min())
        stag = "staggered over a period" if self.phase.any() else "synchronized"
        self.event(t_sim, EventCode.STARTED, f"sensors: n={self.n} rate={1 / self.period:g} Hz latency={self.latency:g} s "
                   f"cameras {stag}")

    def _put(self, key: str, payload: bytes, flush: bool = False) -> None:
        try:
            if self._sink is not None:
                self._sink(key, payload)
            else:
                pub = self._flush_pubs.get(key) if flush else None
                (pub or self._pubs[key]).put(payload)
            self.published += 1
        except Exception as e:  # the bus must never stop the physics loop: count and go on
            self.publish_errors += 1
            self.last_error = f"{key}: {type(e).__name__}: {e}"

    # ---------------------------------------------------------------- misc

    def event(self, t_sim: float, code: int, text: str, level: int = Level.INFO) -> None:
        """Publish a SITL event (source SOURCE_SITL) on sb/<run>/event/sitl."""
        self._put(self._event_key, Event(SOURCE_SITL, t_sim, level, code, text, time.time()).encode())

    def set_speedup(self, speedup: float) -> None:
        self.speedup = float(speedup)

    @property
    def stats(self) -> dict:
        return {**self.model.counts, "sample_instants": self.samples, "published": self.published, "publish_errors": self.publish_errors,
                "missed_samples": self.missed_samples,
                "queued": len(self._queue)}

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for obj in [self._token, self._queryable, *self._pubs.values(), *self._flush_pubs.values()]:
            if obj is not None:
                try:
                    obj.undeclare()
                except Exception:
                    pass
        self._pubs.clear()
        if self._own_session and self._session is not None:
            try:
                self._session.close()
            except Exception:
                pass

    def __enter__(self) -> "SensorPublisher":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
