"""Bus benchmark: `python -m swarm_bridge.bus.bench [--quick]`.

Prints, measured in this one run: encode/decode cost per message type (8 entries per list),
one-way loopback latency publish -> decoded in the subscriber callback, peer-to-peer and
client -> router -> client, and the SITL sensor publisher's cost per physics tick (idle and
sampling) for cube8. Ratios are against decoding a Clock (the cheapest message).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
import timeit

import numpy as np


def _per_call_us(fn, number: int) -> float:
    best = min(timeit.repeat(fn, number=number, repeat=3))
    return best / number * 1e6


def messages():
    from controllers.scenario import load_scenario
    from swarm_bridge.bus import schema as S

    rng = np.random.default_rng(0)
    b = rng.normal(size=(8, 3))
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    ids = np.arange(1, 9)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    return {
        "Clock": S.Clock(1.0, 1.0, 1, time.time()),
        "Camera(8)": S.Camera(0, 1, 1.0, time.time(), ids, b, np.full(8, 0.01)),
        "Range(8)": S.Range(0, 1, 1.0, time.time(), ids, np.arange(1.0, 9.0), np.full(8, 0.01)),
        "Share(8)": S.Share(0, 1, 1.0, 1.0, q, ids, np.full(8, 3), b, np.arange(1.0, 9.0), b, np.arange(1.0, 9.0)),
        "State": S.State(agent=0, t_sim=1.0, t_wall=time.time(), q_ned_body=q, p_ned=np.zeros(3), flight_mode="OFFBOARD"),
        "Event": S.Event(0, 1.0, S.Level.INFO, S.EventCode.HOLD, "hold: stale measurements"),
        "Metrics": S.Metrics(1.0, 0.1, 0.0, 0.01, 0.02, 1.0, np.zeros(3), 8, 3),
        "Formation(cube8)": S.Formation.from_scenario(load_scenario("cube8")),
    }


def bench_codec(number: int) -> None:
    from swarm_bridge.bus.schema import decode

    msgs = messages()
    base = None
    print(f"{'message':18s} {'bytes':>6s} {'encode us':>10s} {'decode us':>10s} {'decode/Clock':>13s}")
    for name, m in msgs.items():
        buf = m.encode()
        enc = _per_call_us(m.encode, number)
        dec = _per_call_us(lambda: decode(buf, None if name.startswith("Formation") else 16), number)
        base = base or dec
        print(f"{name:18s} {len(buf):6d} {enc:10.2f} {dec:10.2f} {dec / base:13.2f}")


def _latency(pub_session, sub_session, count: int) -> np.ndarray:
    from swarm_bridge.bus import keys
    from swarm_bridge.bus.schema import Camera
    from swarm_bridge.bus.session import BusSubscriber, declare_publisher

    got = threading.Event()
    stamp = [0.0]

    def on_msg(msg, key):
        stamp[0] = time.perf_counter()
        got.set()

    key = keys.camera("bench", 0)
    b = np.tile([1.0, 0.0, 0.0], (8, 1))
    with BusSubscriber(sub_session, key, on_msg, expect=Camera) as sub:
        pub = declare_publisher(pub_session, key)
        while sub.received == 0:
            pub.put(Camera(0, 0, 0.0, time.time(), np.arange(1, 9), b, np.zeros(8)).encode())
            time.sleep(0.01)
        time.sleep(0.05)
        out = np.empty(count)
        for k in range(count):
            got.clear()
            t0 = time.perf_counter()
            pub.put(Camera(0, k, 0.0, time.time(), np.arange(1, 9), b, np.zeros(8)).encode())
            if not got.wait(2.0):
                raise RuntimeError("lost a message")
            out[k] = stamp[0] - t0
            time.sleep(0.001)
        pub.undeclare()
    return out * 1e6


def _latency_via(count: int, listen_mode: str, client_mode: str | None = None) -> np.ndarray:
    """One-way latencies between two sessions on a fresh endpoint: a listening `listen_mode`
    session and one connecting to it, or (client_mode) two clients of a listening router."""
    from swarm_bridge.bus.session import free_tcp_endpoint, open_session

    ep = free_tcp_endpoint()
    sessions = [open_session(listen_mode, listen=[ep])]
    try:
        if client_mode is None:
            sessions.append(open_session(listen_mode, connect=[ep]))
        else:
            sessions += [open_session(client_mode, connect=[ep]) for _ in range(2)]
        return _latency(sessions[-2], sessions[-1], count)
    finally:
        for sess in reversed(sessions):
            sess.close()


def bench_latency(count: int) -> None:
    lat = _latency_via(count, "peer")
    print(f"peer -> peer             encode+put+decode one-way: p50 {np.percentile(lat, 50):7.1f} us  p99 {np.percentile(lat, 99):7.1f} us")
    lat2 = _latency_via(count, "router", "client")
    print(f"client -> router -> client                  one-way: p50 {np.percentile(lat2, 50):7.1f} us  p99 {np.percentile(lat2, 99):7.1f} us"
          f"  (p50 ratio to peer {np.percentile(lat2, 50) / np.percentile(lat, 50):.2f})")


def bench_sensors(number: int) -> None:
    from controllers.scenario import load_scenario
    from sitl.sensors import SensorPublisher

    for name in ("cube8",):
        sc = load_scenario(name)
        p, R = sc.initial_state()
        sink_count = [0]

        def sink(key, payload):
            sink_count[0] += 1

        pub = SensorPublisher(sc, sink=sink, clock_hz=1e-6)  # clock effectively off: isolate the sensors
        pub.on_tick(0.0, p, R)
        idle = _per_call_us(lambda: pub.on_tick(1e-3, p, R), number)
        t = [0.0]

        def sampling():
            t[0] += pub.period
            pub.on_tick(t[0], p, R)

        samp = _per_call_us(sampling, max(number // 50, 20))
        print(f"sensors {name} (n={sc.n}, {len(pub.model.pairs)} pairs): on_tick idle {idle:.2f} us, "
              f"sampling+publishing tick {samp:.1f} us (ratio {samp / idle:.0f}x)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m swarm_bridge.bus.bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer iterations")
    args = ap.parse_args(argv)
    number = 2000 if args.quick else 20000
    bench_codec(number)
    bench_latency(200 if args.quick else 1000)
    bench_sensors(number)
    return 0


if __name__ == "__main__":
    sys.exit(main())
