"""Benchmark: recorder throughput vs the rate the largest real-time swarm produces.

The largest real-time swarm of the bridge issue: N agents (default 64) x 50 Hz State + 30 Hz
Camera (each agent sees `degree` neighbours) + 30 Hz Share, plus the monitor's 20 Hz Metrics.
Two measurements, both in this one run, both writing a real .rrd (FileSink):

1. core: pre-encoded payloads -> schema decode -> RecorderCore.on_message -> flush every
   `flush_every` sim seconds (the recorder's work without the transport);
2. bus (unless --no-bus): a publisher process pushes the same payloads as fast as zenoh BLOCK
   allows to a real `swarm-bridge record` subprocess over tcp/127.0.0.1; the recorder's JSON
   summary gives logged counts; throughput = states logged / (time from first to last publish
   + the recorder's drain).

Printed: state messages/s logged, the swarm's state rate, and the ratio (>1: keeps up).

    .venv/bin/python tests/bench/bench_recorder.py [--agents 32 64 100] [--seconds 4] [--no-bus]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np


def make_payloads(n: int, seconds: float, degree: int, state_hz=50.0, cam_hz=30.0, seed=0):
    """Encoded bus payloads in sim-time order: [(kind, t, agent, bytes)], plus the counts."""
    from swarm_bridge.bus import schema as S

    rng = np.random.default_rng(seed)
    p = rng.normal(0, 5, (n, 3))
    out = []
    counts = {"state": 0, "camera": 0, "share": 0, "metrics": 0}
    events = []
    for kind, hz in (("state", state_hz), ("camera", cam_hz), ("share", cam_hz), ("metrics", 20.0)):
        for k in range(int(seconds * hz)):
            events.append((k / hz, kind, k))
    events.sort(key=lambda e: (e[0], e[1]))
    q = np.array([1.0, 0, 0, 0])
    for t, kind, k in events:
        if kind == "metrics":
            out.append(("metrics", t, -1, S.Metrics(t_sim=t, bearing_error=0.1, distance_error=0.0, cost=1.0,
                                                 shape_error=0.1, scale=2.0, centroid=np.zeros(3), n_reporting=n,
                                                 seq=k).encode()))
            counts["metrics"] += 1
            continue
        for i in range(n):
            ids = (i + 1 + np.arange(degree)) % n
            if kind == "state":
                msg = S.State(agent=i, seq=k, t_sim=t, t_wall=time.time(), p_ned=p[i] + 0.01 * t, q_ned_body=q,
                              v_body_cmd=rng.normal(size=3), w_body_cmd=rng.normal(size=3), loop_latency=0.003,
                              loop_period=0.02, flight_mode="OFFBOARD", flags=S.STATE_OFFBOARD | S.STATE_ARMED)
            else:
                u = p[i] - p[ids]
                b = u / np.linalg.norm(u, axis=1, keepdims=True)
                if kind == "camera":
                    msg = S.Camera(agent=i, seq=k, t_sim=t, t_wall_pub=time.time(), ids=ids, b_body=b,
                                   std_rad=np.zeros(degree))
                else:
                    msg = S.Share(agent=i, seq=k, t_sim=t, t_meas=t, q_ned_body=q, ids=ids,
                                  flags=np.ones(degree, np.int64), b_body=b, r_m=np.full(degree, np.nan),
                                  bstar_body=b, dstar_m=np.full(degree, np.nan))
            out.append((kind, t, i, msg.encode()))
            counts[kind] += 1
    return out, counts


def formation(n: int, degree: int):
    from swarm_bridge.bus import schema as S

    rng = np.random.default_rng(1)
    p = rng.normal(0, 5, (n, 3))
    e = np.array([(i, (i + 1 + d) % n) for i in range(n) for d in range(degree)])
    u = p[e[:, 0]] - p[e[:, 1]]
    return S.Formation(name=f"bench{n}", law="bearing_only", p_target=p, q_target=np.tile([1.0, 0, 0, 0], (n, 1)),
                       bearing_edges=e, distance_edges=np.zeros((0, 2), int),
                       bearing_targets=u / np.linalg.norm(u, axis=1, keepdims=True), distance_targets=np.zeros(0))


def bench_core(payloads, n, degree, tmp, flush_period_s=0.25):
    """Decode + buffer + write, flushing by the recorder's own rule on the traffic's clock:
    every max(flush_period_s, 4 x last flush cost) seconds of traffic time."""
    import rerun as rr

    from swarm_bridge.bus import schema as S
    from swarm_bridge.recording import layout as L
    from swarm_bridge.recording.recorder import RecorderCore

    rec = rr.RecordingStream(L.APP_ID, recording_id="bench")
    rec.set_sinks(rr.FileSink(os.path.join(tmp, "core.rrd")))
    core = RecorderCore(rec, formation(n, degree))
    next_flush = flush_period_s
    t0 = time.perf_counter()
    for t_traffic, kind, buf in payloads:
        core.on_message(kind, S.decode(buf, n))
        if t_traffic >= next_flush:
            c0 = time.perf_counter()
            core.flush()
            next_flush = t_traffic + max(flush_period_s, 4.0 * (time.perf_counter() - c0))
    core.flush()
    rec.flush()
    dt = time.perf_counter() - t0
    rec.disconnect()
    return dt, core


PUBLISHER = r"""
import sys, time, pickle, zenoh
from swarm_bridge.bus import keys, session as bus
ep, run, path = sys.argv[1], sys.argv[2], sys.argv[3]
payloads = pickle.load(open(path, "rb"))
s = bus.open_session(connect=[ep])
w = bus.LivelinessWatcher(s, keys.alive_recorder(run))
assert w.wait(lambda a: len(a) > 0, 30), "recorder not alive"
pubs = {}
def pub(key):
    if key not in pubs:
        pubs[key] = bus.declare_publisher(s, key)
    return pubs[key]
key_of = {"state": keys.state, "camera": keys.camera, "share": keys.share}
t0 = time.time()
for kind, _t, i, buf in payloads:
    key = keys.metrics(run) if kind == "metrics" else key_of[kind](run, i)
    pub(key).put(buf)
t1 = time.time()
print(t0, t1, flush=True)
time.sleep(0.5)
s.close()
"""


def bench_bus(payloads, n, degree, tmp, py):
    import pickle

    from swarm_bridge.bus import session as bus

    run = "bench"
    ep = bus.free_tcp_endpoint()
    router = bus.open_session(mode="router", listen=[ep])
    form = formation(n, degree)
    q = bus.serve_formation(router, run, form)
    path = os.path.join(tmp, "payloads.pkl")
    with open(path, "wb") as f:
        pickle.dump(payloads, f)
    env = dict(os.environ, HOME=tmp)
    rrd = os.path.join(tmp, "bus.rrd")
    rec = subprocess.Popen([py, "-m", "swarm_bridge.cli", "record", "--rrd", rrd, "--zenoh-connect", ep,
                            "--run-id", run], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           env=env, start_new_session=True)
    pub = None
    try:
        line = rec.stdout.readline()
        assert "ready" in line, line + rec.stderr.read()
        pub = subprocess.Popen([py, "-c", PUBLISHER, ep, run, path], stdout=subprocess.PIPE, text=True, env=env,
                               start_new_session=True)
        out, _ = pub.communicate(timeout=600)
        t0, t1 = map(float, out.split())
        os.killpg(rec.pid, signal.SIGTERM)
        rest, errs = rec.communicate(timeout=120)
        t_end = time.time()
        summary = None
        for ln in rest.splitlines():
            if ln.startswith("{"):
                summary = json.loads(ln)["recorder_summary"]
        return t0, t1, t_end, summary
    finally:
        for p in (pub, rec):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        q.undeclare()
        router.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, nargs="+", default=[64],
                    help="swarm sizes (the bus run uses the largest), e.g. --agents 32 64 100")
    ap.add_argument("--degree", type=int, default=4, help="neighbours each camera sees")
    ap.add_argument("--seconds", type=float, default=4.0, help="sim seconds of traffic")
    ap.add_argument("--no-bus", action="store_true")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        for n in sorted(a.agents):
            payloads, counts = make_payloads(n, a.seconds, a.degree)
            rate_states = n * 50.0
            rate_all = n * (50.0 + 30.0 + 30.0) + 20.0
            dt, core = bench_core([(t, kind, buf) for kind, t, _, buf in payloads], n, a.degree, tmp)
            assert core.logged["state"] == counts["state"]
            print(f"swarm: {n} agents x (50 Hz state + 30 Hz camera({a.degree}) + 30 Hz share) + 20 Hz metrics = "
                  f"{rate_states:.0f} states/s, {rate_all:.0f} msgs/s")
            print(f"  core: {counts['state']} states, {len(payloads)} msgs in {dt:.2f} s -> "
                  f"{counts['state'] / dt:.0f} states/s logged ({len(payloads) / dt:.0f} msgs/s); "
                  f"ratio {len(payloads) / dt / rate_all:.2f}x real time (flushes {core.flushes}, {core.flush_s:.2f} s)")
        if not a.no_bus:
            t0, t1, t_end, summ = bench_bus(payloads, n, a.degree, tmp, sys.executable)
            logged = summ["logged"]["state"]
            wall = t_end - t0
            total = sum(summ["logged"][k] for k in counts)
            print(f"  bus:  {n} agents: published {len(payloads)} msgs in {t1 - t0:.2f} s; recorder logged "
                  f"{logged}/{counts['state']} states, {summ['logged']['camera']}/{counts['camera']} cameras, "
                  f"lost {sum(summ['lost'].values())}; first publish -> recorder closed {wall:.2f} s -> "
                  f"{logged / wall:.0f} states/s; ratio {total / wall / rate_all:.2f}x real time")
    return 0


if __name__ == "__main__":
    sys.exit(main())
