"""The rehearsal's monitor: formation metrics on a fixed sim-time grid, link figures, the live table.

Inputs are the agents' State messages (poses as their autopilots report them, counters, loop
latency, flags) and Event messages. `MonitorCore` is pure: feed it states with `on_state`, it
returns the grid rows that became complete, computed with `controllers.metrics` from the latest
state of every agent at or before each grid time t_k = k * grid_dt (sim seconds). The runtime
(`swarm_bridge.rehearsal`) publishes every row as a Metrics message on `sb/<run>/metrics`, so
`controllers.metrics.summarize` over exactly the published series is the rehearsal's summary, and
the recorder/review can reproduce it from the .rrd.

Grid rule (deterministic given the states): row k is emitted once every member has a state with
t_sim >= t_k, or once the newest t_sim seen passes t_k + wait_s (an agent that stopped reporting,
e.g. killed, then contributes its last pose and is not counted in n_reporting, which counts
samples at most fresh_s older than t_k). Members are the agents that have reported and are not
excluded. Rows start at the first grid time at which `quorum` members (default all n) have
reported.

Excluded agents (`exclude(i)`: a whole flight's vehicle that failed or was lost) leave the
formation: from then on each row is evaluated on the sub-formation of the members alone (the
bearing and distance edges between members, their targets), so a flight's convergence is judged
on the vehicles that fly it. An agent that reports later than the quorum joins the rows from its
first state on.

Time jumps (`swarm_bridge.bus.timegate`): a State more than `max_jump_s` ahead of the newest
accepted sim time is dropped and counted (`time_jumps`), unless States of 3 distinct agents
confirm the new time (the whole swarm's clock jumped): then the grid skips to it (`skipped_s`,
`jumps`) instead of emitting a row for every grid time in between. So each State costs at most
(max_jump_s + wait_s) / grid_dt rows, whatever its timestamp.

Link figures: counters are summed over agents, with a per-agent offset so a restarted agent
(whose counters restart at 0) does not lower the totals. Failsafe events are the rising edges of
the failsafe flags in State (STALE, HEARTBEAT_LOST, MIN_SEPARATION, GEOFENCE; HOLD is their
consequence and is also set while stopping, so it is not counted), from each agent's second state
on (the flags of an agent's first state are its start-up condition, e.g. STALE before the first
measurement); Events of level >= warning are counted separately. Latency percentiles are over
every State's loop latency (setpoint send wall time - publish wall time of the newest camera
message used), in ms.
"""

from __future__ import annotations

import math
from array import array
from collections import deque
from typing import Iterable

import numpy as np

from controllers import metrics as M
from controllers.so3 import quat_wxyz_to_matrix
from swarm_bridge.bus.timegate import ADOPTED, JUMP, TimeGate

from .live_table import LiveTable
from .monitor_samples import (  # noqa: F401  (the samples, rows and conversions: importable from here)
    _IN_CONTROL_MASK, FAILSAFE_FLAGS, FLAG_NAMES, FLAGS, LINK_COUNTERS, AgentSample, LinkFigures, MetricsFn, MetricsRow,
    _percentiles_ms, bearing_targets_for, default_metrics_fn, level_attitudes, metrics_message,
    per_agent_bearing_error, sample_from_state, sub_formation)

__all__ = [
    "AgentSample",
    "MetricsRow",
    "LinkFigures",
    "MonitorCore",
    "LiveTable",
    "FAILSAFE_FLAGS",
    "FLAG_NAMES",
]


# the agent's own way out of OFFBOARD / GUIDED: a flight's landing, or the stop at a run's end
_OWN_EXIT = FLAGS["LANDING"] | FLAGS["LANDED"] | FLAGS["STOPPING"]


def _left_offboard_armed(flags_before: int, flags_now: int) -> bool:
    """A State pair where the vehicle left OFFBOARD / GUIDED and stayed armed, not because its
    agent landed it or stopped."""
    both = flags_before & flags_now
    return (bool(flags_before & FLAGS["OFFBOARD"]) and not flags_now & FLAGS["OFFBOARD"] and bool(both & FLAGS["ARMED"])
            and not flags_now & _OWN_EXIT)


class MonitorCore:
    """Pure grid sampler and link accounting. No I/O, no clocks: everything comes in as samples."""

    def __init__(self, scenario, grid_dt: float = 0.1, wait_s: float = 0.5, fresh_s: float = 0.25,
                 metrics_fn: MetricsFn | None = None, history_s: float = 3.0, mode: str = "se3",
                 max_jump_s: float = 30.0, quorum: int | None = None):
        self.scenario = scenario
        self.n = int(scenario.n)
        self.quorum = self.n if quorum is None else max(1, min(int(quorum), self.n))
        self.excluded = np.zeros(self.n, dtype=bool)
        self._sub_cache: dict[tuple, tuple] = {}
        self.grid_dt = float(grid_dt)
        self.wait_s = float(wait_s)
        self.fresh_s = float(fresh_s)
        if mode not in ("se3", "r3s1"):
            raise ValueError(f"mode must be se3 or r3s1, got {mode!r}")
        self.mode = mode
        self.metrics_fn = metrics_fn if metrics_fn is not None else default_metrics_fn(scenario, mode)
        self.history_s = float(history_s)
        self._be = np.asarray(scenario.bearing_edges)
        self._bt = bearing_targets_for(scenario, mode)
        self._hist: list[deque[AgentSample]] = [deque() for _ in range(self.n)]
        self._ever = np.zeros(self.n, dtype=bool)
        self._latest_t = np.full(self.n, -math.inf)  # newest t_sim per agent
        self._k_next: int | None = None  # next grid index to emit
        self.t_newest = -math.inf
        self.rows: list[MetricsRow] = []
        # link accounting
        self._last_counters = [[0] * len(LINK_COUNTERS) for _ in range(self.n)]
        self._offset = [[0] * len(LINK_COUNTERS) for _ in range(self.n)]
        self._last_flags = [0] * self.n
        self._first_state = [True] * self.n
        self._failsafe_mask = sum(FLAGS[f] for f in FAILSAFE_FLAGS)
        self.failsafe_events = 0
        self.failsafe_by_agent = np.zeros(self.n, dtype=np.int64)
        self.offboard_exits = 0
        self.event_warnings = 0
        self.latencies_s = array("d")  # compact: one State each, for the whole run
        # steady state begins once every agent has reported a State in control (OFFBOARD, not HOLD):
        # the start-up transient (imports, first fills, mode switches) is reported apart
        self._in_control = np.zeros(self.n, dtype=bool)
        self.steady = False
        self.n_startup_latencies = 0
        self.periods_s = array("d")
        self.states_received = 0
        self.states_rejected = 0
        self.nonfinite_setpoints = 0
        self.last_wall_seen = np.full(self.n, -math.inf)
        self.time_gate = TimeGate(max_jump_s, confirm=min(3, self.n), sources=True)
        self.skipped_s = 0.0  # grid time skipped over adopted jumps (no rows there)
        self.jumps: list[tuple[float, float]] = []  # (from, to) sim times of adopted jumps

    @property
    def time_jumps(self) -> int:
        """States dropped because their sim time leapt ahead (see the module docstring)."""
        return self.time_gate.jumps

    # ------------------------------------------------------------ input

    def on_state(self, s: AgentSample, wall: float | None = None) -> list[MetricsRow]:
        """Take one State sample; return the grid rows it completed (possibly none)."""
        i = int(s.agent)
        if not (0 <= i < self.n) or not all(map(math.isfinite, s.p_ned)) or not s.attitude_finite():
            self.states_rejected += 1
            return []
        gate = self.time_gate.check(float(s.t_sim), source=i)
        if gate == JUMP:
            return []
        if gate == ADOPTED:
            self._skip_to(float(s.t_sim))
        self.states_received += 1
        if wall is not None:
            self.last_wall_seen[i] = wall
        h = self._hist[i]
        if h and s.t_sim < h[-1].t_sim - 1e-9:
            # a restarted agent or SITL clock reset: keep only what is consistent (monotone per agent)
            h.clear()
        h.append(s)
        while len(h) > 2 and h[1].t_sim < s.t_sim - self.history_s:
            h.popleft()
        self._ever[i] = True
        self._latest_t[i] = s.t_sim
        self.t_newest = max(self.t_newest, s.t_sim)
        self._account(i, s)
        if self._k_next is not None:  # fast path: nothing can complete before the pending grid time
            t_k = self._k_next * self.grid_dt
            if s.t_sim < t_k - 1e-9 and self.t_newest < t_k + self.wait_s:
                return []
        return self._emit_ready()

    def _skip_to(self, t: float) -> None:
        """The swarm's clock jumped to t: the grid goes on from t (the gap has no rows)."""
        self.jumps.append(self.time_gate.last_jump)
        if self._k_next is not None:
            k_new = int(math.ceil(t / self.grid_dt - 1e-9))
            if k_new > self._k_next:
                self.skipped_s += (k_new - self._k_next) * self.grid_dt
                self._k_next = k_new

    def exclude(self, i: int) -> bool:
        """Agent i leaves the formation (failed, lost): rows from now on are evaluated without it.
        -> True if it was not excluded before."""
        if not 0 <= i < self.n or self.excluded[i]:
            return False
        self.excluded[i] = True
        if not self.steady:
            self.steady = bool((self._in_control | self.excluded).all())
        return True

    def members(self) -> np.ndarray:
        """Agents in the formation: reported at least once and not excluded. (n,) bool"""
        return self._ever & ~self.excluded

    def on_event(self, level: int, warning_level: int = 30) -> None:
        """Count an Event at `level` (logging levels: 30 warning, 40 error)."""
        if level >= warning_level:
            self.event_warnings += 1

    def _account(self, i: int, s: AgentSample) -> None:
        c = [int(getattr(s, name)) for name in LINK_COUNTERS]
        last, off = self._last_counters[i], self._offset[i]
        for k in range(len(c)):
            if c[k] < last[k]:  # counter went backwards: a new incarnation of the agent
                off[k] += last[k]
        self._last_counters[i] = c
        first = self._first_state[i]
        self._first_state[i] = False
        rising = int(s.flags) & ~int(self._last_flags[i]) & self._failsafe_mask
        if rising and not first:
            k = bin(rising).count("1")
            self.failsafe_events += k
            self.failsafe_by_agent[i] += k
        if not first and _left_offboard_armed(self._last_flags[i], int(s.flags)):
            self.offboard_exits += 1
        self._last_flags[i] = int(s.flags)
        if not self.steady and (int(s.flags) & _IN_CONTROL_MASK) == FLAGS["OFFBOARD"]:
            self._in_control[i] = True
            self.steady = bool((self._in_control | self.excluded).all())
        if math.isfinite(s.latency_s):
            self.latencies_s.append(float(s.latency_s))
            if not self.steady:
                self.n_startup_latencies = len(self.latencies_s)
        if math.isfinite(s.loop_period_s):
            self.periods_s.append(float(s.loop_period_s))
        if not s.setpoint_finite:
            self.nonfinite_setpoints += 1

    # ------------------------------------------------------------ grid

    def _sample_at(self, i: int, t: float) -> AgentSample | None:
        """Agent i's latest sample with t_sim <= t (+ tiny slack), else its oldest kept one."""
        h = self._hist[i]
        best = None
        for s in reversed(h):
            if s.t_sim <= t + 1e-9:
                best = s
                break
        return best

    def _emit_ready(self) -> list[MetricsRow]:
        out: list[MetricsRow] = []
        members = self.members()
        if not members.any():
            return out
        if self._k_next is None:
            # the quorum among the agents not excluded (a failed one cannot hold the rows back)
            if members.sum() < min(self.quorum, int((~self.excluded).sum())):
                return out
            # first grid time at which every member has a sample at or before it
            t_first = max(self._hist[i][0].t_sim for i in np.flatnonzero(members))
            self._k_next = int(math.ceil(t_first / self.grid_dt - 1e-9))
        while True:
            t_k = self._k_next * self.grid_dt
            all_past = bool(self._latest_t[members].min() >= t_k - 1e-9)
            timed_out = self.t_newest >= t_k + self.wait_s
            if not (all_past or timed_out):
                break
            row = self._row(t_k)
            if row is not None:
                out.append(row)
                self.rows.append(row)
            self._k_next += 1
        return out

    def _row(self, t_k: float) -> MetricsRow | None:
        if not self.excluded.any() and self._ever.all():
            samples = [self._sample_at(i, t_k) for i in range(self.n)]
            if any(s is None for s in samples):
                return None
            return self._evaluate(t_k, samples, None)
        # a sub-formation: the members with a sample at t_k (a late joiner counts from its first)
        idx, samples = [], []
        for i in np.flatnonzero(self.members()).tolist():
            s = self._sample_at(i, t_k)
            if s is not None:
                idx.append(i)
                samples.append(s)
        if len(idx) < 2:
            return None
        return self._evaluate(t_k, samples, np.array(idx))

    def _evaluate(self, t_k: float, samples: list[AgentSample], idx: np.ndarray | None) -> MetricsRow | None:
        """The row of `samples`, one per agent of idx (None: all n agents in order)."""
        p = np.stack([s.p_ned for s in samples])
        fresh = [s for s in samples if s.R_ned_body is None]
        if fresh:  # one vectorized conversion for every quaternion not converted yet (cached per sample)
            Rs = quat_wxyz_to_matrix(np.array([s.q_ned_body for s in fresh], dtype=float).reshape(-1, 4))
            for s, R_s in zip(fresh, Rs):
                s.R_ned_body = R_s
        R = np.stack([s.R_ned_body for s in samples])
        # reporting: a sample within fresh_s of t_k (an agent that stopped keeps its last pose)
        n_rep = int(sum(1 for s in samples if s.t_sim >= t_k - self.fresh_s))
        R_err = level_attitudes(R) if self.mode == "r3s1" else R
        if idx is None:
            m = self.metrics_fn(p, R)
            e_i = per_agent_bearing_error(p, R_err, self._be, self._bt, self.n)
            worst = int(np.argmax(e_i)) if len(self._be) else -1
        else:
            key = tuple(idx.tolist())
            sub = self._sub_cache.get(key)
            if sub is None:
                sub = self._sub_cache[key] = sub_formation(self.scenario, idx, self.mode)
            be, bt, de, dt, p_t = sub
            if not len(be) and not len(de):
                return None
            m = M.evaluate(p, R_err, be, bt, de, dt, p_t)
            e_i = per_agent_bearing_error(p, R_err, be, bt, len(idx))
            worst = int(idx[int(np.argmax(e_i))]) if len(be) else -1
        return MetricsRow(
            t_sim=float(t_k), bearing_error=float(m["bearing_error"]), distance_error=float(m["distance_error"]),
            cost=float(m["cost"]), shape_error=float(m["shape_error"]), scale=float(m["scale"]),
            centroid=np.asarray(m["centroid"], dtype=float).reshape(3), n_reporting=n_rep,
            worst_agent=worst,
        )

    # ------------------------------------------------------------ outputs

    def latest(self) -> list[AgentSample | None]:
        return [h[-1] if h else None for h in self._hist]

    def link(self) -> LinkFigures:
        tot = np.asarray(self._offset, dtype=np.int64).sum(axis=0) + np.asarray(self._last_counters, dtype=np.int64).sum(axis=0)
        lat = np.asarray(self.latencies_s)
        per = np.asarray(self.periods_s)
        k = self.n_startup_latencies
        steady_p50, steady_p99 = _percentiles_ms(lat[k:])
        startup_p50, startup_p99 = _percentiles_ms(lat[:k])
        return LinkFigures(
            **{name: int(x) for name, x in zip(LINK_COUNTERS, tot)}, failsafe_events=int(self.failsafe_events),
            offboard_exits=self.offboard_exits, event_warnings=self.event_warnings,
            latency_p50_ms=float(np.percentile(lat, 50) * 1e3) if lat.size else math.nan,
            latency_p99_ms=float(np.percentile(lat, 99) * 1e3) if lat.size else math.nan,
            latency_steady_p50_ms=steady_p50, latency_steady_p99_ms=steady_p99,
            latency_startup_p50_ms=startup_p50, latency_startup_p99_ms=startup_p99,
            loop_period_p50_ms=float(np.percentile(per, 50) * 1e3) if per.size else math.nan,
            states_received=self.states_received, states_rejected=self.states_rejected,
        )

    def series(self) -> dict[str, np.ndarray]:
        """The published series as arrays (t, bearing_error, distance_error, cost, shape_error, scale, centroid (T,3))."""
        r = self.rows
        return {
            "t": np.array([x.t_sim for x in r]),
            "bearing_error": np.array([x.bearing_error for x in r]),
            "distance_error": np.array([x.distance_error for x in r]),
            "cost": np.array([x.cost for x in r]),
            "shape_error": np.array([x.shape_error for x in r]),
            "scale": np.array([x.scale for x in r]),
            "centroid": np.array([x.centroid for x in r]).reshape(-1, 3),
        }


def samples_from(items: Iterable[AgentSample], core: MonitorCore) -> list[MetricsRow]:
    """Feed many samples; return every row they completed (tests, offline replays)."""
    out: list[MetricsRow] = []
    for s in items:
        out.extend(core.on_state(s))
    return out


def converged_for(rows: list[MetricsRow], tolerance: float, n: int, max_gap_s: float = math.inf) -> float:
    """Sim seconds the newest rows have been converged without a break: 0.0 unless the last row is.

    A row counts when its bearing error is below `tolerance` and all `n` agents report in it (a
    silent agent's frozen pose is not a converged formation). Walks back over the current streak;
    two rows more than `max_gap_s` apart (a skipped time jump) break it.
    """
    k = len(rows)
    while k > 0 and rows[k - 1].bearing_error < tolerance and rows[k - 1].n_reporting >= n:
        if k < len(rows) and rows[k].t_sim - rows[k - 1].t_sim > max_gap_s:
            break
        k -= 1
    return 0.0 if k == len(rows) else float(rows[-1].t_sim - rows[k].t_sim)


def summarize_rows(core: MonitorCore, tolerance: float | None = None) -> dict:
    """controllers.metrics.summarize over exactly the rows the monitor emitted (= published)."""
    ser = core.series()
    if len(ser["t"]) == 0:
        raise ValueError("no metrics rows: no agent state was received on a full grid point")
    tol = core.scenario.sim.tolerance if tolerance is None else tolerance
    return M.summarize(ser["t"], ser["bearing_error"], ser["distance_error"], ser["cost"], ser["shape_error"],
                       ser["scale"], ser["centroid"], tolerance=tol)
