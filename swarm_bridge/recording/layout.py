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

Blueprint (`blueprint()`, in blueprint.py; the column writers are in columns.py): the 3D view of /world beside four plots (log10 formation errors,
setpoints, loop latency, link counters), the event log across the bottom; the time panel on
sim_time. `view_queries` lists every view's query; `query_matches` evaluates one the way
rerun 0.41 does (a plain path, or a trailing `/**`).
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

import rerun as rr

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


# The blueprint and the column writers import this module's paths and styles; they are reachable
# as layout.<name> (the one import path of every writer) without an import cycle.
_MOVED = {name: "blueprint" for name in ("eye", "blueprint", "view_queries", "query_matches")}
_MOVED.update({name: "columns" for name in (
    "time_columns", "send_poses", "send_first_pose", "send_scalars", "send_record", "send_arrows",
    "send_vectors_before_pose", "send_strips", "send_points", "send_text", "log10_errors", "Columns")})


def __getattr__(name: str):
    if name not in _MOVED:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f"{__package__}.{_MOVED[name]}"), name)
    globals()[name] = value
    return value
