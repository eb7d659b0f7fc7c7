"""Decoding cost per message: schema.decode one payload at a time vs batch_decode.decode_batch,
per message type and batch size (seeded random valid payloads, best thread CPU time of the
repeats, in one process).

    .venv/bin/python tests/bench/bench_decode_batch.py [--sizes 8,24,40,100,300] [--repeats 40]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from test_batch_decode import N, _valid  # noqa: E402

from swarm_bridge.bus import schema as S  # noqa: E402
from swarm_bridge.bus.batch_decode import decode_batch  # noqa: E402


def _best(f, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t = time.thread_time()
        f()
        best = min(best, time.thread_time() - t)
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="8,24,40,100,300")
    ap.add_argument("--repeats", type=int, default=40)
    a = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    print(f"# us per message, best of {a.repeats}; loadavg {os.getloadavg()[0]:.2f}")
    print(f"{'type':>7} {'batch':>6} {'decode':>8} {'batched':>8} {'ratio':>6}")
    for typ in (S.Camera, S.Share, S.State, S.Range):
        for m in (int(x) for x in a.sizes.split(",")):
            ps: list[bytes] = []
            while len(ps) < m:
                p = _valid(rng)
                if p[3] == typ.TYPE:
                    ps.append(p)
            one = _best(lambda: [S.decode(p, N) for p in ps], a.repeats) / m
            many = _best(lambda: decode_batch(ps, N), a.repeats) / m
            print(f"{typ.__name__:>7} {m:>6} {one * 1e6:8.2f} {many * 1e6:8.2f} {many / one:6.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
