"""Ground-station sensors: Camera and Range on the bus from every vehicle's own MAVLink telemetry.

What a camera on vehicle i would see of vehicle j, computed from where the autopilots say they
are, with the stub's sensor model (controllers/measurement.py through bus.sensor_model), wire
layout and exposure attitude. docs/bus.md ("Ground-station sensors") is the contract; in short:

- One MAVLink link per vehicle (`TelemetryLink` in telemetry_link.py, as a GCS: system 255, component 190), asking
  for GLOBAL_POSITION_INT, ATTITUDE_QUATERNION and HOME_POSITION with SET_MESSAGE_INTERVAL.
- Shared frame: local NED about one geodetic origin (given, or vehicle k's HOME_POSITION), from
  the WGS-84 position (controllers/geodesy.py); attitude and velocity, which each autopilot
  reports in its own local NED, rotated into it: R_origin_body = ned_rotation(lat, lon) R_local_body.
- Time: bus time t = speedup x (monotonic - t_start); this process publishes the bus Clock.
  Vehicle k's time_boot_ms maps to it by t = time_boot_ms / 1000 + o_k, o_k = the minimum of
  t(receipt) - time_boot_ms / 1000 over the last OFFSET_WINDOW_S (`BootClock` in telemetry_clock.py).
- Agent a's camera exposes on the stub's grid (`CameraGrid`); each exposure t_s is measured at
  t_s + hold_s from the poses of every vehicle at t_s (controllers/tracks.py: interpolated, or
  extrapolated by at most max_extrapolation_s). A vehicle without a pose at t_s, or whose last
  telemetry is older than stale_after_s, measures nothing and is nobody's entry.
"""

from __future__ import annotations

import collections
import json
import math
import select
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from controllers import geodesy, tracks
from controllers.geodesy import Geodetic
from controllers.so3_rows import I3, matmul_rows, quat_normalized, quat_to_rows, rotate, rows_to_quat

from .bus import keys
from .bus.schema import (
    POSE_EXTRAPOLATED, POSE_STALE, SOURCE_SENSORS, Clock, Event, EventCode, Level, Pose,
)
from .bus.sensor_model import T_WALL, CameraGrid, SensorModel
from .errors import UserError
from .telemetry_clock import OFFSET_WINDOW_S, BootClock, PoseTracks
from .telemetry_link import _MSG_ATTQ, _MSG_GPI, _MSG_HOME, GCS_COMPID, GCS_SYSID, TelemetryLink  # noqa: F401


__all__ = ["SensorsOptions", "GroundSensors", "BootClock", "PoseTracks", "TelemetryLink", "OFFSET_WINDOW_S"]


@dataclass
class SensorsOptions:
    scenario: object
    vehicles: dict[int, str]  # agent id -> pymavlink URL (every id 0..n-1)
    origin: Geodetic | None = None  # None: the HOME_POSITION of vehicle `origin_home`
    origin_home: int = 0
    zenoh_connect: list[str] = field(default_factory=list)
    zenoh_config: str | None = None
    run_id: str = "default"
    seed: int = 0
    speedup: float = 1.0
    clock_hz: float | None = 50.0  # None: publish no Clock
    telemetry_hz: float = 50.0
    hold_s: float = 0.03
    max_extrapolation_s: float = 0.05
    stale_after_s: float = 0.5
    pose_hz: float = 10.0
    duration_s: float | None = None
    stats_period_s: float = 10.0
    sink: Callable[[str, bytes], None] | None = None  # tests: (key, payload) instead of zenoh

    def check(self) -> None:
        n = self.scenario.n
        if sorted(self.vehicles) != list(range(n)):
            missing = sorted(set(range(n)) - set(self.vehicles))
            raise UserError(f"--vehicle: scenario {self.scenario.name} has agents 0..{n - 1}; missing {missing}")
        if not 0 <= self.origin_home < n:
            raise UserError(f"--origin home:{self.origin_home}: no such vehicle (0..{n - 1})")
        for name in ("speedup", "telemetry_hz", "pose_hz", "stale_after_s", "stats_period_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise UserError(f"--{name.replace('_', '-')}: must be > 0, got {v:g}")
        for name in ("hold_s", "max_extrapolation_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise UserError(f"--{name.replace('_', '-')}: must be >= 0, got {v:g}")
        if self.clock_hz is not None and not (math.isfinite(self.clock_hz) and self.clock_hz > 0):
            raise UserError(f"--clock-hz: must be > 0, got {self.clock_hz:g}")


class GroundSensors:
    """The `swarm-bridge sensors` process. `with GroundSensors(opts) as gs: gs.run()`;
    `request_stop()` (signal handlers) ends `run()` on the normal path; `stats()` the counters."""

    SERVICE_PERIOD_S = 0.02  # wall s between the links' heartbeat / request checks (and opening tries)

    def __init__(self, opts: SensorsOptions) -> None:
        opts.check()
        self.opts = o = opts
        sc = o.scenario
        self.n = n = sc.n
        self.model = SensorModel(sc, o.seed)
        self.grid = CameraGrid(n, sc.sensors.rate_hz, bool(sc.sensors.stagger))
        self.latency = float(sc.sensors.latency_s)
        self.tracks = PoseTracks(n)
        self.clocks = [BootClock() for _ in range(n)]
        rates = {_MSG_GPI: o.telemetry_hz, _MSG_ATTQ: o.telemetry_hz, _MSG_HOME: 1.0}
        self.links = [TelemetryLink(o.vehicles[i], rates) for i in range(n)]
        self.origin: Geodetic | None = o.origin
        self.homes: list[Geodetic | None] = [None] * n
        # the gap two samples may span and still be interpolated: a few telemetry periods
        self.max_gap = 4.0 / o.telemetry_hz
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self.session = None
        self._pubs: dict[str, object] = {}
        self._token = None
        self._reliable = None  # ReliableSender of the Events (start() makes it)
        self._queue: collections.deque = collections.deque()
        self._fresh = [False] * n
        self._ever_fresh = [False] * n
        self._clock_seq = 0
        self._pose_seq = np.zeros(n, dtype=np.int64)
        self._R_origin_local: list[list | None] = [None] * n  # each vehicle's local NED -> shared NED (3 x 3 rows)
        self._t_rx = [-math.inf] * n  # bus time of each vehicle's newest telemetry receipt
        self._fds: dict[int, int] = {}  # the open links' sockets: fd -> vehicle
        self.counts = {
            "exposures": [0] * n,  # camera grid points of each agent
            "measured": [0] * n,  # exposures published (the vehicle fresh)
            "stale": [0] * n,  # exposures skipped: no pose / stale telemetry
            "extrapolated": [0] * n,  # exposures whose own pose was extrapolated
            "telemetry": [0] * n,  # GLOBAL_POSITION_INT + ATTITUDE_QUATERNION used
            "no_fix": [0] * n,  # GLOBAL_POSITION_INT without a position (lat = lon = 0)
            "before_origin": [0] * n,  # telemetry before the shared origin was known
        }
        self.published = 0
        self.publish_errors = 0
        self.last_error: str | None = None
        # each observer and the vehicles it observes (its sensor pairs' targets)
        m = self.model
        self._observed = [frozenset([a, *m.j[m.bounds[a]:m.bounds[a + 1]].tolist()]) for a in range(n)]
        self._cam_keys = [keys.camera(o.run_id, a) for a in range(n)]
        self._rng_keys = [keys.range_(o.run_id, a) for a in range(n)]
        self._pose_keys = [keys.pose(o.run_id, a) for a in range(n)]
        self._clock_key = keys.clock(o.run_id)
        self._event_key = keys.source_event(o.run_id, "sensors")

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> "GroundSensors":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        o = self.opts
        if o.sink is None:
            import zenoh

            from .bus.offloop import ReliableSender, stream_publisher
            from .bus.session import declare_publisher, declare_token, open_session

            mode = "client" if o.zenoh_connect and o.zenoh_config is None else None
            self.session = open_session(mode=mode, connect=o.zenoh_connect, config_file=o.zenoh_config,
                                        connect_timeout_s=10.0 if mode == "client" else None)
            # measurements and poses are streaming (DROP: a partitioned host's link never holds
            # them, nor, through the router, everybody else's); events reliable, off this loop
            for k in self._cam_keys + self._rng_keys + self._pose_keys:
                self._pubs[k] = stream_publisher(self.session, k)
            self._pubs[self._event_key] = declare_publisher(self.session, self._event_key)
            self._reliable = ReliableSender("sensors-events")
            self._pubs[self._clock_key] = self.session.declare_publisher(
                self._clock_key, congestion_control=zenoh.CongestionControl.DROP, express=True)
            self._token = declare_token(self.session, keys.alive_sensors(o.run_id))
        self._t0 = time.monotonic()
        now = self.now()
        for link in self.links:
            link.open(now)
        src = "given" if self.origin is not None else f"HOME_POSITION of vehicle {o.origin_home}"
        self.event(EventCode.STARTED, f"sensors: n={self.n} rate={self.opts.scenario.sensors.rate_hz:g} Hz "
                   f"hold={o.hold_s:g} s origin {src}")

    def close(self) -> None:
        from .bus.session import release

        for link in self.links:
            link.close()
        if self._reliable is not None:
            self._reliable.close(timeout=2.0)
            self._reliable = None
        release(self._token, *self._pubs.values(), self.session)
        self._pubs.clear()
        self._token = self.session = None

    def request_stop(self) -> None:
        self._stop.set()

    def now(self) -> float:
        """Bus time: speedup x monotonic seconds since start."""
        return self.opts.speedup * (time.monotonic() - self._t0)

    # ------------------------------------------------------------------ output
    def _put(self, key: str, payload: bytes) -> None:
        try:
            if self.opts.sink is not None:
                self.opts.sink(key, payload)
            else:
                self._pubs[key].put(payload)
            self.published += 1
        except Exception as e:  # the bus must not stop the measurements: count and go on
            self.publish_errors += 1
            self.last_error = f"{key}: {type(e).__name__}: {e}"

    def event(self, code: int, text: str, level: int = Level.INFO) -> None:
        payload = Event(SOURCE_SENSORS, self.now(), int(level), int(code), text, time.time()).encode()
        if self._reliable is None:
            self._put(self._event_key, payload)
            return
        self._reliable.put(self._pubs[self._event_key], payload)
        self.published += 1

    def stats(self) -> dict:
        c = {k: list(v) for k, v in self.counts.items()}
        return {"origin": None if self.origin is None else [self.origin.lat_deg, self.origin.lon_deg, self.origin.alt_m],
                **c, "model": dict(self.model.counts), "missed_exposures": self.grid.missed,
                "out_of_order": self.tracks.out_of_order.tolist(),
                "link_bad_data": [lk.bad_data for lk in self.links],
                "rate_reasserts": [lk.rate_reasserts for lk in self.links],
                "boot_clock_resets": [bc.resets for bc in self.clocks],
                "published": self.published, "publish_errors": self.publish_errors}

    # ------------------------------------------------------------------ telemetry in
    def _on_message(self, i: int, m, t_recv: float) -> None:
        t = m.get_type()
        if t == "HOME_POSITION":
            home = Geodetic(m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
            if self.homes[i] != home:
                self.homes[i] = home
                self.event(EventCode.GENERIC, f"vehicle {i} home {home.lat_deg:.7f},{home.lon_deg:.7f},{home.alt_m:.2f}")
            if self.origin is None and i == self.opts.origin_home:
                self.origin = home
                self.event(EventCode.READY, f"shared origin = home of vehicle {i}: "
                           f"{home.lat_deg:.7f},{home.lon_deg:.7f},{home.alt_m:.2f}")
            return
        if t not in ("GLOBAL_POSITION_INT", "ATTITUDE_QUATERNION"):
            return
        bc = self.clocks[i]
        bc.update(m.time_boot_ms, t_recv)
        if self.origin is None:
            self.counts["before_origin"][i] += 1
            return
        t_s = bc.to_bus(m.time_boot_ms)
        tr = self.tracks
        if t == "GLOBAL_POSITION_INT":
            if m.lat == 0 and m.lon == 0:
                self.counts["no_fix"][i] += 1
                return
            p, R = geodesy.ned_point_and_rotation(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3, self.origin)
            self._R_origin_local[i] = R
            v = rotate(R, (float(m.vx), float(m.vy), float(m.vz)))
            tr.push_position(i, t_s, p, (v[0] * 0.01, v[1] * 0.01, v[2] * 0.01))
        else:
            R_ol = self._R_origin_local[i]
            if R_ol is None:
                return  # no position yet: its local NED is not known
            q = quat_normalized((m.q1, m.q2, m.q3, m.q4))
            if q is None:
                return
            tr.push_attitude(i, t_s, rows_to_quat(matmul_rows(R_ol, quat_to_rows(q))),
                             (float(m.rollspeed), float(m.pitchspeed), float(m.yawspeed)))
        self.counts["telemetry"][i] += 1

    def _read_links(self, wait_s: float) -> None:
        """Wait up to wait_s for telemetry, then read the links that have some, in rounds until
        none has (a burst of all vehicles' datagrams is read whole before measuring, also when
        the wait ended on its first datagram). A link's poll reads until pymavlink has no complete
        message left, so a link whose socket is not readable has nothing waiting. Vehicles with
        telemetry used get the receipt time `_t_rx`."""
        fds = self._fds
        if not fds:
            if wait_s > 0:
                self._stop.wait(wait_s)
            return
        got = set()
        telemetry = self.counts["telemetry"]
        timeout = max(wait_s, 0.0)
        for _ in range(4):
            try:
                ready = select.select(list(fds), [], [], timeout)[0]
            except (OSError, ValueError):  # a socket closed under us: read every link once
                time.sleep(min(timeout, 0.01))
                ready = list(fds)
            if not ready:
                break
            for fd in ready:
                i = fds[fd]
                msgs = self.links[i].poll()
                if msgs:
                    t_recv = self.now()
                    before = telemetry[i]
                    for m in msgs:
                        self._on_message(i, m, t_recv)
                    if telemetry[i] != before:
                        got.add(i)
            timeout = 0.0
        if got:
            t = self.now()
            for i in got:
                self._t_rx[i] = t

    def _service_links(self, now: float) -> None:
        """Open the links not open yet, heartbeats and stream requests; the readable fds."""
        for lk in self.links:
            if lk.open(now):
                lk.service(now)
        self._fds = {fd: i for i, fd in enumerate(lk.fileno() for lk in self.links) if fd is not None}

    # ------------------------------------------------------------------ measurements out
    def _measure(self, now: float) -> None:
        o = self.opts
        g = self.grid
        if g.next is None:
            g.start(now)
        while g.next is not None and g.next + o.hold_s <= now:
            due = g.due(g.next + 1e-12)
            t_s = float(g.points(due).min())
            due = due[g.points(due) <= t_s + 1e-9]
            self._expose(due.tolist(), t_s, now)
            g.advance(due, t_s)

    def _expose(self, due: list, t_s: float, now: float) -> None:
        o = self.opts
        c = self.counts
        tr = self.tracks
        status = tr.status_at(t_s, self.max_gap, o.max_extrapolation_s)
        stale_after = o.stale_after_s
        fresh = [st != tracks.UNAVAILABLE and now - t_rx <= stale_after for st, t_rx in zip(status, self._t_rx)]
        self._set_fresh(fresh)
        obs = []
        for a in due:
            c["exposures"][a] += 1
            if fresh[a]:
                obs.append(a)
                c["measured"][a] += 1
                if status[a] == tracks.EXTRAPOLATED:
                    c["extrapolated"][a] += 1
            else:
                c["stale"][a] += 1
        if obs:
            # poses only of the observers and the vehicles they observe: the model reads no other
            p, R = {}, {}
            for i in set().union(*(self._observed[a] for a in obs)):
                if fresh[i]:
                    _, p[i], q, _v = tr.pose(i, t_s, self.max_gap, o.max_extrapolation_s)
                    R[i] = quat_to_rows(q)
                else:  # nobody's entry (valid False): any finite pose
                    p[i], R[i] = (0.0, 0.0, 0.0), I3
            seq = self.grid.seq
            cams, rngs = self.model.sample_wire_floats(t_s, p, R, [int(seq[a]) for a in obs], obs, fresh)
            self._queue.append((t_s + max(self.latency, 0.0), obs, cams, rngs))

    def _set_fresh(self, fresh: list) -> None:
        if fresh == self._fresh:
            return
        for i, (now_fresh, was) in enumerate(zip(fresh, self._fresh)):
            if now_fresh == was:
                continue
            if now_fresh:
                self.event(EventCode.RESUMED, f"vehicle {i}: telemetry fresh, measured")
            elif self._ever_fresh[i]:
                self.event(EventCode.STALE, f"vehicle {i}: telemetry stale, not measured", Level.WARNING)
            self._ever_fresh[i] = self._ever_fresh[i] or now_fresh
        self._fresh = fresh

    def _deliver(self, now: float) -> None:
        q = self._queue
        while q and now >= q[0][0]:
            _, agents, cams, rngs = q.popleft()
            stamp, join = T_WALL.pack, b"".join
            for keys_, msgs in ((self._cam_keys, cams), (self._rng_keys, rngs)):
                for a, (pre, cols) in zip(agents, msgs):
                    self._put(keys_[a], join((pre, stamp(time.time()), cols)))

    def _publish_poses(self, now: float) -> None:
        o = self.opts
        t = now - o.hold_s
        tr = self.tracks
        for i in np.flatnonzero(np.isfinite(tr.newest())).tolist():
            status, p_i, q_i, v_i = tr.pose(i, t, self.max_gap, o.max_extrapolation_s)
            if status == tracks.UNAVAILABLE:
                p_i, q_i, v_i, t_i = tr.last(i)  # the last known pose, flagged stale
                flags = POSE_STALE
            else:
                t_i = t
                flags = POSE_EXTRAPOLATED if status == tracks.EXTRAPOLATED else 0
            self._put(self._pose_keys[i], Pose(i, int(self._pose_seq[i]), t_i, time.time(), p_i, q_i, v_i, flags).encode())
            self._pose_seq[i] += 1

    # ------------------------------------------------------------------ loop
    def run(self) -> int:
        o = self.opts
        clock_period = None if o.clock_hz is None else 1.0 / o.clock_hz
        pose_period = 1.0 / o.pose_hz
        next_clock = next_pose = next_service = 0.0
        next_stats = o.stats_period_s
        t_end = math.inf if o.duration_s is None else o.duration_s
        while not self._stop.is_set():
            now = self.now()
            if now >= t_end:
                break
            if now >= next_service:
                self._service_links(now)
                next_service = now + self.SERVICE_PERIOD_S * o.speedup
            deadlines = [next_stats, t_end, next_service]
            if clock_period is not None:
                deadlines.append(next_clock)
            if self.origin is not None:  # no measurements nor poses before the shared frame is known
                deadlines.append(next_pose)
                if self.grid.next is not None:
                    deadlines.append(self.grid.next + o.hold_s)
                if self._queue:
                    deadlines.append(self._queue[0][0])
            wait = (min(deadlines) - now) / o.speedup
            self._read_links(max(0.0, wait))
            now = self.now()
            if self.origin is not None:
                self._measure(now)
                self._deliver(now)
                if now >= next_pose:
                    self._publish_poses(now)
                    next_pose = (math.floor(now / pose_period + 1e-9) + 1) * pose_period
            # the Clock goes after the measurements due by `now`: an agent judges its camera's age
            # against the newest Clock, and after a late loop a Clock sent first would make the
            # exposures still in this burst look stale for a moment (a STALE failsafe edge)
            if clock_period is not None and now >= next_clock:
                self._put(self._clock_key, Clock(now, o.speedup, self._clock_seq, time.time()).encode())
                self._clock_seq += 1
                next_clock = (math.floor(now / clock_period + 1e-9) + 1) * clock_period
            if now >= next_stats:
                self.event(EventCode.GENERIC, "counters " + json.dumps(self.stats(), separators=(",", ":")))
                next_stats = now + o.stats_period_s
        self.event(EventCode.GENERIC, "counters " + json.dumps(self.stats(), separators=(",", ":")))  # the final ones
        self.event(EventCode.STOPPED, "sensors: stopped")
        return 0
