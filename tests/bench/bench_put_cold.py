"""What a zenoh put costs the putting thread, back to back and after a short sleep, side by side.

A client session (the agents' kind) connected to a router in a child process on a free loopback
port (scouting off), one DROP publisher per case (express and not, a State-sized and a
Share-sized payload). Each round times 2000 puts with time.thread_time_ns(): back to back, then
with a 0.5 ms sleep before each put (a control loop's thread wakes to a cold cache), and the
sleeps alone. Printed per case: the median over rounds of thread CPU per put, back to back and
after a sleep (the sleep's own cost taken off), and their ratio.

    flock /work/heavy.lock .venv/bin/python tests/bench/bench_put_cold.py [--rounds 5]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from swarm_bridge.bus.session import declare_publisher, free_tcp_endpoint, open_session  # noqa: E402

ROUTER = """
import sys, time
sys.path.insert(0, {root!r})
from swarm_bridge.bus.session import open_session
s = open_session("router", listen=[{ep!r}])
sub = s.declare_subscriber("bench/**", lambda sample: None)
print("ready", flush=True)
sys.stdin.read()
"""

PUTS = 2000
GAP_S = 0.0005


def _per_call_us(f) -> float:
    t0 = time.thread_time_ns()
    for _ in range(PUTS):
        f()
    return (time.thread_time_ns() - t0) / PUTS / 1000.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args()
    ep = free_tcp_endpoint()
    router = subprocess.Popen([sys.executable, "-c", ROUTER.format(root=str(ROOT), ep=ep)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        if router.stdout.readline().strip() != "ready":
            raise SystemExit("bench_put_cold: the router did not start")
        s = open_session("client", connect=[ep])
        try:
            print(f"thread CPU per put, us (median of {a.rounds} rounds of {PUTS}; after a {GAP_S * 1e3:g} ms sleep, "
                  "the sleep's own cost taken off)")
            for express in (True, False):
                for size in (160, 600):
                    pub = declare_publisher(s, f"bench/{size}/{int(express)}", block=False, express=express)
                    payload = b"x" * size
                    for _ in range(200):
                        pub.put(payload)
                    warm, cold = [], []
                    for _ in range(a.rounds):
                        warm.append(_per_call_us(lambda: pub.put(payload)))
                        both = _per_call_us(lambda: (time.sleep(GAP_S), pub.put(payload)))
                        cold.append(both - _per_call_us(lambda: time.sleep(GAP_S)))
                    w, c = statistics.median(warm), statistics.median(cold)
                    print(f"  express={str(express):5s} {size:4d} B   back to back {w:6.1f}   after a sleep {c:6.1f}"
                          f"   ratio {c / w:5.1f}")
                    pub.undeclare()
        finally:
            s.close()
    finally:
        router.stdin.close()
        try:
            router.wait(10)
        except subprocess.TimeoutExpired:
            router.kill()
            router.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
