"""Benchmark: CPU per vehicle of the rehearsal's hub process and of the recorder, n = 16/32/64.

For each swarm size, in this one run:
- the hub process is the real rehearsal code path (`Rehearsal.start_world()`: router-mode zenoh
  session + monitor subscribers + the recorder child, then the `run()` loop: pump, sleep 10 ms);
- a load process connects to the hub as a client and publishes what n agents and the SITL put on
  the bus, at the rates given (State, Share per agent; Camera, Range per agent from the SITL;
  one Clock), realistic payloads (poses near the lattice target, bearings to the scenario's
  out-neighbours); the SITL's sensors all at once on their grid, each agent 0-4 ms after it
  (it ticks on its camera; `--agent-phase spread`: phases spread over the period);
- the same load process holds `--sinks` client sessions that subscribe like the agents do
  (agent i's camera, range, its in-neighbours' shares, the clock; agents spread over the
  sessions), so the router forwards what it forwards in a rehearsal (Share to ~k neighbours).
After `--warmup` s the CPU of the hub and of the recorder (utime + stime from /proc, per thread
too) is sampled over `--seconds` s; then the hub stops (the recorder drains and prints its
summary) and the recorder's received == logged and lost == 0 are checked.

Printed: per n, cores and cores per vehicle of hub and recorder (and the per-thread split), the
publish rate the load actually held, and the recorder's counts.

    flock /tmp/bench.lock .venv/bin/python tests/bench/bench_hub.py [--agents 16 32 64]
        [--state-hz 20] [--share-hz 15] [--clock-hz 10] [--camera-hz 30] [--range-hz 30] [--ab REF]

`--ab REF`: per size, the hub and recorder of git REF (a detached worktree, removed afterwards)
and of this tree, alternating `--rounds` times under this file's load, and a table of the medians
NEW vs OLD.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: proc_stat
ROOT = Path(__file__).resolve().parents[2]

from proc_stat import CLK_TCK, cpu_ticks, threads  # noqa: E402

HUB = r"""
import json, signal, sys, threading, time
from swarm_bridge.rehearsal import Rehearsal, RehearsalConfig
scn, run_dir, run_id = sys.argv[1], sys.argv[2], sys.argv[3]
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *a: stop.set())
# an open bus (bus_auth "none"): the load generator below connects without credentials
rh = Rehearsal(RehearsalConfig(scenario=scn, run_dir=run_dir, run_id=run_id, record=True, bus_auth="none"), stop_event=stop)
try:
    rh.start_world()
    rec = rh.sup.get("recorder")
    print(json.dumps({"endpoint": rh.hub_endpoint, "recorder_pid": rec.pid}), flush=True)
    while not stop.is_set():   # Rehearsal.run()'s loop
        rh.monitor.pump(0.0)
        time.sleep(0.01)
finally:
    rh.stop()
m = rh.monitor
print(json.dumps({"states_seen": m.states_seen, "metrics_published": m.metrics_published,
                  "rows": len(rh.core.rows), "rejected_at_monitor": m.rejected_at_monitor,
                  "recorder": rh.recorder_counts}), flush=True)
"""

LOAD = r"""
import heapq, json, math, struct, sys, time
import numpy as np
import zenoh
from controllers.scenario import load_scenario
from swarm_bridge.bus import keys, schema as S, session as bus
ep, run, scn_path = sys.argv[1], sys.argv[2], sys.argv[3]
rates = json.loads(sys.argv[4]); seconds = float(sys.argv[5]); sinks = int(sys.argv[6]); spread = sys.argv[7]
scn = load_scenario(scn_path)
n = scn.n
be = np.asarray(scn.bearing_edges)
out_ids = [be[be[:, 0] == i, 1] for i in range(n)]
in_ids = [be[be[:, 1] == i, 0] for i in range(n)]
P = np.asarray(scn.p_target) * 1.05
q = np.array([1.0, 0.0, 0.0, 0.0])
# sinks: agent i's subscriptions live in session i % sinks
# sinks: agent i's subscriptions live in session i % sinks. Their samples go to ring channels
# that nobody reads (zenoh's own threads deliver and drop): the router forwards what it forwards
# in a rehearsal while no Python runs per delivery in this process
sink_sessions = [bus.open_session(mode="client", connect=[ep]) for _ in range(sinks)]
sink_subs = []
for i in range(n):
    s = sink_sessions[i % sinks]
    ks = [keys.camera(run, i), keys.range_(run, i)] + [keys.share(run, int(j)) for j in in_ids[i]]
    for k in ks:
        sink_subs.append(s.declare_subscriber(k, zenoh.handlers.RingChannel(1)))
for s in sink_sessions:
    sink_subs.append(s.declare_subscriber(keys.clock(run), zenoh.handlers.RingChannel(1)))
pub_s = bus.open_session(mode="client", connect=[ep])
w = bus.LivelinessWatcher(pub_s, keys.alive_recorder(run))
assert w.wait(lambda a: len(a) > 0, 60), "recorder not alive"
pubs = {}
def pub(key):
    p = pubs.get(key)
    if p is None:
        p = pubs[key] = bus.declare_publisher(pub_s, key)
    return p
def encoded(kind, i, t):
    # one realistic payload of `kind` (pose near the target, phase t)
    if kind == "clock":
        return S.Clock(seq=0, t_sim=t, t_wall=time.time(), speedup=1.0).encode()
    p = P[i] + 0.01 * math.sin(t + i)
    if kind == "state":
        return S.State(agent=i, seq=0, t_sim=t, t_wall=time.time(), t_meas=t, p_ned=p, q_ned_body=q,
                       v_body_cmd=np.full(3, 0.1), w_body_cmd=np.zeros(3), sp_v_ned=np.full(3, 0.1), sp_yaw_rate=0.0,
                       sp_body_rates=np.zeros(3), max_bearing_error=0.05, loop_latency=0.003, loop_period=0.02,
                       setpoints_sent=0, flags=S.STATE_OFFBOARD | S.STATE_ARMED, control_mode=S.MODE_RIGID_BODY,
                       flight_mode="OFFBOARD").encode()
    ids = out_ids[i]
    u = p - P[ids]
    r = np.linalg.norm(u, axis=1)
    b = u / r[:, None]
    m = len(ids)
    if kind == "camera":
        return S.Camera(agent=i, seq=0, t_sim=t, t_wall_pub=time.time(), ids=ids, b_body=b,
                        std_rad=np.full(m, 0.01)).encode()
    if kind == "range":
        return S.Range(agent=i, seq=0, t_sim=t, t_wall_pub=time.time(), ids=ids, r_m=r,
                       std_m=np.full(m, 0.05)).encode()
    return S.Share(agent=i, seq=0, t_sim=t, t_meas=t, q_ned_body=q, ids=ids,
                   flags=np.ones(m, np.int64), b_body=b, r_m=r, bstar_body=b, dstar_m=np.full(m, np.nan)).encode()
# Payloads are encoded once (VARIANTS poses per sender) and only their counters and clocks are
# rewritten per put, so this process keeps the rates at n = 100 on two cores. Payload offsets of
# (seq u64, t_sim f64, t_wall f64 or None, t_meas f64 or None): swarm_bridge/bus/schema.py's layouts
# (+ 8 for the header); checked against decode() below.
OFFSETS = {"clock": (8, 16, 24, None), "camera": (12, 20, 28, None), "range": (12, 20, 28, None),
           "share": (12, 20, None, 28), "state": (16, 56, 64, 72)}
VARIANTS = 8
templates = {}
seq = {}
def payload(kind, i, t):
    tl = templates.get((kind, i))
    if tl is None:
        tl = templates[(kind, i)] = [bytearray(encoded(kind, max(i, 0), 2 * math.pi * v / VARIANTS)) for v in range(VARIANTS)]
    k = seq.get((kind, i), 0)
    seq[(kind, i)] = k + 1
    buf = tl[k % VARIANTS]
    o_seq, o_t, o_wall, o_meas = OFFSETS[kind]
    struct.pack_into("<Q", buf, o_seq, k)
    struct.pack_into("<d", buf, o_t, t)
    if o_wall is not None:
        struct.pack_into("<d", buf, o_wall, time.time())
    if o_meas is not None:
        struct.pack_into("<d", buf, o_meas, t)
    return bytes(buf)
for kind in ("clock", "camera", "range", "share", "state"):
    m = S.decode(payload(kind, 0 if kind != "clock" else -1, 1.25), n)
    assert m.seq == 0 and m.t_sim == 1.25, (kind, m)
    m = S.decode(payload(kind, 0 if kind != "clock" else -1, 2.5), n)
    assert m.seq == 1 and m.t_sim == 2.5, (kind, m)
    seq.clear()
key_of = {"state": keys.state, "share": keys.share, "camera": keys.camera, "range": keys.range_}
heap = []
for kind, hz in rates.items():
    if hz <= 0:
        continue
    if kind == "clock":
        heap.append((0.0, kind, -1, 1.0 / hz))
    elif kind in ("camera", "range"):  # the SITL: all agents on one sim-time grid
        for i in range(n):
            heap.append((0.0, kind, i, 1.0 / hz))
    else:  # agents: own processes; "aligned": each ticks 0-4 ms after the SITL's grid, "spread": own phases
        for i in range(n):
            phase = (i * 0.618) % 1.0
            heap.append((phase * (0.004 if spread == "aligned" else 1.0 / hz), kind, i, 1.0 / hz))
heapq.heapify(heap)
t0 = time.monotonic()
sent = 0
late = 0.0
while True:
    due, kind, i, dt = heap[0]
    now = time.monotonic() - t0
    if due > now:
        time.sleep(min(due - now, 0.05))
        continue
    if due > seconds:
        break
    heapq.heapreplace(heap, (due + dt, kind, i, dt))
    late = max(late, now - due)
    key = keys.clock(run) if kind == "clock" else key_of[kind](run, i)
    pub(key).put(payload(kind, i, due))
    sent += 1
wall = time.monotonic() - t0
time.sleep(0.5)
print(json.dumps({"sent": sent, "wall": wall, "max_late_s": late}), flush=True)
pub_s.close()
for s in sink_sessions:
    s.close()
"""


def snap(pid: int) -> dict[str, tuple[str, int]]:
    """{str(tid): (name, CPU ticks)} of pid's threads (the main thread's name marked *)."""
    return {str(tid): (name + ("*" if tid == pid else ""), cpu_ticks(f)) for tid, (name, f) in threads(pid).items()}


def threads_cpu(a: dict, b: dict, secs: float) -> collections.Counter:
    """cores per thread name (main thread marked *) between two snaps."""
    agg = collections.Counter()
    for tid, (name, t) in b.items():
        agg[name] += (t - a.get(tid, (name, 0))[1]) / CLK_TCK / secs
    return agg


def group(c: collections.Counter) -> str:
    """zenoh runtime threads by pool (rx-0, tx-1 ... -> rx, tx), the rest by name."""
    g = collections.Counter()
    for name, v in c.items():
        base = name.split("-")[0] if name.split("-")[-1].isdigit() else name
        g[base] += v
    return " ".join(f"{k} {v:.3f}" for k, v in g.most_common(6) if v >= 0.002)


def run_one(n: int, a, tmp: Path, py: str, tree: Path | None = None) -> dict:
    """One size: the hub (with its recorder) of `tree` (None: this tree), this file's load."""
    from bench_bridge import lattice_scenario

    scn = lattice_scenario(n, tmp / f"lattice{n}.toml", camera_hz=a.camera_hz, control_hz=50.0)
    run_id = f"bh{n}"
    run_dir = Path(tempfile.mkdtemp(prefix=f"run{n}-", dir=tmp))
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    hub_env = env if tree is None else dict(os.environ, PYTHONPATH=str(tree))
    hub = subprocess.Popen([py, "-c", HUB, str(scn), str(run_dir), run_id], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, env=hub_env, cwd=str(tree or ROOT),
                           start_new_session=True)
    load = None
    try:
        first = json.loads(hub.stdout.readline() or "{}")
        if "endpoint" not in first:
            raise RuntimeError("hub failed: " + hub.stderr.read()[-2000:])
        rates = {"state": a.state_hz, "share": a.share_hz, "camera": a.camera_hz, "range": a.range_hz,
                 "clock": a.clock_hz}
        total = a.warmup + a.seconds + 1.0
        load = subprocess.Popen([py, "-c", LOAD, first["endpoint"], run_id, str(scn), json.dumps(rates), str(total),
                                 str(min(a.sinks, n)), a.agent_phase], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env=env, start_new_session=True)
        time.sleep(a.warmup + 1.0)  # the load's own start-up (sessions, subscriptions) + warm-up
        pids = {"hub": hub.pid, "recorder": first["recorder_pid"], "load": load.pid}
        spies = []
        if a.profile:  # py-spy (GIL samples only) on hub and recorder over the window: costs CPU itself
            spy = shutil.which("py-spy") or str(Path(py).with_name("py-spy"))
            for k in ("hub", "recorder"):
                spies.append(subprocess.Popen([spy, "record", "-p", str(pids[k]), "-d", str(int(a.seconds)), "-r", "100",
                                               "--gil", "-f", "raw", "-o", f"{a.profile}/{k}{n}.raw"],
                                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        s0 = {k: snap(p) for k, p in pids.items()}
        time.sleep(a.seconds)
        s1 = {k: snap(p) for k, p in pids.items()}
        for sp in spies:
            sp.wait(timeout=60)
        cpu = {k: threads_cpu(s0[k], s1[k], a.seconds) for k in pids}
        lout, lerr = load.communicate(timeout=120)
        lres = json.loads(lout.strip().splitlines()[-1]) if lout.strip() else {"error": lerr[-1000:]}
        hub.send_signal(signal.SIGTERM)
        hout, herr = hub.communicate(timeout=120)
        hres = json.loads(hout.strip().splitlines()[-1])
        return {"n": n, "cpu": cpu, "load": lres, "hub": hres}
    finally:
        for p in (load, hub):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, nargs="+", default=[16, 32, 64])
    ap.add_argument("--state-hz", type=float, default=20.0)
    ap.add_argument("--share-hz", type=float, default=15.0)
    ap.add_argument("--clock-hz", type=float, default=10.0)
    ap.add_argument("--camera-hz", type=float, default=30.0)
    ap.add_argument("--range-hz", type=float, default=30.0)
    ap.add_argument("--agent-phase", choices=("aligned", "spread"), default="aligned",
                    help="agents' State/Share: 0-4 ms after the sensor grid (as in a rehearsal) or spread over the period")
    ap.add_argument("--sinks", type=int, default=8, help="client sessions standing in for the agents")
    ap.add_argument("--warmup", type=float, default=4.0)
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--profile", metavar="DIR", help="py-spy raw profiles of hub and recorder into DIR")
    ap.add_argument("--ab", metavar="REF", help="side by side: the hub and recorder of git REF (a temporary worktree) "
                    "and of this tree, alternating, --rounds times per size, under the same load")
    ap.add_argument("--rounds", type=int, default=2, help="--ab: alternating rounds per size")
    a = ap.parse_args(argv)
    if a.ab:
        return main_ab(a)
    res = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in a.agents:
            r = run_one(n, a, Path(tmp), sys.executable)
            res.append(r)
            hub, rec = sum(r["cpu"]["hub"].values()), sum(r["cpu"]["recorder"].values())
            rc = r["hub"]["recorder"] or {}
            ld = r["load"]
            print(f"n={n:3d}: hub {hub:.3f} core ({hub / n * 1e3:.2f} mcore/vehicle) | recorder {rec:.3f} core "
                  f"({rec / n * 1e3:.2f} mcore/vehicle) | load {sum(r['cpu']['load'].values()):.2f} core, "
                  f"{ld.get('sent', 0) / max(ld.get('wall', 1), 1e-9):.0f} puts/s, max late {ld.get('max_late_s', 0) * 1e3:.0f} ms",
                  flush=True)
            print(f"        hub threads: {group(r['cpu']['hub'])}")
            print(f"        recorder threads: {group(r['cpu']['recorder'])}")
            print(f"        recorder received {rc.get('received')} logged {rc.get('logged')} lost {rc.get('lost')} "
                  f"rejected {rc.get('rejected')}; hub states {r['hub']['states_seen']} rows {r['hub']['rows']}",
                  flush=True)
    print(f"{'n':>4} {'hub core':>9} {'hub/veh':>8} {'rec core':>9} {'rec/veh':>8}")
    for r in res:
        n = r["n"]
        hub, rec = sum(r["cpu"]["hub"].values()), sum(r["cpu"]["recorder"].values())
        print(f"{n:>4} {hub:9.3f} {hub / n:8.4f} {rec:9.3f} {rec / n:8.4f}")
    if a.json:
        print(json.dumps([{"n": r["n"], "hub": sum(r["cpu"]["hub"].values()),
                           "recorder": sum(r["cpu"]["recorder"].values()), "load": r["load"],
                           "recorder_counts": r["hub"]["recorder"]} for r in res]))
    return 0


def _cores(r: dict) -> tuple[float, float, float]:
    """(hub, its Python threads, recorder) cores of one run."""
    hub = r["cpu"]["hub"]
    return sum(hub.values()), sum(v for k, v in hub.items() if k.endswith("*")), sum(r["cpu"]["recorder"].values())


def main_ab(a) -> int:
    """--ab REF: each size with REF's hub + recorder and this tree's, alternating (module docstring)."""
    import statistics

    from ref_tree import ref_worktree

    print(f"# hub + recorder side by side: OLD {a.ab}, NEW this tree; state {a.state_hz:g} Hz, share {a.share_hz:g} Hz, "
          f"camera {a.camera_hz:g} Hz, range {a.range_hz:g} Hz, clock {a.clock_hz:g} Hz; {a.rounds} rounds; "
          f"loadavg at start {os.getloadavg()[0]:.2f}", flush=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp, ref_worktree(a.ab) as old:
        for n in a.agents:
            runs: dict[str, list] = {"old": [], "new": []}
            for k in range(a.rounds):
                for label in (("old", "new") if k % 2 == 0 else ("new", "old")):
                    r = run_one(n, a, Path(tmp), sys.executable, old if label == "old" else None)
                    runs[label].append(r)
                    hub, py_, rec = _cores(r)
                    rc = r["hub"]["recorder"] or {}
                    ld = r["load"]
                    print(f"n={n:3d} {label}: hub {hub:.3f} (python {py_:.3f}; {group(r['cpu']['hub'])}) | recorder {rec:.3f} "
                          f"| load {ld.get('sent', 0) / max(ld.get('wall', 1), 1e-9):.0f} puts/s, max late "
                          f"{ld.get('max_late_s', 0) * 1e3:.0f} ms | recorder received {rc.get('received')} logged "
                          f"{rc.get('logged')} lost {rc.get('lost')}", flush=True)
            med = {lb: [statistics.median(_cores(r)[j] for r in runs[lb]) for j in range(3)] for lb in runs}
            rows.append((n, med))
    print(f"{'n':>4} {'old hub':>8} {'new hub':>8} {'new/old':>7} {'old py':>7} {'new py':>7} {'old rec':>8} "
          f"{'new rec':>8} {'new/old':>7}   (cores, median of the rounds; py = the hub's Python threads)")
    for n, m in rows:
        o, w = m["old"], m["new"]
        print(f"{n:>4} {o[0]:8.3f} {w[0]:8.3f} {w[0] / o[0]:7.3f} {o[1]:7.3f} {w[1]:7.3f} {o[2]:8.3f} {w[2]:8.3f} "
              f"{w[2] / o[2]:7.3f}")
    print(f"# loadavg at end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
