"""The law kernels side by side: two checkouts measured in one process, alternating.

    python tests/bench/bench_laws.py --trees OLD NEW [--rounds 60]   # NEW / OLD
    python tests/bench/bench_laws.py [--ref GIT_REV]                   # this tree / GIT_REV (default HEAD~1)

Both trees' `controllers` packages are imported into one interpreter (the first under an alias),
and every case is timed for OLD then NEW, round after round, on the same input arrays:
- stacked_large(_bearing_only): `laws.gradient` / `laws.bearing_only` on the bench graph of
  `swarm-bridge bench` (n = 1000, m = 10,000 bearing + 1,000 distance edges: the bincount kernel);
- stacked_small(_bearing_only): the same laws on cube8 (n = 8, 32 + 4 edges: the dense kernel);
- from_measurements(_large): the simulator's measured-sensor path on cube8 / the bench graph;
- agent(_bearing_only, _paper_literal): `agent_law.agent_velocity` per agent of cube8 (the
  per-agent hot path).
A figure is the minimum over rounds of the per-call thread CPU time (time.thread_time, in
microseconds), so time the scheduler gives to other processes on this shared 2-core machine is
not counted; new/old below 1 is faster in NEW. Run it under /work/heavy.lock.
"""

from __future__ import annotations

import argparse
import importlib
import os
import subprocess
import sys
import tempfile
import time
import timeit
from pathlib import Path

HERE = Path(__file__).resolve().parents[2]
_MODULES = ("so3", "laws", "agent_law", "scenario")


def _load(tree: Path, alias: str | None) -> dict:
    """Import `tree`'s controllers modules; with an alias, move them out of the way in
    sys.modules so the next tree imports its own."""
    sys.path.insert(0, str(tree))
    try:
        mods = {name: importlib.import_module(f"controllers.{name}") for name in _MODULES}
    finally:
        sys.path.pop(0)
    if alias:
        for key in [k for k in sys.modules if k == "controllers" or k.startswith("controllers.")]:
            sys.modules[f"{alias}.{key}"] = sys.modules.pop(key)
    return mods


def _cases(mods: dict, big: tuple, small: tuple) -> dict:
    L, A = mods["laws"], mods["agent_law"]

    def measured(p, R, be, bt, de, dt):
        b, r = L.bearing_measurements(p, R, be)
        bd, rd = L.bearing_measurements(p, R, de)
        u = bd * rd[:, None]
        return lambda: L.from_measurements("gradient", R, be, b, r, bt, de, u, dt)

    inputs = [A.agent_inputs_from_state(*small, i=i) for i in range(small[0].shape[0])]

    def agents(law):
        return lambda: [A.agent_velocity(x, law) for x in inputs]

    per_agent = len(inputs)
    return {
        "stacked_large": (lambda: L.gradient(*big), 1, 1),
        "stacked_large_bearing_only": (lambda: L.bearing_only(*big), 1, 1),
        "stacked_small": (lambda: L.gradient(*small), 100, 1),
        "stacked_small_bearing_only": (lambda: L.bearing_only(*small), 100, 1),
        "from_measurements_large": (measured(*big), 1, 1),
        "from_measurements": (measured(*small), 100, 1),
        "agent": (agents("gradient"), 20, per_agent),
        "agent_bearing_only": (agents("bearing_only"), 20, per_agent),
        "agent_paper_literal": (agents("paper_literal"), 20, per_agent),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trees", nargs=2, metavar=("OLD", "NEW"), help="two checkouts to compare: NEW / OLD")
    ap.add_argument("--ref", default="HEAD~1", help="without --trees: git revision of this checkout to compare against")
    ap.add_argument("--rounds", type=int, default=60)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-laws-") as tmp:
        if a.trees:
            old_tree, new_tree = (Path(t).resolve() for t in a.trees)
            names = tuple(a.trees)
        else:
            old_tree, new_tree = Path(tmp), HERE
            archive = subprocess.run(["git", "-C", str(HERE), "archive", a.ref], capture_output=True, check=True).stdout
            subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
            names = (a.ref, str(HERE))
        old = _load(old_tree, alias="bench_old")
        new = _load(new_tree, alias=None)
        sys.path.insert(0, str(new_tree))
        from swarm_bridge.commands.bench import random_graph  # the graph of `swarm-bridge bench`

        import numpy as np

        big = random_graph()
        sc = new["scenario"].load_scenario("cube8")
        rng = np.random.default_rng(0)
        p = sc.p_target + rng.normal(scale=0.3, size=sc.p_target.shape)
        R = new["so3"].exp(rng.normal(scale=0.3, size=(sc.n, 3)))
        small = (p, R, sc.bearing_edges, sc.bearing_targets, sc.distance_edges, sc.distance_targets)
        cases = {"old": _cases(old, big, small), "new": _cases(new, big, small)}
        best = {side: {k: float("inf") for k in cases[side]} for side in cases}
        for _ in range(a.rounds):
            for side in ("old", "new"):
                for k, (f, number, per) in cases[side].items():
                    t = min(timeit.repeat(f, number=number, repeat=3, timer=time.thread_time))
                    best[side][k] = min(best[side][k], t / number / per * 1e6)
    print(f"new = {names[1]}, old = {names[0]}; best of {a.rounds} alternating rounds, thread CPU us per call"
          f" (agent*: per agent); load average {os.getloadavg()[0]:.2f}")
    print(f"{'kernel':<28}{'old us':>10}{'new us':>10}{'new/old':>10}")
    for k in best["new"]:
        o, n = best["old"][k], best["new"][k]
        print(f"{k:<28}{o:>10.2f}{n:>10.2f}{n / o:>10.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
