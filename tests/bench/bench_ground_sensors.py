"""CPU of `swarm-bridge sensors` (the ground-station sensors) per wall second and per exposure,
this tree against a reference tree side by side in one run.

For each swarm size: one `swarm-sitl` stub (this tree's, no sensors or Clock of its own: the
feed) serves n vehicles' MAVLink telemetry on UDP; `swarm-bridge sensors` of a tree reads it
as in a flight (50 Hz GLOBAL_POSITION_INT + ATTITUDE_QUATERNION per vehicle, 30 Hz free-running
cameras) and publishes on a real zenoh router in this process, which counts its Camera messages.
Rounds alternate the trees (ABBA...), each a fresh stub + sensors pair; a round measures the
sensors process's CPU (d(utime + stime) / d(wall) from /proc) after a warm-up. Printed per size
and tree: CPU % of a core (mean and range over rounds), cameras/s received (n x 30 when every
vehicle is fresh; the share of stale exposures comes from the process's --json counters), CPU
per published camera, and the ratio NEW/OLD.

    .venv/bin/python tests/bench/bench_ground_sensors.py [--ab REF] [--sizes 4,16] [--rounds 2] [--seconds 10]

Sizes: 4 is tetra4; 8 cube8; other n a generated grid scenario (4-neighbour bearing edges).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: proc_stat

from proc_stat import process_cpu_s  # noqa: E402
from ref_tree import ref_worktree  # noqa: E402
from sitl.testing import free_udp_base  # noqa: E402
from swarm_bridge.bus import keys  # noqa: E402
from swarm_bridge.bus.schema import Camera  # noqa: E402
from swarm_bridge.bus.session import BusSubscriber, free_tcp_endpoint, open_session  # noqa: E402

_GRID_TOML = """name = "grid{n}"
description = "bench: {n} vehicles on a {w} x {h} grid, 2 m apart, bearing edges to the grid neighbours"
[formation]
positions = {positions}
bearing_edges = {edges}
[initial]
seed = 7
position_noise = 0.5
attitude_noise_deg = 25.0
scale = 1.2
[control]
law = "bearing_only"
rate_hz = 50.0
[sensors]
bearing_noise_deg = 0.5
range_noise_m = 0.02
fov_deg = 360.0
max_range_m = 50.0
dropout = 0.0
rate_hz = 30.0
"""


cpu_s = process_cpu_s


def scenario_for(n: int, tmp: Path) -> str:
    if n == 4:
        return "tetra4"
    if n == 8:
        return "cube8"
    w = int(round(n ** 0.5))
    while n % w:
        w -= 1
    h = n // w
    pos = [[2.0 * (k // w), 2.0 * (k % w), -10.0] for k in range(n)]
    edges = []
    for k in range(n):
        r, c = divmod(k, w)
        for dr, dc in ((0, 1), (1, 0)):
            if r + dr < h and c + dc < w:
                j = (r + dr) * w + c + dc
                edges += [[k, j], [j, k]]
    path = tmp / f"grid{n}.toml"
    path.write_text(_GRID_TOML.format(n=n, w=w, h=h, positions=pos, edges=edges))
    return str(path)


def _stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def one_round(tree: Path, scen: str, n: int, hub, ep: str, warmup: float, seconds: float) -> dict:
    """One stub + one sensors process of `tree`: -> {cpu (cores), cams (per s), exposures (per s)}."""
    base = free_udp_base(n)
    run = f"gs{time.monotonic_ns()}"
    procs = []
    try:
        with BusSubscriber(hub, keys.all_agents(run, "camera"), expect=Camera, n=n) as sub:
            sitl = subprocess.Popen([sys.executable, "-m", "sitl.cli", scen, "--base-port", str(base), "--airframe",
                                     "multirotor", "--on-ground", "--no-sensors", "--no-clock", "--zenoh-connect", ep,
                                     "--run-id", run + "-stub"], cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)),
                                    stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, start_new_session=True)
            procs.append(sitl)
            assert sitl.stdout.readline().startswith("swarm-sitl: ready")
            argv = [sys.executable, "-m", "swarm_bridge.cli", "sensors", scen, "--zenoh-connect", ep, "--run-id", run, "--json"]
            for i in range(n):
                argv += ["--vehicle", f"{i}=udpout:127.0.0.1:{base + i}"]
            gs = subprocess.Popen(argv, cwd=tree, env=dict(os.environ, PYTHONPATH=str(tree)), stdout=subprocess.PIPE,
                                  stderr=subprocess.DEVNULL, text=True, start_new_session=True)
            procs.append(gs)
            assert gs.stdout.readline().startswith("swarm-bridge sensors: ready")
            time.sleep(warmup)
            sub.drain()
            c0, t0 = cpu_s(gs.pid), time.monotonic()
            time.sleep(seconds)
            c1, dt = cpu_s(gs.pid), time.monotonic() - t0
            cams = len(sub.drain())
            os.killpg(gs.pid, signal.SIGTERM)
            out = gs.communicate(timeout=20)[0].strip().splitlines()
            st = json.loads(out[-1]) if out else {}
    finally:
        _stop(procs)
    stale = sum(st.get("stale", [0])) / max(1, sum(st.get("exposures", [0])))
    return {"cpu": (c1 - c0) / dt, "cams": cams / dt, "stale": stale}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ab", metavar="REF", help="also run the sensors of git ref REF (a temporary worktree), side by side")
    ap.add_argument("--sizes", default="4,16")
    ap.add_argument("--rounds", type=int, default=2, help="rounds per tree and size (alternating)")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--warmup", type=float, default=4.0)
    a = ap.parse_args()
    sizes = [int(s) for s in a.sizes.split(",")]
    ep = free_tcp_endpoint()
    hub = open_session("router", listen=[ep])
    with contextlib.ExitStack() as stack:
        trees = {"NEW": ROOT}
        if a.ab:
            trees = {"OLD": stack.enter_context(ref_worktree(a.ab)), "NEW": ROOT}
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bench-gs-")))
        print(f"load average {os.getloadavg()[0]:.2f}; trees: " + ", ".join(f"{k}={v}" for k, v in trees.items()))
        results = {}
        for n in sizes:
            scen = scenario_for(n, tmp)
            order = list(trees)
            for r in range(a.rounds):
                for label in (order if r % 2 == 0 else order[::-1]):
                    res = one_round(trees[label], scen, n, hub, ep, a.warmup, a.seconds)
                    results.setdefault((n, label), []).append(res)
                    print(f"  n={n:3d} {label} round {r}: CPU {100 * res['cpu']:5.1f} % core, cameras {res['cams']:6.1f}/s "
                          f"(of {n * 30}/s), stale exposures {100 * res['stale']:.1f} % of the run's", flush=True)
        print(f"load average {os.getloadavg()[0]:.2f}")
        print(f"{'n':>4} {'tree':4} {'CPU % core':>18} {'cameras/s':>10} {'CPU us/camera':>16}")
        for n in sizes:
            per_exp = {}
            for label in trees:
                rs = results[(n, label)]
                cpu = sum(x["cpu"] for x in rs) / len(rs)
                cams = sum(x["cams"] for x in rs) / len(rs)
                per_exp[label] = (cpu, 1e6 * cpu / cams if cams else float("nan"))
                lo, hi = min(x["cpu"] for x in rs), max(x["cpu"] for x in rs)
                print(f"{n:4d} {label:4} {100 * cpu:6.1f} ({100 * lo:4.1f}-{100 * hi:4.1f}) {cams:10.1f} {per_exp[label][1]:16.0f}")
            if "OLD" in per_exp:
                print(f"{n:4d} NEW/OLD CPU per wall s {per_exp['NEW'][0] / per_exp['OLD'][0]:.2f}x, "
                      f"per exposure {per_exp['NEW'][1] / per_exp['OLD'][1]:.2f}x")
    hub.close()


if __name__ == "__main__":
    main()
