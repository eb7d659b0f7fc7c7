"""Batch simulator of the formation kinematics, many initial conditions in one call.

Kinematics (body-frame inputs, the seed's):  dp_i/dt = R_i v_i,  dR_i/dt = R_i hat(w_i).
Integration, fixed step dt, exact on the group for the rotation:
    p_{k+1} = p_k + R_k v_k dt              (explicit Euler in R^3)
    R_{k+1} = R_k exp(hat(w_k dt))          (exact for w constant over the step)
Saturation before integrating (see `_saturate`): by default "uniform", one factor for all
agents of a run, alpha = min(1, max_speed / max_i |v_i|, max_rate / max_i |w_i|), v <- alpha v, w <- alpha w:
a time rescaling of the law's vector field, so the saturated trajectories are the unsaturated
ones (same invariants: centroid, and scale up to O(dt)) and every |v_i| <= max_speed,
|w_i| <= max_rate. "per_agent": v_i <- v_i min(1, max_speed / |v_i|), w_i likewise, what a
vehicle's own limiter does; it breaks the exact centroid invariance.

R^3 x S^1 mode (multirotors): R_i = Rz(psi_i); the law (`laws.LAWS_R3S1`) returns the level-frame
velocity v_level and the yaw rate; p_{k+1} = p_k + Rz(psi_k) v_level dt, psi_{k+1} = psi_k + psi_dot dt
(exact on S^1). Bearings and their targets are then level-frame ones.

Vectorization over runs: `runs` copies of the n-agent formation are ONE disjoint graph of
runs * n agents (edges of run r offset by r * n), so the stacked law is called once per step
for all runs. No Python loop over agents, edges or runs inside a step. Large batches are cut
into chunks of about 1000 agents (`default_chunk_runs`), integrated one after the other: the
per-edge arrays then stay in cache (`swarm-bridge bench` times the 1000-run batch).

Sensors (optional, from a seeded generator): each bearing b_ij is perturbed in its tangent
plane, b~ = normalize(b + sigma (I - b b^T) xi), xi ~ N(0, I) (sigma = angular std per axis,
rad); each range r~ = r + N(0, range_noise); each measurement is dropped with probability
`dropout`; an edge is unseen when j is outside the camera cone (half angle fov/2 about body +x)
or beyond max_range. The law then runs on the measurements (`laws.from_measurements`, 0/1
weights). Distance edges use the tail's measured relative position r~ b~.

Metrics are recorded every `record_every` steps (and at the final step) for every run.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from . import laws, metrics, so3
from .measurement import SensorSpec
from .sim_steps import _exp_so3, _offset_edges, _saturate, _Sensors  # noqa: F401  (tests reach them here)

__all__ = ["SimResult", "simulate", "simulate_scenario", "default_record_every", "memory_estimate", "MODES"]

MODES = ("se3", "r3s1")
SATURATIONS = ("uniform", "per_agent", "none")


@dataclass
class SimResult:
    """Output of `simulate`. Series are per run: (runs, T) over the recorded times (T,).

    times (T,) s; bearing_error, distance_error, cost, shape_error, scale (runs, T);
    centroid (runs, T, 3) NED m; p0 / p (runs, n, 3) initial / final positions NED m;
    R0 / R (runs, n, 3, 3) initial / final attitudes body->NED (yaw-only in r3s1 mode);
    trajectory_p (runs, T, n, 3) and trajectory_R (runs, T, n, 3, 3) when requested, else None.
    """

    law: str
    mode: str
    dt: float
    steps: int
    record_every: int
    tolerance: float
    times: np.ndarray
    bearing_error: np.ndarray
    distance_error: np.ndarray
    cost: np.ndarray
    shape_error: np.ndarray
    scale: np.ndarray
    centroid: np.ndarray
    p0: np.ndarray
    R0: np.ndarray
    p: np.ndarray
    R: np.ndarray
    p_target: np.ndarray | None = None
    trajectory_p: np.ndarray | None = None
    trajectory_R: np.ndarray | None = None
    wall_time_s: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def runs(self) -> int:
        return int(self.p.shape[0])

    @property
    def scale_target(self) -> float | None:
        return None if self.p_target is None else float(metrics.scale(self.p_target))

    def summary(self, run: int | None = None) -> dict[str, Any]:
        """`metrics.summarize` of one run (run index), or `metrics.summarize_runs` of all
        (run=None and runs > 1), plus wall_time_s."""
        if run is None and self.runs == 1:
            run = 0
        args = (self.times,)
        if run is not None:
            out = metrics.summarize(self.times, self.bearing_error[run], self.distance_error[run],
                                    self.cost[run], self.shape_error[run], self.scale[run],
                                    self.centroid[run], self.tolerance, self.steps, self.scale_target)
        else:
            out = metrics.summarize_runs(*args, self.bearing_error, self.distance_error, self.cost,
                                         self.shape_error, self.scale, self.centroid, self.tolerance,
                                         self.steps, self.scale_target)
        out["wall_time_s"] = float(self.wall_time_s)
        return out


def default_record_every(dt: float, interval: float = 0.05) -> int:
    """Steps between metric samples for a sampling interval of about `interval` seconds."""
    return max(1, int(round(interval / dt)))


def _record_interval(dt: float, runs: int, n: int, record_every: int | None) -> int:
    """Steps between metric samples: `record_every`, else every 0.1 s (0.25 s when runs * n > 512)."""
    if record_every is None:
        return default_record_every(dt, 0.1 if runs * n <= 512 else 0.25)
    return max(1, int(record_every))


def memory_estimate(runs: int, n: int, m: int, duration: float, dt: float, record_every: int | None = None,
                    trajectory: bool = False) -> int:
    """Bytes `simulate` (with `Scenario.initial_states`) holds at its peak for `runs` runs of n
    agents and m edges: the metric series (8 floats per run and sample), the trajectories
    (12 n floats per run and sample), the list of sample steps, the states (initial, working,
    final: 4 copies of 12 n floats per run) and one chunk's per-step arrays (a generous 16
    floats per agent and per edge coordinate). An upper estimate, to refuse what cannot fit."""
    steps = max(1, int(round(duration / dt)))
    k_rec = _record_interval(dt, runs, n, record_every)
    T = steps // k_rec + 2
    floats = runs * T * (8 + (12 * n if trajectory else 0)) + 4 * runs * n * 12
    floats += min(runs, default_chunk_runs(n)) * (12 * n + 6 * m) * 16
    return 8 * floats + 40 * T


def default_chunk_runs(n: int, agents_per_chunk: int = 1000) -> int:
    """Runs integrated together: about 1000 agents keeps every per-edge array in cache (a
    larger stacked graph spills them to memory on every step)."""
    return max(1, agents_per_chunk // max(1, n))


def simulate(
    p0: np.ndarray,
    R0: np.ndarray,
    bearing_edges: np.ndarray,
    bearing_targets: np.ndarray,
    distance_edges: np.ndarray | None = None,
    distance_targets: np.ndarray | None = None,
    *,
    law: str = "gradient",
    duration: float = 60.0,
    dt: float = 0.005,
    k_bearing: float = 1.0,
    k_distance: float = 1.0,
    max_speed: float = math.inf,
    max_rate: float = math.inf,
    per_agent_saturation: bool = False,
    tolerance: float = 1e-3,
    p_target: np.ndarray | None = None,
    mode: str = "se3",
    sensors: SensorSpec | None = None,
    seed: int = 0,
    record_every: int | None = None,
    trajectory: bool = False,
    chunk_runs: int | None = None,
    progress: Callable[[float], None] | None = None,
) -> SimResult:
    """Integrate `runs` initial conditions of one formation together.

    p0 (runs, n, 3) or (n, 3) NED m; R0 (runs, n, 3, 3) or (n, 3, 3) body->NED;
    bearing_edges (m, 2), bearing_targets (m, 3) b*_ij in the body frame of i (in r3s1 mode:
    in the yaw-aligned level frame, see `laws.level_bearing_targets`); distance_edges (k, 2),
    distance_targets (k,) m. sensors: the sensor model's parameters (controllers.measurement.SensorSpec;
    None: exact, full measurements). law: a key of `laws.LAWS`, or (se3, exact sensors only) a callable
    with the laws' signature f(p, R, be, bt, de, dt, k_bearing, k_distance) -> (v_body, w_body). mode: "se3" or "r3s1" (R0 is reduced
    to its yaw). steps = round(duration / dt). Metrics every `record_every` steps (default:
    every 0.1 s, 0.25 s when runs * n > 512) and at the last step. Runs are integrated in
    chunks of `chunk_runs` (default `default_chunk_runs(n)`), each chunk one stacked graph;
    runs never interact, so results do not depend on the chunking (noise aside: chunk c draws
    from default_rng([seed, c])). progress(fraction) is called about 100 times.
    """
    sensors = SensorSpec() if sensors is None else sensors
    if callable(law):
        if mode != "se3" or not sensors.exact:
            raise ValueError("a callable law needs mode='se3' and exact sensors")
    elif law not in laws.LAWS:
        raise ValueError(f"unknown law {law!r} (one of: {', '.join(laws.LAWS)})")
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r} (one of: {', '.join(MODES)})")
    if not (dt > 0 and duration > 0):
        raise ValueError("dt and duration must be > 0")
    p0 = np.asarray(p0, dtype=float)
    R0 = np.asarray(R0, dtype=float)
    if p0.ndim == 2:
        p0, R0 = p0[None], R0[None]
    runs, n = p0.shape[0], p0.shape[1]
    if p0.shape != (runs, n, 3) or R0.shape != (runs, n, 3, 3):
        raise ValueError(f"p0 / R0 must have shapes (runs, n, 3) / (runs, n, 3, 3), got {p0.shape} / {R0.shape}")
    if mode == "r3s1":
        R0 = so3.yaw_matrix(so3.yaw_of(R0))
    steps = max(1, int(round(duration / dt)))
    k_rec = _record_interval(dt, runs, n, record_every)
    rec_steps = list(range(0, steps + 1, k_rec))
    if rec_steps[-1] != steps:
        rec_steps.append(steps)
    T = len(rec_steps)
    cr = default_chunk_runs(n) if chunk_runs is None else max(1, int(chunk_runs))
    chunks = [(a, min(runs, a + cr)) for a in range(0, runs, cr)]

    series = {k: np.empty((runs, T)) for k in ("bearing_error", "distance_error", "cost", "shape_error", "scale")}
    series["centroid"] = np.empty((runs, T, 3))
    if trajectory:
        series["trajectory_p"] = np.empty((runs, T, n, 3))
        series["trajectory_R"] = np.empty((runs, T, n, 3, 3))
    p_final = np.empty((runs, n, 3))
    R_final = np.empty((runs, n, 3, 3))
    common = dict(
        be=np.asarray(bearing_edges, dtype=np.intp).reshape(-1, 2),
        bt=np.asarray(bearing_targets, dtype=float).reshape(-1, 3),
        de=np.zeros((0, 2), dtype=np.intp) if distance_edges is None else np.asarray(distance_edges, dtype=np.intp).reshape(-1, 2),
        dtg=np.zeros(0) if distance_targets is None else np.asarray(distance_targets, dtype=float).reshape(-1),
        law=law, mode=mode, dt=float(dt), steps=steps, rec_steps=rec_steps, k_bearing=k_bearing,
        k_distance=k_distance, max_speed=max_speed, max_rate=max_rate, per_agent=per_agent_saturation,
        p_target=None if p_target is None else np.asarray(p_target, dtype=float), trajectory=trajectory,
    )
    t_wall = time.perf_counter()
    for c, (a, b) in enumerate(chunks):
        chunk_sensors = _Sensors(np.random.default_rng([seed, c]), sensors)
        sub = None
        if progress is not None:
            def sub(f, a=a, b=b):
                progress((a + f * (b - a)) / runs)
        _integrate(p0[a:b], R0[a:b], chunk_sensors, {k: v[a:b] for k, v in series.items()}, p_final[a:b],
                   R_final[a:b], progress=sub, **common)
    wall = time.perf_counter() - t_wall
    if progress is not None:
        progress(1.0)
    return SimResult(
        law=law if isinstance(law, str) else getattr(law, "__name__", "custom"), mode=mode, dt=float(dt), steps=steps, record_every=k_rec, tolerance=float(tolerance),
        times=np.asarray(rec_steps, dtype=float) * dt, p0=p0.copy(), R0=R0.copy(), p=p_final, R=R_final,
        p_target=common["p_target"], wall_time_s=wall,
        info={"chunk_runs": cr}, **series,
    )


def _integrate(p0, R0, sensors, out, p_final, R_final, *, be, bt, de, dtg, law, mode, dt, steps, rec_steps,
               k_bearing, k_distance, max_speed, max_rate, per_agent, p_target, trajectory, progress) -> None:
    """One chunk of runs as one stacked disjoint graph; writes into the views in `out`."""
    runs, n = p0.shape[0], p0.shape[1]
    E = _offset_edges(be, runs, n)
    BT = np.tile(bt, (runs, 1))
    DE = _offset_edges(de, runs, n)
    DT = np.tile(dtg, runs)
    N = runs * n
    P = p0.reshape(N, 3).copy()
    RR = R0.reshape(N, 3, 3).copy()
    if callable(law):
        law_fn = law
        yaw = None
    elif mode == "se3":
        law_fn = laws.LAWS[law]
        yaw = None
    else:
        law_fn = laws.LAWS_R3S1[law]
        yaw = so3.yaw_of(RR)
    # Only a range limit (no noise, dropout or cone): the exact law applies whenever every
    # edge is provably in range, |p_i - p_j| <= 2 max_i |p_i - c_run|; checked every step.
    range_only = (sensors.active and sensors.sigma_b == 0 and sensors.sigma_r == 0 and sensors.dropout == 0
                  and sensors.cos_half_fov is None)
    use_sensors = sensors.active and not callable(law)
    prog_every = max(1, steps // 100)
    next_rec = 0
    next_range_check = 0
    in_range = False
    for k in range(steps + 1):
        if k == rec_steps[next_rec]:
            pv, Rv = P.reshape(runs, n, 3), RR.reshape(runs, n, 3, 3)
            m = metrics.evaluate(pv, Rv, be, bt, de, dtg, p_target)
            for key in ("bearing_error", "distance_error", "cost", "shape_error", "scale", "centroid"):
                out[key][:, next_rec] = m[key]
            if trajectory:
                out["trajectory_p"][:, next_rec] = pv
                out["trajectory_R"][:, next_rec] = Rv
            next_rec += 1
        if k == steps:
            break
        measured = use_sensors
        if range_only:
            if k >= next_range_check:
                pv = P.reshape(runs, n, 3)
                x = pv - pv.mean(axis=1, keepdims=True)
                bound = 2.0 * math.sqrt(float(np.einsum("rnk,rnk->rn", x, x).max()))
                in_range = bound <= sensors.max_range
                # every |p_i - c| moves at most 2 max_speed dt per step (saturated speeds), so the
                # bound grows at most 4 max_speed dt per step: no need to look again before then.
                gap = sensors.max_range - bound
                next_range_check = k + 1 + (int(gap / (4.0 * max_speed * dt)) if in_range and math.isfinite(max_speed) else 0)
            measured = not in_range
        if measured:
            b, r, wb = sensors.measure(P, RR, E)
            if len(DE):
                bd, rd, wd = sensors.measure(P, RR, DE)
                ud = bd * rd[:, None]
            else:
                ud, wd = None, None
            v, w = laws.from_measurements(law, RR, E, b, r, BT, DE, ud, DT, k_bearing, k_distance, wb, wd)
            if mode == "r3s1":
                w = w[:, 2]
        elif mode == "se3":
            v, w = law_fn(P, RR, E, BT, DE, DT, k_bearing, k_distance)
        else:
            v, w = law_fn(P, yaw, E, BT, DE, DT, k_bearing, k_distance)  # (v_level, yaw_rate)
        v, w = _saturate(v, w, runs, max_speed, max_rate, per_agent)
        P += np.einsum("nij,nj->ni", RR, v) * dt  # p <- p + R v dt (R = Rz(psi) in r3s1 mode)
        if mode == "se3":
            RR = RR @ _exp_so3(w * dt)  # R <- R exp(hat(w dt))
            if k % 2000 == 1999:
                RR = so3.orthonormalize(RR)  # round-off only (~1e-13); keeps R in SO(3) forever
        else:
            yaw += w * dt  # psi <- psi + psi_dot dt
            RR = so3.yaw_matrix(yaw)
        if progress is not None and k % prog_every == 0:
            progress(k / steps)
    p_final[:] = P.reshape(runs, n, 3)
    R_final[:] = RR.reshape(runs, n, 3, 3)


def simulate_scenario(scenario, *, law: str | None = None, duration: float | None = None, dt: float | None = None,
                      runs: int = 1, first_run: int = 0, seed: int | None = None, mode: str = "se3",
                      ideal_sensors: bool = False, saturation: str = "uniform", record_every: int | None = None,
                      trajectory: bool = False, progress: Callable[[float], None] | None = None) -> SimResult:
    """`simulate` a `controllers.scenario.Scenario` with its control, sensors and sim settings.

    Overrides: law, duration, dt. Runs r = first_run .. first_run + runs - 1 start from
    `scenario.initial_states` (seeded per run). seed: the sensor-noise generator's seed
    (default: the scenario's initial seed). ideal_sensors: ignore [sensors] (exact, full
    measurements). saturation: "uniform" (default), "per_agent" or "none": how
control.max_speed / max_rate are applied (see `_saturate`).
    """
    if saturation not in SATURATIONS:
        raise ValueError(f"unknown saturation {saturation!r} (one of: {', '.join(SATURATIONS)})")
    c, s = scenario.control, scenario.sensors
    p0, R0 = scenario.initial_states(runs, first_run=first_run)
    if mode == "r3s1":
        yaw_t = np.arctan2(scenario.R_target[:, 1, 0], scenario.R_target[:, 0, 0])
        bt = laws.level_bearing_targets(scenario.p_target, yaw_t, scenario.bearing_edges)
    else:
        bt = scenario.bearing_targets
    result = simulate(
        p0, R0, scenario.bearing_edges, bt, scenario.distance_edges, scenario.distance_targets,
        law=law or c.law, duration=duration or scenario.sim.duration, dt=dt or scenario.sim.dt,
        k_bearing=c.k_bearing, k_distance=c.k_distance,
        max_speed=c.max_speed if saturation != "none" else math.inf,
        max_rate=c.max_rate if saturation != "none" else math.inf,
        per_agent_saturation=saturation == "per_agent",
        tolerance=scenario.sim.tolerance, p_target=scenario.p_target, mode=mode,
        seed=scenario.initial_seed if seed is None else seed, record_every=record_every,
        sensors=None if ideal_sensors else SensorSpec.from_config(s), trajectory=trajectory, progress=progress,
    )
    result.info.update(scenario=scenario.name, runs_first=first_run)
    return result
