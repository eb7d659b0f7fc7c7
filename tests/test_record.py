"""The recorder process against real peers: a router-mode zenoh session in the test (the hub,
serving the formation queryable), a publisher in its own process, `swarm-bridge record` as a
subprocess on a free tcp/127.0.0.1 port. Counts published = received = logged; the .rrd passes
`rerun rrd verify` after SIGTERM and SIGINT; holds one pose entity per agent, the bearing
arrows and the metric series (read with rerun.chunk.RrdReader); review reproduces
controllers.metrics.summarize of the published series exactly; a SIGKILLed recorder's file
(no footer) is still read by review.

Rerun subprocesses are slow to start (import rerun ~2-3 s): three recorders in total here.
"""

from __future__ import annotations

import json
import math
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from controllers import metrics as M
from controllers.scenario import load_scenario
from swarm_bridge.bus import schema as S, session as bus

PY = sys.executable
RERUN = str(Path(sys.executable).with_name("rerun"))
pytestmark = pytest.mark.timeout(240)

K_STEPS = 100  # sim steps published per agent (0.02 s apart)
BAD_STATES = 3

# The publisher: its own process and zenoh session (client of the test's router). It waits for
# the recorder's liveliness token (declared after its subscriptions), publishes K steps of
# State + Camera + Share for every agent of cube8, the metric series (seeded: the test
# recomputes it), one Event, BAD_STATES malformed payloads on a state key, then prints counts.
PUBLISHER = r"""
import json, sys, time
import numpy as np
from controllers import metrics as M, so3
from controllers.scenario import load_scenario
from swarm_bridge.bus import keys, schema as S, session as bus
ep, run, K, bad = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
sys.path.insert(0, sys.argv[5])
pace = float(sys.argv[6]) if len(sys.argv) > 6 else 0.0  # seconds between steps
from test_record import metric_series
sc = load_scenario("cube8")
s = bus.open_session("client", connect=[ep])
w = bus.LivelinessWatcher(s, keys.alive_recorder(run))
assert w.wait(lambda a: len(a) > 0, 60), "recorder not alive"
tokens = [bus.declare_token(s, keys.alive_agent(run, i)) for i in range(sc.n)]
print("publishing", flush=True)
pubs = {}
def put(key, buf):
    if key not in pubs:
        pubs[key] = bus.declare_publisher(s, key)
    pubs[key].put(buf)
p, R = sc.initial_state()
q = so3.matrix_to_quat_wxyz(R)
be = sc.bearing_edges
ser = metric_series(K)
cnt = dict(state=0, camera=0, share=0, event=0, metrics=0, bad_state=0)
lat = []
for k in range(K):
    t = 0.02 * k
    if pace:
        time.sleep(pace)
    for i in range(sc.n):
        flags = S.STATE_OFFBOARD | (S.STATE_STALE if k in (10, 11, 40) and i == 5 else 0)
        lat_i = 0.001 * (1 + i) + 1e-5 * k
        lat.append(lat_i)
        put(keys.state(run, i), S.State(agent=i, seq=k, t_sim=t, t_wall=time.time(), p_ned=p[i] + 0.01 * k,
            q_ned_body=q[i], v_body_cmd=np.full(3, 0.1 * i), w_body_cmd=np.full(3, -0.1 * i), loop_latency=lat_i,
            loop_period=0.02, flags=flags, flight_mode="OFFBOARD" if k else "HOLD", setpoints_sent=k + 1,
            dropped=k // 10).encode())
        cnt["state"] += 1
        mine = be[:, 0] == i
        b, r = M.bearings(p, R, be[mine])
        put(keys.camera(run, i), S.Camera(agent=i, seq=k, t_sim=t, t_wall_pub=time.time(), ids=be[mine][:, 1],
            b_body=b, std_rad=np.zeros(len(b))).encode())
        cnt["camera"] += 1
        if k % 10 == 0:
            m = int(mine.sum())
            put(keys.share(run, i), S.Share(agent=i, seq=k, t_sim=t, t_meas=t, q_ned_body=q[i], ids=be[mine][:, 1],
                flags=np.ones(m, np.int64), b_body=b, r_m=r, bstar_body=sc.bearing_targets[mine],
                dstar_m=np.full(m, np.nan)).encode())
            cnt["share"] += 1
    put(keys.metrics(run), S.Metrics(t_sim=ser["t"][k], bearing_error=ser["bearing_error"][k],
        distance_error=ser["distance_error"][k], cost=ser["cost"][k], shape_error=ser["shape_error"][k],
        scale=ser["scale"][k], centroid=ser["centroid"][k], n_reporting=8, seq=k).encode())
    cnt["metrics"] += 1
put(keys.event(run, 2), S.Event(source=2, t_sim=0.5, level=30, code=S.EventCode.HOLD, text="hold: test").encode())
put(keys.source_event(run, "sitl"), S.Event(source=-1, t_sim=0.6, level=20, code=S.EventCode.READY, text="sitl").encode())
cnt["event"] += 2
for j in range(bad):
    put(keys.state(run, 0), b"SB" + bytes([1, 5]) + b"\x00" * (j + 1))
    cnt["bad_state"] += 1
time.sleep(0.2)
for tk in tokens:
    tk.undeclare()
time.sleep(0.2)
print(json.dumps({"counts": cnt, "latencies": lat}), flush=True)
s.close()
"""


def metric_series(K: int) -> dict[str, np.ndarray]:
    """The metric series the publisher sends (seeded): bearing_error crosses 1e-3 at k = 54."""
    rng = np.random.default_rng(12345)
    t = 0.02 * np.arange(K)
    return {
        "t": t,
        "bearing_error": 0.5 * 10.0 ** (-np.arange(K) / 20.0),
        "distance_error": rng.random(K),
        "cost": rng.random(K) * 3.0,
        "shape_error": np.r_[np.nan, rng.random(K - 1)],  # a NaN sample, as the monitor may send
        "scale": 2.0 + rng.random(K) * 0.1,
        "centroid": rng.normal(0.0, 1.0, (K, 3)),
    }


def expected_summary(K: int, tolerance: float) -> dict:
    s = metric_series(K)
    return M.summarize(s["t"], s["bearing_error"], s["distance_error"], s["cost"], s["shape_error"], s["scale"],
                       s["centroid"], tolerance=tolerance)


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """Subprocess environment: HOME in a temp dir with rerun analytics disabled there."""
    home = tmp_path_factory.mktemp("home")
    e = dict(os.environ, HOME=str(home), PYTHONUNBUFFERED="1")
    e.pop("DISPLAY", None)
    e.pop("WAYLAND_DISPLAY", None)
    subprocess.run([RERUN, "analytics", "disable"], env=e, capture_output=True, timeout=60)
    return e


@pytest.fixture(scope="module")
def hub():
    """The router-mode hub session on a free loopback port, serving cube8's formation for every run id used."""
    ep = bus.free_tcp_endpoint()
    router = bus.open_session(mode="router", listen=[ep])
    form = S.Formation.from_scenario(load_scenario("cube8"))
    qs = [bus.serve_formation(router, run, form) for run in ("term", "int", "kill")]
    try:
        yield ep
    finally:
        for q in qs:
            q.undeclare()
        router.close()


class Proc:
    """A child in its own process group; stdout lines collected by a thread."""

    def __init__(self, argv, env):
        self.p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                                  start_new_session=True)
        self.lines: queue.Queue = queue.Queue()
        self.out: list[str] = []
        self.err: list[str] = []
        threading.Thread(target=self._read, args=(self.p.stdout, self.out, True), daemon=True).start()
        threading.Thread(target=self._read, args=(self.p.stderr, self.err, False), daemon=True).start()

    def _read(self, f, sink, q):
        for line in f:
            sink.append(line)
            if q:
                self.lines.put(line)

    def wait_line(self, needle: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.1)
            except queue.Empty:
                if self.p.poll() is not None:
                    break
                continue
            if needle in line:
                return line
        raise AssertionError(f"no {needle!r} within {timeout} s; stdout {''.join(self.out)!r} stderr {''.join(self.err)[-2000:]!r}")

    def signal(self, sig) -> None:
        if self.p.poll() is None:
            os.killpg(self.p.pid, sig)

    def wait(self, timeout: float) -> int:
        rc = self.p.wait(timeout=timeout)
        time.sleep(0.05)  # let the reader threads take the last lines
        return rc

    def kill(self) -> None:
        if self.p.poll() is None:
            try:
                os.killpg(self.p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.p.wait(timeout=10)

    def summary(self) -> dict:
        for line in reversed(self.out):
            if line.startswith("{"):
                return json.loads(line)["recorder_summary"]
        raise AssertionError(f"no summary line; stdout {''.join(self.out)!r} stderr {''.join(self.err)[-2000:]!r}")


def start_recorder(env, ep, run, rrd, *extra):
    p = Proc([PY, "-m", "swarm_bridge.cli", "record", "--rrd", str(rrd), "--zenoh-connect", ep, "--run-id", run,
              *extra], env)
    p.wait_line("swarm-bridge record: ready", 60)
    return p


def publish(env, ep, run, K=K_STEPS, bad=BAD_STATES) -> dict:
    r = subprocess.run([PY, "-c", PUBLISHER, ep, run, str(K), str(bad), str(Path(__file__).parent)],
                       capture_output=True, text=True, env=env, timeout=180)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def verify(env, path) -> subprocess.CompletedProcess:
    return subprocess.run([RERUN, "rrd", "verify", str(path)], capture_output=True, text=True, env=env, timeout=120)


def read_store(path):
    import rerun as rr

    store = rr.chunk.RrdReader(str(path)).stream().collect()
    ents: dict[str, list] = {}
    for ch in store.stream():
        ents.setdefault(str(ch.entity_path), []).append(ch.to_record_batch())
    return ents


def rows(ents, path, column) -> int:
    return sum(rb.num_rows for rb in ents.get(path, []) if column in rb.schema.names
               and rb.column(column).null_count < rb.num_rows)


def review_json(path, capsys) -> dict:
    from swarm_bridge import cli

    capsys.readouterr()
    assert cli.main(["review", str(path), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def check_counts(pub: dict, summ: dict) -> None:
    c = pub["counts"]
    assert summ["received"]["state"] == c["state"] + c["bad_state"]
    assert summ["rejected"]["state"] == c["bad_state"]
    for kind in ("state", "camera", "share", "event", "metrics"):
        assert summ["logged"][kind] == c[kind], kind
        assert summ["received"][kind] - summ["rejected"][kind] == summ["logged"][kind], kind
        assert summ["lost"][kind] == 0
    # liveliness: the recorder's own token + 8 agents appearing and vanishing
    assert summ["logged"]["liveliness"] >= 16
    assert summ["callback_errors"] == 0


def test_record_sigterm_counts_verify_layout_and_review(env, hub, tmp_path, capsys):
    rrd = tmp_path / "term.rrd"
    rec = start_recorder(env, hub, "term", rrd, "--scenario", "cube8")
    try:
        pub = publish(env, hub, "term")
        rec.signal(signal.SIGTERM)
        assert rec.wait(60) == 0
    finally:
        rec.kill()
    summ = rec.summary()
    check_counts(pub, summ)
    assert summ["agents"] == list(range(8))
    assert summ["formation"] == "cube8"

    v = verify(env, rrd)
    assert v.returncode == 0, v.stdout + v.stderr

    ents = read_store(rrd)
    n, K = 8, K_STEPS
    sc = load_scenario("cube8")
    for i in range(n):  # one pose entity per agent, every state's pose
        assert rows(ents, f"/world/agents/{i}", "Transform3D:translation") == K
        assert rows(ents, f"/world/bearings/measured/{i}", "Arrows3D:vectors") == K
        assert rows(ents, f"/setpoints/{i}", "Scalars:scalars") == K
        assert rows(ents, f"/latency/{i}", "Scalars:scalars") == K
        assert rows(ents, f"/link/{i}", "Scalars:scalars") == K
        # desired bearings: one row at the agent's first pose, one arrow per out-edge (constant in the body frame)
        desired = [rb for rb in ents[f"/world/bearings/desired/{i}"] if "Arrows3D:vectors" in rb.schema.names
                   and rb.column("Arrows3D:vectors").null_count < rb.num_rows]
        assert len(desired) == 1 and desired[0].num_rows == 1
        assert desired[0].column("sim_time").cast("int64").to_pylist() == [0]  # the first state, t = 0
        assert len(desired[0].column("Arrows3D:vectors").to_pylist()[0]) == int(np.sum(sc.bearing_edges[:, 0] == i))
    assert rows(ents, "/agents/state", "agent") == n * K
    assert rows(ents, "/metrics/record", "t_sim") == K
    assert rows(ents, "/metrics/log10", "Scalars:scalars") == K
    assert "/meta/scenario" in ents and "/recorder/summary" in ents
    # the world is NED: ViewCoordinates forward (north), right (east), down
    import rerun as rr

    vc = [rb.column("ViewCoordinates:xyz").to_pylist()[0] for rb in ents["/world"] if "ViewCoordinates:xyz" in rb.schema.names]
    V = type(rr.ViewCoordinates.FRD.coordinates[0])  # rerun's ViewDir enum
    assert vc and [list(x) for x in vc[0]] == [[V.Forward.value, V.Right.value, V.Down.value]]
    assert rows(ents, "/world/target/points", "Points3D:positions") >= 1

    rep = review_json(rrd, capsys)
    exp = expected_summary(K, load_scenario("cube8").sim.tolerance)
    assert exp["time_to_converge"] == pytest.approx(0.02 * 54, abs=1e-12)
    for key, val in exp.items():  # exactly summarize()'s values, under the same keys
        assert rep[key] == val, key
    assert rep["complete"] is True
    assert rep["n_agents"] == 8 and rep["agents"] == list(range(8))
    assert rep["states"] == n * K and rep["state_seq_gaps"] == 0
    assert rep["duration_s"] == pytest.approx(0.02 * (K - 1), abs=1e-9)
    lat = np.asarray(pub["latencies"])
    assert rep["latency_p50_ms"] == pytest.approx(np.percentile(lat, 50) * 1e3, rel=1e-12)
    assert rep["latency_p99_ms"] == pytest.approx(np.percentile(lat, 99) * 1e3, rel=1e-12)
    # agent 5 raised STALE at k = 10 and k = 40: two rising edges (k = 11 is not one)
    assert rep["failsafe_events"] == 2 and rep["failsafe_by_flag"]["STALE"] == 2
    assert rep["event_warnings"] == 1
    assert rep["setpoints_sent"] == n * K  # last counter per agent, summed
    assert rep["measurements_dropped"] == n * ((K - 1) // 10)
    assert rep["rejected_messages"] == BAD_STATES
    assert rep["recorder"]["logged"]["state"] == n * K


def test_record_sigint_mid_stream_several_sinks_formation_from_bus(env, hub, tmp_path, capsys):
    """SIGINT while the publisher is still sending; --rrd + --serve + --viewer (no display
    here): the formation comes from the queryable, the gRPC port listens, every message the
    recorder received is logged (whatever arrived before the stop), the file verifies."""
    rrd = tmp_path / "int.rrd"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rec = start_recorder(env, hub, "int", rrd, "--serve", str(port), "--viewer")
    pub = None
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=5):
            pass  # the gRPC server sink is up
        pub = Proc([PY, "-c", PUBLISHER, hub, "int", "150", "1", str(Path(__file__).parent), "0.03"], env)
        pub.wait_line("publishing", 60)
        time.sleep(0.6)  # the stream lasts 4.5 s (150 steps, 30 ms apart): longer than the stop drain (2 s)
        rec.signal(signal.SIGINT)
        assert rec.wait(60) == 0
        assert pub.wait(120) == 0, "".join(pub.err)[-2000:]
    finally:
        rec.kill()
        if pub is not None:
            pub.kill()
    assert "no display" in "".join(rec.err)
    summ = rec.summary()
    counts = json.loads(pub.out[-1])["counts"]
    assert 0 < summ["logged"]["state"] < counts["state"]  # stopped mid-stream
    for kind in ("state", "camera", "share", "event", "metrics"):
        assert summ["received"][kind] - summ["rejected"][kind] == summ["logged"][kind], kind
        assert summ["lost"][kind] == 0
    assert summ["formation"] == "cube8"
    v = verify(env, rrd)
    assert v.returncode == 0, v.stdout + v.stderr
    rep = review_json(rrd, capsys)  # what the file holds is what the recorder says it logged
    assert rep["states"] == summ["logged"]["state"]
    assert rep["metrics_samples"] == summ["logged"]["metrics"]


def test_killed_recorder_file_is_still_reviewed(env, hub, tmp_path, capsys):
    rrd = tmp_path / "kill.rrd"
    rec = start_recorder(env, hub, "kill", rrd, "--write-period", "0.5")
    try:
        pub = publish(env, hub, "kill", K=40, bad=0)
        # let the data reach the file: the recorder writes it every 0.5 s, rerun writes behind it
        deadline, last, stable_since = time.monotonic() + 20, -1, time.monotonic()
        while time.monotonic() < deadline and time.monotonic() - stable_since < 2.0:
            size = rrd.stat().st_size
            if size != last:
                last, stable_since = size, time.monotonic()
            time.sleep(0.05)
        rec.signal(signal.SIGKILL)
        rec.wait(30)
    finally:
        rec.kill()
    assert not any(line.startswith("{") for line in rec.out)  # killed: no summary
    v = verify(env, rrd)
    assert v.returncode != 0  # no footer, as documented for killed writers
    rep = review_json(rrd, capsys)
    assert rep["complete"] is False and rep["recorder"] is None
    assert rep["states"] == pub["counts"]["state"]
    assert rep["n_agents"] == 8
    assert rep["metrics_samples"] == 40
    exp = expected_summary(40, load_scenario("cube8").sim.tolerance)  # tolerance from the formation's name
    for key, val in exp.items():
        assert rep[key] == val or (isinstance(val, float) and math.isnan(val)), key
