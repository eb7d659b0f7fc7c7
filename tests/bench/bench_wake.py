"""What one agent tick costs when it runs after a sleep, against the same tick back to back.

The bridge's agents are 50 Hz loops that sleep between ticks. On this VM (2 vCPUs) code that
wakes after a sleep runs many times slower than the same code in a hot loop: caches, TLB and
branch predictors are cold (the vCPU halted, or 20 other processes ran in between). This bench
measures that tax on the real per-tick code, all in one run, side by side:

- `AgentCore.tick` of agent 5 of the bench lattice (n = 16, 4 nearest neighbours both ways,
  bearing_only), a fill tick (same messages: the law's output reused, limits and setpoint run)
  and a tick on a new Camera (the law runs), plus a neighbour's Share decoded and reduced;
- the same with a floor: a Python function of ~100 bytecodes that touches nothing else;
- each measured with thread CPU time (`time.thread_time_ns`), back to back (hot) and one call
  after each sleep of 1, 5 and 20 ms (20 ms: a 50 Hz loop's period).

Printed: median thread CPU per call and the ratio to hot. A ratio of 20 means a tick that costs
11 us in a loop costs ~220 us in a 50 Hz process: the reason per-agent CPU in a rehearsal is
several times what microbenchmarks of its parts add up to (docs/rehearsal.md).

    .venv/bin/python tests/bench/bench_wake.py [--calls 300]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_bridge import lattice_scenario  # noqa: E402

from controllers.scenario import load_scenario  # noqa: E402
from swarm_bridge.agent import AgentCore  # noqa: E402
from swarm_bridge.bus.schema import Camera, decode  # noqa: E402

SLEEPS_S = (0.0, 0.001, 0.005, 0.020)


def _floor(x: float = 1.0) -> float:
    s = 0.0
    for k in range(25):
        s += x * k
    return s


def cases(tmp: Path) -> list[tuple[str, object]]:
    sc = load_scenario(str(lattice_scenario(16, tmp / "lattice16.toml")))
    i = 5
    cores = {j: AgentCore(sc, j) for j in range(sc.n)}
    core = cores[i]
    p = sc.p_target + np.random.default_rng(0).normal(scale=0.1, size=sc.p_target.shape)
    q_level = np.array([1.0, 0.0, 0.0, 0.0])

    def camera(j: int, seq: int) -> Camera:
        ids = cores[j].tab.out_ids
        u = p[j] - p[ids]
        return Camera(j, seq, 1.0, 0.0, ids.astype(np.int64), u / np.linalg.norm(u, axis=1, keepdims=True),
                      np.full(len(ids), 0.01), q_level)

    shares = {j: core.share_entry(cores[j].share_message(1, 1.0, q_level, camera(j, 1), None))
              for j in core.tab.neighbours}
    cams = [camera(i, s) for s in range(64)]
    j0 = core.tab.neighbours[0]
    share_buf = cores[j0].share_message(1, 1.0, q_level, camera(j0, 1), None).encode()
    R, p_i = np.eye(3), p[i]
    seq = [0]

    def new_camera_tick():
        seq[0] += 1
        core.tick(R, p_i, cams[seq[0] % 64], None, shares)

    return [
        ("floor (100 bytecodes)", _floor),
        ("tick, fill", lambda: core.tick(R, p_i, cams[0], None, shares)),
        ("tick, new camera", new_camera_tick),
        ("Share decode + entry", lambda: core.share_entry(decode(share_buf, sc.n))),
    ]


def measure(fn, sleep_s: float, calls: int) -> float:
    """Median thread CPU [us] of one call made right after sleeping sleep_s (0: back to back)."""
    for _ in range(20):
        fn()
    ts = []
    for _ in range(calls):
        if sleep_s:
            time.sleep(sleep_s)
        t0 = time.thread_time_ns()
        fn()
        ts.append(time.thread_time_ns() - t0)
    return float(np.median(ts)) / 1e3


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=300, help="calls per case and sleep")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        rows = cases(Path(tmp))
        print(f"load average {os.getloadavg()[0]:.2f}; median thread CPU per call [us] (ratio to back to back)")
        print(f"{'':24s}" + "".join(f"{'hot' if s == 0 else f'after {s * 1e3:g} ms':>20s}" for s in SLEEPS_S))
        for name, fn in rows:
            us = [measure(fn, s, args.calls) for s in SLEEPS_S]
            print(f"{name:24s}" + "".join(f"{u:10.1f} ({u / us[0]:5.1f}x)" for u in us), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
