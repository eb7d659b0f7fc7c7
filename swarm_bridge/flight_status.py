"""How a whole flight went, from what the rehearsal's hub heard: `FlightStatus` (per vehicle:
failed, lost, landed, on the ground; per phase: the slowest vehicle's time; the ground-station
sensors' counters; the flight's summary keys) and the flight's exit code (`flight_exit_code`).

A vehicle fails (FLIGHT_FAILED: a command refused, a phase timeout, its estimate lost,
measurements stale too long) or is lost (its HEARTBEAT: HEARTBEAT_LOST, agent exit 3; its
autopilot process gone). Exit codes: 0 a clean flight; 3 completed with faults (the vehicles that
flew converged and every vehicle not lost is on the ground, disarmed, but a vehicle failed or was
lost or a failsafe fired); 1 the flight failed.
"""

from __future__ import annotations

import json
from typing import Any, Callable

import numpy as np

from swarm_bridge import procs
from swarm_bridge.bus import schema as S
from swarm_bridge.monitor import MonitorCore, summarize_rows

from .agent import EXIT_HEARTBEAT_LOST
from .flight import PHASES

EXIT_DEGRADED = 3  # the mission completed without some vehicles, or after a failsafe

_PHASE_OF_CODE = {int(getattr(S.EventCode, "PHASE_" + p.upper())): p for p in PHASES}
_OUT = (S.EventCode.FLIGHT_FAILED, S.EventCode.HEARTBEAT_LOST)
_SENSORS_COUNTERS = ("exposures", "measured", "stale", "extrapolated", "telemetry", "publish_errors", "rate_reasserts")


def phase_times(events: list[S.Event]) -> dict[str, float]:
    """Per phase, the slowest vehicle's wall seconds in it (from the PHASE_* events)."""
    starts: dict[int, list[tuple[float, str]]] = {}
    for e in events:
        p = _PHASE_OF_CODE.get(int(e.code))
        if p is not None and e.source >= 0:
            starts.setdefault(e.source, []).append((e.t_wall, p))
    out: dict[str, float] = {}
    for seq in starts.values():
        seq.sort()
        for (t0, p), (t1, _) in zip(seq, seq[1:]):
            out[p] = max(out.get(p, 0.0), round(t1 - t0, 3))
    return out


def sensors_counters(events: list[S.Event]) -> dict | None:
    """The ground-station sensors' newest counters (their periodic and final 'counters' Event)."""
    for e in reversed(events):
        if e.source == S.SOURCE_SENSORS and e.text.startswith("counters "):
            try:
                c = json.loads(e.text[len("counters "):])
            except ValueError:
                return None
            return {k: c[k] for k in _SENSORS_COUNTERS if k in c}
    return None


class FlightStatus:
    """n vehicles; events and last_state: the monitor's (read live); lost_processes(): vehicles
    whose autopilot process died."""

    def __init__(self, n: int, events: list[S.Event], last_state: dict[int, S.State],
                 lost_processes: Callable[[], set[int]]):
        self.n = n
        self.events = events
        self.last_state = last_state
        self.lost_processes = lost_processes

    def failed(self) -> set[int]:
        """Vehicles out of the mission: FLIGHT_FAILED or HEARTBEAT_LOST (an Event or their State),
        or their autopilot process gone."""
        out = {e.source for e in self.events if e.code in _OUT and e.source >= 0}
        out |= {i for i, st in self.last_state.items() if st.flags & (S.STATE_FLIGHT_FAILED | S.STATE_HEARTBEAT_LOST)}
        return out | self.lost_processes()

    def vehicles_lost(self) -> list[int]:
        """Vehicles whose HEARTBEAT was lost (their agent said so) or whose autopilot process died."""
        out = {e.source for e in self.events if e.code == S.EventCode.HEARTBEAT_LOST and e.source >= 0}
        out |= {i for i, st in self.last_state.items() if st.flags & S.STATE_HEARTBEAT_LOST}
        return sorted(out | self.lost_processes())

    def failure_text(self, i: int) -> str:
        texts = [e.text for e in self.events if e.source == i and e.code in _OUT]
        return f"vehicle {i}: {texts[0]}" if texts else f"vehicle {i}"

    def landed_vehicles(self) -> list[int]:
        """Vehicles whose last State is LANDED and disarmed."""
        return sorted(i for i, st in self.last_state.items()
                      if st.flags & S.STATE_LANDED and not st.flags & (S.STATE_ARMED | S.STATE_AIRBORNE))

    def on_ground(self) -> list[int]:
        """Vehicles whose last State (its autopilot still heard) says disarmed and not airborne."""
        return sorted(i for i, st in self.last_state.items()
                      if not st.flags & (S.STATE_ARMED | S.STATE_AIRBORNE | S.STATE_HEARTBEAT_LOST))

    def check_quorum(self, quorum: int) -> None:
        """procs.ChildError when fewer than `quorum` vehicles can still fly."""
        failed = self.failed()
        able = self.n - len(failed)
        if able < quorum:
            raise procs.ChildError(f"agent{min(failed)}", f"only {able} of {self.n} vehicles can fly "
                                   f"([mission] quorum {quorum}); failed: {self.failure_text(min(failed))}", "")

    def summary(self, core: MonitorCore, tolerance: float, error: str | None) -> dict[str, Any]:
        """The flight's summary keys: convergence against the mission's tolerance on the
        vehicles that fly the formation, who landed, failed, was lost, the phase times."""
        out: dict[str, Any] = {}
        if core.rows:
            conv = summarize_rows(core, tolerance=tolerance)
            out["converged"] = bool(conv["converged"]) and not error
            out["time_to_converge"] = conv["time_to_converge"]
            out["tolerance"] = tolerance
            out["bearing_error_initial"] = float(core.rows[0].bearing_error)  # at the formation's start
        out["landed"] = len(self.landed_vehicles()) == self.n
        out["landed_vehicles"] = self.landed_vehicles()
        out["on_ground"] = self.on_ground()
        out["flight_failed"] = sorted(self.failed())
        out["vehicles_lost"] = self.vehicles_lost()
        out["formation_vehicles"] = np.flatnonzero(core.members()).tolist()
        out["stale_ticks_by_agent"] = [int(self.last_state[i].stale) if i in self.last_state else 0
                                       for i in range(self.n)]
        sensors = sensors_counters(self.events)
        if sensors is not None:
            out["sensors"] = sensors
        out["phase_times_s"] = phase_times(self.events)
        return out


def fly_ok(summary: dict) -> bool:
    """The exit status of a whole flight: converged, landed, no failsafe, no failed vehicle."""
    return bool(summary.get("converged")) and bool(summary.get("landed")) and not summary.get("failsafe_events") \
        and not summary.get("flight_failed")


def flight_exit_code(summary: dict) -> int:
    """0 a clean flight (fly_ok); EXIT_DEGRADED (3) the mission completed with faults: the
    vehicles that flew the formation converged, every vehicle not lost is on the ground and
    disarmed, no rehearsal error and no agent died other than of a lost vehicle (exit 3), but a
    vehicle failed or was lost or a failsafe fired; 1 otherwise (the flight failed)."""
    if fly_ok(summary) and not summary.get("dead_agents"):
        return 0
    n = int(summary.get("n") or 0)
    lost = set(summary.get("vehicles_lost") or ())
    on_ground = set(summary.get("on_ground") or ())
    crashed = any(code != EXIT_HEARTBEAT_LOST for code in (summary.get("dead_agents") or {}).values())
    if summary.get("converged") and not summary.get("error") and not crashed \
            and on_ground | lost >= set(range(n)) and summary.get("formation_vehicles"):
        return EXIT_DEGRADED
    return 1
