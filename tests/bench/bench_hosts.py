"""Benchmark: one host vs three hosts (network namespaces), cube8 side by side in one run.

Each pair runs the same scenario, seed and speedup twice, in alternating order:
- one host: `Rehearsal` (in-process hub router, every process its client on 127.0.0.1);
- three hosts: `MultiHostRehearsal` on a `NetnsLab(k=2)`: ground-station router + recorder +
  monitor + SITL, two agent hosts with a router and 4 agents each, routers linked over veths.
With --delay-ms D, each pair also runs three hosts with D ms of one-way delay on every agent
host's link (a user-space relay, swarm_bridge.relay: no netem here). Printed per pair and as medians: time to converge (sim s) and the ratio three-host / one-host;
steady-state camera-to-setpoint latency p50/p99 (the agents' loop_latency once all are in
control); the routers' CPU (fraction of a core over the run). The camera path crosses one router
on one host (SITL -> hub -> agent) and two across hosts (SITL -> ground router -> host router ->
agent), so the latency difference is what one router hop over a veth adds.

    flock /work/heavy.lock .venv/bin/python tests/bench/bench_hosts.py [--pairs 3] [--duration 25]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

KEYS = ("converged", "time_to_converge", "bearing_error", "latency_steady_p50_ms", "latency_steady_p99_ms",
        "latency_p50_ms", "latency_p99_ms", "wall_time_s")


def one_host(duration: float, seed: int, speedup: float, run_dir: str) -> dict:
    from swarm_bridge.rehearsal import Rehearsal, RehearsalConfig

    rh = Rehearsal(RehearsalConfig("cube8", duration=duration, seed=seed, speedup=speedup, run_dir=run_dir))
    with rh:
        t0 = time.process_time()
        rh.run()
        hub_cpu = time.process_time() - t0  # this process is the hub (router + monitor)
    s = rh.summary()
    out = {k: s.get(k) for k in KEYS}
    out["hub_cpu_frac"] = round(hub_cpu / max(s["wall_time_s"], 1e-9), 4)
    return out


def three_hosts(duration: float, seed: int, speedup: float, run_dir: str, delay_ms: float = 0.0) -> dict:
    from swarm_bridge.multihost import HostsConfig, MultiHostRehearsal
    from swarm_bridge.netns import NetnsLab

    with NetnsLab(k=2) as lab:
        delays = {h: delay_ms for h in lab.agent_hosts} if delay_ms > 0 else {}
        mh = MultiHostRehearsal(HostsConfig("cube8", duration=duration, seed=seed, speedup=speedup,
                                            run_dir=run_dir, link_delay_ms=delays), lab)
        with mh:
            mh.run()
    s = mh.summary()
    out = {k: s.get(k) for k in KEYS}
    out["router_cpu_frac"] = s.get("router_cpu_frac")
    out["error"] = s.get("error")
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--duration", type=float, default=25.0)
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--delay-ms", type=float, default=0.0,
                    help="also a three-host run with this one-way delay on every agent host's link (relay)")
    a = ap.parse_args()
    from swarm_bridge.netns import netns_available

    reason = netns_available()
    if reason:
        print(f"bench_hosts: needs network namespaces: {reason}", file=sys.stderr)
        return 2
    os.environ.setdefault("HOME", tempfile.mkdtemp())
    rows = []
    for k in range(a.pairs):
        pair = {}
        order = ("one", "three") if k % 2 == 0 else ("three", "one")
        for which in order:
            d = tempfile.mkdtemp(prefix=f"bench-hosts-{which}-")
            fn = one_host if which == "one" else three_hosts
            pair[which] = fn(a.duration, 0, a.speedup, d)
        if a.delay_ms > 0:
            pair["delayed"] = three_hosts(a.duration, 0, a.speedup, tempfile.mkdtemp(prefix="bench-hosts-delay-"),
                                          a.delay_ms)
        ratio = (pair["three"]["time_to_converge"] / pair["one"]["time_to_converge"]
                 if pair["one"]["time_to_converge"] and pair["three"]["time_to_converge"] else None)
        pair["ttc_ratio"] = ratio
        rows.append(pair)
        print(json.dumps({"pair": k, **pair}), flush=True)

    def med(which, key):
        xs = [r[which][key] for r in rows if r[which].get(key) is not None]
        return round(statistics.median(xs), 4) if xs else None

    ratios = [r["ttc_ratio"] for r in rows if r["ttc_ratio"] is not None]
    print(f"\ncube8, {a.pairs} pairs, duration {a.duration:g} sim s, speedup {a.speedup:g}")
    print(f"{'':28s}{'one host':>12s}{'three hosts':>14s}")
    for key in ("time_to_converge", "latency_steady_p50_ms", "latency_steady_p99_ms"):
        print(f"{key:28s}{med('one', key)!s:>12s}{med('three', key)!s:>14s}")
    print(f"{'ttc ratio three/one':28s}{'':>12s}{round(statistics.median(ratios), 4) if ratios else None!s:>14s}"
          f"   (each pair: {', '.join(f'{x:.3f}' for x in ratios)})")
    if a.delay_ms > 0:
        for key in ("time_to_converge", "latency_steady_p50_ms", "latency_steady_p99_ms"):
            print(f"{key + f' +{a.delay_ms:g} ms link':28s}{'':>12s}{med('delayed', key)!s:>14s}")
    def deltas(key):  # per pair, three hosts - one host (run back to back: less of the machine's drift)
        return [r["three"][key] - r["one"][key] for r in rows if r["three"].get(key) is not None
                and r["one"].get(key) is not None]

    d50, d99 = deltas("latency_steady_p50_ms"), deltas("latency_steady_p99_ms")
    if d50 and d99:
        print(f"{'added by one router hop':28s}p50 {statistics.median(d50):+.3f} ms, p99 {statistics.median(d99):+.3f} ms"
              f"   (median of the pairs' differences; p50 each pair: {', '.join(f'{x:+.2f}' for x in d50)})")
    cpu: dict[str, list] = {}
    for r in rows:
        for name, v in (r["three"].get("router_cpu_frac") or {}).items():
            cpu.setdefault(name, []).append(v)
    print(f"{'router CPU (core fraction)':28s}" + ", ".join(f"{n} {statistics.median(v):.3f}" for n, v in sorted(cpu.items()))
          + f"; one-host hub process {med('one', 'hub_cpu_frac')}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    sys.exit(main())
