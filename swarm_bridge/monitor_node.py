"""The formation monitor as a bus node: `swarm_bridge.monitor.MonitorCore` fed from a zenoh session.

    with BusMonitor(session, run_id, scenario) as mon:     # subscribes (pull) + liveliness
        while ...:
            mon.pump()                                      # decode, feed the core, publish rows
    mon.summary()                                           # the rehearsal's summary keys

Used by `swarm-bridge monitor` (a ground station, a multi-host or field run: whoever holds a
session on the bus computes the same metrics as the rehearsal's in-process monitor) and by the
multi-host rehearsal. Inputs: every agent's State and Event, source Events, the Clock; the
liveliness tokens of the agents (`sb/<run>/alive/agent/*`: a host that disappears is reported).
Outputs: one Metrics message per grid row on `sb/<run>/metrics` (what the recorder logs and
`review` reads back, so a recording of the run has `converged` true/false), Events on
`sb/<run>/event/monitor` for agents lost and rejoined.

`MonitorInputs` is what both monitors (this one and the rehearsal's in-process one,
`swarm_bridge.rehearsal_monitoring`) do with the decoded messages: States through `StateFeed`
(key/agent check, restarted agents' sequence offsets, the newest State per agent) into the
core, Events counted, the Clock through a `TimeGate` (one forged Clock far ahead moves no
Event's timestamp), each completed row published as a Metrics message, and the summary keys
they share.

Partition figures in the summary (sim time, from the published rows and the liveliness tokens):
`reporting_gaps`: intervals during which fewer than n agents reported within the core's
fresh_s (`[{t_start, t_end, n_reporting_min}]`); `agents_lost`: agents whose token is gone at
the end without a stop they announced (a State with STOPPING: `agents_stopped`); `peer_lost_events` / `peer_joined_events`: token disappearances / reappearances.
"""

from __future__ import annotations

import math
import time
from typing import Any

from swarm_bridge.bus import keys
from swarm_bridge.bus import schema as S
from swarm_bridge.bus.timegate import JUMP, TimeGate
from swarm_bridge.monitor import MetricsRow, MonitorCore, metrics_message, sample_from_state, summarize_rows

__all__ = ["StateFeed", "MonitorInputs", "BusMonitor", "core_summary", "reporting_gaps", "MONITOR_READY"]

MONITOR_READY = "swarm-bridge monitor: ready"


class StateFeed:
    """Agents' States into a MonitorCore: rejects a State on another agent's key, keeps the newest
    State per agent and the sequence offset of a restarted agent (its seq counts from 0 again);
    a whole flight's States reach the core only in its formation phase, and a vehicle whose State
    says FLIGHT_FAILED or HEARTBEAT_LOST leaves the formation's metrics (`MonitorCore.exclude`)."""

    def __init__(self, core: MonitorCore):
        self.core = core
        self.last_state: dict[int, S.State] = {}
        self.seq_offset: dict[int, int] = {}
        self.states_seen = 0
        self.rejected = 0

    def on_state(self, msg: S.State, key: str, wall: float | None = None) -> list[MetricsRow] | None:
        """-> the grid rows this State completed, or None if it was rejected (counted)."""
        if keys.agent_from_key(key) != msg.agent:
            self.rejected += 1
            return None
        self.states_seen += 1
        prev = self.last_state.get(msg.agent)
        if prev is not None and msg.seq < prev.seq:
            self.seq_offset[msg.agent] = self.seq_offset.get(msg.agent, 0) + prev.seq + 1
        self.last_state[msg.agent] = msg
        if msg.flags & S.STATE_PHASES and msg.flags & (S.STATE_FLIGHT_FAILED | S.STATE_HEARTBEAT_LOST):
            self.core.exclude(msg.agent)  # out of the formation: its convergence is the others'
        if msg.flags & S.STATE_PHASES and not msg.flags & S.STATE_FORMATION:
            return []  # a whole flight: the formation metrics cover its formation phase only
        return self.core.on_state(sample_from_state(msg), wall=time.monotonic() if wall is None else wall)

    def states_published(self) -> int:
        """What the agents published, from their State sequence numbers."""
        return int(sum(st.seq + 1 + self.seq_offset.get(i, 0) for i, st in self.last_state.items()))


EMPTY_SUMMARY = {"converged": False, "time_to_converge": None, "bearing_error": None, "distance_error": None,
                 "cost": None, "shape_error": None, "scale_initial": None, "scale_final": None,
                 "centroid_drift": None, "steps": 0}


def core_summary(core: MonitorCore, feed: StateFeed) -> dict[str, Any]:
    """The summary keys computed from the monitor alone: simulate's (over the rows), link
    figures, State counts. (The rehearsal adds its processes' figures.)"""
    out: dict[str, Any] = summarize_rows(core) if core.rows else dict(EMPTY_SUMMARY)
    lf = core.link()
    out.update(lf.as_dict())
    out["payloads_rejected"] += feed.rejected
    out["states_received"] = feed.states_seen
    out["states_used"] = lf.states_received
    out["states_published"] = feed.states_published()
    out["loop_period_p50_ms"] = lf.loop_period_p50_ms if math.isfinite(lf.loop_period_p50_ms) else None
    out["failsafe_by_agent"] = [int(x) for x in core.failsafe_by_agent]
    return out


def reporting_gaps(rows: list[MetricsRow], n: int) -> list[dict[str, float]]:
    """Maximal runs of grid rows with n_reporting < n: [{t_start, t_end, n_reporting_min}] (sim s)."""
    gaps: list[dict[str, float]] = []
    cur = None
    for r in rows:
        if r.n_reporting < n:
            if cur is None:
                cur = {"t_start": r.t_sim, "t_end": r.t_sim, "n_reporting_min": r.n_reporting}
            cur["t_end"] = r.t_sim
            cur["n_reporting_min"] = min(cur["n_reporting_min"], r.n_reporting)
        elif cur is not None:
            gaps.append(cur)
            cur = None
    if cur is not None:
        gaps.append(cur)
    return [{k: (round(v, 6) if isinstance(v, float) else v) for k, v in g.items()} for g in gaps]


class MonitorInputs:
    """A monitor's handling of the decoded bus messages (see the module docstring), whatever
    session they came from. Subclasses send each row's payload (`_send_row`) and may see every
    State the core took (`_on_state`) and the first row (`_on_first_row`)."""

    def __init__(self, core: MonitorCore):
        self.core = core
        self.feed = StateFeed(core)
        self.events: list[S.Event] = []
        self.t_sim_clock = -math.inf  # the newest sim time of the Clock (the SITL's or the sensors')
        self._clock_gate = TimeGate(core.time_gate.max_jump_s, confirm=3, sources=False)
        self.t_first_row: float | None = None
        self.metrics_published = 0

    def handle(self, msg, key: str) -> None:
        """One decoded State (-> the core; its completed rows published), Event or Clock."""
        if isinstance(msg, S.State):
            rows = self.feed.on_state(msg, key)
            if rows is None:  # on another agent's key: counted
                return
            self._on_state(msg)
            for row in rows:
                self._publish_row(row)
        elif isinstance(msg, S.Event):
            self.events.append(msg)
            self.core.on_event(msg.level)
        elif isinstance(msg, S.Clock):
            if self._clock_gate.check(msg.t_sim) != JUMP:
                self.t_sim_clock = max(self.t_sim_clock, msg.t_sim)

    def _on_state(self, msg: S.State) -> None:
        pass

    def _on_first_row(self) -> None:
        pass

    def _send_row(self, payload: bytes) -> None:
        raise NotImplementedError

    def _publish_row(self, row: MetricsRow) -> None:
        if self.t_first_row is None:
            self.t_first_row = row.t_sim
            self._on_first_row()
        self._send_row(metrics_message(row, self.metrics_published).encode())
        self.metrics_published += 1

    def event_time(self) -> float:
        """The sim time stamped on the monitor's own Events (NaN before the first Clock)."""
        return self.t_sim_clock if math.isfinite(self.t_sim_clock) else math.nan

    def sim_elapsed(self) -> float:
        """Sim seconds flown since the first row (0 before it); a time jump the grid skipped over
        does not count."""
        if self.t_first_row is None or not self.core.rows:
            return 0.0
        return self.core.rows[-1].t_sim - self.t_first_row - self.core.skipped_s

    def monitor_summary(self) -> dict[str, Any]:
        """core_summary and the keys every monitor adds: frame, start, duration, rows, time jumps."""
        out = core_summary(self.core, self.feed)
        out["metrics_mode"] = self.core.mode
        out["t_control_start"] = self.t_first_row
        out["sim_duration"] = round(self.sim_elapsed(), 6)
        out["metrics_published"] = self.metrics_published
        out["time_jumps"] = self.core.time_jumps + self._clock_gate.jumps  # timestamps dropped as jumps
        out["time_jumps_adopted"] = len(self.core.jumps)
        return out


class BusMonitor(MonitorInputs):
    """MonitorCore + StateFeed on a bus session (see the module docstring). Context manager."""

    def __init__(self, session, run_id: str, scenario, grid_dt: float = 0.1, mode: str = "se3"):
        from swarm_bridge.bus.offloop import ReliableSender
        from swarm_bridge.bus.session import BusSubscriber, LivelinessWatcher, declare_publisher

        self.session = session
        self.run_id = keys.check_run_id(run_id)
        self.scenario = scenario
        self.n = int(scenario.n)
        super().__init__(MonitorCore(scenario, grid_dt=grid_dt, mode=mode, quorum=scenario.mission.quorum))
        self.peer_lost: list[tuple[int, float]] = []  # (agent, sim time) token disappeared
        self.peer_joined: list[tuple[int, float]] = []  # (agent, sim time) token back after a loss
        self._ever_alive: set[int] = set()
        self._left_cleanly: set[int] = set()  # tokens gone after a STOPPING State (a stop, not a loss)
        self._pending_live: list[tuple[str, str]] = []
        self._subs: list = []
        self._reliable = ReliableSender("monitor-metrics")
        self._watch = None
        try:
            for key in (keys.all_agents(run_id, "state"), keys.all_agents(run_id, "event"),
                        keys.source_event(run_id, "*"), keys.clock(run_id)):
                self._subs.append(BusSubscriber(session, key, n=self.n, pull=True))
            self._pub_metrics = declare_publisher(session, keys.metrics(run_id))
            self._pub_event = declare_publisher(session, keys.source_event(run_id, "monitor"))
            self._watch = LivelinessWatcher(session, keys.alive_all(run_id),
                                            on_put=lambda k: self._pending_live.append(("put", k)),
                                            on_delete=lambda k: self._pending_live.append(("delete", k)))
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------ input

    def pump(self) -> int:
        """Decode what arrived, feed the core, publish completed rows; -> messages handled."""
        handled = 0
        for sub in self._subs:
            for msg, key in sub.poll():
                handled += 1
                self.handle(msg, key)
        self._liveliness()
        return handled

    def _liveliness(self) -> None:
        while self._pending_live:
            kind, key = self._pending_live.pop(0)
            i = keys.agent_from_key(key) if "/alive/agent/" in key else None
            if i is None:
                continue
            t = self.event_time()
            if kind == "put":
                self._left_cleanly.discard(i)
                if i in self._ever_alive and any(a == i for a, _ in self.peer_lost):
                    self.peer_joined.append((i, t))
                    self.emit(S.Level.INFO, S.EventCode.PEER_JOINED, f"agent {i} is back on the bus")
                self._ever_alive.add(i)
            elif self._stopped_cleanly(i):
                self._left_cleanly.add(i)
            else:
                self.peer_lost.append((i, t))
                self.emit(S.Level.WARNING, S.EventCode.PEER_LOST, f"agent {i} left the bus (liveliness token gone)")

    def _stopped_cleanly(self, i: int) -> bool:
        """Agent i announced its stop (its last State has STOPPING): it left, it was not lost."""
        st = self.feed.last_state.get(i)
        return st is not None and bool(st.flags & S.STATE_STOPPING)

    def _send_row(self, payload: bytes) -> None:
        self._reliable.put(self._pub_metrics, payload)

    def emit(self, level: int, code: int, text: str) -> None:
        """An Event from the monitor (source SOURCE_REHEARSAL) on sb/<run>/event/monitor."""
        self._reliable.put(self._pub_event, S.Event(S.SOURCE_REHEARSAL, self.event_time(), int(level), int(code), text,
                                                    time.time()).encode())

    # ------------------------------------------------------------ output

    @property
    def agents_alive(self) -> set[int]:
        if self._watch is None:
            return set()
        return {keys.agent_from_key(k) for k in set(self._watch.alive) if "/alive/agent/" in k}

    def summary(self) -> dict[str, Any]:
        out = self.monitor_summary()
        out["scenario"] = self.scenario.name
        out["n"] = self.n
        out["law"] = self.scenario.control.law
        out["reporting_gaps"] = reporting_gaps(self.core.rows, self.n)
        out["peer_lost_events"] = len(self.peer_lost)
        out["peer_joined_events"] = len(self.peer_joined)
        gone = set(range(self.n)) - self.agents_alive - self._left_cleanly
        out["agents_lost"] = sorted(gone) if self._ever_alive else []
        out["agents_stopped"] = sorted(self._left_cleanly)
        return out

    def close(self, flush_s: float = 2.0) -> None:
        """Publish what is queued (up to flush_s), then undeclare everything. Idempotent."""
        if self._reliable is not None:
            self._reliable.close(timeout=flush_s)
        if self._watch is not None:
            self._watch.close()
            self._watch = None
        for s in self._subs:
            s.close()
        self._subs.clear()

    def __enter__(self) -> "BusMonitor":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
