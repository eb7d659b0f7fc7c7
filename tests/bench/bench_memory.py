"""Benchmark: every process's memory over a long rehearsal (issue #13 item 5).

Runs one rehearsal in this process (the hub + monitor here, the recorder, agents and SITL as
children), samples each process's resident memory (VmRSS) every `--every` wall seconds, and
prints, per process, the RSS after the warm-up (`--warmup` sim s after the first metrics row),
at the end, and the growth between the two (MB and MB per minute), side by side, plus the
recorder's counts (every message received was logged) and the rehearsal's exit status.

    .venv/bin/python tests/bench/bench_memory.py [--scenario cube8] [--duration 600] [--warmup 60]
        [--limit-mb 5]     # exit 1 if the recorder grows more than this after the warm-up
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time


def rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="cube8")
    ap.add_argument("--duration", type=float, default=600.0, help="sim seconds of control (speedup 1)")
    ap.add_argument("--warmup", type=float, default=60.0, help="sim seconds after the first row before the baseline")
    ap.add_argument("--every", type=float, default=5.0, help="wall seconds between samples")
    ap.add_argument("--limit-mb", type=float, default=5.0, help="recorder growth allowed after the warm-up")
    a = ap.parse_args(argv)

    from swarm_bridge.rehearsal import Rehearsal, RehearsalConfig

    tmp = tempfile.mkdtemp(prefix="bench-memory-")
    cfg = RehearsalConfig(a.scenario, duration=a.duration, speedup=1.0, rrd=os.path.join(tmp, "long.rrd"),
                          run_dir=os.path.join(tmp, "run"), table_stream=None)
    samples: dict[str, list[tuple[float, float]]] = {}  # name -> [(sim s since first row, MB)]
    stop = threading.Event()

    def sample(rh):
        while not stop.wait(a.every):
            t = rh.monitor.sim_elapsed() if rh.t_first_row is not None else -1.0
            procs = {"hub": os.getpid()}
            for c in list(rh.sup.children):
                if c.poll() is None:
                    procs[c.name] = c.pid
            for name, pid in procs.items():
                mb = rss_mb(pid)
                if mb is not None:
                    samples.setdefault(name, []).append((t, mb))

    t0 = time.monotonic()
    with Rehearsal(cfg) as rh:
        th = threading.Thread(target=sample, args=(rh,), daemon=True)
        th.start()
        try:
            rh.run()
        finally:
            stop.set()
            th.join(a.every + 1)
    s = rh.summary()
    wall = time.monotonic() - t0

    rows = []
    for name in sorted(samples, key=lambda k: (k != "hub", k != "recorder", k)):
        pts = [(t, mb) for t, mb in samples[name] if t >= a.warmup]
        if len(pts) < 2:
            continue
        (t_a, m_a), (t_b, m_b) = pts[0], pts[-1]
        peak = max(mb for _, mb in pts)
        rate = (m_b - m_a) / max((t_b - t_a) / 60.0, 1e-9)
        rows.append((name, m_a, m_b, peak, m_b - m_a, rate, t_b - t_a))
    print(f"{'process':10s} {'after warm-up MB':>16s} {'end MB':>8s} {'peak MB':>8s} {'growth MB':>10s} "
          f"{'MB/min':>7s} {'over s':>7s}")
    for name, m_a, m_b, peak, g, rate, span in rows:
        print(f"{name:10s} {m_a:16.1f} {m_b:8.1f} {peak:8.1f} {g:10.2f} {rate:7.3f} {span:7.0f}")
    rec_growth = next((g for name, _, _, _, g, _, _ in rows if name == "recorder"), None)
    keys = ("converged", "sim_duration", "recorder_received", "recorder_logged", "recorder_lost",
            "states_published", "recorder_state_logged", "metrics_published", "recorder_metrics_logged",
            "dead_agents", "time_jumps", "exit_codes")
    print(json.dumps({"wall_s": round(wall, 1), "recorder_growth_mb": rec_growth, "limit_mb": a.limit_mb,
                      **{k: s.get(k) for k in keys}}, default=str))
    ok = (rec_growth is not None and rec_growth < a.limit_mb and s.get("converged")
          and s.get("recorder_received") == s.get("recorder_logged") and not s.get("recorder_lost")
          and not s.get("dead_agents") and set((s.get("exit_codes") or {}).values()) == {0})
    print("memory flat, every message logged, exit 0: " + ("yes" if ok else "NO"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
