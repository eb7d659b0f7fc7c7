"""An agent's main-thread CPU per control tick, without the bus: this tree against another, side by side.

    python tests/bench/bench_agent_tick.py                      # this tree only
    python tests/bench/bench_agent_tick.py --ab REF [--rounds 3]  # REF (a git revision) vs this tree

One agent of the bench lattice (tests/bench/bench_bridge.lattice_scenario, n = 32, 4 nearest
neighbours both ways, bearing_only, camera 30 Hz, control 50 Hz; the interior agent with the most
edges), its Camera and Range from the bus's own sensor model (swarm_bridge.bus.sensor_model, with
the exposure attitude) and its neighbours' Shares from their own AgentCores, all through the wire
format (encode -> decode), on a moving formation. Cases, each a law tick (new Camera, Range and
Shares) and a fill tick (the same messages, a newer position: the law's output reused, the limits
run):
- core: `AgentCore.tick` (inputs, law, limits);
- send: `SetpointStream.send` of that tick's setpoint through a `VehicleLink` (udpout) into a real
  UDP socket on 127.0.0.1;
- poll: `VehicleLink.poll` of one datagram holding ATTITUDE_QUATERNION + LOCAL_POSITION_NED (what
  the SITL streams at 50 Hz);
- step: the whole `Agent.step()` that ticks (pacing, `_tick`: core + send + poll, flags and events,
  the Share and the State built and encoded) on that link, with a bus that only swallows what it
  is given (the bus's drain and puts are not measured: swarm_bridge/agent/bus_port.py's).
Each is timed warm (ticks back to back) and cold (a 20 ms sleep before every tick, as in the real
loop at 50 Hz); the figure is the median of time.thread_time_ns() per tick (us). With --ab, each
round runs REF, this tree and REF again, each a fresh process with PYTHONPATH at its tree (REF is
checked out into a detached worktree under /tmp, removed at exit); printed: medians over rounds,
NEW/OLD and OLD/OLD (the noise of two runs of the same tree). Run it under /work/heavy.lock.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
TREE = HERE.parents[1]
CASES = ("core", "send", "poll", "step")
KINDS = ("law", "fill")
HEATS = ("warm", "cold")


# ------------------------------------------------------------------ the worker (runs in either tree)

class NullBus:
    """A bus port that swallows what the agent gives it (its drain is the bus's, not measured)."""

    rejected = 0

    def drain(self, clock_only: bool = False) -> None:
        pass

    def put_share(self, payload: bytes) -> None:
        pass

    def put_state(self, payload: bytes) -> None:
        pass

    def event(self, *a, **k) -> None:
        pass

    def close(self) -> None:
        pass


def _world(n: int, frames: int, tmp: Path):
    """Scenario, agent id, and `frames` frames of (t, p, R, cameras, ranges) through the wire."""
    import numpy as np

    sys.path.insert(0, str(HERE))
    from bench_bridge import lattice_scenario

    from controllers import so3
    from controllers.scenario import load_scenario
    from swarm_bridge.bus.schema import decode
    from swarm_bridge.bus.sensor_model import SensorModel

    sc = load_scenario(str(lattice_scenario(n, tmp / f"lat{n}.toml")))
    deg = np.bincount(sc.bearing_edges.ravel().astype(int), minlength=n)
    i = int(np.argmax(deg))
    p0, R0 = sc.initial_state(0)
    model = SensorModel(sc, seed=1)
    out = []
    for f in range(frames):
        t = 1.0 + f / sc.sensors.rate_hz
        a = 0.5 * (1 + math.sin(f / frames * 2 * math.pi))
        p = p0 + (sc.p_target - p0) * a
        R = R0 @ so3.exp(np.array([0.01, -0.02, 0.03]) * f)
        cams, rngs = model.sample(t, p, R, seq=f + 1)
        cams = [decode(c.encode()) for c in cams]
        rngs = [decode(r.encode()) for r in rngs]
        out.append((t, p, R, cams, rngs))
    return sc, i, out


def _shares(sc, i, frame, cores):
    """Agent i's neighbours' Shares of `frame`, through the wire."""
    from controllers import so3
    from swarm_bridge.bus.schema import decode

    t, p, R, cams, rngs = frame
    out = {}
    for j, cj in cores.items():
        s = cj.share_message(3, t, so3.matrix_to_quat_wxyz(R[j]), cams[j], rngs[j])
        if s is not None:
            out[j] = decode(s.encode())
    return out


def _telemetry_datagram(mav, p, q, tb):
    from pymavlink.dialects.v20 import common as mavlink

    a = mavlink.MAVLink_attitude_quaternion_message(tb, *[float(x) for x in q], 0.01, -0.02, 0.03, [0, 0, 0, 0])
    b = mavlink.MAVLink_local_position_ned_message(tb, *[float(x) for x in p], 0.1, 0.2, 0.0)
    return a.pack(mav) + b.pack(mav)


def _stats(samples: list[int]) -> float:
    return statistics.median(samples) / 1e3 if samples else math.nan


def worker(n: int, warm: int, cold: int, frames: int) -> dict:
    import numpy as np
    from pymavlink.dialects.v20 import common as mavlink

    from controllers import so3
    from swarm_bridge.agent import Agent, AgentCore, AgentOptions
    from swarm_bridge.agent.core import quat_to_matrix
    from swarm_bridge.agent.link import SetpointStream
    from swarm_bridge.bus.schema import Clock
    from swarm_bridge.mavlink_link import VehicleLink

    tmp = Path(tempfile.mkdtemp(prefix="bench-tick-"))
    try:
        sc, i, world = _world(n, frames, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    core = AgentCore(sc, i)
    others = {j: AgentCore(sc, j) for j in core.tab.neighbours}
    share_msgs = [_shares(sc, i, fr, others) for fr in world]
    entries = [{j: core.share_entry(s) for j, s in sh.items()} for sh in share_msgs]
    entries = [{j: e for j, e in es.items() if e is not None} for es in entries]

    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    vehicle.setblocking(False)
    link = VehicleLink(f"udpout:127.0.0.1:{vehicle.getsockname()[1]}", source_system=i + 1)
    vmav = mavlink.MAVLink(None, srcSystem=i + 1, srcComponent=1)
    hb = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(vmav)
    link.port.send_heartbeat()
    time.sleep(0.01)
    _, link_addr = vehicle.recvfrom(65535)
    vehicle.sendto(hb, link_addr)
    time.sleep(0.01)
    link.poll()
    assert link.target_system == i + 1, "the vehicle's HEARTBEAT did not arrive"
    grams = [_telemetry_datagram(vmav, fr[1][i], so3.matrix_to_quat_wxyz(fr[2][i]), 1000 + k) for k, fr in enumerate(world)]

    def drain_vehicle():
        while True:
            try:
                vehicle.recvfrom(65535)
            except BlockingIOError:
                return

    clock = time.thread_time_ns
    res: dict[str, float] = {}

    def once(prepare, timed, k, gap_s) -> int:
        """prepare(k) untimed, a gap_s sleep, then timed(k): its thread CPU ns."""
        prepare(k)
        if gap_s:
            time.sleep(gap_s)
        t0 = clock()
        timed(k)
        dt = clock() - t0
        drain_vehicle()
        return dt

    def run(name, prepare, timed, count, gap_s):
        """`once` count times (after 5 not counted): the median into res[name]."""
        res[name] = _stats([once(prepare, timed, k, gap_s) for k in range(count + 5)][5:])

    # ---- core
    last = {}
    exposure = [quat_to_matrix(fr[3][i].q_ned_body) for fr in world]  # as Agent._tick: once per camera

    def core_law(k):
        t, p, R, cams, rngs = world[k % frames]
        R_i = exposure[k % frames]
        last["res"] = core.tick(R_i, p[i], cams[i], rngs[i], entries[k % frames])
        last["R_i"] = R_i

    def core_fill_prep(k):
        core_law(k)

    def core_fill(k):
        t, p, R, cams, rngs = world[k % frames]
        last["res"] = core.tick(last["R_i"], p[i] + 0.01, cams[i], rngs[i], entries[k % frames])

    stream = SetpointStream("rigid-body")
    sps = []
    for k in range(frames):
        core_law(k)
        sps.append(last["res"].setpoint)

    def send(k):
        stream.send(link, sps[k % frames], 1.0 + 0.02 * k, 1.0)

    def poll_prep(k):
        vehicle.sendto(grams[k % frames], link_addr)

    def poll(k):
        link.poll()

    # ---- the whole step on that link
    opts = AgentOptions(scenario=sc, agent_id=i, mavlink_url=link.url, heartbeat_timeout_s=1e9)
    agent = Agent(opts, link=link)
    agent.bus = NullBus()
    agent.core.tick(None, None, None, None, {})
    st = {"f": 0}

    def feed(k, law):
        """Clock (direct adoption: no jump gate) and, for a law tick, a new Camera, Range and Shares."""
        f = st["f"]
        t_cam = 1.0 + 0.04 * f
        ib = agent.inbox
        if law:
            t_now = t_cam + 0.001
            fr = world[f % frames]
            cam, rng = fr[3][i], fr[4][i]
            cam.t_sim = rng.t_sim = t_cam  # the frames repeat; the clock goes on
            cam.t_wall_pub = time.time()
            with ib.lock:
                ib.camera, ib.rng = cam, rng
                ib.cam_recv_mono = time.monotonic()
                ib.pacer.anchor(1.0)
                ib.shares = {j: e for j, e in entries[f % frames].items()}
                for e in ib.shares.values():
                    object.__setattr__(e, "t_meas", t_cam - 0.04)
        else:
            t_now = t_cam + 0.041
            st["f"] = f + 1
        agent.clock.adopt(t_now, 1.0, time.time(), time.monotonic(), time.time())
        vehicle.sendto(grams[f % frames], link_addr)

    ticks = {"n": 0}

    def step(k):
        before = agent.stream.sent
        agent.step()
        ticks["n"] += agent.stream.sent - before

    # warm up every path once, then leave the GC's generations as the agent's loop does
    for k in range(10):
        feed(k, True)
        agent.step()
        feed(k, False)
        agent.step()
    gc.collect()
    gc.freeze()

    for heat, count, gap in (("warm", warm, 0.0), ("cold", cold, 0.02)):
        run(f"core_law_{heat}", lambda k: None, core_law, count, gap)
        run(f"core_fill_{heat}", core_fill_prep, core_fill, count, gap)
        run(f"send_law_{heat}", lambda k: None, send, count, gap)
        run(f"poll_law_{heat}", poll_prep, poll, count, gap)
        ticks["n"] = 0
        # law and fill steps alternate (the 30 Hz camera / 50 Hz loop pattern is 3 law : 2 fill)
        law_s, fill_s = [], []
        for k in range(count + 5):
            for law, acc in ((True, law_s), (False, fill_s)):
                acc.append(once(lambda k: feed(k, law), step, k, gap))
        res[f"step_law_{heat}"] = _stats(law_s[5:])
        res[f"step_fill_{heat}"] = _stats(fill_s[5:])
        res[f"step_ticks_{heat}"] = ticks["n"] / (2 * (count + 5))
    res["send_fill_warm"], res["send_fill_cold"] = res["send_law_warm"], res["send_law_cold"]
    res["poll_fill_warm"], res["poll_fill_cold"] = res["poll_law_warm"], res["poll_law_cold"]
    link.close()
    vehicle.close()
    res["agent"] = i
    res["edges"] = int(len(core.tab.out_ids) + len(core.tab.in_ids))
    return res


# ------------------------------------------------------------------ the driver

def _run_tree(tree: Path, a) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--n", str(a.n), "--warm", str(a.warm),
           "--cold", str(a.cold), "--frames", str(a.frames)]
    out = subprocess.run(cmd, env=env, cwd=str(tree), capture_output=True, text=True, timeout=600)
    if out.returncode != 0:
        raise SystemExit(f"worker in {tree} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _keys():
    return [f"{c}_{k}_{h}" for h in HEATS for k in KINDS for c in CASES]


def _total(r: dict, kind: str, heat: str) -> float:
    return sum(r[f"{c}_{kind}_{heat}"] for c in ("core", "send", "poll"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ab", metavar="REF", help="git revision to compare this tree against (OLD)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--warm", type=int, default=400)
    ap.add_argument("--cold", type=int, default=60)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        print(json.dumps(worker(a.n, a.warm, a.cold, a.frames)))
        return 0
    ref_dir = None
    try:
        if a.ab:
            ref_dir = Path(tempfile.mkdtemp(prefix="tick-ref-"))
            ref_dir.rmdir()
            subprocess.run(["git", "-C", str(TREE), "worktree", "add", "--detach", str(ref_dir), a.ab],
                           check=True, capture_output=True)
        runs: dict[str, list[dict]] = {"old": [], "new": [], "old2": []}
        for r in range(a.rounds if a.ab else 1):
            if ref_dir is not None:
                runs["old"].append(_run_tree(ref_dir, a))
            runs["new"].append(_run_tree(TREE, a))
            if ref_dir is not None:
                runs["old2"].append(_run_tree(ref_dir, a))
            print(f"round {r + 1} done", file=sys.stderr, flush=True)
        med = {name: {k: statistics.median(x[k] for x in rs) for k in rs[0]} for name, rs in runs.items() if rs}
        for m in med.values():
            for kind in KINDS:
                for heat in HEATS:
                    m[f"core+send+poll_{kind}_{heat}"] = _total(m, kind, heat)
        new = med["new"]
        print(f"agent {int(new['agent'])} of lattice{a.n} ({int(new['edges'])} bearing edges), thread CPU per tick, "
              f"median us (over {a.warm} warm / {a.cold} cold ticks per run, median over {a.rounds if a.ab else 1} rounds)")
        cols = _keys() + [f"core+send+poll_{k}_{h}" for h in HEATS for k in KINDS]
        if ref_dir is None:
            for k in cols:
                print(f"  {k:28s} {new[k]:9.1f}")
            return 0
        old, old2 = med["old"], med["old2"]
        print(f"  {'case':28s} {'OLD':>9s} {'NEW':>9s} {'NEW/OLD':>8s} {'OLD/OLD':>8s}   (OLD = {a.ab})")
        for k in cols:
            print(f"  {k:28s} {old[k]:9.1f} {new[k]:9.1f} {new[k] / old[k]:8.2f} {old2[k] / old[k]:8.2f}")
        print(f"  steps that ticked: OLD {old['step_ticks_warm']:.2f} NEW {new['step_ticks_warm']:.2f} (1.00 = every one)")
        return 0
    finally:
        if ref_dir is not None:
            subprocess.run(["git", "-C", str(TREE), "worktree", "remove", "--force", str(ref_dir)], capture_output=True)


if __name__ == "__main__":
    sys.exit(main())
