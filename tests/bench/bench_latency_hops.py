"""Where the camera -> setpoint latency goes at 8 agents x 50 Hz: every hop of every message, and
variants of the rehearsal measured side by side, alternately, in one run.

The rehearsal of tests/bench/bench_scale.py's latency figure (bench_bridge.bench_latency: 8
agents, camera and control 50 Hz, free-running cameras, recorder on, a UDP tap between agents
and vehicles), with the agents' processes traced (tests/bench/latency_trace/sitecustomize.py).
For each camera message an agent ticks on, wall-clock stamps at:

    pub    the SITL, right before its put (t_wall_pub in the message)
    hub    a subscriber of the rehearse process's router session (one zenoh hop; its Python
           callback thread adds its own wake-up)
    cb     the agent's zenoh callback (Inbox.on_camera: two hops, via the router)
    step   the agent loop's wake-up (Agent.step entry)
    tick   the tick's start (Agent._tick entry)
    sent   the setpoint sent (the agent's own latency figure: sent - pub)
    wire   the SET_POSITION_TARGET_LOCAL_NED datagram read at the tap (another process): the
           first one after the tick's start (it may be read before the agent stamps `sent`)

and p50 / p90 / p99 of every hop and of pub -> sent, pub -> wire over the steady window (after
the first 2 s of control). `tail` is the mean of each hop over the messages whose pub -> sent is
above its p99: the hops that make the tail. `collide` splits pub -> sent by how many other
agents' cameras were published within 0.5 ms of this one (the SITL's tick publishes every
camera due since the last tick at once), `busy` by how many other agents were between their
wake-up and their send when this camera was published.

    flock /work/heavy.lock timeout 1200 .venv/bin/python tests/bench/bench_latency_hops.py \\
        [--runs 3] [--seconds 10] [--variant "LABEL:KEY=VALUE;KEY=VALUE" ...] [--tree LABEL=PATH ...]

`--variant` sets RehearsalConfig fields (VALUE parsed as JSON when it parses), e.g.
`--variant base: --variant plain:bus_auth=none --variant 'p400:extra_sitl_args=["--physics-hz","400"]'`; `--tree` runs the code of another checkout
(default: this one, labelled `this`). Every variant runs once per round, in the given order.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(HERE))

HOPS = (("pub>hub", "pub", "hub"), ("pub>cb", "pub", "cb"), ("cb>step", "cb", "step"), ("step>tick", "step", "tick"),
        ("tick>sent", "tick", "sent"), ("sent>wire", "sent", "wire"), ("pub>sent", "pub", "sent"),
        ("pub>wire", "pub", "wire"))
COLS = ("pub", "hub", "cb", "step", "tick", "sent", "wire")


def _parse_kv(spec: str) -> dict:
    from bench_scale import _overrides

    return _overrides(filter(None, spec.split(";")), "--variant")


def table(trace_dir: Path, raw: dict) -> np.ndarray:
    """(m, 7) wall times (COLS) of every traced camera message sent in the window; NaN where a
    stamp is missing."""
    hub = {(a, s): t for a, s, _, t in raw["hub"]}
    rows = []
    for f in trace_dir.glob("agent*.json"):
        d = json.loads(f.read_text())
        a = d["agent"]
        arr = np.sort(np.asarray(raw["arrivals"][a], dtype=float))
        for seq, pub, cb, step, tick, sent in d["rows"]:
            if not raw["t_from"] <= sent <= raw["t_to"]:
                continue
            # the tap may read the datagram before the agent's own stamp after its send returns
            k = np.searchsorted(arr, tick)
            wire = arr[k] if k < len(arr) and arr[k] - sent < 0.02 else math.nan
            rows.append((a, pub, hub.get((a, seq), math.nan), cb, step, tick, sent, wire))
    return np.asarray(rows, dtype=float).reshape(-1, 8)


def analyse(t: np.ndarray) -> dict:
    agent, X = t[:, 0].astype(int), t[:, 1:]
    c = {k: X[:, i] for i, k in enumerate(COLS)}
    out: dict = {"samples": int(len(X))}
    total = c["sent"] - c["pub"]
    for name, a, b in HOPS:
        d = (c[b] - c[a]) * 1e3
        d = d[np.isfinite(d)]
        out[name] = [float(np.percentile(d, q)) for q in (50, 90, 99)] if len(d) else [math.nan] * 3
    if len(X) == 0:
        return out
    tail = total > np.percentile(total, 99)
    out["tail"] = {name: float(np.nanmean((c[b] - c[a])[tail]) * 1e3) for name, a, b in HOPS[:6]}
    out["tail_n"] = int(tail.sum())
    # cameras of other agents published within 0.5 ms (one SITL tick's burst)
    pubs = c["pub"]
    order = np.argsort(pubs)
    ps = pubs[order]
    lo = np.searchsorted(ps, pubs - 5e-4)
    hi = np.searchsorted(ps, pubs + 5e-4, side="right")
    collide = hi - lo - 1
    # other agents between their wake-up and their send at this camera's publish
    busy = np.zeros(len(X), int)
    for j in np.unique(agent):
        m = agent == j
        st, se = c["step"][m], c["sent"][m]
        o = np.argsort(st)
        st, se = st[o], se[o]
        k = np.searchsorted(st, pubs, side="right") - 1
        ok = (k >= 0) & (agent != j)
        busy[ok] += (se[np.maximum(k, 0)][ok] > pubs[ok]).astype(int)

    def split(v):
        res = {}
        for g in sorted(set(np.minimum(v, 2).tolist())):
            m = np.minimum(v, 2) == g
            d = total[m] * 1e3
            res[f"{g}{'+' if g == 2 else ''}"] = [int(m.sum()), float(np.percentile(d, 50)), float(np.percentile(d, 99))]
        return res

    out["collide"] = split(collide)
    out["busy"] = split(busy)
    return out


def _worker(a) -> int:
    import bench_bridge

    tmp = Path(tempfile.mkdtemp(prefix="bench-lat-hops-"))
    trace = Path(os.environ["SB_LAT_TRACE"])
    raw: dict = {}
    r = bench_bridge.bench_latency(tmp, 8, a.seconds, record=True, stagger=True, overrides=_parse_kv(a.worker),
                                   raw=raw)
    t = table(trace, raw)
    out = analyse(t)
    out.update(load=r["loadavg"], wire_p99_ms=r["wire_p99_ms"], steady_p99_ms=r.get("latency_steady_p99_ms"),
               rate_hz=r["setpoint_rate_hz"], failsafes=r.get("failsafe_events"), recorder_lost=r.get("recorder_lost"),
               recorder_received=r.get("recorder_received"))
    print("RESULT " + json.dumps(out), flush=True)
    return 0


def _run(tree: Path, overrides: str, a) -> dict:
    trace = Path(tempfile.mkdtemp(prefix="lat-trace-"))
    env = dict(os.environ, PYTHONPATH=f"{tree}{os.pathsep}{HERE / 'latency_trace'}", SB_LAT_TRACE=str(trace))
    argv = [sys.executable, str(Path(__file__).resolve()), "--worker", overrides or ";", "--seconds", str(a.seconds)]
    p = subprocess.run(argv, env=env, cwd=str(tree), capture_output=True, text=True, timeout=600)
    for line in reversed(p.stdout.splitlines()):
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT "):])
    return {"error": (p.stderr or p.stdout)[-600:]}


def _fmt(label: str, r: dict) -> list[str]:
    if "error" in r:
        return [f"{label}: error: {r['error'].strip().splitlines()[-1] if r['error'].strip() else '?'}"]
    f = lambda v: " / ".join(f"{x:5.2f}" for x in v)  # noqa: E731
    lines = [f"{label}: {r['samples']} msgs, load {r['load']:.2f}, {r['rate_hz']:.1f} Hz/agent, tap wire p99 "
             f"{r['wire_p99_ms']:.2f} ms, summary steady p99 {r['steady_p99_ms']:.2f} ms, failsafes {r.get('failsafes')}, "
             f"recorder lost {r.get('recorder_lost')} of {r.get('recorder_received')}"]
    lines.append("    p50 / p90 / p99 ms  " + "  ".join(f"{name} {f(r[name])}" for name, _, _ in HOPS))
    if "tail" in r:
        lines.append(f"    tail (pub>sent > p99, {r['tail_n']} msgs), mean ms: "
                     + "  ".join(f"{k} {v:.2f}" for k, v in r["tail"].items()))
        for what in ("collide", "busy"):
            lines.append(f"    by {what}: " + "  ".join(f"{g}: n {v[0]} p50 {v[1]:.2f} p99 {v[2]:.2f}"
                                                   for g, v in r[what].items()))
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--variant", action="append", default=[], metavar="LABEL:KEY=VALUE;...")
    ap.add_argument("--tree", action="append", default=[], metavar="LABEL=PATH")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    os.environ.setdefault("HOME", tempfile.mkdtemp())
    if a.worker:
        return _worker(a)
    trees = [tuple(t.split("=", 1)) for t in a.tree] or [("this", str(ROOT))]
    variants = [tuple(v.split(":", 1)) if ":" in v else (v, "") for v in a.variant] or [("base", "")]
    cases = [(f"{tl}/{vl}", Path(tp), ov) for tl, tp in trees for vl, ov in variants]
    print(f"# bench_latency_hops: {os.cpu_count()} cores, load average "
          f"{Path('/proc/loadavg').read_text().split()[0]} at start; cases: "
          + "; ".join(f"{lab} = {tp} {ov}" for lab, tp, ov in cases), flush=True)
    results = []
    for k in range(1, a.runs + 1):
        for lab, tp, ov in cases:
            r = _run(tp, ov, a)
            r.update(case=lab, run=k)
            results.append(r)
            print("\n".join(_fmt(f"run {k} {lab}", r)), flush=True)
    print("# summary: pub>sent p99 / pub>wire p99 ms per run")
    for lab, _, _ in cases:
        rs = [r for r in results if r["case"] == lab]
        print(f"  {lab:>20}: " + "  ".join(
            "err" if "error" in r else f"{r['pub>sent'][2]:.2f}/{r['pub>wire'][2]:.2f}" for r in rs)
              + "   (load " + " ".join("-" if "error" in r else f"{r['load']:.1f}" for r in rs) + ")")
    print(f"# load average {Path('/proc/loadavg').read_text().split()[0]} at end", flush=True)
    if a.json:
        print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
