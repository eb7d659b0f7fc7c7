"""The rehearsal's own bus I/O and monitor: events it emits, the State feed it pumps into the
monitor and live table, the Metrics rows it publishes, waiting, and the summary.
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable

from swarm_bridge.bus import schema as S
from swarm_bridge.bus.timegate import JUMP
from swarm_bridge.monitor import metrics_message, summarize_rows

from .rehearsal_children import parse_sitl_stats, sitl_figures


class RehearsalMonitoring:
    """The monitoring half of `Rehearsal` (a mixin: it reads the hub, the feed and the monitor
    `Rehearsal.__init__` / `_open_hub` set up).
    """

    # ------------------------------------------------------------ bus I/O

    def emit(self, level: int, code: int, text: str) -> None:
        """Publish a rehearsal Event (source -2)."""
        if self._pub_event is None:
            return
        t = self.t_sim_clock if math.isfinite(self.t_sim_clock) else math.nan
        try:
            self._pub_event.put(S.Event(S.SOURCE_REHEARSAL, t, int(level), int(code), text, time.time()).encode())
        except Exception:
            pass

    def publish_raw(self, key: str, payload: bytes) -> None:
        """Put raw bytes on the bus through the hub (fault injection in tests)."""
        self.hub.put(key, payload)

    def pump(self, timeout: float = 0.0) -> int:
        """Decode what arrived, feed the monitor, publish completed rows; returns messages handled."""
        if timeout > 0:
            time.sleep(timeout)
        handled = 0
        for sub in self._subs:
            for msg, key in sub.poll():
                handled += 1
                self._handle(msg, key)
        if self.table is not None:
            self.table.maybe_render(self.core, self.t_sim_clock)
        return handled

    def _handle(self, msg, key: str) -> None:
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

    @property
    def states_seen(self) -> int:
        return self.feed.states_seen

    @property
    def rejected_at_monitor(self) -> int:
        """States decoded at the hub but inconsistent (on another agent's key)."""
        return self.feed.rejected

    @property
    def payloads_rejected_at_hub(self) -> int:
        """Malformed payloads the hub's subscribers and the monitor dropped (counted, never raised)."""
        return self.rejected_at_monitor + self._rejected_by_subs + sum(s.rejected for s in self._subs)

    def _publish_row(self, row) -> None:
        if self.t_first_row is None:
            self.t_first_row = row.t_sim
            self.wall_control_start = time.monotonic()
        try:
            self._pub_metrics.put(metrics_message(row, self.metrics_published).encode())
        except Exception:
            pass
        self.metrics_published += 1

    def wait_until(self, predicate: Callable[[], bool], timeout: float, poll: float = 0.01,
                   watch: tuple[str, ...] = ("sitl",)) -> bool:
        """Pump the monitor until predicate() or `timeout` wall seconds; raise if a watched child died."""
        deadline = time.monotonic() + timeout
        while True:
            self.pump(0.0)
            if predicate():
                return True
            if self.stop_event.is_set() or time.monotonic() >= deadline:
                return False
            if watch:
                self.sup.check(watch)
            time.sleep(poll)

    def sim_elapsed(self) -> float:
        """Sim seconds flown since the first monitor row (0 before it); a time jump the monitor
        skipped over does not count."""
        if self.t_first_row is None or not self.core.rows:
            return 0.0
        return self.core.rows[-1].t_sim - self.t_first_row - self.core.skipped_s

    # ------------------------------------------------------------ results

    def sitl_stats(self) -> dict[str, Any] | None:
        if self.sup is None:
            return None
        try:
            return parse_sitl_stats(self.sup.get("sitl").log_path)
        except KeyError:
            return None

    def summary(self) -> dict[str, Any]:
        """simulate's keys (over the published metrics series) + link figures + recorder counts."""
        out: dict[str, Any]
        if self.core.rows:
            out = summarize_rows(self.core)
        else:
            out = {"converged": False, "time_to_converge": None, "bearing_error": None, "distance_error": None,
                   "cost": None, "shape_error": None, "scale_initial": None, "scale_final": None,
                   "centroid_drift": None, "steps": 0}
        lf = self.core.link()
        out["wall_time_s"] = round(time.monotonic() - self.wall_start, 3)
        out.update(lf.as_dict())
        out["payloads_rejected"] += self.payloads_rejected_at_hub
        out["scenario"] = self.scenario.name
        out["n"] = self.scenario.n
        out["law"] = self.scenario.control.law
        out["autopilot"] = self.cfg.autopilot
        out["airframe"] = self.cfg.airframe
        out["metrics_mode"] = self.metrics_mode
        out["speedup"] = self.cfg.speedup
        out["t_control_start"] = self.t_first_row
        out["sim_duration"] = round(self.sim_elapsed(), 6)
        out["ended_converged"] = self.ended_converged
        out["metrics_published"] = self.metrics_published
        out["agent_restarts"] = self.agent_restarts
        out["vehicle_params"] = dict(self.params_set)
        out["states_received"] = self.states_seen
        out["states_used"] = lf.states_received
        out["time_jumps"] = self.core.time_jumps + self._clock_gate.jumps  # timestamps dropped as jumps
        out["time_jumps_adopted"] = len(self.core.jumps)
        # what the agents published, from their State sequence numbers (seq counts from 0 per process)
        out["states_published"] = self.feed.states_published()
        out["loop_period_p50_ms"] = lf.loop_period_p50_ms if math.isfinite(lf.loop_period_p50_ms) else None
        out["failsafe_by_agent"] = [int(x) for x in self.core.failsafe_by_agent]
        if self.recorder_counts is not None:
            out.update({f"recorder_{k}": v for k, v in self.recorder_counts.items()})
        out.update(sitl_figures(self.sitl_stats()))
        if self.cfg.record:
            out["rrd"] = str(self.rrd_path)
        out["run_dir"] = str(self.run_dir)
        out["exit_codes"] = dict(self.stopped_codes)
        out["dead_agents"] = {k: self.dead_agents[k] for k in sorted(self.dead_agents)}
        out["agent_loss_allowed"] = bool(self.scenario.sim.allow_agent_loss)
        out["interrupted"] = self.interrupted
        if self.error:
            out["error"] = self.error.splitlines()[0]
            out["converged"] = False
        return out
