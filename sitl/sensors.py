"""Simulated cameras and range sensors: what each vehicle would measure, published on the bus.

From the true poses (p_ned (n, 3), R_ned_body (n, 3, 3) body FRD -> NED) the SITL world hands to
`SensorPublisher.on_tick` after every physics step, each observer's Camera and Range: the
measurement model of controllers/measurement.py (b_ij = R_i^T (p_i - p_j) / r_ij in the body
frame of i, field of view, max range, noise on the sphere, dropout; the exposure attitude) over
the pairs of docs/bus.md's sensor rule, through `swarm_bridge.bus.sensor_model.SensorModel` (the
same model and wire layout as the ground station's `swarm-bridge sensors`). Camera and range messages are sampled every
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
import time
from typing import Callable, Sequence

import numpy as np

from controllers.measurement import exposure_quats, sensor_pairs
from swarm_bridge.bus import keys
from swarm_bridge.bus.schema import SOURCE_SITL, Clock, Event, EventCode, Formation, Level
from swarm_bridge.bus.sensor_model import T_WALL, CameraGrid, SensorModel

__all__ = ["SensorModel", "SensorPublisher", "sensor_pairs", "exposure_quats"]

_T_WALL = T_WALL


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
                 batch_bursts: bool = True, cameras: bool = True, clock: bool = True,
                 camera_group: int = 1) -> None:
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
        # per agent a: samples on the grid t0 + phase_a + k * period; phase_a = a // camera_group
        # spread over the period with [sensors] stagger (free-running cameras, the default), else 0
        # (every shutter at once)
        self.grid = CameraGrid(self.n, scenario.sensors.rate_hz, bool(getattr(scenario.sensors, "stagger", True)),
                               camera_group)
        self.samples = 0  # sample instants (one burst of cameras + ranges each)
        self._next_clock = -math.inf
        self._clock_seq = 0
        self._queue: collections.deque = collections.deque()  # (deliver_at, cams, rngs)
        self.published = 0
        self.publish_errors = 0
        self.last_error: str | None = None
        self._closed = False
        self._cam_keys = [keys.camera(run_id, a) for a in range(self.n)]
        self._rng_keys = [keys.range_(run_id, a) for a in range(self.n)]
        self._clock_key = keys.clock(run_id)
        self._event_key = keys.source_event(run_id, "sitl")
        self._pubs: dict[str, object] = {}
        self._flush_pubs: dict[str, object] = {}
        self._token = self._queryable = None
        self._reliable = None
        self._started = False
        if session is not None:
            import zenoh

            from swarm_bridge.bus.offloop import ReliableSender, stream_publisher
            from swarm_bridge.bus.session import declare_publisher, declare_token, serve_formation

            try:
                # A sample goes out as two bursts (n cameras, then n ranges). With batch_bursts the
                # burst's puts are not express, so zenoh may pack them into few TCP writes, and the
                # burst's last put goes through an express publisher of the same key, which sends
                # the whole batch at once: no message waits for a later one, and the SITL spends
                # less CPU per sample (tests/bench/bench_sitl.py --zenoh compares the two).
                # batch_bursts=False: every put express (one write per message).
                # Measurements are streaming data (DROP: a link that cannot take them never holds
                # the vehicle loop); events are reliable, put from a thread of their own.
                for k in self._cam_keys + self._rng_keys:
                    self._pubs[k] = stream_publisher(session, k, express=not batch_bursts)
                self._pubs[self._event_key] = declare_publisher(session, self._event_key)
                self._reliable = ReliableSender("sitl-events")
                if batch_bursts:  # staggered: any agent's message may end a burst
                    last = (self._cam_keys + self._rng_keys) if self.grid.phase.any() else (self._cam_keys[-1], self._rng_keys[-1])
                    for k in last:
                        self._flush_pubs[k] = stream_publisher(session, k, express=True)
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
             cameras: bool = True, clock: bool = True, camera_group: int = 1) -> "SensorPublisher":
        """Open an own zenoh session (client mode when `connect` is given and no mode/file says
        otherwise) and return a publisher that closes it on `close()`. BusError on failure."""
        from swarm_bridge.bus.session import open_session

        if mode is None and config_file is None:
            mode = "client" if connect and not listen else "peer"
        session = open_session(mode, listen=listen, connect=connect, config_file=config_file, fast_lease=fast_lease)
        try:
            return cls(scenario, session, run_id, seed, speedup=speedup, clock_hz=clock_hz, own_session=True,
                       batch_bursts=batch_bursts, cameras=cameras, clock=clock, camera_group=camera_group)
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
        grid = self.grid
        if grid.next is None:  # first tick: the grids start here
            self._start(t_sim)
        if t_sim >= grid.next - 1e-9:  # grid points are sums of floats: the tick at a point counts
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
        grid = self.grid
        due = grid.due(t_sim)
        every = len(due) == self.n
        cams, rngs = self.model.sample_wire(t_sim, p_ned, R_ned_body, grid.seq[due].tolist(),
                                            agents=None if every else due)
        grid.advance(due, t_sim)  # past t_sim; grid points skipped within one step are counted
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
        self.grid.start(t_sim)
        stag = "staggered over a period" if self.grid.phase.any() else "synchronized"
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
        """Publish a SITL event (source SOURCE_SITL) on sb/<run>/event/sitl (reliable, off the loop)."""
        payload = Event(SOURCE_SITL, t_sim, level, code, text, time.time()).encode()
        if self._reliable is None:
            self._put(self._event_key, payload)
            return
        self._reliable.put(self._pubs[self._event_key], payload)
        self.published += 1

    @property
    def missed_samples(self) -> int:
        """Grid points skipped because a physics step spanned several."""
        return self.grid.missed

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
        if self._reliable is not None:
            self._reliable.close(timeout=2.0)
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
