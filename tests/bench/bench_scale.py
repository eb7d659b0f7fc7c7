"""Scale benchmark (issue 14), every figure measured in this one run and printed side by side.

1. Largest real-time swarm: rehearsals at speedup 1, recorder on, every vehicle its own agent
   (bench_bridge.bench_swarm: a generated lattice, 4 nearest neighbours both ways, camera 30 Hz,
   control 50 Hz), for each size in `--sizes` (ascending; by default the sweep stops at the
   first size that fails, `--keep-going` runs them all). A size holds when every agent's
   setpoint rate over the steady window is 50 Hz +-5 %. Printed per size: the rates (min /
   median), sim / wall, failsafe events, what the recorder lost, and the cores per process kind
   over the window:
     agents   every agent process (or host of several agents), summed; per agent beside it
     sitl     the SITL's physics and MAVLink (its main thread outside the tick hooks)
     sensors  the SITL's simulated sensors: the share of its main thread in the world's tick
              hooks (sensor model and puts, from its --stats) plus its zenoh threads
     hub      the zenoh threads of the rehearse process (the router)
     monitor  the Python threads of the rehearse process (decoding States, metrics, the table)
     recorder the recorder process
2. Latency at 8 agents x 50 Hz (camera and control at 50 Hz, free-running cameras), `--latency-runs`
   rehearsals (7): camera publish -> SET_POSITION_TARGET_LOCAL_NED on the wire (a UDP tap,
   bench_bridge.bench_latency) after the first 2 s of control, and the rehearsal summary's
   agent-reported loop latency split at the moment every agent is in control (steady state)
   from the start-up before it, recorder on as in `swarm-bridge rehearse` (`--latency-no-record`:
   off). Target: p99 < 2 ms in steady state and on the wire, in every run.

A/B (`--ab REF`): every measurement runs twice back to back, once with the code at REF (a
detached git worktree made for the run) and once with this tree, in child processes of this
script with PYTHONPATH pointing at that tree; the rows are printed side by side (REF first).

    flock /work/heavy.lock timeout 1500 .venv/bin/python tests/bench/bench_scale.py \\
        [--sizes 16,20,24,28,32] [--window 8] [--latency-runs 7] [--latency-seconds 15] \\
        [--skip-swarm] [--skip-latency] [--latency-no-record] [--keep-going] [--ab REF] [--rehearsal-arg KEY=VALUE ...]

`--rehearsal-arg KEY=VALUE` sets a RehearsalConfig field (VALUE parsed as JSON when it parses),
for example `--rehearsal-arg recorder_nice=0`.
"""

from __future__ import annotations

import contextlib
import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(HERE))

KINDS = ("agents", "sitl", "sensors", "hub", "monitor", "recorder")
LATENCY_TARGET_MS = 2.0


def _overrides(pairs, flag: str = "--rehearsal-arg") -> dict:
    """KEY=VALUE pairs -> {KEY: VALUE}, VALUE parsed as JSON when it parses."""
    out = {}
    for p in pairs:
        k, sep, v = p.partition("=")
        if not sep:
            raise SystemExit(f"{flag} {p!r}: expected KEY=VALUE")
        try:
            out[k] = json.loads(v)
        except ValueError:
            out[k] = v
    return out


def measure_swarm(n: int, window: float, overrides: dict) -> dict:
    import bench_bridge

    tmp = Path(tempfile.mkdtemp(prefix=f"bench-scale-{n}-"))
    return bench_bridge.bench_swarm(tmp, n, window, record=True, overrides=overrides)


def measure_latency(seconds: float, overrides: dict, record: bool = True) -> dict:
    import bench_bridge

    tmp = Path(tempfile.mkdtemp(prefix="bench-scale-lat-"))
    return bench_bridge.bench_latency(tmp, 8, seconds, record=record, stagger=True, overrides=overrides)


def _worker(args) -> int:
    ov = _overrides(args.rehearsal_arg)
    if args.worker == "swarm":
        r = measure_swarm(args.n, args.window, ov)
    else:
        r = measure_latency(args.latency_seconds, ov, record=not args.latency_no_record)
    print("RESULT " + json.dumps(r, default=float), flush=True)
    return 0


def _run_worker(tree: Path, kind: str, a, n: int = 0) -> dict:
    """This script in a child process with `tree` first on PYTHONPATH (its swarm_bridge, sitl,
    controllers; also in the processes the rehearsal spawns)."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    argv = [sys.executable, str(Path(__file__).resolve()), "--worker", kind, "--n", str(n), "--window", str(a.window),
            "--latency-seconds", str(a.latency_seconds)] + (["--latency-no-record"] if a.latency_no_record else [])
    for p in a.rehearsal_arg:
        argv += ["--rehearsal-arg", p]
    p = subprocess.run(argv, env=env, cwd=str(tree), capture_output=True, text=True, timeout=900)
    for line in reversed(p.stdout.splitlines()):
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT "):])
    return {"error": (p.stderr or p.stdout)[-800:], "n": n}


@contextlib.contextmanager
def _ref_tree(ref: str):
    """REF's code in a detached git worktree for the run (removed afterwards, unless it was there)."""
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", ref], capture_output=True, text=True,
                         check=True).stdout.strip()
    path = Path(tempfile.gettempdir()) / f"bench-scale-ref-{sha[:12]}"
    made = not path.exists()
    if made:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), sha], check=True,
                       capture_output=True)
    try:
        yield path
    finally:
        if made:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)], capture_output=True)


def _swarm_line(label: str, r: dict) -> str:
    if "error" in r:
        return f"  {label:>6} n={r.get('n', '?'):>3}: error: {r['error'].splitlines()[-1] if r['error'] else '?'}"
    c = r["cores"]
    n = r["n"]
    ok = "holds" if r["holds_50hz"] else "FAILS"
    cpu = " ".join(f"{k} {c.get(k, 0.0):.3f}" for k in KINDS)
    return (f"  {label:>6} n={n:>3}: {ok}  rate min {r['rate_min_hz']:5.2f} med {r['rate_median_hz']:5.2f} Hz  "
            f"sim/wall {r['sim_per_wall']:.3f}  failsafes {r.get('failsafe_events')}  recorder lost "
            f"{r.get('recorder_lost')}  | cores: {cpu}  total {sum(c.get(k, 0.0) for k in KINDS):.2f} "
            f"({c.get('agents', 0.0) / n:.4f} per agent)")


def _lat_row(label: str, k: int, r: dict) -> str:
    if "error" in r:
        return f"| {label} | {k} | error: {r['error'].splitlines()[-1] if r['error'] else '?'} | | | | |"

    def f(x):
        return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.2f}"
    steady = r.get("latency_steady_p99_ms")
    ok = steady is not None and steady < LATENCY_TARGET_MS and r.get("wire_p99_ms", math.inf) < LATENCY_TARGET_MS
    return (f"| {label} | {k} | {f(r.get('wire_p50_ms'))} / {f(r.get('wire_p99_ms'))} | "
            f"{f(r.get('latency_steady_p50_ms'))} / {f(steady)} | {f(r.get('latency_startup_p50_ms'))} / "
            f"{f(r.get('latency_startup_p99_ms'))} | {f(r.get('setpoint_rate_hz'))} | {'yes' if ok else 'NO'} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="16,20,24,28,32")
    ap.add_argument("--window", type=float, default=8.0)
    ap.add_argument("--latency-runs", type=int, default=7)
    ap.add_argument("--latency-seconds", type=float, default=15.0)
    ap.add_argument("--latency-no-record", action="store_true", help="latency runs without the recorder")
    ap.add_argument("--skip-swarm", action="store_true")
    ap.add_argument("--skip-latency", action="store_true")
    ap.add_argument("--keep-going", action="store_true", help="run every size even after one fails")
    ap.add_argument("--ab", metavar="REF", help="also run every measurement with the code at git REF, side by side")
    ap.add_argument("--rehearsal-arg", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--worker", choices=("swarm", "latency"), help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, default=0, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    os.environ.setdefault("HOME", tempfile.mkdtemp())
    if a.worker:
        return _worker(a)
    if not a.ab:
        return _measure(a, [("HEAD", ROOT)])
    with _ref_tree(a.ab) as ref:
        return _measure(a, [(a.ab[:10], ref), ("this", ROOT)])


def _measure(a, trees: list[tuple[str, Path]]) -> int:
    results: dict = {"swarm": [], "latency": []}
    load = Path("/proc/loadavg").read_text().split()[0]
    print(f"# bench_scale: {os.cpu_count()} cores, load average {load} at start; trees: "
          + ", ".join(f"{k} = {v}" for k, v in trees), flush=True)
    if not a.skip_swarm:
        print("# largest swarm holding 50 Hz +-5 % at speedup 1, recorder on, one process per agent", flush=True)
        best = {label: 0 for label, _ in trees}
        going = {label: True for label, _ in trees}
        for n in [int(x) for x in a.sizes.split(",")]:
            if not any(going.values()) and not a.keep_going:
                break
            for label, tree in trees:
                if not going[label] and not a.keep_going:
                    continue
                r = _run_worker(tree, "swarm", a, n)
                r["tree"] = label
                results["swarm"].append(r)
                print(_swarm_line(label, r), flush=True)
                if r.get("holds_50hz"):
                    if going[label]:
                        best[label] = n
                else:
                    going[label] = False
        for label, _ in trees:
            print(f"largest swarm holding 50 Hz ({label}): {best[label]} vehicles   target >= 100 (>= 64 at the very "
                  f"least)   ratio {best[label] / 100:.2f}", flush=True)
        results["largest"] = best
    if not a.skip_latency:
        print(f"# latency at 8 agents x 50 Hz, {a.latency_runs} runs: camera publish -> #84 on the wire, and the "
              f"agents' loop latency in steady state (every agent in control) vs start-up; target p99 < "
              f"{LATENCY_TARGET_MS:g} ms", flush=True)
        print("| tree | run | wire p50 / p99 ms | steady p50 / p99 ms | start-up p50 / p99 ms | Hz/agent | p99 < 2 ms |")
        print("|---|---|---|---|---|---|---|", flush=True)
        passed = {label: 0 for label, _ in trees}
        for k in range(1, a.latency_runs + 1):
            for label, tree in trees:
                r = _run_worker(tree, "latency", a)
                r["tree"] = label
                r["run"] = k
                results["latency"].append(r)
                print(_lat_row(label, k, r), flush=True)
                steady = r.get("latency_steady_p99_ms")
                if steady is not None and steady < LATENCY_TARGET_MS and r.get("wire_p99_ms", math.inf) < LATENCY_TARGET_MS:
                    passed[label] += 1
        for label, _ in trees:
            print(f"p99 < {LATENCY_TARGET_MS:g} ms at 8 agents ({label}): {passed[label]} of {a.latency_runs} runs "
                  f"(wire and steady state)", flush=True)
    load = Path("/proc/loadavg").read_text().split()[0]
    print(f"# load average {load} at end", flush=True)
    if a.json:
        print(json.dumps(results, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
