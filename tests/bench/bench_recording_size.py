"""Benchmark: recording size per agent-second, the file written at every 0.25 s flush (the
recorder before issue #15) vs every 2 s (now), side by side on identical traffic.

The traffic is a rehearsal's (tests/recording_traffic.py: States at the simulator's record rate,
Cameras, Shares, Metrics, events), written by `RecorderCore`, the recorder's own code. The live
rehearsal numbers are in docs/rehearsal.md (`rehearse cube8 --duration 60`).

    .venv/bin/python tests/bench/bench_recording_size.py [--scenario cube8] [--seconds 20]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def main(argv=None) -> int:
    from controllers.scenario import load_scenario
    from recording_traffic import record_like_a_rehearsal

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="cube8")
    ap.add_argument("--seconds", type=float, default=20.0)
    a = ap.parse_args(argv)
    sc = load_scenario(a.scenario)
    sizes = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, write_s in (("every 0.25 s flush", 0.25), ("every 2 s", 2.0)):
            path = os.path.join(tmp, f"{write_s}.rrd")
            summary, res = record_like_a_rehearsal(sc, path, duration=a.seconds, flush_s=0.25, write_s=write_s)
            agent_s = sc.n * (res.times[-1] - res.times[0])
            sizes[label] = os.path.getsize(path) / agent_s
            print(f"{a.scenario}: file written {label:18s} {os.path.getsize(path) / 1e6:7.2f} MB, "
                  f"{sizes[label] / 1e3:6.2f} KB per agent-second ({summary['logged']['state']} states logged)")
    old, new = sizes.values()
    print(f"ratio now / before: {new / old:.3f}  (target <= 0.5)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
