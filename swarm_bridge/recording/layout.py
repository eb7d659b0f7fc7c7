"""The rerun entity layout of every swarm-bridge recording, written once for every writer.

The recorder process (live rehearsals) and `log_simulation` (batch simulations) both write
through the functions below, so a rehearsal and a simulation of the same scenario open side by
side in one viewer with the same entities, timelines and blueprint; `review` reads them back.

Application id `swarm-bridge`. Timelines (both on every row):
    sim_time    duration, seconds of simulated time (the bus's t_sim)
    wall_time   timestamp, unix time the row was produced (simulate: start + sim_time)

Entities (frames in the names: world = local NED metres, body = FRD of the agent):
    /world                                ViewCoordinates FRD (static): NED exactly, x north
                                          = forward, y east = right, z down. (rerun's alias
                                          RIGHT_HAND_Z_DOWN is RBD, also right-handed and z-down
                                          but with x to the right; FRD is the NED convention.)
    /world/agents/<i>                     Transform3D body -> world: translation p_ned, quaternion
                                          x, y, z, w (the bus sends w, x, y, z: converted here
                                          only, in `send_poses`); TransformAxes3D (static)
    /world/agents/<i>/label               Points3D at the body origin, label "<i>" (static)
    /world/agents/<i>/bearings/measured   Arrows3D in the body frame of i (the agent transform
                                          rotates and places them): one arrow per camera entry,
                                          vector = -b_ij * L_ij, i.e. from i towards j (b_ij
                                          points from j to i, the seed's sign); L_ij = the
                                          current distance when known, else d*_ij, else 1 m
    /world/agents/<i>/bearings/desired    Arrows3D, body frame of i, STATIC: -b*_ij * d*_ij for
                                          every bearing edge (i, j) (b* is constant in the body
                                          frame, so the agent transform draws it from p_i rotated
                                          by R_i at every instant; d*_ij = |p*_i - p*_j|)
    /world/trails                         LineStrips3D, world: one strip per agent, its last
                                          TRAIL_WINDOW_S of positions (re-logged every
                                          TRAIL_PERIOD_S of sim time)
    /world/target                         Points3D, world: the target formation after a
                                          similarity fit (s, Q, t) onto the current positions
                                          (controllers.metrics.similarity_fit)
    /world/target/edges                   LineStrips3D: the bearing edges of that aligned target
    /world/formation/edges                LineStrips3D: the bearing edges between current positions
    /metrics/<name>                       Scalars: bearing_error (max over edges |b - b*|),
                                          distance_error, shape_error, cost, scale
    /metrics/record                       AnyValues, one row per metrics sample, float64 exact:
                                          t_sim, bearing_error, distance_error, cost,
                                          shape_error, scale, centroid_x/y/z, n_reporting,
                                          worst_agent, seq (review summarizes these bit for bit)
    /agents/<i>/setpoint                  Scalars (6): v_body command (m/s) then w_body command
                                          (rad/s), body FRD (the law output after limits)
    /agents/<i>/bearing_error             Scalars: the agent's own max |b_ij - b*_ij|
    /agents/<i>/latency                   Scalars (2): loop latency, loop period (s, wall)
    /agents/<i>/link/counters             Scalars (3): stale, rejected, dropped (agent counters)
    /agents/<i>/link/alive                Scalars: 1 / 0 when its liveliness token comes / goes
    /agents/state                         AnyValues, one row per State message received (the
                                          ledger): agent, seq, t_sim, flags, mode,
                                          setpoints_sent, rejected, stale, dropped, latency,
                                          period, bearing_error
    /agents/share                         AnyValues, one row per Share: agent, seq, t_sim,
                                          t_meas, count
    /events/agent/<i>, /events/sitl, /events/rehearsal
                                          TextLog: the processes' own bus events ("CODE: text")
    /events/recorder[/agent/<i>]          TextLog: what the recorder saw (process start / exit
                                          from liveliness, mode changes, failsafe flag edges,
                                          state sequence gaps, its own start / stop)
    /events/simulation                    TextLog: a simulation's start, convergence, summary
    /recorder/summary                     TextDocument (JSON) + AnyValues counts, at exit
    /meta/scenario                        TextDocument (JSON, static): the formation (name, law,
                                          n, p_target, q_target wxyz, edges, targets) and the
                                          summarize arguments (tolerance; steps, scale_target
                                          for simulations)
    /meta/source                          TextDocument (static): "rehearsal" / "simulation"

A simulation writes the same entities except the bus-only ones (/agents/state, /agents/share,
latency, link, /recorder/summary); its setpoints are the law recomputed at the logged poses.

Blueprint: the 3D view of /world on the left beside the error plots (metrics), the setpoints,
latency and link health, and the event log.
"""

from __future__ import annotations

import json
from typing import Any, Sequence

import numpy as np

import rerun as rr
import rerun.blueprint as rrb

from controllers import so3

APP_ID = "swarm-bridge"
SIM_TIME = "sim_time"
WALL_TIME = "wall_time"

WORLD = "world"
WORLD_COORDINATES = rr.ViewCoordinates.FRD  # NED: x north (forward), y east (right), z down
METRICS = "metrics"
METRIC_RECORD = "metrics/record"
METRIC_NAMES = ("bearing_error", "distance_error", "shape_error", "cost", "scale")
METRIC_FIELDS = (
    "t_sim", "bearing_error", "distance_error", "cost", "shape_error", "scale",
    "centroid_x", "centroid_y", "centroid_z", "n_reporting", "worst_agent",
)
TARGET = "world/target"
TRAILS = "world/trails"
STATE_RECORD = "agents/state"
SHARE_RECORD = "agents/share"
TARGET_EDGES = "world/target/edges"
FORMATION_EDGES = "world/formation/edges"
SUMMARY = "recorder/summary"
SCENARIO_META = "meta/scenario"
SOURCE_META = "meta/source"

TRAIL_WINDOW_S = 30.0  # how much past path each trail shows
TRAIL_STEP_S = 0.1  # trail sample spacing (sim time)
TRAIL_PERIOD_S = 0.5  # how often trails / aligned target are re-logged (sim time)
AXIS_LENGTH_M = 0.4

COLOR_MEASURED = (70, 150, 255)
COLOR_DESIRED = (60, 210, 90)
COLOR_TARGET = (170, 170, 170)
COLOR_FORMATION = (255, 190, 60)
COLOR_TRAIL = (200, 120, 255)

LEVELS = ("TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL")
FAILSAFE_LEVELS = ("WARN", "ERROR", "CRITICAL")


# ---------------------------------------------------------------- paths

def agent_path(i: int) -> str:
    return f"world/agents/{int(i)}"


def bearings_path(i: int, kind: str) -> str:
    """kind: 'measured' or 'desired'."""
    return f"world/agents/{int(i)}/bearings/{kind}"


def setpoint_path(i: int) -> str:
    """Scalars (6): vx, vy, vz (m/s), wx, wy, wz (rad/s), body FRD."""
    return f"agents/{int(i)}/setpoint"


def agent_series_path(i: int, name: str) -> str:
    """name: 'bearing_error' or 'latency'."""
    return f"agents/{int(i)}/{name}"


def link_path(i: int, name: str) -> str:
    """name: 'counters' or 'alive'."""
    return f"agents/{int(i)}/link/{name}"


def metric_path(name: str) -> str:
    return f"metrics/{name}"


def event_path(source: int) -> str:
    """Event source id -> entity: agent id >= 0, -1 sitl, -2 rehearsal, -3 recorder."""
    source = int(source)
    if source >= 0:
        return f"events/agent/{source}"
    return {-1: "events/sitl", -2: "events/rehearsal", -3: "events/recorder"}.get(source, f"events/source{source}")


# ---------------------------------------------------------------- blueprint and statics

def blueprint(n: int | None = None) -> rrb.Blueprint:
    """3D view of the world beside the error plots, setpoints, latency/link health and events."""
    del n  # the views use wildcards, so one blueprint serves any swarm size
    errors = rrb.TimeSeriesView(
        origin="/metrics", name="formation errors",
        contents=[f"+ /metrics/{m}" for m in ("bearing_error", "distance_error", "shape_error", "cost")],
    )
    setpoints = rrb.TimeSeriesView(origin="/agents", name="setpoints (v, w body)",
                                   contents=["+ /agents/*/setpoint"])
    link = rrb.TimeSeriesView(origin="/agents", name="latency and link health",
                              contents=["+ /agents/*/latency", "+ /agents/*/link/**"])
    events = rrb.TextLogView(origin="/events", name="events")
    world = rrb.Spatial3DView(origin="/world", name="world (NED)")
    return rrb.Blueprint(
        rrb.Horizontal(world, rrb.Vertical(errors, setpoints, link, events), column_shares=[3, 2]),
        collapse_panels=False,
    )


def scenario_meta(scenario: Any) -> dict:
    """The formation as JSON-ready data (from a controllers.scenario.Scenario)."""
    return {
        "name": scenario.name,
        "n": int(scenario.n),
        "p_target": np.asarray(scenario.p_target, float).tolist(),
        "q_target": so3.matrix_to_quat_wxyz(scenario.R_target).tolist(),
        "bearing_edges": np.asarray(scenario.bearing_edges, int).tolist(),
        "distance_edges": np.asarray(scenario.distance_edges, int).reshape(-1, 2).tolist(),
        "bearing_targets": np.asarray(scenario.bearing_targets, float).tolist(),
        "distance_targets": np.asarray(scenario.distance_targets, float).tolist(),
        "tolerance": float(scenario.sim.tolerance),
    }


def log_statics(rec: rr.RecordingStream, n: int, meta: dict | None, source: str) -> None:
    """World frame, per-agent axes and labels, the formation metadata, the writer kind."""
    rec.log(WORLD, WORLD_COORDINATES, static=True)
    rec.log(SOURCE_META, rr.TextDocument(source), static=True)
    if meta is not None:
        rec.log(SCENARIO_META, rr.TextDocument(json.dumps(meta), media_type="application/json"), static=True)
    for i in range(int(n)):
        log_agent_statics(rec, i)


def log_agent_statics(rec: rr.RecordingStream, i: int) -> None:
    rec.log(agent_path(i), rr.TransformAxes3D(AXIS_LENGTH_M), static=True)
    rec.log(f"{agent_path(i)}/label", rr.Points3D([[0.0, 0.0, 0.0]], labels=[str(int(i))], radii=[0.06]), static=True)
    rec.log(bearings_path(i, "measured"), rr.Arrows3D.from_fields(colors=[COLOR_MEASURED]), static=True)
    rec.log(setpoint_path(i), rr.SeriesLines(names=[f"{i} {c}" for c in ("vx", "vy", "vz", "wx", "wy", "wz")]),
            static=True)
    rec.log(agent_series_path(i, "latency"), rr.SeriesLines(names=[f"{i} latency", f"{i} period"]), static=True)
    rec.log(link_path(i, "counters"), rr.SeriesLines(names=[f"{i} stale", f"{i} rejected", f"{i} dropped"]), static=True)


def log_desired_bearings(rec: rr.RecordingStream, n: int, p_target: np.ndarray, bearing_edges: np.ndarray,
                         bearing_targets: np.ndarray) -> None:
    """Static desired arrows per agent: -b*_ij d*_ij in the body frame of i, for its out-edges."""
    e = np.asarray(bearing_edges, np.int64).reshape(-1, 2)
    bt = np.asarray(bearing_targets, float).reshape(-1, 3)
    pt = np.asarray(p_target, float)
    d = np.linalg.norm(pt[e[:, 0]] - pt[e[:, 1]], axis=1)
    for i in range(int(n)):
        k = np.flatnonzero(e[:, 0] == i)
        rec.log(bearings_path(i, "desired"), rr.Arrows3D(vectors=-bt[k] * d[k, None], origins=np.zeros((len(k), 3)),
                                                          colors=[COLOR_DESIRED]), static=True)


# ---------------------------------------------------------------- column writers
# Every writer takes `idx`, the index columns of its rows from `time_columns` (build it once per
# batch of rows and reuse it for every entity of that batch: it is a third of the cost).

def time_columns(t_sim, t_wall=None) -> list[rr.TimeColumn]:
    """sim_time (duration, s) and, if given, wall_time (timestamp, unix s) index columns."""
    cols = [rr.TimeColumn(SIM_TIME, duration=np.asarray(t_sim, dtype=float))]
    if t_wall is not None:
        cols.append(rr.TimeColumn(WALL_TIME, timestamp=np.asarray(t_wall, dtype=float)))
    return cols


def send_poses(rec: rr.RecordingStream, i: int, idx, p_ned: np.ndarray, q_ned_body_wxyz: np.ndarray) -> None:
    """Agent i's pose rows: p_ned (T, 3) metres, q_ned_body_wxyz (T, 4) w, x, y, z body -> NED.

    Rerun takes x, y, z, w: this is where the project's w-first quaternions are converted.
    """
    q_xyzw = so3.quat_wxyz_to_xyzw(np.asarray(q_ned_body_wxyz, dtype=float).reshape(-1, 4))
    rec.send_columns(
        agent_path(i), indexes=idx,
        columns=rr.Transform3D.columns(translation=np.asarray(p_ned, float).reshape(-1, 3), quaternion=q_xyzw),
    )


def send_scalars(rec: rr.RecordingStream, path: str, idx, values: np.ndarray) -> None:
    """(T,) or (T, k) float64 values -> one Scalars row per time (k series per row)."""
    v = np.asarray(values, dtype=float)
    if v.ndim == 1:
        v = v[:, None]
    rec.send_columns(path, indexes=idx, columns=rr.Scalars.columns(scalars=v))


def _unit_lists(values: Any):
    """(T,) values -> an arrow list<T> array with one value per row (what AnyValues stores).

    Built from offsets 0..T directly: AnyValues.columns would wrap every value in a Python list
    first (~20 us per row for a 13-field ledger)."""
    import pyarrow as pa

    if isinstance(values, np.ndarray) and values.dtype.kind in "fiub":
        flat = pa.array(values)
    else:
        flat = pa.array(list(values), type=pa.string())
    return pa.ListArray.from_arrays(pa.array(np.arange(len(flat) + 1, dtype=np.int32)), flat)


def send_record(rec: rr.RecordingStream, path: str, idx, /, **fields: Any) -> None:
    """AnyValues rows: each field a (T,) array (float64, int or str), stored without loss."""
    cols = rr.AnyValues.columns(**{k: _unit_lists(v) for k, v in fields.items()})
    rec.send_columns(path, indexes=idx, columns=cols)


def send_arrows(rec: rr.RecordingStream, path: str, idx, vectors: np.ndarray, counts: np.ndarray,
                origins: np.ndarray | None = None) -> None:
    """Arrow rows: vectors (sum(counts), 3) concatenated; row k holds counts[k] arrows."""
    vectors = np.asarray(vectors, float).reshape(-1, 3)
    if origins is None:
        origins = np.zeros_like(vectors)
    cols = rr.Arrows3D.columns(vectors=vectors, origins=np.asarray(origins, float).reshape(-1, 3))
    rec.send_columns(path, indexes=idx, columns=cols.partition(np.asarray(counts, int)))


def send_strips(rec: rr.RecordingStream, path: str, idx, strips: Sequence[Sequence[np.ndarray]],
                color=None) -> None:
    """LineStrips3D rows: strips[k] = the list of (L, 3) strips at row k."""
    flat = [np.asarray(s, float).reshape(-1, 3) for row in strips for s in row]
    counts = np.array([len(row) for row in strips], dtype=int)
    kw = {}
    if color is not None:
        kw["colors"] = np.tile(np.asarray(color, np.uint8), (len(flat), 1)) if flat else np.zeros((0, 3), np.uint8)
    cols = rr.LineStrips3D.columns(strips=flat, **kw)
    rec.send_columns(path, indexes=idx, columns=cols.partition(counts))


def send_points(rec: rr.RecordingStream, path: str, idx, points: np.ndarray, counts: np.ndarray,
                labels: Sequence[str] | None = None, color=None) -> None:
    """Points3D rows: points (sum(counts), 3) concatenated."""
    pts = np.asarray(points, float).reshape(-1, 3)
    kw: dict[str, Any] = {}
    if labels is not None:
        kw["labels"] = list(labels)
    if color is not None:
        kw["colors"] = np.tile(np.asarray(color, np.uint8), (len(pts), 1))
    cols = rr.Points3D.columns(positions=pts, **kw)
    rec.send_columns(path, indexes=idx, columns=cols.partition(np.asarray(counts, int)))


def send_text(rec: rr.RecordingStream, path: str, idx, texts: Sequence[str], levels: Sequence[str]) -> None:
    rec.send_columns(path, indexes=idx, columns=rr.TextLog.columns(text=list(texts), level=list(levels)))


# ---------------------------------------------------------------- geometry helpers

def aligned_target(p_target: np.ndarray, p_now: np.ndarray) -> np.ndarray:
    """The target formation moved onto the current one by the best similarity: (n, 3) NED.

    controllers.metrics.similarity_fit (Umeyama): s, Q, t minimizing sum |s Q p*_k + t - p_k|^2;
    returns s Q p*_k + t. Coincident current positions give s = 0 (all at their centroid).
    """
    from controllers.metrics import similarity_fit

    pt = np.asarray(p_target, float)
    s, Q, t = similarity_fit(pt, np.asarray(p_now, float))
    return float(s) * pt @ np.asarray(Q).T + np.asarray(t)


def edge_strips(p: np.ndarray, edges: np.ndarray) -> list[np.ndarray]:
    """One 2-point strip per undirected edge (i < j after dedup) of positions p (n, 3)."""
    e = np.asarray(edges, int).reshape(-1, 2)
    if len(e) == 0:
        return []
    und = np.unique(np.sort(e, axis=1), axis=0)
    return list(np.stack([p[und[:, 0]], p[und[:, 1]]], axis=1))


def trail_samples(t: np.ndarray, step_s: float = TRAIL_STEP_S) -> np.ndarray:
    """Indices of t (sorted, s) at least step_s apart, first one included."""
    t = np.asarray(t, float)
    if len(t) == 0:
        return np.zeros(0, int)
    bins = np.floor((t - t[0]) / step_s + 1e-9).astype(np.int64)
    return np.flatnonzero(np.r_[True, bins[1:] != bins[:-1]])
