"""What the rehearsal's hub hears, measured: `RehearsalMonitor` decodes the States, Events and
Clocks the hub's subscriptions queued, feeds the monitor (MonitorCore) and the live table,
publishes every completed Metrics row on `sb/<run>/metrics`, and gives the summary's monitor keys.
"""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Any

from controllers.scenario import Scenario
from swarm_bridge.bus import schema as S
from swarm_bridge.bus.timegate import JUMP, TimeGate
from swarm_bridge.monitor import LiveTable, MonitorCore, metrics_message
from swarm_bridge.monitor_node import StateFeed, core_summary

from .rehearsal_config import RehearsalConfig
from .rehearsal_hub import Hub


class RehearsalMonitor:
    """The monitor of one rehearsal, fed by `hub` (see the module docstring).

    mode: the metrics' frame ("r3s1" for multirotors: level-frame bearings; "se3")."""

    def __init__(self, scenario: Scenario, cfg: RehearsalConfig, hub: Hub, mode: str):
        self.hub = hub
        self.mode = mode
        self.core = MonitorCore(scenario, grid_dt=cfg.grid_dt, mode=mode, quorum=scenario.mission.quorum)
        self.table = LiveTable(cfg.table_stream, period_s=cfg.table_period_s) if cfg.table_stream is not None else None
        self.feed = StateFeed(self.core)  # States decoded at the hub (the monitor may skip pose-less ones)
        self.last_state: dict[int, S.State] = self.feed.last_state
        self.events: list[S.Event] = []
        # (receipt wall time, agent, setpoints_sent, t_sim) and (state t_wall, loop_latency) per State
        # (benches only: cfg.keep_state_log; else empty, so the hub's memory stays flat over long runs)
        keep = 2_000_000 if cfg.keep_state_log else 0
        self.state_log: deque = deque(maxlen=keep)
        self.all_states: deque = deque(maxlen=keep)
        self.metrics_published = 0
        self.t_first_row: float | None = None
        self.wall_control_start: float | None = None
        self.t_sim_clock = -math.inf  # the newest sim time of the SITL's Clock
        self._clock_gate = TimeGate(self.core.time_gate.max_jump_s, confirm=3, sources=False)

    def pump(self, timeout: float = 0.0) -> int:
        """Decode what arrived, feed the monitor, publish completed rows; returns messages handled."""
        if timeout > 0:
            time.sleep(timeout)
        handled = 0
        for msg, key in self.hub.poll():
            handled += 1
            self.handle(msg, key)
        if self.table is not None:
            self.table.maybe_render(self.core, self.t_sim_clock)
        return handled

    def handle(self, msg, key: str) -> None:
        """One decoded message from the hub's subscriptions: State -> monitor, Event, Clock."""
        if isinstance(msg, S.State):
            rows = self.feed.on_state(msg, key)
            if rows is None:  # on another agent's key: counted
                return
            self.state_log.append((time.time(), msg.agent, msg.setpoints_sent, msg.t_sim))
            self.all_states.append((msg.t_wall, msg.loop_latency))
            for row in rows:
                self._publish_row(row)
        elif isinstance(msg, S.Event):
            self.events.append(msg)
            self.core.on_event(msg.level)
        elif isinstance(msg, S.Clock):
            if self._clock_gate.check(msg.t_sim) != JUMP:
                self.t_sim_clock = max(self.t_sim_clock, msg.t_sim)

    def _publish_row(self, row) -> None:
        if self.t_first_row is None:
            self.t_first_row = row.t_sim
            self.wall_control_start = time.monotonic()
        self.hub.publish_metrics(metrics_message(row, self.metrics_published).encode())
        self.metrics_published += 1

    def event_time(self) -> float:
        """The sim time stamped on the rehearsal's own Events (NaN before the first Clock)."""
        return self.t_sim_clock if math.isfinite(self.t_sim_clock) else math.nan

    def sim_elapsed(self) -> float:
        """Sim seconds flown since the first monitor row (0 before it); a time jump the monitor
        skipped over does not count."""
        if self.t_first_row is None or not self.core.rows:
            return 0.0
        return self.core.rows[-1].t_sim - self.t_first_row - self.core.skipped_s

    @property
    def states_seen(self) -> int:
        return self.feed.states_seen

    @property
    def rejected_at_monitor(self) -> int:
        """States decoded at the hub but inconsistent (on another agent's key)."""
        return self.feed.rejected

    def summary(self) -> dict[str, Any]:
        """simulate's keys over the published rows, link figures, State and time-jump counts."""
        out = core_summary(self.core, self.feed)
        out["payloads_rejected"] += self.hub.rejected  # + the monitor's own (core_summary)
        out["metrics_mode"] = self.mode
        out["t_control_start"] = self.t_first_row
        out["sim_duration"] = round(self.sim_elapsed(), 6)
        out["metrics_published"] = self.metrics_published
        out["time_jumps"] = self.core.time_jumps + self._clock_gate.jumps  # timestamps dropped as jumps
        out["time_jumps_adopted"] = len(self.core.jumps)
        return out
