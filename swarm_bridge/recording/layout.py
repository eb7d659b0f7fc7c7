"""The rerun entity layout of every swarm-bridge recording, written once for every writer.

The recorder process (live rehearsals) and `log_simulation` (batch simulations) both write
through the functions below, so a rehearsal and a simulation of the same scenario open side by
side in one viewer with the same entities, timelines and blueprint; `review` reads them back.

Application id `swarm-bridge`. Timelines (both on every row):
    sim_time    duration, seconds of simulated time (the bus's t_sim)
    wall_time   timestamp, unix time the row was produced (simulate: start + sim_time)

The tree is grouped by what a view shows, so every blueprint query is a plain path or a
trailing `/**` (rerun 0.41 supports no other wildcard) and serves any swarm size; each 3D
layer is one subtree, hidden or shown with one click in the blueprint panel.

Entities (frames in the names: world = local NED metres, body = FRD of the agent):
    /world                                ViewCoordinates FRD (static): NED exactly, x north
                                          = forward, y east = right, z down. (rerun's alias
                                          RIGHT_HAND_Z_DOWN is RBD, also right-handed and z-down
                                          but with x to the right; FRD is the NED convention.)
    /world/agents/<i>                     Transform3D body -> world: translation p_ned, quaternion
                                          x, y, z, w (the bus sends w, x, y, z: converted here
                                          only, in `send_poses`). At the agent's first pose, one
                                          row of TransformAxes3D and a Points3D label "<i>" at the
                                          body origin: nothing of an agent is drawn before it
    /world/bearings/measured/<i>          Arrows3D in the body frame of i (static CoordinateFrame
                                          tf#/world/agents/<i>): one arrow per camera entry,
                                          vector = -b_ij * ARROW_FRACTION * L_ij, from i towards j
                                          (b_ij points from j to i, the seed's sign); L_ij = the
                                          current distance when known, else d*_ij, else 1 m. A
                                          camera row older than i's first pose stores the same
                                          vectors as AnyValues `vectors_before_pose` (flat x, y, z;
                                          not drawn: there is no pose to draw them from)
    /world/bearings/desired/<i>           Arrows3D, body frame of i, one row at i's first pose:
                                          -b*_ij * ARROW_FRACTION * d*_ij for every bearing edge
                                          (i, j) (b* is constant in the body frame, so the agent
                                          transform draws it from p_i rotated by R_i at every
                                          instant; d*_ij = |p*_i - p*_j|). Thinner and green;
                                          measured arrows are thicker and blue
    /world/trails                         LineStrips3D, world: each row one strip per agent, the
                                          path since the previous row (samples TRAIL_STEP_S
                                          apart, a row every TRAIL_PERIOD_S); the 3D view shows
                                          the last TRAIL_WINDOW_S of rows
    /world/target/points                  Points3D, world: the target formation after a
                                          similarity fit (s, Q, t) onto the current positions
                                          (controllers.metrics.similarity_fit); labels "<i>*"
                                          stored but hidden (show_labels false) so they never sit
                                          on the agents' labels; hover shows them
    /world/target/edges                   LineStrips3D: the bearing edges of that aligned target
                                          (thin, grey)
    /world/formation/edges                LineStrips3D: the bearing edges between current
                                          positions (thicker, orange)
    /metrics/log10                        Scalars (5): log10 of bearing_error (max over edges
                                          |b - b*|), distance_error (m), shape_error, cost, and of
                                          the convergence tolerance (NaN where a value is <= 0 or
                                          not finite); the same curves `review --plot` draws
    /metrics/record                       AnyValues, one row per metrics sample, float64 exact:
                                          t_sim, bearing_error, distance_error, cost,
                                          shape_error, scale, centroid_x/y/z, n_reporting,
                                          worst_agent, seq (review summarizes these bit for bit)
    /setpoints/<i>                        Scalars (6): v_body command (m/s) then w_body command
                                          (rad/s), body FRD (the law output after limits)
    /latency/<i>                          Scalars (2): loop latency, loop period (ms, wall)
    /link/<i>                             Scalars (3): stale, rejected, dropped (agent counters)
    /link/<i>/alive                       Scalars: 1 / 0 when its liveliness token comes / goes
    /agents/state                         AnyValues, one row per State message received (the
                                          ledger): agent, seq, t_sim, flags, mode,
                                          setpoints_sent, rejected, stale, dropped, latency,
                                          period, bearing_error (the agent's own max
                                          |b_ij - b*_ij|)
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

Styling (colours, radii, series names) is static, logged once per entity, never per row.

A simulation writes the same entities except the bus-only ones (/agents/state, /agents/share,
latency, link, /recorder/summary); its setpoints are the law recomputed at the logged poses.

Blueprint (`blueprint()`): the 3D view of /world beside four plots (log10 formation errors,
setpoints, loop latency, link counters), the event log across the bottom; the time panel on
sim_time. `view_queries` lists every view's query; `query_matches` evaluates one the way
rerun 0.41 does (a plain path, or a trailing `/**`).
"""

from __future__ import annotations

import json
from typing import Any, Callable, Sequence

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
METRIC_LOG10 = "metrics/log10"
METRIC_NAMES = ("bearing_error", "distance_error", "shape_error", "cost", "scale")
ERROR_NAMES = ("bearing_error", "distance_error", "shape_error", "cost")  # the log10 plot, in order
METRIC_FIELDS = (
    "t_sim", "bearing_error", "distance_error", "cost", "shape_error", "scale",
    "centroid_x", "centroid_y", "centroid_z", "n_reporting", "worst_agent",
)
TARGET = "world/target/points"
TRAILS = "world/trails"
STATE_RECORD = "agents/state"
SHARE_RECORD = "agents/share"
TARGET_EDGES = "world/target/edges"
FORMATION_EDGES = "world/formation/edges"
SUMMARY = "recorder/summary"
SCENARIO_META = "meta/scenario"
SOURCE_META = "meta/source"
BEFORE_POSE = "vectors_before_pose"  # AnyValues field of a camera row older than the agent's first pose

TRAIL_WINDOW_S = 30.0  # how much past path the 3D view shows
TRAIL_STEP_S = 0.1  # trail sample spacing (sim time)
TRAIL_PERIOD_S = 0.5  # how often trails / edges / aligned target get a row (sim time)
AXIS_LENGTH_M = 0.4
ARROW_FRACTION = 0.4  # bearing arrows end short of the midpoint: the arrows of i and j never meet

COLOR_MEASURED = (70, 150, 255)
COLOR_DESIRED = (60, 210, 90)
COLOR_TARGET = (150, 150, 150)
COLOR_FORMATION = (255, 170, 40)
COLOR_TRAIL = (200, 120, 255)
COLOR_LABEL = (235, 235, 235)
RADIUS_MEASURED = 0.025
RADIUS_DESIRED = 0.009
RADIUS_FORMATION = 0.016
RADIUS_TARGET_EDGE = 0.006
RADIUS_TARGET = 0.05
RADIUS_TRAIL = 0.008
RADIUS_LABEL = 0.06
ERROR_COLORS = ((250, 210, 60), (90, 200, 250), (240, 110, 220), (120, 230, 120), (200, 200, 200))

LEVELS = ("TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL")
FAILSAFE_LEVELS = ("WARN", "ERROR", "CRITICAL")


# ---------------------------------------------------------------- paths

def agent_path(i: int) -> str:
    return f"world/agents/{int(i)}"


def bearings_path(i: int, kind: str) -> str:
    """kind: 'measured' or 'desired'."""
    return f"world/bearings/{kind}/{int(i)}"


def setpoint_path(i: int) -> str:
    """Scalars (6): vx, vy, vz (m/s), wx, wy, wz (rad/s), body FRD."""
    return f"setpoints/{int(i)}"


def latency_path(i: int) -> str:
    """Scalars (2): loop latency, loop period (ms)."""
    return f"latency/{int(i)}"


def link_path(i: int, name: str = "counters") -> str:
    """name: 'counters' (the agent's /link/<i>) or 'alive' (/link/<i>/alive)."""
    return f"link/{int(i)}" if name == "counters" else f"link/{int(i)}/{name}"


def event_path(source: int) -> str:
    """Event source id -> entity: agent id >= 0, -1 sitl, -2 rehearsal, -3 recorder."""
    source = int(source)
    if source >= 0:
        return f"events/agent/{source}"
    return {-1: "events/sitl", -2: "events/rehearsal", -3: "events/recorder"}.get(source, f"events/source{source}")


# ---------------------------------------------------------------- blueprint

def eye(p_ned: np.ndarray) -> rrb.EyeControls3D:
    """A 3D eye on positions p_ned (n, 3): looking at their centroid from the south-west and above,
    far enough to see them all, NED up (-z) up. (Rerun's automatic eye frames whatever is drawn
    when the view first shows: at t = 0 that is only the world origin, not the swarm.)"""
    p = np.asarray(p_ned, float).reshape(-1, 3)
    c = p.mean(axis=0)
    r = max(1.5, float(np.max(np.linalg.norm(p - c, axis=1))))
    d = np.array([-1.0, -0.8, -0.7])
    return rrb.EyeControls3D(position=c + 3.0 * r * d / np.linalg.norm(d), look_target=c, eye_up=[0.0, 0.0, -1.0])


def blueprint(bus: bool = True, p_start: np.ndarray | None = None) -> rrb.Blueprint:
    """The 3D world beside the error, setpoint, latency and link plots; the event log below.
    bus=False (a batch simulation: no loop latency, no link) leaves the latency and link plots out.
    p_start (n, 3) NED: where the swarm starts, to point the 3D eye at (else rerun's automatic eye).

    Every query is a plain path or ends in `/**`, so it selects the same entities for any n."""
    errors = rrb.TimeSeriesView(origin="/metrics/log10", name="formation errors (log10)",
                                contents=["+ /metrics/log10"], plot_legend=rrb.PlotLegend("RightTop"))
    setpoints = rrb.TimeSeriesView(origin="/setpoints", name="setpoints (v m/s, w rad/s, body)",
                                   contents=["+ /setpoints/**"], plot_legend=rrb.PlotLegend(visible=False))
    latency = rrb.TimeSeriesView(origin="/latency", name="loop latency and period (ms)",
                                 contents=["+ /latency/**"], plot_legend=rrb.PlotLegend(visible=False))
    link = rrb.TimeSeriesView(origin="/link", name="link: stale, rejected, dropped, alive",
                              contents=["+ /link/**"], plot_legend=rrb.PlotLegend(visible=False))
    events = rrb.TextLogView(
        origin="/events", name="events", contents=["+ /events/**"],
        columns=rrb.TextLogColumns(
            timeline_columns=[rrb.encodings.TimelineColumn(SIM_TIME), rrb.encodings.TimelineColumn(WALL_TIME, visible=False),
                              rrb.encodings.TimelineColumn("log_time", visible=False)],
            text_log_columns=["EntityPath", "LogLevel", "Body"]))
    world = rrb.Spatial3DView(
        origin="/world", name="world (NED)", contents=["+ /world/**"],
        eye_controls=None if p_start is None else eye(p_start),
        overrides={"/" + TRAILS: rrb.VisibleTimeRanges(rrb.VisibleTimeRange(
            SIM_TIME, start=rrb.TimeRangeBoundary.cursor_relative(seconds=-TRAIL_WINDOW_S),
            end=rrb.TimeRangeBoundary.cursor_relative()))})
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(world, rrb.Vertical(errors, setpoints, *((latency, link) if bus else ())),
                           column_shares=[3, 2]),
            events, row_shares=[3, 1]),
        rrb.TimePanel(state="collapsed", timeline=SIM_TIME),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="expanded"),
    )


def view_queries(bp: rrb.Blueprint | None = None) -> list[tuple[str, str, str, list[str]]]:
    """Every view of the blueprint: (name, class, origin, query expressions)."""
    bp = blueprint() if bp is None else bp
    out: list[tuple[str, str, str, list[str]]] = []

    def walk(part) -> None:
        if isinstance(part, rrb.View):
            contents = part.contents
            exprs = [contents] if isinstance(contents, str) else list(contents)
            out.append((part.name, part.class_identifier, str(part.origin), [str(e) for e in exprs]))
        elif isinstance(part, rrb.Container):
            for c in part.contents:
                walk(c)

    for part in bp.root_container.contents if isinstance(bp.root_container, rrb.Container) else [bp.root_container]:
        walk(part)
    return out


def query_matches(exprs: Sequence[str], origin: str, entity: str) -> bool:
    """Whether rerun 0.41's entity filter `exprs` (lines "+ path", "- path", path "x/**" or "x")
    selects `entity`. `$origin` is substituted; the most specific matching rule wins, as rerun
    does. ValueError for a `*` anywhere but a trailing `/**` (rerun does not support it)."""
    entity = "/" + entity.strip("/")
    best: tuple[int, bool] | None = None
    for raw in exprs:
        e = raw.strip()
        include = not e.startswith("-")
        path = e[1:].strip() if e[:1] in "+-" else e
        path = path.replace("$origin", origin.rstrip("/") or "")
        if not path.startswith("/"):
            path = "/" + path
        rec = path.endswith("/**")
        base = path[:-3] if rec else path
        if "*" in base:
            raise ValueError(f"query {raw!r}: rerun 0.41 supports only a trailing /** wildcard")
        base = "/" + base.strip("/") if base.strip("/") else "/"
        if rec:
            hit = entity == base or entity.startswith(base.rstrip("/") + "/")
        else:
            hit = entity == base
        if hit:
            spec = (2 * len(base.strip("/").split("/")) if base != "/" else 0) + (0 if rec else 1)
            if best is None or spec >= best[0]:
                best = (spec, include)
    return bool(best and best[1])


# ---------------------------------------------------------------- statics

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


def log_statics(rec: rr.RecordingStream, n: int, meta: dict | None, source: str, bus: bool = True) -> None:
    """World frame, layer styles, the formation metadata, the writer kind, per-agent styles."""
    rec.log(WORLD, WORLD_COORDINATES, static=True)
    rec.log(SOURCE_META, rr.TextDocument(source), static=True)
    rec.log(TRAILS, rr.LineStrips3D.from_fields(colors=[COLOR_TRAIL], radii=[RADIUS_TRAIL]), static=True)
    rec.log(FORMATION_EDGES, rr.LineStrips3D.from_fields(colors=[COLOR_FORMATION], radii=[RADIUS_FORMATION]),
            static=True)
    rec.log(TARGET_EDGES, rr.LineStrips3D.from_fields(colors=[COLOR_TARGET], radii=[RADIUS_TARGET_EDGE]), static=True)
    rec.log(TARGET, rr.Points3D.from_fields(colors=[COLOR_TARGET], radii=[RADIUS_TARGET], show_labels=False),
            static=True)
    rec.log(METRIC_LOG10, rr.SeriesLines(names=[f"log10 {m}" for m in ERROR_NAMES] + ["log10 tolerance"],
                                         colors=list(ERROR_COLORS), widths=[2.0, 2.0, 2.0, 2.0, 1.0]), static=True)
    if meta is not None:
        rec.log(SCENARIO_META, rr.TextDocument(json.dumps(meta), media_type="application/json"), static=True)
    for i in range(int(n)):
        log_agent_statics(rec, i, bus)


def log_agent_statics(rec: rr.RecordingStream, i: int, bus: bool = True) -> None:
    """Agent i's styles and frames (static; none of it draws anything by itself); bus: also the
    series names of its latency and link entities."""
    for kind, color, radius in (("measured", COLOR_MEASURED, RADIUS_MEASURED), ("desired", COLOR_DESIRED, RADIUS_DESIRED)):
        rec.log(bearings_path(i, kind), rr.CoordinateFrame(f"tf#/{agent_path(i)}"),
                rr.Arrows3D.from_fields(colors=[color], radii=[radius]), static=True)
    rec.log(setpoint_path(i), rr.SeriesLines(names=[f"{i} {c}" for c in ("vx", "vy", "vz", "wx", "wy", "wz")]),
            static=True)
    if not bus:
        return
    rec.log(latency_path(i), rr.SeriesLines(names=[f"{i} latency ms", f"{i} period ms"]), static=True)
    rec.log(link_path(i), rr.SeriesLines(names=[f"{i} stale", f"{i} rejected", f"{i} dropped"]), static=True)
    rec.log(link_path(i, "alive"), rr.SeriesLines(names=[f"{i} alive"]), static=True)


def desired_vectors(i: int, p_target: np.ndarray, bearing_edges: np.ndarray, bearing_targets: np.ndarray) -> np.ndarray:
    """Agent i's desired arrows (k, 3), body frame of i: -b*_ij ARROW_FRACTION d*_ij for its out-edges."""
    e = np.asarray(bearing_edges, np.int64).reshape(-1, 2)
    bt = np.asarray(bearing_targets, float).reshape(-1, 3)
    pt = np.asarray(p_target, float)
    k = np.flatnonzero(e[:, 0] == int(i))
    d = np.linalg.norm(pt[e[k, 0]] - pt[e[k, 1]], axis=1)
    return -bt[k] * (ARROW_FRACTION * d)[:, None]


# ---------------------------------------------------------------- column writers
# Every writer is `writer(rec, path, idx, **columns)`, `idx` the index columns of its rows from
# `time_columns`. `Columns` buffers rows per (writer, entity) and writes each as one call.

def time_columns(t_sim, t_wall=None) -> list[rr.TimeColumn]:
    """sim_time (duration, s) and, if given, wall_time (timestamp, unix s) index columns."""
    cols = [rr.TimeColumn(SIM_TIME, duration=np.asarray(t_sim, dtype=float))]
    if t_wall is not None:
        cols.append(rr.TimeColumn(WALL_TIME, timestamp=np.asarray(t_wall, dtype=float)))
    return cols


def send_poses(rec: rr.RecordingStream, path: str, idx, p_ned: np.ndarray, q_ned_body_wxyz: np.ndarray) -> None:
    """Pose rows: p_ned (T, 3) metres, q_ned_body_wxyz (T, 4) w, x, y, z body -> NED.

    Rerun takes x, y, z, w: this is where the project's w-first quaternions are converted.
    """
    q_xyzw = so3.quat_wxyz_to_xyzw(np.asarray(q_ned_body_wxyz, dtype=float).reshape(-1, 4))
    rec.send_columns(
        path, indexes=idx,
        columns=rr.Transform3D.columns(translation=np.asarray(p_ned, float).reshape(-1, 3), quaternion=q_xyzw),
    )


def send_first_pose(rec: rr.RecordingStream, path: str, idx, labels: Sequence[str]) -> None:
    """The agent's axes and label, one row each at its first pose time (body origin)."""
    T = len(labels)
    cols = [*rr.TransformAxes3D.columns(axis_length=np.full(T, AXIS_LENGTH_M, np.float32)),
            *rr.Points3D.columns(positions=np.zeros((T, 3)), labels=list(labels), radii=np.full(T, RADIUS_LABEL),
                                 colors=np.tile(np.asarray(COLOR_LABEL, np.uint8), (T, 1)))]
    rec.send_columns(path, indexes=idx, columns=cols)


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


def send_arrows(rec: rr.RecordingStream, path: str, idx, vectors: np.ndarray, counts: np.ndarray) -> None:
    """Arrow rows from the entity's origin: vectors (sum(counts), 3) concatenated; row k holds counts[k]."""
    vectors = np.asarray(vectors, float).reshape(-1, 3)
    cols = rr.Arrows3D.columns(vectors=vectors)
    rec.send_columns(path, indexes=idx, columns=cols.partition(np.asarray(counts, int)))


def send_vectors_before_pose(rec: rr.RecordingStream, path: str, idx, vectors: np.ndarray, counts: np.ndarray) -> None:
    """Arrow rows kept but not drawn: AnyValues BEFORE_POSE, row k = counts[k] vectors flat (x, y, z)."""
    import pyarrow as pa

    flat = pa.array(np.asarray(vectors, float).reshape(-1))
    offsets = np.r_[0, np.cumsum(3 * np.asarray(counts, np.int64))].astype(np.int32)
    rec.send_columns(path, indexes=idx,
                     columns=rr.AnyValues.columns(**{BEFORE_POSE: pa.ListArray.from_arrays(pa.array(offsets), flat)}))


def send_strips(rec: rr.RecordingStream, path: str, idx, strips: Sequence[Sequence[np.ndarray]]) -> None:
    """LineStrips3D rows: strips[k] = the list of (L, 3) strips at row k."""
    flat = [np.asarray(s, float).reshape(-1, 3) for row in strips for s in row]
    counts = np.array([len(row) for row in strips], dtype=int)
    cols = rr.LineStrips3D.columns(strips=flat)
    rec.send_columns(path, indexes=idx, columns=cols.partition(counts))


def send_points(rec: rr.RecordingStream, path: str, idx, points: np.ndarray, counts: np.ndarray,
                labels: Sequence[str] | None = None) -> None:
    """Points3D rows: points (sum(counts), 3) concatenated."""
    pts = np.asarray(points, float).reshape(-1, 3)
    kw: dict[str, Any] = {}
    if labels is not None:
        kw["labels"] = list(labels)
    cols = rr.Points3D.columns(positions=pts, **kw)
    rec.send_columns(path, indexes=idx, columns=cols.partition(np.asarray(counts, int)))


def send_text(rec: rr.RecordingStream, path: str, idx, texts: Sequence[str], levels: Sequence[str]) -> None:
    rec.send_columns(path, indexes=idx, columns=rr.TextLog.columns(text=list(texts), level=list(levels)))


def log10_errors(errors: np.ndarray, tolerance: float | None) -> np.ndarray:
    """(T, 4) errors in ERROR_NAMES order -> (T, 5) log10 values plus log10 tolerance; NaN where <= 0."""
    e = np.asarray(errors, float).reshape(-1, len(ERROR_NAMES))
    tol = np.full((len(e), 1), np.nan if tolerance is None else float(tolerance))
    v = np.concatenate([e, tol], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(np.isfinite(v) & (v > 0), np.log10(np.where(v > 0, v, 1.0)), np.nan)


class Columns:
    """Rows buffered per (writer, entity), written as one `send_columns` per entity by `write`.

    Each `add` gives the rows' times and the writer's keyword columns: numpy arrays (rows, or
    flat values with a `counts` column) or lists, concatenated in arrival order on write. One
    chunk per entity per write keeps the file small: a chunk costs ~1.5 KB of schema whatever
    its rows."""

    def __init__(self) -> None:
        self._parts: dict[tuple[Callable, str], list[tuple[np.ndarray, np.ndarray | None, dict]]] = {}
        self.rows = 0

    def add(self, writer: Callable, path: str, t_sim, t_wall, /, **cols: Any) -> None:
        t = np.atleast_1d(np.asarray(t_sim, float))
        tw = None if t_wall is None else np.atleast_1d(np.asarray(t_wall, float))
        self._parts.setdefault((writer, path), []).append((t, tw, cols))
        self.rows += len(t)

    def __len__(self) -> int:
        return self.rows

    def write(self, rec: rr.RecordingStream) -> int:
        """Send everything buffered to `rec`; returns the number of rows."""
        parts, self._parts = self._parts, {}
        rows, self.rows = self.rows, 0
        for (writer, path), pieces in parts.items():
            t = np.concatenate([p[0] for p in pieces])
            tws = [p[1] for p in pieces]
            tw = None if any(x is None for x in tws) else np.concatenate(tws)
            cols: dict[str, Any] = {}
            for name in pieces[0][2]:
                vals = [p[2][name] for p in pieces]
                if isinstance(vals[0], np.ndarray):
                    cols[name] = np.concatenate(vals) if len(vals) > 1 else vals[0]
                else:
                    cols[name] = [x for v in vals for x in v]
            writer(rec, path, time_columns(t, tw), **cols)
        return rows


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
