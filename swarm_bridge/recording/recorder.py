"""The recorder: bus messages -> rerun, in the layout of `swarm_bridge.recording.layout`.

Two parts:
- `RecorderCore` (pure, one thread; it owns a `scene_writers.SceneWriter`, which turns each kind's rows into columns):
  `on_message(kind, msg)` buffers decoded bus messages, `flush()` turns everything buffered into
  rerun columns (`send_columns`: one call per entity instead of one `rr.log` per row) and sends
  them to each output when its period has passed: the .rrd every `write_period_s` (2 s: one
  chunk per entity per write, since every chunk carries its schema whatever its rows, this is
  what keeps the file small; tests/bench/bench_recording_size.py), a live viewer every flush.
  `summary()` reports received / rejected / logged per message kind. Nothing is dropped: every
  State buffered is written (a pose row when the autopilot pose is known, and always a row of
  `/agents/state`, the ledger review counts); a stop by SIGINT/SIGTERM writes everything
  before closing. Only a SIGKILL loses the file's last write period.
- `run_recorder(...)` (the process, in `recorder_process.py`): opens the zenoh session, subscribes (State, Camera, Share,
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
import time
from typing import Any

import numpy as np

import rerun as rr

from swarm_bridge.bus import schema as S
from swarm_bridge.bus.timegate import JUMP, TimeGate

from . import layout as L
from .scene_writers import SceneWriter

__all__ = ["RecorderCore", "run_recorder", "KINDS", "level_name"]

KINDS = ("state", "camera", "share", "event", "metrics", "liveliness")
_EXPECT = {"state": S.State, "camera": S.Camera, "share": S.Share, "event": S.Event, "metrics": S.Metrics}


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
        self.scene = SceneWriter(self.outs, self.logged, self.meta_extra.get("tolerance"))
        self.formation: S.Formation | None = None
        self._states: dict[int, list[S.State]] = collections.defaultdict(list)
        self._cams: dict[int, list[S.Camera]] = collections.defaultdict(list)
        self._shares: list[S.Share] = []
        self._events: list[tuple[str, float, float, str, str]] = []  # path, t_sim, t_wall, text, level
        self._metrics: list[S.Metrics] = []
        self._alive: list[tuple[int, float, float, float]] = []  # agent, t_sim, t_wall, 1/0
        self.t_sim_first = math.nan
        self.t_sim_last = math.nan
        self._time_gate = TimeGate(30.0, confirm=3, sources=True)
        self.flushes = 0
        self.flush_s = 0.0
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
        self.scene.set_formation(form)
        n = form.n
        be = np.asarray(form.bearing_edges, dtype=np.int64).reshape(-1, 2)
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
            self.scene.agent_statics(i)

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
        scene = self.scene
        rows: list[tuple] = []
        for i in sorted(states):
            rows.extend(scene.write_states(i, states[i], self._events))
        if rows:
            scene.write_state_record(rows)
        scene.write_desired()
        for i in sorted(cams):
            scene.write_cameras(i, cams[i])
        if shares:
            scene.write_shares(shares)
        if metrics:
            scene.write_metrics(metrics)
        if alive:
            scene.write_alive(alive)
        events, self._events = self._events, []  # after states: they add flag/mode events
        if events:
            scene.write_events(events)
        scene.write_geometry(self.t_sim_last)
        now = time.monotonic()
        for out in self.outs:
            if len(out.cols) and (force or now >= out.next_write):
                out.cols.write(out.rec)
                out.writes += 1
                out.next_write = now + out.period_s
        self.flushes += 1
        self.flush_s += time.perf_counter() - t0

    # ------------------------------------------------------------ summary

    def summary(self, received: dict | None = None, rejected: dict | None = None) -> dict:
        """Counts per kind and what review needs when the file has no summary row."""
        rec = collections.Counter(self.received)
        rej = collections.Counter(self.rejected)
        if received:
            rec.update(received)
        if rejected:
            rej.update(rejected)
        lat = np.concatenate(self.scene.latencies) if self.scene.latencies else np.zeros(0)
        out = {
            "received": {k: int(rec.get(k, 0)) for k in KINDS},
            "rejected": {k: int(rej.get(k, 0)) for k in KINDS},
            "logged": {k: int(self.logged.get(k, 0)) for k in KINDS},
            "lost": {k: int(rec.get(k, 0) - rej.get(k, 0) - self.logged.get(k, 0)) for k in KINDS if k != "liveliness"},
            "recorder_events": int(self.logged.get("recorder_event", 0)),
            "agents": sorted(self.scene.agents_seen),
            "state_seq_gaps": int(self.scene.seq_gaps),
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


# The recorder process, importable from here as before.
from .recorder_process import has_display, open_recording, run_recorder  # noqa: E402, F401
