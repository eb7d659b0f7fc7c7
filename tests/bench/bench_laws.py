"""The law kernels side by side: this tree against another checkout, measured in one run.

    python tests/bench/bench_laws.py [--ref GIT_REV] [--rounds 5]

Times, in the same process per tree and alternating the trees round by round (a noisy 2-core
machine drifts; alternating spreads the drift over both):
- stacked_large: `laws.gradient` on the bench graph of `swarm-bridge bench` (n = 1000,
  m = 10,000 bearing + 1,000 distance edges: the bincount kernel);
- stacked_small: `laws.gradient` on cube8 (n = 8, 32 + 4 edges: the dense small-graph kernel);
- from_measurements: the simulator's measured-sensor path on cube8;
- agent: `agent_law.agent_velocity` for every agent of cube8 (the per-agent hot path).
Each figure is the median over rounds of the per-call median (microseconds); the last column is
this tree / ref (below 1: faster here). --ref (default HEAD~1 of this checkout) is extracted
with `git archive` into a temporary directory.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parents[2]

_CHILD = r"""
import json, sys, time
import numpy as np
from controllers import laws, agent_law
from controllers.scenario import load_scenario
from swarm_bridge.commands.bench import random_graph

def med(f, reps):
    f()
    ts = []
    for _ in range(reps):
        t = time.perf_counter(); f(); ts.append(time.perf_counter() - t)
    return 1e6 * float(np.median(ts))

big = random_graph()
sc = load_scenario("cube8")
rng = np.random.default_rng(0)
p = sc.p_target + rng.normal(scale=0.3, size=sc.p_target.shape)
from controllers import so3
R = so3.exp(rng.normal(scale=0.3, size=(sc.n, 3)))
args = (p, R, sc.bearing_edges, sc.bearing_targets, sc.distance_edges, sc.distance_targets)
b, r = laws.bearing_measurements(p, R, sc.bearing_edges)
bd, rd = laws.bearing_measurements(p, R, sc.distance_edges)
inputs = [agent_law.agent_inputs_from_state(*args, i=i) for i in range(sc.n)]
out = {
    "stacked_large": med(lambda: laws.gradient(*big), 30),
    "stacked_small": med(lambda: laws.gradient(*args), 2000),
    "from_measurements": med(lambda: laws.from_measurements("gradient", R, sc.bearing_edges, b, r, sc.bearing_targets,
                                                              sc.distance_edges, bd * rd[:, None], sc.distance_targets), 2000),
    "agent": med(lambda: [agent_law.agent_velocity(x, "gradient") for x in inputs], 500) / sc.n,
}
print(json.dumps(out))
"""


def run(tree: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    r = subprocess.run([sys.executable, "-c", _CHILD], env=env, capture_output=True, text=True, cwd=tree, timeout=600)
    if r.returncode:
        raise SystemExit(f"bench child in {tree} failed:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ref", default="HEAD~1", help="git revision to compare against (default HEAD~1)")
    ap.add_argument("--ref-dir", default=None, help="an extracted tree to compare against instead of --ref")
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-laws-") as tmp:
        ref = Path(a.ref_dir or tmp)
        if a.ref_dir is None:
            archive = subprocess.run(["git", "-C", str(HERE), "archive", a.ref], capture_output=True, check=True).stdout
            subprocess.run(["tar", "-x", "-C", str(ref)], input=archive, check=True)
        rows: dict[str, dict[str, list[float]]] = {}
        for _ in range(a.rounds):
            for name, tree in (("this", HERE), ("ref", ref)):
                for k, v in run(tree).items():
                    rows.setdefault(k, {"this": [], "ref": []})[name].append(v)
    print(f"{'kernel':<20}{'this us':>10}{'ref us':>10}{'this/ref':>10}   (ref = {a.ref_dir or a.ref}, {a.rounds} rounds)")
    for k, d in rows.items():
        t, r = statistics.median(d["this"]), statistics.median(d["ref"])
        print(f"{k:<20}{t:>10.2f}{r:>10.2f}{t / r:>10.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
