"""swarm_bridge.monitor: the pure grid sampler, link accounting and the live table, on synthetic states."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest

from controllers import metrics as M
from controllers import so3
from controllers.scenario import load_scenario
from swarm_bridge.bus import schema as S
from swarm_bridge.monitor import (FLAGS, AgentSample, LiveTable, MonitorCore, metrics_message,
                                  sample_from_state, summarize_rows)


@pytest.fixture(scope="module")
def cube8():
    return load_scenario("cube8")


def _samples(scn, p, R, t, **kw):
    return [AgentSample(agent=i, t_sim=t, p_ned=p[i], R_ned_body=R[i], **kw) for i in range(scn.n)]


def _trajectory(scn, T=2.0, rate=50.0, seed=3):
    """Poses interpolated from the perturbed start to the target; agents stamped with jitter."""
    p0, R0 = scn.initial_state()
    rng = np.random.default_rng(seed)
    ts = np.arange(0.0, T + 0.5, 1.0 / rate)  # then 0.5 s on the target
    out = []
    for t in ts:
        a = min(t / T, 1.0)
        p = (1 - a) * p0 + a * scn.p_target
        # attitude: R0 -> R* along the geodesic
        dR = np.stack([so3.log(R0[i].T @ scn.R_target[i]) for i in range(scn.n)])
        R = np.stack([R0[i] @ so3.exp(a * dR[i]) for i in range(scn.n)])
        jitter = rng.uniform(0, 0.3 / rate, scn.n)
        out.append((t, p, R, jitter))
    return out


def test_rows_equal_metrics_evaluate_at_grid_times(cube8):
    core = MonitorCore(cube8, grid_dt=0.1)
    traj = _trajectory(cube8)
    # remember the pose each agent had at each of its stamps, to rebuild "latest at or before t_k"
    stamped = []
    for t, p, R, jit in traj:
        for i in np.random.default_rng(int(t * 1000)).permutation(cube8.n):  # arrival order shuffled
            ti = t + jit[i]
            stamped.append((i, ti, p[i], R[i]))
            core.on_state(AgentSample(agent=int(i), t_sim=ti, p_ned=p[i], R_ned_body=R[i]))
    rows = core.rows
    assert len(rows) >= 19
    dts = np.diff([r.t_sim for r in rows])
    np.testing.assert_allclose(dts, 0.1, atol=1e-12)  # a fixed grid, no gaps
    for r in rows:
        p = np.empty((cube8.n, 3))
        R = np.empty((cube8.n, 3, 3))
        for i in range(cube8.n):
            cand = [(ti, pi, Ri) for (j, ti, pi, Ri) in stamped if j == i and ti <= r.t_sim + 1e-9]
            _, p[i], R[i] = max(cand, key=lambda c: c[0])
        ref = M.evaluate(p, R, cube8.bearing_edges, cube8.bearing_targets, cube8.distance_edges,
                         cube8.distance_targets, cube8.p_target)
        for k in ("bearing_error", "distance_error", "cost", "shape_error", "scale"):
            assert getattr(r, k) == pytest.approx(float(ref[k]), rel=1e-12, abs=1e-15), k
        np.testing.assert_allclose(r.centroid, ref["centroid"], rtol=0, atol=1e-12)
        e = M.bearing_errors(p, R, cube8.bearing_edges, cube8.bearing_targets)
        assert r.worst_agent == int(cube8.bearing_edges[int(np.argmax(e)), 0])
        assert r.n_reporting == cube8.n
    # the last grid row sits on the target: errors ~ 0
    assert rows[-1].bearing_error < 1e-9 and rows[-1].shape_error < 1e-9


def test_summary_is_summarize_over_the_rows(cube8):
    core = MonitorCore(cube8, grid_dt=0.1)
    for t, p, R, _ in _trajectory(cube8):
        for s in _samples(cube8, p, R, t):
            core.on_state(s)
    ser = core.series()
    got = summarize_rows(core)
    want = M.summarize(ser["t"], ser["bearing_error"], ser["distance_error"], ser["cost"], ser["shape_error"],
                       ser["scale"], ser["centroid"], tolerance=cube8.sim.tolerance)
    assert got == want
    assert got["converged"] is True
    assert 1.8 < got["time_to_converge"] <= 2.0 + 1e-9
    # the Metrics messages round-trip bit-exactly, so review sees the same series
    for k, r in enumerate(core.rows):
        m = S.Metrics.decode(metrics_message(r, k).encode(), n=cube8.n)
        assert (m.t_sim, m.bearing_error, m.shape_error, m.worst_agent) == (r.t_sim, r.bearing_error, r.shape_error, r.worst_agent)


def test_no_rows_until_everyone_reported_then_timeout_for_a_silent_agent(cube8):
    core = MonitorCore(cube8, grid_dt=0.1, wait_s=0.5)
    p, R = cube8.p_target, cube8.R_target
    for t in np.arange(0.0, 1.0, 0.02):  # agent 7 silent
        for s in _samples(cube8, p, R, t)[:-1]:
            assert core.on_state(s) == []
    assert core.rows == []
    core.on_state(AgentSample(agent=7, t_sim=1.0, p_ned=p[7], R_ned_body=R[7]))
    # first grid time at which all agents had a sample: ceil(max first stamp) = 1.0
    assert [r.t_sim for r in core.rows] == []  # agents 0..6 are still at 0.98 < 1.0
    for s in _samples(cube8, p, R, 1.0)[:-1]:
        core.on_state(s)
    assert [round(r.t_sim, 9) for r in core.rows] == [1.0]
    # now agent 3 stops reporting: rows continue once the newest time passes t_k + wait_s
    for t in np.arange(1.02, 2.0, 0.02):
        for s in _samples(cube8, p, R, t):
            if s.agent != 3:
                core.on_state(s)
    ts = [r.t_sim for r in core.rows]
    assert ts[-1] == pytest.approx(1.4, abs=1e-9)  # newest 1.98 >= 1.4 + 0.5, not 1.5 + 0.5
    assert core.rows[-1].n_reporting == cube8.n - 1  # agent 3's last pose is 1.0 s old
    assert core.rows[1].n_reporting == cube8.n


def test_link_counters_survive_a_restart_and_failsafes_count_rising_edges(cube8):
    core = MonitorCore(cube8, grid_dt=0.1)
    p, R = cube8.p_target, cube8.R_target

    def feed(i, t, sent, flags=0, lat=math.nan, rej=0):
        core.on_state(AgentSample(agent=i, t_sim=t, p_ned=p[i], R_ned_body=R[i], setpoints_sent=sent,
                                  flags=flags, latency_s=lat, payloads_rejected=rej))

    stale = FLAGS["STALE"] | FLAGS["HOLD"]
    feed(0, 0.0, 10, flags=stale)  # start-up STALE: not a failsafe event
    feed(0, 0.1, 20, lat=0.001)
    feed(0, 0.2, 30, flags=stale, lat=0.002)  # rising STALE: 1
    feed(0, 0.3, 40, flags=stale)  # still stale: no new event
    feed(0, 0.4, 50, lat=0.003, rej=2)
    feed(0, 0.5, 60, flags=FLAGS["HOLD"] | FLAGS["STOPPING"])  # stopping hold: not a failsafe
    feed(0, 0.6, 5, lat=0.004)  # restarted process: counters from 0 again
    feed(1, 0.1, 7, flags=FLAGS["MIN_SEPARATION"])  # first state of agent 1: start-up
    feed(1, 0.2, 8, flags=FLAGS["MIN_SEPARATION"] | FLAGS["GEOFENCE"])  # rising GEOFENCE: 1
    lf = core.link()
    assert lf.setpoints_sent == 60 + 5 + 8
    assert lf.payloads_rejected == 2
    assert lf.failsafe_events == 2
    assert list(core.failsafe_by_agent[:2]) == [1, 1]
    assert lf.latency_p50_ms == pytest.approx(2.5)
    assert lf.latency_p99_ms == pytest.approx(np.percentile([1, 2, 3, 4], 99))


def test_a_vehicle_leaving_offboard_while_armed_is_counted(cube8):
    """offboard_exits: a State without OFFBOARD after one with it, the vehicle still armed (the
    autopilot's offboard-loss failsafe, a pilot's mode switch); entering OFFBOARD, disarming,
    an agent's first State, and the agent's own landing or stop are not exits. It is in the
    summary's JSON fields."""
    core = MonitorCore(cube8, grid_dt=0.1)
    p, R = cube8.p_target, cube8.R_target
    armed, off = FLAGS["ARMED"], FLAGS["OFFBOARD"]

    def feed(i, t, flags):
        core.on_state(AgentSample(agent=i, t_sim=t, p_ned=p[i], R_ned_body=R[i], flags=flags))

    feed(0, 0.0, 0)
    feed(0, 0.1, off)  # OFFBOARD before arming
    feed(0, 0.2, off | armed)
    feed(0, 0.3, armed)  # left OFFBOARD, armed: 1
    feed(0, 0.4, off | armed)  # re-engaged
    feed(0, 0.5, off)  # disarmed in OFFBOARD: not an exit
    feed(1, 0.1, armed)  # first State of agent 1 without OFFBOARD: not an exit
    feed(1, 0.2, off | armed)
    feed(1, 0.3, armed | FLAGS["HOLD"])  # 2
    # the agent's own landing (AUTO.LAND / LAND while still armed) and its stop are not exits
    feed(2, 0.0, off | armed | FLAGS["FORMATION"])
    feed(2, 0.1, armed | FLAGS["LANDING"])
    feed(3, 0.0, off | armed)
    feed(3, 0.1, armed | FLAGS["HOLD"] | FLAGS["STOPPING"])
    lf = core.link()
    assert lf.offboard_exits == 2 and lf.failsafe_events == 0
    assert lf.as_dict()["offboard_exits"] == 2


def test_nonfinite_or_foreign_states_are_rejected(cube8):
    core = MonitorCore(cube8)
    p, R = cube8.p_target, cube8.R_target
    core.on_state(AgentSample(agent=99, t_sim=0.0, p_ned=p[0], R_ned_body=R[0]))
    core.on_state(AgentSample(agent=0, t_sim=0.0, p_ned=np.full(3, np.nan), R_ned_body=R[0]))
    assert core.states_rejected == 2 and core.states_received == 0


def test_sample_from_state_roundtrip(cube8):
    q = so3.matrix_to_quat_wxyz(cube8.R_target[2])
    st = S.State(agent=2, seq=4, t_sim=1.5, t_wall=1e9, p_ned=np.array([1.0, 2.0, -3.0]), q_ned_body=q,
                 sp_v_ned=np.array([0.1, 0.2, 0.3]), sp_yaw_rate=0.0, loop_latency=0.002, loop_period=0.02,
                 setpoints_sent=11, rejected=1, stale=2, dropped=3, flags=S.STATE_OFFBOARD | S.STATE_ARMED)
    s = sample_from_state(S.State.decode(st.encode(), n=cube8.n))
    assert (s.agent, s.t_sim, s.setpoints_sent, s.payloads_rejected, s.stale_count, s.measurements_dropped) == (2, 1.5, 11, 1, 2, 3)
    np.testing.assert_allclose(s.R(), cube8.R_target[2], atol=1e-12)
    assert s.latency_s == 0.002 and s.setpoint_finite


def test_live_table_plain_lines_and_tty_redraw(cube8):
    core = MonitorCore(cube8)
    clock = [0.0]
    out = io.StringIO()
    table = LiveTable(out, period_s=0.5, tty=False, clock=lambda: clock[0])
    assert table.maybe_render(core, t_sim=0.0)
    assert "waiting for agents (0/8 reporting)" in out.getvalue()
    for t in (0.0, 0.1):
        for s in _samples(cube8, *cube8.initial_state(), t):
            core.on_state(s)
    assert not table.maybe_render(core)  # rate limited to period_s
    clock[0] = 0.6
    assert table.maybe_render(core)
    last = out.getvalue().splitlines()[-1]
    assert "max bearing err" in last and "worst agent" in last and "agents 8/8" in last
    assert "\x1b" not in out.getvalue()
    tty_out = io.StringIO()
    tt = LiveTable(tty_out, tty=True, clock=lambda: clock[0])
    tt.maybe_render(core, force=True)
    tt.maybe_render(core, force=True)
    text = tty_out.getvalue()
    assert f"\x1b[{cube8.n + 2}F" in text  # second draw moves up over the first (header+columns+8 rows)


def test_r3s1_mode_measures_level_bearings_and_ignores_tilt():
    scn = load_scenario("pyramid5")
    core = MonitorCore(scn, grid_dt=0.1, mode="r3s1")
    se3 = MonitorCore(scn, grid_dt=0.1, mode="se3")
    rng = np.random.default_rng(5)
    # the target positions and yaws, with each vehicle tilted (roll/pitch up to 10 deg) as a multirotor
    _, _, yaw = so3.matrix_to_euler_zyx(scn.R_target)
    tilt = so3.euler_zyx_to_matrix(rng.uniform(-0.17, 0.17, scn.n), rng.uniform(-0.17, 0.17, scn.n), yaw)
    for t in (0.0, 0.1, 0.2):
        for c in (core, se3):
            for s in _samples(scn, scn.p_target, tilt, t):
                c.on_state(s)
    assert core.rows and core.rows[-1].bearing_error < 1e-12  # level bearings are on target
    assert se3.rows[-1].bearing_error > 1e-2  # the body-frame ones see the tilt
    # and the r3s1 row equals metrics.evaluate on yaw-only attitudes with level targets
    from controllers.laws import level_bearing_targets
    p_off = scn.p_target + rng.normal(0.0, 0.1, (scn.n, 3))
    ref = M.evaluate(p_off, so3.yaw_matrix(yaw), scn.bearing_edges,
                     level_bearing_targets(scn.p_target, yaw, scn.bearing_edges), p_target=scn.p_target)
    c2 = MonitorCore(scn, grid_dt=0.1, mode="r3s1")
    for s in _samples(scn, p_off, tilt, 0.0):
        c2.on_state(s)
    assert float(ref["bearing_error"]) > 1e-3
    assert c2.rows[-1].bearing_error == pytest.approx(float(ref["bearing_error"]), rel=1e-12)


def test_latency_is_split_at_the_moment_every_agent_is_in_control():
    """Start-up latencies (before every agent reported OFFBOARD without HOLD) are reported apart."""
    tetra4 = load_scenario("tetra4")
    core = MonitorCore(tetra4, grid_dt=0.1)
    p, R = tetra4.p_target, tetra4.R_target
    ctl, hold = FLAGS["OFFBOARD"], FLAGS["OFFBOARD"] | FLAGS["HOLD"]
    startup_ms, steady_ms = [100.0, 50.0, 30.0, 20.0, 10.0], [1.0, 2.0, 3.0, 1.5]
    # agents 0..2 in control early, agent 3 holding: still start-up
    for k, lat in enumerate(startup_ms[:4]):
        core.on_state(AgentSample(agent=k % 3, t_sim=0.1 * k, p_ned=p[k % 3], R_ned_body=R[k % 3],
                                  flags=ctl, latency_s=lat * 1e-3))
    core.on_state(AgentSample(agent=3, t_sim=0.4, p_ned=p[3], R_ned_body=R[3], flags=hold, latency_s=startup_ms[4] * 1e-3))
    assert not core.steady
    core.on_state(AgentSample(agent=3, t_sim=0.5, p_ned=p[3], R_ned_body=R[3], flags=ctl, latency_s=steady_ms[0] * 1e-3))
    assert core.steady
    for k, lat in enumerate(steady_ms[1:]):  # a later HOLD (stopping) does not bring start-up back
        core.on_state(AgentSample(agent=k, t_sim=0.6 + 0.1 * k, p_ned=p[k], R_ned_body=R[k], flags=hold,
                                  latency_s=lat * 1e-3))
    lf = core.link()
    assert lf.latency_startup_p99_ms == pytest.approx(np.percentile(startup_ms, 99))
    assert lf.latency_steady_p50_ms == pytest.approx(np.percentile(steady_ms, 50))
    assert lf.latency_steady_p99_ms == pytest.approx(np.percentile(steady_ms, 99))
    assert lf.latency_p99_ms == pytest.approx(np.percentile(startup_ms + steady_ms, 99))
    d = lf.as_dict()
    assert d["latency_steady_p99_ms"] == pytest.approx(lf.latency_steady_p99_ms)
    assert d["latency_startup_p50_ms"] == pytest.approx(np.percentile(startup_ms, 50))


def test_converged_for_counts_only_the_current_streak_with_every_agent_reporting():
    from swarm_bridge.monitor import MetricsRow, converged_for

    def row(t, be, n_rep=4):
        return MetricsRow(t_sim=t, bearing_error=be, distance_error=0.0, cost=0.0, shape_error=0.0, scale=1.0,
                          centroid=np.zeros(3), n_reporting=n_rep, worst_agent=0)

    tol = 1e-3
    assert converged_for([], tol, 4) == 0.0
    rows = [row(0.1 * k, 1e-4) for k in range(10)]
    assert converged_for(rows, tol, 4) == pytest.approx(0.9)
    rows[4] = row(0.4, 2e-3)  # a break: the streak restarts at 0.5
    assert converged_for(rows, tol, 4) == pytest.approx(0.4)
    rows[7] = row(0.7, 1e-4, n_rep=3)  # an agent silent: not converged there
    assert converged_for(rows, tol, 4) == pytest.approx(0.1)
    rows.append(row(1.0, 5e-3))  # the newest row is not converged
    assert converged_for(rows, tol, 4) == 0.0
