"""One vehicle's controller: its vehicle link, its bus port, its lifecycle and its control loop.

`with Agent(opts) as a: code = a.run()`. run() takes the vehicle through its lifecycle
(swarm_bridge.agent.lifecycle, or swarm_bridge.flight for a whole flight) into the control loop:
`step()` services the link and the bus and ticks when a control slot is due (pacer.py);
`next_deadline()` says when it next has to run. Who owns the loop waits in between: the agent
itself (`run_alone`), or a host running several agents in one process (swarm_bridge.agent.host),
the same `step()` either way. Every tick: own measurements and neighbours' Shares -> AgentCore ->
setpoint on the link -> then (off the latency path) the link and the bus drained, the Share and
the State published.

Safety (each raises a State flag and an Event on transitions): stale measurements (own camera
older than stale_after_s in sim time, or the sim clock stalled for 1 s of wall time) -> hold;
vehicle HEARTBEAT silent for heartbeat_timeout_s (wall) -> hold, report, exit code 3; range to
a neighbour below min_separation_m (measured ranges only) -> no closing velocity; geofence box;
speed and rate limits. If the vehicle leaves OFFBOARD right after a pause of our own setpoint
stream (this process starved), the mode is requested again once setpoints flow (max 5 times);
any other mode change (a pilot, a GCS) is only reported.
"""

from __future__ import annotations

import gc
import math
import os
import select
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from controllers.scenario import Scenario

from .. import setpoints as sp
from ..bus import keys
from ..bus.schema import STATE_FLIGHT_FAILED, STATE_HEARTBEAT_LOST, STATE_STOPPING, EventCode, Level
from .core import AgentCore, TickResult, quat_to_matrix
from .inbox import Inbox
from .lifecycle import Commander, Startup, Stopped
from .link import SetpointStream, attitude_of
from .pacer import Pacer, SimClock
from .reports import Reporter

__all__ = ["AgentOptions", "Agent", "HeartbeatLost", "Waker", "run_alone", "open_vehicle_link", "EXIT_OK", "EXIT_FAILED",
           "EXIT_HEARTBEAT_LOST"]

EXIT_OK, EXIT_FAILED, EXIT_HEARTBEAT_LOST = 0, 1, 3


class HeartbeatLost(Exception):
    pass


class Waker:
    """A self-pipe: `set()` from any thread (or a signal handler) wakes a select() on `fileno()`."""

    def __init__(self) -> None:
        self.r, self.w = os.pipe()
        os.set_blocking(self.r, False)
        os.set_blocking(self.w, False)
        self._pending = False  # a byte is in the pipe: the next set() before clear() writes none

    def fileno(self) -> int:
        return self.r

    def set(self) -> None:
        if self._pending:
            return
        self._pending = True
        try:
            os.write(self.w, b"x")
        except (BlockingIOError, OSError):
            pass

    def clear(self) -> None:
        # read, then re-arm: a set() in between writes nothing, and the caller looks at what it
        # signalled right after clear() anyway
        try:
            os.read(self.r, 4096)
        except (BlockingIOError, OSError):
            pass
        self._pending = False

    def close(self) -> None:
        for fd in (self.r, self.w):
            try:
                os.close(fd)
            except OSError:
                pass
        self.r = self.w = -1


@dataclass
class AgentOptions:
    """Everything `swarm-bridge agent` takes (see swarm_bridge.commands.agent)."""

    scenario: Scenario
    agent_id: int
    mavlink_url: str
    zenoh_connect: list[str] = field(default_factory=list)
    zenoh_config: str | None = None
    zenoh_id: str | None = None  # the session's zenoh id (a router's per-peer QoS rules name it)
    run_id: str = "default"
    mode: str = "rigid-body"
    law: str | None = None
    arm: bool = False
    signing_key: bytes | None = None  # the fleet secret; the link signs with derive_key(secret, agent_id + 1)
    link_signing_key: bytes | None = None  # or the link's own key, already derived (overrides signing_key)
    heartbeat_timeout_s: float = 4.0
    connect_timeout_s: float = 30.0
    stale_after_s: float | None = None
    hold_before_mode_s: float = 1.0
    hold_min_messages: int = 10
    reengage: bool = True  # re-request the mode after a failsafe caused by our own setpoint gap
    flight: bool | None = None  # a whole flight (swarm_bridge.flight); None: the scenario's [mission] takeoff
    origin: object = None  # controllers.geodesy.Geodetic: the shared NED origin of a flight (None: own home)
    px4_position_setpoints: bool = True  # PX4 flights: integrated position + velocity feed-forward (setpoints.py)


def open_vehicle_link(o: AgentOptions, flying: bool):
    """The MAVLink link `o.mavlink_url` names (UserError naming --mavlink if it cannot open)."""
    from ..mavlink_link import VehicleLink
    from ..mavlink_signing import derive_key

    i = o.agent_id
    link_key = o.link_signing_key
    if link_key is None and o.signing_key is not None:
        link_key = derive_key(o.signing_key, i + 1)  # vehicle i is system i + 1
    return VehicleLink(o.mavlink_url, source_system=i + 1, signing_key=link_key, flight=flying)


def run_alone(agent: "Agent") -> None:
    """The control loop of an agent that has its process to itself: step, wait for its
    deadline or a wake-up (a camera message, a stop request), repeat."""
    waker = agent.loop_waker
    while True:
        agent.step()
        wait_s = agent.next_deadline() - time.monotonic()
        if wait_s > 0:
            try:
                select.select([waker.fileno()], [], [], wait_s)
            except (InterruptedError, ValueError):
                pass
        waker.clear()


class Scoped:
    """`with X(...) as x:` runs x.start(); a start() that fails is undone by close(), and
    leaving the block always closes."""

    def __enter__(self):
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Agent(Scoped):
    """One vehicle's controller. `with Agent(opts) as a: code = a.run()`; `request_stop()` (signal
    handlers) ends `run()` through the same path as a normal stop: hold setpoints, close.

    link: a `swarm_bridge.agent.link.Link` (None: the MAVLink link `opts.mavlink_url` names,
    opened by start()). host: the `AgentHost` whose loop runs this agent (None: its own)."""

    POST_SEND_YIELD_S = 0.003  # after a camera tick's send, synchronized shutters only (wall s)

    def __init__(self, opts: AgentOptions, link=None, host=None) -> None:
        self.opts = opts
        sc = opts.scenario
        if not 0 <= opts.agent_id < sc.n:
            from ..errors import UserError
            raise UserError(f"--id {opts.agent_id}: scenario {sc.name} has agents 0..{sc.n - 1}")
        self.i = opts.agent_id
        self.core = AgentCore(sc, self.i, opts.mode, opts.law)
        self.period = 1.0 / sc.control.rate_hz
        stale_after = (opts.stale_after_s or sc.safety.stale_after_s or (5.0 / sc.sensors.rate_hz + sc.sensors.latency_s))
        cam_period = 1.0 / sc.sensors.rate_hz
        # synchronized shutters put every agent's camera tick on the cores at once: yield after the
        # send so the others' setpoints go first. Free-running cameras (the default, and real ones)
        # do not queue, so they skip the extra wake-up (a cache-cold one, costly per tick)
        self.post_send_yield_s = 0.0 if sc.sensors.stagger else self.POST_SEND_YIELD_S
        # a neighbour's Share is fresh for 3 of its periods (or the measurement staleness if longer)
        share_stale_after = max(stale_after, 3.0 / min(sc.control.share_rate_hz, sc.sensors.rate_hz)
                                + sc.sensors.latency_s)
        self._stop = threading.Event()
        self.waker = Waker()  # start-up waits and stop requests
        self.host = host
        self.loop_waker = host.waker if host is not None else self.waker  # what a camera wakes
        self.woken = False  # a camera arrived since the last step (a host steps only woken or due agents)
        self.clock = SimClock()
        self.pacer = Pacer(self.period)
        self.inbox = Inbox(self.core, self.clock, self.pacer, stale_after, share_stale_after, self._wake_loop, self.event)
        self.peer_states = self.inbox.peer_states
        self.stream = SetpointStream(opts.mode)
        self.commander = Commander(self)
        self.reporter = Reporter(self, max(0.0, 1.0 / sc.control.share_rate_hz - 0.5 * cam_period),
                                 max(0.0, 1.0 / sc.control.state_rate_hz - 0.5 * self.period))
        self.lifecycle = Startup(self)
        self.link = link
        self._own_link = link is None
        self.bus = None  # BusPort (start() makes it)
        self._mono_polled = -math.inf
        self.stale_ticks = 0
        self.dropped = 0
        self.flags = 0
        self.latencies: deque = deque(maxlen=100000)
        self._used_cam_seq = -1
        self._exposure = None  # (camera message, R_i at its exposure)
        self._law_held = None  # (camera, range, fresh shares) the law runs on until the next camera
        self._latency_unreported = math.nan
        self.exit_code = EXIT_OK
        self.ready = False
        # a whole flight (swarm_bridge.flight): its phase/airborne flags, the offset of this vehicle's
        # local frame in the shared one, and every other agent's newest State flags (the quorum)
        self.flying = sc.mission.takeoff if opts.flight is None else bool(opts.flight)
        self.flight = None
        self.flight_plan = None
        if self.flying:
            from ..errors import UserError
            from ..flight import FlightPlan
            try:
                self.flight_plan = FlightPlan.from_scenario(sc, self.i)
            except ValueError as e:
                raise UserError(str(e)) from None
        self.flight_flags = 0
        self.p_offset_ned = np.zeros(3)

    def request_stop(self) -> None:
        """Async-signal-safe enough: sets a flag and writes one byte to the wake pipes."""
        self._stop.set()
        self.waker.set()
        if self.loop_waker is not self.waker:
            self.loop_waker.set()

    def _wake_loop(self) -> None:
        self.woken = True
        self.loop_waker.set()

    def start(self) -> None:
        """Open the vehicle link (unless given: a bad URL fails first), then the bus port."""
        from .bus_port import BusPort, Subscriptions

        o = self.opts
        run, i, n = o.run_id, self.i, o.scenario.n
        keys.check_run_id(run)
        if self.link is None:
            self.link = open_vehicle_link(o, self.flying)
        if self.host is not None:
            session, subs, owns = self.host.session, self.host.subs, False
        else:
            from ..bus.session import open_session

            mode = "client" if o.zenoh_connect and o.zenoh_config is None else None
            session = open_session(mode=mode, connect=o.zenoh_connect, config_file=o.zenoh_config,
                                   connect_timeout_s=10.0 if mode == "client" else None, zid=o.zenoh_id)
            subs, owns = None, True
        try:
            self.bus = BusPort(run, i, session, subs or Subscriptions(session, n), owns_session=owns,
                               express=self.host is None)
        except BaseException:
            if owns:
                session.close()
            raise
        self.bus.subscribe(self.inbox, self.core.tab.neighbours, [j for j in range(n) if j != i] if self.flying else ())
        self.event(EventCode.STARTED, f"agent {i} started ({o.mode}, law {self.core.law}, {o.mavlink_url})")

    @property
    def rejected(self) -> int:
        return (self.bus.rejected if self.bus is not None else 0) + self.inbox.time_jumps

    def event(self, code: int, text: str, level: int = Level.INFO) -> None:
        if self.bus is not None:
            self.bus.event(self.clock.t_clock if math.isfinite(self.clock.t_clock) else math.nan, code, text, level)
        if level >= Level.WARNING:
            print(f"swarm-bridge agent {self.i}: {text}", file=sys.stderr, flush=True)

    def now_sim(self) -> float:
        """Sim time (swarm_bridge.agent.pacer.SimClock); the monotonic clock without a sim clock."""
        cam = self.inbox.camera
        return self.clock.now(time.monotonic(), cam.t_sim if cam is not None else -math.inf)

    # ------------------------------------------------------------------ link and bus service
    def _service(self, wait_s: float = 0.0, mavlink_wakes: bool = True, check_stop: bool = True) -> None:
        """Wait for MAVLink or a wake-up (up to wait_s), drain both, keep our heartbeat, check for
        loss and stop. mavlink_wakes=False (the control loop): the MAVLink socket is drained at
        every tick and at least every 0.1 s, which saves a wake-up per telemetry datagram."""
        link = self.link
        fd = link.fileno() if mavlink_wakes else None
        if wait_s > 0:
            rl = [self.waker.fileno()] + ([fd] if fd is not None else [])
            if not mavlink_wakes:
                wait_s = min(wait_s, 0.1)
            elif fd is None:
                wait_s = min(wait_s, 0.005)  # a link without a socket to wait on is polled
            try:
                select.select(rl, [], [], wait_s)
            except (InterruptedError, ValueError):
                pass
            self.waker.clear()  # (without a wait nobody selects on it: a control-loop step skips the read)
        if mavlink_wakes or time.monotonic() - self._mono_polled >= 0.1:
            self._poll_link()
        # the Clocks move now_sim() on; in the control loop (mavlink_wakes False) the rest waits
        # for the drain after the next tick's send
        self.bus.drain(clock_only=not mavlink_wakes)
        link.heartbeat_due()
        if check_stop and self._stop.is_set():
            raise Stopped()
        if link.tel.heartbeats and time.monotonic() - link.tel.t_heartbeat > self.opts.heartbeat_timeout_s:
            raise HeartbeatLost()

    def _poll_link(self) -> None:
        self.link.poll()
        self._mono_polled = time.monotonic()

    def _send_hold(self) -> None:
        self.stream.hold(self.link, self.now_sim() if self.clock.seen else None, self.clock.speedup)

    def _hold_gap(self) -> float:
        """Wall seconds between hold setpoints outside the control loop: 20 Hz in sim time (the
        autopilot's), whatever the speedup."""
        return 0.05 / max(self.clock.speedup, 1.0)

    def _p_ned(self):
        """Position in the shared NED frame: the autopilot's local one plus the flight's offset."""
        p = self.link.tel.p_ned if self.link is not None else None
        if p is None or not self.flying:
            return p
        return (p[0] + self.p_offset_ned[0], p[1] + self.p_offset_ned[1], p[2] + self.p_offset_ned[2])

    # ------------------------------------------------------------------ lifecycle and loop
    def run(self) -> int:
        try:
            return self.lifecycle.run() or EXIT_OK
        except Stopped:
            return EXIT_OK
        except HeartbeatLost:
            self.flags |= STATE_HEARTBEAT_LOST | sp.FLAG_HOLD | (STATE_FLIGHT_FAILED if self.flying else 0)
            self.event(EventCode.HEARTBEAT_LOST,
                       f"vehicle HEARTBEAT lost for > {self.opts.heartbeat_timeout_s:g} s: stopping", Level.ERROR)
            self.reporter.publish_state(None)
            self.exit_code = EXIT_HEARTBEAT_LOST
            return EXIT_HEARTBEAT_LOST
        except Exception as e:  # LinkError and friends: report on the bus, then the same teardown
            from ..mavlink_link import LinkError
            if not isinstance(e, LinkError):
                raise
            self.event(EventCode.GENERIC, f"MAVLink: {e}", Level.ERROR)
            self.exit_code = EXIT_FAILED
            return EXIT_FAILED

    def _control_loop(self) -> None:
        """The control loop: this agent's own (`run_alone`) or its host's, until an exception."""
        # everything allocated so far (imports, sessions, tables) leaves the GC's generations:
        # full collections stay short inside the loop (p99 latency). A host does it once
        if self.host is None:
            gc.collect()
            gc.freeze()
        else:
            self.host.freeze_once()
        self._catch_up()
        if self.host is None:
            run_alone(self)
        else:
            self.host.control(self)

    def _catch_up(self) -> None:
        """Hold (20 Hz) until the own camera is fresh again, for at most its staleness bound.

        The collection before the loop holds the GIL for up to a few hundred ms on a loaded
        machine; the camera callbacks queued meanwhile have not run yet, so without this the
        first tick would judge fresh measurements stale and raise a STALE failsafe edge."""
        inbox = self.inbox
        t_end = time.monotonic() + inbox.stale_after / max(self.clock.speedup, 1.0)
        t_hold = -math.inf
        while inbox.stale() and time.monotonic() < t_end:
            if time.monotonic() - t_hold >= self._hold_gap():
                self._send_hold()
                t_hold = time.monotonic()
            self._service(wait_s=min(0.01, max(0.0, t_end - time.monotonic())))

    def step(self) -> None:
        """Non-blocking: drain the link (every 0.1 s) and the Clock, check heartbeat and stop
        (raises Stopped, HeartbeatLost, flight.FlightFailure), then tick if a slot is due."""
        self.woken = False
        self._service(0.0, mavlink_wakes=False)
        self.commander.maybe_reengage()
        if self.flight is not None:
            self.flight.check()
        clock, pacer, cam = self.clock, self.pacer, self.inbox.camera
        s = pacer.slot(self.now_sim() if clock.seen else time.monotonic())
        s_cam = None
        if cam is not None and cam.seq != self._used_cam_seq and not self.inbox.stale():
            s_cam = pacer.camera_slot(s, cam.t_sim)
        mono = time.monotonic()
        reason, slot = pacer.due(s if s_cam is None else s_cam, s_cam is not None, clock.seen, clock.quiet_s(mono), mono)
        if reason:
            pacer.take(slot)
            self._tick()
            if not self.ready:
                self.ready = True
                print(f"swarm-bridge agent {self.i}: ready", flush=True)
                self.event(EventCode.READY, "control loop running")

    def next_deadline(self) -> float:
        """Monotonic time of the next slot boundary (or of the next link drain), at most 0.1 s out."""
        mono = time.monotonic()
        clock = self.clock
        t = self.now_sim() if clock.seen else mono
        return mono + min(0.1, self.pacer.wait_s(t, clock.speedup, clock.seen, clock.quiet_s(mono), mono))

    def _tick(self) -> None:
        link, inbox = self.link, self.inbox
        if time.monotonic() - self._mono_polled > 2.0 * self.period / max(self.clock.speedup, 1.0):
            self._poll_link()  # else the attitude is at most 2 ticks old: drain after the send
        if link.tel.heartbeats and time.monotonic() - link.tel.t_heartbeat > self.opts.heartbeat_timeout_s:
            raise HeartbeatLost()
        with inbox.lock:
            cam, rng = inbox.camera, inbox.rng
        t_now = inbox.t_received()
        stale = inbox.stale()
        # the law runs once per own camera message, with the range and the neighbours' Shares
        # held at that moment: a tick between two camera messages (a fill) repeats that law
        # output (AgentCore reuses it for the same objects) and only the limits see the newer
        # position. A Share received in between enters with the next camera message
        held = self._law_held
        if cam is None or held is None or held[0] is not cam:
            held = self._law_held = (cam, rng, inbox.fresh_shares(t_now))
        rng, shares = held[1], held[2]
        # R_i the bearings are expressed in: the camera's exposure attitude when it carries one,
        # else the autopilot's newest. A multirotor's tilt follows its commanded acceleration, so
        # it jumps when a new setpoint lands; bearings de-rotated with an attitude from the other
        # side of such a jump are off by the jump, which the next setpoint feeds back (the
        # R^3 x S^1 loop then drifts instead of converging)
        if cam is not None and cam.q_ned_body is not None and link.tel.q_ned_body is not None:
            if self._exposure is None or self._exposure[0] is not cam:
                self._exposure = (cam, quat_to_matrix(cam.q_ned_body))
            R_i = self._exposure[1]
        else:
            R_i = attitude_of(link.tel)
        res = self.core.tick(R_i, self._p_ned(), cam, rng, shares, stale=stale)
        self.stream.send(link, res.setpoint, self.now_sim() if self.clock.seen else None, self.clock.speedup)
        t_sent = time.time()
        new_camera = cam is not None and cam.seq != self._used_cam_seq
        if new_camera and self.post_send_yield_s > 0:
            # the bookkeeping and publishing below can wait for the others' setpoints
            time.sleep(self.post_send_yield_s)
        self._poll_link()  # off the latency path: the newest attitude for the next tick
        self.bus.drain()  # and the newest clock, range and shares
        latency = math.nan
        if new_camera and not stale:
            latency = t_sent - cam.t_wall_pub
            self.latencies.append(latency)
            self._used_cam_seq = cam.seq
            self.dropped += res.dropped  # counted once per camera message, not again on fill ticks
        mono = time.monotonic()
        period = self.pacer.tick_done(mono, cam.t_sim if new_camera and not stale else None)
        if stale:
            self.stale_ticks += 1
        self.reporter.flags_and_events(res.setpoint.flags, stale)
        self.reporter.publish_share()
        if math.isfinite(latency):
            self._latency_unreported = latency
        t = self.now_sim() if self.clock.seen else mono
        if self.reporter.state_due(t):
            # the State carries the newest camera tick's latency not reported yet (a sample of them
            # all: the full series is in the STOPPED event)
            self.reporter.publish_state(res, self._latency_unreported, period, cam, t)
            self._latency_unreported = math.nan

    # ------------------------------------------------------------------ teardown
    def close(self) -> None:
        """Hold setpoints (a few, 20 ms apart), final state and event, then close bus and link."""
        link = self.link
        try:
            if link is not None and link.target_system:
                self.flags |= sp.FLAG_HOLD | STATE_STOPPING
                for _ in range(5):
                    try:
                        self._send_hold()
                    except OSError:
                        break
                    time.sleep(0.02)
                if self.bus is not None:
                    self.reporter.publish_state(TickResult(sp.hold_setpoint(self.opts.mode), None, np.zeros(3),
                                                           np.zeros(3), math.nan, 0, "stopping"))
            if self.bus is not None and link is not None:
                lat = np.array(self.latencies)
                summary = ""
                if len(lat):
                    summary = (f"; latency p50 {np.percentile(lat, 50) * 1e3:.2f} ms p99 "
                               f"{np.percentile(lat, 99) * 1e3:.2f} ms over {len(lat)}")
                text = (f"stopped: {self.stream.sent} setpoints, {self.rejected} rejected, "
                        f"{self.stale_ticks} stale ticks, {self.inbox.cameras_missed} cameras missed{summary}")
                self.event(EventCode.STOPPED, text)
                print(f"swarm-bridge agent {self.i}: {text}", file=sys.stderr, flush=True)
        finally:
            if self.bus is not None:
                self.bus.close()
                self.bus = None
            if link is not None:
                if self._own_link:
                    link.close()
                self.link = None
            self.waker.close()
