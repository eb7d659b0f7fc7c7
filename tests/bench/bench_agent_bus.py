"""An agent's bus traffic cost, per message and per agent tick, OLD vs NEW side by side in one run.

Two measurements, each in a child process whose PYTHONPATH is the tree under test:

1. micro: thread CPU per call (time.thread_time_ns, warm, best of 5 batches) of the schema's
   decode of each message an agent receives (Clock; Camera and Range with the 31 entries of a
   lattice32 agent's sensors; a neighbour's Share; a State), of the Share -> entry extraction
   (`Inbox.on_share`: what the agent keeps of a neighbour's Share), and of the Share and State
   publish (`Reporter.publish_share` / `publish_state` on a fake agent, payload built and encoded,
   the put not included).
2. host: a host of `--hosted` agents (ids 0..k-1 of a bench lattice of `--n`, as a rehearsal's
   `agents_per_process` groups them) in a real `AgentHost` on `PerfectLink`s, against a world
   process (this tree) that is the zenoh router on a free loopback port (scouting off) and
   publishes what the SITL and the other agents would: the Clock at 10 Hz (a rehearsal SITL's
   `--clock-hz`, RehearsalConfig.sitl_clock_hz), each hosted agent's
   Camera and Range at 30 Hz (each `--hosted` consecutive ids on one shutter, as the rehearsal's
   SITL opens them for its hosts), the Shares the hosted agents take at 30 Hz. The
   hosted agents publish their own Shares and States. After every agent is in control, for
   `--seconds`: thread CPU of the host's loop thread in the bus drains (`BusPort.drain`: after
   each tick's send, and the Clock-only ones in each step), in the Share and State publishes, and
   in total, per agent tick; the CPU of zenoh's threads in the host process; ticks per second;
   the share of ticks that held on stale data (the law did not run: a bench run with many of
   them measured the hold path).

`--ab REF` runs both with the code at git REF (a detached worktree, removed afterwards) = OLD and
with this tree = NEW. micro: both trees imported into one process (each under an alias), every
case timed tree after tree (100 calls), 200 rounds, the minimum per tree; OLD is imported twice, and the second
copy over the first is the noise OLD/OLD. host: a child process per tree and round, the order
alternating each round, `--rounds` rounds; printed: each tree's median, NEW/OLD, and the noise
(OLD's rounds max/min).

    flock /work/heavy.lock timeout 900 python tests/bench/bench_agent_bus.py --ab REF [--rounds 3] \\
        [--n 32] [--hosted 8] [--seconds 6] [--skip-host] [--skip-micro]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))  # tests/: proc_stat

CAMERA_HZ = 30.0
CLOCK_HZ = 10.0  # RehearsalConfig.sitl_clock_hz: what a rehearsal's agents get


def _scenario(n: int, tmp: Path):
    from bench_bridge import lattice_scenario
    from controllers.scenario import load_scenario

    return load_scenario(str(lattice_scenario(n, tmp / f"lat{n}.toml", camera_hz=CAMERA_HZ, control_hz=50.0)))


def _quat_wxyz(R):
    """Unit quaternion w, x, y, z of a rotation matrix (scipy, independent of the trees)."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def _poses(sc):
    """The scenario's initial poses (the law is nonzero): p (n, 3) NED, R (n, 3, 3) orthonormal,
    q (n, 4) w,x,y,z unit."""
    import numpy as np

    p, R = sc.initial_state(0)
    q = np.array([_quat_wxyz(r) for r in R])
    from scipy.spatial.transform import Rotation

    R = np.array([Rotation.from_quat([x, y, z, w]).as_matrix() for w, x, y, z in q])
    return p, R, q


def _measurements(sc, p, R, i: int, seq: int, t: float, schema=None):
    """Agent i's Camera (with its exposure attitude) and Range of every other agent at t
    (schema: the bus schema module to build them with; default this process's)."""
    import numpy as np

    if schema is None:
        from swarm_bridge.bus import schema
    Camera, Range = schema.Camera, schema.Range

    n = sc.n
    ids = np.array([j for j in range(n) if j != i], dtype=np.int64)
    u = p[i] - p[ids]
    r = np.linalg.norm(u, axis=1)
    b = (u / r[:, None]) @ R[i]  # b_ij = R_i^T (p_i - p_j) / r_ij [body of i]
    q = _quat_wxyz(R[i])
    cam = Camera(agent=i, seq=seq, t_sim=t, t_wall_pub=time.time(), ids=ids, b_body=b, std_rad=np.zeros(n - 1),
                 q_ned_body=q / np.linalg.norm(q))
    rng = Range(agent=i, seq=seq, t_sim=t, t_wall_pub=time.time(), ids=ids, r_m=r, std_m=np.zeros(n - 1))
    return cam, rng


# ------------------------------------------------------------------ micro (child, tree under test)

def _batch_us(f, calls: int) -> float:
    t0 = time.thread_time_ns()
    for _ in range(calls):
        f()
    return (time.thread_time_ns() - t0) / calls / 1e3


class _FakeAgent:
    """What Reporter.publish_share / publish_state read of an agent (a fake vehicle link)."""

    def __init__(self, i: int, p, q, inbox, core, SimClock) -> None:
        from types import SimpleNamespace

        self.i, self.core, self.inbox = i, core, inbox
        self.payloads: list[bytes] = []
        self.bus = SimpleNamespace(put_share=self.payloads.append, put_state=self.payloads.append)
        tel = SimpleNamespace(q_ned_body=tuple(map(float, q[i])), p_ned=tuple(map(float, p[i])), heartbeats=1, armed=True)
        self.link = SimpleNamespace(tel=tel, mode_name=lambda: "OFFBOARD", mode_is_offboard=lambda: True)
        self.clock = SimClock()
        self.stream = SimpleNamespace(sent=100)
        self.opts = SimpleNamespace(mode="rigid-body")
        self.rejected = self.stale_ticks = self.dropped = self.flags = 0

    def now_sim(self) -> float:
        return 1.0

    def _p_ned(self):
        return self.link.tel.p_ned


_PACKAGES = ("swarm_bridge", "controllers")


def _unload(alias: str) -> None:
    """Move the imported project packages out of the way (under `alias.`): the next import of
    them reads the next tree; what was imported keeps working (its globals stay bound)."""
    for key in [k for k in sys.modules if k.split(".")[0] in _PACKAGES]:
        sys.modules[f"{alias}.{key}"] = sys.modules.pop(key)


def _micro_cases(tree: Path, scenario_path: Path, hosted: int, alias: str) -> dict:
    """The per-call cases on `tree`'s modules (imported here, then moved aside)."""
    import importlib

    sys.path.insert(0, str(tree))
    try:
        m = {name: importlib.import_module(name) for name in (
            "controllers.scenario", "swarm_bridge.agent.core", "swarm_bridge.agent.inbox", "swarm_bridge.agent.pacer",
            "swarm_bridge.agent.reports", "swarm_bridge.agent.bus_port", "swarm_bridge.bus.keys",
            "swarm_bridge.bus.schema")}
        sc = m["controllers.scenario"].load_scenario(str(scenario_path))
        p, R, q = _poses(sc)
        AgentCore, keys, schema = m["swarm_bridge.agent.core"].AgentCore, m["swarm_bridge.bus.keys"], m["swarm_bridge.bus.schema"]
        Inbox, pacer, Reporter = m["swarm_bridge.agent.inbox"].Inbox, m["swarm_bridge.agent.pacer"], m["swarm_bridge.agent.reports"].Reporter
        n, decode = sc.n, schema.decode
        cores = [AgentCore(sc, i) for i in range(n)]
        # the hosted agents (0..hosted-1) that take neighbour j's Share: a host handles each Share once
        takers = {j: [i for i in range(hosted) if j in set(map(int, cores[i].tab.neighbours))] for j in range(n)}
        j = max(takers, key=lambda j: (len(takers[j]), -j))
        cam_j, rng_j = _measurements(sc, p, R, j, 1, 1.0, schema)
        share_j = cores[j].share_message(1, 1.0, q[j], cam_j, rng_j)
        i = takers[j][0]
        cam, rng = _measurements(sc, p, R, i, 1, 1.0, schema)
        payload = {"Clock": schema.Clock(seq=1, t_sim=1.0, t_wall=time.time(), speedup=1.0).encode(),
                   "Camera": cam.encode(), "Range": rng.encode(), "Share": share_j.encode()}
        inboxes = [Inbox(cores[a], pacer.SimClock(), pacer.Pacer(0.02), 0.2, 0.2, lambda: None, lambda *x, **k: None)
                   for a in takers[j]]
        agent = _FakeAgent(i, p, q, inboxes[0], cores[i], pacer.SimClock)
        agent.inbox.camera, agent.inbox.rng = cam, rng
        rep = Reporter(agent, 0.0, 0.0)
        res = cores[i].tick(R[i], p[i], cam, rng, {}, stale=False)
        rep.publish_state(res, 0.001, 0.02, cam, 1.0)
        payload["State"] = agent.payloads[-1]
        key = keys.share("bench", j)
        # what a host does with one neighbour's Share for the hosted agents that take it: its
        # decode, the digest once per process where the tree has one, then each agent's handler
        digest = getattr(m["swarm_bridge.agent.inbox"], "ShareDigest", None)
        decode_share = schema.ShareColumns.decode if digest is not None else decode

        def share_for_takers():
            msg = decode_share(payload["Share"], n)
            if digest is not None:
                msg = digest.of(msg, key)
            for ib in inboxes:
                ib.on_share(msg, key)

        def publish_share():
            rep._shared_cam_seq = -1  # every call publishes (a new camera message each time)
            rep.publish_share()

        cases = {f"decode {name}": (lambda buf=buf: decode(buf, n)) for name, buf in payload.items()}
        cases[f"Share -> entries of its {len(inboxes)} hosted takers"] = share_for_takers
        cases["publish Share (build+encode)"] = publish_share
        cases["publish State (build+encode)"] = lambda: rep.publish_state(res, 0.001, 0.02, cam, 1.0)
        share_for_takers()
        assert all(ib.shares[j].j == j for ib in inboxes)
        return cases
    finally:
        sys.path.pop(0)
        _unload(alias)


def child_micro(n: int, hosted: int, trees: list[Path], rounds: int = 200, calls: int = 100) -> dict:
    """Every case of every tree in this one process, alternating tree by tree each round; a
    figure is the minimum over rounds (time the scheduler gave to others is not counted).
    -> {tree index: {case: us}}"""
    from bench_bridge import lattice_scenario

    tmp = Path(tempfile.mkdtemp(prefix="bench-agent-bus-"))
    path = lattice_scenario(n, tmp / f"lat{n}.toml", camera_hz=CAMERA_HZ, control_hz=50.0)
    _unload("_setup")
    cases = [_micro_cases(t, path, hosted, f"_tree{ti}") for ti, t in enumerate(trees)]
    best = [{k: float("inf") for k in c} for c in cases]
    for r in range(rounds):
        order = range(len(trees)) if r % 2 == 0 else reversed(range(len(trees)))
        for ti in order:
            for k, f in cases[ti].items():
                best[ti][k] = min(best[ti][k], _batch_us(f, calls))
    return {str(ti): b for ti, b in enumerate(best)}


# ------------------------------------------------------------------ world (child, this tree)

def child_world(n: int, hosted: int, run: str, endpoint: str) -> None:
    """The router and what the SITL and the agents not hosted publish, until stdin closes."""
    import threading

    from swarm_bridge.agent.core import AgentCore
    from swarm_bridge.bus import keys
    from swarm_bridge.bus.offloop import stream_publisher
    from swarm_bridge.bus.schema import Clock
    from swarm_bridge.bus.session import open_session

    with tempfile.TemporaryDirectory() as tmp:
        sc = _scenario(n, Path(tmp))
    p, R, q = _poses(sc)
    session = open_session(mode="router", listen=[endpoint])
    clock_pub = stream_publisher(session, keys.clock(run))
    cams = {i: stream_publisher(session, keys.camera(run, i)) for i in range(hosted)}
    rngs = {i: stream_publisher(session, keys.range_(run, i)) for i in range(hosted)}
    # only the Shares a hosted agent takes (j's Share names one of them): at n = 100 the others
    # would cost this process more than it has, and it would fall behind (stale cameras, holds)
    shares = {}
    for j in range(hosted, n):
        core = AgentCore(sc, j)
        if any(int(k) < hosted for k in core.tab.share_ids):
            shares[j] = (stream_publisher(session, keys.share(run, j)), core)
    # the vehicles stand still: each agent's measurements are computed once, restamped per put
    meas = {i: _measurements(sc, p, R, i, 0, 0.0) for i in list(range(hosted)) + list(shares)}
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    print("ready", flush=True)
    t0 = time.monotonic()
    period = 1.0 / CAMERA_HZ
    next_clock, seq_clock = 0.0, 0
    # the rehearsal's `--camera-group K` for hosts of K: each K consecutive ids share a shutter
    # (sitl CameraGrid), so the host wakes once per exposure for all its agents
    groups = -(-n // hosted)
    next_cam = {i: (i // hosted) / groups * period for i in meas}
    seq = {i: 0 for i in meas}
    try:
        while not stop.is_set():
            now = time.monotonic() - t0
            if now >= next_clock:
                seq_clock += 1
                clock_pub.put(Clock(seq=seq_clock, t_sim=now, t_wall=time.time(), speedup=1.0).encode())
                next_clock += 1.0 / CLOCK_HZ
            for i in meas:
                if now < next_cam[i]:
                    continue
                seq[i] += 1
                t = next_cam[i]
                next_cam[i] += period
                cam, rng = meas[i]
                cam.seq = rng.seq = seq[i]
                cam.t_sim = rng.t_sim = t
                if i < hosted:
                    rng.t_wall_pub = time.time()
                    rngs[i].put(rng.encode())
                    cam.t_wall_pub = time.time()
                    cams[i].put(cam.encode())
                else:
                    pub, core = shares[i]
                    msg = core.share_message(seq[i], t, q[i], cam, rng)
                    if msg is not None:
                        pub.put(msg.encode())
            wake = min(next_clock, min(next_cam.values()))
            stop.wait(max(0.0, wake - (time.monotonic() - t0)))
    finally:
        session.close()


# ------------------------------------------------------------------ host (child, tree under test)

def _thread_cpu_s() -> dict[int, tuple[str, float]]:
    """{tid: (name, CPU s)} of this process's threads (/proc, utime + stime)."""
    from proc_stat import CLK_TCK, cpu_ticks, threads

    return {tid: (name, cpu_ticks(f) / CLK_TCK) for tid, (name, f) in threads("self").items()}


def child_host(n: int, hosted: int, run: str, endpoint: str, seconds: float) -> dict:
    import threading

    from swarm_bridge.agent import AgentOptions
    from swarm_bridge.agent.fake_link import PerfectLink
    from swarm_bridge.agent.host import AgentHost

    with tempfile.TemporaryDirectory() as tmp:
        sc = _scenario(n, Path(tmp))
    p, R, _ = _poses(sc)
    opts = [AgentOptions(scenario=sc, agent_id=i, mavlink_url="fake:", zenoh_connect=[endpoint], run_id=run, arm=True,
                         hold_before_mode_s=0.2, hold_min_messages=3, connect_timeout_s=20.0) for i in range(hosted)]
    still = lambda: 0.0  # noqa: E731  the vehicles stand still: the world is scripted
    host = AgentHost(opts, zenoh_connect=[endpoint],
                     links={i: PerfectLink(p[i], R[i], clock=still, system=i + 1) for i in range(hosted)})
    acc = {"drain": 0, "drain_clock": 0, "share": 0, "state": 0}
    on = [False]

    def timed(f, name):
        def g(*a, **k):
            if not on[0]:
                return f(*a, **k)
            t0 = time.thread_time_ns()
            try:
                return f(*a, **k)
            finally:
                part = name if not k.get("clock_only") else "drain_clock"
                acc[part] += time.thread_time_ns() - t0
        return g

    loop_tid = []
    codes = {}

    def run_host():
        loop_tid.append(threading.get_native_id())
        codes.update(host.run())

    with host:
        for a in host.agents:
            a.bus.drain = timed(a.bus.drain, "drain")
            a.reporter.publish_share = timed(a.reporter.publish_share, "share")
            a.reporter.publish_state = timed(a.reporter.publish_state, "state")
        th = threading.Thread(target=run_host, daemon=True)
        th.start()
        deadline = time.monotonic() + 60
        while not all(a.ready for a in host.agents):
            if time.monotonic() > deadline:
                raise SystemExit("bench_agent_bus: agents not ready in 60 s")
            time.sleep(0.05)
        time.sleep(2.0)  # every agent's loop settled
        py_tids = {t.native_id for t in threading.enumerate()}
        c0 = _thread_cpu_s()
        tl0 = c0[loop_tid[0]][1]
        stale0 = sum(a.stale_ticks for a in host.agents), sum(a.stream.sent for a in host.agents)
        on[0] = True
        w0 = time.monotonic()
        time.sleep(seconds)
        on[0] = False
        wall = time.monotonic() - w0
        c1 = _thread_cpu_s()
        stale1 = sum(a.stale_ticks for a in host.agents), sum(a.stream.sent for a in host.agents)
        host.request_stop()
        th.join(15)
    ticks = max(1, stale1[1] - stale0[1])  # setpoints sent: one per tick
    zenoh_s = sum(c1[t][1] - c0.get(t, ("", 0.0))[1] for t in c1 if t not in py_tids)
    proc_s = sum(c1[t][1] - c0.get(t, ("", 0.0))[1] for t in c1)
    return {
        "ticks/s per agent": ticks / wall / hosted,
        "drain us/tick": acc["drain"] / ticks / 1e3,
        "clock drain us/tick": acc["drain_clock"] / ticks / 1e3,
        "Share publish us/tick": acc["share"] / ticks / 1e3,
        "State publish us/tick": acc["state"] / ticks / 1e3,
        "bus us/tick": (acc["drain"] + acc["drain_clock"] + acc["share"] + acc["state"]) / ticks / 1e3,
        "loop thread us/tick": (c1[loop_tid[0]][1] - tl0) / ticks * 1e6,
        "zenoh threads core": zenoh_s / wall,
        "process core": proc_s / wall,
        "stale ticks %": 100.0 * (stale1[0] - stale0[0]) / max(1, stale1[1] - stale0[1]),
        "exit codes ok": float(all(c == 0 for c in codes.values())),
    }


# ------------------------------------------------------------------ parent

def _ref_tree(ref: str) -> Path:
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", ref], check=True, capture_output=True, text=True).stdout.strip()
    path = Path(tempfile.mkdtemp(prefix="bus-ref-"))
    path.rmdir()
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), sha], check=True, capture_output=True)
    return path


def _child(tree: Path, *args: str) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    r = subprocess.run([sys.executable, str(Path(__file__).resolve()), *args], env=env, capture_output=True, text=True,
                       timeout=300)
    if r.returncode != 0:
        raise SystemExit(f"bench_agent_bus: child {args[0]} ({tree}) failed:\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def _table(title: str, names: list[str], results: dict[str, list[dict]]) -> None:
    labels = list(results)
    print(f"\n{title}")
    if len(labels) == 1:
        lab = labels[0]
        for k in results[lab][0]:
            vals = [r[k] for r in results[lab]]
            print(f"  {k:34s} {statistics.median(vals):10.3f}   rounds: {' '.join(f'{v:.3f}' for v in vals)}")
        return
    old, new = labels
    print(f"  {'':34s} {names[0]:>10s} {names[1]:>10s}  NEW/OLD  noise (OLD max/min)")
    for k in results[old][0]:
        o = [r[k] for r in results[old]]
        nv = [r[k] for r in results[new]]
        mo, mn = statistics.median(o), statistics.median(nv)
        ratio = mn / mo if mo else float("nan")
        noise = max(o) / min(o) if min(o) > 0 else float("nan")
        print(f"  {k:34s} {mo:10.3f} {mn:10.3f}  {ratio:7.3f}  {noise:7.3f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--hosted", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--ab", metavar="REF")
    ap.add_argument("--skip-host", action="store_true")
    ap.add_argument("--skip-micro", action="store_true")
    ap.add_argument("--child", choices=("micro", "world", "host"), help=argparse.SUPPRESS)
    ap.add_argument("--run", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--trees", nargs="+", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child == "micro":
        print(json.dumps(child_micro(a.n, a.hosted, [Path(t) for t in a.trees])))
        return 0
    if a.child == "world":
        child_world(a.n, a.hosted, a.run, a.endpoint)
        return 0
    if a.child == "host":
        print(json.dumps(child_host(a.n, a.hosted, a.run, a.endpoint, a.seconds)))
        return 0

    from swarm_bridge.procs import free_tcp_endpoint

    ref = _ref_tree(a.ab) if a.ab else None
    trees = ([(a.ab[:10], ref)] if ref else []) + [("this", ROOT)]
    names = [t[0] for t in trees]
    print(f"bench_agent_bus: n={a.n}, {a.hosted} agents hosted, {a.rounds} rounds, trees: "
          + ", ".join(f"{lab}={path}" for lab, path in trees), flush=True)
    try:
        if not a.skip_micro:
            # OLD is loaded twice (OLD, NEW, OLD again): the second copy's figures over the first's
            # are the noise of this comparison (the same code, another place in the process)
            paths = [str(path) for _, path in trees] + ([str(trees[0][1])] if len(trees) > 1 else [])
            got = _child(ROOT, "--child", "micro", "--n", str(a.n), "--hosted", str(a.hosted), "--trees", *paths)
            print("\nper call, thread CPU us: the trees in one process, alternating, min over 200 rounds of 100 calls")
            if len(trees) == 1:
                for k, v in got["0"].items():
                    print(f"  {k:44s} {v:9.2f}")
            else:
                print(f"  {'':44s} {names[0]:>10s} {names[1]:>10s}  NEW/OLD  OLD/OLD")
                for k, v in got["0"].items():
                    nv, ov = got["1"][k], got["2"][k]
                    print(f"  {k:44s} {v:10.2f} {nv:10.2f}  {nv / v:7.3f}  {ov / v:7.3f}")
        if not a.skip_host:
            run = f"bab{os.getpid()}"
            endpoint = free_tcp_endpoint()
            world = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--child", "world", "--n", str(a.n),
                                      "--hosted", str(a.hosted), "--run", run, "--endpoint", endpoint],
                                     env=dict(os.environ, PYTHONPATH=str(ROOT)), stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)
            try:
                if world.stdout.readline().strip() != "ready":
                    raise SystemExit("bench_agent_bus: the world did not start")
                host: dict[str, list[dict]] = {lab: [] for lab, _ in trees}
                for r in range(a.rounds):
                    for lab, path in (trees if r % 2 == 0 else trees[::-1]):
                        got = _child(path, "--child", "host", "--n", str(a.n), "--hosted", str(a.hosted), "--run", run,
                                     "--endpoint", endpoint, "--seconds", str(a.seconds))
                        print(f"  round {r} {lab}: " + ", ".join(f"{k} {v:.3f}" for k, v in got.items()), flush=True)
                        host[lab].append(got)
                _table(f"host of {a.hosted} agents (n={a.n}), per agent tick (median of rounds)", names, host)
            finally:
                world.stdin.close()
                try:
                    world.wait(10)
                except subprocess.TimeoutExpired:
                    world.kill()
                    world.wait(5)
    finally:
        if ref is not None:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(ref)], capture_output=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
