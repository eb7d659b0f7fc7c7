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
from typing import Any

import numpy as np

from . import layout as L

from .reader import Recording, _one_per_row, load  # noqa: F401
__all__ = ["Recording", "load", "review", "plot", "story", "view_entities", "FAILSAFE_FLAGS"]

FAILSAFE_FLAGS = ("STALE", "HEARTBEAT_LOST", "MIN_SEPARATION", "GEOFENCE")  # the monitor's rule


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
