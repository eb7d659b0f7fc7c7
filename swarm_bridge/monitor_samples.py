"""What the monitor reads and writes: `AgentSample` (one agent's State as the monitor needs it),
`MetricsRow` (one grid row), `LinkFigures`, the formation-metrics function, and the conversions
from / to the bus messages.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Callable

import numpy as np

from controllers import metrics as M
from controllers.laws import level_bearing_targets
from controllers.metrics import bearing_errors
from controllers.so3 import quat_wxyz_to_matrix, yaw_matrix, yaw_of
from swarm_bridge.bus import schema as S


# State flag bits are the bus schema's; failsafes are counted on their rising edges
FLAG_NAMES = tuple(S.STATE_FLAG_NAMES[b] for b in sorted(S.STATE_FLAG_NAMES))
FLAGS = {name: bit for bit, name in S.STATE_FLAG_NAMES.items()}
FAILSAFE_FLAGS = ("STALE", "HEARTBEAT_LOST", "MIN_SEPARATION", "GEOFENCE")
_IN_CONTROL_MASK = FLAGS["OFFBOARD"] | FLAGS["HOLD"]  # in control: OFFBOARD set, HOLD clear


@dataclass(slots=True, kw_only=True)
class LinkCounters:
    """An agent's link counters, cumulative since its process started (summed over agents in
    `LinkFigures`)."""

    setpoints_sent: int = 0
    payloads_rejected: int = 0
    measurements_dropped: int = 0
    stale_count: int = 0


LINK_COUNTERS = tuple(f.name for f in fields(LinkCounters))


@dataclass(slots=True)
class AgentSample(LinkCounters):
    """What the monitor keeps of one State message.

    p_ned (3,) metres, world NED; the attitude body FRD -> NED as R_ned_body (3, 3) or as the
    quaternion q_ned_body (w, x, y, z; converted only when a grid row needs it: `R()`); counters
    cumulative since the agent process started; latency_s / loop_period_s in seconds (NaN if unknown).
    """

    agent: int
    t_sim: float
    p_ned: np.ndarray
    R_ned_body: np.ndarray | None = None
    q_ned_body: np.ndarray | None = None
    flags: int = 0
    latency_s: float = math.nan
    loop_period_s: float = math.nan
    own_bearing_error: float = math.nan
    setpoint_finite: bool = True

    def R(self) -> np.ndarray:
        """Attitude body FRD -> NED (3, 3)."""
        if self.R_ned_body is None:
            self.R_ned_body = quat_wxyz_to_matrix(np.asarray(self.q_ned_body, dtype=float))
        return self.R_ned_body

    def attitude_finite(self) -> bool:
        if self.R_ned_body is not None:
            return bool(np.isfinite(self.R_ned_body).all())
        q = self.q_ned_body
        return q is not None and all(map(math.isfinite, q))


@dataclass(slots=True)
class MetricsRow:
    """One grid row: what a Metrics message carries."""

    t_sim: float
    bearing_error: float
    distance_error: float
    cost: float
    shape_error: float
    scale: float
    centroid: np.ndarray
    n_reporting: int
    worst_agent: int


@dataclass
class LinkFigures(LinkCounters):
    failsafe_events: int = 0
    # vehicles that left OFFBOARD / GUIDED while armed: the autopilot's own failsafe (offboard
    # loss), a pilot or GCS; not the agent's own landing or stop (monitor._left_offboard_armed)
    offboard_exits: int = 0
    event_warnings: int = 0
    latency_p50_ms: float = math.nan
    latency_p99_ms: float = math.nan
    latency_steady_p50_ms: float = math.nan
    latency_steady_p99_ms: float = math.nan
    latency_startup_p50_ms: float = math.nan
    latency_startup_p99_ms: float = math.nan
    loop_period_p50_ms: float = math.nan
    states_received: int = 0
    states_rejected: int = 0

    def as_dict(self) -> dict:
        return {
            "setpoints_sent": self.setpoints_sent,
            "measurements_dropped": self.measurements_dropped,
            "payloads_rejected": self.payloads_rejected,
            "failsafe_events": self.failsafe_events,
            "offboard_exits": self.offboard_exits,
            "latency_p50_ms": _json_float(self.latency_p50_ms),
            "latency_p99_ms": _json_float(self.latency_p99_ms),
            "latency_steady_p50_ms": _json_float(self.latency_steady_p50_ms),
            "latency_steady_p99_ms": _json_float(self.latency_steady_p99_ms),
            "latency_startup_p50_ms": _json_float(self.latency_startup_p50_ms),
            "latency_startup_p99_ms": _json_float(self.latency_startup_p99_ms),
        }


def _percentiles_ms(x_s: np.ndarray) -> tuple[float, float]:
    """(p50, p99) of latencies in seconds, in ms; NaN for an empty array."""
    if not x_s.size:
        return math.nan, math.nan
    p50, p99 = np.percentile(x_s, [50, 99])
    return float(p50 * 1e3), float(p99 * 1e3)


def _json_float(x: float):
    return None if x is None or not math.isfinite(x) else float(x)


MetricsFn = Callable[[np.ndarray, np.ndarray], dict]


def level_attitudes(R_ned_body: np.ndarray) -> np.ndarray:
    """The yaw-only part Rz(psi) of body -> NED attitudes (..., 3, 3): the R^3 x S^1 state."""
    R = np.asarray(R_ned_body, dtype=float)
    return yaw_matrix(yaw_of(R))


def bearing_targets_for(scenario, mode: str = "se3") -> np.ndarray:
    """b*_ij (m, 3): body frame of i (se3) or its yaw-aligned level frame (r3s1, as simulate --mode r3s1)."""
    if mode == "se3":
        return np.asarray(scenario.bearing_targets)
    R_t = np.asarray(scenario.R_target)
    return level_bearing_targets(scenario.p_target, yaw_of(R_t), scenario.bearing_edges)


def sub_formation(scenario, idx: np.ndarray, mode: str = "se3") -> tuple:
    """The formation of agents idx (k,) alone: (bearing_edges, bearing_targets, distance_edges,
    distance_targets, p_target) with the edges between members only, renumbered 0..k-1."""
    idx = np.asarray(idx, dtype=int)
    new = np.full(int(scenario.n), -1)
    new[idx] = np.arange(len(idx))

    def keep(edges, targets):
        e = np.asarray(edges, dtype=int).reshape(-1, 2)
        m = (new[e[:, 0]] >= 0) & (new[e[:, 1]] >= 0)
        return new[e[m]].reshape(-1, 2), np.asarray(targets)[m]

    be, bt = keep(scenario.bearing_edges, bearing_targets_for(scenario, mode))
    de, dt = keep(scenario.distance_edges, scenario.distance_targets)
    return be, bt, de, dt, np.asarray(scenario.p_target)[idx]


def default_metrics_fn(scenario, mode: str = "se3") -> MetricsFn:
    """Per-step metrics from controllers.metrics for `scenario`: (p (n,3), R (n,3,3)) -> dict.

    Keys: bearing_error, distance_error, cost, shape_error, scale, centroid (3,). mode "r3s1"
    (multirotor airframe): bearings in each agent's level frame, i.e. R replaced by its yaw part
    and the targets by the level ones, exactly what `simulate --mode r3s1` evaluates.
    """
    be, bt = scenario.bearing_edges, bearing_targets_for(scenario, mode)
    de, dt, p_target = scenario.distance_edges, scenario.distance_targets, scenario.p_target

    def fn(p: np.ndarray, R: np.ndarray) -> dict:
        if mode == "r3s1":
            R = level_attitudes(R)
        return M.evaluate(p, R, be, bt, de, dt, p_target)

    return fn


def per_agent_bearing_error(p: np.ndarray, R: np.ndarray, bearing_edges: np.ndarray,
                            bearing_targets: np.ndarray, n: int) -> np.ndarray:
    """e_i = max_{j: (i,j) in E_B} |b_ij - b*_ij| (body frame of i); 0 for agents with no out-edge. -> (n,)"""
    e = np.zeros(n)
    if len(bearing_edges) == 0:
        return e
    err = bearing_errors(p, R, bearing_edges, bearing_targets)  # |b_ij - b*_ij| per edge
    np.maximum.at(e, np.asarray(bearing_edges)[:, 0], err)
    return e


def sample_from_state(st: "S.State") -> AgentSample:
    """A decoded bus State -> AgentSample (attitude kept as the autopilot quaternion, w,x,y,z)."""
    sp = st.sp_v_ned
    sp_ok = not (math.isinf(sp[0]) or math.isinf(sp[1]) or math.isinf(sp[2]) or math.isinf(st.sp_yaw_rate))
    return AgentSample(
        agent=int(st.agent), t_sim=float(st.t_sim), p_ned=st.p_ned, q_ned_body=st.q_ned_body,
        setpoints_sent=st.setpoints_sent, payloads_rejected=st.rejected,
        measurements_dropped=st.dropped, stale_count=st.stale, flags=st.flags,
        latency_s=st.loop_latency, loop_period_s=st.loop_period,
        own_bearing_error=st.max_bearing_error, setpoint_finite=sp_ok,
    )


def metrics_message(row: MetricsRow, seq: int) -> "S.Metrics":
    return S.Metrics(t_sim=row.t_sim, bearing_error=row.bearing_error, distance_error=row.distance_error,
                     cost=row.cost, shape_error=row.shape_error, scale=row.scale, centroid=row.centroid,
                     n_reporting=row.n_reporting, worst_agent=row.worst_agent, seq=seq)
