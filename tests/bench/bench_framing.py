"""MAVLink framing benchmark: per-call cost of the hot framing calls of both sides, and the ratio
between two source trees measured side by side in one run.

Calls timed (best of 9 repeats of 20000 calls, thread CPU microseconds per call):
- the stub's telemetry packing, `Codec.encode_fast` (#32 LOCAL_POSITION_NED, #31, and #31 signed);
- the stub's setpoint reading, `Codec.parse_datagram` of one #84, and of #84 + #82 in one datagram;
- the agent link's setpoint framing, `mavlink_fast.frame_of(#84)`, and its telemetry reading,
  `mavlink_fast.split_frames` of a #31 + #32 datagram;
- the agent's per-tick calls on a real `VehicleLink` over loopback UDP: `poll()` of one #31 + #32
  datagram (its sendto from the peer included), `send_batch([#84, #82])`, and the fields a
  setpoint is addressed with (`time_boot_ms()`, `target_system`, `target_component`, `autopilot`).

    .venv/bin/python tests/bench/bench_framing.py                       # this tree
    .venv/bin/python tests/bench/bench_framing.py --trees OLD NEW       # side by side: NEW / OLD

With --trees each tree is timed in its own interpreter (its modules first on sys.path), the trees
alternating `--rounds` times; the table shows each tree's best time and NEW / OLD. This machine is
noisy: compare ratios from one run, under /work/heavy.lock.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import timeit


def measure() -> dict[str, float]:
    from sitl.mav import FAST, Codec, mavlink
    from swarm_bridge.mavlink_fast import frame_of, split_frames
    from swarm_bridge.mavlink_link import _WANTED

    gcs, c, signed = Codec(255, 190), Codec(1), Codec(1, secret_key=bytes(range(32)))
    sp84 = mavlink.MAVLink_set_position_target_local_ned_message(123, 1, 1, 1, 1479, 0, 0, 0, 0.5, -0.2, 0.1, 0, 0, 0,
                                                                 0, 0.3)
    sp82 = mavlink.MAVLink_set_attitude_target_message(123, 1, 1, 128, [1.0, 0, 0, 0], 0.1, 0.2, 0.3, 0.5)
    d84 = gcs.encode(sp84)
    d8482 = d84 + gcs.encode(sp82)
    q = (5, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, 0, 0, 0, 0)
    tel = c.encode_fast(FAST[31], *q) + c.encode_fast(FAST[32], 5, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3)
    cases = {
        "stub encode_fast #32": lambda: c.encode_fast(FAST[32], 5, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3),
        "stub encode_fast #31": lambda: c.encode_fast(FAST[31], *q),
        "stub encode_fast #31 signed": lambda: signed.encode_fast(FAST[31], *q),
        "stub parse #84": lambda: c.parse_datagram(d84),
        "stub parse #84+#82": lambda: c.parse_datagram(d8482),
        "link frame_of #84": lambda: frame_of(sp84, 3, 1, 191),
        "link split_frames #31+#32": lambda: split_frames(tel, _WANTED),
    }
    res = {name: _per_call_us(f) for name, f in cases.items()}
    res.update(_link_calls(sp84, sp82, tel))
    return res


def _link_calls(sp84, sp82, tel: bytes) -> dict[str, float]:
    import socket

    from swarm_bridge.mavlink_link import VehicleLink

    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    try:
        with VehicleLink(f"udpout:127.0.0.1:{peer.getsockname()[1]}", source_system=3) as link:
            link.send_batch([sp84])
            _, addr = peer.recvfrom(65535)  # where the link listens

            def poll():
                peer.sendto(tel, addr)
                link.poll()

            def fields():
                return link.time_boot_ms(), link.target_system, link.target_component, link.autopilot

            cases = {
                "link poll #31+#32 datagram": poll,
                "link send_batch #84+#82": lambda: link.send_batch([sp84, sp82]),
                "link setpoint address fields": fields,
            }
            return {name: _per_call_us(f) for name, f in cases.items()}
    finally:
        peer.close()


def _per_call_us(f) -> float:
    """Best of 9 repeats of 20000 calls, in thread CPU microseconds per call: on a shared machine
    a preempted repeat would count another process's time slice as wall time."""
    return min(timeit.repeat(f, number=20000, repeat=9, timer=time.thread_time)) / 20000 * 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trees", nargs=2, metavar=("OLD", "NEW"), help="two source trees to compare")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if not a.trees:
        res = measure()
        if a.json:
            print(json.dumps(res))
        else:
            for k, v in res.items():
                print(f"{k:30s} {v:8.3f} us")
        return 0
    # keyed by position: OLD OLD (the same tree twice) measures the noise band
    best: list[dict[str, float]] = [{}, {}]
    for _ in range(a.rounds):
        for b, tree in zip(best, a.trees):
            env = dict(os.environ, PYTHONPATH=os.path.abspath(tree))
            out = subprocess.run([sys.executable, os.path.abspath(__file__), "--json"], cwd=tree, env=env,
                                 capture_output=True, text=True, check=True)
            for k, v in json.loads(out.stdout.splitlines()[-1]).items():
                b[k] = min(b.get(k, v), v)
    old, new = best
    print(f"load average {os.getloadavg()[0]:.2f}; best of {a.rounds} alternating rounds, us per call")
    print(f"{'call':30s} {'old':>8s} {'new':>8s} {'new/old':>8s}")
    for k in old:
        print(f"{k:30s} {old[k]:8.3f} {new[k]:8.3f} {new[k] / old[k]:8.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
