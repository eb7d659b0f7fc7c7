"""Bus traffic of a rehearsal, made from a batch simulation, fed to the recorder's own writer.

`record_like_a_rehearsal(scenario, path, duration)` simulates the scenario, turns the
trajectory into the messages a rehearsal's processes publish (State at the simulator's record
rate with the autopilot pose unknown for the first PRE_POSE_S, Camera from t = 0 with the
exact body-frame bearings, Share, the monitor's Metrics, agent Events, liveliness) and writes
them with `RecorderCore` in flushes of FLUSH_S, exactly the code `swarm-bridge record` runs, to
a FileSink with the recorder's blueprint. It is how the tests get a lattice100 recording: a
live 100-vehicle rehearsal (100 agent processes) does not fit this 2-core machine.
"""

from __future__ import annotations

import math

import numpy as np

PRE_POSE_S = 0.5  # the agents' State carries no pose (NaN) before this: the autopilot pose is not in yet
FLUSH_S = 0.5


def record_like_a_rehearsal(scenario, path, duration: float = 3.0, flush_s: float = FLUSH_S,
                            write_s: float | None = None):
    """Write the recording; returns (core summary, sim result). The core flushes every flush_s
    and writes the file every write_s (default: at every flush) of the traffic's sim time."""
    import rerun as rr

    from controllers import metrics as M, simulator, so3
    from swarm_bridge.bus import schema as S
    from swarm_bridge.recording import layout as L
    from swarm_bridge.recording.recorder import RecorderCore

    res = simulator.simulate_scenario(scenario, duration=duration, trajectory=True)
    P = np.asarray(res.trajectory_p[0])  # (T, n, 3)
    Rm = np.asarray(res.trajectory_R[0])
    Q = so3.matrix_to_quat_wxyz(Rm)
    t = np.asarray(res.times, float)
    n = scenario.n
    be = np.asarray(scenario.bearing_edges).reshape(-1, 2)
    rec = rr.RecordingStream(L.APP_ID, recording_id=f"traffic-{scenario.name}")
    rec.set_sinks(rr.FileSink(str(path)), default_blueprint=L.blueprint(p_start=P[0]))
    core = RecorderCore(formation=S.Formation.from_scenario(scenario), meta={"tolerance": scenario.sim.tolerance},
                        outputs=[(rec, math.inf)])  # written when this loop says so (sim time)
    wall0 = 1.8e9
    for i in range(n):
        core.on_liveliness(f"sb/run/alive/agent/{i}", True, wall0)
    next_flush = flush_s
    write_s = flush_s if write_s is None else write_s
    next_write = write_s
    for k, tk in enumerate(t):
        tw = wall0 + tk
        for i in range(n):
            posed = tk >= PRE_POSE_S
            core.on_message("state", S.State(
                agent=i, seq=k, t_sim=tk, t_wall=tw, p_ned=P[k, i] if posed else np.full(3, np.nan),
                q_ned_body=Q[k, i] if posed else np.full(4, np.nan), v_body_cmd=np.full(3, 0.01 * i),
                w_body_cmd=np.full(3, -0.01 * i), max_bearing_error=float(res.bearing_error[0][k]),
                loop_latency=0.002 + 1e-4 * i, loop_period=0.02, setpoints_sent=k + 1, dropped=k // 20,
                flags=S.STATE_OFFBOARD | S.STATE_ARMED, flight_mode="OFFBOARD" if posed else "HOLD"))
            mine = be[:, 0] == i
            if mine.any():
                b, _ = M.bearings(P[k], Rm[k], be[mine])
                core.on_message("camera", S.Camera(agent=i, seq=k, t_sim=tk, t_wall_pub=tw, ids=be[mine][:, 1],
                                                   b_body=b, std_rad=np.zeros(len(b))))
                if k % 5 == 0:
                    m = int(mine.sum())
                    core.on_message("share", S.Share(agent=i, seq=k, t_sim=tk, t_meas=tk, q_ned_body=Q[k, i],
                                                     ids=be[mine][:, 1], flags=np.ones(m, np.int64), b_body=b,
                                                     r_m=np.full(m, np.nan), bstar_body=scenario.bearing_targets[mine],
                                                     dstar_m=np.full(m, np.nan)))
        c = P[k].mean(axis=0)
        core.on_message("metrics", S.Metrics(
            t_sim=tk, bearing_error=float(res.bearing_error[0][k]), distance_error=float(res.distance_error[0][k]),
            cost=float(res.cost[0][k]), shape_error=float(res.shape_error[0][k]), scale=float(res.scale[0][k]),
            centroid=c, n_reporting=n, seq=k))
        if k == 1:
            core.on_message("event", S.Event(source=0, t_sim=tk, level=30, code=S.EventCode.HOLD, text="hold: test"))
        if tk >= next_flush:
            write = tk >= next_write - 1e-9
            core.flush(force=write)
            next_flush = tk + flush_s
            if write:
                next_write = tk + write_s
    core.note("STOPPED: recorder (test traffic)")
    core.flush()
    summary = core.summary()
    core.log_summary(summary)
    rec.flush()
    rec.disconnect()
    return summary, res
