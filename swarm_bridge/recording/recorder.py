"""The recorder: bus messages -> rerun, in the layout of `swarm_bridge.recording.layout`.

Two parts:
- `RecorderCore` (pure, one thread): `on_message(kind, msg)` buffers decoded bus messages,
  `flush()` turns everything buffered into rerun columns (`send_columns`, ~100x cheaper per row
  than `rr.log`) and sends them to each output when its period has passed: the .rrd every
  `write_period_s` (2 s: one chunk per entity per write, since a chunk's schema costs ~1.5 KB
  whatever its rows, this is what keeps the file small), a live viewer every flush.
  `summary()` reports received / rejected / logged per message kind. Nothing is dropped: every
  State buffered is written (a pose row when the autopilot pose is known, and always a row of
  `/agents/state`, the ledger review counts); a stop by SIGINT/SIGTERM writes everything
  before closing. Only a SIGKILL loses the file's last write period.
- `run_recorder(...)` (the process): opens the zenoh session, subscribes (State, Camera, Share,
  Event, Metrics, liveliness), declares `alive/recorder`, asks for the formation, decodes what
  the pull-mode subscribers queued in batches on its main thread, flushes on a period, and on SIGINT/SIGTERM
  drains what is in flight, flushes, logs the summary and closes every sink (the .rrd gets its
  footer, `rerun rrd verify` passes).

Counting (per kind: state, camera, share, event, metrics, liveliness):
    received = payloads that arrived (decoded + rejected), rejected = failed schema validation,
    logged   = rows written; nothing lost means logged == received - rejected.
"""

from __future__ import annotations

import collections
import json
import math
import os
import signal
import sys
import threading
import time
from typing import Any

import numpy as np

import rerun as rr

from swarm_bridge.bus import schema as S
from swarm_bridge.bus.timegate import JUMP, TimeGate

from . import layout as L

__all__ = ["RecorderCore", "run_recorder", "KINDS", "level_name"]

KINDS = ("state", "camera", "share", "event", "metrics", "liveliness")
_EXPECT = {"state": S.State, "camera": S.Camera, "share": S.Share, "event": S.Event, "metrics": S.Metrics}
_FAILSAFE_BITS = {bit: name for bit, name in S.STATE_FLAG_NAMES.items()
                  if name in ("HOLD", "STALE", "HEARTBEAT_LOST", "MIN_SEPARATION", "GEOFENCE")}


def level_name(level: int) -> str:
    """Bus event level (10/20/30/40) -> rerun TextLog level."""
    level = int(level)
    if level >= 40:
        return "ERROR"
    if level >= 30:
        return "WARN"
    if level >= 20:
        return "INFO"
    return "DEBUG"


def _code_name(code: int) -> str:
    try:
        return S.EventCode(int(code)).name
    except ValueError:
        return f"CODE_{int(code)}"


class _Output:
    """One RecordingStream and how often its buffered columns are sent (s, monotonic; 0: every flush)."""

    def __init__(self, rec: rr.RecordingStream, period_s: float = 0.0) -> None:
        self.rec = rec
        self.period_s = float(period_s)
        self.cols = L.Columns()
        self.next_write = -math.inf
        self.writes = 0


class RecorderCore:
    """Buffers decoded bus messages and writes them to rerun RecordingStreams in columns.

    rec: the RecordingStream (sinks already set), written at every `flush`; or `outputs`, a list
    of (RecordingStream, period_s): each gets the same rows, sent at most every period_s (an .rrd
    file every few seconds: few large chunks; a live viewer every flush). formation: the target
    (bus Formation) if known; `set_formation` may supply it later. meta: extra JSON for
    /meta/scenario (tolerance).
    """

    def __init__(self, rec: rr.RecordingStream | None = None, formation: S.Formation | None = None,
                 meta: dict | None = None, source: str = "rehearsal",
                 outputs: list[tuple[rr.RecordingStream, float]] | None = None) -> None:
        if outputs is None:
            if rec is None:
                raise ValueError("RecorderCore needs rec or outputs")
            outputs = [(rec, 0.0)]
        self.outs = [_Output(r, p) for r, p in outputs]
        self.rec = self.outs[0].rec
        self.received = collections.Counter()
        self.rejected = collections.Counter()
        self.logged = collections.Counter()
        self.meta_extra = dict(meta or {})
        self.tolerance = self.meta_extra.get("tolerance")
        self.formation: S.Formation | None = None
        self.n: int | None = None
        self._states: dict[int, list[S.State]] = collections.defaultdict(list)
        self._cams: dict[int, list[S.Camera]] = collections.defaultdict(list)
        self._shares: list[S.Share] = []
        self._events: list[tuple[str, float, float, str, str]] = []  # path, t_sim, t_wall, text, level
        self._metrics: list[S.Metrics] = []
        self._alive: list[tuple[int, float, float, float]] = []  # agent, t_sim, t_wall, 1/0
        self._agents_seen: set[int] = set()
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
        self.t_sim_first = math.nan
        self.t_sim_last = math.nan
        self._time_gate = TimeGate(30.0, confirm=3, sources=True)
        self._latencies: list[np.ndarray] = []  # loop latencies (s), kept as arrays (long runs)
        self.seq_gaps = 0
        self.flushes = 0
        self.flush_s = 0.0
        self._dist_target: np.ndarray | None = None  # (n, n) |p*_i - p*_j|
        for out in self.outs:
            L.log_statics(out.rec, 0, None, source)
        if formation is not None:
            self.set_formation(formation)

    # ------------------------------------------------------------ inputs

    def set_formation(self, form: S.Formation) -> None:
        """The target: desired bearings, the aligned target, arrow lengths, /meta/scenario."""
        if self.formation is not None:
            return
        self.formation = form
        self.n = form.n
        n = form.n
        be = np.asarray(form.bearing_edges, dtype=np.int64).reshape(-1, 2)
        d = form.p_target[:, None, :] - form.p_target[None, :, :]
        self._dist_target = np.sqrt(np.einsum("ijk,ijk->ij", d, d))
        meta = {
            "name": form.name, "law": form.law, "n": n,
            "p_target": np.asarray(form.p_target).tolist(), "q_target": np.asarray(form.q_target).tolist(),
            "bearing_edges": be.tolist(), "distance_edges": np.asarray(form.distance_edges).reshape(-1, 2).tolist(),
            "bearing_targets": np.asarray(form.bearing_targets).tolist(),
            "distance_targets": np.asarray(form.distance_targets).tolist(),
        }
        meta.update(self.meta_extra)
        for out in self.outs:
            out.rec.log(L.SCENARIO_META, rr.TextDocument(json.dumps(meta), media_type="application/json"), static=True)
        for i in range(n):
            self._agent_statics(i)

    def _agent_statics(self, i: int) -> None:
        if i not in self._agents_seen:
            self._agents_seen.add(i)
            for out in self.outs:
                L.log_agent_statics(out.rec, i)

    def _add(self, writer, path: str, t_sim, t_wall, /, **cols) -> None:
        for out in self.outs:
            out.cols.add(writer, path, t_sim, t_wall, **cols)

    def on_message(self, kind: str, msg: Any) -> None:
        """A decoded message of `kind` (state/camera/share/event/metrics) arrived."""
        if kind == "state":
            self._states[msg.agent].append(msg)
            self._see_time(msg.t_sim, msg.agent)
        elif kind == "camera":
            self._cams[msg.agent].append(msg)
        elif kind == "share":
            self._shares.append(msg)
        elif kind == "event":
            t = msg.t_sim if math.isfinite(msg.t_sim) else self._now_sim()
            text = f"{_code_name(msg.code)}: {msg.text}" if msg.text else _code_name(msg.code)
            self._events.append((L.event_path(msg.source), t, msg.t_wall, text, level_name(msg.level)))
        elif kind == "metrics":
            self._metrics.append(msg)
            self._see_time(msg.t_sim, "metrics")
        else:
            raise ValueError(f"unknown message kind {kind!r}")

    def on_liveliness(self, key: str, alive: bool, t_wall: float | None = None) -> None:
        """A liveliness token appeared (alive) or vanished: process start / exit."""
        t_wall = time.time() if t_wall is None else t_wall
        t = self._now_sim()
        parts = key.split("/")
        what = "/".join(parts[parts.index("alive") + 1:]) if "alive" in parts else key
        word = "alive" if alive else "gone"
        if what.startswith("agent/") and what.split("/")[1].isdigit():
            i = int(what.split("/")[1])
            self._alive.append((i, t, t_wall, 1.0 if alive else 0.0))
            self._events.append((f"events/recorder/agent/{i}", t, t_wall, f"PROCESS: agent {i} {word}",
                                 "INFO" if alive else "WARN"))
        else:
            self._events.append(("events/recorder", t, t_wall, f"PROCESS: {what} {word}", "INFO" if alive else "WARN"))
        self.logged["liveliness"] += 1

    def note(self, text: str, level: str = "INFO") -> None:
        """A recorder event (start, stop, formation received, ...)."""
        self._events.append(("events/recorder", self._now_sim(), time.time(), text, level))

    def _see_time(self, t: float, source=None) -> None:
        # every message is logged at its own stamp, but one far ahead of the others (a forged or
        # corrupted clock) does not become the recorder's "now" (trails, events, geometry)
        if self._time_gate.check(t, source) == JUMP:
            return
        if math.isnan(self.t_sim_first):
            self.t_sim_first = t
        if math.isnan(self.t_sim_last) or t > self.t_sim_last:
            self.t_sim_last = t

    def _now_sim(self) -> float:
        return self.t_sim_last if math.isfinite(self.t_sim_last) else 0.0

    # ------------------------------------------------------------ writing

    def pending(self) -> int:
        return (sum(map(len, self._states.values())) + sum(map(len, self._cams.values())) + len(self._shares)
                + len(self._events) + len(self._metrics) + len(self._alive))

    def flush(self, force: bool = True) -> None:
        """Turn everything buffered into columns (states first: they set the positions arrows use)
        and send them to every output whose period has passed (all of them if `force`)."""
        t0 = time.perf_counter()
        states, self._states = self._states, collections.defaultdict(list)
        cams, self._cams = self._cams, collections.defaultdict(list)
        shares, self._shares = self._shares, []
        metrics, self._metrics = self._metrics, []
        alive, self._alive = self._alive, []
        rows: list[tuple] = []
        for i in sorted(states):
            rows.extend(self._write_states(i, states[i]))
        if rows:
            self._write_state_record(rows)
        self._write_desired()
        for i in sorted(cams):
            self._write_cameras(i, cams[i])
        if shares:
            self._write_shares(shares)
        if metrics:
            self._write_metrics(metrics)
        if alive:
            self._write_alive(alive)
        events, self._events = self._events, []  # after states: they add flag/mode events
        if events:
            self._write_events(events)
        if math.isfinite(self.t_sim_last) and self.t_sim_last >= self._next_trail_t and self._last_p:
            self._write_geometry(self.t_sim_last)
            self._next_trail_t = self.t_sim_last + L.TRAIL_PERIOD_S
        now = time.monotonic()
        for out in self.outs:
            if len(out.cols) and (force or now >= out.next_write):
                out.cols.write(out.rec)
                out.writes += 1
                out.next_write = now + out.period_s
        self.flushes += 1
        self.flush_s += time.perf_counter() - t0

    def _write_states(self, i: int, sts: list[S.State]) -> list[tuple]:
        self._agent_statics(i)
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
        self._latencies.append(lat[np.isfinite(lat)])
        out = []
        ev = self._events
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

    def _write_desired(self) -> None:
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

    def _write_state_record(self, rows: list[tuple]) -> None:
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

    def _write_cameras(self, i: int, cams: list[S.Camera]) -> None:
        self._agent_statics(i)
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

    def _write_shares(self, shares: list[S.Share]) -> None:
        T = len(shares)
        t = np.fromiter((s.t_sim for s in shares), float, T)
        self._add(L.send_record, L.SHARE_RECORD, t, None,
                  agent=np.fromiter((s.agent for s in shares), np.int64, T),
                  seq=np.fromiter((s.seq for s in shares), np.int64, T), t_sim=t,
                  t_meas=np.fromiter((s.t_meas for s in shares), float, T),
                  count=np.fromiter((len(s.ids) for s in shares), np.int64, T))
        self.logged["share"] += T

    def _write_metrics(self, ms: list[S.Metrics]) -> None:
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

    def _write_alive(self, alive: list[tuple[int, float, float, float]]) -> None:
        by_agent: dict[int, list] = collections.defaultdict(list)
        for i, t, tw, v in alive:
            by_agent[i].append((t, tw, v))
        for i, rows in by_agent.items():
            self._agent_statics(i)
            a = np.asarray(rows, float)
            self._add(L.send_scalars, L.link_path(i, "alive"), a[:, 0], a[:, 1], values=a[:, 2])

    def _write_events(self, events: list[tuple[str, float, float, str, str]]) -> None:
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

    def _write_geometry(self, t: float) -> None:
        """A trails row (each agent's path since the last row), the current bearing-graph edges and
        the similarity-aligned target, at sim time t."""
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

    # ------------------------------------------------------------ summary

    def summary(self, received: dict | None = None, rejected: dict | None = None) -> dict:
        """Counts per kind and what review needs when the file has no summary row."""
        rec = collections.Counter(self.received)
        rej = collections.Counter(self.rejected)
        if received:
            rec.update(received)
        if rejected:
            rej.update(rejected)
        lat = np.concatenate(self._latencies) if self._latencies else np.zeros(0)
        out = {
            "received": {k: int(rec.get(k, 0)) for k in KINDS},
            "rejected": {k: int(rej.get(k, 0)) for k in KINDS},
            "logged": {k: int(self.logged.get(k, 0)) for k in KINDS},
            "lost": {k: int(rec.get(k, 0) - rej.get(k, 0) - self.logged.get(k, 0)) for k in KINDS if k != "liveliness"},
            "recorder_events": int(self.logged.get("recorder_event", 0)),
            "agents": sorted(self._agents_seen),
            "state_seq_gaps": int(self.seq_gaps),
            "t_sim_first": None if math.isnan(self.t_sim_first) else float(self.t_sim_first),
            "t_sim_last": None if math.isnan(self.t_sim_last) else float(self.t_sim_last),
            "time_jumps": int(self._time_gate.jumps),
            "latency_ms_p50": float(np.percentile(lat, 50) * 1e3) if len(lat) else None,
            "latency_ms_p99": float(np.percentile(lat, 99) * 1e3) if len(lat) else None,
            "flushes": int(self.flushes),
            "writes": [int(o.writes) for o in self.outs],
            "flush_s": round(float(self.flush_s), 6),
            "formation": None if self.formation is None else self.formation.name,
        }
        return out

    def log_summary(self, summary: dict) -> None:
        text = json.dumps(summary)
        t = self._now_sim()
        flat = {f"{a}_{k}": v for a in ("received", "rejected", "logged") for k, v in summary[a].items()}
        for out in self.outs:
            out.rec.set_time(L.SIM_TIME, duration=t)
            out.rec.set_time(L.WALL_TIME, timestamp=time.time())
            out.rec.log(L.SUMMARY, rr.TextDocument(text, media_type="application/json"))
            out.rec.log(L.SUMMARY, rr.AnyValues(**flat))


# ---------------------------------------------------------------- the process

class _Stop:
    """SIGINT and SIGTERM share one stop path: they set this flag; the main loop exits."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signal: int | None = None

    def __call__(self, signum, frame) -> None:
        self.signal = signum
        self.event.set()


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) or sys.platform in ("darwin", "win32")


def open_recording(rrd: str | None, viewer: bool, serve_port: int | None, recording_id: str,
                   write_period_s: float = 2.0, flush_period_s: float = 0.25, blueprint: Any = None
                   ) -> tuple[list[tuple[rr.RecordingStream, float]], list[str]]:
    """The recording's outputs, (RecordingStream, period_s) each, and notes for the user.

    The .rrd file gets its own stream written every write_period_s (few large chunks: a small
    file); the live sinks (spawned viewer, gRPC server) share one written every flush_period_s.
    Both carry the same application and recording id, so they are the same recording."""
    from swarm_bridge.errors import UserError

    blueprint = L.blueprint() if blueprint is None else blueprint
    live: list[Any] = []
    notes: list[str] = []
    if rrd:
        d = os.path.dirname(os.path.abspath(rrd))
        if not os.path.isdir(d):
            raise UserError(f"--rrd {rrd}: directory {d} does not exist")
    if serve_port is not None:
        import socket

        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:  # rerun only logs a bind failure
            try:
                probe.bind(("127.0.0.1", int(serve_port)))
            except OSError as e:
                raise UserError(f"--serve {serve_port}: cannot listen on 127.0.0.1:{serve_port}: {e.strerror}") from None
        try:
            srv = rr.GrpcServerSink(bind_ip="127.0.0.1", port=int(serve_port))
        except Exception as e:
            raise UserError(f"--serve {serve_port}: cannot start the gRPC server: {' '.join(str(e).split())}") from None
        live.append(srv)
        notes.append(f"serving gRPC at {getattr(srv, 'uri', f'rerun+http://127.0.0.1:{serve_port}/proxy')}")
    live_rec = rr.RecordingStream(L.APP_ID, recording_id=recording_id) if (live or viewer) else None
    if viewer:
        if has_display():
            from swarm_bridge.procs import free_tcp_port

            port = free_tcp_port()
            try:
                rr.spawn(port=port, connect=False, recording=live_rec)
            except Exception as e:  # no GPU / broken display: keep recording to the other sinks
                notes.append(f"viewer failed to start ({' '.join(str(e).split())[:120]}): --viewer ignored")
            else:
                live.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{port}/proxy"))
                notes.append(f"viewer spawned on port {port}")
        else:
            notes.append("no display: --viewer ignored (use --serve PORT and connect a viewer, or --rrd)")
    outputs: list[tuple[rr.RecordingStream, float]] = []
    if rrd:
        file_rec = rr.RecordingStream(L.APP_ID, recording_id=recording_id)
        # no footer while streaming: rerun keeps the footer's per-chunk manifest in memory until
        # the sink closes (MB per minute, for ever); finalize_rrd adds it after a clean stop
        file_rec.set_sinks(rr.FileSink(rrd, write_footer=False), default_blueprint=blueprint)
        outputs.append((file_rec, float(write_period_s)))
    if live:
        live_rec.set_sinks(*live, default_blueprint=blueprint)
        outputs.append((live_rec, float(flush_period_s)))
    if not outputs:
        raise UserError("no usable sink: " + "; ".join(notes) if notes else "no sink: give --rrd FILE, --viewer and/or --serve PORT")
    return outputs, notes


def run_recorder(*, rrd: str | None = None, viewer: bool = False, serve_port: int | None = None,
                 connect: list[str] | None = None, config_file: str | None = None, run_id: str = "default",
                 scenario: Any = None, recording_id: str | None = None, flush_period_s: float = 0.25,
                 write_period_s: float = 2.0,
                 formation_timeout_s: float = 30.0, drain_quiet_s: float = 0.2, drain_max_s: float = 2.0,
                 zid: str | None = None, out=sys.stdout, err=sys.stderr) -> int:
    """The `swarm-bridge record` process. Returns the exit code (0 after a signal)."""

    from swarm_bridge.bus import keys, session as bus

    keys.check_run_id(run_id)
    formation = S.Formation.from_scenario(scenario) if scenario is not None else None
    meta = {"tolerance": float(scenario.sim.tolerance)} if scenario is not None else {}
    meta["run_id"] = run_id
    stop = _Stop()
    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        p_start = scenario.initial_state()[0] if scenario is not None else None
        outputs, notes = open_recording(rrd, viewer, serve_port, recording_id or run_id,
                                        write_period_s=write_period_s, flush_period_s=flush_period_s,
                                        blueprint=L.blueprint(p_start=p_start))
    except BaseException:
        for s, h in old.items():
            signal.signal(s, h)
        raise
    for note in notes:
        print(f"swarm-bridge record: {note}", file=err, flush=True)
    core = RecorderCore(formation=formation, meta=meta, outputs=outputs)
    inbox: collections.deque = collections.deque()
    subs: list[tuple[str, bus.BusSubscriber]] = []
    sess = None
    token = watcher = None
    code = 0
    try:
        # client of the hub (router) when given endpoints, like the agents and the SITL; a config
        # file decides for itself
        mode = "client" if connect and config_file is None else None
        sess = bus.open_session(mode=mode, connect=list(connect or []), config_file=config_file,
                                connect_timeout_s=10.0 if mode == "client" else None, zid=zid)
        n = formation.n if formation is not None else None
        topics = [("state", keys.all_agents(run_id, "state")), ("camera", keys.all_agents(run_id, "camera")),
                  ("share", keys.all_agents(run_id, "share")), ("event", keys.all_agents(run_id, "event")),
                  ("event", keys.source_event(run_id, "*")), ("metrics", keys.metrics(run_id))]
        for kind, key in topics:
            # pull mode: zenoh queues raw samples, the main loop decodes them in batches (no GIL
            # hand-off per message; zenoh's threads never wait for Python)
            subs.append((kind, bus.BusSubscriber(sess, key, expect=_EXPECT[kind], n=n, pull=True)))
        watcher = bus.LivelinessWatcher(
            sess, keys.alive_all(run_id),
            on_put=lambda key: inbox.append(("alive", (key, True, time.time()))),
            on_delete=lambda key: inbox.append(("alive", (key, False, time.time()))))
        token = bus.declare_token(sess, keys.alive_recorder(run_id))
        core.note(f"STARTED: recorder run {run_id} pid {os.getpid()}")
        print("swarm-bridge record: ready", file=out, flush=True)

        def ask_formation() -> None:
            def on_reply(reply) -> None:
                try:
                    ok = reply.ok
                    if ok is not None:
                        inbox.append(("formation", ok.payload.to_bytes()))
                except Exception:
                    pass
            try:
                sess.get(keys.formation(run_id), on_reply, timeout=2.0)
            except Exception:
                pass

        next_query = time.monotonic() if formation is None else math.inf
        query_deadline = time.monotonic() + formation_timeout_s
        next_flush = time.monotonic() + flush_period_s
        period = flush_period_s
        while not stop.event.is_set():
            now = time.monotonic()
            if core.formation is None and now >= next_query and now < query_deadline:
                ask_formation()
                next_query = now + 2.0
            _drain(inbox, core, subs)
            if time.monotonic() >= next_flush:
                t0 = time.perf_counter()
                core.flush(force=False)
                cost = time.perf_counter() - t0
                # flushing costs per call, not per row: flush less often when it gets expensive
                period = max(flush_period_s, 4.0 * cost)
                next_flush = time.monotonic() + period
            stop.event.wait(0.01)
        # in flight: keep draining until quiet (publishers may still be sending when we're told to stop)
        t_end = time.monotonic() + drain_max_s
        quiet_since = time.monotonic()
        while time.monotonic() < t_end and time.monotonic() - quiet_since < drain_quiet_s:
            if _drain(inbox, core, subs):
                quiet_since = time.monotonic()
            time.sleep(0.01)
    except KeyboardInterrupt:
        pass
    except Exception as e:
        from swarm_bridge.errors import UserError

        if isinstance(e, UserError):
            print(f"swarm-bridge record: error: {e}", file=err, flush=True)
            code = 2
        else:
            raise
    finally:
        # the one stop path: everything queued into the core (undeclaring a pull subscriber
        # discards what it still holds, so poll first), no new input, one last write, close
        _drain(inbox, core, subs)
        for _, s in subs:
            s.close()
        if watcher is not None:
            watcher.close()
        _drain(inbox, core, subs)
        if token is not None:
            try:
                token.undeclare()
            except Exception:
                pass
        received = collections.Counter()
        rejected = collections.Counter()
        for kind, s in subs:
            received[kind] += s.received + s.rejected
            rejected[kind] += s.rejected
        core.note(f"STOPPED: recorder ({'signal ' + str(stop.signal) if stop.signal else 'exit'})")
        write_error = None
        try:
            core.flush()
        except Exception as e:  # still close the sinks and report (what was not written counts as lost)
            write_error = f"{type(e).__name__}: {' '.join(str(e).split())[:200]}"
        summary = core.summary(received, rejected)
        summary["callback_errors"] = int(sum(s.callback_errors for _, s in subs))
        summary["file"] = rrd
        if write_error:
            summary["write_error"] = write_error
        try:
            core.log_summary(summary)
            for r, _ in outputs:
                r.flush(timeout_sec=10.0)
        except Exception:
            pass
        for r, _ in outputs:
            r.disconnect()
        if sess is not None:
            try:
                sess.close()
            except Exception:
                pass
        if rrd and write_error is None:
            from .finalize import finalize_rrd

            problem = finalize_rrd(rrd)
            summary["footer"] = problem is None
            if problem:
                print(f"swarm-bridge record: {problem}", file=err, flush=True)
        for s, h in old.items():
            signal.signal(s, h)
        print(json.dumps({"recorder_summary": summary}), file=out, flush=True)
    return code


def _drain(inbox: collections.deque, core: RecorderCore, subs) -> int:
    """Decode what the subscribers hold and move it, and what zenoh's threads queued (liveliness,
    formation replies), into the core. Returns how many items."""
    k = 0
    on_message = core.on_message
    for kind, sub in subs:
        for msg, _key in sub.poll():
            on_message(kind, msg)
            k += 1
    while True:
        try:
            kind, item = inbox.popleft()
        except IndexError:
            return k
        k += 1
        if kind == "alive":
            key, alive, tw = item
            core.on_liveliness(key, alive, tw)
            core.received["liveliness"] += 1
        elif kind == "formation":
            try:
                form = S.Formation.decode(item)
            except S.SchemaError as e:
                core.note(f"REJECTED_PAYLOAD: formation reply: {e}", "WARN")
                continue
            if core.formation is None:
                core.set_formation(form)
                for _, s in subs:
                    s.n = form.n
                core.note(f"formation {form.name!r} n={form.n} received")
        else:
            core.on_message(kind, item)
