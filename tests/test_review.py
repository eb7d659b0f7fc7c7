"""review and the layout writers, in process (no subprocess except `rerun rrd verify`):
simulation .rrd round trip (log_simulation and `swarm-bridge simulate --rrd`) gives the
simulation's own summary; a recording written by RecorderCore with a metric series we choose
gives summarize()'s values; poses are stored as x, y, z, w (converted from the bus's w, x, y, z);
arrows are -b L (current distance) and the static -b* d*, in the body frame; bad files are one line,
exit 2; --plot writes a PNG.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controllers import metrics as M, simulator, so3
from controllers.scenario import load_scenario
from swarm_bridge import cli
from swarm_bridge.bus import schema as S

RERUN = str(Path(sys.executable).with_name("rerun"))
pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    home = tmp_path_factory.mktemp("home")
    e = dict(os.environ, HOME=str(home))
    subprocess.run([RERUN, "analytics", "disable"], env=e, capture_output=True, timeout=60)
    return e


def verify(env, path) -> int:
    return subprocess.run([RERUN, "rrd", "verify", str(path)], capture_output=True, env=env, timeout=120).returncode


def review_json(path, capsys) -> dict:
    capsys.readouterr()
    assert cli.main(["review", str(path), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_log_simulation_round_trip(env, tmp_path, capsys):
    from swarm_bridge.recording import sim_log

    sc = load_scenario("cube8")
    res = simulator.simulate_scenario(sc, duration=12.0, trajectory=True)
    path = sim_log.log_simulation(res, sc, tmp_path / "sim.rrd")
    assert verify(env, path) == 0
    rep = review_json(path, capsys)
    exp = res.summary()
    exp.pop("wall_time_s")
    for key, val in exp.items():
        assert rep[key] == val, key
    assert rep["source"] == "simulation" and rep["scenario"] == "cube8"
    assert rep["n_agents"] == 8 and rep["agents"] == list(range(8))
    assert rep["duration_s"] == pytest.approx(12.0, abs=1e-9)
    assert rep["metrics_samples"] == len(res.times)

    import rerun as rr

    # the blueprint is in the file: a 3D view beside time series (and the event log)
    reader = rr.chunk.RrdReader(str(path))
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
    kinds = set()
    for ch in reader.stream(store=reader.blueprints()[0]).collect().stream():
        rb = ch.to_record_batch()
        if "ViewBlueprint:class_identifier" in rb.schema.names:
            kinds.update(v[0] for v in rb.column("ViewBlueprint:class_identifier").to_pylist())
    assert {"3D", "TimeSeries", "TextLog"} <= kinds

    from swarm_bridge.recording import review as RV

    rec = RV.load(path)
    t, p, q_xyzw = rec.poses(3)
    assert len(t) == len(res.times)
    np.testing.assert_allclose(p, res.trajectory_p[0, :, 3], atol=1e-5)  # float32 in rerun
    R = so3.quat_wxyz_to_matrix(so3.quat_xyzw_to_wxyz(q_xyzw))
    np.testing.assert_allclose(R, res.trajectory_R[0, :, 3], atol=1e-6)


def test_simulate_command_rrd_round_trip(tmp_path, capsys):
    rrd = tmp_path / "cmd.rrd"
    capsys.readouterr()
    assert cli.main(["simulate", "cube8", "--duration", "6", "--rrd", str(rrd), "--json"]) == 0
    sim = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rep = review_json(rrd, capsys)
    for key in M.SUMMARY_KEYS:
        assert rep[key] == sim[key], key


def _core(path, formation=None, meta=None):
    import rerun as rr

    from swarm_bridge.recording import layout as L
    from swarm_bridge.recording.recorder import RecorderCore

    rec = rr.RecordingStream(L.APP_ID, recording_id="t")
    rec.set_sinks(rr.FileSink(str(path)))
    return rec, RecorderCore(rec, formation, meta=meta)


def test_core_recording_metrics_poses_and_arrows(env, tmp_path, capsys):
    """A metric series and states we choose, written by RecorderCore: review gives summarize()'s
    values; the pose quaternion is stored x, y, z, w; the arrows are -b L and -b* L (body)."""
    sc = load_scenario("cube8")
    form = S.Formation.from_scenario(sc)
    path = tmp_path / "core.rrd"
    rec, core = _core(path, form, {"tolerance": 0.05})
    rng = np.random.default_rng(3)
    p, R = sc.initial_state()
    q = so3.matrix_to_quat_wxyz(R)
    T = 60
    ser = {k: rng.random(T) for k in ("bearing_error", "distance_error", "cost", "shape_error", "scale")}
    ser["bearing_error"] = np.linspace(0.2, 0.0, T)
    cen = rng.normal(size=(T, 3))
    t = 0.1 * np.arange(T) + 1.0 / 3.0  # not exact in ns: review must use the float64 t_sim
    for k in range(T):
        for i in range(sc.n):
            core.on_message("state", S.State.decode(S.State(agent=i, seq=k, t_sim=t[k], t_wall=1.7e9 + t[k],
                                                            p_ned=p[i], q_ned_body=q[i]).encode()))
        core.on_message("metrics", S.Metrics(t_sim=t[k], centroid=cen[k], n_reporting=8, seq=k,
                                             **{name: ser[name][k] for name in ser}))
        if k == T // 2:
            core.flush()
    be = sc.bearing_edges
    mine = be[:, 0] == 2
    b, r = M.bearings(p, R, be[mine])
    core.on_message("camera", S.Camera(agent=2, seq=0, t_sim=t[-1], t_wall_pub=1.7e9, ids=be[mine][:, 1], b_body=b,
                                       std_rad=np.zeros(len(b))))
    core.flush()
    summ = core.summary()
    core.log_summary(summ)
    rec.flush()
    rec.disconnect()
    assert summ["logged"]["state"] == T * sc.n and summ["logged"]["metrics"] == T
    assert verify(env, path) == 0

    rep = review_json(path, capsys)
    exp = M.summarize(t, ser["bearing_error"], ser["distance_error"], ser["cost"], ser["shape_error"], ser["scale"],
                      cen, tolerance=0.05)
    for key, val in exp.items():
        assert rep[key] == val, key
    assert rep["time_to_converge"] == t[int(np.argmax(ser["bearing_error"] < 0.05))]

    from swarm_bridge.recording import review as RV

    rd = RV.load(path)
    _, _, q_xyzw = rd.poses(4)
    np.testing.assert_allclose(q_xyzw[0], np.r_[q[4][1:], q[4][0]], atol=1e-7)  # w, x, y, z -> x, y, z, w
    from swarm_bridge.recording import layout as L

    f = L.ARROW_FRACTION
    vec = np.asarray(rd.column("/world/bearings/measured/2", "Arrows3D:vectors")[0])
    dist = np.linalg.norm(p[be[mine][:, 1]] - p[2], axis=1)
    np.testing.assert_allclose(vec, -b * f * dist[:, None], atol=1e-5)
    vec_d = np.asarray(rd.column("/world/bearings/desired/2", "Arrows3D:vectors")[0])
    dstar = np.linalg.norm(sc.p_target[be[mine][:, 1]] - sc.p_target[2], axis=1)
    np.testing.assert_allclose(vec_d, -sc.bearing_targets[mine] * f * dstar[:, None], atol=1e-5)
    # at the target formation the desired arrows, rotated by R*_2 and drawn from p*_2, point at the
    # neighbours and end ARROW_FRACTION of the way there
    tips = sc.p_target[2] + (sc.R_target[2] @ vec_d.T).T
    np.testing.assert_allclose(tips, sc.p_target[2] + f * (sc.p_target[be[mine][:, 1]] - sc.p_target[2]), atol=1e-5)

    png = tmp_path / "fig.png"
    capsys.readouterr()
    assert cli.main(["review", str(path), "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    assert "converged" in out and str(png) in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_aligned_target_recovers_a_similarity():
    from swarm_bridge.recording import layout as L

    rng = np.random.default_rng(7)
    pt = load_scenario("cube8").p_target
    for _ in range(5):
        Q = so3.exp(rng.normal(size=3) * 2.0)
        s = float(rng.uniform(0.3, 3.0))
        tr = rng.normal(size=3) * 10
        p_now = s * pt @ Q.T + tr
        np.testing.assert_allclose(L.aligned_target(pt, p_now), p_now, atol=1e-10)


@pytest.mark.parametrize("content", [b"", b"not an rrd at all\n" * 10, None])
def test_review_bad_file_is_one_line_exit_2(tmp_path, capsys, content):
    path = tmp_path / "bad.rrd"
    if content is not None:
        path.write_bytes(content)
    capsys.readouterr()
    assert cli.main(["review", str(path), "--json"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error" in err and "Traceback" not in err


def test_review_truncated_file_reads_or_fails_cleanly(env, tmp_path, capsys):
    from swarm_bridge.recording import sim_log

    sc = load_scenario("cube8")
    res = simulator.simulate_scenario(sc, duration=3.0, trajectory=True)
    full = Path(sim_log.log_simulation(res, sc, tmp_path / "full.rrd")).read_bytes()
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(full[: len(full) // 2])
    capsys.readouterr()
    rc = cli.main(["review", str(cut), "--json"])
    out = capsys.readouterr()
    assert "Traceback" not in out.err
    if rc == 0:
        rep = json.loads(out.out)
        assert rep["source"] == "simulation"
    else:
        assert rc == 2 and out.err.count("\n") == 1


def test_record_bad_arguments_exit_2(tmp_path, capsys):
    capsys.readouterr()
    assert cli.main(["record"]) == 2  # no sink
    assert "no sink" in capsys.readouterr().err
    assert cli.main(["record", "--rrd", str(tmp_path / "x.rrd"), "--run-id", "a/b"]) == 2
    assert "--run-id" in capsys.readouterr().err
    assert cli.main(["record", "--rrd", str(tmp_path / "nodir" / "x.rrd")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli.main(["record", "--rrd", str(tmp_path / "x.rrd"), "--scenario", "nope"]) == 2
    assert "nope" in capsys.readouterr().err
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        assert cli.main(["record", "--serve", str(port), "--zenoh-connect", "tcp/127.0.0.1:9"]) == 2
        err = capsys.readouterr().err
        assert f"--serve {port}" in err and "Traceback" not in err


def test_simulation_and_recorder_recordings_merge_into_one_file(env, tmp_path, capsys):
    """Same application id, same layout: `rerun rrd merge` puts a simulation and a recorder's
    recording in one file (one viewer); review reads either by --recording-id."""
    from swarm_bridge.recording import sim_log

    sc = load_scenario("cube8")
    res = simulator.simulate_scenario(sc, duration=2.0, trajectory=True)
    sim = sim_log.log_simulation(res, sc, tmp_path / "sim.rrd", recording_id="sim-a")
    live = tmp_path / "live.rrd"
    rec, core = _core(live, S.Formation.from_scenario(sc), {"tolerance": sc.sim.tolerance})
    p, R = sc.initial_state()
    q = so3.matrix_to_quat_wxyz(R)
    for k in range(5):
        for i in range(sc.n):
            core.on_message("state", S.State(agent=i, seq=k, t_sim=0.1 * k, t_wall=1.7e9, p_ned=p[i], q_ned_body=q[i]))
        core.on_message("metrics", S.Metrics(t_sim=0.1 * k, bearing_error=1.0, distance_error=0.0, cost=1.0,
                                             shape_error=0.5, scale=2.0, centroid=np.zeros(3), seq=k))
    core.flush()
    rec.flush()
    rec.disconnect()
    merged = tmp_path / "both.rrd"
    r = subprocess.run([RERUN, "rrd", "merge", str(sim), str(live), "-o", str(merged)], capture_output=True,
                       text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    capsys.readouterr()
    assert cli.main(["review", str(merged), "--json", "--recording-id", "sim-a"]) == 0
    a = json.loads(capsys.readouterr().out)
    assert cli.main(["review", str(merged), "--json", "--recording-id", "t"]) == 0
    b = json.loads(capsys.readouterr().out)
    assert sorted(a["recordings_in_file"]) == ["sim-a", "t"]
    assert a["source"] == "simulation" and b["source"] == "rehearsal"
    exp = res.summary()
    assert all(a[k] == exp[k] for k in M.SUMMARY_KEYS)
    assert b["states"] == 5 * sc.n and b["metrics_samples"] == 5
    assert cli.main(["review", str(merged), "--recording-id", "nope"]) == 2
    assert "no recording 'nope'" in capsys.readouterr().err


def test_plot_and_viewer_tell_the_same_story(tmp_path, capsys):
    """`review --plot` draws the curves the viewer's "formation errors (log10)" plot shows (the
    /metrics/log10 rows in the file, computed again from the exact ledger) and the events its
    event log lists (every /events row), warnings marked."""
    import matplotlib.image as mpimg

    from recording_traffic import record_like_a_rehearsal
    from swarm_bridge.recording import layout as L, review as RV

    sc = load_scenario("cube8")
    path = tmp_path / "story.rrd"
    record_like_a_rehearsal(sc, path, duration=3.0)
    rec = RV.load(path)
    png = tmp_path / "story.png"
    st = RV.plot(rec, str(png))
    assert mpimg.imread(str(png)).shape[1] > 1000
    # the viewer's curves: the /metrics/log10 rows, sorted by sim time
    import pyarrow as pa

    t_file, v_file = [], []
    for rb in rec.batches(L.METRIC_LOG10):
        if "Scalars:scalars" in rb.schema.names and "sim_time" in rb.schema.names:
            t_file += list(rb.column("sim_time").cast(pa.int64()).to_numpy() * 1e-9)
            v_file += rb.column("Scalars:scalars").to_pylist()
    order = np.argsort(t_file, kind="stable")
    v_file = np.asarray(v_file, float)[order]
    assert len(v_file) == len(st["t"]) > 10
    for k, name in enumerate(L.ERROR_NAMES):
        np.testing.assert_allclose(st["log10"][name], v_file[:, k], atol=1e-12, equal_nan=True)
    np.testing.assert_allclose(v_file[:, 4], np.log10(sc.sim.tolerance))
    # the viewer's event log: every TextLog row under /events, the warning among them
    rows = sum(rb.num_rows for p in rec.paths("events") for rb in rec.batches(p) if "TextLog:text" in rb.schema.names)
    assert len(st["events"]) == rows > 0
    assert [e[3] for e in st["events"] if e[2] == "WARN"] == ["HOLD: hold: test"]
    rep = RV.review(rec)
    assert rep["event_warnings"] == 1 and rep["failsafe_event_log"][0]["text"] == "HOLD: hold: test"
