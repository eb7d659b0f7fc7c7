"""The I/O floor of an agent process: what n processes cost that do an agent's I/O and nothing else.

For each size n, in this one run: a router-mode zenoh session in this process (the hub, with
the rehearsal's lean runtime), a load process publishing every agent's Camera-sized payload at
30 Hz (phases spread over the period, like the free-running cameras) and a 10 Hz Clock, and n
floor agents. Each floor agent is a zenoh client with an agent's subscriptions (its camera as a
direct callback that wakes the main thread through a pipe; its in-neighbours' shares and the
clock as FIFO queues; 4 nearest neighbours both ways on the bench lattice) and an agent's loop:
50 Hz deadline pacing, per tick drain the UDP socket, send an #84- and an #82-sized datagram,
drain the queues (bytes only: no schema, no math), put a Share-sized payload on each new camera
message and a State-sized one at 10 Hz.

Printed: cores per floor agent, hub and load process over a steady window (utime + stime from
/proc), beside the real agent's cost that bench_bridge.py prints for the same lattice. The gap
between the two is the agent's Python work (decoding, law, limits, bookkeeping), not its I/O.

    .venv/bin/python tests/bench/bench_agent_floor.py [--sizes 16,32] [--window 10]
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: proc_stat

from bench_bridge import lattice_graph  # noqa: E402
from proc_stat import process_cpu_s  # noqa: E402

from swarm_bridge.bus.session import free_tcp_endpoint, open_session  # noqa: E402
from swarm_bridge.rehearsal import ZENOH_RUNTIME_LEAN, _zenoh_runtime  # noqa: E402

FLOOR_AGENT = r"""
import os, select, socket, sys, time, zenoh
i, hub, udp_port = int(sys.argv[1]), sys.argv[2], int(sys.argv[3])
nbrs = [int(x) for x in sys.argv[4].split(",") if x]
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", f'["{hub}"]')
conf.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(conf)
r, w = os.pipe()
os.set_blocking(r, False)
os.set_blocking(w, False)
latest = [None]
def on_camera(sample):
    latest[0] = sample.payload.to_bytes()
    try:
        os.write(w, b"x")
    except BlockingIOError:
        pass
cam_sub = s.declare_subscriber(f"floor/agent/{i}/camera", zenoh.handlers.Callback(on_camera, indirect=False))
pulls = [s.declare_subscriber(f"floor/agent/{j}/share", zenoh.handlers.FifoChannel(64)) for j in nbrs]
pulls.append(s.declare_subscriber("floor/clock", zenoh.handlers.FifoChannel(64)))
pub_share = s.declare_publisher(f"floor/agent/{i}/share", express=True)
pub_state = s.declare_publisher(f"floor/agent/{i}/state", express=True)
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sock.bind(("127.0.0.1", 0))
sock.setblocking(False)
dst = ("127.0.0.1", udp_port)
sp84, sp82, share, state = b"\xfd" * 65, b"\xfd" * 51, b"s" * 400, b"t" * 264
period, t_next, last_cam, t_state = 0.02, time.monotonic(), None, 0.0
try:
    while True:
        now = time.monotonic()
        if now < t_next:
            select.select([r], [], [], t_next - now)
            try:
                os.read(r, 64)
            except BlockingIOError:
                pass
            continue
        t_next = max(t_next + period, now)
        while True:
            try:
                sock.recv(512)
            except BlockingIOError:
                break
        sock.sendto(sp84, dst)
        sock.sendto(sp82, dst)
        for p in pulls:
            while p.try_recv() is not None:
                pass
        if latest[0] is not last_cam:
            last_cam = latest[0]
            pub_share.put(share)
        if now - t_state >= 0.1:
            t_state = now
            pub_state.put(state)
except KeyboardInterrupt:
    pass
finally:
    s.close()
"""

LOAD = r"""
import sys, time, zenoh
hub, n = sys.argv[1], int(sys.argv[2])
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", f'["{hub}"]')
conf.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(conf)
pubs = [s.declare_publisher(f"floor/agent/{i}/camera", express=True) for i in range(n)]
clock = s.declare_publisher("floor/clock", express=True)
camera = b"c" * (8 + 28 + 34 * 5 + 32)
t0, k = time.monotonic(), 0
try:
    while True:  # 100 slots per second: agent i's camera in slots (i * 100 // n + {0, 33, 67}) % 100
        time.sleep(max(0.0, t0 + k * 0.01 - time.monotonic()))
        for i in range(n):
            if (k - i * 100 // n) % 100 in (0, 33, 67):
                pubs[i].put(camera)
        if k % 10 == 0:
            clock.put(b"k" * 40)
        k += 1
except KeyboardInterrupt:
    pass
finally:
    s.close()
"""


def in_neighbours(n: int, k: int = 4) -> dict[int, list[int]]:
    """Each agent's in-neighbours (whose Shares it reads) in bench_bridge's lattice graph."""
    _, edges = lattice_graph(n, k)
    return {i: sorted(j for j, h in edges if h == i) for i in range(n)}


cpu_s = process_cpu_s  # utime + stime of every thread of pid, seconds


def run_size(n: int, warmup: float, window: float) -> dict:
    hub_ep = free_tcp_endpoint()
    with _zenoh_runtime(ZENOH_RUNTIME_LEAN):
        hub = open_session(mode="router", listen=[hub_ep])
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))

    def sink() -> None:
        while True:
            try:
                udp.recv(512)
            except OSError:
                return

    threading.Thread(target=sink, daemon=True).start()
    nbrs = in_neighbours(n)
    procs: list[subprocess.Popen] = []
    try:
        procs.append(subprocess.Popen([sys.executable, "-c", LOAD, hub_ep, str(n)]))
        for i in range(n):
            procs.append(subprocess.Popen([sys.executable, "-c", FLOOR_AGENT, str(i), hub_ep,
                                           str(udp.getsockname()[1]), ",".join(map(str, nbrs[i]))]))
        time.sleep(warmup)
        roles = {"floor agent": [p.pid for p in procs[1:]], "hub": [os.getpid()], "load": [procs[0].pid]}
        a = {r: [cpu_s(p) for p in pids] for r, pids in roles.items()}
        t0 = time.monotonic()
        time.sleep(window)
        b = {r: [cpu_s(p) for p in pids] for r, pids in roles.items()}
        dt = time.monotonic() - t0
        return {r: sum(y - x for x, y in zip(a[r], b[r])) / dt / len(a[r]) for r in roles}
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        hub.close()
        udp.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="16,32")
    ap.add_argument("--warmup", type=float, default=6.0)
    ap.add_argument("--window", type=float, default=10.0)
    args = ap.parse_args(argv)
    for n in (int(x) for x in args.sizes.split(",")):
        c = run_size(n, args.warmup, args.window)
        print(f"n={n:3d}: floor agent {c['floor agent']:.4f} core each ({n * c['floor agent']:.2f} for all), "
              f"hub {c['hub']:.3f}, load {c['load']:.3f}; load average {os.getloadavg()[0]:.1f}", flush=True)
    print("compare: the real agent's 'per agent' core figure in bench_bridge.py's swarm lines (same lattice)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
