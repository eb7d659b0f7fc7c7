"""Read a swarm-bridge .rrd back with rerun's own reader and summarize it.

`load(path)` collects the file with `rerun.chunk.RrdReader(path).stream().collect()` (works on
a file without a footer, e.g. left by a killed recorder) and keeps the entities of
`layout` as numpy arrays. `review(rec)` reports:

- the formation summary: `controllers.metrics.summarize` over the logged /metrics/record series
  (float64, bit-exact), with the arguments stored in /meta/scenario (tolerance; steps and
  scale_target for simulations), so the keys and values are those of the rehearsal's (or the
  simulation's) own summary: converged, time_to_converge, bearing_error, distance_error, cost,
  shape_error, scale_initial, scale_final, centroid_drift, steps;
- duration (sim s), agents, state messages per agent, sequence gaps;
- link figures with the rehearsal monitor's rules and keys: setpoints_sent,
  measurements_dropped, payloads_rejected (agent counters, summed over agents, restarts
  offset), failsafe_events (rising edges of STALE / HEARTBEAT_LOST / MIN_SEPARATION / GEOFENCE
  from each agent's second state on), event_warnings, latency_p50_ms / latency_p99_ms (every
  State's loop latency), plus latency_p90_ms and latency_max_ms;
- the recorder's own counts (received / rejected / logged per kind) when its summary row is
  there (`complete`: False for a file left by a killed recorder).
"""

from __future__ import annotations

import json
import os
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from swarm_bridge.errors import UserError

from . import layout as L

__all__ = ["Recording", "load", "review", "plot", "story", "view_entities", "FAILSAFE_FLAGS"]

FAILSAFE_FLAGS = ("STALE", "HEARTBEAT_LOST", "MIN_SEPARATION", "GEOFENCE")  # the monitor's rule


@dataclass
class Recording:
    """What review needs from a .rrd, as arrays. Times are sim seconds."""

    path: str
    entities: dict[str, list] = field(default_factory=dict)  # entity path -> [pyarrow RecordBatch]
    recording_ids: list[str] = field(default_factory=list)  # every recording in the file
    recording_id: str | None = None  # the one read

    def has(self, path: str) -> bool:
        return ("/" + path.strip("/")) in self.entities

    def batches(self, path: str) -> list:
        return self.entities.get("/" + path.strip("/"), [])

    def paths(self, prefix: str) -> list[str]:
        pre = "/" + prefix.strip("/")
        return sorted(p for p in self.entities if p == pre or p.startswith(pre + "/"))

    # ---------------------------------------------------------------- column access

    def column(self, path: str, name: str, static: bool | None = None) -> list:
        """Per-row values of component `name` (lists), over all chunks of `path`, in file order."""
        out: list = []
        for rb in self.batches(path):
            if name in rb.schema.names:
                out.extend(rb.column(name).to_pylist())
        return out

    def text(self, path: str) -> str | None:
        """The last TextDocument text at `path`."""
        vals = [v for v in self.column(path, "TextDocument:text") if v]
        return vals[-1][0] if vals else None

    def record(self, path: str) -> dict[str, np.ndarray]:
        """AnyValues rows at `path`: field -> (rows,) array (one value per row), file order.

        Also `_sim_time` (s, from the index). A field missing from some chunk is NaN / None there.
        """
        parts: list[tuple[int, dict[str, np.ndarray]]] = []
        for rb in self.batches(path):
            cols = {}
            for name in rb.schema.names:
                if name.startswith("rerun.") or name in (L.WALL_TIME, "log_time", "log_tick"):
                    continue
                cols["_sim_time" if name == L.SIM_TIME else name] = _one_per_row(rb.column(name))
            parts.append((rb.num_rows, cols))
        names: list[str] = []
        for _, cols in parts:
            names += [n for n in cols if n not in names]
        out: dict[str, np.ndarray] = {}
        for n in names:
            pieces = []
            for k, cols in parts:
                if n in cols:
                    pieces.append(cols[n])
                else:
                    pieces.append(np.full(k, np.nan) if not any(c[n].dtype == object for _, c in parts if n in c)
                                  else np.full(k, None, dtype=object))
            kinds = {p.dtype.kind for p in pieces}
            out[n] = np.concatenate(pieces) if len(kinds) == 1 else np.concatenate([p.astype(object) for p in pieces])
        return out

    def poses(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Agent i's logged poses: t (T,) s, p (T, 3) NED m, q (T, 4) x, y, z, w; sorted by t."""
        import pyarrow as pa
        import pyarrow.compute as pc

        ts, ps, qs = [], [], []
        for rb in self.batches(L.agent_path(i)):
            names = rb.schema.names
            if L.SIM_TIME not in names or "Transform3D:translation" not in names:
                continue
            t = rb.column(L.SIM_TIME).cast(pa.int64()).to_numpy(zero_copy_only=False) * 1e-9
            tr = rb.column("Transform3D:translation")
            keep = pc.list_value_length(tr).fill_null(0).to_numpy(zero_copy_only=False) == 1
            p = tr.filter(pa.array(keep)).flatten().flatten().to_numpy(zero_copy_only=False).reshape(-1, 3)
            if "Transform3D:quaternion" in names:
                qc = rb.column("Transform3D:quaternion").filter(pa.array(keep))
                qlen = pc.list_value_length(qc).fill_null(0).to_numpy(zero_copy_only=False)
                q = np.tile([0.0, 0.0, 0.0, 1.0], (len(qlen), 1))
                q[qlen == 1] = qc.filter(pa.array(qlen == 1)).flatten().flatten().to_numpy(
                    zero_copy_only=False).reshape(-1, 4)
            else:
                q = np.tile([0.0, 0.0, 0.0, 1.0], (len(p), 1))
            ts.append(t[keep])
            ps.append(p.astype(float))
            qs.append(q.astype(float))
        if not ts:
            return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4))
        t = np.concatenate(ts)
        order = np.argsort(t, kind="stable")
        return t[order], np.concatenate(ps)[order], np.concatenate(qs)[order]

    def pose_agents(self) -> list[int]:
        pre = "/" + L.agent_path(0).rsplit("/", 1)[0] + "/"
        out = []
        for p in self.entities:
            if p.startswith(pre):
                rest = p[len(pre):]
                if rest.isdigit() and any("Transform3D:translation" in rb.schema.names for rb in self.entities[p]):
                    out.append(int(rest))
        return sorted(out)

    def events(self) -> list[tuple[str, float, str, str]]:
        """Every TextLog row under /events: (entity, t_sim, level, text), sorted by t_sim."""
        import pyarrow as pa

        out = []
        for path in self.paths("events"):
            for rb in self.entities[path]:
                names = rb.schema.names
                if "TextLog:text" not in names:
                    continue
                t = (rb.column(L.SIM_TIME).cast(pa.int64()).to_numpy(zero_copy_only=False) * 1e-9
                     if L.SIM_TIME in names else np.full(rb.num_rows, np.nan))
                texts = rb.column("TextLog:text").to_pylist()
                levels = rb.column("TextLog:level").to_pylist() if "TextLog:level" in names else [None] * len(texts)
                for tk, tx, lv in zip(t, texts, levels):
                    if tx:
                        out.append((path, float(tk), (lv or ["INFO"])[0], tx[0]))
        out.sort(key=lambda e: e[1])
        return out


def _one_per_row(col) -> np.ndarray:
    """A chunk column (list<T> with one value per row, or a time index) -> (rows,) numpy array."""
    import pyarrow as pa

    t = col.type
    if pa.types.is_duration(t) or pa.types.is_timestamp(t):
        return col.cast(pa.int64()).to_numpy(zero_copy_only=False) * 1e-9
    if pa.types.is_list(t) or pa.types.is_large_list(t):
        import pyarrow.compute as pc

        lengths = pc.list_value_length(col).fill_null(0).to_numpy(zero_copy_only=False)
        flat = col.flatten()
        if np.all(lengths == 1):
            if pa.types.is_string(flat.type) or pa.types.is_large_string(flat.type):
                return np.asarray(flat.to_pylist(), dtype=object)
            return flat.to_numpy(zero_copy_only=False)
        vals = col.to_pylist()
        return np.asarray([v[0] if v else None for v in vals], dtype=object)
    return np.asarray(col.to_pylist(), dtype=object)


def load(path: str | os.PathLike, recording_id: str | None = None) -> Recording:
    """Read every chunk of one recording in an .rrd (footer or not). UserError if unreadable.

    recording_id: which recording of a merged file (`rerun rrd merge`); default the first.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise UserError(f"{path}: file not found")
    if os.path.getsize(path) == 0:
        raise UserError(f"{path}: empty file, not an .rrd recording")
    import rerun as rr

    try:
        with warnings.catch_warnings():  # a killed writer's file has no footer: read it all the same
            warnings.simplefilter("ignore")
            reader = rr.chunk.RrdReader(path)
            entries = reader.recordings()
            ids = [e.recording_id for e in entries]
            if recording_id is not None and recording_id not in ids:
                raise UserError(f"{path}: no recording {recording_id!r} (recordings: {', '.join(ids) or 'none'})")
            entry = entries[ids.index(recording_id)] if recording_id is not None else None
            store = reader.stream(store=entry).collect()
    except UserError:
        raise
    except Exception as e:  # rerun raises ValueError/OSError/its own errors on garbage
        msg = " ".join(str(e).split()) or type(e).__name__
        raise UserError(f"{path}: not a readable .rrd recording ({msg[:200]})") from None
    recording = Recording(path=path, recording_ids=ids,
                          recording_id=recording_id if recording_id is not None else (ids[0] if ids else None))
    n_chunks = 0
    for ch in store.stream():
        recording.entities.setdefault(str(ch.entity_path), []).append(ch.to_record_batch())
        n_chunks += 1
    if n_chunks == 0:
        raise UserError(f"{path}: the recording holds no data")
    return recording


def _meta(rec: Recording) -> dict:
    text = rec.text(L.SCENARIO_META)
    if not text:
        return {}
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return {}


def _tolerance(meta: dict) -> float:
    if meta.get("tolerance") is not None:
        return float(meta["tolerance"])
    name = meta.get("name")
    if name:  # recorded from a formation query only: the scenario's own tolerance if it is a built-in
        try:
            from controllers.scenario import load_scenario

            return float(load_scenario(name).sim.tolerance)
        except Exception:
            pass
    from controllers.scenario import SimConfig

    return float(SimConfig().tolerance)


def metric_series(rec: Recording) -> dict[str, np.ndarray] | None:
    """The /metrics/record series sorted by t_sim (stable: equal times keep file order)."""
    r = rec.record(L.METRIC_RECORD)
    if "t_sim" not in r or len(r["t_sim"]) == 0:
        return None
    order = np.argsort(r["t_sim"], kind="stable")
    return {k: np.asarray(v)[order] for k, v in r.items()}


def formation_summary(rec: Recording, meta: dict | None = None) -> dict[str, Any] | None:
    """controllers.metrics.summarize over the logged metric series (None without metrics)."""
    from controllers import metrics as M

    meta = _meta(rec) if meta is None else meta
    ser = metric_series(rec)
    if ser is None:
        return None
    centroid = np.stack([ser["centroid_x"], ser["centroid_y"], ser["centroid_z"]], axis=1)
    kw = {}
    if meta.get("steps") is not None:
        kw["steps"] = int(meta["steps"])
    if meta.get("scale_target") is not None:
        kw["scale_target"] = float(meta["scale_target"])
    return M.summarize(ser["t_sim"], ser["bearing_error"], ser["distance_error"], ser["cost"],
                       ser["shape_error"], ser["scale"], centroid, tolerance=_tolerance(meta), **kw)


def _pct(x: np.ndarray, q: float) -> float | None:
    return float(np.percentile(x, q) * 1e3) if len(x) else None


def link_figures(rec: Recording) -> dict[str, Any]:
    """The monitor's link figures recomputed from the /agents/state ledger."""
    from swarm_bridge.bus import schema as S

    led = rec.record(L.STATE_RECORD)
    out: dict[str, Any] = {"states": 0, "states_per_agent": {}, "state_seq_gaps": 0, "setpoints_sent": 0,
                           "measurements_dropped": 0, "payloads_rejected": 0, "stale_count": 0,
                           "failsafe_events": 0, "failsafe_by_flag": {f: 0 for f in FAILSAFE_FLAGS},
                           "latency_p50_ms": None, "latency_p90_ms": None, "latency_p99_ms": None,
                           "latency_max_ms": None}
    if "agent" not in led or len(led["agent"]) == 0:
        return out
    agent = np.asarray(led["agent"], np.int64)
    seq = np.asarray(led["seq"], np.int64)
    flags = np.asarray(led["flags"], np.int64)
    t = np.asarray(led["t_sim"], float)
    counters = np.stack([np.asarray(led[k], np.int64) for k in ("setpoints_sent", "rejected", "dropped", "stale")], axis=1)
    bits = {name: bit for bit, name in S.STATE_FLAG_NAMES.items()}
    mask = sum(bits[f] for f in FAILSAFE_FLAGS)
    tot = np.zeros(4, np.int64)
    out["states"] = int(len(agent))
    for i in np.unique(agent):
        rows = np.flatnonzero(agent == i)  # file order = arrival order per agent
        out["states_per_agent"][str(int(i))] = int(len(rows))
        s = seq[rows]
        d = np.diff(np.sort(s))
        out["state_seq_gaps"] += int(np.sum(np.maximum(d - 1, 0)))
        c = counters[rows]
        back = np.vstack([np.zeros((1, 4), bool), c[1:] < c[:-1]])  # a restart: counters begin again
        offset = np.sum(np.where(back, np.vstack([np.zeros((1, 4), np.int64), c[:-1]]), 0), axis=0)
        tot += offset + c[-1]
        f = flags[rows]
        rising = f[1:] & ~f[:-1] & mask  # from the second state on
        for name in FAILSAFE_FLAGS:
            k = int(np.count_nonzero(rising & bits[name]))
            out["failsafe_by_flag"][name] += k
            out["failsafe_events"] += k
    out["setpoints_sent"], out["payloads_rejected"], out["measurements_dropped"], out["stale_count"] = (int(x) for x in tot)
    lat = np.asarray(led["latency"], float)
    lat = lat[np.isfinite(lat)]
    out["latency_p50_ms"] = _pct(lat, 50)
    out["latency_p90_ms"] = _pct(lat, 90)
    out["latency_p99_ms"] = _pct(lat, 99)
    out["latency_max_ms"] = float(lat.max() * 1e3) if len(lat) else None
    out["t_first"] = float(np.nanmin(t)) if len(t) else None
    out["t_last"] = float(np.nanmax(t)) if len(t) else None
    return out


def review(rec: Recording) -> dict[str, Any]:
    """The review report (JSON-ready)."""
    meta = _meta(rec)
    source = rec.text(L.SOURCE_META) or "unknown"
    summary_text = rec.text(L.SUMMARY)
    recorder = None
    if summary_text:
        try:
            recorder = json.loads(summary_text)
        except json.JSONDecodeError:
            recorder = None
    form = formation_summary(rec, meta)
    link = link_figures(rec)
    agents = rec.pose_agents()
    ser = metric_series(rec)
    times = [x for x in (link.pop("t_first", None), link.pop("t_last", None)) if x is not None]
    for i in agents:
        t, _, _ = rec.poses(i)
        if len(t):
            times += [float(t[0]), float(t[-1])]
    if ser is not None:
        times += [float(ser["t_sim"][0]), float(ser["t_sim"][-1])]
    events = rec.events()
    bus_events = [e for e in events if not e[0].startswith("/events/recorder")]
    out: dict[str, Any] = {
        "file": rec.path,
        "recording_id": rec.recording_id,
        "recordings_in_file": rec.recording_ids,
        "source": source,
        "scenario": meta.get("name"),
        "complete": recorder is not None,
        "duration_s": (max(times) - min(times)) if times else 0.0,
        "t_start": min(times) if times else None,
        "t_end": max(times) if times else None,
        "n_agents": len(agents) if agents else (meta.get("n") or 0),
        "agents": agents,
        "metrics_samples": 0 if ser is None else int(len(ser["t_sim"])),
        "tolerance": _tolerance(meta),
    }
    keys = ("converged", "time_to_converge", "bearing_error", "distance_error", "cost", "shape_error",
            "scale_initial", "scale_final", "centroid_drift", "steps", "scale_target")
    if form is None:
        out.update({k: None for k in keys if k != "scale_target"})
    else:
        out.update(form)
    out.update(link)
    out["event_warnings"] = sum(1 for e in bus_events if e[2] in L.FAILSAFE_LEVELS)
    out["events"] = len(bus_events)
    out["failsafe_event_log"] = [
        {"t_sim": e[1], "entity": e[0], "level": e[2], "text": e[3]}
        for e in events if e[2] in L.FAILSAFE_LEVELS
    ][:200]
    if recorder is not None:
        out["recorder"] = {k: recorder.get(k) for k in ("received", "rejected", "logged", "lost", "state_seq_gaps")}
        out["rejected_messages"] = int(sum((recorder.get("rejected") or {}).values()))
    else:
        out["recorder"] = None
        out["rejected_messages"] = None
    out["dropped_messages"] = int(link["state_seq_gaps"])
    return out


# ---------------------------------------------------------------- the viewer's views

# What each view class draws: an entity shows in a view if it holds one of these with data
VIEW_COMPONENTS = {
    "3D": ("Transform3D:translation", "Arrows3D:vectors", "Points3D:positions", "LineStrips3D:strips"),
    "TimeSeries": ("Scalars:scalars",),
    "TextLog": ("TextLog:text",),
}


def view_entities(rec: Recording, bp=None) -> dict[str, list[str]]:
    """For every view of the recording blueprint: the entities its query selects that hold data
    the view draws (non-null rows of VIEW_COMPONENTS[class]). An empty list: an empty view."""
    out: dict[str, list[str]] = {}
    for name, cls, origin, exprs in L.view_queries(bp):
        comps = VIEW_COMPONENTS.get(cls, ())
        hits = []
        for path, batches in rec.entities.items():
            if not L.query_matches(exprs, origin, path):
                continue
            if any(c in rb.schema.names and rb.column(c).null_count < rb.num_rows for rb in batches for c in comps):
                hits.append(path)
        out[name] = sorted(hits)
    return out


# ---------------------------------------------------------------- figures

def story(rec: Recording) -> dict[str, Any]:
    """What the viewer's plots and event log show, from the exact ledger: the log10 error curves
    of "formation errors (log10)" (`layout.log10_errors` of /metrics/record, the values the
    recorder logs to /metrics/log10), the tolerance, and every /events row (t_sim, entity,
    level, text). `plot` draws exactly this, so the figure and the viewer tell the same story."""
    meta = _meta(rec)
    ser = metric_series(rec)
    tol = _tolerance(meta)
    out: dict[str, Any] = {"tolerance": tol, "t": np.zeros(0), "log10": {}, "events": rec.events()}
    if ser is not None:
        errs = np.stack([np.asarray(ser[m], float) for m in L.ERROR_NAMES], axis=1)
        lg = L.log10_errors(errs, tol)
        out["t"] = np.asarray(ser["t_sim"], float)
        out["log10"] = {m: lg[:, k] for k, m in enumerate(L.ERROR_NAMES)}
    return out


def plot(rec: Recording, png: str) -> dict[str, Any]:
    """The seed's figures: trajectories with the (aligned) target; the viewer's log10 error
    curves with the tolerance and the warnings marked; the event log. Returns the `story` drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    meta = _meta(rec)
    agents = rec.pose_agents()
    st = story(rec)
    fig = plt.figure(figsize=(14, 7.5))
    gs = fig.add_gridspec(2, 2, width_ratios=[1.1, 1.0], height_ratios=[1.4, 1.0])
    ax = fig.add_subplot(gs[:, 0], projection="3d")
    finals = {}
    for i in agents:
        t, p, _ = rec.poses(i)
        if len(t) == 0:
            continue
        step = max(1, len(p) // 400)  # a few hundred points per path is plenty for a figure
        pd = np.vstack([p[::step], p[-1:]])
        # NED -> plot with z up: (north, east, -down)
        ax.plot(pd[:, 0], pd[:, 1], -pd[:, 2], lw=1.0)
        ax.scatter(p[-1:, 0], p[-1:, 1], -p[-1:, 2], s=15)
        ax.text(p[-1, 0], p[-1, 1], -p[-1, 2], str(i), fontsize=7)
        finals[i] = p[-1]
    if meta.get("p_target") and finals and len(finals) == len(meta["p_target"]):
        pt = np.asarray(meta["p_target"], float)
        p_now = np.array([finals[i] for i in range(len(pt))])
        fit = L.aligned_target(pt, p_now)
        ax.scatter(fit[:, 0], fit[:, 1], -fit[:, 2], marker="x", c="k", s=30, label="target (aligned)")
        for seg in L.edge_strips(fit, np.asarray(meta.get("bearing_edges", []), int)):
            ax.plot(seg[:, 0], seg[:, 1], -seg[:, 2], c="0.6", lw=0.6)
        ax.legend(loc="upper left", fontsize=7)
    ax.set_xlabel("north [m]")
    ax.set_ylabel("east [m]")
    ax.set_zlabel("up [m]")
    ax.set_title(f"trajectories ({meta.get('name', '?')})")
    ax2 = fig.add_subplot(gs[0, 1])
    for k, (name, y) in enumerate(st["log10"].items()):
        if np.any(np.isfinite(y)):
            ax2.plot(st["t"], y, label=f"log10 {name}", color=np.asarray(L.ERROR_COLORS[k]) / 255.0 * 0.85)
    ax2.axhline(np.log10(st["tolerance"]), c="0.4", ls=":", lw=1.0, label="log10 tolerance")
    warn = [e for e in st["events"] if e[2] in L.FAILSAFE_LEVELS]
    for e in warn:
        ax2.axvline(e[1], c="tab:red", lw=0.6, alpha=0.5)
    if warn:
        ax2.plot([], [], c="tab:red", lw=0.6, label=f"warnings ({len(warn)})")
    ax2.legend(fontsize=7, loc="upper right")
    ax2.set_xlabel("sim time [s]")
    ax2.set_ylabel("log10 error")
    ax2.set_title("formation errors (log10), as in the viewer")
    ax2.grid(True, alpha=0.3)
    ax3 = fig.add_subplot(gs[1, 1])
    ax3.axis("off")
    shown = (warn + [e for e in st["events"] if e[2] not in L.FAILSAFE_LEVELS])[:14]
    shown.sort(key=lambda e: e[1])
    lines = [f"{e[1]:8.2f} s  {e[2]:<5} {e[0].removeprefix('/events/'):<16} {e[3]}"[:110] for e in shown]
    more = len(st["events"]) - len(shown)
    ax3.text(0.0, 1.0, "\n".join(lines + ([f"... and {more} more (review --json, or the viewer's events)"] if more else [])),
             va="top", ha="left", family="monospace", fontsize=6.5, transform=ax3.transAxes)
    ax3.set_title(f"events ({len(st['events'])}; warnings first)", fontsize=9, loc="left")
    fig.subplots_adjust(left=0.02, right=0.98, bottom=0.07, top=0.94, wspace=0.2, hspace=0.3)
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return st
