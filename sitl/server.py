"""The SITL process core: n UDP endpoints over one epoll selector, a paced sim clock, the fleet.

`Sitl` ties a `World` (physics), a `Fleet` (autopilots, telemetry) and the sockets together:

- vehicle i: UDP socket bound to host:(base_port + i), non-blocking; it answers every client
  address that sends it a valid MAVLink frame (remembered for `client_timeout` wall seconds, a
  transport matter, not a vehicle timeout) and, with `push=(host, port)`, also sends to
  (host, port + i) for clients that listen (MAVSDK `udpin://`).
- Clock: tick k happens at wall time t0 + k dt / speedup (deadline pacing against the absolute
  start, so 1.0 is real time without drift); if the loop falls behind it runs ticks back to back
  and `lag` reports 1 - sim_elapsed / (wall_elapsed * speedup).
- Each loop: sleep until the next deadline (at most `RX_POLL_S` wall seconds at a time), handle
  every datagram that arrived meanwhile (replies flushed at once), then `Fleet.tick_checks()`,
  `World.step()` (tick hooks, e.g. the sensor publisher), telemetry. Datagrams are read in
  batches rather than waking the loop for each one: a setpoint reaches the physics at the same
  tick either way (commands take effect at the next step), replies leave up to one tick later.
  Frames due in one tick for one vehicle go out together in one datagram (<= 1400 bytes each),
  as PX4 packs its UDP sends.
"""

from __future__ import annotations

import errno
import select
import socket
import time
from dataclasses import dataclass

from controllers.scenario import MAX_AGENTS as MAX_VEHICLES  # system ids 1..254 (255: the usual GCS)

from .autopilot import GeoOrigin
from .fleet import Fleet
from .world import World, WorldConfig

__all__ = ["Sitl", "SitlStats", "PortInUse", "MAX_DATAGRAM", "MAX_VEHICLES"]

MAX_DATAGRAM = 1400  # bytes per telemetry datagram
_DRAIN_MAX = 64  # rounds of reads (one datagram per ready socket each) per wake-up
# Longest wall-clock sleep between two reads of the sockets. At speedup >= 1 the physics period
# (5 ms at 200 Hz) is shorter, so the sockets are read once per tick, right before the step: with
# n vehicles each sending a few setpoint datagrams per period, waking up per datagram cost more
# than the datagrams themselves. Slower than real time, replies still leave within this time.
RX_POLL_S = 0.005


class PortInUse(OSError):
    """A vehicle port could not be bound. str() is one line naming the port."""


@dataclass
class SitlStats:
    ticks: int = 0
    wall_s: float = 0.0
    sim_s: float = 0.0
    lag: float = 0.0  # 1 - sim_elapsed / (wall_elapsed * speedup) at the end
    max_behind_s: float = 0.0  # worst (wall * speedup - sim) seen, seconds of sim time
    slipped_s: float = 0.0  # sim seconds not caught up because of max_catchup_s (clock re-anchored)
    rx_datagrams: int = 0
    tx_datagrams: int = 0
    bad_frames: int = 0
    setpoints_accepted: int = 0
    setpoints_rejected: int = 0
    handler_errors: int = 0  # messages whose handler raised (a bug; dropped, counted, never a crash)
    main_cpu_s: float = 0.0  # thread CPU of the loop (physics, MAVLink, tick hooks)
    hooks_cpu_s: float = 0.0  # of which in the world's tick hooks (the simulated sensors)


class Sitl:
    """All vehicles of one process. Build with `Sitl.create(...)`, then `bind()`, then `run()`
    (blocking until `stop()` or `duration`), or drive it by hand with `step()` (tests)."""

    def __init__(self, world: World, fleet: Fleet, host: str = "127.0.0.1", base_port: int = 14540,
                 push: tuple[str, int] | None = None, speedup: float = 1.0, client_timeout: float = 10.0):
        if not speedup > 0:
            raise ValueError("speedup must be > 0")
        self.world = world
        self.fleet = fleet
        self.host = host
        self.base_port = int(base_port)
        self.push = push
        self.speedup = float(speedup)
        self.client_timeout = float(client_timeout)
        self.socks: list[socket.socket] = []
        self.ep: select.epoll | None = None
        self._fd_index: dict[int, int] = {}  # socket fd -> vehicle index
        self._stop = False
        self.stats = SitlStats()
        # behind by more than this (sim s): re-anchor the clock (slip) instead of running ticks back to
        # back, so an overloaded host runs slower instead of jumping sim time (inf: always catch up)
        self.max_catchup_s = float("inf")
        if push is not None:
            fleet.has_client[:] = True  # every vehicle has a listener to push to

    @classmethod
    def create(cls, p0_ned, R0_ned_body, *, autopilot: str = "px4", airframe: str = "rigid-body",
               physics_hz: float = 200.0, max_speed: float = 10.0, max_rate: float = 3.0,
               response_time: float | None = None, secret_key: bytes | None = None,
               origin: GeoOrigin = GeoOrigin(), homes_ned=None, local_frame: str = "shared", **kw) -> "Sitl":
        n = len(p0_ned)
        if not 1 <= n <= MAX_VEHICLES:
            raise ValueError(f"{n} vehicles: MAVLink system ids allow 1..{MAX_VEHICLES} per process")
        if response_time is None:
            response_time = 0.3 if airframe == "multirotor" else 0.0
        cfg = WorldConfig(airframe=airframe, dt=1.0 / physics_hz, max_speed=max_speed, max_rate=max_rate,
                          response_time=response_time)
        world = World(p0_ned, R0_ned_body, cfg)
        fleet = Fleet(world, autopilot, secret_key, origin, unix_start=time.time(), homes_ned=homes_ned,
                      local_frame=local_frame)
        return cls(world, fleet, **kw)

    # -- sockets ----------------------------------------------------------------------------------
    @property
    def ports(self) -> tuple[int, int]:
        return self.base_port, self.base_port + self.world.n - 1

    def bind(self) -> None:
        """Bind every vehicle's socket; on any failure close what was opened and raise PortInUse."""
        ep = select.epoll()
        socks = []
        try:
            for i in range(self.world.n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                port = self.base_port + i
                try:
                    s.bind((self.host, port))
                except OSError as e:
                    if e.errno in (errno.EADDRINUSE, errno.EACCES):
                        raise PortInUse(f"UDP port {self.host}:{port} (vehicle {i}) is in use") from None
                    raise PortInUse(f"cannot bind UDP {self.host}:{port} (vehicle {i}): {e.strerror}") from None
                s.setblocking(False)
                try:
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
                except OSError:
                    pass
                ep.register(s.fileno(), select.EPOLLIN)
        except BaseException:
            for s in socks:
                s.close()
            ep.close()
            raise
        self.socks, self.ep = socks, ep
        self._fd_index = {s.fileno(): i for i, s in enumerate(socks)}

    def close(self) -> None:
        if self.ep is not None:
            self.ep.close()
            self.ep = None
        for s in self.socks:
            s.close()
        self.socks = []

    def __enter__(self):
        if not self.socks:
            self.bind()
        return self

    def __exit__(self, *exc):
        self.close()

    # -- I/O --------------------------------------------------------------------------------------
    def poll(self, timeout: float) -> None:
        """Wait up to `timeout` s for datagrams, handle all that arrived, flush replies.

        Rounds of one datagram from each socket epoll reports readable (level-triggered), until
        none is (at most _DRAIN_MAX rounds): a socket is read only when it holds a datagram, so no
        read ends in EAGAIN (a raised BlockingIOError per socket costs more than the read), and
        a flooded vehicle cannot starve the others."""
        events = self.ep.poll(max(0.0, timeout))
        if not events:
            return
        now = time.monotonic()
        vehicles = self.fleet.vehicles
        socks = self.socks
        index = self._fd_index
        st = self.stats
        poll = self.ep.poll
        touched: dict[int, None] = {}  # vehicles with replies, in the order they got them
        for _ in range(_DRAIN_MAX):
            for fd, _ in events:
                i = index[fd]
                try:
                    data, addr = socks[i].recvfrom(65535)
                except OSError:  # e.g. an ICMP error reported on the socket (it clears): nothing to read
                    continue
                st.rx_datagrams += 1
                v = vehicles[i]
                v.handle_datagram(data, addr, now)
                if v.outbox:
                    touched[i] = None
            events = poll(0)
            if not events:
                break
        for i in touched:
            self._flush(i, now)

    def _flush(self, i: int, now: float) -> None:
        v = self.fleet.vehicles[i]
        out = v.outbox
        if not out:
            return
        v.outbox = []
        dests = [a for a, seen in v.clients.items() if now - seen <= self.client_timeout]
        if len(dests) != len(v.clients):
            v.clients = {a: seen for a, seen in v.clients.items() if now - seen <= self.client_timeout}
            if not v.clients and self.push is None:
                self.fleet.has_client[i] = False
        if self.push is not None:
            pa = (self.push[0], self.push[1] + i)
            if pa not in dests:  # a udpin client answering from the push address is one peer
                dests.append(pa)
        if not dests:
            return
        if sum(map(len, out)) <= MAX_DATAGRAM:
            chunks = [b"".join(out)]
        else:
            chunks, cur, size = [], [], 0
            for f in out:
                if cur and size + len(f) > MAX_DATAGRAM:
                    chunks.append(b"".join(cur))
                    cur, size = [], 0
                cur.append(f)
                size += len(f)
            if cur:
                chunks.append(b"".join(cur))
        s = self.socks[i]
        for d in dests:
            for c in chunks:
                try:
                    s.sendto(c, d)
                    self.stats.tx_datagrams += 1
                except OSError:
                    pass  # full buffer / unreachable peer: telemetry is best effort

    def flush_all(self) -> None:
        now = time.monotonic()
        for v in self.fleet.vehicles:
            if v.outbox:
                self._flush(v.i, now)

    # -- clock ------------------------------------------------------------------------------------
    def step(self) -> None:
        """One physics tick: timers, physics (+ tick hooks), telemetry due at the new tick."""
        self.fleet.tick_checks()
        self.world.step()
        self.fleet.telemetry.send_due()
        if self.socks:
            self.flush_all()
        else:
            for v in self.fleet.vehicles:
                v.outbox.clear()

    def stop(self) -> None:
        """Ask `run()` to return (safe from a signal handler or another thread)."""
        self._stop = True

    def run(self, duration: float | None = None) -> SitlStats:
        """Paced loop until stop() or `duration` sim seconds elapsed. Returns the stats."""
        if not self.socks:
            self.bind()
        world = self.world
        period = world.dt / self.speedup
        k0 = world.tick
        end_tick = None if duration is None else k0 + int(round(duration / world.dt))
        t0 = time.monotonic()
        c_start = time.thread_time()
        h_start = world.hooks_cpu_s
        t_start = t0  # t0 moves when the clock slips (max_catchup_s); wall time counts from here
        st = self.stats
        k = 0
        self._stop = False
        while not self._stop:
            if end_tick is not None and world.tick >= end_tick:
                break
            deadline = t0 + (k + 1) * period
            while True:
                timeout = deadline - time.monotonic()
                if timeout > 0:
                    time.sleep(min(timeout, RX_POLL_S))
                self.poll(0.0)
                if self._stop or time.monotonic() >= deadline:
                    break
            if self._stop:
                break
            self.step()
            k += 1
            behind = (time.monotonic() - t0) * self.speedup - k * world.dt
            if behind > st.max_behind_s:
                st.max_behind_s = behind
            if behind > self.max_catchup_s:
                t0 = time.monotonic() - k * period
                st.slipped_s += behind
        wall = time.monotonic() - t_start
        st.main_cpu_s = time.thread_time() - c_start
        st.hooks_cpu_s = world.hooks_cpu_s - h_start
        st.ticks = k
        st.wall_s = wall
        st.sim_s = k * world.dt
        st.lag = 1.0 - st.sim_s / (wall * self.speedup) if wall > 0 else 0.0
        st.bad_frames = sum(v.codec.stats.bad_total for v in self.fleet.vehicles)
        st.setpoints_accepted = self.fleet.setpoints_accepted
        st.setpoints_rejected = sum(sum(v.bad_setpoints.values()) for v in self.fleet.vehicles)
        st.handler_errors = sum(v.handler_errors for v in self.fleet.vehicles)
        return st

