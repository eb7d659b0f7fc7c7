"""The recorder's writer: buffered bus messages -> rerun columns, per kind (poses and state rows,
camera bearings, shares, metrics, liveliness, events, trails and the aligned target), in the
layout of `swarm_bridge.recording.layout`.

`SceneWriter` holds what the rows are drawn from (the target, the latest poses, trails, the
last flags, mode and seq per agent) and adds columns to every output's `Columns`;
`RecorderCore` buffers the messages and decides when each output's columns are sent.
"""

from __future__ import annotations

import collections
import math
import time

import numpy as np

from swarm_bridge.bus import schema as S

from . import layout as L

_FAILSAFE_BITS = {bit: name for bit, name in S.STATE_FLAG_NAMES.items()
                  if name in ("HOLD", "STALE", "HEARTBEAT_LOST", "MIN_SEPARATION", "GEOFENCE")}


class SceneWriter:
    """Turns one kind's buffered rows at a time into columns of every output (`outs`: objects
    with `.rec`, a RecordingStream, and `.cols`, its `layout.Columns`). `logged`: the recorder's
    rows-written counter per kind, incremented here. tolerance: the scenario's convergence
    tolerance (the log10 error plots), or None.
    """

    def __init__(self, outs: list, logged: collections.Counter, tolerance: float | None = None) -> None:
        self.outs = outs
        self.logged = logged
        self.tolerance = tolerance
        self.formation: S.Formation | None = None
        self.n: int | None = None
        self.agents_seen: set[int] = set()
        self.latencies: list[np.ndarray] = []  # loop latencies (s), kept as arrays (long runs)
        self.seq_gaps = 0
        self._first_pose: dict[int, float] = {}  # agent -> t_sim of its first pose
        self._desired_due: set[int] = set()  # first pose seen, desired arrows not yet written
        self._last_p: dict[int, np.ndarray] = {}
        self._P = np.full((0, 3), np.nan)  # latest position per agent id (NaN unknown), for arrow lengths
        self._last_flags: dict[int, int] = {}
        self._last_mode: dict[int, str] = {}
        self._last_seq: dict[int, int] = {}
        self._trail_new: dict[int, list[np.ndarray]] = {}  # trail samples since the last trails row
        self._trail_tail: dict[int, np.ndarray] = {}  # the last point of the last trails row
        self._trail_last_t: dict[int, float] = {}
        self._next_trail_t = -math.inf
        self._dist_target: np.ndarray | None = None  # (n, n) |p*_i - p*_j|

    def set_formation(self, form: S.Formation) -> None:
        """The target the desired arrows, arrow lengths and the aligned target are drawn from."""
        self.formation = form
        self.n = form.n
        d = form.p_target[:, None, :] - form.p_target[None, :, :]
        self._dist_target = np.sqrt(np.einsum("ijk,ijk->ij", d, d))

    def agent_statics(self, i: int) -> None:
        if i not in self.agents_seen:
            self.agents_seen.add(i)
            for out in self.outs:
                L.log_agent_statics(out.rec, i)

    def _add(self, writer, path: str, t_sim, t_wall, /, **cols) -> None:
        for out in self.outs:
            out.cols.add(writer, path, t_sim, t_wall, **cols)

    def write_states(self, i: int, sts: list[S.State], events: list) -> list[tuple]:
        """Poses, setpoint / latency / link scalars and trail samples of agent i's States; the flag,
        mode and seq-gap events they show are appended to `events`. -> their `/agents/state` rows."""
        self.agent_statics(i)
        T = len(sts)
        t = np.fromiter((s.t_sim for s in sts), float, T)
        tw = np.fromiter((s.t_wall for s in sts), float, T)
        p = np.array([s.p_ned for s in sts], dtype=float).reshape(T, 3)
        q = np.array([s.q_ned_body for s in sts], dtype=float).reshape(T, 4)
        ok = np.isfinite(p).all(axis=1) & np.isfinite(q).all(axis=1)
        if ok.any():
            k = np.flatnonzero(ok)
            self._add(L.send_poses, L.agent_path(i), t[k], tw[k], p_ned=p[k], q_ned_body_wxyz=q[k])
            if i not in self._first_pose:
                self._first_pose[i] = float(t[k[0]])
                self._add(L.send_first_pose, L.agent_path(i), t[k[:1]], tw[k[:1]], labels=[str(i)])
                self._desired_due.add(i)
            self._set_position(i, p[k[-1]])
            self._trail_add(i, t[k], p[k])
        vw = np.array([(*s.v_body_cmd, *s.w_body_cmd) for s in sts], dtype=float).reshape(T, 6)
        self._add(L.send_scalars, L.setpoint_path(i), t, tw, values=vw)
        g = np.array([(s.loop_latency, s.loop_period, s.stale, s.rejected, s.dropped) for s in sts],
                     dtype=float).reshape(T, 5)
        lat = g[:, 0]
        self._add(L.send_scalars, L.latency_path(i), t, tw, values=g[:, 0:2] * 1e3)
        self._add(L.send_scalars, L.link_path(i), t, tw, values=g[:, 2:5])
        self.latencies.append(lat[np.isfinite(lat)])
        out = []
        ev = events
        where = f"events/recorder/agent/{i}"
        for s in sts:  # ledger rows + flag / mode / seq-gap events (a Python loop over messages, not math)
            prev_seq = self._last_seq.get(i)
            if prev_seq is not None and s.seq > prev_seq + 1:
                missing = s.seq - prev_seq - 1
                self.seq_gaps += missing
                ev.append((where, s.t_sim, s.t_wall, f"DROP: agent {i} state seq {prev_seq} -> {s.seq} ({missing} missing)",
                           "WARN"))
            self._last_seq[i] = s.seq
            prev_flags = self._last_flags.get(i)
            if prev_flags is not None and prev_flags != s.flags:
                for bit, name in _FAILSAFE_BITS.items():
                    if (s.flags & bit) and not (prev_flags & bit):
                        ev.append((where, s.t_sim, s.t_wall, f"FAILSAFE: agent {i} {name} set", "WARN"))
                    elif (prev_flags & bit) and not (s.flags & bit):
                        ev.append((where, s.t_sim, s.t_wall, f"FAILSAFE: agent {i} {name} cleared", "INFO"))
            self._last_flags[i] = s.flags
            prev_mode = self._last_mode.get(i)
            if prev_mode != s.flight_mode:
                ev.append((where, s.t_sim, s.t_wall, f"MODE: agent {i} {prev_mode or '-'} -> {s.flight_mode or '-'}", "INFO"))
            self._last_mode[i] = s.flight_mode
            out.append((i, s.seq, s.t_sim, s.t_wall, s.flags, s.flight_mode, s.setpoints_sent, s.rejected,
                        s.stale, s.dropped, s.loop_latency, s.loop_period, s.max_bearing_error))
        return out

    def write_desired(self) -> None:
        """Desired arrows of the agents whose first pose came (once the formation is known)."""
        form = self.formation
        if form is None or not self._desired_due:
            return
        for i in sorted(self._desired_due):
            if i < form.n:
                vec = L.desired_vectors(i, form.p_target, form.bearing_edges, form.bearing_targets)
                t = self._first_pose[i]
                self._add(L.send_arrows, L.bearings_path(i, "desired"), [t], [time.time()], vectors=vec,
                          counts=np.array([len(vec)]))
        self._desired_due.clear()

    def write_state_record(self, rows: list[tuple]) -> None:
        cols = list(zip(*rows))
        t = np.asarray(cols[2], float)
        tw = np.asarray(cols[3], float)
        self._add(
            L.send_record, L.STATE_RECORD, t, tw,
            agent=np.asarray(cols[0], np.int64), seq=np.asarray(cols[1], np.int64), t_sim=t,
            flags=np.asarray(cols[4], np.int64), mode=list(cols[5]),
            setpoints_sent=np.asarray(cols[6], np.int64), rejected=np.asarray(cols[7], np.int64),
            stale=np.asarray(cols[8], np.int64), dropped=np.asarray(cols[9], np.int64),
            latency=np.asarray(cols[10], float), period=np.asarray(cols[11], float),
            bearing_error=np.asarray(cols[12], float),
        )
        self.logged["state"] += len(rows)

    def _set_position(self, i: int, p: np.ndarray) -> None:
        self._last_p[i] = np.array(p, dtype=float)
        if i >= len(self._P):
            grown = np.full((max(i + 1, 2 * len(self._P)), 3), np.nan)
            grown[:len(self._P)] = self._P
            self._P = grown
        self._P[i] = p

    def _arrow_lengths(self, i: int, ids: np.ndarray) -> np.ndarray:
        """L_ij = |p_j - p_i| from the latest poses; else the target distance d*_ij; else 1 m."""
        P = self._P
        ids = np.asarray(ids, np.int64)
        pi = P[i] if i < len(P) else np.full(3, np.nan)
        pj = np.full((len(ids), 3), np.nan)
        known = ids < len(P)
        pj[known] = P[ids[known]]
        d = np.sqrt(np.sum((pj - pi) ** 2, axis=1))
        if self._dist_target is not None and i < self.n:
            fallback = np.ones(len(ids))
            inside = ids < self.n
            fallback[inside] = self._dist_target[i, ids[inside]]
        else:
            fallback = np.ones(len(ids))
        return np.where(np.isfinite(d) & (d > 0), d, fallback)

    def write_cameras(self, i: int, cams: list[S.Camera]) -> None:
        self.agent_statics(i)
        t = np.fromiter((c.t_sim for c in cams), float, len(cams))
        tw = np.fromiter((c.t_wall_pub for c in cams), float, len(cams))
        counts = np.fromiter((len(c.ids) for c in cams), np.int64, len(cams))
        ids = np.concatenate([c.ids for c in cams]) if counts.sum() else np.zeros(0, np.int64)
        b = np.concatenate([c.b_body for c in cams]).reshape(-1, 3) if counts.sum() else np.zeros((0, 3))
        lengths = self._arrow_lengths(i, ids) if len(ids) else np.zeros(0)
        # arrow from i towards j: -b_ij (b_ij points from j to i), body frame of i
        vec = -b * (L.ARROW_FRACTION * lengths)[:, None]
        first = self._first_pose.get(i, math.inf)
        drawn = t >= first
        path = L.bearings_path(i, "measured")
        if drawn.all():
            self._add(L.send_arrows, path, t, tw, vectors=vec, counts=counts)
        else:  # rows older than the first pose: kept, not drawn (no pose to draw them from)
            row = np.repeat(drawn, counts)
            if (~drawn).any():
                self._add(L.send_vectors_before_pose, path, t[~drawn], tw[~drawn], vectors=vec[~row],
                          counts=counts[~drawn])
            if drawn.any():
                self._add(L.send_arrows, path, t[drawn], tw[drawn], vectors=vec[row], counts=counts[drawn])
        self.logged["camera"] += len(cams)

    def write_shares(self, shares: list[S.Share]) -> None:
        T = len(shares)
        t = np.fromiter((s.t_sim for s in shares), float, T)
        self._add(L.send_record, L.SHARE_RECORD, t, None,
                  agent=np.fromiter((s.agent for s in shares), np.int64, T),
                  seq=np.fromiter((s.seq for s in shares), np.int64, T), t_sim=t,
                  t_meas=np.fromiter((s.t_meas for s in shares), float, T),
                  count=np.fromiter((len(s.ids) for s in shares), np.int64, T))
        self.logged["share"] += T

    def write_metrics(self, ms: list[S.Metrics]) -> None:
        T = len(ms)
        t = np.fromiter((m.t_sim for m in ms), float, T)
        tw = np.full(T, time.time())
        cols = {name: np.fromiter((getattr(m, name) for m in ms), float, T) for name in L.METRIC_NAMES}
        self._add(L.send_scalars, L.METRIC_LOG10, t, tw,
                  values=L.log10_errors(np.stack([cols[m] for m in L.ERROR_NAMES], axis=1), self.tolerance))
        c = np.array([m.centroid for m in ms], dtype=float).reshape(T, 3)
        self._add(L.send_record, L.METRIC_RECORD, t, tw, t_sim=t, **cols,
                  centroid_x=c[:, 0], centroid_y=c[:, 1], centroid_z=c[:, 2],
                  n_reporting=np.fromiter((m.n_reporting for m in ms), np.int64, T),
                  worst_agent=np.fromiter((m.worst_agent for m in ms), np.int64, T),
                  seq=np.fromiter((m.seq for m in ms), np.int64, T))
        self.logged["metrics"] += T

    def write_alive(self, alive: list[tuple[int, float, float, float]]) -> None:
        by_agent: dict[int, list] = collections.defaultdict(list)
        for i, t, tw, v in alive:
            by_agent[i].append((t, tw, v))
        for i, rows in by_agent.items():
            self.agent_statics(i)
            a = np.asarray(rows, float)
            self._add(L.send_scalars, L.link_path(i, "alive"), a[:, 0], a[:, 1], values=a[:, 2])

    def write_events(self, events: list[tuple[str, float, float, str, str]]) -> None:
        by_path: dict[str, list] = collections.defaultdict(list)
        for e in events:
            by_path[e[0]].append(e)
        for path, evs in by_path.items():
            self._add(L.send_text, path, [e[1] for e in evs], [e[2] for e in evs],
                      texts=[e[3] for e in evs], levels=[e[4] for e in evs])
            self.logged["event"] += sum(1 for e in evs if not e[0].startswith("events/recorder"))
        self.logged["recorder_event"] += sum(1 for e in events if e[0].startswith("events/recorder"))

    def _trail_add(self, i: int, t: np.ndarray, p: np.ndarray) -> None:
        new = self._trail_new.setdefault(i, [])
        last = self._trail_last_t.get(i, -math.inf)
        if len(t) and t[-1] < last - L.TRAIL_STEP_S:  # its clock went back (a restart, or a jump before)
            last = -math.inf
        for tk, pk in zip(t, p):
            if tk >= last + L.TRAIL_STEP_S:
                new.append(pk.copy())
                last = tk
        self._trail_last_t[i] = last

    def write_geometry(self, t: float) -> None:
        """Every TRAIL_PERIOD_S of sim time: a trails row (each agent's path since the last row),
        the current bearing-graph edges and the similarity-aligned target, at sim time t."""
        if not (math.isfinite(t) and t >= self._next_trail_t and self._last_p):
            return
        self._next_trail_t = t + L.TRAIL_PERIOD_S
        tw = [time.time()]
        strips = []
        for i in sorted(self._last_p):
            pts = ([self._trail_tail[i]] if i in self._trail_tail else []) + self._trail_new.get(i, []) + [self._last_p[i]]
            self._trail_new[i] = []
            self._trail_tail[i] = self._last_p[i]
            strip = np.array(pts)
            if len(strip) >= 2:
                strips.append(strip)
        if strips:
            self._add(L.send_strips, L.TRAILS, [t], tw, strips=[strips])
        form = self.formation
        if form is None or not all(i in self._last_p for i in range(form.n)):
            return
        p_now = np.array([self._last_p[i] for i in range(form.n)])
        self._add(L.send_strips, L.FORMATION_EDGES, [t], tw, strips=[L.edge_strips(p_now, form.bearing_edges)])
        p_fit = L.aligned_target(form.p_target, p_now)
        self._add(L.send_points, L.TARGET, [t], tw, points=p_fit, counts=np.array([form.n]),
                  labels=[f"{i}*" for i in range(form.n)])
        self._add(L.send_strips, L.TARGET_EDGES, [t], tw, strips=[L.edge_strips(p_fit, form.bearing_edges)])
