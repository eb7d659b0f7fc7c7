"""Ground-station sensors against the stub, side by side with the stub's own truth sensors.

One `swarm-sitl` (on-ground pyramid5 by default, holding still) publishes its truth-based Camera
and Range on run `truth`; one `swarm-bridge sensors` reads the same vehicles' MAVLink telemetry
(50 Hz) and publishes on run `gs`; both go to a zenoh router in this process. Printed, from one
run: CPU of each process (d(utime + stime) / d(wall), /proc) in total and per vehicle, messages
per second of each, and the largest |b_gs - b_truth| over matching (agent, neighbour) entries
against the bound GLOBAL_POSITION_INT's 1e-7 deg / 1 mm rounding allows.

    .venv/bin/python tests/bench/bench_ground_sensors.py [--scenario pyramid5] [--seconds 20]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from controllers.scenario import load_scenario  # noqa: E402
from sitl.testing import free_udp_base  # noqa: E402
from swarm_bridge.bus import keys  # noqa: E402
from swarm_bridge.bus.schema import Camera  # noqa: E402
from swarm_bridge.bus.session import BusSubscriber, free_tcp_endpoint, open_session  # noqa: E402


def cpu_s(pid: int) -> float:
    f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="pyramid5")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--warmup", type=float, default=5.0)
    a = ap.parse_args()
    sc = load_scenario(a.scenario)
    base = free_udp_base(sc.n)
    ep = free_tcp_endpoint()
    hub = open_session("router", listen=[ep])
    procs = []
    try:
        with BusSubscriber(hub, keys.all_agents("truth", "camera"), expect=Camera, n=sc.n) as s_truth, \
                BusSubscriber(hub, keys.all_agents("gs", "camera"), expect=Camera, n=sc.n) as s_gs:
            sitl = subprocess.Popen([sys.executable, "-m", "sitl.cli", a.scenario, "--base-port", str(base),
                                     "--airframe", "multirotor", "--on-ground", "--zenoh-connect", ep, "--run-id", "truth"],
                                    stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, start_new_session=True)
            procs.append(sitl)
            assert sitl.stdout.readline().startswith("swarm-sitl: ready")
            argv = [sys.executable, "-m", "swarm_bridge.cli", "sensors", a.scenario, "--zenoh-connect", ep, "--run-id", "gs"]
            for i in range(sc.n):
                argv += ["--vehicle", f"{i}=udpout:127.0.0.1:{base + i}"]
            gs = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, start_new_session=True)
            procs.append(gs)
            assert gs.stdout.readline().startswith("swarm-bridge sensors: ready")
            time.sleep(a.warmup)
            s_truth.drain()
            s_gs.drain()
            c0 = [cpu_s(p.pid) for p in procs]
            t0 = time.monotonic()
            time.sleep(a.seconds)
            c1 = [cpu_s(p.pid) for p in procs]
            dt = time.monotonic() - t0
            truth = {}
            for m, _ in s_truth.drain():
                for j, b in zip(m.ids, m.b_body):
                    truth[(m.agent, int(j))] = b
            gs_msgs = [m for m, _ in s_gs.drain()]
            worst = max(float(np.linalg.norm(b - truth[(m.agent, int(j))])) for m in gs_msgs for j, b in zip(m.ids, m.b_body))
            n_truth = sum(1 for _ in truth)
        sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
        from test_ground_sensors import _quantization_tolerance
        from sitl.autopilot import GeoOrigin

        p0 = np.array(sc.initial_state(0)[0]) * [1, 1, 0]
        tol, _ = _quantization_tolerance(p0, sc.bearing_edges, GeoOrigin())
        print(f"load average {os.getloadavg()[0]:.2f}; {a.scenario} n={sc.n}, {dt:.1f} s")
        for name, c_a, c_b in (("swarm-sitl (truth sensors)", c0[0], c1[0]), ("swarm-bridge sensors", c0[1], c1[1])):
            cpu = (c_b - c_a) / dt
            print(f"  {name:28s} CPU {100 * cpu:5.1f} % of a core, {100 * cpu / sc.n:4.2f} % per vehicle")
        print(f"  cameras/s: ground station {len(gs_msgs) / dt:.1f} (truth pairs seen: {n_truth})")
        print(f"  max |b_gs - b_truth| = {worst:.2e}  (quantization bound {tol:.2e}, ratio {worst / tol:.2f})")
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
        hub.close()


if __name__ == "__main__":
    main()
