"""`swarm-bridge bench [--quick]`: the controllers' performance targets, measured in one run.

1. The stacked `laws.gradient` for n = 1000 agents, m = 10,000 directed bearing edges and
   1,000 distance edges (median of repeats) against `laws.gradient_loop_reference`, the same
   law as a per-edge Python loop, on the same inputs: targets stacked <= 1.5 ms, ratio >= 300.
2. A 60 s cube8 simulation at dt = 0.005 (12,000 steps): target < 1.5 s wall.
3. 1,000 cube8 initial conditions simulated together for 30 s at dt = 0.01: target < 20 s wall.
--quick: fewer repeats; item 3 runs 3 s of simulated time and reports the x10 estimate.
--json: one JSON object as the last line of stdout. Exit 0 whether targets pass or fail.
Other benchmarks (SITL, bridge, recorder) live in tests/bench/.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from typing import Any

import numpy as np

from controllers import laws, simulator, so3
from controllers.scenario import load_scenario
from swarm_bridge.cli_args import Parser


def random_graph(n: int = 1000, m: int = 10_000, k: int = 1_000, seed: int = 0):
    """A seeded benchmark formation: n agents uniform in a 100 m box with random attitudes,
    m directed bearing edges (m / n distinct out-neighbours per agent, no self-loops),
    k distinct undirected distance pairs; random unit targets b*, d* in [1, 20] m."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-50.0, 50.0, (n, 3))
    R = so3.exp(rng.normal(size=(n, 3)))
    per = m // n
    tails = np.repeat(np.arange(n), per)
    # distinct out-neighbours: a random offset in 1..n-1 without repeats per agent
    offs = np.stack([rng.choice(np.arange(1, n), per, replace=False) for _ in range(n)]).reshape(-1)
    be = np.stack([tails, (tails + offs) % n], axis=1)
    bt = rng.normal(size=(len(be), 3))
    bt /= np.linalg.norm(bt, axis=1, keepdims=True)
    pairs = set()
    while len(pairs) < k:
        a, b = (int(x) for x in rng.integers(0, n, 2))
        if a != b:
            pairs.add((min(a, b), max(a, b)))
    de = np.array(sorted(pairs))
    dt = rng.uniform(1.0, 20.0, len(de))
    return p, R, be, bt, de, dt


def bench_law(repeats: int, loop_repeats: int) -> dict[str, Any]:
    p, R, be, bt, de, dtg = random_graph()
    args = (p, R, be, bt, de, dtg, 1.0, 1.0)
    laws.gradient(*args)  # warm-up (scratch buffers, caches)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        v, w = laws.gradient(*args)
        times.append(time.perf_counter() - t)
    ref = getattr(laws, "gradient_loop_reference", None)
    out: dict[str, Any] = {"n": len(p), "m_bearing": len(be), "m_distance": len(de),
                           "stacked_median_s": statistics.median(times), "repeats": repeats}
    if ref is None:
        out.update(loop_median_s=None, ratio=None, max_rel_diff=None)
        return out
    loop_times = []
    for _ in range(loop_repeats):
        t = time.perf_counter()
        v_ref, w_ref = ref(*args)
        loop_times.append(time.perf_counter() - t)
    out["loop_median_s"] = statistics.median(loop_times)
    out["loop_repeats"] = loop_repeats
    out["ratio"] = out["loop_median_s"] / out["stacked_median_s"]
    out["max_rel_diff"] = float(max(np.abs(v - v_ref).max() / np.abs(v_ref).max(),
                                    np.abs(w - w_ref).max() / np.abs(w_ref).max()))
    return out


def bench_cube8_single() -> dict[str, Any]:
    s = load_scenario("cube8")
    simulator.simulate_scenario(s, duration=0.5, dt=0.005)  # warm-up
    t, c = time.perf_counter(), time.process_time()
    res = simulator.simulate_scenario(s, duration=60.0, dt=0.005)
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    return {"steps": res.steps, "law": res.law, "wall_s": wall, "cpu_s": cpu, "converged": res.summary()["converged"]}


def bench_cube8_batch(runs: int, duration: float) -> dict[str, Any]:
    s = load_scenario("cube8")
    t, c = time.perf_counter(), time.process_time()
    res = simulator.simulate_scenario(s, runs=runs, duration=duration, dt=0.01)
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    summ = res.summary()
    return {"runs": runs, "duration": duration, "steps": res.steps, "law": res.law, "wall_s": wall, "cpu_s": cpu,
            "fraction_converged": summ.get("fraction_converged"), "chunk_runs": res.info.get("chunk_runs")}


def main(argv: list[str]) -> int:
    ap = Parser(prog="swarm-bridge bench", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats; the 1,000-run item runs 3 s (x10 estimate)")
    ap.add_argument("--json", action="store_true", help="one JSON object as the last line of stdout")
    args = ap.parse_args(argv)
    results: dict[str, Any] = {"quick": args.quick}
    rows = []

    def row(name, value, target, ok, note=""):
        rows.append((name, value, target, "PASS" if ok else "FAIL"))
        print(f"{name:<60} {value:>11}   target {target:<10} {'PASS' if ok else 'FAIL'}{note}", flush=True)

    def cpu_note(r, scale=1.0):
        # the machine is shared: a process given much less than one core shows cpu << wall
        return f"   (cpu {r['cpu_s'] * scale:.2f} s{'; machine busy' if r['cpu_s'] < 0.8 * r['wall_s'] else ''})"

    print("swarm-bridge bench" + (" (quick)" if args.quick else ""), flush=True)
    law = bench_law(repeats=30 if args.quick else 200, loop_repeats=1 if args.quick else 3)
    results["law"] = law
    st = law["stacked_median_s"]
    row(f"stacked gradient n={law['n']} m={law['m_bearing']}+{law['m_distance']} (median of {law['repeats']})",
        f"{st * 1e3:.3f} ms", "<= 1.5 ms", st <= 1.5e-3)
    if law["loop_median_s"] is None:
        print("per-edge loop reference: laws.gradient_loop_reference not available", flush=True)
        results["targets_ok"] = False
    else:
        print(f"{'per-edge Python loop (gradient_loop_reference, median)':<60} {law['loop_median_s'] * 1e3:>8.1f} ms"
              f"   (max relative difference {law['max_rel_diff']:.1e})", flush=True)
        row("ratio loop / stacked", f"{law['ratio']:.0f} x", ">= 300 x", law["ratio"] >= 300)

    single = bench_cube8_single()
    results["cube8_60s"] = single
    row(f"cube8 60 s, dt 0.005 ({single['steps']} steps, {single['law']})", f"{single['wall_s']:.3f} s", "< 1.5 s",
        single["wall_s"] < 1.5, cpu_note(single))

    duration = 3.0 if args.quick else 30.0
    batch = bench_cube8_batch(1000, duration)
    results["cube8_1000_runs"] = batch
    est = batch["wall_s"] * (30.0 / duration)
    label = f"1,000 cube8 runs x 30 s, dt 0.01 ({batch['law']}, chunks of {batch['chunk_runs']})"
    if args.quick:
        label = label.replace("x 30 s", "x 3 s -> x10 estimate")
    row(label, f"{est:.2f} s", "< 20 s", est < 20.0, cpu_note(batch, 30.0 / duration))
    results["rows"] = [dict(zip(("name", "value", "target", "verdict"), r)) for r in rows]
    results["all_pass"] = all(r[3] == "PASS" for r in rows)
    if args.json:
        print(json.dumps(results))
    return 0
