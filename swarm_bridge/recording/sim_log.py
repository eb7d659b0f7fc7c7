"""A batch simulation (controllers.simulator.SimResult) written in the recorder's rerun layout.

`log_simulation(result, scenario, path)` writes one recording (application `swarm-bridge`,
source "simulation") with the entities of `layout`: poses, measured and desired bearing
arrows, trails, the similarity-aligned target, setpoints, the metric series (/metrics/log10
for the plot and the exact /metrics/record) and a few events, on the timelines
sim_time (the recorded sample times) and wall_time (the time of the call + sim_time: a batch
simulation has no real clock). A rehearsal's .rrd and this one open side by side in one viewer.

What is logged, per recorded sample k (result.times[k]):
- poses from result.trajectory_p / trajectory_R (run `run`); without a trajectory (many-run
  results) only the initial and final poses;
- measured bearings b_ij = R_i^T (p_i - p_j) / r_ij (exact, at the logged poses), drawn as
  -b_ij ARROW_FRACTION r_ij from i in the body frame of i, and the desired -b*_ij ARROW_FRACTION
  d*_ij from the first pose on (as the recorder);
- setpoints (v_body, w_body) recomputed with the scenario's law at the logged poses, with the
  simulator's default uniform limit alpha = min(1, v_max / max_i |v_i|, w_max / max_i |w_i|);
  not logged in r3s1 mode;
- /meta/scenario carries tolerance, steps and scale_target, so `review` calls
  `controllers.metrics.summarize` exactly as `SimResult.summary(run)` does.
"""

from __future__ import annotations

import json
import math
import time
from typing import Any

import numpy as np

import rerun as rr

from controllers import laws, metrics, so3

from . import layout as L

__all__ = ["log_simulation"]


def _uniform_limit(v: np.ndarray, w: np.ndarray, max_speed: float, max_rate: float) -> tuple[np.ndarray, np.ndarray]:
    """v <- alpha v, w <- alpha w, alpha = min(1, v_max / max |v_i|, w_max / max |w_i|) (one step, all agents)."""
    alpha = 1.0
    vmax = float(np.sqrt(np.max(np.einsum("nk,nk->n", v, v)))) if len(v) else 0.0
    wmax = float(np.sqrt(np.max(np.einsum("nk,nk->n", w, w)))) if len(w) else 0.0
    if math.isfinite(max_speed) and vmax > max_speed:
        alpha = min(alpha, max_speed / vmax)
    if math.isfinite(max_rate) and wmax > max_rate:
        alpha = min(alpha, max_rate / wmax)
    return v * alpha, w * alpha


def log_simulation(result: Any, scenario: Any, path: str, run: int = 0, recording_id: str | None = None,
                   application_id: str = L.APP_ID) -> str:
    """Write run `run` of `result` (a SimResult of `scenario`) to the .rrd `path`. Returns path."""
    run = int(run)
    if not 0 <= run < result.runs:
        raise ValueError(f"run {run} out of range 0..{result.runs - 1}")
    rid = recording_id or f"sim-{scenario.name}-{int(time.time() * 1e3)}"
    rec = rr.RecordingStream(application_id, recording_id=rid)
    rec.set_sinks(rr.FileSink(str(path)), default_blueprint=L.blueprint(bus=False, p_start=result.p0[run]))
    try:
        _write(rec, result, scenario, run)
        rec.flush(timeout_sec=60.0)
    finally:
        rec.disconnect()
    return str(path)


def _write(rec: rr.RecordingStream, result: Any, scenario: Any, run: int) -> None:
    n = scenario.n
    meta = L.scenario_meta(scenario)
    meta.update(tolerance=float(result.tolerance), steps=int(result.steps), scale_target=result.scale_target,
                law=result.law, mode=result.mode, dt=float(result.dt), run=run, runs=int(result.runs))
    L.log_statics(rec, n, meta, "simulation", bus=False)
    wall0 = time.time()
    times = np.asarray(result.times, dtype=float)
    idx = L.time_columns(times, wall0 + times)

    # metric series: exactly the arrays SimResult.summary(run) summarizes
    cols = {name: np.asarray(getattr(result, name)[run], dtype=float) for name in L.METRIC_NAMES}
    L.send_scalars(rec, L.METRIC_LOG10, idx,
                   L.log10_errors(np.stack([cols[m] for m in L.ERROR_NAMES], axis=1), float(result.tolerance)))
    c = np.asarray(result.centroid[run], dtype=float)
    T = len(times)
    L.send_record(rec, L.METRIC_RECORD, idx, t_sim=times, **cols, centroid_x=c[:, 0], centroid_y=c[:, 1],
                  centroid_z=c[:, 2], n_reporting=np.full(T, n, np.int64), worst_agent=np.full(T, -1, np.int64),
                  seq=np.arange(T, dtype=np.int64))

    if result.trajectory_p is not None:
        P = np.asarray(result.trajectory_p[run], dtype=float)  # (T, n, 3)
        Rm = np.asarray(result.trajectory_R[run], dtype=float)  # (T, n, 3, 3)
        t_pose, idx_pose = times, idx
    else:  # many-run results carry no trajectory: first and last poses only
        P = np.stack([result.p0[run], result.p[run]])
        Rm = np.stack([result.R0[run], result.R[run]])
        t_pose = np.array([times[0], times[-1]])
        idx_pose = L.time_columns(t_pose, wall0 + t_pose)
    Tp = len(t_pose)
    q = so3.matrix_to_quat_wxyz(Rm)  # (Tp, n, 4) w, x, y, z; send_poses converts for rerun

    be = np.asarray(scenario.bearing_edges, dtype=np.int64).reshape(-1, 2)
    bt = np.asarray(scenario.bearing_targets, dtype=float).reshape(-1, 3)
    b, r = metrics.bearings(P, Rm, be)  # (Tp, m, 3), (Tp, m)

    v = w = None
    if result.mode == "se3" and result.law in laws.LAWS:
        law = laws.LAWS[result.law]
        c_ = scenario.control
        de, dtg = scenario.distance_edges, scenario.distance_targets
        v = np.empty((Tp, n, 3))
        w = np.empty((Tp, n, 3))
        for k in range(Tp):  # one stacked law call per logged sample (vectorized over agents and edges)
            vk, wk = law(P[k], Rm[k], be, bt, de, dtg, c_.k_bearing, c_.k_distance)
            v[k], w[k] = _uniform_limit(vk, wk, c_.max_speed, c_.max_rate)

    idx0 = L.time_columns(t_pose[:1], wall0 + t_pose[:1])
    for i in range(n):  # one set of entities per agent
        L.send_poses(rec, L.agent_path(i), idx_pose, P[:, i], q[:, i])
        L.send_first_pose(rec, L.agent_path(i), idx0, [str(i)])
        desired = L.desired_vectors(i, scenario.p_target, be, bt)
        L.send_arrows(rec, L.bearings_path(i, "desired"), idx0, desired, [len(desired)])
        mine = np.flatnonzero(be[:, 0] == i)
        if len(mine):
            counts = np.full(Tp, len(mine))
            lengths = L.ARROW_FRACTION * r[:, mine][..., None]
            L.send_arrows(rec, L.bearings_path(i, "measured"), idx_pose, (-b[:, mine] * lengths).reshape(-1, 3), counts)
        if v is not None:
            L.send_scalars(rec, L.setpoint_path(i), idx_pose, np.concatenate([v[:, i], w[:, i]], axis=1))

    # every TRAIL_PERIOD_S: a trails row (each agent's path since the previous row), the current
    # edges and the aligned target
    frames = L.trail_samples(t_pose, L.TRAIL_PERIOD_S)
    trail_k = L.trail_samples(t_pose, L.TRAIL_STEP_S)
    rows_strips, rows_edges, rows_target, rows_target_edges = [], [], [], []
    prev = None
    for k in frames:
        tk = t_pose[k]
        lo = -np.inf if prev is None else t_pose[prev]
        sel = trail_k[(t_pose[trail_k] > lo) & (t_pose[trail_k] < tk)]
        sel = np.r_[[] if prev is None else [prev], sel, k].astype(int)
        rows_strips.append([P[sel, i] for i in range(n)] if len(sel) >= 2 else [])
        prev = k
        rows_edges.append(L.edge_strips(P[k], be))
        fit = L.aligned_target(scenario.p_target, P[k])
        rows_target.append(fit)
        rows_target_edges.append(L.edge_strips(fit, be))
    if len(frames):
        idx_f = L.time_columns(t_pose[frames], wall0 + t_pose[frames])
        L.send_strips(rec, L.TRAILS, idx_f, rows_strips)
        L.send_strips(rec, L.FORMATION_EDGES, idx_f, rows_edges)
        L.send_points(rec, L.TARGET, idx_f, np.concatenate(rows_target), np.full(len(frames), n),
                      labels=[f"{i}*" for i in range(n)] * len(frames))
        L.send_strips(rec, L.TARGET_EDGES, idx_f, rows_target_edges)

    summary = result.summary(run)
    texts = [f"STARTED: simulation of {scenario.name}, law {result.law} ({result.mode}), run {run} of {result.runs}, "
             f"dt {result.dt:g} s, {result.steps} steps"]
    t_ev = [times[0]]
    if summary.get("time_to_converge") is not None:
        texts.append(f"CONVERGED: max |b - b*| < {result.tolerance:g} at t = {summary['time_to_converge']:.3f} s")
        t_ev.append(summary["time_to_converge"])
    texts.append(f"STOPPED: simulation summary {json.dumps(summary)}")
    t_ev.append(times[-1])
    t_ev = np.asarray(t_ev, float)
    L.send_text(rec, "events/simulation", L.time_columns(t_ev, wall0 + t_ev), texts, ["INFO"] * len(texts))
