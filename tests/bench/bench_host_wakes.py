"""Wake-ups, ticks and CPU of one process hosting 8 agents (swarm_bridge.agent.host), side by side.

    python tests/bench/bench_host_wakes.py [--window 6]            # this tree only
    python tests/bench/bench_host_wakes.py --ab REF [--rounds 2]   # REF (a git revision) vs this tree
    python tests/bench/bench_host_wakes.py --shutters-ab           # free-running cameras vs one shutter

A publisher process (this tree's code) runs a zenoh peer on a free loopback port and sends what a
SITL's sensors send for the 8 vehicles one process hosts with `--camera-group 8`: at 30 Hz one
burst of their Range and Camera messages (one shutter: one exposure time for all 8, the bearings
to every other vehicle of the bench lattice, n = 32, from scripted moving poses), and the Clock at
10 Hz. One AgentHost of agents 0..7 (each on a fake_link.PerfectLink) connects to it as a client,
runs its agents' lifecycles into control, and is then measured for `--window` s:
- wake-ups: the host loop's select() calls that slept (timeout > 0), and how many returned early
  (a wake-up pipe byte) ; passes: calls of the loop's round (AgentHost._service);
- steps and ticks: Agent.step() and Agent._tick() calls over the hosted agents;
- CPU: the loop thread's time.thread_time over the window per tick (all its work: waits, steps,
  drains), the median thread time of one _tick, and the process's CPU per tick (zenoh threads too);
- latency: camera publish -> setpoint send (Agent.latencies) p50/p99 over the window;
- burst spread: per camera exposure, last - first receipt (Inbox.cam_recv_mono) across the 8.
With --ab each round runs REF, this tree and REF again (fresh processes, PYTHONPATH at each tree;
REF in a detached worktree under /tmp, removed at exit); printed: medians over rounds, NEW/OLD,
and OLD/OLD (REF's second run over its first: the noise of two runs of one tree).
Run it under /work/heavy.lock; the machine is shared, so judge by the ratios.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
TREE = HERE.parents[1]
HOSTED = 8
N = 32
CAMERA_HZ = 30.0
CLOCK_EVERY = 3  # frames per Clock (10 Hz)


# ------------------------------------------------------------------ the publisher (this tree)

def publish(endpoint: str, run: str, scen: str, shutters: str = "one") -> None:
    """Until stdin closes: the 8 hosted vehicles' Range + Camera at 30 Hz, Clock at 10 Hz.
    shutters "one": one burst per exposure (--camera-group 8); "free": vehicle i exposes at
    phase i / 32 of the period (free-running cameras of the 32, group 1)."""
    import threading

    import numpy as np

    from controllers import so3
    from controllers.scenario import load_scenario
    from swarm_bridge.bus import keys
    from swarm_bridge.bus.schema import Camera, Clock, Range
    from swarm_bridge.bus.session import declare_publisher, open_session

    sc = load_scenario(scen)
    session = open_session(mode="peer", listen=[endpoint])
    clock = declare_publisher(session, keys.clock(run))
    cams = [declare_publisher(session, keys.camera(run, i)) for i in range(HOSTED)]
    rngs = [declare_publisher(session, keys.range_(run, i)) for i in range(HOSTED)]
    p0, R0 = sc.initial_state(0)
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    print("ready", flush=True)
    t0 = time.monotonic()
    k = 0
    while not stop.is_set():
        k += 1
        t = k / CAMERA_HZ
        a = 0.5 * (1.0 - math.cos(0.05 * k))
        p = p0 + (sc.p_target - p0) * a
        R = R0 @ so3.exp(np.array([0.0, 0.0, 0.002 * k]))
        q = so3.matrix_to_quat_wxyz(R)
        out = []
        for i in range(HOSTED):
            ids = np.array([j for j in range(sc.n) if j != i], dtype=np.int64)
            u = p[i] - p[ids]
            r = np.linalg.norm(u, axis=1)
            b = (u / r[:, None]) @ R[i]  # b_ij = R_i^T (p_i - p_j) / r_ij [body of i]
            out.append((Range(agent=i, seq=k, t_sim=t, t_wall_pub=0.0, ids=ids, r_m=r, std_m=np.zeros(len(ids))),
                        Camera(agent=i, seq=k, t_sim=t, t_wall_pub=0.0, ids=ids, b_body=b,
                               std_rad=np.zeros(len(ids)), q_ned_body=q[i] / np.linalg.norm(q[i]))))
        if k % CLOCK_EVERY == 1:
            clock.put(Clock(seq=k, t_sim=t, t_wall=time.time(), speedup=1.0).encode())
        # one shutter: every vehicle's message of this exposure put back to back
        for i, (rng, cam) in enumerate(out):
            if shutters == "free":
                stop.wait(max(0.0, t0 + (k + i / N) / CAMERA_HZ - time.monotonic()))
                rng.t_sim = cam.t_sim = t + i / N / CAMERA_HZ
            rngs[i].put(rng.encode())
            cam.t_wall_pub = time.time()
            cams[i].put(cam.encode())
        stop.wait(max(0.0, t0 + k / CAMERA_HZ - time.monotonic()))
    session.close()


# ------------------------------------------------------------------ the host (either tree)

def host_worker(endpoint: str, run: str, scen: str, window: float, host_attrs: dict) -> dict:
    import threading

    import numpy as np

    import swarm_bridge.agent.host as hostmod
    from controllers.scenario import load_scenario
    from swarm_bridge.agent import AgentOptions
    from swarm_bridge.agent.fake_link import PerfectLink
    from swarm_bridge.agent.host import AgentHost

    for name, value in host_attrs.items():
        setattr(AgentHost, name, value)
    sc = load_scenario(scen)
    p0, R0 = sc.initial_state(0)
    still = lambda: 0.0  # noqa: E731  the world is scripted: the fake vehicles stand still
    opts = [AgentOptions(scenario=sc, agent_id=i, mavlink_url="fake:", zenoh_connect=[endpoint], run_id=run,
                         arm=True, hold_before_mode_s=0.2, hold_min_messages=3, connect_timeout_s=20.0)
            for i in range(HOSTED)]
    host = AgentHost(opts, zenoh_connect=[endpoint],
                     links={i: PerfectLink(p0[i], R0[i], clock=still, system=i + 1) for i in range(HOSTED)})
    c = {"sleeps": 0, "early": 0, "passes": 0, "steps": 0, "ticks": 0, "loop_ns": 0}
    tick_ns: list[int] = []
    arrivals: dict[int, list[float]] = {}
    on = threading.Event()
    real_select = hostmod.select.select

    class CountingSelect:
        @staticmethod
        def select(r, w, x, timeout=None):
            got = real_select(r, w, x, timeout)
            if on.is_set() and timeout is not None and timeout > 0:
                c["sleeps"] += 1
                c["early"] += bool(got[0])
            return got

    hostmod.select = CountingSelect
    real_service = host._service

    def service():
        t = time.thread_time_ns()
        real_service()
        if on.is_set():
            c["passes"] += 1
            c["loop_ns"] += time.thread_time_ns() - t

    host._service = service
    for a in host.agents:
        def wrap(a=a):
            step, tick, on_camera = a.step, a._tick, a.inbox.on_camera

            def counted_step():
                if on.is_set():
                    c["steps"] += 1
                step()

            def counted_tick():
                t = time.thread_time_ns()
                tick()
                if on.is_set():
                    c["ticks"] += 1
                    tick_ns.append(time.thread_time_ns() - t)

            def camera(msg, key):
                on_camera(msg, key)
                if on.is_set() and msg.agent == a.i:
                    arrivals.setdefault(msg.seq, []).append(time.monotonic())

            a.step, a._tick = counted_step, counted_tick
            a.inbox.on_camera = camera
        wrap()
    res: dict = {}

    def measure():
        deadline = time.monotonic() + 60
        while not all(a.ready for a in host.agents):
            if time.monotonic() > deadline:
                res["error"] = "agents not ready"
                host.request_stop()
                return
            time.sleep(0.05)
        time.sleep(1.0)  # past the start-up transient
        lat0 = [len(a.latencies) for a in host.agents]
        cpu0 = time.process_time()
        on.set()
        time.sleep(window)
        on.clear()
        cpu = time.process_time() - cpu0
        lat = np.concatenate([np.array(list(a.latencies)[n0:]) for a, n0 in zip(host.agents, lat0)])
        res.update(c, process_cpu_s=cpu, lat=lat.tolist())
        host.request_stop()

    m = threading.Thread(target=measure, daemon=True)
    with host:
        m.start()
        host.run()
    m.join(5)
    if "error" in res:
        return res
    ticks = max(res["ticks"], 1)
    lat = np.array(res.pop("lat")) * 1e3
    spread = [max(v) - min(v) for v in arrivals.values() if len(v) == HOSTED]
    return {
        "wakeups": res["sleeps"], "early_wakeups": res["early"], "passes": res["passes"],
        "steps": res["steps"], "ticks": res["ticks"],
        "ticks_per_wakeup": res["ticks"] / max(res["sleeps"], 1),
        "loop_cpu_us_per_tick": res["loop_ns"] / 1e3 / ticks,
        "tick_cpu_us_median": statistics.median(tick_ns) / 1e3 if tick_ns else math.nan,
        "process_cpu_us_per_tick": res["process_cpu_s"] * 1e6 / ticks,
        "latency_p50_ms": float(np.percentile(lat, 50)) if len(lat) else math.nan,
        "latency_p99_ms": float(np.percentile(lat, 99)) if len(lat) else math.nan,
        "burst_spread_us_median": statistics.median(spread) * 1e6 if spread else math.nan,
        "burst_spread_us_p90": float(np.percentile(spread, 90)) * 1e6 if spread else math.nan,
    }


# ------------------------------------------------------------------ the parent

FIELDS = ("wakeups", "early_wakeups", "passes", "steps", "ticks", "ticks_per_wakeup", "loop_cpu_us_per_tick",
          "tick_cpu_us_median", "process_cpu_us_per_tick", "latency_p50_ms", "latency_p99_ms",
          "burst_spread_us_median", "burst_spread_us_p90")


def _run_tree(tree: Path, endpoint: str, run: str, scen: Path, window: float, host_attrs: dict) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), BENCH_HOST_ATTRS=json.dumps(host_attrs))
    out = subprocess.run([sys.executable, str(HERE / "bench_host_wakes.py"), "--worker", endpoint, run, str(scen),
                          str(window)], cwd=str(tree), env=env, capture_output=True, text=True, timeout=180)
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("{")]
    if out.returncode != 0 or not lines:
        raise SystemExit(f"bench_host_wakes: worker in {tree} failed ({out.returncode}):\n{out.stderr[-3000:]}")
    return json.loads(lines[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ab", metavar="REF", help="also run the code at REF (git revision), side by side")
    ap.add_argument("--window", type=float, default=6.0, help="measured seconds per run (default 6)")
    ap.add_argument("--rounds", type=int, default=2, help="rounds (REF, this tree, REF each; default 2)")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="an AgentHost class attribute for this tree's runs (e.g. BURST_WAIT_S=0.0005)")
    ap.add_argument("--worker", nargs=4, help=argparse.SUPPRESS)
    ap.add_argument("--shutters-ab", action="store_true",
                    help="instead of trees: this tree with free-running cameras (OLD) vs one shutter (NEW)")
    ap.add_argument("--publish", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.publish:
        publish(*args.publish)
        return
    if args.worker:
        endpoint, run, scen, window = args.worker
        # the worker runs in its tree: the host module must be that tree's
        attrs = json.loads(os.environ.get("BENCH_HOST_ATTRS") or "{}")
        print(json.dumps(host_worker(endpoint, run, scen, float(window), attrs)), flush=True)
        return
    sys.path.insert(0, str(HERE))
    sys.path.insert(0, str(TREE))
    from bench_bridge import lattice_scenario

    from swarm_bridge.bus.session import free_tcp_endpoint

    import contextlib

    from ref_tree import ref_worktree

    host_attrs = {k: float(v) for k, v in (a.split("=", 1) for a in args.set)}
    with tempfile.TemporaryDirectory() as tmp, contextlib.ExitStack() as stack:
        scen = lattice_scenario(N, Path(tmp) / "lattice.toml", camera_hz=CAMERA_HZ)
        pubs = {}
        for shutters in (("free", "one") if args.shutters_ab else ("one",)):
            endpoint, run = free_tcp_endpoint(), f"wakes{os.getpid()}{shutters}"
            pubs[shutters] = (endpoint, run, subprocess.Popen(
                [sys.executable, str(HERE / "bench_host_wakes.py"), "--publish", endpoint, run, str(scen), shutters],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONPATH=str(TREE))))
        trees = [("NEW", TREE, "one")]
        if args.shutters_ab:
            trees = [("OLD", TREE, "free"), ("NEW", TREE, "one"), ("OLD2", TREE, "free")]
        elif args.ab:
            old = stack.enter_context(ref_worktree(args.ab))
            trees = [("OLD", old, "one"), ("NEW", TREE, "one"), ("OLD2", old, "one")]
        try:
            for _, _, pub in pubs.values():
                if pub.stdout.readline().strip() != "ready":
                    raise SystemExit("bench_host_wakes: the publisher did not start")
            got: dict[str, list[dict]] = {label: [] for label, _, _ in trees}
            for r in range(args.rounds):
                for label, tree, shutters in trees:
                    attrs = host_attrs if label == "NEW" else {}
                    endpoint, run, _ = pubs[shutters]
                    got[label].append(_run_tree(Path(tree), endpoint, run, scen, args.window, attrs))
                    print(f"round {r + 1} {label}: " + json.dumps(got[label][-1]), file=sys.stderr, flush=True)
        finally:
            for _, _, pub in pubs.values():
                pub.stdin.close()
                try:
                    pub.wait(10)
                except subprocess.TimeoutExpired:
                    pub.kill()
                    pub.wait()
    med = {label: {f: statistics.median(x[f] for x in rows) for f in FIELDS} for label, rows in got.items()}
    noise = {}
    if "OLD2" in got:  # OLD ran before and after NEW: their ratio is the noise of two runs of one tree
        noise = {f: med["OLD2"][f] / med["OLD"][f] if med["OLD"][f] else math.nan for f in FIELDS}
        olds = got["OLD"] + got.pop("OLD2")
        med["OLD"] = {f: statistics.median(x[f] for x in olds) for f in FIELDS}
        del med["OLD2"]
    print(f"host of {HOSTED} agents, lattice n={N}, one shutter for the 8 cameras at {CAMERA_HZ:g} Hz, "
          f"control 50 Hz; {args.window:g} s x {args.rounds} rounds (medians)"
          + ("; OLD: free-running cameras, NEW: one shutter, same tree" if args.shutters_ab else ""))
    labels = list(med)
    print(f"{'':28s}" + "".join(f"{lb:>12s}" for lb in labels) + ("    NEW/OLD    OLD/OLD" if len(labels) == 2 else ""))
    for f in FIELDS:
        row = f"{f:28s}" + "".join(f"{med[lb][f]:12.3f}" for lb in labels)
        if len(labels) == 2:
            o, n = med["OLD"][f], med["NEW"][f]
            row += f"{n / o:11.2f}" if o else "        n/a"
            row += f"{noise[f]:11.2f}"
        print(row)


if __name__ == "__main__":
    main()
