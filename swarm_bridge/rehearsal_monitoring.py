"""What the rehearsal's hub hears, measured: `RehearsalMonitor` decodes the States, Events and
Clocks the hub's subscriptions queued, feeds the monitor (MonitorCore) and the live table,
publishes every completed Metrics row on `sb/<run>/metrics`, and gives the summary's monitor keys.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any

from controllers.scenario import Scenario
from swarm_bridge.bus import schema as S
from swarm_bridge.monitor import LiveTable, MonitorCore
from swarm_bridge.monitor_node import MonitorInputs

from .rehearsal_config import RehearsalConfig
from .rehearsal_hub import Hub


class RehearsalMonitor(MonitorInputs):
    """The monitor of one rehearsal, fed by `hub` (see the module docstring).

    mode: the metrics' frame ("r3s1" for multirotors: level-frame bearings; "se3")."""

    def __init__(self, scenario: Scenario, cfg: RehearsalConfig, hub: Hub, mode: str):
        super().__init__(MonitorCore(scenario, grid_dt=cfg.grid_dt, mode=mode, quorum=scenario.mission.quorum))
        self.hub = hub
        self.table = LiveTable(cfg.table_stream, period_s=cfg.table_period_s) if cfg.table_stream is not None else None
        self.last_state: dict[int, S.State] = self.feed.last_state
        # (receipt wall time, agent, setpoints_sent, t_sim) and (state t_wall, loop_latency) per State
        # (benches only: cfg.keep_state_log; else empty, so the hub's memory stays flat over long runs)
        keep = 2_000_000 if cfg.keep_state_log else 0
        self.state_log: deque = deque(maxlen=keep)
        self.all_states: deque = deque(maxlen=keep)
        self.wall_control_start: float | None = None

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

    def _on_state(self, msg: S.State) -> None:
        self.state_log.append((time.time(), msg.agent, msg.setpoints_sent, msg.t_sim))
        self.all_states.append((msg.t_wall, msg.loop_latency))

    def _on_first_row(self) -> None:
        self.wall_control_start = time.monotonic()

    def _send_row(self, payload: bytes) -> None:
        self.hub.publish_metrics(payload)

    @property
    def states_seen(self) -> int:
        return self.feed.states_seen

    @property
    def rejected_at_monitor(self) -> int:
        """States decoded at the hub but inconsistent (on another agent's key)."""
        return self.feed.rejected

    def summary(self) -> dict[str, Any]:
        """simulate's keys over the published rows, link figures, State and time-jump counts."""
        out = self.monitor_summary()
        out["payloads_rejected"] += self.hub.rejected  # + the monitor's own (core_summary)
        return out
